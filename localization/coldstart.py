"""A cold start for sparse, wide and nearly flat range graphs: patches, synchronized, grown.

Whole-swarm MDS starts (shortest paths, EDM completion) fold a swarm that is much
wider than it is thick, and least-squares refinement does not unfold it (it converges
from ~30 m of error, not ~100 m). This start never asks the whole graph for a global
embedding:

1. small globally rigid patches mapped and checked (:mod:`localization.patches`);
2. their orientations and translations solved together (:mod:`localization.sync`),
   one map per connected group of overlapping patches;
3. grown: the largest map is refined on its links, the other groups' maps are fitted
   onto it where they overlap, and nodes with >= 4 links into it are trilaterated —
   repeated until nothing more can be placed, even after a refit of the whole map.

Nodes it cannot place stay NaN.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from .patches import MAX_Z, choose_patches, map_patches
from .refine import fit_is_plausible, lm_direct
from .sync import DECISIVE_CHI2, merge_maps, place_leftovers, stitch

__all__ = ["patch_sync_map"]

_GROW_ROUNDS = 30
_MAX_BRIDGES = 3
GLOBAL_REFIT_GROWTH = 1.5
"""The whole map is refitted each time it has grown by this factor, and when the growth
stalls with UAVs of >= 4 links to it waiting (if it grew since its last refit): on the
bench's k-nearest swarms such a stall was the local settles' bends in 17 of 30 graphs
(no position of the waiting UAV fitted its links until the map was refitted), and the
UAVs it held back went to bridges, region maps, retries and a second cold start."""
WEAK_JOIN_SHARED = 4
"""A group joined on fewer shared UAVs than this hangs on cross links: its mirror
placement is tried at the solution (:func:`localization.pipeline._mirror_alternative`)."""
BRIDGE_MAX = 24
"""Up to this many stuck UAVs are placed jointly by multi-start fits; a larger stuck
region gets a cold start of its own."""


def _links(d: NDArray[np.float64]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Every measured link (i < j) in row-major order: filtering these by the placed
    nodes gives the same links, in the same order, as a mask over the (n, n) matrix, at
    the cost of the links instead of n²."""
    i, j = np.nonzero(np.triu(np.isfinite(d), k=1))
    return i, j


def _refine_placed(
    pos: NDArray[np.float64],
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    free: NDArray[np.bool_] | None = None,
    max_iter: int = 10,
    links: tuple[NDArray[np.intp], NDArray[np.intp]] | None = None,
) -> NDArray[np.float64]:
    """A few damped Gauss–Newton steps on the links between placed nodes; only ``free``
    nodes move (default: all placed). Enough to keep merges and trilateration accurate;
    the full refinement comes after the cold start. ``links``: every measured link
    (i < j, :func:`_links`), when the caller has them."""
    ok = np.isfinite(pos[:, 0])
    i, j = _links(d) if links is None else links
    keep = ok[i] & ok[j]
    i, j = i[keep], j[keep]
    if free is not None:
        touch = free[i] | free[j]
        i, j = i[touch], j[touch]
    if i.size == 0:
        return pos
    out = pos.copy()
    mov = ok if free is None else (free & ok)
    x, _, _, _ = lm_direct(
        np.where(ok[:, None], pos, 0.0), i, j, d[i, j], 1.0 / sigma[i, j], max_iter=max_iter, ftol=1e-4, free=mov
    )
    out[mov] = x[mov]
    return out


