from __future__ import annotations

import numpy as np

from localization.rigidity import generically_rigid, rigid_components


def _clique(n, nodes, adj):
    for a in nodes:
        for b in nodes:
            if a != b:
                adj[a, b] = True


def _link(adj, pairs):
    for a, b in pairs:
        adj[a, b] = adj[b, a] = True


def test_complete_graph_is_one_component():
    adj = ~np.eye(8, dtype=bool)
    comps, unplaced = rigid_components(adj)
    assert len(comps) == 1 and comps[0].tolist() == list(range(8)) and unplaced.size == 0


def test_disconnected_graph_gives_two_components_largest_first():
    adj = np.zeros((11, 11), dtype=bool)
    _clique(11, range(0, 5), adj)
    _clique(11, range(5, 11), adj)
    comps, unplaced = rigid_components(adj)
    assert [c.tolist() for c in comps] == [list(range(5, 11)), list(range(0, 5))]
    assert unplaced.size == 0


def test_node_with_two_links_is_unplaced():
    adj = np.zeros((7, 7), dtype=bool)
    _clique(7, range(6), adj)
    _link(adj, [(6, 0), (6, 1)])
    comps, unplaced = rigid_components(adj)
    assert len(comps) == 1 and comps[0].tolist() == list(range(6))
    assert unplaced.tolist() == [6]


def test_bodies_joined_by_three_links_stay_apart():
    adj = np.zeros((10, 10), dtype=bool)
    _clique(10, range(5), adj)
    _clique(10, range(5, 10), adj)
    _link(adj, [(0, 5), (1, 6), (2, 7)])  # 3 of the 6 relative degrees of freedom
    comps, _ = rigid_components(adj)
    assert sorted(len(c) for c in comps) == [5, 5]


def test_bodies_joined_by_six_generic_links_are_one():
    adj = np.zeros((10, 10), dtype=bool)
    _clique(10, range(5), adj)
    _clique(10, range(5, 10), adj)
    # no node of one body has 3 links into the other: only the body–body test can join them
    _link(adj, [(0, 5), (1, 6), (2, 7), (3, 8), (4, 9), (0, 6)])
    comps, unplaced = rigid_components(adj)
    assert len(comps) == 1 and comps[0].size == 10 and unplaced.size == 0


def test_small_pieces_are_unplaced():
    adj = np.zeros((7, 7), dtype=bool)
    _clique(7, range(4), adj)
    _clique(7, range(4, 7), adj)  # a triangle: rigid but < 4 nodes
    comps, unplaced = rigid_components(adj)
    assert [c.tolist() for c in comps] == [[0, 1, 2, 3]] and unplaced.tolist() == [4, 5, 6]


def test_sparse_random_graph_with_one_weak_node_is_one_component_but_that_node(rng):
    # Random links at retention 0.2, L = 50 (the paper's sparsest point): few 4-cliques,
    # so trilateration growth alone splits the swarm into 4-node bodies. The generic
    # rank test must see the rigid whole.
    n = 50
    adj = np.triu(rng.random((n, n)) < 0.2, 1)
    adj = adj | adj.T
    adj[7, :] = adj[:, 7] = False
    adj[7, [3, 9]] = adj[[3, 9], 7] = True  # node 7 hangs on 2 links: it can swing
    comps, unplaced = rigid_components(adj)
    assert 7 in unplaced.tolist()
    assert comps[0].size >= n - 3  # at most a couple of other weak nodes peeled
    assert generically_rigid(adj[np.ix_(comps[0], comps[0])])


def test_two_rigid_bodies_on_a_hinge_are_two_components():
    # Two 6-cliques sharing nodes 0 and 1: they rotate about the line 0–1.
    adj = np.zeros((10, 10), dtype=bool)
    _clique(10, [0, 1, 2, 3, 4, 5], adj)
    _clique(10, [0, 1, 6, 7, 8, 9], adj)
    assert not generically_rigid(adj)
    comps, unplaced = rigid_components(adj)
    assert sorted(len(c) for c in comps) == [4, 6]  # the hinge goes to the first body
    assert unplaced.size == 0
    for c in comps:
        assert generically_rigid(adj[np.ix_(c, c)])


def test_generic_test_agrees_with_counting_on_small_graphs():
    k5 = ~np.eye(5, dtype=bool)
    assert generically_rigid(k5)
    k5_minus = k5.copy()
    k5_minus[0, 1] = k5_minus[1, 0] = False  # 9 links = 3·5 − 6: still rigid
    assert generically_rigid(k5_minus)
    k5_minus[0, 2] = k5_minus[2, 0] = False  # 8 links: flexible
    assert not generically_rigid(k5_minus)


def test_components_hang_together_on_their_own_links() -> None:
    # A seeded sparse flat swarm (200 UAVs, 2 km x 2 km x 300 m, 8 links per UAV) whose
    # overlapping rigid bodies, made disjoint, left a 57-UAV component in 4 pieces not
    # linked to each other: localize raised "mds_map needs a connected range graph".
    import zlib

    from scipy.sparse.csgraph import connected_components

    from localization import localize
    from localization.ranges import as_range_matrix, measured_mask
    from localization.synthetic import box_swarm, measured_ranges

    rng = np.random.default_rng([zlib.crc32(b"sparse"), 8, 3])
    truth = box_swarm(200, size_m=(2000.0, 2000.0, 300.0), rng=rng)
    dist = np.linalg.norm(truth[:, None] - truth[None], axis=2)
    mask = dist <= np.sort(dist[np.triu_indices(200, k=1)])[8 * 200 // 2 - 1]
    np.fill_diagonal(mask, False)
    ranges = measured_ranges(truth, mask, sigma_m=1.0, rng=rng)
    adj = measured_mask(as_range_matrix(ranges))
    comps, unplaced = rigid_components(adj, rng=np.random.default_rng(3))
    assert len(comps) >= 2
    for c in comps:
        assert c.size >= 4
        assert connected_components(adj[np.ix_(c, c)], directed=False)[0] == 1
    assert np.array_equal(np.sort(np.concatenate([*comps, unplaced])), np.arange(200))
    res = localize(ranges, range_sigma=1.0, random_state=3)
    assert len(res.components) == len(comps)
