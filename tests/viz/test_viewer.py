"""What a person sees: the default blueprint and the swarm view, read back from a real .rrd."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from swarmloc.errors import ConfigError, SwarmlocError
from viz import SwarmRecorder, paths
from viz.recording import covariance_ellipsoids
from viz.rrd import blueprint_components, entity_timelines, summarize_rrd, verify_rrd

# the station's metric keys (swarmapp.station.processor._record), one plot per unit
STATION_METRICS = {
    "accuracy/rmse_raw_m": 0.2,
    "accuracy/rmse_tracked_m": 0.13,
    "accuracy/crlb_m": 0.19,
    "network/links_received": 60.0,
    "network/rejected_packets": 0.0,
    "fractions/localized_fraction": 0.9,
    "fractions/ambiguous_fraction": 0.1,
    "fractions/packet_loss": 0.0,
    "latency/localize_ms": 60.0,
    "latency/total_ms": 90.0,
    "stages/refine_ms": 30.0,
}
PLOTTED = ("accuracy", "latency", "residuals", "network", "fractions")


def _cov(num: int, rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(0.0, 0.5, (num, 3, 3))
    return a @ a.transpose(0, 2, 1) + 0.01 * np.eye(3)


def _record(path: Path, swarm, rounds: int = 2, **options) -> None:
    num = len(swarm.truth)
    status = np.array(["unique"] * num, dtype=object)
    status[1], status[2] = "unplaced", "ambiguous"
    where = swarm.truth.copy()  # the unplaced UAV marked at its truth
    cov = _cov(num, np.random.default_rng(1))
    cov[1] = np.nan
    with SwarmRecorder(rrd_path=path, num_uavs=num, **options) as rec:
        for k in range(rounds):
            est = swarm.estimate + 0.5 * k
            rec.log_round(
                k,
                0.5 * k,
                estimate=est,
                clusters=swarm.clusters,
                public_nodes=swarm.public_nodes,
                truth=swarm.truth,
                tracks=est,
                ranges=swarm.ranges,
                metrics=STATION_METRICS,
                status=status,
                status_positions=where,
                position_cov=cov,
            )
            rec.log_event(k, f"round {k}: 8/10 localized", level="info")


def _views(bp: dict[str, dict[str, str]]) -> dict[str, tuple[str, dict[str, str]]]:
    """View id → (origin, its components) of the blueprint's views."""
    return {
        e: (c["ViewBlueprint:space_origin"], c)
        for e, c in bp.items()
        if re.fullmatch(r"view/[0-9a-f-]+", e) and "ViewBlueprint:space_origin" in c
    }


def test_the_rrd_blueprint_shows_every_view_with_data_and_hides_the_links(tmp_path: Path, swarm) -> None:
    path = tmp_path / "bp.rrd"
    _record(path, swarm, error_scale=20.0)
    verify_rrd(path)
    bp = blueprint_components(path)
    views = _views(bp)
    origins = {origin: c for origin, c in views.values()}
    assert set(origins) == {paths.WORLD, paths.EVENTS, *(f"{paths.METRICS}/{g}" for g in PLOTTED)}
    assert origins[paths.WORLD]["ViewBlueprint:class_identifier"] == "3D"
    assert origins[paths.EVENTS]["ViewBlueprint:class_identifier"] == "TextLog"
    assert "×20" in origins[paths.WORLD]["ViewBlueprint:display_name"]
    # every view is visible by default ...
    assert all(c.get("ViewBlueprint:visible", "true") == "true" for _, c in views.values())
    # ... and none is empty: each origin holds recorded data
    entities = set(summarize_rrd(path).entities)
    for origin in origins:
        assert any(e == origin or e.startswith(origin + "/") for e in entities), origin
    # the links are recorded but hidden in the swarm view; the tracks show a trail
    assert "world/links" in entities
    (world_view,) = [v for v, (o, _) in views.items() if o == paths.WORLD]
    links = bp[f"{world_view}/ViewContents/overrides/world/links/visualizers"]
    assert links["EntityBehavior:visible"] == "false"
    trail = bp[f"{world_view}/ViewContents/overrides/world/tracks/visualizers"]
    assert any("VisibleTimeRanges" in k for k in trail), trail
    # no legend inside a plot: the titles name the colours
    for view, (origin, _) in views.items():
        if origin.startswith(paths.METRICS):
            assert bp[f"{view}/PlotLegend"]["PlotLegend:visible"] == "false", origin
    assert bp["time_panel"]["TimePanelBlueprint:timeline"] == "round"


def test_swarm_view_entities_status_uncertainty_and_trails(tmp_path: Path, swarm) -> None:
    path = tmp_path / "world.rrd"
    _record(path, swarm, rounds=3)
    s = summarize_rrd(path)
    assert {"Points3D:positions", "Points3D:colors", "Points3D:labels"} <= s.entities["world/status"]
    assert {"Ellipsoids3D:half_sizes", "Ellipsoids3D:quaternions", "Ellipsoids3D:centers"} <= s.entities[
        "world/uncertainty"
    ]
    assert s.rows["world/status"] == 3 and s.rows["world/uncertainty"] == 3
    assert s.rows["world/tracks"] == 2  # a step per round after the first
    assert "LineStrips3D:strips" in s.entities["world/tracks"]
    assert "world/axes" not in s.entities and "world/anchors" not in s.entities
    assert s.rows["events/legend"] == 1 and s.rows["events"] == 3
    # links are logged by the recorder's worker thread: every round's, at its own time
    assert s.rows["world/links"] == 3 and s.rows["metrics/residuals/range_residual_rms_m"] == 1 + 3
    assert {"round", "sim_time"} <= entity_timelines(path, "world/links")


