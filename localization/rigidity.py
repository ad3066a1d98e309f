"""Rigid components of a 3-D range graph.

A disconnected or flexible measurement graph is not an error: each rigid part is
localized in its own frame and nodes that belong to none are reported unplaced.
Exact maximal rigid components in 3-D have no known combinatorial algorithm; we use
the standard *generic* test — rigidity of the framework at random positions, which
holds for almost every placement iff the graph is generically rigid — behind two
cheap steps:

1. *3-core*: a node with fewer than 3 links into the rest can always move (it
   rotates about the line through its 2 neighbours), so nodes are peeled until
   every one left has >= 3 links. Peeled nodes are unplaced.
2. *Trilateration growth* (fast, sufficient): a 4-clique is rigid; a node with >= 3
   links into a rigid body is rigidly attached to it (up to a mirror flip, which
   the refinement and the other links resolve); two disjoint rigid bodies joined by
   links constraining all 6 degrees of freedom of their relative motion are one.
   If this covers the whole 3-core, done.
3. Otherwise (sparse graphs: random links at retention 0.2 with L = 50 have few
   4-cliques, and growth stalls at 4-node bodies), the *generic rank test*: the
   Fisher/rigidity Gram matrix J = RᵀR at random positions has exactly the 6
   rigid-motion null directions iff the 3-core is rigid (one Cholesky of
   J + N Nᵀ). If it has more, its null space gives the flexible motions, and two
   nodes are in one rigid body iff every motion keeps their distance to first
   order; bodies are grown greedily from the node with most such partners.

A component is therefore always rigid; a graph the generic test would call flexible
is split into rigid bodies (hinge nodes go to the larger body).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components

from .crlb import fisher_information, gauge_basis

__all__ = ["MIN_COMPONENT", "generically_rigid", "rigid_components"]

MIN_COMPONENT = 4
NULLSPACE_MAX_NODES = 800
"""Above this many nodes a flexible 3-core is split by trilateration growth only (the
null space needs a dense eigendecomposition of a 3n × 3n matrix)."""
_RANK_TOL = 1e-9


def _find_k4(adj: NDArray[np.bool_], free: NDArray[np.bool_]) -> NDArray[np.intp] | None:
    sub = adj & free[None, :] & free[:, None]
    deg = sub.sum(axis=1)
    for v in np.argsort(-deg, kind="stable"):
        if deg[v] < 3:
            break
        nv = np.flatnonzero(sub[v])
        for a in nv[np.argsort(-deg[nv], kind="stable")]:
            nva = nv[sub[a, nv]]
            for b in nva:
                nvab = nva[sub[b, nva]]
                if nvab.size:
                    return np.array(sorted((v, a, b, nvab[0])), dtype=np.intp)
    return None


def _grow(adj: NDArray[np.bool_], body: NDArray[np.bool_], free: NDArray[np.bool_]) -> None:
    """Add, in place, every free node with >= 3 links into the body, until none is left."""
    while True:
        links = adj[:, body].sum(axis=1)
        add = free & ~body & (links >= 3)
        if not add.any():
            return
        body |= add


def _bodies_rigid(
    adj: NDArray[np.bool_], a: NDArray[np.bool_], b: NDArray[np.bool_], pos: NDArray[np.float64]
) -> bool:
    ia, ib = np.nonzero(adj & a[:, None] & b[None, :])
    if ia.size < 6:
        return False
    u = pos[ia] - pos[ib]
    # A relative twist (ω, v) of body b keeps link (a, b) iff uᵀ(v + ω × p_b) = 0.
    rows = np.hstack([np.cross(pos[ib], u), u])
    return bool(np.linalg.matrix_rank(rows, tol=1e-9 * np.abs(rows).max()) == 6)


def _three_core(adj: NDArray[np.bool_], members: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Largest subset of ``members`` in which every node has >= 3 links (iterative peeling)."""
    core = members.copy()
    while True:
        deg = adj[:, core].sum(axis=1)
        drop = core & (deg < 3)
        if not drop.any():
            return core
        core &= ~drop


def _gram(adj: NDArray[np.bool_], idx: NDArray[np.intp], pos: NDArray[np.float64]) -> NDArray[np.float64]:
    """J = RᵀR of the framework ``(adj[idx][:, idx], pos[idx])``, shape (3m, 3m)."""
    return fisher_information(pos[idx], adj[np.ix_(idx, idx)], 1.0)


def generically_rigid(
    adjacency: NDArray[np.bool_], *, rng: np.random.Generator | None = None
) -> bool:
    """Whether a graph (>= 4 nodes) is generically rigid in 3-D (random-placement rank test)."""
    adj = np.asarray(adjacency, dtype=bool)
    adj = adj | adj.T
    np.fill_diagonal(adj, False)
    rng = np.random.default_rng(0) if rng is None else rng
    idx = np.arange(adj.shape[0])
    return idx.size >= MIN_COMPONENT and _rank_rigid(adj, idx, rng.standard_normal((idx.size, 3)))


