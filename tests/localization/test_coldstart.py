"""The patch-synchronization cold start on flat, wide, sparse swarms."""

from __future__ import annotations

import numpy as np
import pytest

from localization import localize
from localization.coldstart import patch_sync_map
from localization.crlb import relative_rmse_bound
from localization.metrics import gauge_free_rmse, localized_errors, silent_errors
from localization.patches import choose_patches, map_patches
from localization.sync import _rodrigues, merge_maps, polar, stitch, synchronize
from localization.synthetic import geometry_case


def test_synchronization_recovers_orientations_with_reflections(rng: np.random.Generator) -> None:
    truth = polar(rng.standard_normal((7, 3, 3)))  # random O(3), some with det -1
    assert (np.linalg.det(truth) < 0).any()
    pairs = [(a, b, truth[a].T @ truth[b], 1.0) for a in range(7) for b in range(a + 1, 7) if (a + b) % 3]
    o = synchronize(7, pairs)
    # up to one global orthogonal transform, fixed so that patch 0 keeps its frame
    g = truth[0] @ o[0].T
    np.testing.assert_allclose(np.einsum("ij,pjk->pik", g, o), truth, atol=1e-9)


def test_stitch_of_exact_patches_is_the_truth(rng: np.random.Generator) -> None:
    truth, d = geometry_case("flat-radio-200", sigma_m=0.0, rng=rng)
    sigma = np.ones_like(d)
    maps = map_patches(d, sigma, choose_patches(d), rng=rng)
    # (a patch whose LM stalls from both starts is rejected, not used)
    assert len(maps.members) > 10 and maps.rejected_fit <= 2
    groups, info = stitch(maps, len(truth), sigma_m=1.0)
    assert info.pairs_dropped == 0 and info.patches_dropped == 0
    assert gauge_free_rmse(groups[0], truth) < 1e-3


def test_merge_by_cross_links_alone(rng: np.random.Generator) -> None:
    truth = rng.uniform(0, 300, (30, 3))
    d = np.linalg.norm(truth[:, None] - truth[None], axis=2)
    d[d > 160] = np.inf
    np.fill_diagonal(d, 0.0)
    base = truth.copy()
    base[15:] = np.nan
    rot = _rodrigues(np.array([0.3, -0.2, 1.0])) @ np.diag([1.0, 1.0, -1.0])  # a mirrored frame
    other = np.full_like(truth, np.nan)
    other[15:] = (truth[15:] - 5.0) @ rot.T  # shares no node with base
    out = merge_maps(base, other, d, np.ones_like(d), tol_m=10.0)
    assert out is not None
    np.testing.assert_allclose(out, truth, atol=1e-6)


def test_patch_start_places_a_flat_swarm_that_whole_swarm_starts_fold(rng: np.random.Generator) -> None:
    truth, d = geometry_case("flat-radio-200", sigma_m=1.0, rng=np.random.default_rng(3))
    bound = relative_rmse_bound(truth, d, 1.0)
    # the old way: a whole-swarm MDS start, refined — folded by tens of metres
    old = localize(d, method="mds-map", range_sigma=1.0, refine=False)
    assert gauge_free_rmse(old.positions, truth) > 20 * bound
    pos, info = patch_sync_map(d, np.ones_like(d), rng=np.random.default_rng(0))
    assert info["placed"] == 200 and gauge_free_rmse(pos, truth) < 3 * bound
    res = localize(d, range_sigma=1.0)
    assert res.localized.all()
    assert gauge_free_rmse(res.positions, truth) < 1.3 * bound
    assert res.info["refine"][0]["start"] in ("sync", "method")


@pytest.mark.parametrize("case", ["flat-knn-200", "corridor-radio-200"])
def test_flat_knn_and_corridor_swarms_localize_at_the_bound(case: str) -> None:
    truth, d = geometry_case(case, sigma_m=1.0, rng=np.random.default_rng(11))
    res = localize(d, method="patch-sync", range_sigma=1.0)
    loc = res.localized
    assert loc.mean() >= 0.9
    err = localized_errors(res.positions, truth, loc)
    assert silent_errors(err, res.position_std_m) == 0
    assert np.sqrt(np.nanmean(err[loc] ** 2)) < 1.5 * relative_rmse_bound(truth, d, 1.0)


