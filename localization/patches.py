"""Local maps of small, well-connected patches of the range graph.

A cold start for sparse, wide and nearly flat swarms (the patch-stitching idea of
MDS-MAP(P), ARAP and ASAP): small patches are easy to map, the hard part — putting
them together — is :mod:`localization.sync`. A patch is a centre and its nearest
measured neighbours (2-hop neighbours when the 1-hop set is small); members with
fewer than 4 links inside are peeled; the rest must be *globally rigid* on its own
links (a patch that is not can fit every range and still be folded), certified by
trilateration order or else by the stress test of :mod:`localization.uniqueness`.
Each patch is mapped by classical MDS of its shortest-path distances and refined
on its measured links by a batched Levenberg–Marquardt over all patches at once;
it is kept only if the fit passes a χ² test and no residual exceeds ``MAX_Z`` σ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .completion import complete_many
from .mds import classical_mds
from .refine import fit_is_plausible
from .uniqueness import globally_rigid_bodies, trilaterable

__all__ = ["MAX_Z", "PatchMaps", "choose_patches", "map_patches"]

MAX_Z = 4.5
"""Largest scaled residual a patch fit may keep (the largest of ~100 Gaussian residuals
is ≈ 3σ; a folded patch has tens of σ)."""
MIN_PATCH = 6
MAX_STD_SIGMAS = 3.0
"""Members whose predicted error inside their patch exceeds this many σ are dropped."""
MIN_INNER_DEGREE = 4


@dataclass(frozen=True)
class PatchMaps:
    """Accepted local maps.

    Attributes
    ----------
    members : list of ndarray of int
        Node indices of each accepted patch.
    coords : list of ndarray, shape (m, 3)
        Local coordinates of the members, each patch in its own arbitrary frame.
    std : list of ndarray, shape (m,)
        Each member's RMS error predicted by its patch's own Fisher information, metres.
    rms : ndarray, shape (P,)
        RMS scaled residual of each accepted fit (≈ 1 at the bound).
    tried : int
        Patches built (before the rigidity and fit checks).
    rejected_rigidity, rejected_fit, rejected_weak : int
        Patches not globally rigid on their own links; whose fit failed from every
        start; with too few firmly held members.
    """

    members: list[NDArray[np.intp]]
    coords: list[NDArray[np.float64]]
    std: list[NDArray[np.float64]]
    rms: NDArray[np.float64]
    tried: int
    rejected_rigidity: int
    rejected_fit: int
    rejected_weak: int


def _peel(adj: NDArray[np.bool_], nodes: NDArray[np.intp]) -> NDArray[np.intp]:
    """Drop members with fewer than MIN_INNER_DEGREE links inside, repeatedly.

    The inner degrees are counted once and lowered by the links of each round's dropped
    members (integer counts: the same members as recounting the shrunk patch)."""
    inner = adj[nodes][:, nodes]
    deg = inner.sum(axis=1)
    alive = np.ones(nodes.size, dtype=bool)
    while True:
        bad = alive & (deg < MIN_INNER_DEGREE)
        if not bad.any():
            break
        alive &= ~bad
        deg -= inner[:, bad].sum(axis=1)
    return nodes[alive]


def choose_patches(
    d: NDArray[np.float64], *, cover: int = 2, max_size: int = 20, min_size: int = 12
) -> list[NDArray[np.intp]]:
    """Patches covering every node ``cover`` times where the graph allows.

    Centres are taken greedily: the under-covered node of highest degree, or the
    neighbour of it whose patch covers the most under-covered nodes. A patch is the
    centre and its ``max_size − 1`` nearest measured neighbours; below ``min_size``
    members, the 2-hop neighbours with the most links into it are added. Members with
    fewer than 4 links inside are then peeled.

    Parameters
    ----------
    d : ndarray, shape (n, n)
        Symmetric ranges, ``np.inf`` = not measured.

    Returns
    -------
    list of ndarray of int
        Member indices, the centre first.
    """
    n = d.shape[0]
    adj = np.isfinite(d)
    np.fill_diagonal(adj, False)
    deg = adj.sum(axis=1)
    # each row's measured neighbours, nearest first (ties by index: a stable sort of the
    # row puts the unmeasured, at inf, last), as a stable sort of the neighbours alone
    near = np.argsort(np.where(adj, d, np.inf), axis=1, kind="stable")
    neighbours = [np.flatnonzero(row) for row in adj]

    def patch_of(c: int) -> NDArray[np.intp]:
        nb = near[c, : min(int(deg[c]), max_size - 1)]
        nodes = np.concatenate([[c], nb])
        if nodes.size < min_size:
            inside = np.zeros(n, dtype=bool)
            inside[nodes] = True
            links = adj[:, inside].sum(axis=1)
            links[inside] = -1
            extra = np.flatnonzero(links >= 3)
            extra = extra[np.argsort(-links[extra], kind="stable")][: max_size - nodes.size]
            nodes = np.concatenate([nodes, extra])
        return _peel(adj, nodes.astype(np.intp))

    coverage = np.zeros(n, dtype=np.intp)
    is_centre = np.zeros(n, dtype=bool)
    hopeless = np.zeros(n, dtype=bool)
    cache: dict[int, NDArray[np.intp]] = {}
    members: dict[int, set[int]] = {}  # each cached patch's members, for the membership test
    patches: list[NDArray[np.intp]] = []
    while True:
        need = np.flatnonzero((coverage < cover) & ~hopeless)
        if need.size == 0:
            break
        v = int(need[np.argmax(deg[need])])
        cands = np.concatenate([[v], neighbours[v]])
        cands = cands[~is_centre[cands]]
        best, gain = -1, 0
        for c in cands.tolist():
            if c not in cache:
                cache[c] = patch_of(c)
                members[c] = set(cache[c].tolist())
            if v not in members[c]:
                continue
            p = cache[c]
            g = int(np.count_nonzero(coverage[p] < cover))
            if g > gain:
                best, gain = int(c), g
        if best < 0:
            hopeless[v] = True
            continue
        is_centre[best] = True
        p = cache[best]
        patches.append(p)
        coverage[p] += 1
    return [p for p in patches if p.size >= MIN_PATCH]


def _rigid_part(
    adj: NDArray[np.bool_], nodes: NDArray[np.intp], rng: np.random.Generator
) -> NDArray[np.intp]:
    """The patch's largest globally rigid body (all of it when trilateration covers it)."""
    sub = adj[np.ix_(nodes, nodes)]
    if trilaterable(sub):
        return nodes
    bodies = globally_rigid_bodies(sub, rng=rng)
    if not bodies:
        return nodes[:0]
    return nodes[np.sort(bodies[0])]


