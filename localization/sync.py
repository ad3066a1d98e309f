"""Stitching patch maps into one: orientations synchronized at once, then translations.

Each pair of patches sharing >= ``MIN_OVERLAP`` well-spread nodes gives a relative
orthogonal transform R_ab (reflection allowed: MDS maps have no handedness) with
y_a ≈ R_ab y_b + t_ab. The global orientations O_a (x = O_a y_a + t_a) must satisfy
R_ab = O_aᵀ O_b for every pair; all pairs are reconciled together by the eigenvector
method of O(d) synchronization (Singer 2011; 3D-ASAP, Cucuringu, Lipman & Singer
2012) instead of along a spanning tree, where one bad edge corrupts a whole branch:
with H the block matrix of w_ab R_ab and D its block degrees, V = [O_1ᵀ; …; O_Pᵀ]
solves H V = D V, so the top three eigenvectors of D^{-1/2} H D^{-1/2}, each 3 × 3
block projected onto O(3), estimate it, polished by projected power iterations.
Translations and node positions then follow from one sparse linear least-squares
problem, x_i − t_a = O_a y_ai over every (patch, member). Pairs that disagree with
the consensus and patches that do not fit it are dropped and the steps repeated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import NDArray
from scipy.linalg import lapack
from scipy.sparse.csgraph import connected_components

from swarmloc.errors import GeometryError

from .patches import MAX_Z, PatchMaps
from .procrustes import rigid_fit

__all__ = ["MIN_OVERLAP", "StitchInfo", "contradicted", "merge_maps", "place_leftovers", "polar", "stitch", "synchronize"]

MIN_OVERLAP = 5
MIN_THICKNESS_SIGMAS = 5.0
"""A shared set thinner (RMS distance from its best plane) than this many σ cannot tell
a transform from its mirror image."""
PAIR_MISFIT = 3.0
"""A pair's misfit on its shared nodes may be this many times what the two patches'
predicted errors explain (plus one σ)."""
ROTATION_TOL = 0.1
"""Frobenius distance between a pair's own transform and the synchronized one above
which the pair is an outlier (a local map is good to ~σ over hundreds of metres:
rotation errors of ~0.01)."""
_ROUNDS = 4
DENSE_EIG_MAX = 900
"""Up to this size the synchronization's top eigenvectors come from a dense solver (tens
of ms); ARPACK took ~2000 iterations on the chain-like patch graphs of wide swarms."""


def polar(m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Nearest orthogonal matrix (reflections allowed) to each 3 × 3 block, shape (..., 3, 3)."""
    u, _, vt = np.linalg.svd(m)
    return u @ vt


@dataclass
class StitchInfo:
    """What :func:`stitch` did (for ``LocalizationResult.info``)."""

    patches: int = 0
    pairs: int = 0
    pairs_dropped: int = 0
    patches_dropped: int = 0
    patch_components: int = 0
    placed: int = 0
    notes: list[str] = field(default_factory=list)


def _pairs(
    maps: PatchMaps, n: int, sigma_m: float
) -> list[tuple[int, int, NDArray[np.float64], float]]:
    """(a, b, R_ab, weight) for every usable overlapping pair.

    A pair is usable when its shared nodes are thick enough to fix a reflection and
    the two local maps agree on them as well as their own predicted errors allow.
    """
    pn = len(maps.members)
    rows = np.concatenate([np.full(p.size, k) for k, p in enumerate(maps.members)])
    cols = np.concatenate(maps.members)
    inc = scipy.sparse.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(pn, n))
    overlap = (inc @ inc.T).tocoo()
    out = []
    for a, b, k in zip(overlap.row, overlap.col, overlap.data, strict=True):
        if a >= b or k < MIN_OVERLAP:
            continue
        shared, ia, ib = np.intersect1d(
            maps.members[a], maps.members[b], assume_unique=True, return_indices=True
        )
        ya, yb = maps.coords[a][ia], maps.coords[b][ib]
        thick = np.linalg.svd(ya - ya.mean(axis=0), compute_uv=False)[2] / np.sqrt(shared.size)
        if thick < MIN_THICKNESS_SIGMAS * sigma_m:
            continue
        try:
            tf = rigid_fit(yb, ya)
        except GeometryError:
            continue
        rms = float(np.sqrt(((tf.apply(yb) - ya) ** 2).sum(axis=1).mean()))
        expected = float(np.sqrt(np.mean(maps.std[a][ia] ** 2 + maps.std[b][ib] ** 2)))
        if rms > PAIR_MISFIT * expected + sigma_m:
            continue
        out.append((int(a), int(b), tf.rotation, float(shared.size)))
    return out


