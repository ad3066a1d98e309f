"""The run's child processes: start the station and the swarm, forward signals, reap them.

Both are real processes (``python -m swarmapp ground-station`` / ``swarm``) that talk only
MAVLink over UDP. :class:`Children` makes sure that none outlives the run: SIGTERM and
SIGINT sent to the runner are forwarded to every child still running, and on the way out
each is waited for, and killed if it does not stop within a grace period.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

from swarmloc.errors import ConfigError

__all__ = ["Children", "RunStopped", "cli_command", "start_station", "start_swarm"]

GRACE_S = 10.0
"""How long a child may take to stop after a forwarded signal before it is killed."""
RECORDING_GRACE_S = 120.0
"""The same for a station writing a recording: its close writes the ``.rrd``'s footer
(``viz.rrd.write_footer``, a ``rerun rrd optimize`` child), measured at 4.5 s for a
100 MB recording on a quiet machine and 38 s under a load of 12; killed before it is
done, the file stays readable but without a footer (docs/viewer.md)."""


def cli_command() -> list[str]:
    """The command line that runs ``swarmloc`` in a child process."""
    return [sys.executable, "-m", "swarmapp"]


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONUNBUFFERED="1")


class RunStopped(Exception):
    """The runner got SIGTERM or SIGINT; its children were told the same."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


class Children:
    """The processes of one run; forwards stop signals to them and reaps them."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[str]] = []
        self.grace: list[float] = []
        self.signalled: int | None = None

    def add(self, proc: subprocess.Popen[str], *, grace_s: float = GRACE_S) -> subprocess.Popen[str]:
        """Track ``proc``; it may take ``grace_s`` to stop once reaped."""
        self.procs.append(proc)
        self.grace.append(float(grace_s))
        return proc

    def forward(self, signum: int) -> None:
        """Send ``signum`` to every child still running."""
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signum)

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self.forward(signum)
        if self.signalled is None:
            self.signalled = signum
            raise RunStopped(signum)

    @contextlib.contextmanager
    def forwarding(self) -> Iterator[Children]:
        """Forward SIGTERM/SIGINT while inside; reap every child on the way out."""
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            yield self
        finally:
            try:
                self.reap()
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)

    def reap(self, grace_s: float | None = None) -> None:
        """Wait for every child; kill those still running after ``grace_s`` (default:
        each child's own, from :meth:`add`)."""
        start = time.monotonic()
        for p, own in zip(self.procs, self.grace, strict=True):
            deadline = start + (own if grace_s is None else grace_s)
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _pump(stream: TextIO, lines: list[str], arrived: queue.Queue[str | None], echo: TextIO | None) -> None:
    for line in stream:
        lines.append(line.rstrip("\n"))
        arrived.put(line)
        if echo is not None:
            print(line, end="", file=echo, flush=True)
    arrived.put(None)


def start_station(
    scenario_arg: str,
    *,
    tlog: Path | str,
    summary: Path | str,
    key: Path | str | None,
    exit_on_silence_s: float,
    key_store: Path | str | None = None,
    rrd: Path | str | None = None,
    listen: str = "udpin:127.0.0.1:0",
    extra_args: Sequence[str] = (),
    ready_timeout_s: float = 120.0,
    stdout: TextIO | None = None,
    stderr: Any = None,
) -> tuple[subprocess.Popen[str], int, list[str]]:
    """Start ``swarmloc ground-station`` and wait until it listens; return it, its port, its lines.

    The station's output lines are collected in the returned list as they arrive (and
    copied to ``stdout`` if given, the ``listening`` line excepted) by a thread.
    """
    gs_cmd = [
        *cli_command(), "ground-station", "--listen", listen, "--scenario", scenario_arg,
        "--tlog", str(tlog), "--summary", str(summary), "--exit-on-silence", f"{exit_on_silence_s:g}",
        *(["--key-file", str(key)] if key else []), *(["--key-store", str(key_store)] if key_store else []),
        *(["--rrd", str(rrd)] if rrd else []), *extra_args,
    ]
    gs = subprocess.Popen(gs_cmd, stdout=subprocess.PIPE, stderr=stderr, text=True, bufsize=1, env=_env())
    assert gs.stdout is not None
    lines: list[str] = []
    arrived: queue.Queue[str | None] = queue.Queue()
    echo = _ListeningFilter(stdout) if stdout is not None else None
    threading.Thread(target=_pump, args=(gs.stdout, lines, arrived, echo), daemon=True).start()
    port = None
    deadline = time.monotonic() + ready_timeout_s
    while port is None and time.monotonic() < deadline:
        try:
            line = arrived.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            break
        if line is None:
            break
        if line.startswith("listening udp "):
            port = int(line.rsplit(":", 1)[1])
    if port is None:
        gs.kill()
        gs.wait()
        raise ConfigError("swarmloc run: the ground station did not start: " + " | ".join(lines[-5:]))
    return gs, port, lines


class _ListeningFilter:
    """Echo the station's lines except its ``listening`` line (the runner says what it needs)."""

    def __init__(self, out: TextIO) -> None:
        self._out = out

    def write(self, text: str) -> int:
        return 0 if text.startswith("listening udp ") else self._out.write(text)

    def flush(self) -> None:
        self._out.flush()


def start_swarm(
    scenario_arg: str,
    port: int,
    *,
    key: Path | str | None,
    rounds: int | None,
    peer_timeout_s: float,
    key_store: Path | str | None = None,
    extra_args: Sequence[str] = (),
    stdout: Any = subprocess.PIPE,
    stderr: Any = None,
) -> subprocess.Popen[str]:
    """Start ``swarmloc swarm`` sending to ``udpout:127.0.0.1:PORT``."""
    swarm_cmd = [
        *cli_command(), "swarm", scenario_arg, "--connect", f"udpout:127.0.0.1:{port}",
        *(["--key-file", str(key)] if key else []), *(["--key-store", str(key_store)] if key_store else []),
        *(["--rounds", str(rounds)] if rounds is not None else []),
        "--peer-timeout", f"{peer_timeout_s:g}", *extra_args,
    ]
    return subprocess.Popen(swarm_cmd, stdout=stdout, stderr=stderr, text=True, env=_env())
