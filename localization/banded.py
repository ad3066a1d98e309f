"""Per-node blocks of the inverse Fisher information of a large, sparse range graph.

The dense route (:func:`localization.crlb.position_covariance` below ``BANDED_ABOVE``
nodes) forms all of J⁺: a 3L × 3L Cholesky and triangular inverse, ~1 s at L = 1000.
Only the 3 × 3 diagonal blocks are wanted. A swarm's range graph is local (radio range,
k nearest): ordered by reverse Cuthill–McKee it is *banded*, with half-bandwidth b of a
few hundred coordinates whatever L. Then, with the gauge fixed by pinning six
coordinates of three well-spread nodes:

1. J_red = L Lᵀ, a banded Cholesky, O(L b²);
2. the diagonal blocks of Z = J_red⁻¹ by the blocked Takahashi recurrence, from the last
   block column back (blocks of ≥ b rows, so only the next block is coupled):
   Z_RJ = −Z_RR L_RJ L_JJ⁻¹ and Z_JJ = L_JJ⁻ᵀ (L_JJ⁻¹ − L_RJᵀ Z_RJ), O(L b²);
3. the rigid fit on the gauge nodes applied to the pinned-gauge covariance C (any gauge's
   covariance maps to the same Q C Qᵀ), with C N computed by six banded solves.
"""

from __future__ import annotations

import itertools

import numpy as np
import scipy.linalg
import scipy.sparse
from numpy.typing import NDArray
from scipy.sparse.csgraph import reverse_cuthill_mckee

__all__ = ["BANDED_ABOVE", "BANDED_MAX_DEGREE", "node_covariance_banded"]

BANDED_ABOVE = 250
"""Nodes above which the banded route is taken (below it the dense one is as fast)."""
BANDED_MAX_DEGREE = 60
"""Mean links per node above which the band is too wide to gain (a dense graph)."""


def _pins(p: NDArray[np.float64]) -> tuple[list[int], list[int]]:
    """Six coordinates (node indices, axes) that fix the gauge well: all three of a node
    A, two of B and one of C, spread far apart, axes chosen for the best conditioning."""
    c = p.mean(axis=0)
    a = int(np.argmax(np.linalg.norm(p - c, axis=1)))
    b = int(np.argmax(np.linalg.norm(p - p[a], axis=1)))
    ab = p[b] - p[a]
    off = np.cross(p - p[a], ab / np.linalg.norm(ab))
    cc = int(np.argmax(np.linalg.norm(off, axis=1)))
    best, choice = -1.0, None
    for k3 in range(3):
        for pair in ((0, 1), (0, 2), (1, 2)):
            # rows: how a small rotation ω moves the pinned coordinates of B and C
            rows = [np.cross(np.eye(3)[k], ab) for k in pair]  # e_k·(ω × ab) = ω·(ab × e_k)
            rows = [-r for r in rows]
            rows.append(-np.cross(np.eye(3)[k3], p[cc] - p[a]))
            s = np.linalg.svd(np.array(rows), compute_uv=False)[-1]
            if s > best:
                best, choice = s, (pair, k3)
    assert choice is not None
    (k1, k2), k3 = choice
    return [a, a, a, b, b, cc], [0, 1, 2, k1, k2, k3]


