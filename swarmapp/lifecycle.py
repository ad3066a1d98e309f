"""Process lifecycle at the entry points: signal handling, set once per process."""

from __future__ import annotations

import signal
import threading

__all__ = ["restore_default_sigint", "stop_on_signals"]


def restore_default_sigint() -> None:
    """Make Ctrl-C raise ``KeyboardInterrupt`` again.

    A background job of a non-interactive shell starts with SIGINT ignored, and Python
    keeps it so: such a process would never stop on Ctrl-C or on a forwarded SIGINT.
    """
    signal.signal(signal.SIGINT, signal.default_int_handler)


def stop_on_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop``: the process's loop ends cleanly and writes its outputs."""

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
