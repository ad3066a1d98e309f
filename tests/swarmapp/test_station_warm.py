"""The station's warm rounds (issue 18): warm after the tracks move, cold when told, fallback when wrong."""

from __future__ import annotations

import dataclasses

import numpy as np

from localization.synthetic import box_swarm, knn_graph, measured_ranges
from mavlink_bridge.assembler import AssembledRound
from scenarios.model import load_scenario
from swarmapp.station.processor import RoundProcessor

SIGMA = 0.4


def _scenario(*, warm: bool = True):
    sc = load_scenario("flat-knn")
    loc = dataclasses.replace(sc.localization, range_sigma_m=SIGMA, warm=warm)
    # the rounds below are snapshots (every link at the round's start)
    return dataclasses.replace(sc, localization=loc, ranging=dataclasses.replace(sc.ranging, timing="snapshot"))


def _assembled(r: int, truth: np.ndarray, rng: np.random.Generator, t: float | None = None) -> AssembledRound:
    ranges = measured_ranges(truth, knn_graph(truth, 12), sigma_m=SIGMA, rng=rng)
    return AssembledRound.from_ranges(r, ranges, truth_positions=truth, sim_time_s=float(r) if t is None else t)


def _swarm(rng: np.random.Generator, n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    p = box_swarm(n, size_m=(600.0, 600.0, 300.0), rng=rng)
    heading = rng.uniform(0, 2 * np.pi, n)
    return p, 8.0 * np.column_stack([np.cos(heading), np.sin(heading), np.zeros(n)])


def test_rounds_after_the_tracks_move_go_warm(rng: np.random.Generator) -> None:
    p, v = _swarm(rng)
    proc = RoundProcessor(_scenario())
    outs = [proc.process(_assembled(r, p + v * r, rng)) for r in range(6)]
    # round 0 opens the tracks; a second later no UAV can be more than 10.5 m from them
    # (WARM_REACH_M): round 1 starts warm from their positions, later rounds from the motion
    assert [o.path for o in outs] == ["cold", "warm", "warm", "warm", "warm", "warm"]
    assert proc.summary.paths["warm"] == 5 and proc.summary.paths["fallback"] == 0
    assert "warm" in outs[-1].progress_line() and "localize.warm" in outs[-1].latency_s
    for o in outs[1:]:  # the warm maps are as good as the bound says
        assert o.localized >= 36 and o.rmse_raw_m < 1.5 * o.crlb_m


def test_tracks_without_velocities_wait_when_the_uavs_may_have_gone_far(rng: np.random.Generator) -> None:
    p, v = _swarm(rng)
    proc = RoundProcessor(_scenario())
    # rounds 3 s apart: 31.5 m at the scenario's speed, beyond WARM_REACH_M — round 1 is cold,
    # and round 2 (velocities known) warm
    outs = [proc.process(_assembled(r, p + v * 3.0 * r, rng, t=3.0 * r)) for r in range(3)]
    assert [o.path for o in outs] == ["cold", "cold", "warm"]


def test_warm_false_keeps_every_round_cold(rng: np.random.Generator) -> None:
    p, v = _swarm(rng)
    proc = RoundProcessor(_scenario(warm=False))
    outs = [proc.process(_assembled(r, p + v * r, rng)) for r in range(4)]
    assert {o.path for o in outs} == {"cold"} and proc.summary.paths["warm"] == 0
    assert all("localize.cold" in o.latency_s for o in outs)


def test_a_swarm_that_is_not_where_its_tracks_say_falls_back(rng: np.random.Generator) -> None:
    p, v = _swarm(rng)
    proc = RoundProcessor(_scenario())
    for r in range(3):
        proc.process(_assembled(r, p + v * r, rng))
    elsewhere, _ = _swarm(rng)  # the same ids, a different swarm: the prediction is wrong everywhere
    out = proc.process(_assembled(3, elsewhere, rng))
    assert out.path.startswith("fallback: ") and len(out.path) > len("fallback: ")
    assert proc.summary.paths["fallback"] == 1 and sum(proc.summary.paths["reasons"].values()) == 1
    assert any("fell back to cold" in e for e in proc.summary.events)
    assert out.localized >= 36 and out.rmse_raw_m < 1.5 * out.crlb_m  # the cold map was used