def node_covariance_banded(
    p: NDArray[np.float64],
    i: NDArray[np.intp],
    j: NDArray[np.intp],
    w: NDArray[np.float64],
    gauge: NDArray[np.bool_],
    basis: NDArray[np.float64],
) -> NDArray[np.float64] | None:
    """3 × 3 covariance blocks Q C Qᵀ of every node (see the module docstring).

    Parameters
    ----------
    p : ndarray, shape (L, 3)
    i, j : ndarray of int, shape (E,)
        Links, each once.
    w : ndarray, shape (E,)
        1/σ² per link.
    gauge : ndarray of bool, shape (L,)
        Nodes the rigid fit uses.
    basis : ndarray, shape (3L, 6)
        Orthonormal gauge basis N (:func:`localization.crlb.gauge_basis`).

    Returns
    -------
    ndarray, shape (L, 3, 3), or None when J_red is not positive definite (flexible).
    """
    n = p.shape[0]
    adj = scipy.sparse.coo_matrix((np.ones(i.size), (i, j)), shape=(n, n))
    order = reverse_cuthill_mckee((adj + adj.T).tocsr(), symmetric_mode=True)
    rank = np.empty(n, dtype=np.intp)
    rank[order] = np.arange(n)
    pin_nodes, pin_axes = _pins(p)
    pinned = np.zeros((n, 3), dtype=bool)
    pinned[pin_nodes, pin_axes] = True
    # reduced coordinates: nodes in RCM order, x y z within a node, pinned ones left out
    coord_of = np.full((n, 3), -1, dtype=np.intp)
    keep = ~pinned[order].ravel()
    coord_of[order] = np.where(keep, np.cumsum(keep) - 1, -1).reshape(n, 3)
    m = int(keep.sum())
    diff = p[i] - p[j]
    u = diff / np.linalg.norm(diff, axis=1, keepdims=True)
    blk = w[:, None, None] * u[:, :, None] * u[:, None, :]
    rows, cols, vals = [], [], []
    for a_node, b_node, sign in ((i, i, 1.0), (j, j, 1.0), (i, j, -1.0), (j, i, -1.0)):
        r = coord_of[a_node][:, :, None].repeat(3, axis=2)
        c = coord_of[b_node][:, None, :].repeat(3, axis=1)
        ok = (r >= 0) & (c >= 0)
        rows.append(r[ok])
        cols.append(c[ok])
        vals.append(sign * blk[ok])
    jr = scipy.sparse.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m, m)
    ).tocsr()
    jr.sum_duplicates()
    coo = scipy.sparse.tril(jr).tocoo()
    bw = int((coo.row - coo.col).max())
    ab = np.zeros((bw + 1, m))
    ab[coo.row - coo.col, coo.col] = coo.data
    scale = float(ab[0].mean())
    try:
        lb = scipy.linalg.cholesky_banded(ab / scale, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        return None
    # blocks of >= bw rows, cut at node boundaries so no node straddles two blocks
    node_end = np.cumsum(keep.reshape(n, 3).sum(axis=1))  # reduced index after each RCM node
    cuts = [0]
    while cuts[-1] < m:
        want = cuts[-1] + max(bw, 1)
        k = int(np.searchsorted(node_end, want, side="left"))
        cuts.append(int(node_end[min(k, n - 1)]) if want < m else m)
    blocks = list(itertools.pairwise(cuts))

    def dense_l(r0: int, r1: int, c0: int, c1: int) -> NDArray[np.float64]:
        """L[r0:r1, c0:c1] from the band storage (zero outside the band)."""
        rr = np.arange(r0, r1)[:, None]
        cc = np.arange(c0, c1)[None, :]
        off = rr - cc
        inside = (off >= 0) & (off <= bw)
        return np.where(inside, lb[np.clip(off, 0, bw), np.broadcast_to(cc, off.shape)], 0.0)

    zdiag: list[NDArray[np.float64] | None] = [None] * len(blocks)
    j0, j1 = blocks[-1]
    ljj = dense_l(j0, j1, j0, j1)
    x = scipy.linalg.solve_triangular(ljj, np.eye(j1 - j0), lower=True, check_finite=False)
    zdiag[-1] = x.T @ x
    for k in range(len(blocks) - 2, -1, -1):
        j0, j1 = blocks[k]
        r0, r1 = blocks[k + 1]
        ljj = dense_l(j0, j1, j0, j1)
        lrj = dense_l(r0, r1, j0, j1)
        x = scipy.linalg.solve_triangular(ljj, np.eye(j1 - j0), lower=True, check_finite=False)
        zrj = -(zdiag[k + 1] @ lrj) @ x  # type: ignore[operator]
        zdiag[k] = x.T @ (x - lrj.T @ zrj)
    # C blocks per node (pinned coordinates: zero rows and columns), undo the scaling
    cov = np.zeros((n, 3, 3))
    starts = np.array(cuts[:-1])
    live = coord_of >= 0  # (L, 3)
    first = np.where(live, coord_of, np.iinfo(np.intp).max).min(axis=1)
    blk_of = np.searchsorted(starts, first, side="right") - 1  # a node never straddles blocks
    for k, (b0, _) in enumerate(blocks):
        nodes = np.flatnonzero(blk_of == k)
        if not nodes.size:
            continue
        loc = np.where(live[nodes], coord_of[nodes] - b0, 0)  # (q, 3)
        z = zdiag[k][loc[:, :, None], loc[:, None, :]]  # type: ignore[index]
        mask = live[nodes][:, :, None] & live[nodes][:, None, :]
        cov[nodes] = np.where(mask, z, 0.0) / scale
    # Q C Qᵀ with Q = I − N K, K = (N_gᵀ N_g)⁻¹ N_gᵀ S_g
    ng = np.where(np.repeat(gauge, 3)[:, None], basis, 0.0)
    kk = np.linalg.solve(ng.T @ ng, ng.T)  # (6, 3L)
    rhs = np.zeros((m, 6))
    live_all = coord_of.ravel() >= 0
    rhs[coord_of.ravel()[live_all]] = kk.T[live_all]
    ck = scipy.linalg.cho_solve_banded((lb, True), rhs, check_finite=False) / scale  # C Kᵀ, reduced
    ckt = np.zeros((3 * n, 6))
    ckt[live_all] = ck[coord_of.ravel()[live_all]]
    kck = kk @ ckt  # (6, 6)
    nb = basis.reshape(n, 3, 6)
    ckn = ckt.reshape(n, 3, 6)  # rows of C Kᵀ at each node
    cross = np.einsum("iak,ibk->iab", ckn, nb)  # C_i Kᵀ N_iᵀ
    return cov - cross - np.transpose(cross, (0, 2, 1)) + np.einsum("iak,kl,ibl->iab", nb, kck, nb)
