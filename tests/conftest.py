from __future__ import annotations

import numpy as np
import pytest

from swarmloc.entry import limit_blas_threads, quiet_rerun_footer_notice

# The test session is an entry point like the CLI: one BLAS thread, Rerun's log filter
# (see swarmloc.entry).
limit_blas_threads(1)
quiet_rerun_footer_notice()


@pytest.fixture
def rng() -> np.random.Generator:
    """The one seeded generator every randomized test draws from."""
    return np.random.default_rng(20261214)


@pytest.fixture(scope="session")
def key() -> bytes:
    """A fixed 32-byte signing key."""
    return bytes(range(1, 33))


class LineReader:
    """Reads a child's stdout on a thread, so that a test waits for a line with a timeout."""

    def __init__(self, stream) -> None:
        import queue
        import threading

        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._pump, args=(stream,), daemon=True).start()

    def _pump(self, stream) -> None:
        for line in stream:
            self._queue.put(line)
        self._queue.put(None)

    def wait_for(self, predicate, timeout_s: float) -> str | None:
        """The first line (from here on) for which ``predicate`` holds; ``None`` on timeout or EOF."""
        import queue
        import time

        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._queue.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                return None
            if line is None:
                self._queue.put(None)  # EOF stays EOF
                return None
            self.lines.append(line)
            if predicate(line):
                return line


@pytest.fixture
def line_reader():
    """``line_reader(proc.stdout)``: a :class:`LineReader` on a child's output."""
    return LineReader
