"""The .rrd streamed without a footer and given one at close (issue 18's soak).

The SDK's own footer keeps every chunk's manifest in memory until the file is
closed; the recorder streams without one (``rrd_footer="close"``) and has
``rerun rrd optimize`` write it once the stream is closed. These check that the
file then holds what the SDK's file would, and that a failed footer step leaves
a readable file.
"""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import viz.rrd
from swarmloc.errors import ConfigError, SwarmlocError
from viz import SwarmRecorder
from viz.rrd import summarize_rrd, verify_rrd, write_footer

ROUNDS = 6
_UUID = re.compile(r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}")


def _layout(entities: frozenset[str]) -> list[str]:
    """Blueprint entity paths with their random view/container ids taken out."""
    return sorted(_UUID.sub("ID", e) for e in entities)


def _record(path: Path, swarm, **options) -> None:
    """Rounds flushed one by one, so each round is its own chunks (as in a live run)."""
    with SwarmRecorder(rrd_path=path, num_uavs=len(swarm.truth), recording_id="footer-test", **options) as rec:
        for k in range(ROUNDS):
            est = swarm.estimate + 0.1 * k
            rec.log_round(
                k,
                0.5 * k,
                estimate=est,
                clusters=swarm.clusters,
                public_nodes=swarm.public_nodes,
                truth=swarm.truth,
                tracks=est,
                ranges=swarm.ranges,
                metrics={"rmse_raw_m": 2.0 - 0.1 * k, "links_received": 60 + k},
            )
            rec.log_event(k, f"round {k}", level="info", sim_time_s=0.5 * k)
            rec.flush()


def test_footer_at_close_holds_what_the_sdks_footer_file_holds(tmp_path: Path, swarm) -> None:
    paths = {mode: tmp_path / f"{mode}.rrd" for mode in ("close", "sdk", "none")}
    for mode, path in paths.items():
        _record(path, swarm, rrd_footer=mode)
    verify_rrd(paths["close"])
    verify_rrd(paths["sdk"])
    with pytest.raises(SwarmlocError, match="footer"):
        verify_rrd(paths["none"])
    verify_rrd(paths["none"], check_footers=False)

    close, sdk, none = (summarize_rrd(paths[m]) for m in ("close", "sdk", "none"))
    assert close.entities == sdk.entities == none.entities
    assert close.rows == sdk.rows == none.rows
    assert _layout(close.blueprint_entities) == _layout(sdk.blueprint_entities)
    assert close.blueprint_entities, "default blueprint missing from the file"
    assert close.rows["world/estimate"] == ROUNDS
    assert close.rows["events"] == ROUNDS
    # the footer step compacts the per-round chunks: the file shrinks, no temp file stays
    assert paths["close"].stat().st_size < paths["none"].stat().st_size
    assert sorted(p.name for p in tmp_path.iterdir()) == ["close.rrd", "none.rrd", "sdk.rrd"]


@pytest.mark.parametrize("bad", ["later", "", None, True])
def test_rrd_footer_must_be_a_known_mode(tmp_path: Path, bad) -> None:
    with pytest.raises(ConfigError, match=r"SwarmRecorder.rrd_footer must be one of \['close', 'sdk', 'none'\]; got"):
        SwarmRecorder(rrd_path=tmp_path / "x.rrd", rrd_footer=bad)
    assert not (tmp_path / "x.rrd").exists()


def test_write_footer_leaves_a_file_it_cannot_read_as_it_was(tmp_path: Path) -> None:
    path = tmp_path / "garbage.rrd"
    path.write_bytes(b"not a recording at all" * 100)
    with pytest.raises(SwarmlocError, match=r"could not add the footer to .*garbage\.rrd"):
        write_footer(path)
    assert path.read_bytes() == b"not a recording at all" * 100
    assert [p.name for p in tmp_path.iterdir()] == ["garbage.rrd"]


def test_without_the_rerun_cli_the_file_stays_readable_and_a_warning_says_so(
    tmp_path: Path, swarm, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "nocli.rrd"
    monkeypatch.setattr(viz.rrd, "rerun_executable", lambda: None)
    with caplog.at_level(logging.WARNING, logger="viz.recording"):
        _record(path, swarm)
    assert any("`rerun` CLI was not found" in r.getMessage() for r in caplog.records)
    monkeypatch.undo()  # the checks below need the CLI
    with pytest.raises(SwarmlocError, match="footer"):
        verify_rrd(path)
    verify_rrd(path, check_footers=False)
    assert summarize_rrd(path).rows["world/estimate"] == ROUNDS


def test_memory_bench_child_reports_a_complete_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from viz.bench import memory_child

    path = tmp_path / "memory.rrd"
    memory_child("close", 20, str(path))  # in process: the bench runs it in a fresh one
    m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(m) == {"first_mb", "last_mb", "close_s", "file_mb"}
    assert m["first_mb"] > 0 and m["last_mb"] >= 0.5 * m["first_mb"]
    assert m["file_mb"] == pytest.approx(path.stat().st_size / 1e6)
    verify_rrd(path)
    assert summarize_rrd(path).rows["world/estimate"] == 20


def test_a_killed_footer_steps_leftover_is_removed_by_the_next(tmp_path: Path, swarm) -> None:
    path = tmp_path / "again.rrd"
    _record(path, swarm, rrd_footer="none")
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(gone.stdout)  # a process that has exited
    stale = tmp_path / f".again.rrd.footer-{dead_pid}.rrd"
    live = tmp_path / f".again.rrd.footer-{os.getppid()}.rrd"  # a running process's: not ours to delete
    other = tmp_path / f".other.rrd.footer-{dead_pid}.rrd"  # another recording's
    for p in (stale, live, other):
        p.write_bytes(b"half a file")
    write_footer(path)
    verify_rrd(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["again.rrd", live.name, other.name])
