"""No process of a run outlives it: signals to the runner reach its children, who are reaped.

Real processes throughout; what is left of a run is read from /proc through psutil.
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil

from scenarios.model import packaged_scenarios

CLI = [sys.executable, "-m", "swarmapp"]
TINY = str(packaged_scenarios()["tiny"])


def _long_tiny(tmp_path: Path) -> str:
    path = tmp_path / "long.toml"
    path.write_text(Path(TINY).read_text().replace("count = 3", "count = 400"))
    return str(path)


def _survivors(runner: subprocess.Popen[str], procs: list[psutil.Process], within_s: float) -> list[int]:
    """Pids of the run (the runner and ``procs``) still running ``within_s`` after now.

    The runner is waited for through its ``Popen`` (which keeps its exit status);
    zombies count as gone.
    """
    deadline = time.monotonic() + within_s
    with contextlib.suppress(subprocess.TimeoutExpired):
        runner.wait(timeout=within_s)
    _, alive = psutil.wait_procs(procs, timeout=max(0.0, deadline - time.monotonic()))
    left = [p.pid for p in alive if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    return left + ([runner.pid] if runner.poll() is None else [])


def _children(pid: int, want: int, timeout_s: float) -> list[psutil.Process]:
    deadline = time.monotonic() + timeout_s
    kids: list[psutil.Process] = []
    while time.monotonic() < deadline:
        kids = psutil.Process(pid).children(recursive=True)
        if len(kids) >= want:
            break
        time.sleep(0.05)
    return kids


def _start(args: list[str], tmp_path: Path, **kw) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*CLI, "run", *args, "--rrd", str(tmp_path / "r.rrd"), "--tlog", str(tmp_path / "r.tlog")],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=tmp_path, **kw,
    )


def test_sigterm_to_run_serve_leaves_no_process_of_the_run(tmp_path: Path, line_reader) -> None:
    proc = _start([TINY, "--serve"], tmp_path)
    out = line_reader(proc.stdout)
    try:
        assert out.wait_for(lambda s: "viewer still up" in s, 180), "".join(out.lines[-10:])
        kids = psutil.Process(proc.pid).children(recursive=True)
        assert kids  # the station, serving the viewer
        proc.send_signal(signal.SIGTERM)
        assert _survivors(proc, kids, within_s=15.0) == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_ctrl_c_mid_run_stops_both_children_even_if_started_with_sigint_ignored(
    tmp_path: Path, line_reader
) -> None:
    # Started with SIGINT ignored, as a background job of a non-interactive shell is:
    # the entry point must restore it, or the run would never stop on Ctrl-C. (SIGTERM
    # takes the same path through the runner; the --serve test above sends it.)
    proc = _start([_long_tiny(tmp_path)], tmp_path, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    out = line_reader(proc.stdout)
    try:
        assert out.wait_for(lambda s: s.startswith("round    1 "), 180), "".join(out.lines[-10:])
        kids = _children(proc.pid, 2, 30)
        assert {k.cmdline()[3] for k in kids} == {"ground-station", "swarm"}
        proc.send_signal(signal.SIGINT)
        assert _survivors(proc, kids, within_s=15.0) == []
        assert proc.returncode == 1  # an interrupted run is not a success
        assert out.wait_for(lambda s: s.startswith("rounds localized:"), 5)  # the summary, still
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_each_child_gets_its_own_grace_to_stop() -> None:
    """A station closing a recording (its footer step) may take longer to stop than the
    swarm: the one given the long grace finishes, the one given a short one is killed."""
    from swarmapp.run.processes import Children

    slow_close = "import signal, time; signal.signal(signal.SIGTERM, lambda *a: None); print('up', flush=True); time.sleep(1.5)"
    children = Children()
    procs = []
    for grace in (0.3, 6.0):
        p = subprocess.Popen([sys.executable, "-c", slow_close], stdout=subprocess.PIPE, text=True)
        assert p.stdout is not None and p.stdout.readline().strip() == "up"  # its handler is set
        procs.append(children.add(p, grace_s=grace))
    children.forward(signal.SIGTERM)
    children.reap()
    assert procs[0].returncode == -signal.SIGKILL
    assert procs[1].returncode == 0  # it finished closing
