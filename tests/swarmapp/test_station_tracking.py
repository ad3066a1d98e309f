"""The station's tracks take each UAV's map covariance as its measurement noise R (issue 18).

A flat swarm's maps are weak in the vertical, more so at its edges: with one R for
every UAV (``[tracking] meas_std_m``) those UAVs' good measurements fell outside the
innovation gate (~45 of 1000 a round in swarm-1000), their tracks coasted, and each
took the tracker's slow per-track path.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from localization.synthetic import box_swarm, knn_graph, measured_ranges
from mavlink_bridge.assembler import AssembledRound
from scenarios.model import load_scenario
from swarmapp.station.processor import RoundProcessor

SIGMA = 0.5


def _processor() -> RoundProcessor:
    sc = load_scenario("flat-knn")  # [tracking] meas_std_m = 1.2 m
    loc = dataclasses.replace(sc.localization, range_sigma_m=SIGMA)
    sc = dataclasses.replace(sc, localization=loc, ranging=dataclasses.replace(sc.ranging, timing="snapshot"))
    return RoundProcessor(sc)


def test_a_flat_swarms_tracks_carry_each_uavs_map_noise(rng: np.random.Generator) -> None:
    n = 60
    p = box_swarm(n, size_m=(1200.0, 1200.0, 100.0), rng=rng)
    v = rng.normal(0.0, 3.0, (n, 3)) * [1.0, 1.0, 0.0]
    graph = knn_graph(p, 14)
    proc = _processor()
    gated = []
    for r in range(6):
        truth = p + v * r
        ranges = measured_ranges(truth, graph, sigma_m=SIGMA, rng=rng)
        out = proc.process(AssembledRound.from_ranges(r, ranges, truth_positions=truth, sim_time_s=float(r)))
        assert out.status == "ok" and out.localized == n
        lat = out.latency_s  # the round's CPU time beside its wall-clock total, and its stages'
        assert lat["cpu"] > 0.0 and lat["cpu_localize"] > 0.0
        assert lat["cpu_localize"] + lat["cpu_track"] + lat["cpu_record"] <= lat["cpu"] + 1e-9
        gated.append(sum(t.rejected > 0 for t in proc.tracker._tracks.values()))
        last = out
    # honest noise: a good map's measurements pass the 4-sigma gate (~0.1 % each fails)
    assert sum(gated) <= 3, gated
    # the tracks' std follows the map's per-UAV covariance (the weak edges wider), not one R
    std = proc.tracker.position_std_m[:n]
    lo, hi = np.percentile(std, [10, 90])
    assert hi > 1.3 * lo, (lo, hi)  # one R for all: 0.88 and 0.90 m
    assert last.rmse_track_m < 1.5 * last.crlb_m
