"""Merging cluster maps into one frame by Procrustes on shared (public) nodes.

The paper merges "by the smallest four elements of the range matrix" starting from
the largest cluster (ambiguous, erratum DESIGN.md §6.6). Our reading: clusters are
merged along a spanning tree rooted at the largest cluster; each child map is fitted
(rotation, reflection allowed, and translation) onto the already-placed coordinates
of the nodes it shares with them — at least its public nodes with the parent, four
nodes. A shared set that is coplanar or collinear (§6.5) cannot fix the transform:
it is detected, and the child borrows further placed nodes of the parent (nearest
first) into its map until the set is spread, rather than being merged silently.
Two public nodes per side are usually two close cross-boundary pairs, i.e. nearly
collinear: at L = 1000 every merge needs borrowing (measured).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from swarmloc.errors import GeometryError

from .clustering import public_nodes
from .procrustes import RigidTransform, planarity, rigid_fit

__all__ = ["MergeOutcome", "merge_cluster_maps", "merge_in_order"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MergeOutcome:
    """Result of :func:`merge_cluster_maps`.

    Attributes
    ----------
    positions : ndarray, shape (n, 3)
        One frame; NaN rows for nodes of clusters that could not be merged.
    public_nodes : list of ndarray of int
        Per merged (parent, child) pair, the shared nodes the fit used.
    members : list of ndarray of int
        Per cluster, the node set its map was built on (own nodes + public nodes).
    degenerate : int
        Shared sets found coplanar/collinear and enlarged.
    failed : list of int
        Clusters that could not be merged.
    """

    positions: NDArray[np.float64]
    public_nodes: list[NDArray[np.intp]]
    members: list[NDArray[np.intp]]
    degenerate: int = 0
    failed: list[int] = field(default_factory=list)


def _fit(
    coords: NDArray[np.float64],
    pos: NDArray[np.float64],
    nodes: NDArray[np.intp],
    placed: NDArray[np.bool_],
    reflection: bool,
    planarity_tol: float,
) -> RigidTransform | GeometryError:
    shared = placed[nodes]
    try:
        return rigid_fit(
            coords[shared], pos[nodes[shared]], reflection=reflection, planarity_tol=planarity_tol
        )
    except GeometryError as exc:
        return exc


def _levels(tree: list[tuple[int, int]]) -> list[list[tuple[int, int]]]:
    depth = {0: 0}
    levels: list[list[tuple[int, int]]] = []
    for p, c in tree:
        depth[c] = depth[p] + 1
        if depth[c] > len(levels):
            levels.append([])
        levels[depth[c] - 1].append((p, c))
    return levels


def merge_cluster_maps(
    d: NDArray[np.float64],
    labels: NDArray[np.intp],
    tree: list[tuple[int, int]],
    maps_fn: Callable[[list[NDArray[np.intp]]], list[NDArray[np.float64]]],
    *,
    per_side: int = 2,
    planarity_tol: float = 0.05,
    max_borrow: int = 8,
    reflection: bool = True,
) -> MergeOutcome:
    """Build every cluster's map and merge them along ``tree``.

    All cluster maps are completed in one batch first. The tree is then processed
    level by level: a child's shared set is checked in the already-placed frame, and
    when degenerate the child borrows placed parent nodes (nearest to it first) until
    the set is spread; the maps of the borrowing children of a level are rebuilt in
    one batch.

    Parameters
    ----------
    d : ndarray, shape (n, n)
        Symmetric ranges, ``np.inf`` = missing.
    labels : ndarray of int, shape (n,)
        Cluster per node (after membership complement), cluster 0 the root.
    tree : list of (parent, child)
        Merge order, breadth-first (:func:`localization.clustering.merge_tree`).
    maps_fn : callable
        ``maps_fn([nodes, ...]) -> [coords (len(nodes), 3), ...]``, the cluster maps
        (completion + MDS).
    per_side : int
        Public nodes taken from each side of a merged pair (the paper: 2).
    planarity_tol : float
        Shared sets thinner than this (:func:`localization.procrustes.planarity`) are
        degenerate.
    max_borrow : int
        Extra parent nodes a child may borrow before it is given up.
    reflection : bool
        Allow det(R) = -1 in the fits (DESIGN.md §6.5; the paper's printed R = U Vᵀ
        admits it too); False = SO(3) only, in neither the paper nor ours.
    """
    n = labels.size
    k = int(labels.max()) + 1
    own = [np.flatnonzero(labels == c) for c in range(k)]
    members = [set(o.tolist()) for o in own]
    for p, c in tree:
        pub = public_nodes(own[p], own[c], d, per_side=per_side).tolist()
        members[p].update(pub)
        members[c].update(pub)
    pos = np.full((n, 3), np.nan)
    placed = np.zeros(n, dtype=bool)
    sets = [np.array(sorted(m), dtype=np.intp) for m in members]
    first = maps_fn(sets)
    pos[sets[0]] = first[0]
    placed[sets[0]] = True
    alive = {0}
    shared_sets: list[NDArray[np.intp]] = []
    degenerate = 0
    failed: list[int] = []
    for level in _levels(tree):
        jobs: list[tuple[int, NDArray[np.intp], NDArray[np.intp]]] = []
        for p, c in level:
            if p not in alive:
                failed.append(c)
                continue
            nodes = sets[c]
            # Placed parent nodes not in the child's map, nearest to the child first.
            spare = own[p][~np.isin(own[p], nodes) & placed[own[p]]]
            spare = spare[np.argsort(d[np.ix_(spare, own[c])].min(axis=1), kind="stable")]
            spare = spare[:max_borrow]
            used = 0
            while planarity(pos[nodes[placed[nodes]]]) <= planarity_tol and used < spare.size:
                nodes = np.sort(np.append(nodes, spare[used]))
                used += 1
            degenerate += used > 0
            jobs.append((c, nodes, spare[used:]))
        grown = [b for b, job in enumerate(jobs) if job[1].size != sets[job[0]].size]
        rebuilt = dict(zip(grown, maps_fn([jobs[b][1] for b in grown]), strict=True)) if grown else {}
        maps = [rebuilt.get(b, first[job[0]]) for b, job in enumerate(jobs)]
        for (c, nodes, rest), coords in zip(jobs, maps, strict=True):
            tf = _fit(coords, pos, nodes, placed, reflection, planarity_tol)
            if isinstance(tf, GeometryError) and rest.size:
                # Spread in the placed frame but not in the child's own map: one retry
                # with every remaining parent node it may borrow.
                nodes = np.sort(np.concatenate([nodes, rest]))
                coords = maps_fn([nodes])[0]
                tf = _fit(coords, pos, nodes, placed, reflection, planarity_tol)
            if isinstance(tf, GeometryError):
                log.info("cluster %d not merged: %s", c, tf)
                failed.append(c)
                continue
            shared = placed[nodes]
            new = ~shared
            pos[nodes[new]] = tf.apply(coords[new])
            placed[nodes] = True
            members[c] = set(nodes.tolist())
            shared_sets.append(nodes[shared])
            alive.add(c)
    return MergeOutcome(
        positions=pos,
        public_nodes=shared_sets,
        members=[np.array(sorted(m), dtype=np.intp) for m in members],
        degenerate=int(degenerate),
        failed=failed,
    )


def merge_in_order(
    d: NDArray[np.float64],
    labels: NDArray[np.intp],
    order: list[tuple[int, int]],
    maps_fn: Callable[[list[NDArray[np.intp]]], list[NDArray[np.float64]]],
    *,
    per_side: int = 2,
    average_shared: bool = True,
    reflection: bool = True,
    borrow: bool = False,
    planarity_tol: float = 0.05,
    max_borrow: int = 8,
) -> MergeOutcome:
    """The paper's merge (§III-D): clusters joined one at a time, in ``order``.

    Every cluster's map is built on its own nodes plus the public nodes of each
    pair it is in (as in :func:`merge_cluster_maps`). The child's map is fitted onto
    the placed coordinates of the nodes it shares with them, x ↦ R x + t with
    R = U Vᵀ from the SVD of the cross-covariance (a reflection is admitted, as
    printed); its other nodes are placed at R p + t and every shared node moves to
    the mean ½(R p + t + p_q) of its two estimates.

    Parameters
    ----------
    d, labels, maps_fn, per_side
        As in :func:`merge_cluster_maps`.
    order : list of (parent, child)
        Merge order (:func:`localization.clustering.greedy_merge_order`, or any
        parent-before-child order such as :func:`~localization.clustering.merge_tree`'s).
    average_shared : bool
        Shared nodes at ½(R p + t + p_q) (printed); False keeps p_q (the parent's).
    reflection : bool
        R over O(3) (printed: R = U Vᵀ has no determinant fix); False = SO(3).
    borrow : bool
        Detect a coplanar shared set (``planarity_tol``) and enlarge it with placed
        parent nodes, as :func:`merge_cluster_maps` does (ours, DESIGN.md §6.5); False
        fits whatever the set is, failing only where no transform exists.
    """
    n = labels.size
    k = int(labels.max()) + 1
    own = [np.flatnonzero(labels == c) for c in range(k)]
    members = [set(o.tolist()) for o in own]
    for p, c in order:
        pub = public_nodes(own[p], own[c], d, per_side=per_side).tolist()
        members[p].update(pub)
        members[c].update(pub)
    sets = [np.array(sorted(m), dtype=np.intp) for m in members]
    maps = maps_fn(sets)
    pos = np.full((n, 3), np.nan)
    pos[sets[0]] = maps[0]
    placed = np.zeros(n, dtype=bool)
    placed[sets[0]] = True
    alive = {0}
    shared_sets: list[NDArray[np.intp]] = []
    degenerate = 0
    failed: list[int] = []
    tol = planarity_tol if borrow else 0.0
    for p, c in order:
        if p not in alive:
            failed.append(c)
            continue
        nodes, coords = sets[c], maps[c]
        spare = np.zeros(0, dtype=np.intp)
        if borrow:
            spare = own[p][~np.isin(own[p], nodes) & placed[own[p]]]
            spare = spare[np.argsort(d[np.ix_(spare, own[c])].min(axis=1), kind="stable")][:max_borrow]
            used = 0
            while planarity(pos[nodes[placed[nodes]]]) <= planarity_tol and used < spare.size:
                nodes = np.sort(np.append(nodes, spare[used]))
                used += 1
            if used:
                degenerate += 1
                coords = maps_fn([nodes])[0]
            spare = spare[used:]
        tf = _fit(coords, pos, nodes, placed, reflection, tol)
        if isinstance(tf, GeometryError) and spare.size:
            # as merge_cluster_maps: one retry with every parent node it may borrow
            nodes = np.sort(np.concatenate([nodes, spare]))
            coords = maps_fn([nodes])[0]
            tf = _fit(coords, pos, nodes, placed, reflection, tol)
        if isinstance(tf, GeometryError):
            log.info("cluster %d not merged: %s", c, tf)
            failed.append(c)
            continue
        shared = placed[nodes]
        moved = tf.apply(coords)
        if average_shared:
            pos[nodes[shared]] = 0.5 * (moved[shared] + pos[nodes[shared]])
        pos[nodes[~shared]] = moved[~shared]
        placed[nodes] = True
        members[c] = set(nodes.tolist())
        shared_sets.append(nodes[shared])
        alive.add(c)
    return MergeOutcome(
        positions=pos,
        public_nodes=shared_sets,
        members=[np.array(sorted(m), dtype=np.intp) for m in members],
        degenerate=int(degenerate),
        failed=failed,
    )
