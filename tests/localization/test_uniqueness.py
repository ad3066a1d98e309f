"""Generic global rigidity: the stress-kernel test against known small graphs."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from localization.rigidity import rigid_components
from localization.uniqueness import generically_globally_rigid, globally_rigid_bodies, uniqueness


def _graph(n: int, edges) -> np.ndarray:
    adj = np.zeros((n, n), dtype=bool)
    for a, b in edges:
        adj[a, b] = adj[b, a] = True
    return adj


def _clique(nodes) -> list[tuple[int, int]]:
    return list(itertools.combinations(nodes, 2))


@pytest.mark.parametrize("n", [4, 5, 6, 9])
def test_complete_graphs_are_globally_rigid(n: int) -> None:
    assert generically_globally_rigid(~np.eye(n, dtype=bool))


def test_known_small_graphs() -> None:
    k5 = _clique(range(5))
    # K5 minus an edge has 9 = 3·5 − 6 edges: minimally rigid, so it flips
    assert not generically_globally_rigid(_graph(5, k5[1:]))
    # the octahedron K(2,2,2) is minimally rigid too (12 edges on 6 nodes)
    octa = [(a, b) for a, b in _clique(range(6)) if {a, b} not in ({0, 1}, {2, 3}, {4, 5})]
    assert len(octa) == 12 and not generically_globally_rigid(_graph(6, octa))
    # K6 minus one edge is redundantly rigid and 4-connected: globally rigid
    assert generically_globally_rigid(_graph(6, _clique(range(6))[1:]))
    # a 4-clique without one edge is not even rigid
    assert not generically_globally_rigid(_graph(4, _clique(range(4))[1:]))


def test_uav_on_three_links_is_ambiguous() -> None:
    adj = _graph(9, [*_clique(range(8)), (8, 0), (8, 1), (8, 2)])
    assert not generically_globally_rigid(adj)
    bodies = globally_rigid_bodies(adj)
    assert bodies is not None and [b.tolist() for b in bodies] == [list(range(8))]
    u = uniqueness(adj, rigid_components(adj)[0])
    assert u.status[8] == "ambiguous" and (u.status[:8] == "unique").all()
    assert "mirror" in u.reason[8]


def test_blocks_hinged_on_three_uavs_are_not_globally_rigid() -> None:
    # two globally rigid blocks sharing UAVs 5, 6, 7: the second can fold about them
    adj = _graph(13, [*_clique(range(8)), *_clique(range(5, 13))])
    assert len(rigid_components(adj)[0]) == 1  # rigid, one component
    assert not generically_globally_rigid(adj)
    bodies = globally_rigid_bodies(adj)
    assert bodies is not None and len(bodies) == 2
    assert {bodies[0].size, bodies[1].size} == {8, 5}
    u = uniqueness(adj, rigid_components(adj)[0])
    assert (u.status == "unique").sum() == 8 and (u.status == "ambiguous").sum() == 5


def test_blocks_sharing_four_uavs_are_one() -> None:
    adj = _graph(13, [*_clique(range(8)), *_clique(range(4, 13))])
    assert generically_globally_rigid(adj)
    assert [b.size for b in globally_rigid_bodies(adj)] == [13]


def test_flexible_and_unplaced_nodes() -> None:
    # a globally rigid block, a second block joined by 3 links (flexible), a UAV on 2 links
    adj = _graph(14, [*_clique(range(6)), *_clique(range(6, 12)), (0, 6), (1, 7), (2, 8), (12, 0), (12, 1), (13, 3)])
    comps, _ = rigid_components(adj)
    u = uniqueness(adj, comps)
    assert (u.status[:6] == "unique").all()
    assert (u.status[6:12] == "flexible").all()
    assert u.status[12] == "unplaced" and u.status[13] == "unplaced"


def test_verdict_does_not_depend_on_the_random_placement() -> None:
    adj = _graph(13, [*_clique(range(8)), *_clique(range(5, 13))])
    seen = {tuple(sorted(b.size for b in globally_rigid_bodies(adj, rng=np.random.default_rng(s)))) for s in range(5)}
    assert seen == {(5, 8)}


def test_trilaterable_grows_as_a_recount_would(rng: np.random.Generator) -> None:
    from localization.uniqueness import _k4_with, trilaterable

    def recounted(adj: np.ndarray, seeds: int = 3) -> bool:
        deg = adj.sum(axis=1)
        for v in np.argsort(-deg, kind="stable")[:seeds]:
            k4 = _k4_with(adj, int(v))
            if k4 is None:
                continue
            body = np.zeros(adj.shape[0], dtype=bool)
            body[k4] = True
            while True:
                add = ~body & (adj[:, body].sum(axis=1) >= 4)
                if not add.any():
                    break
                body |= add
            if body.all():
                return True
        return False

    verdicts = []
    for _ in range(200):
        n = int(rng.integers(5, 30))
        adj = np.triu(rng.random((n, n)) < rng.uniform(0.2, 0.8), 1)
        adj = adj | adj.T
        verdicts.append(trilaterable(adj))
        assert verdicts[-1] == recounted(adj)
    assert 10 < sum(verdicts) < 190  # both verdicts exercised


def test_the_dense_stress_is_the_sparse_formulations_to_the_bit(rng: np.random.Generator) -> None:
    import scipy.linalg

    from localization.uniqueness import _incidence, _random_stress

    def sparse_formulation(i: np.ndarray, j: np.ndarray, q: np.ndarray, y: np.ndarray) -> np.ndarray | None:
        r = _incidence(i, j, q, q.shape[0])
        keep = np.setdiff1d(np.arange(3 * q.shape[0]), [0, 1, 2, 4, 5, 8])
        rr = r[:, keep].tocsc()
        x, _, rank, _ = scipy.linalg.lstsq(rr.toarray(), y, check_finite=False)
        if rank < rr.shape[1]:
            return None
        w = y - rr @ x
        return None if np.abs(r.T @ w).max() > 1e-6 * max(np.abs(w).max(), 1e-300) else w

    outcomes = []
    for _ in range(150):
        n = int(rng.integers(5, 40))
        adj = np.triu(rng.random((n, n)) < rng.uniform(0.15, 0.9), 1)
        i, j = np.nonzero(adj)
        q = rng.standard_normal((n, 3))
        seed = int(rng.integers(1 << 30))
        got = _random_stress(i, j, q, np.random.default_rng(seed))
        want = sparse_formulation(i, j, q, np.random.default_rng(seed).standard_normal(i.size))
        assert (got is None) == (want is None)
        if got is not None:
            assert np.array_equal(got, want)
        outcomes.append(got is not None)
    assert 10 < sum(outcomes) < 140  # stressed and flexible graphs both met
