"""The product end to end: two real processes over loopback UDP, a real .rrd, a real .tlog."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from scenarios.model import packaged_scenarios
from swarmapp.run.runner import RunPaths, start_processes
from viz.rrd import summarize_rrd, verify_rrd

CLI = [sys.executable, "-m", "swarmapp"]
TINY = str(packaged_scenarios()["tiny"])


def _cli(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("run")
    rrd, tlog, summary = out / "tiny.rrd", out / "tiny.tlog", out / "summary.json"
    proc = _cli("run", TINY, "--rrd", str(rrd), "--tlog", str(tlog), "--summary", str(summary))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return {
        "dir": out,
        "rrd": rrd,
        "tlog": tlog,
        "stdout": proc.stdout,
        "summary": json.loads(summary.read_text()),
    }


def test_run_localizes_every_round_close_to_truth(tiny_run: dict) -> None:
    rounds = tiny_run["summary"]["rounds"]
    assert [r["round"] for r in rounds] == [0, 1, 2]
    for r in rounds:
        assert r["status"] == "ok" and r["complete"]
        assert r["links_received"] == r["links_expected"] == 12 * 11
        # OTFS ranging at 25 dB is ~0.4 m per link; 12 UAVs with all links give a sub-metre map
        assert 0 < r["rmse_raw_m"] < 1.5
        assert 0 < r["crlb_m"] < 1.0
        assert np.isfinite(np.array(r["positions"])).all()
    assert "rounds localized: 3/3" in tiny_run["stdout"]
    assert tiny_run["summary"]["link"]["rejected"] == 0


def test_run_recording_verifies_and_holds_the_swarm(tiny_run: dict) -> None:
    verify_rrd(tiny_run["rrd"])
    entities = summarize_rrd(tiny_run["rrd"]).entities
    for path in ("world/estimate", "world/truth", "world/tracks", "world/links", "world/error"):
        assert path in entities, sorted(entities)
    assert any(p.startswith("metrics/") for p in entities)


def test_run_recording_fills_every_view_of_its_blueprint(tiny_run: dict) -> None:
    import re

    from viz.rrd import blueprint_components

    summary = summarize_rrd(tiny_run["rrd"])
    origins = {
        c["ViewBlueprint:space_origin"]
        for e, c in blueprint_components(tiny_run["rrd"]).items()
        if re.fullmatch(r"view/[0-9a-f-]+", e) and "ViewBlueprint:space_origin" in c
    }
    assert "world" in origins and "events" in origins
    for origin in origins:  # no empty view: each holds what the station recorded
        assert any(e == origin or e.startswith(origin + "/") for e in summary.entities), origin
    for entity in ("world/uncertainty", "metrics/latency/total_ms", "metrics/accuracy/crlb_m"):
        assert entity in summary.entities, sorted(summary.entities)
    assert summary.rows["events"] >= 3  # a line per round at least


def test_replay_of_the_tlog_reproduces_the_estimates(tiny_run: dict) -> None:
    replayed = tiny_run["dir"] / "replay.json"
    proc = _cli("replay", str(tiny_run["tlog"]), "--summary", str(replayed))
    assert proc.returncode == 0, proc.stderr
    live = tiny_run["summary"]["rounds"]
    again = json.loads(replayed.read_text())["rounds"]
    assert [r["round"] for r in again] == [r["round"] for r in live]
    for a, b in zip(live, again, strict=True):
        np.testing.assert_allclose(np.array(b["positions"]), np.array(a["positions"]), atol=1e-9)
        np.testing.assert_allclose(np.array(b["tracks"]), np.array(a["tracks"]), atol=1e-9)
        assert b["rmse_raw_m"] == pytest.approx(a["rmse_raw_m"], abs=1e-9)


def test_mavlogdump_reads_the_run_tlog(tiny_run: dict) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "mavlink_bridge.dialect", "mavlogdump.py", "--dialect", "swarm_ranging",
         "--types", "SWARM_ROUND_END", str(tiny_run["tlog"])],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("SWARM_ROUND_END") == 3


def _wait_lines(lines: list[str], predicate, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(predicate(line) for line in lines):
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out; station said: {lines[-10:]}")


def _long_tiny(tmp_path: Path) -> Path:
    """The tiny swarm, 400 rounds: a run that is still going when we kill a side."""
    text = Path(TINY).read_text().replace("count = 3", "count = 400")
    assert "count = 400" in text
    path = tmp_path / "long.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("victim", ["swarm", "ground-station"])
def test_killing_one_side_mid_run_loses_nothing_received(tmp_path: Path, victim: str) -> None:
    paths = RunPaths("long", rrd=str(tmp_path / "r.rrd"), tlog=str(tmp_path / "r.tlog"), signing=False)
    gs, swarm, lines = start_processes(
        str(_long_tiny(tmp_path)), paths=paths, rounds=None, exit_on_silence_s=2.0
    )
    try:
        _wait_lines(lines, lambda s: s.startswith("round    2 "), 120)
        if victim == "swarm":
            swarm.kill()  # no goodbye: the station must notice the silence
            assert gs.wait(timeout=60) == 0
            _wait_lines(lines, lambda s: "went silent" in s, 5)
        else:
            gs.send_signal(signal.SIGTERM)
            assert gs.wait(timeout=60) == 0
            out, _ = swarm.communicate(timeout=60)
            assert swarm.returncode == 0
            assert "ground station went silent" in out
    finally:
        for p in (gs, swarm):
            if p.poll() is None:
                p.kill()
                p.wait()
    summary = json.loads(paths.summary.read_text())
    done = [r["round"] for r in summary["rounds"]]
    printed = [int(s.split()[1]) for s in lines if s.startswith("round ")]
    assert len(done) >= 3 and done == printed  # every round it saw is in the summary
    verify_rrd(paths.rrd)
    # the .tlog holds every round the station localized
    replayed = tmp_path / "replay.json"
    proc = _cli("replay", str(paths.tlog), "--scenario", TINY, "--summary", str(replayed))
    assert proc.returncode == 0, proc.stderr
    again = [r["round"] for r in json.loads(replayed.read_text())["rounds"] if r["status"] == "ok"]
    assert set(done) <= set(again)
    paths.cleanup()


def test_run_rejects_a_bad_scenario_with_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[swarm]\nsize = 2\n")
    proc = _cli("run", str(bad), timeout=60)
    assert proc.returncode == 1
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "[swarm].size" in err[0], proc.stderr


def test_serve_keeps_the_web_viewer_up_after_the_run_until_ctrl_c(tmp_path: Path, line_reader) -> None:
    import urllib.request

    rrd = tmp_path / "s.rrd"
    proc = subprocess.Popen(
        [*CLI, "run", TINY, "--serve", "--web-port", "0", "--grpc-port", "0",
         "--rrd", str(rrd), "--tlog", str(tmp_path / "s.tlog")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    out = line_reader(proc.stdout)
    try:
        url_line = out.wait_for(lambda s: s.startswith("web viewer: "), 180)
        up = out.wait_for(lambda s: "viewer still up" in s, 180)
        assert url_line and up, "".join(out.lines[-10:])
        url = url_line.split(": ", 1)[1].strip()
        # port 0 = a free port, chosen and printed: never Rerun's fixed defaults
        web_port = int(re.match(r"http://127\.0\.0\.1:(\d+)/", url).group(1))
        grpc_line = next(s for s in out.lines if s.startswith("grpc stream: "))
        grpc_port = int(re.search(r":(\d+)/proxy", grpc_line).group(1))
        assert web_port not in (0, 9090) and grpc_port not in (0, 9877, web_port), (url, grpc_line)
        assert "rounds localized: 3/3" in "".join(out.lines)
        with urllib.request.urlopen(url, timeout=10) as page:  # the run is over, the viewer is not
            assert page.status == 200
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    verify_rrd(rrd)
