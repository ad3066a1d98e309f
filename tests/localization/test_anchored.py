"""The anchored problem: NED from ranges with fixed anchors and baro altitudes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from localization import localize
from localization.anchored import Anchors, check_anchors
from localization.crlb import anchored_covariance, fisher_information
from localization.metrics import nees
from localization.synthetic import noisy_ranges, random_swarm, true_ranges
from swarmloc.errors import ConfigError

DATA = Path(__file__).parent / "data"
BEACONS = np.array([[0.0, 0.0, 0.0], [800.0, 0.0, 2.0], [0.0, 800.0, -1.0], [800.0, 800.0, 3.0]])


def _swarm(rng: np.random.Generator, n: int = 30) -> np.ndarray:
    """UAVs in NED above the beacons (z down: negative), beacons appended last."""
    uav = random_swarm(n, side_m=800.0, rng=rng)
    uav[:, 2] = -uav[:, 2] - 50.0
    return np.vstack([uav, BEACONS])


def _anchors(n_uav: int, above: bool = True) -> Anchors:
    return Anchors(ids=np.arange(n_uav, n_uav + len(BEACONS)), positions=BEACONS, above=above)


def test_noiseless_anchored_map_is_the_truth_in_ned(rng):
    truth = _swarm(rng)
    res = localize(true_ranges(truth), range_sigma=0.1, anchors=_anchors(30))
    assert res.frame == "ned"
    assert res.localized.all()
    # no alignment: the estimate is compared with the truth directly
    np.testing.assert_allclose(res.positions, truth, atol=1e-4)
    np.testing.assert_array_equal(res.position_cov[30:], 0.0)


def test_ground_rule_picks_the_image_above_the_anchors(rng):
    truth = _swarm(rng)
    d = true_ranges(truth)
    # the beacons are nearly coplanar: without the ground rule the frame has a mirror twin
    res = localize(d, range_sigma=0.1, anchors=_anchors(30, above=True))
    assert (res.positions[:30, 2] < 0).all()
    np.testing.assert_allclose(res.positions, truth, atol=1e-4)


def test_without_anchors_the_result_says_relative(rng):
    truth = _swarm(rng)
    res = localize(true_ranges(truth), range_sigma=0.1)
    assert res.frame == "relative"


@pytest.mark.parametrize(
    ("positions", "above", "match"),
    [
        (BEACONS[:3], False, r"anchors must be >= 4 \(not coplanar\) anchors; got 3 anchor\(s\)"),
        (BEACONS[:2], True, r">= 3 \(not collinear.*got 2 anchor"),
        (BEACONS, False, r"not coplanar.*got coplanar anchors"),
        (np.vstack([BEACONS, BEACONS[:1] + 0.1]), True, r"at least 1 m apart; got anchors 0 and 4"),
        (np.array([[0.0, 0, 0], [100, 0, 0], [200, 0, 0], [300, 0, 0]]), True, "collinear anchors"),
    ],
)
def test_degenerate_anchors_are_one_precise_error(positions, above, match):
    with pytest.raises(ConfigError, match=match):
        check_anchors(positions, above=above)


def test_four_anchors_off_a_plane_need_no_ground_rule():
    tilted = BEACONS.copy()
    tilted[3, 2] = -300.0
    check_anchors(tilted, above=False)


def test_anchored_covariance_without_altitudes_is_the_inverse_of_the_free_block(rng):
    truth = _swarm(rng, n=12)
    measured = np.isfinite(noisy_ranges(truth, sigma_m=0.0, retention=0.7, rng=rng))
    fixed = np.zeros(len(truth), dtype=bool)
    fixed[12:] = True
    cov = anchored_covariance(truth, measured, 0.5, fixed=fixed)
    j = fisher_information(truth, measured, 0.5)
    free = np.repeat(~fixed, 3)
    inv = np.linalg.inv(j[np.ix_(free, free)]).reshape(12, 3, 12, 3)
    np.testing.assert_allclose(cov[:12], inv[np.arange(12), :, np.arange(12), :], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(cov[12:], 0.0)


def test_altitudes_add_information_only_vertically(rng):
    truth = _swarm(rng, n=12)
    measured = np.isfinite(true_ranges(truth))
    fixed = np.zeros(len(truth), dtype=bool)
    fixed[12:] = True
    plain = anchored_covariance(truth, measured, 0.5, fixed=fixed)
    baro = anchored_covariance(truth, measured, 0.5, fixed=fixed, altitude_sigma=0.5)
    assert (baro[:12, 2, 2] < plain[:12, 2, 2]).all()
    assert np.trace(baro[:12], axis1=1, axis2=2).sum() < np.trace(plain[:12], axis1=1, axis2=2).sum()


def test_anchored_errors_match_their_covariance(rng):
    """NEES of the anchored maps: mean of e^T P^-1 e over UAVs and trials, 3 if honest."""
    values = []
    for trial in range(8):
        truth = _swarm(rng)
        d = noisy_ranges(truth, sigma_m=0.5, retention=0.8, rng=rng)
        h = -truth[:, 2] + 12.0 + 0.7 * rng.standard_normal(len(truth))
        h[30:] = np.nan
        res = localize(d, range_sigma=0.5, anchors=_anchors(30), altitudes=h, altitude_sigma=0.7,
                       random_state=trial)
        loc = res.localized[:30]
        values.append(nees(res.positions[:30][loc] - truth[:30][loc], res.position_cov[:30][loc]))
        assert abs(res.info["anchored"]["baro_offset_m"] - 12.0) < 1.0
    assert 2.0 <= float(np.mean(np.concatenate(values))) <= 4.5


def test_altitudes_alone_fix_the_vertical(rng):
    truth = _swarm(rng)[:30]
    d = noisy_ranges(truth, sigma_m=0.3, retention=0.8, rng=rng)
    h = -truth[:, 2] + 40.0 + 0.5 * rng.standard_normal(30)
    res = localize(d, range_sigma=0.3, altitudes=h, altitude_sigma=0.5)
    assert res.frame == "relative"
    z = res.positions[:, 2]
    # z is down: the estimate's altitudes follow the baro up to its offset
    np.testing.assert_allclose((-z - h) - np.mean(-z - h), 0.0, atol=3.0)
    assert np.corrcoef(z, truth[:, 2])[0, 1] > 0.999


def test_a_mirror_twin_is_settled_by_baro(rng):
    """A UAV hanging on three links has a mirror image through their plane; its baro
    altitude tells the two apart."""
    truth = _swarm(rng, n=20)
    d = true_ranges(truth)
    d = d + np.triu(0.05 * rng.standard_normal(d.shape), 1)
    d = np.triu(d, 1) + np.triu(d, 1).T
    lone = 0
    keep = np.argsort(np.linalg.norm(truth - truth[lone], axis=1))[1:4]
    d[lone, :] = d[:, lone] = np.inf
    d[lone, lone] = 0.0
    d[lone, keep] = d[keep, lone] = np.linalg.norm(truth[keep] - truth[lone], axis=1)
    plain = localize(d, range_sigma=0.05, anchors=_anchors(20))
    assert plain.status[lone] == "ambiguous"
    h = -truth[:, 2] + 0.3 * rng.standard_normal(len(truth))
    h[20:] = np.nan
    res = localize(d, range_sigma=0.05, anchors=_anchors(20), altitudes=h, altitude_sigma=0.3)
    assert res.status[lone] == "unique", res.info["status_reason"][lone]
    np.testing.assert_allclose(res.positions[lone], truth[lone], atol=2.0)


def test_bad_altitudes_are_one_precise_error(rng):
    truth = _swarm(rng, n=10)
    with pytest.raises(ConfigError, match=r"altitudes must have shape \(14,\); got \(3,\)"):
        localize(true_ranges(truth), anchors=_anchors(10), altitudes=np.zeros(3))


def test_a_uav_with_a_known_fix_is_an_anchor_like_a_beacon(rng):
    """Three beacons on the ground and one UAV with a fix (off their plane): 4 anchors not
    coplanar, no ground rule needed; the UAV's fixed position is kept as given."""
    truth = _swarm(rng)
    ids = np.array([5, 30, 31, 32])  # UAV 5 (its last fix) and three beacons
    anchors = Anchors(ids=ids, positions=truth[ids], above=False)
    res = localize(true_ranges(truth), range_sigma=0.1, anchors=anchors)
    assert res.frame == "ned" and res.localized[:30].all()
    np.testing.assert_allclose(res.positions, truth, atol=1e-4)
    np.testing.assert_array_equal(res.position_cov[5], 0.0)
    assert res.info["status_reason"][5] == "anchor: position known"