def _batched_lm(
    x: NDArray[np.float64],
    ei: NDArray[np.intp],
    ej: NDArray[np.intp],
    dist: NDArray[np.float64],
    w: NDArray[np.float64],
    iters: int = 40,
    ftol: float = 1e-5,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Levenberg–Marquardt on many small range problems at once.

    ``x`` (P, M, 3) padded coordinates; ``ei, ej, dist, w`` (P, E) padded links
    (w = 1/σ², 0 on padding). Each problem keeps its own damping and stops on its own
    (relative cost change below ``ftol``); only the running ones are computed.
    Returns the coordinates and each problem's scaled residuals (P, E).
    """
    p_, m, _ = x.shape
    e = ei.shape[1]
    sw = np.sqrt(w)
    dim = 3 * m
    # per-problem flat (3M, 3M) indices of the four 3×3 blocks each link adds to JᵀJ
    a3 = 3 * ei[..., None] + np.arange(3)
    b3 = 3 * ej[..., None] + np.arange(3)

    def blocks(r: NDArray, c: NDArray) -> NDArray:
        return (r[..., :, None] * dim + c[..., None, :]).reshape(p_, -1)

    # each problem's slots in the stacked (P, 3M, 3M) / (P, 3M) arrays; a batch of the
    # running problems k = 0..K-1 shifts problem act[k]'s slots down by (act[k] - k) blocks
    loc_h = np.concatenate([blocks(a3, a3), blocks(b3, b3), blocks(a3, b3), blocks(b3, a3)], axis=1)
    loc_h += (np.arange(p_) * dim * dim)[:, None]
    loc_g = np.concatenate([a3.reshape(p_, -1), b3.reshape(p_, -1)], axis=1)
    loc_g += (np.arange(p_) * dim)[:, None]

    gathered: dict[int, tuple[NDArray, ...]] = {}

    def rows_of(act: NDArray) -> tuple[NDArray, ...]:
        """The running problems' slots (shifted for their batch) and links, gathered once
        per running set (problems only ever stop, so its size names it)."""
        k = act.size
        if k not in gathered:
            gathered.clear()
            shift = (act - np.arange(k))[:, None]
            gathered[k] = (
                (loc_h[act] if k == p_ else loc_h[act] - shift * (dim * dim)).ravel(),
                (loc_g[act] if k == p_ else loc_g[act] - shift * dim).ravel(),
                ei[act], ej[act], dist[act], sw[act], w[act], np.arange(k)[:, None],
            )
        return gathered[k]

    def resid(xx: NDArray, rows: tuple[NDArray, ...]) -> tuple[NDArray, NDArray]:
        _, _, ei_a, ej_a, dist_a, sw_a, _, b = rows
        diff = xx[b, ei_a] - xx[b, ej_a]
        dd = np.sqrt((diff**2).sum(axis=-1))
        return (dd - dist_a) * sw_a, diff / np.maximum(dd, 1e-9)[..., None]

    r, u = resid(x, rows_of(np.arange(p_)))
    cost = (r**2).sum(axis=1)
    lam = np.full(p_, 1e-3)
    running = np.ones(p_, dtype=bool)
    for _ in range(iters):
        act = np.flatnonzero(running)
        if act.size == 0:
            break
        k = act.size
        rows = rows_of(act)
        idx_h, idx_g, _, _, _, swa, wa, _ = rows
        ra, ua = r[act], u[act]
        uu = (wa[..., None, None] * ua[..., :, None] * ua[..., None, :]).reshape(k, e * 9)
        vals = np.concatenate([uu, uu, -uu, -uu], axis=1)
        h = np.bincount(idx_h, weights=vals.ravel(), minlength=k * dim * dim)
        h = h.reshape(k, dim, dim)
        g_e = ((ra * swa)[..., None] * ua).reshape(k, -1)  # ∂(½r²)/∂x_i = r·(u/σ)
        g = np.bincount(
            idx_g, weights=np.concatenate([g_e, -g_e], axis=1).ravel(), minlength=k * dim
        ).reshape(k, dim)
        diag = np.einsum("pii->pi", h)
        # padded nodes have no links: a unit diagonal keeps their (zero) step defined;
        # the absolute floor keeps the gauge directions (JᵀJ's null space) invertible
        # however small the damping has become
        floor = 1e-9 * diag.mean(axis=1, keepdims=True)
        damp = lam[act, None] * diag + np.maximum(lam[act, None], 1e-3) * floor + (diag == 0)
        h.reshape(k, dim * dim)[:, :: dim + 1] += damp  # h + diag(damp), in place
        try:
            step = np.linalg.solve(h, -g[..., None])[..., 0]
        except np.linalg.LinAlgError:  # one problem still singular: least squares for all
            step = np.stack([np.linalg.lstsq(a, -b, rcond=None)[0] for a, b in zip(h, g, strict=True)])
        trial = x[act] + step.reshape(k, m, 3)
        r_t, u_t = resid(trial, rows)
        cost_t = (r_t**2).sum(axis=1)
        better = cost_t < cost[act]
        win = act[better]
        x[win], r[win], u[win] = trial[better], r_t[better], u_t[better]
        settled = better & (cost[act] - cost_t <= ftol * cost[act])
        cost[win] = cost_t[better]
        lam[act] = np.where(better, np.maximum(lam[act] / 3.0, 1e-12), lam[act] * 4.0)
        running[act[settled | (lam[act] > 1e8)]] = False
    return x, r


def map_patches(
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    patches: list[NDArray[np.intp]],
    *,
    rng: np.random.Generator,
) -> PatchMaps:
    """Local map of every patch; rigidity- and fit-checked (see the module docstring).

    Parameters
    ----------
    d : ndarray, shape (n, n)
        Symmetric ranges, ``np.inf`` = missing.
    sigma : ndarray, shape (n, n)
        Range std of each entry (metres).
    patches : list of ndarray of int
        From :func:`choose_patches`.
    rng : numpy.random.Generator
        For the rigidity test's random placements.
    """
    adj = np.isfinite(d)
    np.fill_diagonal(adj, False)
    nodes_ok: list[NDArray[np.intp]] = []
    rejected_rigidity = 0
    for p in patches:
        q = _rigid_part(adj, p, rng)
        if q.size >= MIN_PATCH:
            nodes_ok.append(q)
        else:
            rejected_rigidity += 1
    members: list[NDArray[np.intp]] = []
    coords: list[NDArray[np.float64]] = []
    rms: list[float] = []
    pending = nodes_ok
    weak = 0
    stds: list[NDArray[np.float64]] = []
    for start in ("shortest-path", "edm"):
        if not pending:
            break
        xs = _starts(d, pending, start)
        ok, fitted, z, std = _fit_all(d, sigma, pending, xs)
        nxt = []
        for p, good, x, zz, s in zip(pending, ok, fitted, z, std, strict=True):
            if not good:
                nxt.append(p)
                continue
            # a member the patch's own links hold only weakly (e.g. near the plane of
            # its neighbours, where a flip costs little) is left to other patches
            firm = s <= MAX_STD_SIGMAS * _median(sigma[np.ix_(p, p)][np.isfinite(d[np.ix_(p, p)])])
            if firm.sum() >= MIN_PATCH:
                members.append(p[firm])
                coords.append(x[firm])
                stds.append(s[firm])
                rms.append(zz)
            else:
                weak += 1
        pending = nxt
    return PatchMaps(
        members=members,
        coords=coords,
        std=stds,
        rms=np.asarray(rms, dtype=np.float64),
        tried=len(patches),
        rejected_rigidity=rejected_rigidity,
        rejected_fit=len(pending),
        rejected_weak=weak,
    )


def _median(values: NDArray[np.float64]) -> float:
    """``float(np.median(values))`` of finite values: the middle order statistic, or the
    two middle ones' sum over 2 (what np.median's mean of them computes), from a sort."""
    srt = np.sort(values)
    h = srt.size // 2
    return float(srt[h]) if srt.size % 2 else float((srt[h - 1] + srt[h]) / 2.0)


def _starts(
    d: NDArray[np.float64], patches: list[NDArray[np.intp]], kind: str
) -> list[NDArray[np.float64]]:
    """Classical MDS of each patch's shortest-path (or EDM-completed) distances."""
    subs = [d[np.ix_(p, p)] for p in patches]
    if kind == "edm":
        return [classical_mds(f) for f in complete_many(subs, method="edm")]
    m = max(s.shape[0] for s in subs)
    sp = np.full((len(subs), m, m), np.inf)
    for k, s in enumerate(subs):
        sp[k, : s.shape[0], : s.shape[0]] = s
    for v in range(m):  # Floyd–Warshall on every (padded) patch at once
        np.minimum(sp, sp[:, :, v : v + 1] + sp[:, v : v + 1, :], out=sp)
    out = []
    for k, s in enumerate(subs):
        q = sp[k, : s.shape[0], : s.shape[0]]
        out.append(classical_mds(np.where(np.isfinite(q), q, q[np.isfinite(q)].max())))
    return out