def test_place_jointly_off_leaves_the_loosely_held_uavs_unplaced() -> None:
    # flat-knn-200 seed 47 (the bench's draw): the growth gets stuck with 6 UAVs hanging
    # on by 1-3 links each, which only the joint multi-start placement (_bridge) places
    from localization.geobench import _case
    from localization.ranges import as_range_matrix

    truth, ranges = _case("flat-knn-200", 47)
    d = as_range_matrix(ranges)
    sigma = np.ones_like(d)
    joint, info = patch_sync_map(d, sigma, rng=np.random.default_rng(1))
    alone, info_alone = patch_sync_map(d, sigma, rng=np.random.default_rng(1), place_jointly=False)
    assert info.get("bridges") == 1 and "bridges" not in info_alone
    late = np.isfinite(joint[:, 0]) & ~np.isfinite(alone[:, 0])
    assert late.sum() == 6 and np.isfinite(alone[:, 0]).sum() == 194
    # placed right: as close to the truth (after the best rigid fit) as the cold start's
    # other UAVs (median ~5 m before the refinement; a wrong joint placement is off by 50+ m)
    err = localized_errors(joint, truth, np.isfinite(joint[:, 0]))
    assert err[late].max() < 20.0 and np.median(err[late]) < 2.0 * np.median(err[~late])


def test_a_stall_the_whole_map_refit_resolves_is_not_a_stall() -> None:
    # the bench's flat-knn-200 seed 6: the growth stalled with one UAV (99) whose 10
    # links to the map no position fitted (the local settles had bent the map since its
    # last global refit) and left it to the refinement and a second cold start; refitted
    # as a whole, the map lets it be trilaterated decisively: nothing is left late
    from localization.geobench import _case
    from localization.ranges import as_range_matrix

    truth, ranges = _case("flat-knn-200", 6)
    d = as_range_matrix(ranges)
    pos, info = patch_sync_map(d, np.ones_like(d), rng=np.random.default_rng(6))
    assert info["placed"] == 200 and not info["late"].any() and "bridges" not in info
    err = localized_errors(pos, truth, np.ones(200, dtype=bool))
    assert err[99] < 3.0 * np.median(err) and err.max() < 20.0  # the cold start's map, before the refinement
    res = localize(ranges, range_sigma=1.0, random_state=6)
    assert res.info["refine"][0]["second_opinion_nodes"] == 0 and res.localized.all()


def test_the_trilateration_least_squares_is_numpys_to_the_bit(rng: np.random.Generator) -> None:
    from localization.sync import _lstsq3, _row_norms

    for _ in range(300):
        m = int(rng.integers(3, 25))
        a = rng.standard_normal((m, 3)) * rng.uniform(1e-3, 1e3)
        b = rng.standard_normal(m)
        assert np.array_equal(_lstsq3(a, b), np.linalg.lstsq(a, b, rcond=None)[0])
        assert np.array_equal(_row_norms(a), np.linalg.norm(a, axis=1))
    flat = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [2.0, 1.0, 0.0]])  # rank 2
    assert np.array_equal(_lstsq3(flat, np.ones(4)), np.linalg.lstsq(flat, np.ones(4), rcond=None)[0])


def _rodrigues_by_subtraction(w: np.ndarray) -> np.ndarray:
    """The rotation formula as it was: [w]× built as its upper triangle minus that transposed."""
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    k = np.zeros((*w.shape[:-1], 3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    safe = np.where(th > 1e-12, th, 1.0)
    return np.eye(3) + np.sin(safe) / safe * k + (1 - np.cos(safe)) / safe**2 * (k @ k)


def test_the_merge_rotation_update_is_the_subtraction_formula_to_the_bit(rng: np.random.Generator) -> None:
    w = rng.standard_normal((500, 3)) * 10.0 ** rng.uniform(-14, 1, size=(500, 1))
    w[:5] = 0.0  # zero steps (and signed zeros) keep the identity
    w[5:10] = -0.0
    w[10:20, 1] = 0.0
    got, want = _rodrigues(w), _rodrigues_by_subtraction(w)
    assert got.shape == (500, 3, 3)
    assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want))
    assert np.array_equal(_rodrigues(w[3]), _rodrigues_by_subtraction(w[3]))  # a single vector


def test_peeling_counts_the_same_members_as_recounting(rng: np.random.Generator) -> None:
    from localization.patches import MIN_INNER_DEGREE, _peel

    def recounted(adj: np.ndarray, nodes: np.ndarray) -> np.ndarray:
        inner, keep = adj[nodes][:, nodes], np.arange(nodes.size)
        while keep.size:
            bad = inner.sum(axis=1) < MIN_INNER_DEGREE
            if not bad.any():
                break
            keep, inner = keep[~bad], inner[~bad][:, ~bad]
        return nodes[keep]

    peeled = 0
    for _ in range(200):
        n = int(rng.integers(5, 40))
        adj = rng.random((n, n)) < rng.uniform(0.05, 0.6)
        adj = np.triu(adj, 1)
        adj = adj | adj.T
        nodes = rng.permutation(n)[: int(rng.integers(1, n + 1))]
        got = _peel(adj, nodes)
        assert np.array_equal(got, recounted(adj, nodes))
        peeled += got.size < nodes.size
    assert 20 < peeled < 200  # both outcomes exercised


