"""Recordings stay valid on every exit path a ground-station process can take."""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from swarmloc.errors import SwarmlocError
from viz.rrd import summarize_rrd, verify_rrd

# A stand-in for the ground station: logs rounds until told to stop.
_WRITER = textwrap.dedent(
    """
    import os, signal, sys, time
    import numpy as np
    from viz import SwarmRecorder

    path, mode = sys.argv[1], sys.argv[2]
    rng = np.random.default_rng(7)
    truth = rng.uniform(0, 100, (8, 3))
    rec = SwarmRecorder(rrd_path=path, num_uavs=8)
    if mode.startswith("handler"):
        # os._exit skips atexit (where Rerun would also finalize the file), so
        # only rec.close() can make the file valid here.
        def on_signal(signum, frame):
            if mode == "handler":
                rec.close()
            os._exit(128 + signum)
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
    rounds = 3 if mode in ("atexit", "uncaught") else 10_000
    for k in range(rounds):
        rec.log_round(k, 0.1 * k, estimate=truth + rng.normal(0, 1, truth.shape), truth=truth,
                      metrics={"rmse_raw_m": 1.0})
        if k == 2:
            print("ready", flush=True)
        time.sleep(0.005)
    if mode == "uncaught":
        raise RuntimeError("crash after 3 rounds")
    """
)


def _start(tmp_path: Path, mode: str) -> tuple[subprocess.Popen[str], Path]:
    script = tmp_path / "writer.py"
    script.write_text(_WRITER)
    path = tmp_path / f"{mode}.rrd"
    proc = subprocess.Popen(
        [sys.executable, str(script), str(path), mode],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return proc, path


def _wait_ready(proc: subprocess.Popen[str], timeout_s: float = 60.0) -> None:
    """Wait for the child's "ready" line, with a timeout (a hung child fails, never blocks)."""
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    line = proc.stdout.readline() if ready else ""
    if line.strip() != "ready":
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"child not ready within {timeout_s:g} s: {line!r} {err}")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_handler_that_closes_leaves_a_valid_recording(tmp_path: Path, sig: int) -> None:
    proc, path = _start(tmp_path, "handler")
    _wait_ready(proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 128 + sig, err
    verify_rrd(path)
    assert summarize_rrd(path).rows["world/estimate"] >= 3


@pytest.mark.parametrize("how", ["handler-without-close", "sigkill"])
def test_exit_without_close_leaves_a_file_verify_rejects(tmp_path: Path, how: str) -> None:
    # The control for the test above: without a close the footer is missing.
    proc, path = _start(tmp_path, "handler-noclose" if how != "sigkill" else "handler")
    _wait_ready(proc)
    if how == "sigkill":
        proc.kill()
    else:
        proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=30)
    with pytest.raises(SwarmlocError, match="footer"):
        verify_rrd(path)
    verify_rrd(path, check_footers=False)  # the data itself is readable


@pytest.mark.parametrize(("mode", "returncode"), [("atexit", 0), ("uncaught", 1)])
def test_exit_without_close_is_closed_by_atexit(tmp_path: Path, mode: str, returncode: int) -> None:
    proc, path = _start(tmp_path, mode)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == returncode, err
    verify_rrd(path)
    assert summarize_rrd(path).rows["world/estimate"] == 3


_SERVER = textwrap.dedent(
    """
    import json, sys, time, urllib.request
    import numpy as np
    from viz import SwarmRecorder
    from viz.live import port_is_listening

    path, grpc_port, web_port = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    with SwarmRecorder(rrd_path=path, serve=True, grpc_port=grpc_port, web_port=web_port) as rec:
        rec.log_round(0, 0.0, estimate=np.zeros((4, 3)))
        with urllib.request.urlopen(rec.live.web_url, timeout=10) as resp:
            page = resp.read().decode("utf-8", "replace")
            status = resp.status
        print(json.dumps({"status": status, "page_has_rerun": "rerun" in page.lower(),
                          "grpc_listening": port_is_listening(grpc_port),
                          "web_url": rec.live.web_url, "grpc_url": rec.live.grpc_url,
                          "problems": list(rec.live.problems)}))
    deadline = time.monotonic() + 5.0  # the server thread stops shortly after close
    while port_is_listening(grpc_port) and time.monotonic() < deadline:
        time.sleep(0.05)
    print(json.dumps({"grpc_listening_after_close": port_is_listening(grpc_port)}))
    """
)


def test_serve_gives_a_web_viewer_url_on_localhost(tmp_path: Path, free_ports) -> None:
    # In a subprocess: Rerun's web-viewer HTTP server cannot be stopped in-process.
    grpc_port, web_port = free_ports(2)
    script = tmp_path / "server.py"
    script.write_text(_SERVER)
    path = tmp_path / "served.rrd"
    proc = subprocess.run(
        [sys.executable, str(script), str(path), str(grpc_port), str(web_port)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    during, after = (json.loads(line) for line in proc.stdout.strip().splitlines()[-2:])
    assert during["problems"] == []
    assert during["status"] == 200 and during["page_has_rerun"]
    assert during["grpc_listening"]
    assert during["grpc_url"] == f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    assert during["web_url"].startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp")
    assert not after["grpc_listening_after_close"]
    verify_rrd(path)