def test_too_few_anchors_placed_this_round_leave_the_map_relative(rng):
    truth = _swarm(rng)
    d = true_ranges(truth)
    for b in (31, 32):  # two beacons heard by nobody this round
        d[b, :] = d[:, b] = np.inf
        d[b, b] = 0.0
    res = localize(d, range_sigma=0.1, anchors=_anchors(30))  # 2 placed: fewer than 3
    assert res.frame == "relative"
    assert res.localized[:30].all()  # the relative result stands


def test_a_uav_on_three_links_is_placed_by_its_altitude(rng):
    from localization.anchored import _place_with_altitude

    truth = _swarm(rng, n=10)
    n = len(truth)
    d = true_ranges(truth)
    sigma = np.full((n, n), 0.1)
    h = -truth[:, 2] + 5.0  # offset b = 5 m
    known = np.ones(n, dtype=bool)
    known[0] = False
    nb = np.argsort(np.linalg.norm(truth - truth[0], axis=1))[1:4]
    d[0, :] = d[:, 0] = np.inf
    d[0, nb] = d[nb, 0] = np.linalg.norm(truth[nb] - truth[0], axis=1)
    x = truth.copy()
    x[0] = np.nan
    cand = ~known
    ids, pos = _place_with_altitude(x, 5.0, d, sigma, h, np.full(n, 0.1), known, cand)
    assert ids.tolist() == [0]
    np.testing.assert_allclose(pos[0], truth[0], atol=1e-3)
    # neighbours on a line leave a circle of positions: not placed
    line = truth.copy()
    line[nb] = truth[nb[0]] + np.outer([0.0, 1.0, 2.0], [30.0, 10.0, 0.0])
    d2 = np.full((n, n), np.inf)
    d2[0, nb] = d2[nb, 0] = np.linalg.norm(line[nb] - truth[0], axis=1)
    x2 = line.copy()
    x2[0] = np.nan
    ids, _ = _place_with_altitude(x2, 5.0, d2, sigma, h, np.full(n, 0.1), known, cand)
    assert ids.size == 0