def _rank_rigid(adj: NDArray[np.bool_], idx: NDArray[np.intp], pos: NDArray[np.float64]) -> bool:
    """Generic rank test of the sub-framework on nodes ``idx`` (``pos``: all nodes' placement)."""
    # range(J) ⊥ rigid motions N, so J + N Nᵀ is positive definite iff null(J) = span(N)
    jm = _gram(adj, idx, pos)
    rigid_motions = gauge_basis(pos[idx])
    a = jm / (np.trace(jm) / jm.shape[0]) + rigid_motions @ rigid_motions.T
    try:
        u = scipy.linalg.cholesky(a, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        return False
    piv = np.diag(u) ** 2
    return bool(piv.min() > _RANK_TOL * piv.max())


def _bodies_from_motions(
    adj: NDArray[np.bool_], idx: NDArray[np.intp], pos: NDArray[np.float64], n: int
) -> list[NDArray[np.bool_]]:
    """Split a flexible framework into rigid bodies using its infinitesimal motions."""
    jm = _gram(adj, idx, pos)
    w, v = np.linalg.eigh(jm)
    motions = v[:, w < _RANK_TOL * max(w[-1], 1.0)]  # (3m, k), k > 6
    m = idx.size
    vel = motions.reshape(m, 3, -1)
    p = pos[idx]
    # d/dt |p_i − p_j|² ∝ (p_i − p_j)·(v_i − v_j), for every motion
    dp = p[:, None, :] - p[None, :, :]  # (m, m, 3)
    dv = vel[:, None, :, :] - vel[None, :, :, :]  # (m, m, 3, k)
    rate = np.einsum("abc,abck->abk", dp, dv)
    scale = np.linalg.norm(dp, axis=2) * np.sqrt(2.0)
    keeps = np.abs(rate).max(axis=2) <= 1e-7 * np.maximum(scale, 1e-12)
    np.fill_diagonal(keeps, True)
    left = np.ones(m, dtype=bool)
    bodies: list[NDArray[np.bool_]] = []
    while left.sum() >= MIN_COMPONENT:
        counts = (keeps & left[None, :]).sum(axis=1)
        counts[~left] = -1
        seed = int(np.argmax(counts))
        body = keeps[seed] & left
        while True:  # shrink to a set whose every pair keeps its distance
            bad = (~keeps[np.ix_(body, body)]).sum(axis=1)
            if bad.max() == 0:
                break
            body[np.flatnonzero(body)[int(np.argmax(bad))]] = False
        if body.sum() < MIN_COMPONENT:
            left[seed] = False
            continue
        left &= ~body
        full = np.zeros(n, dtype=bool)
        full[idx[body]] = True
        bodies.append(full)
    return bodies


def _grown_bodies(
    adj: NDArray[np.bool_], free: NDArray[np.bool_], pos: NDArray[np.float64], n: int
) -> list[NDArray[np.bool_]]:
    """Trilateration growth from 4-cliques, then body–body merges (sufficient test)."""
    local: list[NDArray[np.bool_]] = []
    while True:
        seed = _find_k4(adj, free)
        if seed is None:
            break
        body = np.zeros(n, dtype=bool)
        body[seed] = True
        _grow(adj, body, free)
        free = free & ~body
        local.append(body)
    merged = True
    while merged and len(local) > 1:
        merged = False
        for x in range(len(local)):
            for y in range(x + 1, len(local)):
                if _bodies_rigid(adj, local[x], local[y], pos):
                    local[x] = local[x] | local.pop(y)
                    _grow(adj, local[x], local[x] | free)
                    free &= ~local[x]
                    merged = True
                    break
            if merged:
                break
    return local


def _linked_pieces(adj: NDArray[np.bool_], nodes: NDArray[np.intp]) -> list[NDArray[np.intp]]:
    """The pieces of ``nodes`` connected by their own links, those of >= ``MIN_COMPONENT``
    nodes. Bodies are made disjoint by giving a node two bodies share to one of them; the
    other can then hang together only through nodes it lost, and a component is mapped
    and refined on its own links."""
    k, label = connected_components(adj[np.ix_(nodes, nodes)], directed=False)
    if k == 1:
        return [nodes]
    pieces = [nodes[label == c] for c in range(k)]
    return [p for p in pieces if p.size >= MIN_COMPONENT]


def rigid_components(
    adjacency: NDArray[np.bool_], *, rng: np.random.Generator | None = None
) -> tuple[list[NDArray[np.intp]], NDArray[np.intp]]:
    """Split a measurement graph into disjoint rigid components.

    Parameters
    ----------
    adjacency : ndarray of bool, shape (L, L)
        Symmetric measured-link mask (diagonal ignored).
    rng : numpy.random.Generator, optional
        For the generic placement of the rank tests (seeded default).

    Returns
    -------
    components : list of ndarray of int
        Each rigid with >= 4 nodes and connected by its own links, sorted largest first
        (ties: lowest index first).
    unplaced : ndarray of int
        Nodes in no component.
    """
    adj = np.asarray(adjacency, dtype=bool).copy()
    adj |= adj.T
    np.fill_diagonal(adj, False)
    n = adj.shape[0]
    rng = np.random.default_rng(0) if rng is None else rng
    pos = rng.standard_normal((n, 3))
    _, conn = connected_components(adj, directed=False)
    bodies: list[NDArray[np.bool_]] = []
    for c in np.unique(conn):
        core = _three_core(adj, conn == c)
        if core.sum() < MIN_COMPONENT:
            continue
        local = _grown_bodies(adj, core.copy(), pos, n)
        if len(local) == 1 and local[0].sum() == core.sum():
            bodies.extend(local)
            continue
        idx = np.flatnonzero(core)
        if _rank_rigid(adj, idx, pos):
            bodies.append(core)
        elif idx.size <= NULLSPACE_MAX_NODES:
            bodies.extend(_bodies_from_motions(adj, idx, pos, n))
        else:
            bodies.extend(local)
    comps = [piece for b in bodies for piece in _linked_pieces(adj, np.flatnonzero(b))]
    comps.sort(key=lambda c: (-c.size, int(c[0])))
    placed = np.zeros(n, dtype=bool)
    for comp in comps:
        placed[comp] = True
    return comps, np.flatnonzero(~placed)
