from __future__ import annotations

import numpy as np
import pytest

from localization import localize
from localization.crlb import fisher_information, relative_rmse_bound
from localization.metrics import gauge_free_rmse
from localization.synthetic import noisy_ranges, random_swarm, true_ranges
from swarmloc.errors import ConfigError, GeometryError


def test_fisher_null_space_is_the_rigid_gauge(rng):
    p = random_swarm(8, rng=rng)
    j = fisher_information(p, true_ranges(p), 1.0)
    assert np.linalg.matrix_rank(j) == 3 * 8 - 6
    for axis in range(3):
        t = np.zeros((8, 3))
        t[:, axis] = 1.0
        np.testing.assert_allclose(j @ t.ravel(), 0.0, atol=1e-9)
        w = np.zeros(3)
        w[axis] = 1.0
        np.testing.assert_allclose(j @ np.cross(w, p).ravel(), 0.0, atol=1e-6)


def test_bound_scales_with_sigma_and_shrinks_with_links(rng):
    p = random_swarm(20, rng=rng)
    full = true_ranges(p)
    part = noisy_ranges(p, sigma_m=0.0, retention=0.5, rng=rng)
    b1 = relative_rmse_bound(p, full, 1.0)
    assert relative_rmse_bound(p, full, 2.0) == pytest.approx(2.0 * b1)
    assert relative_rmse_bound(p, part, 1.0) > b1
    mask = np.isfinite(part)
    assert relative_rmse_bound(p, mask, 1.0) == pytest.approx(relative_rmse_bound(p, part, 1.0))
    per_link = np.full((20, 20), 1.0)
    assert relative_rmse_bound(p, full, per_link) == pytest.approx(b1)


def test_flexible_graph_has_no_finite_bound(rng):
    p = random_swarm(8, rng=rng)
    d = true_ranges(p)
    d[7, 2:] = d[2:, 7] = np.inf
    assert relative_rmse_bound(p, d, 1.0) == np.inf


def test_input_errors(rng):
    p = random_swarm(6, rng=rng)
    with pytest.raises(GeometryError, match=r"measured must have shape \(6, 6\)"):
        relative_rmse_bound(p, np.ones((5, 5), bool), 1.0)
    with pytest.raises(ConfigError, match="sigma must be finite and > 0"):
        relative_rmse_bound(p, true_ranges(p), 0.0)
    with pytest.raises(GeometryError, match=r"finite \(L, 3\)"):
        relative_rmse_bound(p[:, :2], true_ranges(p), 1.0)


def test_refined_monte_carlo_rmse_reaches_the_bound():
    rng = np.random.default_rng(42)
    p = random_swarm(12, side_m=100.0, rng=rng)
    kept = np.isfinite(noisy_ranges(p, sigma_m=0.0, retention=0.7, rng=rng))
    bound = relative_rmse_bound(p, kept, 1.0)
    sq = []
    for _ in range(60):
        d = noisy_ranges(p, sigma_m=1.0, retention=1.0, rng=rng)
        d[~kept] = np.inf
        sq.append(gauge_free_rmse(localize(d).positions, p) ** 2)
    ratio = np.sqrt(np.mean(sq)) / bound
    assert abs(ratio - 1.0) < 0.15, ratio


def test_bound_equals_pseudo_inverse_trace(rng):
    p = random_swarm(15, rng=rng)
    d = noisy_ranges(p, sigma_m=0.0, retention=0.6, rng=rng)
    lam = np.linalg.eigvalsh(fisher_information(p, d, 0.7))
    direct = np.sqrt((1.0 / lam[6:]).sum() / 15)
    assert relative_rmse_bound(p, d, 0.7) == pytest.approx(direct, rel=1e-8)