def _sync_matrix(
    n_patches: int, pairs: list[tuple[int, int, NDArray[np.float64], float]]
) -> tuple[scipy.sparse.csr_matrix, NDArray[np.float64]]:
    """H (3P × 3P, sparse: block (a, b) = w R_ab, block (b, a) = w R_abᵀ) and the block
    degrees D (P,), from every pair's blocks in pair order (as a loop over the pairs
    would list them)."""
    a = np.array([p[0] for p in pairs], dtype=np.intp)
    b = np.array([p[1] for p in pairs], dtype=np.intp)
    r = np.array([p[2] for p in pairs], dtype=np.float64)
    w = np.array([p[3] for p in pairs], dtype=np.float64)
    blocks = np.stack([r, np.swapaxes(r, 1, 2)], axis=1) * w[:, None, None, None]  # (E, 2, 3, 3)
    row_block = np.stack([a, b], axis=1)[:, :, None, None]
    col_block = np.stack([b, a], axis=1)[:, :, None, None]
    three = np.arange(3)
    rows = np.broadcast_to(3 * row_block + three[:, None], blocks.shape).ravel()
    cols = np.broadcast_to(3 * col_block + three[None, :], blocks.shape).ravel()
    h = scipy.sparse.csr_matrix((blocks.ravel(), (rows, cols)), shape=(3 * n_patches, 3 * n_patches))
    # each degree summed in pair order, from 0, as deg[a] += w; deg[b] += w would
    deg = np.bincount(np.stack([a, b], axis=1).ravel(), weights=np.repeat(w, 2), minlength=n_patches)
    return h, deg.astype(np.float64)


def synchronize(
    n_patches: int, pairs: list[tuple[int, int, NDArray[np.float64], float]], *, iters: int = 10
) -> NDArray[np.float64]:
    """Orientations O_a, shape (P, 3, 3), with R_ab ≈ O_aᵀ O_b (one connected patch graph)."""
    h, deg = _sync_matrix(n_patches, pairs)
    dm = np.repeat(deg, 3)
    scale = 1.0 / np.sqrt(dm)
    if 3 * n_patches <= DENSE_EIG_MAX:
        size = 3 * n_patches
        # D^{-1/2} H D^{-1/2} entry by entry, (s_i h_ij) s_j: the products the sparse
        # s @ h @ s forms (+ 0.0: its sums start at +0, so no entry is a negative zero)
        a_dense = (scale[:, None] * h.toarray()) * scale[None, :] + 0.0
        _, z = scipy.linalg.eigh(a_dense, subset_by_index=[size - 3, size - 1], driver="evr")
    else:
        s = scipy.sparse.diags(scale)
        v0 = np.random.default_rng(0).standard_normal(3 * n_patches)
        _lam, z = scipy.sparse.linalg.eigsh(s @ h @ s, k=3, which="LA", v0=v0)
    v = polar((z / np.sqrt(dm)[:, None]).reshape(n_patches, 3, 3))
    for _ in range(iters):  # projected power iterations: V ← polar(D⁻¹ H V)
        v = polar((h @ v.reshape(3 * n_patches, 3)).reshape(n_patches, 3, 3))
    # blocks hold O_aᵀ; fix the global gauge so that patch 0 keeps its own frame
    o = np.transpose(v, (0, 2, 1))
    return np.einsum("ij,pjk->pik", o[0].T, o)


