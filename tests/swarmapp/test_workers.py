"""A station's worker processes end with it, even when it is killed (SIGKILL)."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap

import psutil

PARENT = textwrap.dedent(
    """
    import sys, time, types
    import numpy as np
    from swarmapp.station.bound import BoundWorker
    from swarmapp.station.covariance import CovarianceWorker

    if __name__ == "__main__":
        cov = CovarianceWorker()
        cov.start()
        bound = BoundWorker()
        truth = np.random.default_rng(0).uniform(0, 100, (6, 3))
        out = types.SimpleNamespace(crlb_m=float("nan"))
        ok = np.ones(6, dtype=bool)
        assert bound.submit(out, (0, 6, 6), truth, ~np.eye(6, dtype=bool), truth, ok, np.ones((6, 6)))
        while bound.busy:  # the bound's worker has answered: both pools' workers are up
            bound.harvest()
            time.sleep(0.05)
        print("up", flush=True)
        time.sleep(600)
    """
)


def test_the_station_s_workers_end_when_it_is_killed(tmp_path) -> None:
    script = tmp_path / "station.py"
    script.write_text(PARENT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None and parent.stdout.readline().strip() == "up"
        workers = [p for p in psutil.Process(parent.pid).children(recursive=True) if "spawn_main" in " ".join(p.cmdline())]
        assert len(workers) >= 2  # the covariance's and the bound's
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        _, alive = psutil.wait_procs(workers, timeout=15)
        assert not [p.pid for p in alive if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    finally:
        if parent.poll() is None:
            parent.kill()
