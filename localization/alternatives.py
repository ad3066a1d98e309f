"""Second placements of weakly held UAVs that the mirror test does not propose.

A UAV held by a handful of neighbours that lie nearly in one plane — common in a flat
swarm — can have a second position far from its mirror image that fits its links
almost as well once the neighbours give a few metres; a generically globally rigid
graph does not exclude it at σ = 1 m. Measured on a flat 200-UAV graph at 8 links per
UAV (``swarmloc experiment geometry``): a UAV 310 m from its true position, its five
neighbours' plane 3 m thick, fitted its links with χ² 1.4 where the true position
gave 36 with the neighbours fixed and the same χ² as the estimate (±1) once they
were refitted; the mirror test saw no twin and the UAV was claimed localized.

:func:`second_positions` screens cheaply (Gauss–Newton of each UAV alone from several
starts, its neighbours fixed); the caller confirms a candidate by refitting its
neighbourhood (``pipeline._mirror_alternative``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .verify import _neighbour_table

__all__ = ["MAX_WEAK_LINKS", "SCREEN_CHI2", "second_positions"]

MAX_WEAK_LINKS = 8
"""UAVs with at most this many links to placed UAVs are screened (more links leave no
second fit in the trials measured; the screen's cost grows with the count)."""
SCREEN_CHI2 = 250.0
"""A second minimum whose χ² (neighbours fixed) exceeds the UAV's own by less than this
is handed on for the neighbourhood refit (10 × the decisive Δχ²: the measured case's
neighbours-fixed gap was 34, and every χ² unit a neighbour's few metres absorb)."""
_DIRECTIONS = np.array(
    [[s1 * a, s2 * b, 0.0] for a, b in ((1, 0), (0, 1), (0.7071, 0.7071), (0.7071, -0.7071)) for s1, s2 in ((1, 1), (-1, -1))]
    + [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]
)
"""Start directions from the neighbours' centroid: eight horizontal, up and down."""


def second_positions(
    positions: NDArray[np.float64],
    i: NDArray[np.intp],
    j: NDArray[np.intp],
    r: NDArray[np.float64],
    s: NDArray[np.float64],
    nodes: NDArray[np.intp],
    *,
    iters: int = 20,
) -> tuple[NDArray[np.intp], NDArray[np.float64], NDArray[np.float64]]:
    """Nodes with a second local minimum of their own links' χ² (neighbours fixed) within
    :data:`SCREEN_CHI2` of their position's, at least 5 σ away from it.

    Parameters
    ----------
    positions : ndarray, shape (n, 3)
        The map (NaN = unplaced; links to unplaced nodes must not be in ``i, j``).
    i, j, r, s : ndarray, shape (E,)
        The links (each once), their ranges and σ.
    nodes : ndarray of int
        The nodes to screen.

    Returns
    -------
    found : ndarray of int
        The nodes that have one.
    where : ndarray, shape (len(found), 3)
        Each one's best second position.
    gap : ndarray, shape (len(found),)
        Its χ² minus the node's own, neighbours fixed.
    """
    if nodes.size == 0 or i.size == 0:
        return nodes[:0], np.zeros((0, 3)), np.zeros(0)
    link, nb, valid = _neighbour_table(positions.shape[0], i, j, nodes)
    w = valid / np.where(valid, s[link], 1.0)
    q = positions[nb]  # (m, k, 3)
    q = np.where(valid[..., None], q, 0.0)
    rr = np.where(valid, r[link], 0.0)
    cnt = np.maximum(valid.sum(axis=1), 1)
    c = q.sum(axis=1) / cnt[:, None]
    reach = rr.sum(axis=1) / cnt  # the mean range: how far from the centroid to start
    x = positions[nodes]

    def chi2(y: NDArray[np.float64]) -> NDArray[np.float64]:  # (m, S, 3) -> (m, S)
        dist = np.linalg.norm(y[:, :, None, :] - q[:, None], axis=3)
        return (((dist - rr[:, None]) * w[:, None]) ** 2).sum(axis=2)

    y = c[:, None, :] + reach[:, None, None] * _DIRECTIONS[None]  # (m, S, 3)
    for _ in range(iters):  # Gauss–Newton from every start, neighbours fixed
        diff = y[:, :, None, :] - q[:, None]
        dist = np.maximum(np.linalg.norm(diff, axis=3), 1e-9)
        jac = diff / dist[..., None] * w[:, None, :, None]
        res = (dist - rr[:, None]) * w[:, None]
        h = np.einsum("mska,mskb->msab", jac, jac) + 1e-6 * np.eye(3)
        step = np.linalg.solve(h, -np.einsum("mska,msk->msa", jac, res)[..., None])[..., 0]
        step = np.clip(step, -200.0, 200.0)  # one step at most 200 m per axis: no jump across the swarm
        y = y + step
        if np.abs(step).max() < 1e-4:
            break
    here = chi2(x[:, None, :])[:, 0]
    there = chi2(y)
    typical = np.nanmedian(np.where(valid, s[link], np.nan), axis=1)
    far = np.linalg.norm(y - x[:, None, :], axis=2) > 5.0 * typical[:, None]
    there = np.where(far & np.isfinite(there), there, np.inf)
    best = np.argmin(there, axis=1)
    gap = there[np.arange(nodes.size), best] - here
    hit = (gap < SCREEN_CHI2) & (valid.sum(axis=1) >= 3)
    return nodes[hit], y[np.flatnonzero(hit), best[hit]], gap[hit]