def test_fisher_information_is_jt_j_of_the_range_jacobian(rng):
    p = random_swarm(12, rng=rng)
    d = true_ranges(p)
    d[0, 5] = d[5, 0] = d[3, 7] = d[7, 3] = np.inf  # two links missing
    sigma = rng.uniform(0.2, 0.8, size=(12, 12))
    sigma = 0.5 * (sigma + sigma.T)
    i, j = np.nonzero(np.triu(np.isfinite(d), 1))
    jac = np.zeros((i.size, 36))
    u = (p[i] - p[j]) / np.linalg.norm(p[i] - p[j], axis=1)[:, None]
    for e in range(i.size):  # ∂‖p_i − p_j‖ = u on p_i, −u on p_j, scaled by 1/σ
        jac[e, 3 * i[e] : 3 * i[e] + 3] = u[e] / sigma[i[e], j[e]]
        jac[e, 3 * j[e] : 3 * j[e] + 3] = -u[e] / sigma[i[e], j[e]]
    np.testing.assert_allclose(fisher_information(p, d, sigma), jac.T @ jac, rtol=1e-12, atol=1e-12)


def test_the_edge_list_covariance_is_the_masks_one(rng):
    from localization.crlb import link_position_covariance, position_covariance

    p = random_swarm(20, rng=rng)
    d = true_ranges(p)
    d[rng.uniform(size=d.shape) < 0.3] = np.inf
    d = np.minimum(d, d.T)
    np.fill_diagonal(d, 0.0)
    gauge = rng.uniform(size=20) < 0.7
    i, j = np.nonzero(np.triu(np.isfinite(d), 1))
    expected = position_covariance(p, d, 0.4, gauge=gauge)
    assert np.isfinite(expected).all()  # a rigid graph: a finite covariance to compare
    np.testing.assert_allclose(link_position_covariance(p, i, j, np.full(i.size, 1 / 0.16), gauge), expected, rtol=1e-9, atol=1e-12)
    with pytest.raises(GeometryError, match="gauge must be a bool array of shape"):
        link_position_covariance(p, i, j, np.ones(i.size), gauge[:5])


def _floored_inverse(p, i, j, w, floor):
    """(JᵀWJ + floor I)⁻¹'s upper triangle, as LAPACK's potri leaves it."""
    import scipy.linalg

    from localization.crlb import _fisher_links

    a = _fisher_links(p, i, j, w) + floor * np.eye(3 * len(p))
    c, _ = scipy.linalg.lapack.dpotrf(a, lower=0)
    inv, info = scipy.linalg.lapack.dpotri(c, lower=0)
    assert info == 0
    return inv


@pytest.mark.parametrize("whole_gauge", [True, False])
def test_the_floored_inverse_gives_the_edge_list_covariance(rng, whole_gauge):
    from localization.crlb import (
        gauge_free_inverse,
        link_position_covariance,
        regularized_inverse_covariance,
    )

    p = random_swarm(25, rng=rng)
    i, j = np.triu_indices(25, 1)
    keep = rng.uniform(size=i.size) < 0.6
    i, j = i[keep], j[keep]
    w = 1.0 / rng.uniform(0.3, 0.6, i.size) ** 2
    gauge = np.ones(25, dtype=bool) if whole_gauge else rng.uniform(size=25) < 0.7
    floor = 1e-6 * 2.0 * w.sum() / 75  # the warm fit's: a millionth of the mean curvature
    x, basis = gauge_free_inverse(_floored_inverse(p, i, j, w, floor), floor, p)
    got = regularized_inverse_covariance(x, floor, basis, gauge)
    expected = link_position_covariance(p, i, j, w, gauge)
    assert got is not None
    # the 1/floor gauge part cancelled in double precision: ~1e-6 of the largest entry left
    np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-5 * np.abs(expected).max())


def test_the_floored_inverse_declines_a_flexible_graph(rng):
    from localization.crlb import (
        gauge_free_inverse,
        link_position_covariance,
        regularized_inverse_covariance,
    )

    p = random_swarm(12, rng=rng)
    i, j = np.triu_indices(12, 1)
    on_two = (i == 11) | (j == 11)
    keep = ~on_two | (np.cumsum(on_two) <= 2)  # UAV 11 keeps two links: it can swing
    i, j = i[keep], j[keep]
    w = np.ones(i.size)
    floor = 1e-6 * 2.0 * w.sum() / 36
    x, basis = gauge_free_inverse(_floored_inverse(p, i, j, w, floor), floor, p)
    assert np.isinf(link_position_covariance(p, i, j, w, np.ones(12, dtype=bool))).all()
    assert regularized_inverse_covariance(x, floor, basis, np.ones(12, dtype=bool)) is None
