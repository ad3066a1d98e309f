"""The station and the localizer's verdicts: counts, headline RMSE, tracks, the prior."""

from __future__ import annotations

import numpy as np

from localization.synthetic import noisy_ranges, random_swarm
from localization.verify import resolve_with_prior
from mavlink_bridge.assembler import AssembledRound
from scenarios.model import load_scenario
from swarmapp.station.processor import RoundProcessor

SCENARIO = load_scenario("tiny")
PERIOD = SCENARIO.rounds.period_s


def _assembled(r: int, ranges: np.ndarray, truth: np.ndarray) -> AssembledRound:
    return AssembledRound.from_ranges(r, ranges, truth_positions=truth, sim_time_s=r * PERIOD)


def _on_three_links(ranges: np.ndarray, uav: int) -> np.ndarray:
    out = ranges.copy()
    keep = np.zeros(len(out), dtype=bool)
    keep[[0, 1, 2, uav]] = True
    out[uav, ~keep] = out[~keep, uav] = np.inf
    return out


def test_an_ambiguous_uav_is_counted_and_kept_out_of_the_headline(rng: np.random.Generator) -> None:
    truth = random_swarm(12, side_m=300.0, rng=rng)
    ranges = _on_three_links(noisy_ranges(truth, sigma_m=0.3, retention=1.0, rng=rng), 11)
    proc = RoundProcessor(SCENARIO)
    out = proc.process(_assembled(0, ranges, truth))
    assert (out.localized, out.ambiguous, out.unplaced) == (11, 1, 0)
    assert "loc   11 amb   1" in out.progress_line()
    assert any("not uniquely determined" in e for e in proc.summary.events)
    # the headline RMSE is that of the 11 localized UAVs, at their bound
    assert out.rmse_raw_m < 3 * out.crlb_m


def test_the_tracks_prediction_settles_a_mirror_twin(rng: np.random.Generator) -> None:
    truth = random_swarm(12, side_m=300.0, rng=rng)
    proc = RoundProcessor(SCENARIO)
    for r in range(4):  # tracks of every UAV from complete rounds
        proc.process(_assembled(r, noisy_ranges(truth, sigma_m=0.3, retention=1.0, rng=rng), truth))
    ranges = _on_three_links(noisy_ranges(truth, sigma_m=0.3, retention=1.0, rng=rng), 11)
    out = proc.process(_assembled(4, ranges, truth))
    assert out.ambiguous == 1 and out.resolved_by_track == 1
    assert any("settled by the tracks' prediction" in e for e in proc.summary.events)
    # and the track of UAV 11 follows the right one of the two candidates
    assert out.rmse_track_m < 1.0


def test_resolve_with_prior_takes_the_candidate_the_prior_supports() -> None:
    nb = np.array([[100.0, 0, 0], [0, 100, 0], [-100, 0, 0]])
    node = np.array([10.0, 5.0, 60.0])
    pos = np.vstack([nb, node, [0.0, 0.0, -80.0]])
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    d[3, 4] = d[4, 3] = np.inf  # UAV 3 on links to 0, 1, 2 only
    sigma = np.ones_like(d)
    twins = np.array([False, False, False, True, False])
    wrong = pos.copy()
    wrong[3] = node * [1, 1, -1]  # its mirror through the plane z = 0
    prior = np.full_like(pos, np.nan)
    prior[3] = node + 0.5
    fixed, resolved = resolve_with_prior(wrong, twins, d, sigma, prior, np.full(5, 1.0))
    assert resolved[3] and np.linalg.norm(fixed[3] - node) < 1e-3
    # a prior between the two says nothing
    prior[3] = [10.0, 5.0, 0.0]
    _, resolved = resolve_with_prior(wrong, twins, d, sigma, prior, np.full(5, 1.0))
    assert not resolved.any()