def test_a_ned_frame_draws_its_axes_and_anchors(tmp_path: Path, swarm) -> None:
    path = tmp_path / "ned.rrd"
    with SwarmRecorder(rrd_path=path, frame="ned") as rec:
        for k in range(2):
            rec.log_round(k, float(k), estimate=swarm.estimate, anchors=swarm.truth[:4])
    verify_rrd(path)
    s = summarize_rrd(path)
    assert {"Arrows3D:vectors", "Arrows3D:labels"} <= s.entities["world/axes"]
    assert s.rows["world/axes"] == 1  # static, once
    assert s.rows["world/anchors"] == 2
    assert "ViewCoordinates:xyz" in s.entities["world"]


def test_bad_viewer_inputs_say_what_is_wrong(tmp_path: Path, swarm) -> None:
    with pytest.raises(ConfigError, match=r"frame must be one of \['relative', 'ned'\]; got 'enu'"):
        SwarmRecorder(rrd_path=tmp_path / "x.rrd", frame="enu")
    with pytest.raises(ConfigError, match="error_scale"):
        SwarmRecorder(rrd_path=tmp_path / "x.rrd", error_scale=0.5)
    num = len(swarm.truth)
    with SwarmRecorder(rrd_path=tmp_path / "bad.rrd", num_uavs=num) as rec:
        with pytest.raises(SwarmlocError, match=r"status must hold .*'lost'"):
            rec.log_round(0, 0.0, estimate=swarm.estimate, status=["lost"] * num)
        with pytest.raises(SwarmlocError, match=r"status must have shape \(10,\)"):
            rec.log_round(0, 0.0, estimate=swarm.estimate, status=["unique"] * 3)
        with pytest.raises(SwarmlocError, match=r"position_cov must have shape \(10, 3, 3\)"):
            rec.log_round(0, 0.0, estimate=swarm.estimate, position_cov=np.zeros((num, 3)))
    verify_rrd(tmp_path / "bad.rrd")


def test_ellipsoid_axes_and_rotation_reproduce_the_covariance() -> None:
    rot = Rotation.from_euler("zyx", [30.0, -20.0, 75.0], degrees=True).as_matrix()
    cov = np.stack([rot @ np.diag([1.0, 4.0, 9.0]) @ rot.T, np.full((3, 3), np.nan), np.diag([0.25, 0.0, 1.0])])
    keep, half, quat = covariance_ellipsoids(cov)
    np.testing.assert_array_equal(keep, [True, False, True])
    np.testing.assert_allclose(half[0], [3.0, 6.0, 9.0], rtol=1e-12)  # 3σ: 3 × √eigenvalue
    np.testing.assert_allclose(half[1], [0.0, 1.5, 3.0], atol=1e-12)
    for h, q, c in zip(half, quat, cov[keep], strict=True):
        r = Rotation.from_quat(q).as_matrix()  # xyzw, a proper rotation
        np.testing.assert_allclose(r @ np.diag((h / 3.0) ** 2) @ r.T, c, atol=1e-12)


def test_a_1000_uav_round_is_a_handful_of_batched_entities_within_its_size_budget(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    num, rounds = 1000, 3
    truth = rng.uniform(0.0, 1000.0, (num, 3))
    dist = np.linalg.norm(truth[:, None] - truth[None], axis=2)
    ranges = np.where(rng.random(dist.shape) < 0.5, dist + rng.normal(0.0, 0.4, dist.shape), np.inf)
    np.fill_diagonal(ranges, 0.0)
    clusters = [np.arange(s, min(num, s + 10)) for s in range(0, num, 8)]
    status = np.where(rng.random(num) < 0.05, "ambiguous", "unique")
    cov = _cov(num, rng)
    path = tmp_path / "large.rrd"
    with SwarmRecorder(rrd_path=path, num_uavs=num, error_scale=50.0) as rec:
        for k in range(rounds):
            est = truth + rng.normal(0.0, 0.3, truth.shape)
            rec.log_round(
                k, 0.5 * k, estimate=est, clusters=clusters, public_nodes=[c[:2] for c in clusters[1:]],
                truth=truth, tracks=est, ranges=ranges, metrics=STATION_METRICS, status=status,
                position_cov=cov,
            )
    verify_rrd(path)
    s = summarize_rrd(path)
    world = {e for e in s.entities if e.startswith("world/")}
    # one entity per kind, never one per UAV
    assert world <= {
        paths.WORLD_ESTIMATE, paths.WORLD_PUBLIC, paths.WORLD_TRUTH, paths.WORLD_ERROR, paths.WORLD_TRACKS,
        paths.WORLD_LINKS, paths.WORLD_STATUS, paths.WORLD_UNCERTAINTY,
    }, sorted(world)
    assert len(s.entities) < 40, sorted(s.entities)
    # each round's data is O(L) (trails are a visible time range, not a re-sent history);
    # 1000 UAVs x (estimate, truth, error, step, ellipsoid, labels) + 5000 drawn links
    assert path.stat().st_size / rounds < 400 * 1024, path.stat().st_size
