"""method="paper": each printed step against a small hand-worked example, then end to end."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from localization import localize
from localization.clustering import (
    gaussian_similarity,
    greedy_merge_order,
    merge_tree,
    normalized_laplacian,
    spectral_clusters,
)
from localization.completion import als_random_start, complete_as_printed
from localization.merge import merge_in_order
from localization.metrics import gauge_free_rmse
from localization.paper import DEVIATIONS, paper_cluster_map
from localization.synthetic import noisy_ranges, random_swarm, true_ranges
from swarmloc.errors import ConfigError

# ---------------------------------------------------------------- ALS on D (§III-B)


def _six_node_ranges() -> tuple[np.ndarray, np.ndarray]:
    p = np.array(
        [[0, 0, 0], [30, 0, 0], [0, 40, 0], [0, 0, 50], [30, 40, 0], [30, 0, 50]], dtype=float
    )
    d = true_ranges(p)
    missing = [(0, 4), (1, 3), (2, 5), (3, 4)]
    for i, j in missing:
        d[i, j] = d[j, i] = np.inf
    return d, np.isfinite(d)


def test_one_rank_one_als_sweep_on_six_nodes_by_hand():
    d, obs = _six_node_ranges()
    lam = 0.1
    # by hand: scale to unit RMS over Ω, v⁰ from the same seeded draw, one sweep
    s = np.sqrt(np.mean(d[obs] ** 2))
    x = np.where(obs, d, 0.0) / s
    v0 = np.random.default_rng(7).standard_normal((1, 6, 1))[0, :, 0]
    u = np.array([sum(x[i, j] * v0[j] for j in range(6) if obs[i, j])
                  / (sum(v0[j] ** 2 for j in range(6) if obs[i, j]) + lam) for i in range(6)])
    v = np.array([sum(x[i, j] * u[i] for i in range(6) if obs[i, j])
                  / (sum(u[i] ** 2 for i in range(6) if obs[i, j]) + lam) for j in range(6)])
    est, it = als_random_start(
        np.where(obs, d, 0.0), obs, rank=1, lam=lam, max_iter=1, rng=np.random.default_rng(7)
    )
    assert it == 1
    np.testing.assert_allclose(est, s * np.outer(u, v), rtol=1e-12)


def test_printed_completion_replaces_every_entry_with_uv_t():
    d, obs = _six_node_ranges()
    full = complete_as_printed(d, rank=2, lam=0.01, max_iter=50, rng=np.random.default_rng(1))
    assert np.isfinite(full).all()
    # D̂ = U Vᵀ everywhere: measured entries and the diagonal are not kept, nor is it symmetric
    assert np.abs(full[obs] - d[obs]).max() > 0.1
    assert np.abs(np.diag(full)).max() > 0.01
    assert np.abs(full - full.T).max() > 1e-6
    # the "keep-measured" deviation keeps them, symmetric with a zero diagonal
    kept = complete_as_printed(
        d, rank=2, lam=0.01, max_iter=50, rng=np.random.default_rng(1), keep_measured=True
    )
    np.testing.assert_array_equal(kept[obs], d[obs])
    np.testing.assert_allclose(kept, kept.T)
    # the start is random: another seed, another D̂
    other = complete_as_printed(d, rank=2, lam=0.01, max_iter=50, rng=np.random.default_rng(2))
    assert np.abs(other - full).max() > 1e-6


def test_mds_of_a_non_symmetric_estimate_uses_the_symmetric_part_of_b(rng):
    p = rng.uniform(0, 100, size=(7, 3))
    skew = true_ranges(p) + np.triu(rng.uniform(0, 3, size=(7, 7)), 1)  # D̂ ≠ D̂ᵀ
    # on a complete matrix "keep-measured" returns D̂ as it is, so only step 8 acts
    got = paper_cluster_map(
        skew, rank=3, lam=0.01, max_iter=1, rng=rng, deviations=frozenset({"keep-measured"})
    )
    # by hand: B = −½ J (D̂∘D̂) J, then the three largest eigenpairs of ½(B + Bᵀ), P = U′Λ′^{1/2}
    j = np.eye(7) - np.ones((7, 7)) / 7
    b = -0.5 * j @ (skew**2) @ j
    lam, vec = np.linalg.eigh(0.5 * (b + b.T))
    want = vec[:, ::-1][:, :3] * np.sqrt(lam[::-1][:3])
    # columns agree up to sign (fixed deterministically by classical_mds)
    np.testing.assert_allclose(np.abs(got), np.abs(want), atol=1e-9)


# ---------------------------------------------------------------- clustering (§III-A)


def test_printed_similarity_keeps_w_ii_and_the_laplacian_uses_degrees():
    d, _ = _six_node_ranges()
    w = gaussian_similarity(d, sigma=40.0, zero_diagonal=False)
    np.testing.assert_array_equal(np.diag(w), np.ones(6))
    assert w[0, 4] == 0.0  # unmeasured
    assert w[0, 1] == pytest.approx(np.exp(-(30.0**2) / (2 * 40.0**2)))
    lap = normalized_laplacian(w)
    g = w.sum(axis=1)
    np.testing.assert_allclose(lap, np.eye(6) - w / np.sqrt(np.outer(g, g)), atol=1e-15)


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    return len(set(zip(a.tolist(), b.tolist(), strict=True))) == len(set(a.tolist())) == len(set(b.tolist()))


def test_kmeans_on_raw_rows_of_u_k():
    import scipy.linalg
    from sklearn.cluster import KMeans

    from localization.mds import fix_signs

    rng = np.random.default_rng(3)  # a swarm where raw and normalized rows cluster differently
    p = rng.uniform(0, 1000, (40, 3))
    d = noisy_ranges(p, sigma_m=1.0, retention=0.6, rng=rng)
    w = gaussian_similarity(d, zero_diagonal=False)
    raw, info = spectral_clusters(d, similarity=w, k=4, normalize_rows=False, n_init=10, random_state=4)
    rows = spectral_clusters(d, similarity=w, k=4, normalize_rows=True, n_init=10, random_state=4)[0]
    # by hand: U_k = the 4 eigenvectors of the smallest eigenvalues, k-means on its rows as they are
    _, vec = scipy.linalg.eigh(normalized_laplacian(w))
    ref = KMeans(n_clusters=4, n_init=10, random_state=4).fit(fix_signs(vec[:, :4])).labels_
    assert info["k"] == 4
    assert _same_partition(raw, ref)
    assert not _same_partition(rows, ref)  # the normalized rows (ours) are another clustering


# ---------------------------------------------------------------- merge (§III-D)


def _chain_of_four() -> tuple[np.ndarray, np.ndarray]:
    # clusters 3 – 0 – 1 – 2 along x; 0 is the largest; gaps 0–1: 30 m, 1–2: 20 m, 0–3: 50 m
    labels = np.repeat([0, 1, 2, 3], [5, 4, 4, 4])
    n = labels.size
    d = np.full((n, n), np.inf)
    np.fill_diagonal(d, 0.0)
    for c in range(4):
        idx = np.flatnonzero(labels == c)
        d[np.ix_(idx, idx)] = 10.0
        np.fill_diagonal(d, 0.0)

    def link(a, b, r):
        i, j = np.flatnonzero(labels == a)[-1], np.flatnonzero(labels == b)[0]
        d[i, j] = d[j, i] = r

    link(0, 1, 30.0)
    link(1, 2, 20.0)
    link(0, 3, 50.0)
    link(2, 3, 400.0)  # far, but a link: the chain closes into a loop the greedy rule must ignore
    return labels, d


def test_greedy_merge_order_on_a_four_cluster_chain():
    labels, d = _chain_of_four()
    # from C_r = {0}: Adj = {1 (30 m), 3 (50 m)} → 1; then {2 (20 m from 1), 3 (50 m)} → 2 from 1;
    # then 3, nearest to 0 (50 m) rather than to 2 (400 m)
    assert greedy_merge_order(labels, d) == [(0, 1), (1, 2), (0, 3)]
    # the maximum-spanning-tree reading ("proposed") visits 3 before 2
    w = gaussian_similarity(d, sigma=50.0)
    assert merge_tree(labels, w) == [(0, 1), (0, 3), (1, 2)]


def test_two_cluster_merge_averages_shared_nodes_by_hand(rng):
    p = rng.uniform(0, 100, size=(12, 3))
    labels = np.repeat([0, 1], 6)
    d = true_ranges(p)
    # cluster 1's map: a reflected, rotated, shifted copy with noise; cluster 0's map: truth + noise
    rot = Rotation.random(random_state=3).as_matrix() @ np.diag([1.0, -1.0, 1.0])
    shift = np.array([500.0, -20.0, 7.0])
    noise = {0: rng.normal(0, 0.5, (12, 3)), 1: rng.normal(0, 0.5, (12, 3))}
    seen: list[np.ndarray] = []

    def maps(sets):
        seen.extend(sets)
        out = []
        for c, nodes in enumerate(sets):
            q = p[nodes] + noise[c][nodes]
            out.append(q if c == 0 else q @ rot.T + shift)
        return out

    out = merge_in_order(d, labels, [(0, 1)], maps, per_side=2)
    assert not out.failed
    shared = out.public_nodes[0]
    assert shared.size == 4 and set(seen[0]) >= set(shared) and set(seen[1]) >= set(shared)
    # by hand: Procrustes on the shared nodes, R = U Vᵀ (no determinant fix), t from the means
    a = maps([seen[0], seen[1]])
    own0 = dict(zip(seen[0], a[0], strict=True))
    own1 = dict(zip(seen[1], a[1], strict=True))
    src = np.array([own1[i] for i in shared])
    dst = np.array([own0[i] for i in shared])
    u, _, vt = np.linalg.svd((dst - dst.mean(0)).T @ (src - src.mean(0)))
    r = u @ vt
    assert np.linalg.det(r) < 0  # the reflection is admitted, as printed
    t = dst.mean(0) - src.mean(0) @ r.T
    for i in shared:
        np.testing.assert_allclose(out.positions[i], 0.5 * (own1[i] @ r.T + t + own0[i]), atol=1e-9)
    for i in np.setdiff1d(seen[1], shared):
        np.testing.assert_allclose(out.positions[i], own1[i] @ r.T + t, atol=1e-9)
    for i in np.setdiff1d(seen[0], shared):
        np.testing.assert_allclose(out.positions[i], own0[i], atol=1e-12)
    # the "keep-parent" deviation leaves p_q where it was
    kept = merge_in_order(d, labels, [(0, 1)], maps, per_side=2, average_shared=False)
    for i in shared:
        np.testing.assert_allclose(kept.positions[i], own0[i], atol=1e-12)


# ---------------------------------------------------------------- end to end


def test_printed_pipeline_is_not_exact_even_on_complete_noiseless_ranges(rng):
    p = random_swarm(40, rng=rng)
    d = true_ranges(p)
    printed = localize(d, method="paper", refine=False)
    assert printed.method == "paper" and printed.unplaced.size == 0
    # D is full rank: its rank-5 U Vᵀ replaces even the measured ranges
    assert gauge_free_rmse(printed.positions, p) > 1.0
    # with the EDM completion that keeps measured entries the same steps are exact
    fixed = localize(d, method="paper", refine=False, paper_deviations=("edm", "keep-measured"))
    assert gauge_free_rmse(fixed.positions, p) < 1e-6
    # refinement on top (ours) repairs the printed map
    assert gauge_free_rmse(localize(d, method="paper").positions, p) < 1e-6


def test_paper_method_is_deterministic_and_records_its_steps(rng):
    p = random_swarm(50, rng=rng)
    d = noisy_ranges(p, sigma_m=1.0, retention=0.7, rng=rng)
    a = localize(d, method="paper", refine=False, random_state=3)
    b = localize(d, method="paper", refine=False, random_state=3)
    np.testing.assert_array_equal(a.positions, b.positions)
    (info,) = a.info["paper"]
    assert info["deviations"] == []
    k = info["k"]
    assert a.info["k"] == [k] and len(info["order"]) == len(a.clusters) - 1
    assert [c for _, c in info["order"]] == sorted({c for _, c in info["order"]}, key=[c for _, c in info["order"]].index)
    assert len(a.public_nodes) == len(info["order"]) - len(info["failed"])
    assert np.isfinite(a.positions).all()
    c = localize(d, method="paper", refine=False, random_state=4)
    assert not np.array_equal(c.positions, a.positions)  # ALS starts are random


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"method": "paper", "paper_deviations": ("rank-5",)}, r"paper_deviations must be a tuple of names from \["),
        ({"method": "paper", "paper_deviations": "edm"}, r"paper_deviations must be a tuple of names"),
        ({"method": "proposed", "paper_deviations": ("edm",)}, r"apply to method 'paper' only"),
        ({"method": "paper", "kmeans_n_init": 0}, r"kmeans_n_init must be an int >= 1; got 0"),
    ],
)
def test_paper_option_errors(kwargs, match):
    d = true_ranges(np.random.default_rng(0).uniform(size=(6, 3)))
    with pytest.raises(ConfigError, match=match):
        localize(d, **kwargs)


def test_every_deviation_runs_alone(rng):
    p = random_swarm(30, rng=rng)
    d = noisy_ranges(p, sigma_m=1.0, retention=0.8, rng=rng)
    for name in DEVIATIONS:
        res = localize(d, method="paper", refine=False, paper_deviations=(name,))
        assert res.info["paper"][0]["deviations"] == [name]
        assert res.positions.shape == (30, 3)
