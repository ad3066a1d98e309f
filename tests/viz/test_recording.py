"""A real .rrd written by SwarmRecorder, read back through the rerun CLI."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from swarmloc.errors import ConfigError, RangeMatrixError, SwarmlocError
from viz import SwarmRecorder
from viz.rrd import blueprint_components, entity_timelines, summarize_rrd, verify_rrd

WORLD = {
    "world/estimate",
    "world/estimate/public",
    "world/truth",
    "world/tracks",
    "world/error",
    "world/links",
}


def _two_rounds(path: Path, swarm, **options) -> None:
    with SwarmRecorder(rrd_path=path, num_uavs=len(swarm.truth), **options) as rec:
        for k in range(2):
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
                metrics={
                    "rmse_raw_m": 2.0 - k,
                    "rmse_tracked_m": 1.5 - k,
                    "crlb_m": 0.4,
                    "links_received": 60 + k,
                    "packet_loss": 0.01,
                    "rejected_packets": k,
                    "latency/localize_s": 0.02,
                },
            )
            rec.log_event(k, f"round {k}: graph not rigid", level="warning", sim_time_s=0.5 * k)


def test_two_round_recording_verifies_and_holds_the_entity_tree(tmp_path: Path, swarm) -> None:
    path = tmp_path / "sub" / "run.rrd"
    _two_rounds(path, swarm, scene_bounds_m=([0, 0, 0], [200, 200, 200]))
    verify_rrd(path)
    summary = summarize_rrd(path)
    assert WORLD <= set(summary.entities)
    for metric in [
        "metrics/accuracy/rmse_raw_m",
        "metrics/accuracy/rmse_tracked_m",
        "metrics/accuracy/crlb_m",
        "metrics/residuals/range_residual_rms_m",
        "metrics/network/links_received",
        "metrics/fractions/packet_loss",
        "metrics/network/rejected_packets",
        "metrics/latency/localize_s",
    ]:
        assert {"Scalars:scalars", "SeriesLines:names"} <= summary.entities[metric], metric
    assert {"TextLog:text", "TextLog:level"} <= summary.entities["events"]
    assert "AnnotationContext:context" in summary.entities["world"]
    assert {"Points3D:positions", "Points3D:class_ids", "Points3D:labels"} <= summary.entities[
        "world/estimate"
    ]
    assert "LineStrips3D:colors" in summary.entities["world/links"]
    assert "Arrows3D:vectors" in summary.entities["world/error"]
    # one row per round for per-round entities (static rows live elsewhere);
    # a track step needs two rounds
    for entity in WORLD - {"world/tracks"}:
        assert summary.rows[entity] == 2, entity
    assert summary.rows["world/tracks"] == 1
    # static style + 2 values
    assert summary.rows["metrics/accuracy/rmse_raw_m"] == 3
    # 2 events; the static legend apart (a static row would hide them in the viewer)
    assert summary.rows["events"] == 2
    assert summary.rows["events/legend"] == 1
    assert {"round", "sim_time"} <= entity_timelines(path, "world/estimate")
    assert summary.blueprint_entities, "default blueprint missing from the file"


def test_exception_inside_with_block_still_leaves_a_valid_recording(tmp_path: Path, swarm) -> None:
    path = tmp_path / "boom.rrd"
    with pytest.raises(RuntimeError, match="boom"):
        with SwarmRecorder(rrd_path=path) as rec:
            rec.log_round(0, 0.0, estimate=swarm.estimate, truth=swarm.truth)
            raise RuntimeError("boom")
    assert rec.closed
    verify_rrd(path)
    summary = summarize_rrd(path)
    assert summary.rows["world/estimate"] == 1
    # the interruption note
    assert summary.rows["events"] == 1


def test_entity_without_data_this_round_is_cleared_not_left_stale(tmp_path: Path, swarm) -> None:
    path = tmp_path / "clear.rrd"
    with SwarmRecorder(rrd_path=path) as rec:
        rec.log_round(0, 0.0, estimate=swarm.estimate, truth=swarm.truth, ranges=swarm.ranges)
        rec.log_round(1, 1.0, estimate=swarm.estimate)
        rec.log_round(2, 2.0, estimate=swarm.estimate)
    summary = summarize_rrd(path)
    for entity in ["world/links", "world/truth", "world/error"]:
        assert "Clear:is_recursive" in summary.entities[entity], entity
        assert summary.rows[entity] == 2, entity  # data once, cleared once
    assert "world/tracks" not in summary.entities


def test_logging_after_close_is_ignored(tmp_path: Path, swarm) -> None:
    path = tmp_path / "late.rrd"
    rec = SwarmRecorder(rrd_path=path)
    rec.log_round(0, 0.0, estimate=swarm.estimate)
    rec.close()
    rec.close()  # idempotent
    rec.log_round(1, 1.0, estimate=swarm.estimate)
    rec.log_event(1, "late")
    verify_rrd(path)
    assert summarize_rrd(path).rows["world/estimate"] == 1


def test_options_are_validated(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="rrd_path, spawn=True or serve=True"):
        SwarmRecorder(rrd_path=None)
    with pytest.raises(ConfigError, match="max_links"):
        SwarmRecorder(rrd_path=tmp_path / "x.rrd", max_links=0)
    with pytest.raises(ConfigError, match="uav_labels"):
        SwarmRecorder(rrd_path=tmp_path / "x.rrd", num_uavs=3, uav_labels=["a"])


def test_bad_round_inputs_raise_project_errors(tmp_path: Path, swarm) -> None:
    with SwarmRecorder(rrd_path=tmp_path / "bad.rrd", num_uavs=len(swarm.truth)) as rec:
        with pytest.raises(SwarmlocError, match=r"estimate must have shape \(10, 3\)"):
            rec.log_round(0, 0.0, estimate=swarm.estimate[:5])
        with pytest.raises(RangeMatrixError, match="ranges must have shape"):
            rec.log_round(0, 0.0, estimate=swarm.estimate, ranges=swarm.ranges[:3])
        with pytest.raises(SwarmlocError, match=r"clusters\[0\] must hold indices"):
            rec.log_round(0, 0.0, estimate=swarm.estimate, clusters=[np.array([0, 99])])
        with pytest.raises(SwarmlocError, match="round_idx"):
            rec.log_round(-1, 0.0, estimate=swarm.estimate)
        with pytest.raises(SwarmlocError, match="level must be one of"):
            rec.log_event(0, "x", level="loud")
    verify_rrd(tmp_path / "bad.rrd")


def test_event_without_sim_time_does_not_inherit_the_last_rounds_time(
    tmp_path: Path, swarm
) -> None:
    path = tmp_path / "events.rrd"
    with SwarmRecorder(rrd_path=path) as rec:
        rec.log_round(0, 5.0, estimate=swarm.estimate)
        rec.log_event(0, "uav3 silent for 3 rounds")
    assert entity_timelines(path, "events") == {"log_time", "round"}
    assert {"round", "sim_time"} <= entity_timelines(path, "world/estimate")


def test_the_clock_estimate_is_recorded_with_its_row_in_the_layout(tmp_path: Path, swarm) -> None:
    """log_clocks (issue 15): σ and error series, each UAV's clock as bars, and their row
    in the layout of a recorder opened with ``clocks=True``."""
    path = tmp_path / "clocks.rrd"
    n = len(swarm.truth)
    with SwarmRecorder(rrd_path=path, num_uavs=n, clocks=True) as rec:
        for k in range(3):
            rec.log_round(k, 0.5 * k, estimate=swarm.estimate, truth=swarm.truth)
            rec.log_clocks(
                k, 0.5 * k, offsets_s=np.linspace(-1e-6, 1e-6, n), skews=np.linspace(-1e-6, 1e-6, n),
                offset_std_ns=0.3 / (k + 1), skew_std_ppm=0.1 / (k + 1), pairs=40,
                offset_error_ns=0.25 / (k + 1) if k else None, skew_error_ppm=math.nan,
            )
        with pytest.raises(SwarmlocError, match="log_clocks offsets_s and skews must be two"):
            rec.log_clocks(3, 1.5, offsets_s=np.zeros(n), skews=np.zeros(n - 1), offset_std_ns=0.1,
                           skew_std_ppm=0.1, pairs=1)
    verify_rrd(path)
    summary = summarize_rrd(path)
    for entity, rows in (("clocks/offset_ns/std", 4), ("clocks/skew_ppm/std", 4), ("clocks/offset_ns/error", 3),
                         ("clocks/pairs", 3)):
        assert "Scalars:scalars" in summary.entities[entity] and summary.rows[entity] == rows, entity
    assert summary.rows["clocks/skew_ppm/error"] == 1  # its style only: NaN is not drawn
    assert summary.rows["clocks/uavs/offset_ns"] == summary.rows["clocks/uavs/skew_ppm"] == 3
    assert "BarChart:values" in summary.entities["clocks/uavs/offset_ns"]
    origins = {v.get("ViewBlueprint:space_origin") for v in blueprint_components(path).values()}
    assert {"clocks/offset_ns", "clocks/skew_ppm", "clocks/uavs/offset_ns"} <= origins


def test_without_clocks_the_layout_has_no_clock_row(tmp_path: Path, swarm) -> None:
    path = tmp_path / "ideal.rrd"
    with SwarmRecorder(rrd_path=path, num_uavs=len(swarm.truth)) as rec:
        rec.log_round(0, 0.0, estimate=swarm.estimate, truth=swarm.truth)
    origins = {v.get("ViewBlueprint:space_origin") for v in blueprint_components(path).values()}
    assert "world" in origins and not {o for o in origins if o and o.startswith("clocks")}
