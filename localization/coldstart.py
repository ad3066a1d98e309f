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
   repeated until nothing more can be placed.

Nodes it cannot place stay NaN.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from .patches import choose_patches, map_patches
from .refine import lm_direct
from .sync import merge_maps, place_leftovers, stitch

__all__ = ["patch_sync_map"]

_GROW_ROUNDS = 30


def _refine_placed(
    pos: NDArray[np.float64],
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    free: NDArray[np.bool_] | None = None,
    max_iter: int = 10,
) -> NDArray[np.float64]:
    """A few damped Gauss–Newton steps on the links between placed nodes; only ``free``
    nodes move (default: all placed). Enough to keep merges and trilateration accurate;
    the full refinement comes after the cold start."""
    ok = np.isfinite(pos[:, 0])
    i, j = np.nonzero(np.triu(np.isfinite(d) & ok[:, None] & ok[None, :], k=1))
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


def patch_sync_map(
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    *,
    rng: np.random.Generator,
    cover: int = 2,
    max_size: int = 20,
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

    Returns
    -------
    positions : ndarray, shape (n, 3)
    info : dict
        Patch and stitch counts, grow rounds.
    """
    n = d.shape[0]
    sigma_m = float(np.median(sigma[np.isfinite(d) & ~np.eye(n, dtype=bool)]))
    import os
    cover = int(os.environ.get("COVER", cover)); max_size = int(os.environ.get("MAXS", max_size))
    patches = choose_patches(d, cover=cover, max_size=max_size, grow=bool(int(os.environ.get("GROW", 0))))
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
    pos, pending = groups[0], groups[1:]
    adj = np.isfinite(d)
    np.fill_diagonal(adj, False)
    pos = _refine_placed(pos, d, sigma)
    rounds = 0
    decisive = True
    for rounds in range(1, _GROW_ROUNDS + 1):  # noqa: B007
        before = np.isfinite(pos[:, 0])
        still = []
        for other in pending:
            merged = merge_maps(pos, other, d, sigma, tol_m=10.0 * sigma_m)
            if merged is None:
                still.append(other)
            else:
                pos = merged
        pending = still
        pos = place_leftovers(pos, d, sigma, decisive=decisive)
        new = np.isfinite(pos[:, 0]) & ~before
        if not new.any():
            if not decisive:
                break
            # stuck: the rest have only mirror-ambiguous fits; take the better one and
            # leave it to the refinement and the final checks
            decisive = False
            continue
        # the new nodes and the placed nodes they link to settle; the rest hold still
        pos = _refine_placed(pos, d, sigma, free=new | (adj[new].any(axis=0) & before))
    info["grow_rounds"] = rounds
    info["placed"] = int(np.isfinite(pos[:, 0]).sum())
    return pos, info