def _node_std(
    x: NDArray[np.float64],
    ei: NDArray[np.intp],
    ej: NDArray[np.intp],
    w: NDArray[np.float64],
    sizes: list[int],
) -> list[NDArray[np.float64]]:
    """Each member's RMS position error predicted by its patch's Fisher information (gauge-free)."""
    p_, m, _ = x.shape
    base = np.arange(p_)[:, None]
    diff = x[base, ei] - x[base, ej]
    u = diff / np.maximum(np.linalg.norm(diff, axis=-1), 1e-9)[..., None]
    g = np.zeros((p_, ei.shape[1], m, 3))
    rows = np.arange(ei.shape[1])[None, :]
    g[base, rows, ei] = u * np.sqrt(w)[..., None]
    g[base, rows, ej] = -u * np.sqrt(w)[..., None]
    g = g.reshape(p_, ei.shape[1], 3 * m)
    jm = np.swapaxes(g, 1, 2) @ g
    out = []
    for k, s in enumerate(sizes):
        lam, vec = np.linalg.eigh(jm[k, : 3 * s, : 3 * s])
        keep = lam > 1e-9 * lam[-1]
        keep[:6] = False  # the gauge: 3 translations, 3 rotations
        cov = (vec[:, keep] / lam[keep]) @ vec[:, keep].T
        out.append(np.sqrt(np.einsum("ii->i", cov).reshape(s, 3).sum(axis=1)))
    return out


