"""``swarmloc run --poll`` / ``--peer-timeout``: the station polls each round (two real processes)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from scenarios.model import packaged_scenarios
from swarmapp.run.runner import POLL_PEER_TIMEOUT_S, RunOptions, peer_timeout
from swarmloc.errors import ConfigError

CLI = [sys.executable, "-m", "swarmapp"]
TINY = str(packaged_scenarios()["tiny"])


def test_run_poll_runs_each_round_when_the_station_asks(tmp_path: Path) -> None:
    # A 60 s period: free-running, the swarm would send round 1 a minute after round 0 and the
    # 3 rounds would outlast the subprocess's timeout; polled, each round follows the last one.
    summary = tmp_path / "summary.json"
    proc = subprocess.run(
        [*CLI, "run", TINY, "--rounds", "3", "--period", "60", "--poll", "--peer-timeout", "30",
         "--rrd", str(tmp_path / "t.rrd"), "--tlog", str(tmp_path / "t.tlog"), "--summary", str(summary)],
        capture_output=True, text=True, timeout=100,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "polled" in proc.stdout
    rounds = json.loads(summary.read_text())["rounds"]
    assert [r["round"] for r in rounds] == [0, 1, 2]
    assert all(r["status"] == "ok" and r["complete"] for r in rounds)
    # simulated time stays round × period
    assert [r["sim_time_s"] for r in rounds] == pytest.approx([0.0, 60.0, 120.0])


def test_peer_timeout_defaults_and_checks() -> None:
    assert peer_timeout(RunOptions(), 1.0) == 5.0
    assert peer_timeout(RunOptions(), 10.0) == 32.0
    assert peer_timeout(RunOptions(poll=True), 1.0) == POLL_PEER_TIMEOUT_S
    assert peer_timeout(RunOptions(poll=True, peer_timeout_s=12.5), 1.0) == 12.5
    with pytest.raises(ConfigError, match="--peer-timeout"):
        RunOptions(peer_timeout_s=0.0)


def test_run_help_lists_poll_and_peer_timeout() -> None:
    out = subprocess.run([*CLI, "run", "--help"], capture_output=True, text=True, timeout=60).stdout
    assert "--poll" in out and "--peer-timeout" in out