def _settle(
    pos: NDArray[np.float64],
    before: NDArray[np.bool_],
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    adj: NDArray[np.bool_],
    links: tuple[NDArray[np.intp], NDArray[np.intp]] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Let the nodes just added, and the placed nodes they link to, settle; return the
    settled map and the new nodes on a link that then misfits (|z| > MAX_Z), or all of
    them when the links they touch fail the χ² test.

    The caller undoes a growth step that does not fit: errors built on a wrong step
    cannot be refined away later.
    """
    new = np.isfinite(pos[:, 0]) & ~before
    free = new | (adj[new].any(axis=0) & before)
    links = _links(d) if links is None else links
    pos = _refine_placed(pos, d, sigma, free=free, links=links)
    ok = np.isfinite(pos[:, 0])
    i, j = links
    keep = ok[i] & ok[j] & (free[i] | free[j])
    i, j = i[keep], j[keep]
    z = (np.linalg.norm(pos[i] - pos[j], axis=1) - d[i, j]) / sigma[i, j]
    wrong = np.abs(z) > MAX_Z
    bad = np.zeros(len(pos), dtype=bool)
    bad[i[wrong]] = bad[j[wrong]] = True
    bad &= new
    if not wrong.any() and not fit_is_plausible(0.5 * float((z**2).sum()), i.size, int(free.sum())):
        bad = new
    elif wrong.any() and not bad.any():
        bad = new  # the misfit is between old nodes the new ones pulled: undo them all
    return pos, np.flatnonzero(bad)


def _bridge(
    pos: NDArray[np.float64],
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    adj: NDArray[np.bool_],
    rng: np.random.Generator,
    starts: int = 8,
) -> NDArray[np.float64] | None:
    """Place together the unplaced nodes that hang on the map by 1–3 links each.

    No one of them can be trilaterated, but jointly (their links to the map and to
    each other) they may be determined. Their positions are fitted together, the map
    held fixed, from ``starts`` random starts spread around their placed neighbours;
    the best fit is kept if every link it touches fits and no distinct fit is within
    ``DECISIVE_CHI2`` of it. Returns the map with them added, or None.
    """
    placed = np.isfinite(pos[:, 0])
    loose = ~placed & (adj & placed[None, :]).any(axis=1)
    # the unplaced nodes linked to the map, and the unplaced nodes linked to those
    group = loose | (~placed & (adj & loose[None, :]).any(axis=1))
    u = np.flatnonzero(group)
    if u.size < 2:
        return None
    # the map near them may need to give a little: their placed neighbours within two
    # hops move with them (a map that fits its own links can still be bent by metres)
    ring = placed & (adj & group[None, :]).any(axis=1)
    ring |= placed & (adj & ring[None, :]).any(axis=1)
    free = group | ring
    i, j = np.nonzero(np.triu(adj & (placed | group)[:, None] & (placed | group)[None, :], k=1))
    touch = free[i] | free[j]
    i, j = i[touch], j[touch]
    if (group[i] | group[j]).sum() < 3 * u.size + 3:  # fewer links than unknowns: not determined
        return None
    scale = float(np.median(d[i, j]))
    tol = 3.0 * float(np.median(sigma[i, j]))
    fits: list[tuple[float, NDArray[np.float64]]] = []
    agree = 0
    for _ in range(starts):
        x = np.where(placed[:, None], pos, np.nan)
        todo = list(u)
        while todo:  # breadth-first: each start near the mean of its placed/started neighbours
            progress = False
            for v in list(todo):
                nb = np.flatnonzero(adj[v] & np.isfinite(x[:, 0]))
                if nb.size:
                    x[v] = x[nb].mean(axis=0) + rng.normal(0.0, scale / 2.0, 3)
                    todo.remove(v)
                    progress = True
            if not progress:
                return None
        y, cost, _, _ = lm_direct(np.nan_to_num(x), i, j, d[i, j], 1.0 / sigma[i, j], max_iter=25, ftol=1e-6, free=free)
        z = (np.linalg.norm(y[i] - y[j], axis=1) - d[i, j]) / sigma[i, j]
        if not (np.abs(z).max() <= MAX_Z and fit_is_plausible(cost, i.size, int(free.sum()))):
            continue
        fit = (2.0 * cost, y[free])
        same = [f for f in fits if np.sqrt(((f[1] - fit[1]) ** 2).sum(axis=1).mean()) <= tol]
        if fits and not same and abs(fit[0] - min(f[0] for f in fits)) < DECISIVE_CHI2:
            return None  # two different placements fit as well: not decided
        fits.append(fit)
        agree += bool(same)
        if agree >= 2:  # three starts found the same placement: enough
            break
    if not fits:
        return None
    fits.sort(key=lambda f: f[0])
    best = fits[0]
    out = pos.copy()
    out[free] = best[1]
    return out


def _region_map(
    pos: NDArray[np.float64],
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    adj: NDArray[np.bool_],
    rng: np.random.Generator,
    *,
    cover: int,
    max_size: int,
    place_jointly: bool,
    refit_stalls: bool,
) -> NDArray[np.float64] | None:
    """A map (n, 3; NaN elsewhere) of every unplaced node with the placed nodes within
    two hops of them, from a cold start of that subgraph alone (its own patches)."""
    placed = np.isfinite(pos[:, 0])
    ring = placed & (adj & ~placed[None, :]).any(axis=1)
    ring |= placed & (adj & ring[None, :]).any(axis=1)
    nodes = np.flatnonzero(~placed | ring)
    sub, _ = patch_sync_map(
        d[np.ix_(nodes, nodes)], sigma[np.ix_(nodes, nodes)], rng=rng, cover=cover, max_size=max_size,
        place_jointly=place_jointly, refit_stalls=refit_stalls, _nested=True,
    )
    out = np.full_like(pos, np.nan)
    out[nodes] = sub
    return out if (np.isfinite(out[:, 0]) & ~placed).any() else None


def patch_sync_map(
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    *,
    rng: np.random.Generator,
    cover: int = 2,
    max_size: int = 20,
    place_jointly: bool = True,
    refit_stalls: bool = True,
    _nested: bool = False,
) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """Positions (n, 3) of a connected range graph from patches; NaN rows = not placed.

    Parameters
    ----------
    d : ndarray, shape (n, n)
        Symmetric ranges, ``np.inf`` = missing.
    sigma : ndarray, shape (n, n)
        Range std of each entry, metres.
    rng : numpy.random.Generator
        For the patches' rigidity tests.
    cover : int
        Patches per node to aim for.
    max_size : int
        Largest patch.
    place_jointly : bool
        When the growth gets stuck, place the few UAVs that hang on by 1–3 links jointly
        (:func:`_bridge`, eight random starts). Off, the growth stops there instead:
        what the refinement's second opinion would save (55–230 ms on flat-knn-200,
        where its bridges never fit) and what it would change is in docs/geometry.md.
    refit_stalls : bool
        When the growth stalls with UAVs of >= 4 links to the map waiting, refit the
        whole map and try again before calling it stuck (:data:`GLOBAL_REFIT_GROWTH`).
        The refinement's second opinion turns it off: it stays the check it was measured
        as (docs/geometry.md, "2026-12-18 (stop 24)").

    Returns
    -------
    positions : ndarray, shape (n, 3)
    info : dict
        Patch and stitch counts, grow rounds; ``late`` (bool, (n,)): the nodes not
        placed when the growth first got stuck — nothing placeable, the whole map refitted
        since it last grew — (placed by bridges, region maps or what grew from them, or
        not at all).
    """
    n = d.shape[0]
    sigma_m = float(np.median(sigma[np.isfinite(d) & ~np.eye(n, dtype=bool)]))
    patches = choose_patches(d, cover=cover, max_size=max_size)
    maps = map_patches(d, sigma, patches, rng=rng)
    info: dict[str, Any] = {
        "patches": len(patches),
        "patches_accepted": len(maps.members),
        "patches_rejected": {
            "rigidity": maps.rejected_rigidity,
            "fit": maps.rejected_fit,
            "weak": maps.rejected_weak,
        },
    }
    if not maps.members:
        info["placed"] = 0
        return np.full((n, 3), np.nan), info
    groups, sinfo = stitch(maps, n, sigma_m=sigma_m)
    info.update(pairs=sinfo.pairs, pairs_dropped=sinfo.pairs_dropped, patches_dropped=sinfo.patches_dropped, groups=len(groups))
    pos = groups[0]
    pending = [(g, -1) for g in groups[1:]]
    adj = np.isfinite(d)
    np.fill_diagonal(adj, False)
    links = _links(d)
    pos = _refine_placed(pos, d, sigma, links=links)
    rounds = rejected = 0
    bridges = 0
    weak: list[NDArray[np.intp]] = []
    refit_at = int(np.isfinite(pos[:, 0]).sum())
    late: NDArray[np.bool_] | None = None  # the nodes not placed when the growth first got stuck
    tried: dict[bytes, list[tuple[NDArray[np.float64], float]]] = {}  # trilaterations, by their inputs
    for rounds in range(1, _GROW_ROUNDS + 1):  # noqa: B007
        before = np.isfinite(pos[:, 0])
        still = []
        for other, tried_at in pending:
            # retry a group only when the map around it has grown since it last failed
            placed = np.isfinite(pos[:, 0])
            inside = np.isfinite(other[:, 0])
            context = int((adj[inside] & placed).sum()) + int((inside & placed).sum())
            if context == tried_at:
                still.append((other, tried_at))
                continue
            merged = merge_maps(pos, other, d, sigma, tol_m=10.0 * sigma_m)
            if merged is not None:
                merged, bad = _settle(merged, placed, d, sigma, adj, links)
                if not bad.size:
                    if (inside & placed).sum() < WEAK_JOIN_SHARED:
                        # joined mostly by cross links: the checks will try its mirror
                        weak.append(np.flatnonzero(np.isfinite(merged[:, 0]) & ~placed))
                    pos = merged
                    if np.isfinite(pos[:, 0]).sum() >= GLOBAL_REFIT_GROWTH * refit_at:
                        # local settles keep each join right but let a long chain of
                        # joins bend; a global refit now and then straightens it
                        pos = _refine_placed(pos, d, sigma, links=links)
                        refit_at = int(np.isfinite(pos[:, 0]).sum())
                    continue
                rejected += 1
            still.append((other, context))
        pending = still
        grown = place_leftovers(pos, d, sigma, memo=tried)
        placed = np.isfinite(pos[:, 0])
        for _ in range(3):  # drop the new nodes whose links do not fit, and try again
            if not (np.isfinite(grown[:, 0]) & ~placed).any():
                break
            settled, bad = _settle(grown, placed, d, sigma, adj, links)
            if not bad.size:
                pos = settled
                break
            rejected += int(bad.size)
            grown[bad] = np.nan
        if np.isfinite(pos[:, 0]).sum() == before.sum():
            n_placed = int(before.sum())
            if refit_stalls and n_placed > refit_at and ((adj & before[None, :]).sum(axis=1)[~before] >= 4).any():
                # UAVs with >= 4 links to the map that no position fits may only see the
                # local settles' bends: refit the whole map before calling it stuck
                # (GLOBAL_REFIT_GROWTH)
                pos = _refine_placed(pos, d, sigma, links=links)
                refit_at = n_placed
                continue
            if late is None:
                late = ~np.isfinite(pos[:, 0])
            if bridges >= _MAX_BRIDGES:
                break
            bridges += 1
            # stuck: the rest hang on by 1-3 links per UAV. A few such UAVs are placed
            # jointly; a whole region is mapped on its own, with the placed UAVs around
            # it, and that map merged as one more group.
            placed = np.isfinite(pos[:, 0])
            loose = ~placed & (adj & placed[None, :]).any(axis=1)
            if int((loose | (~placed & (adj & loose[None, :]).any(axis=1))).sum()) <= BRIDGE_MAX:
                bridge = _bridge(pos, d, sigma, adj, rng) if place_jointly else None
                if bridge is None:
                    break
                pos = bridge
                info["bridges"] = info.get("bridges", 0) + 1
            elif _nested:
                break
            else:
                region = _region_map(
                    pos, d, sigma, adj, rng, cover=cover, max_size=max_size, place_jointly=place_jointly,
                    refit_stalls=refit_stalls,
                )
                if region is None:
                    break
                pending.append((region, -1))
                info["regions"] = info.get("regions", 0) + 1
    info["steps_rejected"] = rejected
    info["weak_joins"] = weak
    info["grow_rounds"] = rounds
    info["placed"] = int(np.isfinite(pos[:, 0]).sum())
    info["late"] = ~np.isfinite(pos[:, 0]) if late is None else late
    return pos, info