def _translations(
    maps: PatchMaps, use: NDArray[np.intp], o: NDArray[np.float64], n: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Least-squares x_i − t_a = O_a y_ai; returns positions (n, 3; NaN = uncovered)
    and the RMS misfit of each used patch."""
    rows_a = np.concatenate([np.full(maps.members[a].size, k) for k, a in enumerate(use)])
    nodes = np.concatenate([maps.members[a] for a in use])
    target = np.concatenate([maps.coords[a] @ o[k].T for k, a in enumerate(use)])
    covered, node_col = np.unique(nodes, return_inverse=True)
    m, nc, pn = nodes.size, covered.size, use.size
    # unknowns: x of covered nodes, then t_1..t_{P-1} (t_0 = 0 fixes the translation)
    eq = np.arange(m)
    t_col = nc + rows_a - 1
    has_t = rows_a > 0
    a = scipy.sparse.csr_matrix(
        (
            np.concatenate([np.ones(m), -np.ones(int(has_t.sum()))]),
            (np.concatenate([eq, eq[has_t]]), np.concatenate([node_col, t_col[has_t]])),
        ),
        shape=(m, nc + pn - 1),
    )
    ata = (a.T @ a).tocsc()
    sol = scipy.sparse.linalg.splu(ata).solve(np.asarray(a.T @ target))
    x = sol[:nc]
    t = np.vstack([np.zeros((1, 3)), sol[nc:]])
    miss = x[node_col] - t[rows_a] - target
    err = np.sqrt(np.bincount(rows_a, weights=(miss**2).sum(axis=1), minlength=pn) / np.bincount(rows_a, minlength=pn))
    pos = np.full((n, 3), np.nan)
    pos[covered] = x
    return pos, err


def stitch(
    maps: PatchMaps, n: int, *, sigma_m: float
) -> tuple[list[NDArray[np.float64]], StitchInfo]:
    """One map per connected group of overlapping patches, largest first.

    Parameters
    ----------
    maps : PatchMaps
    n : int
        Number of nodes.
    sigma_m : float
        A typical range σ in metres (thresholds scale with it).

    Returns
    -------
    maps : list of ndarray, shape (n, 3)
        Positions in each group's own frame, NaN rows for nodes outside it.
    info : StitchInfo
    """
    info = StitchInfo(patches=len(maps.members))
    pn = len(maps.members)
    alive = np.ones(pn, dtype=bool)
    all_pairs = _pairs(maps, n, sigma_m)
    info.pairs = len(all_pairs)
    bad_pairs: set[tuple[int, int]] = set()
    out: list[NDArray[np.float64]] = []
    for _ in range(_ROUNDS):
        pairs = [p for p in all_pairs if alive[p[0]] and alive[p[1]] and (p[0], p[1]) not in bad_pairs]
        g = scipy.sparse.coo_matrix(
            (np.ones(len(pairs)), ([p[0] for p in pairs], [p[1] for p in pairs])), shape=(pn, pn)
        )
        _, lab = connected_components(g, directed=False)
        out, changed = [], False
        for comp in np.unique(lab[alive]):
            use = np.flatnonzero((lab == comp) & alive)
            if use.size == 1:
                pos = np.full((n, 3), np.nan)
                pos[maps.members[use[0]]] = maps.coords[use[0]]
                out.append(pos)
                continue
            remap = {int(a): k for k, a in enumerate(use)}
            sub = [(remap[a], remap[b], r, w) for a, b, r, w in pairs if a in remap and b in remap]
            o = synchronize(use.size, sub)
            wrong = [
                (int(use[a]), int(use[b]))
                for a, b, r, _ in sub
                if np.linalg.norm(r - o[a].T @ o[b]) > ROTATION_TOL
            ]
            pos, err = _translations(maps, use, o, n)
            expected = np.array([np.sqrt(np.mean(maps.std[a] ** 2)) for a in use])
            bad = use[err > PAIR_MISFIT * expected + sigma_m]
            if wrong or bad.size:
                changed = True
                bad_pairs.update(wrong)
                info.pairs_dropped += len(wrong)
                alive[bad] = False
                info.patches_dropped += int(bad.size)
            out.append(pos)
        if not changed:
            break
    out.sort(key=lambda p: -int(np.isfinite(p[:, 0]).sum()))
    info.patch_components = len(out)
    info.placed = int(np.isfinite(out[0][:, 0]).sum()) if out else 0
    return out, info


def place_leftovers(
    pos: NDArray[np.float64],
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    *,
    min_links: int = 4,
    decisive: bool = True,
    memo: dict[bytes, list[tuple[NDArray[np.float64], float]]] | None = None,
) -> NDArray[np.float64]:
    """One pass of trilateration: every unplaced node with >= ``min_links`` links to the
    nodes placed *before the pass* (so that no error is built on a fresh guess).

    Each node is fitted on those links by Gauss–Newton from the linear multilateration
    solution and from its mirror image through the neighbours' best plane. With
    ``decisive`` a node is placed only when exactly one of the two passes the
    largest-residual test or one fits clearly better (Δχ² >= ``DECISIVE_CHI2``): with
    nearly coplanar neighbours both fit, and a wrong pick is a fold that refinement
    cannot undo — such nodes wait for more placed neighbours.

    ``memo`` (a dict the caller keeps over repeated passes): each node's fits by its
    neighbours' positions, ranges and σ — a node whose neighbourhood has not changed
    since the last pass is not fitted again.
    """
    adj = np.isfinite(d)
    np.fill_diagonal(adj, False)
    placed = np.isfinite(pos[:, 0])
    links = (adj & placed[None, :]).sum(axis=1)
    out = pos.copy()
    for v in np.flatnonzero(~placed & (links >= min_links)):
        nb = np.flatnonzero(adj[v] & placed)
        fits = sorted(_trilaterate_memo(memo, pos[nb], d[v, nb], sigma[v, nb]), key=lambda f: f[1])
        if not fits:
            continue
        if decisive and len(fits) > 1 and fits[1][1] - fits[0][1] < DECISIVE_CHI2:
            continue
        out[v] = fits[0][0]
    return out


DECISIVE_CHI2 = 25.0


def contradicted(
    pos: NDArray[np.float64],
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    *,
    min_links: int = 4,
    memo: dict[bytes, list[tuple[NDArray[np.float64], float]]] | None = None,
) -> NDArray[np.intp]:
    """Unplaced nodes with >= ``min_links`` links to the map for which no position fits
    them (largest residual > MAX_Z): evidence that the map is wrong around them.
    ``memo`` as in :func:`place_leftovers`."""
    adj = np.isfinite(d)
    np.fill_diagonal(adj, False)
    placed = np.isfinite(pos[:, 0])
    out = []
    for v in np.flatnonzero(~placed & ((adj & placed[None, :]).sum(axis=1) >= min_links)):
        nb = np.flatnonzero(adj[v] & placed)
        if not _trilaterate_memo(memo, pos[nb], d[v, nb], sigma[v, nb]):
            out.append(v)
    return np.asarray(out, dtype=np.intp)


def _trilaterate_memo(
    memo: dict[bytes, list[tuple[NDArray[np.float64], float]]] | None,
    p: NDArray[np.float64],
    r: NDArray[np.float64],
    s: NDArray[np.float64],
) -> list[tuple[NDArray[np.float64], float]]:
    """:func:`_trilaterate`, looked up in ``memo`` by its inputs first (it is a pure
    function of them, so a hit is the same result)."""
    if memo is None:
        return _trilaterate(p, r, s)
    key = b"".join((np.ascontiguousarray(p).tobytes(), r.tobytes(), s.tobytes()))  # k × 40 bytes
    if key not in memo:
        memo[key] = _trilaterate(p, r, s)
    return memo[key]


_GELSD_LWORK: dict[int, tuple[int, int]] = {}


def _lstsq3(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.linalg.lstsq(a, b, rcond=None)[0]`` of an (m, 3) system, m >= 3: the same
    LAPACK ``dgelsd`` with the same cut-off and its optimal workspace (bit-identical on
    20 000 random systems), without numpy's per-call wrapping (16 → 7 µs; the
    trilateration's Gauss–Newton calls it ~20 times per node and start)."""
    m = a.shape[0]
    rcond = np.finfo(np.float64).eps * max(m, 3)
    if m not in _GELSD_LWORK:
        work, iwork, _ = lapack.dgelsd_lwork(m, 3, 1, rcond)
        _GELSD_LWORK[m] = (int(work), int(iwork))
    lwork, liwork = _GELSD_LWORK[m]
    x, _, _, info = lapack.dgelsd(a, b, lwork, liwork, rcond)
    if info != 0:  # not converged (or a bad argument): numpy's own error path
        return np.linalg.lstsq(a, b, rcond=None)[0]
    return x[:3]


def _row_norms(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.linalg.norm(v, axis=1)`` (its own formula: sqrt of the row sums of v·v)."""
    return np.sqrt(np.add.reduce(v * v, axis=1))


def _trilaterate(
    p: NDArray[np.float64], r: NDArray[np.float64], s: NDArray[np.float64]
) -> list[tuple[NDArray[np.float64], float]]:
    """Acceptable (position, χ²) fits of one node from the linear solution and its mirror."""
    if len(p) < 3:
        return []
    c = p.mean(axis=0)
    q = p - c
    # |x − q_k|² = r_k², differenced against the mean equation: linear in x
    rhs = (q**2).sum(axis=1) - r**2
    x_lin = _lstsq3(2.0 * (q - q.mean(axis=0)), rhs - rhs.mean())
    normal = np.linalg.svd(q, full_matrices=False)[2][2]
    mirror = x_lin - 2.0 * (x_lin @ normal) * normal
    fits = []
    for x0 in (x_lin, mirror):
        x = x0.copy()
        for _ in range(20):
            diff = x - q
            dist = np.maximum(_row_norms(diff), 1e-9)
            res = (dist - r) / s
            jac = diff / dist[:, None] / s[:, None]
            step = _lstsq3(jac, -res)
            x += step
            if math.sqrt(step.dot(step)) < 1e-6:  # np.linalg.norm's own formula for a vector
                break
        z = (_row_norms(x - q) - r) / s
        if np.abs(z).max() <= MAX_Z:
            diff = x - q
            jac = diff / np.maximum(np.linalg.norm(diff, axis=1), 1e-9)[:, None] / s[:, None]
            own_std = float(np.sqrt(np.trace(np.linalg.pinv(jac.T @ jac))))
            # two fits closer than a few of the node's own std are one poorly conditioned
            # solution, not a mirror pair
            if not any(np.linalg.norm(x + c - f[0]) < 3.0 * own_std for f in fits):
                fits.append((x + c, float((z**2).sum())))
    return fits


def _kabsch(src: NDArray[np.float64], dst: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Proper rotation R and t with dst ≈ src Rᵀ + t (works from 3 points)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((dst - md).T @ (src - ms))
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    rot = u @ fix @ vt
    return rot, md - ms @ rot.T


def _cube_rotations() -> NDArray[np.float64]:
    """The 24 proper rotations of the cube: evenly spread starts over SO(3)."""
    import itertools

    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                mats.append(m)
    return np.array(mats)


_CUBE = _cube_rotations()


_EYE3 = np.eye(3)
_EYE6 = np.eye(6)


def _rodrigues(w: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3).

    The cross-product matrix [w]× is written entry by entry as the difference of its
    upper triangle and that triangle's transpose would give it (``-w₂ - 0``,
    ``0 - (-w₂)``, …: the same values, signed zeros included), and |w| is
    ``np.linalg.norm``'s own formula (:func:`_row_norms`): the same rotations to the
    bit as building [w]× by that subtraction, without the per-call temporaries.
    """
    th = np.sqrt(np.add.reduce(w * w, axis=-1))[..., None, None]
    up01, up02, up12 = -w[..., 2], w[..., 1], -w[..., 0]
    zero = np.zeros_like(up01)
    k = np.stack(
        [zero, up01 - 0.0, up02 - 0.0, 0.0 - up01, zero, up12 - 0.0, 0.0 - up02, 0.0 - up12, zero], axis=-1
    ).reshape(*w.shape[:-1], 3, 3)
    safe = np.where(th > 1e-12, th, 1.0)
    return _EYE3 + np.sin(safe) / safe * k + (1 - np.cos(safe)) / safe**2 * (k @ k)


def _local_cost(
    pos: NDArray[np.float64], d: NDArray[np.float64], sigma: NDArray[np.float64], moving: NDArray[np.bool_]
) -> float:
    """χ² (σ units) on the links touching ``moving`` nodes after refitting them and their
    placed neighbours, everything else held fixed."""
    from .refine import lm_direct

    ok = np.isfinite(pos[:, 0])
    adj = np.isfinite(d) & ok[:, None] & ok[None, :]
    np.fill_diagonal(adj, False)
    free = moving | (adj[moving].any(axis=0) & ok)
    i, j = np.nonzero(np.triu(adj, k=1) & (free[:, None] | free[None, :]))
    _, cost, _, _ = lm_direct(
        np.where(ok[:, None], pos, 0.0), i, j, d[i, j], 1.0 / sigma[i, j], max_iter=15, ftol=1e-6, free=free
    )
    return 2.0 * cost


_MERGE_ITERS = 30


_UPPER = ~np.tri(64, dtype=bool)


def _upper(k: int) -> NDArray[np.bool_]:
    """The strictly upper triangle of a k × k boolean matrix (np.triu's mask for k=1)."""
    return _UPPER[:k, :k] if k <= _UPPER.shape[0] else ~np.tri(k, dtype=bool)


def _drop_duplicates(
    rot: NDArray[np.float64],
    t: NDArray[np.float64],
    flips: NDArray[np.float64],
    cost: NDArray[np.float64],
    running: NDArray[np.bool_],
    alive: NDArray[np.bool_],
    tol_m: float,
) -> None:
    """Drop the starts of :func:`merge_maps` that have reached the motion of a start
    with a lower cost (same handedness, rotations within 1e-3 Frobenius, translations
    within 1 % of ``tol_m``): from there they descend into the same minimum, so only the
    better one is continued and considered (``running``/``alive`` updated in place)."""
    ks = np.flatnonzero(alive)
    if ks.size < 2:
        return
    ks = ks[np.argsort(cost[ks])]
    # only starts of one handedness can be close: compare within each (in the cost order)
    for flip in (1.0, -1.0):
        kf = ks[flips[ks] == flip]
        if kf.size < 2:
            continue
        r, tf = rot[kf].reshape(kf.size, 9), t[kf]
        dr, dt = r[:, None] - r[None], tf[:, None] - tf[None]
        # Frobenius / Euclidean distances by np.linalg.norm's own formula
        close = (np.sqrt(np.add.reduce(dr * dr, axis=2)) < 1e-3) & (
            np.sqrt(np.add.reduce(dt * dt, axis=2)) < 0.01 * tol_m
        )
        # a later (costlier) start close to an earlier one: np.triu(close, k=1).any(axis=0)
        dup = (close & _upper(kf.size)).any(axis=0)
        running[kf[dup]] = False
        alive[kf[dup]] = False


def merge_maps(
    base: NDArray[np.float64],
    other: NDArray[np.float64],
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    *,
    tol_m: float,
) -> NDArray[np.float64] | None:
    """``other`` moved rigidly onto ``base`` and merged; None when that is not decided.

    The rigid motion (either handedness) is fitted to the shared nodes and to the
    measured links between ``base``'s nodes and ``other``'s new ones, from many starts
    at once (Kabsch on the shared nodes, and the 24 cube rotations), by a batched
    Gauss–Newton on the 6 motion parameters. The best fit must agree within ``tol_m``
    RMS and be decisively better (Δχ² >= ``DECISIVE_CHI2`` in units of ``tol_m``) than
    every distinct alternative. Nodes of ``base`` keep their positions.
    """
    in_b = np.isfinite(base[:, 0])
    in_o = np.isfinite(other[:, 0])
    shared = np.flatnonzero(in_b & in_o)
    new = in_o & ~in_b
    rows, cols = np.flatnonzero(in_b), np.flatnonzero(new)
    ib, io = np.nonzero(np.isfinite(d[np.ix_(rows, cols)]))  # row-major, as over (n, n)
    ib, io = rows[ib], cols[io]
    # a rigid motion has 6 parameters: ask for redundancy, and >= 3 moving nodes
    if 3 * shared.size + ib.size < 9 or np.unique(np.concatenate([shared, io])).size < 3 or not new.any():
        return None
    # only the nodes that enter a residual move during the fit
    use = np.unique(np.concatenate([shared, io]))
    k_sh = np.searchsorted(use, shared)
    k_io = np.searchsorted(use, io)
    yo = other[use]
    base_sh, base_ib = base[shared], base[ib]
    centre = yo.mean(axis=0)
    target = base[np.concatenate([shared, ib])].mean(axis=0)
    # the Kabsch start of each handedness on the shared nodes (both attempts take them)
    kabsch = {
        flip: _kabsch((yo[k_sh] - centre) @ np.diag([1.0, 1.0, flip]).T, base_sh - target)[0]
        for flip in ((1.0, -1.0) if shared.size >= 3 else ())
    }

    def attempt(with_cube: bool) -> NDArray[np.float64] | None:
        """Positions of other's new nodes under the best motion; None if not decided."""
        starts_r, starts_f = [], []
        for flip in (1.0, -1.0):
            if shared.size >= 3:
                starts_r.append(kabsch[flip])
                starts_f.append(flip)
            for rot in _CUBE if with_cube else ():
                starts_r.append(rot)
                starts_f.append(flip)
        rot = np.array(starts_r)  # (S, 3, 3)
        flips = np.array(starts_f)
        ns = flips.size
        ys = (yo - centre)[None, :, :] * np.stack([np.ones(ns), np.ones(ns), flips], axis=1)[:, None, :]
        t = np.repeat(target[None, :], ns, axis=0)
        s_link = sigma[ib, io]
        d_link = d[ib, io]
        n_sh = 3 * shared.size

        def evaluate(
            ks: NDArray[np.intp], rr: NDArray[np.float64], tt: NDArray[np.float64]
        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
            """Residuals of starts ``ks`` (shared nodes: weight 1/tol², links: 1/σ²) and
            their Jacobian in (δω, δt), for a motion updated as R ← exp([δω]×) R, t ← t + δt."""
            m = ks.size
            ry = ys[ks] @ np.swapaxes(rr, 1, 2)  # (m, nodes, 3): R y
            # R y + t at the shared nodes and at the linked ones (gathered first: the
            # same sums as moving every node, on the nodes that enter a residual)
            ry_sh, a = ry[:, k_sh], ry[:, k_io]
            ps = (ry_sh + tt[:, None, :] - base_sh) / tol_m
            diff = a + tt[:, None, :] - base_ib
            dl = np.sqrt(np.add.reduce(diff * diff, axis=2))  # (diff**2).sum(axis=2)
            res_ = np.concatenate([ps.reshape(m, -1), (dl - d_link) / s_link], axis=1)
            jac_ = np.empty((*res_.shape, 6))
            # shared: ∂(R y + t)/∂δω = −[R y]×, ∂/∂δt = I
            q = ry_sh / tol_m
            js = jac_[:, :n_sh].reshape(m, shared.size, 3, 6)
            js[..., 3:] = eye_sh
            js[:, :, 0, 0] = js[:, :, 1, 1] = js[:, :, 2, 2] = 0.0
            js[:, :, 0, 1], js[:, :, 0, 2] = q[..., 2], -q[..., 1]
            js[:, :, 1, 0], js[:, :, 1, 2] = -q[..., 2], q[..., 0]
            js[:, :, 2, 0], js[:, :, 2, 1] = q[..., 1], -q[..., 0]
            # links: ∂|p − x|/∂δω = (R y × u), ∂/∂δt = u
            u = diff / (np.maximum(dl, 1e-9) * s_link)[..., None]
            jl = jac_[:, n_sh:]
            jl[..., 0] = a[..., 1] * u[..., 2] - a[..., 2] * u[..., 1]
            jl[..., 1] = a[..., 2] * u[..., 0] - a[..., 0] * u[..., 2]
            jl[..., 2] = a[..., 0] * u[..., 1] - a[..., 1] * u[..., 0]
            jl[..., 3:] = u
            return res_, jac_

        eye_sh = np.eye(3) / tol_m
        every = np.arange(ns)
        res, jac = evaluate(every, rot, t)
        cost = (res**2).sum(axis=1)
        lam = np.full(ns, 1e-2)
        running = np.ones(ns, dtype=bool)
        alive = np.ones(ns, dtype=bool)  # False: dropped (a duplicate of a better start, or hopeless)
        # the largest cost an acceptable motion can have: every link within tol_m RMS
        # (residuals in units of the smallest σ at most), shared nodes within tol_m RMS
        acceptable = (ib.size * (tol_m / float(s_link.min())) ** 2 if ib.size else 0.0) + shared.size
        for it in range(_MERGE_ITERS):
            # only the starts still running are stepped and evaluated
            ks = np.flatnonzero(running)
            jk, rk = jac[ks], res[ks]
            h = np.swapaxes(jk, 1, 2) @ jk
            g = np.einsum("sek,se->sk", jk, rk)
            damp = lam[ks, None] * (np.einsum("skk->sk", h) + 1e-9)
            step = -np.linalg.solve(h + damp[:, :, None] * _EYE6, g[..., None])[..., 0]
            rot_t = _rodrigues(step[:, :3]) @ rot[ks]
            t_t = t[ks] + step[:, 3:]
            res_t, jac_t = evaluate(ks, rot_t, t_t)
            cost_t = (res_t**2).sum(axis=1)
            better = cost_t < cost[ks]
            settled = better & (cost[ks] - cost_t <= 1e-6 * cost[ks])
            # a start that cannot get under the acceptable cost in the iterations left
            # at its last decrease (decreases shrink as it converges) is dropped
            hopeless = better & (cost_t - acceptable > (_MERGE_ITERS - it - 1) * (cost[ks] - cost_t))
            running[ks[hopeless]] = alive[ks[hopeless]] = False
            kb = ks[better]
            rot[kb], t[kb], res[kb], cost[kb], jac[kb] = (
                rot_t[better], t_t[better], res_t[better], cost_t[better], jac_t[better]
            )
            lam[ks] = np.where(better, lam[ks] / 3.0, lam[ks] * 4.0)
            running[ks] &= ~(settled | (lam[ks] > 1e8))
            if it % 3 == 2:
                _drop_duplicates(rot, t, flips, cost, running, alive, tol_m)
            if not running.any():
                break
        order = [k for k in np.argsort(cost) if alive[k]]
        all_o = np.flatnonzero(new)
        yall = other[all_o] - centre
        cands: list[NDArray[np.float64]] = []
        for k in order:
            link_rms = float(np.sqrt(np.mean((res[k, n_sh:] * s_link) ** 2))) if ib.size else 0.0
            share_rms = float(np.sqrt(np.mean(res[k, :n_sh] ** 2) * 3) * tol_m) if shared.size else 0.0
            if link_rms > tol_m or share_rms > tol_m:
                break  # sorted by cost: the rest fit worse
            placed_k = (yall * np.array([1.0, 1.0, flips[k]])) @ rot[k].T + t[k]
            if all(np.sqrt(((placed_k - c) ** 2).sum(axis=1).mean()) > tol_m for c in cands):
                cands.append(placed_k)
                if len(cands) == 3:
                    break
        return cands

    # with >= 4 shared nodes the Kabsch starts (both handednesses) nearly always
    # decide; the 48 spread starts are for links-only joins and close calls
    cands = attempt(False) if shared.size >= 4 else []
    if len(cands) != 1:
        cands = attempt(True)
    if not cands:
        return None
    all_o = np.flatnonzero(new)
    if len(cands) > 1:
        # several motions fit the (coarse) maps: refit each union locally and ask the
        # measured links which is right
        costs = []
        for c in cands:
            trial = base.copy()
            trial[all_o] = c
            costs.append(_local_cost(trial, d, sigma, new))
        order2 = np.argsort(costs)
        if costs[order2[1]] - costs[order2[0]] < DECISIVE_CHI2:
            return None
        best_pos = cands[int(order2[0])]
    else:
        best_pos = cands[0]
    all_o = np.flatnonzero(new)
    out = base.copy()
    out[all_o] = best_pos
    return out
