"""The χ² test of a converged fit: a fold fails it, a σ a little off or heavier tails do not."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from localization.refine import CHI2_SLACK, fit_is_plausible, refine_positions, residual_scale


def _graph(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    p = rng.uniform([0.0, 0.0, 0.0], [3000.0, 3000.0, 300.0], (n, 3))
    _, nb = cKDTree(p).query(p, 15)
    pairs = {(min(a, b), max(a, b)) for a in range(n) for b in nb[a, 1:]}
    i, j = np.array(sorted(pairs)).T
    return p, i, j


def test_large_fit_with_heavy_tailed_ranges_is_plausible_and_a_fold_is_not():
    p, i, j = _graph(1000, 3)
    rng = np.random.default_rng(4)
    dist = np.linalg.norm(p[i] - p[j], axis=1)
    # per-link σ spread 0.25–0.8 m (like the OTFS link's fractional-delay dependence), assumed 0.5 m:
    # the RMS σ is 0.55 m and the bulk narrower — the χ² lands ~20 % above ν, the median at 1.0 σ
    true_sigma = rng.uniform(0.25, 0.8, dist.size)
    d = dist + true_sigma * rng.standard_normal(dist.size)
    _, info = refine_positions(p + rng.normal(0.0, 0.3, p.shape), i, j, d, sigma=0.5)
    dof = i.size - (3 * len(p) - 6)
    assert 2 * info.cost > dof + 6 * np.sqrt(2 * dof) + 10  # the old test would have failed it
    assert 2 * info.cost <= CHI2_SLACK * dof
    assert info.plausible
    # the same graph with its right half mirrored through the x = 1500 m plane: a fold
    folded = p.copy()
    right = folded[:, 0] > 1500.0
    folded[right, 2] = 300.0 - folded[right, 2]
    folded[right, 1] = 3000.0 - folded[right, 1]
    _, bad = refine_positions(folded, i, j, d, sigma=0.5, max_nfev=3)
    assert not bad.plausible


def test_residual_scale_forgives_an_optimistic_sigma_within_the_slack_only():
    rng = np.random.default_rng(0)
    z = rng.standard_normal(20000)
    assert residual_scale(z) < 1.02  # a right σ: (almost) no slack taken
    assert abs(residual_scale(1.15 * z) - 1.15) < 0.03
    assert residual_scale(3.0 * z) == 1.25  # capped: a σ 3x off still fails
    n_links, n_nodes = 20000, 1000
    cost = 0.5 * float(((1.15 * z) ** 2).sum())
    assert fit_is_plausible(cost, n_links, n_nodes, residual_scale(1.15 * z))
    cost3 = 0.5 * float(((3.0 * z) ** 2).sum())
    assert not fit_is_plausible(cost3, n_links, n_nodes, residual_scale(3.0 * z))
    # small fits keep the six-sigma rule: a fold of a 6-node patch is not forgiven
    assert not fit_is_plausible(200.0, 30, 6)
