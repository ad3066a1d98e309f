"""What every worker process beside the station does first: die with the station.

The station's workers (the score's CRLB, :mod:`swarmapp.station.bound`; the warm
covariance, :mod:`swarmapp.station.covariance`) are ``ProcessPoolExecutor`` workers
waiting on their call queue. A station killed with SIGKILL never shuts its pools down,
and the idle worker then waited forever, adopted by init (found on this machine: one
43 minutes after its station had gone). :func:`exit_with_parent` watches the parent's
pid from a daemon thread and ends the worker when it changes.
"""

from __future__ import annotations

import os
import threading
import time

__all__ = ["PARENT_POLL_S", "exit_with_parent", "yield_cores"]

PARENT_POLL_S = 1.0
"""How often a worker looks for its parent, seconds."""


def exit_with_parent(poll_s: float = PARENT_POLL_S) -> None:
    """End this process (``os._exit(0)``) once its parent is gone: call it first in a
    worker's initializer. Portable POSIX (no ``prctl``): the parent pid is polled."""
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(0)

    threading.Thread(target=watch, name="swarmloc-parent-watch", daemon=True).start()


def yield_cores(increment: int) -> None:
    """Lower this worker's priority by ``increment`` (POSIX ``nice``; nothing where there
    is none): its work may wait, the station's round may not."""
    if hasattr(os, "nice"):
        os.nice(increment)