def test_the_synchronization_matrix_is_the_pairwise_loops_to_the_bit(rng: np.random.Generator) -> None:
    import scipy.sparse

    from localization.sync import _sync_matrix

    for _ in range(30):
        n = int(rng.integers(2, 40))
        # a connected patch graph (as stitch's components are): a chain, then more pairs
        cand = [(a, b) for a in range(n) for b in range(a + 2, n)]
        pick = [cand[k] for k in rng.permutation(len(cand))[: int(rng.integers(0, len(cand) + 1))]]
        joined = [(a, a + 1) for a in range(n - 1)] + pick
        pairs = [(a, b, polar(rng.standard_normal((3, 3))), float(rng.integers(5, 20))) for a, b in joined]
        rows, cols, vals = [], [], []
        deg = np.zeros(n)
        for a, b, r, w in pairs:  # the loop synchronize used to build H with
            for x, y, m in ((a, b, r), (b, a, r.T)):
                rr, cc = np.meshgrid(3 * x + np.arange(3), 3 * y + np.arange(3), indexing="ij")
                rows.append(rr.ravel())
                cols.append(cc.ravel())
                vals.append((w * m).ravel())
            deg[a] += w
            deg[b] += w
        want = scipy.sparse.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * n, 3 * n)
        )
        h, d = _sync_matrix(n, pairs)
        assert np.array_equal(d, deg)
        assert np.array_equal(h.indptr, want.indptr) and np.array_equal(h.indices, want.indices)
        assert np.array_equal(h.data, want.data)
        scale = 1.0 / np.sqrt(np.repeat(deg, 3))
        s = scipy.sparse.diags(scale)
        sparse_norm = (s @ want @ s).toarray()
        dense_norm = (scale[:, None] * h.toarray()) * scale[None, :] + 0.0  # as synchronize forms it
        assert np.array_equal(dense_norm, sparse_norm)
        assert np.array_equal(np.signbit(dense_norm), np.signbit(sparse_norm))


def test_the_patch_median_is_numpys_to_the_bit(rng: np.random.Generator) -> None:
    from localization.patches import _median

    for size in range(1, 60):
        for values in (rng.uniform(0.1, 5.0, size), rng.choice([0.5, 1.0, 1.5], size), np.full(size, 0.3)):
            assert _median(values) == float(np.median(values))
    assert _median(np.array([0.1, 0.2])) == float(np.median([0.1, 0.2]))  # (a + b) / 2 rounding


def test_dropping_duplicate_starts_is_the_all_pairs_test(rng: np.random.Generator) -> None:
    from localization.sync import _CUBE, _drop_duplicates

    def all_pairs(rot, t, flips, cost, running, alive, tol_m):  # the version it replaced
        ks = np.flatnonzero(alive)
        if ks.size < 2:
            return
        ks = ks[np.argsort(cost[ks])]
        r = rot[ks].reshape(ks.size, 9)
        close = (
            (np.linalg.norm(r[:, None] - r[None], axis=2) < 1e-3)
            & (np.linalg.norm(t[ks][:, None] - t[ks][None], axis=2) < 0.01 * tol_m)
            & (flips[ks][:, None] == flips[ks][None])
        )
        dup = np.triu(close, k=1).any(axis=0)
        running[ks[dup]] = False
        alive[ks[dup]] = False

    dropped = 0
    for _ in range(200):
        ns = int(rng.integers(1, 51))
        rot = _CUBE[rng.integers(0, 24, ns)] + rng.normal(0, 10.0 ** rng.uniform(-5, -2), (ns, 3, 3))
        t = rng.normal(0, 10.0 ** rng.uniform(-2, 1), (ns, 3))
        flips = rng.choice([1.0, -1.0], ns)
        cost = rng.random(ns)
        alive = rng.random(ns) < 0.9
        running = alive & (rng.random(ns) < 0.8)
        want_r, want_a, alive_before = running.copy(), alive.copy(), alive.copy()
        all_pairs(rot, t, flips, cost, want_r, want_a, 10.0)
        _drop_duplicates(rot, t, flips, cost, running, alive, 10.0)
        assert np.array_equal(running, want_r) and np.array_equal(alive, want_a)
        dropped += int((alive_before & ~want_a).sum())
    assert dropped > 50  # duplicates were met
