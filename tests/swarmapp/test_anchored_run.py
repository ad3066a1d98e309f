"""An anchored run end to end: beacons and baro through two real processes, maps in NED."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scenarios.model import packaged_scenarios

CLI = [sys.executable, "-m", "swarmapp"]
WORLD = """
[frame]
floor_alt_m = 20.0
[anchors]
beacons_ned_m = [[0.0, 0.0, 0.0], [300.0, 0.0, 1.0], [0.0, 300.0, -1.0], [300.0, 300.0, 0.5]]
[baro]
enabled = true
noise_m = 0.7
offset_m = 8.0
"""


def _cli(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def anchored_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("anchored")
    scenario = out / "tiny-anchored.toml"
    scenario.write_text(Path(packaged_scenarios()["tiny"]).read_text() + WORLD)
    tlog, summary = out / "a.tlog", out / "summary.json"
    proc = _cli("run", str(scenario), "--rrd", str(out / "a.rrd"), "--tlog", str(tlog), "--summary", str(summary))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return {"dir": out, "tlog": tlog, "stdout": proc.stdout, "summary": json.loads(summary.read_text())}


def test_anchored_rounds_are_in_ned_and_scored_without_a_fit(anchored_run: dict) -> None:
    rounds = anchored_run["summary"]["rounds"]
    assert len(rounds) == 3
    for r in rounds:
        assert r["status"] == "ok" and r["frame"] == "ned"
        assert r["num_uavs"] == 16 and r["beacons"] == 4 and r["localized"] == 12  # beacons not counted
        assert 0 < r["rmse_ned_m"] < 1.5 and 0 < r["crlb_ned_m"] < 1.0
        assert r["rmse_ned_m"] < 2.5 * r["crlb_ned_m"]
        assert np.isfinite(r["nees_map"]) and np.isfinite(r["nees_track"])
        estimate = np.array(r["positions"])[:12]
        assert (estimate[:, 2] < -15).all()  # NED: the UAVs fly above the datum, z down
    # NEES on a seeded run: the covariances the station claims match its errors (3 = honest)
    assert 2.0 <= np.mean([r["nees_map"] for r in rounds]) <= 4.5
    assert 2.0 <= np.mean([r["nees_track"] for r in rounds]) <= 4.5
    assert "frame: NED in 3/3 rounds" in anchored_run["stdout"]
    assert "UAVs localized per round (median): 12 of 12" in anchored_run["stdout"]
    assert "NED rmse" in anchored_run["stdout"]


def test_the_tlog_carries_the_baro_and_replays_the_anchored_estimates(anchored_run: dict) -> None:
    dump = subprocess.run(
        [sys.executable, "-m", "mavlink_bridge.dialect", "mavlogdump.py", "--dialect", "swarm_ranging",
         "--types", "SWARM_BARO", str(anchored_run["tlog"])],
        capture_output=True, text=True, timeout=120,
    )
    assert dump.returncode == 0, dump.stderr
    assert dump.stdout.count("SWARM_BARO") == 3  # one message of 12 UAVs per round
    replayed = anchored_run["dir"] / "replay.json"
    proc = _cli("replay", str(anchored_run["tlog"]), "--summary", str(replayed))
    assert proc.returncode == 0, proc.stderr
    for a, b in zip(anchored_run["summary"]["rounds"], json.loads(replayed.read_text())["rounds"], strict=True):
        assert b["frame"] == "ned"
        np.testing.assert_allclose(np.array(b["positions"]), np.array(a["positions"]), atol=1e-9)


def test_degenerate_anchors_stop_the_run_before_it_starts(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[anchors]\nabove_ground = false\nbeacons_ned_m = [[0, 0, 0], [100, 0, 0], [0, 100, 0]]\n")
    proc = _cli("run", str(bad), timeout=60)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "[anchors].beacons_ned_m must be >= 4 (not coplanar) anchors; got 3 anchor(s)" in lines[0]


def test_the_recording_draws_the_uavs_and_the_beacons_as_anchors(anchored_run: dict) -> None:
    from viz.rrd import summarize_rrd

    summary = anchored_run["summary"]
    assert not [e for e in summary["events"] if "not recorded" in e]  # every round recorded
    entities = summarize_rrd(anchored_run["dir"] / "a.rrd").entities
    assert "world/anchors" in entities and "world/estimate" in entities
    from viz.rrd import blueprint_components

    names = [v.get("ViewBlueprint:display_name", "") for v in blueprint_components(anchored_run["dir"] / "a.rrd").values()]
    assert any(n.startswith("NED RMSE (no fit)") and "anchored CRLB" in n for n in names), names