def _fit_all(
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    patches: list[NDArray[np.intp]],
    starts: list[NDArray[np.float64]],
) -> tuple[list[bool], list[NDArray[np.float64]], list[float], list[NDArray[np.float64]]]:
    """Batched LM fit of every patch from its start; accept by χ² and largest residual."""
    pn = len(patches)
    m = max(p.size for p in patches)
    links = [np.nonzero(np.triu(np.isfinite(d[np.ix_(p, p)]), k=1)) for p in patches]
    e = max(li[0].size for li in links)
    x = np.zeros((pn, m, 3))
    ei = np.zeros((pn, e), dtype=np.intp)
    ej = np.zeros((pn, e), dtype=np.intp)
    ej[:] = 1
    dist = np.zeros((pn, e))
    w = np.zeros((pn, e))
    for k, (p, (a, b), x0) in enumerate(zip(patches, links, starts, strict=True)):
        x[k, : p.size] = x0
        # padding nodes sit apart so their (zero-weight) links have a direction
        x[k, p.size :] = x0.mean(axis=0) + 1.0 + np.arange(m - p.size)[:, None]
        ei[k, : a.size], ej[k, : a.size] = a, b
        dist[k, : a.size] = d[p[a], p[b]]
        w[k, : a.size] = 1.0 / sigma[p[a], p[b]] ** 2
    x, r = _batched_lm(x, ei, ej, dist, w)
    std = _node_std(x, ei, ej, w, [p.size for p in patches])
    ok, fitted, zs = [], [], []
    for k, (p, (a, _b)) in enumerate(zip(patches, links, strict=True)):
        z = r[k, : a.size]
        cost = 0.5 * float((z**2).sum())
        good = fit_is_plausible(cost, a.size, p.size) and float(np.abs(z).max()) <= MAX_Z
        ok.append(good)
        fitted.append(x[k, : p.size].copy())
        zs.append(float(np.sqrt(np.mean(z**2))))
    return ok, fitted, zs, std
