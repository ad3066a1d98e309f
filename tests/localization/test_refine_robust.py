from __future__ import annotations

import numpy as np

from localization import localize
from localization.metrics import gauge_free_rmse
from localization.ranges import edge_list
from localization.refine import refine_positions, refine_robust
from localization.synthetic import noisy_ranges, random_swarm


def _with_outliers(rng, fraction):
    p = random_swarm(40, rng=rng)
    d = noisy_ranges(p, sigma_m=0.5, retention=0.7, rng=rng)
    iu = np.triu_indices(40, 1)
    measured = np.flatnonzero(np.isfinite(d[iu]))
    bad = rng.choice(measured, size=int(fraction * measured.size), replace=False)
    vals = d[iu].copy()
    vals[bad] += rng.uniform(20.0, 200.0, bad.size)  # NLoS: longer paths only
    d[iu] = vals
    d[iu[1], iu[0]] = vals
    return p, d, bad.size


def test_trimmed_fit_ignores_nlos_links_the_linear_fit_does_not(rng):
    p, clean = _with_outliers(rng, 0.0)[:2]
    base = gauge_free_rmse(localize(clean, range_sigma=0.5).positions, p)
    p, d, n_bad = _with_outliers(rng, 0.10)
    robust = localize(d, range_sigma=0.5, loss="huber")
    linear = localize(d, range_sigma=0.5, loss="linear")
    assert gauge_free_rmse(robust.positions, p) < 1.5 * base
    assert gauge_free_rmse(linear.positions, p) > 10 * base
    # it found (about) the links that were corrupted
    assert 0.8 * n_bad <= robust.info["refine"][0]["outlier_links"] <= 1.2 * n_bad


def test_trimmed_fit_is_the_ml_fit_on_clean_links(rng):
    p = random_swarm(30, rng=rng)
    d = noisy_ranges(p, sigma_m=1.0, retention=0.8, rng=rng)
    i, j, r = edge_list(d)
    x0 = p + rng.normal(scale=5.0, size=p.shape)
    ml, _ = refine_positions(x0, i, j, r, sigma=1.0)
    robust, info, keep = refine_robust(x0, i, j, r, sigma=1.0)
    assert keep.all() and info.plausible
    # same minimum, up to the frame and the solver's tolerance (σ = 1 m)
    assert gauge_free_rmse(robust, ml) < 1e-4


def test_lm_direct_gives_up_only_where_it_cannot_end_below_the_bound() -> None:
    # A swarm fitted from a start with a third of its UAVs mirrored (a far, worse basin).
    # Asked only whether the cost ends below a bound, the fit may stop early, and then
    # its cost is above the bound, as the full fit's is; a bound above the minimum the
    # full fit reaches is never given up on.
    from localization.refine import lm_direct

    rng = np.random.default_rng(4)
    p = random_swarm(60, rng=rng)
    d = noisy_ranges(p, sigma_m=1.0, retention=0.4, rng=rng)
    i, j, r = edge_list(d)
    x0 = p.copy()
    x0[:20, 2] = -x0[:20, 2]
    inv = np.ones(i.size)
    _, cost_full, n_full, status_full = lm_direct(x0, i, j, r, inv, ftol=1e-6)
    assert status_full in (0, 1)
    low = 0.5 * cost_full
    _, cost_low, n_low, status_low = lm_direct(x0, i, j, r, inv, ftol=1e-6, give_up_above=low)
    assert status_low == 3 and n_low < n_full
    assert cost_low > low and cost_full > low
    high = 1.01 * cost_full
    _, cost_high, n_high, status_high = lm_direct(x0, i, j, r, inv, ftol=1e-6, give_up_above=high)
    assert status_high != 3 and cost_high <= high and n_high == n_full