def test_baro_growth_is_an_option_and_off_by_default():
    from localization.options import LocalizeOptions

    assert LocalizeOptions().baro_growth is False
    with pytest.raises(ConfigError, match="baro_growth"):
        LocalizeOptions(baro_growth="yes")


def _twin_case() -> tuple[dict[str, object], np.ndarray]:
    """A flat 10-links swarm's relative result as `solve_anchored` receives it (geobench's
    baro trial, seed 7): UAV 125 hangs on three links, left by the refinement at a poor
    fit between its two mirror positions (χ² ≈ 45 on its 3 links; both twins fit ≈ 0)."""
    z = np.load(DATA / "flat10-baro-twin.npz")
    n = len(z["positions"])
    d = np.full((n, n), np.inf)
    np.fill_diagonal(d, 0.0)
    d[z["i"], z["j"]] = d[z["j"], z["i"]] = z["r"]
    sigma = np.ones((n, n))
    sigma[z["i"], z["j"]] = sigma[z["j"], z["i"]] = z["sigma"]
    comps = np.split(z["components"], np.cumsum(z["component_sizes"])[:-1])
    args = dict(d=d, sigma=sigma, positions=z["positions"], status=z["status"], reason=z["reason"],
                components=comps, anchors=None, altitudes=z["altitudes"],
                altitude_sigma=float(z["altitude_sigma"]))
    return args, z["truth"]


@pytest.mark.parametrize("grow", [False, True])
def test_a_twin_whose_links_misfit_at_both_positions_is_not_settled_by_baro(grow):
    from localization.anchored import solve_anchored
    from localization.metrics import localized_errors, silent_errors

    args, truth = _twin_case()
    lone = 125
    out = solve_anchored(**args, grow=grow)
    assert out["status"][lone] != "unique"
    assert "misfit at both positions" in out["reason"][lone]  # before this test: "settled by baro", 267 m off
    claimed = out["status"] == "unique"
    assert claimed.sum() >= 150
    std = np.sqrt(np.trace(out["position_cov"], axis1=1, axis2=2))
    assert silent_errors(localized_errors(out["positions"], truth, claimed), std) == 0


def test_the_claimed_map_is_not_pulled_by_the_links_of_uavs_it_did_not_claim():
    """A flat 8-links swarm's relative result (geobench's baro trial, seed 3): 26 UAVs
    claimed, 68 more placed but flexible or set aside (a fold: their links misfit by
    hundreds of σ). One joint fit of all of them dragged 21 claimed UAVs 5-14 m off,
    with a std of 1 m; the claimed ones are fitted first, on their own links."""
    from localization.anchored import solve_anchored
    from localization.metrics import localized_errors, silent_errors

    z = np.load(DATA / "flat8-baro-held-map.npz")
    n = len(z["positions"])
    d = np.full((n, n), np.inf)
    np.fill_diagonal(d, 0.0)
    d[z["i"], z["j"]] = d[z["j"], z["i"]] = z["r"]
    comps = np.split(z["components"], np.cumsum(z["component_sizes"])[:-1])
    out = solve_anchored(d, np.ones((n, n)), z["positions"], z["status"], z["reason"], comps, anchors=None,
                         altitudes=z["altitudes"], altitude_sigma=float(z["altitude_sigma"]))
    claimed = out["status"] == "unique"
    assert claimed.sum() >= 20
    std = np.sqrt(np.trace(out["position_cov"], axis1=1, axis2=2))
    assert np.isfinite(std[claimed]).all()
    assert silent_errors(localized_errors(out["positions"], z["truth"], claimed), std) == 0
