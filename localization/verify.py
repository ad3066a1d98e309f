"""Checks at the solution: is the realization found the one the ranges determine?

After the refinement, three things decide what a UAV's position is worth:

1. *The graph* (:mod:`localization.uniqueness`): only the main globally rigid body of
   the links actually used can be unique; a UAV on 3 links or beyond a 3-UAV hinge is
   ambiguous whatever the data say.
2. *Its own links at the estimate*: a UAV whose mirror image through the plane of its
   neighbours fits its links about as well (nearly coplanar neighbours) is ambiguous in
   practice — the data cannot tell the two apart; if the mirror fits clearly *better*,
   the refinement sat in a local minimum and the mirror is taken (:func:`mirror_test`).
   A UAV with a link that misfits by more than ``OUTLIER_Z`` robust σ sits in a fold
   or on an outlier: not localized.
3. *The Fisher information at the estimate*: each localized UAV's predicted RMS error
   (:func:`localization.crlb.position_covariance`, gauge = the localized UAVs). Where
   that std exceeds ``WEAK_STD_FRACTION`` of the UAV's link lengths the linear model
   behind it fails (on sparse flat swarms such UAVs sat 6–100 std from the truth), so
   the UAV is not localized.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .crlb import position_covariance
from .refine import OUTLIER_Z, fit_is_plausible, residual_scale
from .rigidity import rigid_components
from .sync import contradicted
from .uniqueness import trilaterable, uniqueness

__all__ = [
    "DECISIVE_CHI2",
    "MirrorScan",
    "Verdict",
    "better_mirrors",
    "check_solution",
    "held_by_own_links",
    "mirror_scan",
    "mirror_test",
    "mirror_twins",
    "mirror_twins_at",
    "resolve_with_prior",
]

DECISIVE_CHI2 = 25.0
"""Δχ² by which a UAV's position must fit its links better than its mirror image to be
called determined by the data (a 5σ difference)."""
MAX_OUTLIER_FRACTION = 0.1
"""With a robust loss, more misfitting links than this are not NLoS outliers but a fold."""
MIRROR_LINKS = 32
"""At most this many of a UAV's links enter its mirror test (a dense swarm's UAV has
hundreds; a mirror that fits 32 spread neighbours as well is already decided)."""
WEAK_STD_FRACTION = 0.05
"""A UAV whose predicted std exceeds this fraction of its links' mean length is not
localized: there the Fisher information's linear error model no longer holds (the
ranges' curvature and near-mirror positions matter), and its errors outgrow the bound."""
COV_MAX_NODES = 1500
"""Above this many localized UAVs the dense Fisher inverse (3L × 3L) is not formed and
``position_std_m`` is NaN."""


def _neighbour_table(
    n: int, i: NDArray[np.intp], j: NDArray[np.intp], nodes: NDArray[np.intp]
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.bool_]]:
    """Padded (nodes × kmax) tables of each node's link indices and neighbours."""
    ends = np.concatenate([i, j])
    other = np.concatenate([j, i])
    link = np.concatenate([np.arange(i.size), np.arange(i.size)])
    order = np.argsort(ends, kind="stable")
    ends, other, link = ends[order], other[order], link[order]
    start = np.searchsorted(ends, nodes)
    stop = np.searchsorted(ends, nodes, side="right")
    # a mirror needs nearly coplanar neighbours: MIRROR_LINKS of them tell as well as all
    stop = np.minimum(stop, start + MIRROR_LINKS)
    kmax = int((stop - start).max()) if nodes.size else 0
    slot = np.arange(kmax)[None, :]
    valid = slot < (stop - start)[:, None]
    pick = np.where(valid, start[:, None] + slot, 0)
    return link[pick], other[pick], valid


def mirror_test(
    pos: NDArray[np.float64],
    i: NDArray[np.intp],
    j: NDArray[np.intp],
    r: NDArray[np.float64],
    s: NDArray[np.float64],
    nodes: NDArray[np.intp],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Each node's χ² on its links at its position and at its best mirror position.

    The mirror start is the position reflected through the least-squares plane of the
    node's neighbours, refined by Gauss–Newton with the neighbours held fixed.

    Returns
    -------
    chi2_here, chi2_mirror : ndarray, shape (m,)
        ``chi2_mirror`` is ``inf`` where the mirror start converged back to the node's
        own position (within 3 σ of its links): then there is no second fit.
    mirror : ndarray, shape (m, 3)
        The refined mirror positions.
    """
    if nodes.size == 0:
        return np.zeros(0), np.zeros(0), np.zeros((0, 3))
    link, nb, valid = _neighbour_table(pos.shape[0], i, j, nodes)
    w = valid / np.where(valid, s[link], 1.0)
    q = pos[nb]  # (m, k, 3)
    rr = r[link]
    cnt = np.maximum(valid.sum(axis=1), 1)[:, None]
    # sums over the 3 coordinates by einsum: numpy's reduction over a length-3 axis is
    # several times slower (the mirror tests of 1000 UAVs: 45 → ~20 ms, measured)
    c = np.einsum("mkc,mk->mc", q, valid.astype(np.float64)) / cnt
    dq = (q - c[:, None, :]) * valid[..., None]
    normal = np.linalg.eigh(dq.transpose(0, 2, 1) @ dq)[1][:, :, 0]

    def norm3(v: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.sqrt(np.einsum("...c,...c->...", v, v))

    def chi2(x: NDArray[np.float64]) -> NDArray[np.float64]:
        e = (norm3(x[:, None, :] - q) - rr) * w
        return np.einsum("mk,mk->m", e, e)

    x = pos[nodes]
    here = chi2(x)
    y = x - 2.0 * np.einsum("mc,mc->m", x - c, normal)[:, None] * normal
    act = np.arange(nodes.size)  # the mirrors still moving: a converged one is left alone
    eye = 1e-9 * np.eye(3)
    for _ in range(10):  # Gauss–Newton on each mirror position, neighbours fixed
        diff = y[act, None, :] - q[act]
        dist = np.maximum(norm3(diff), 1e-9)
        wa = w[act]
        jac = diff * (wa / dist)[..., None]
        jt = jac.transpose(0, 2, 1)
        h = jt @ jac + eye
        step = np.linalg.solve(h, -(jt @ ((dist - rr[act]) * wa)[..., None]))[..., 0]
        y[act] += step
        act = act[np.abs(step).max(axis=1) >= 1e-6]
        if not act.size:
            break
    diff = x[:, None, :] - q
    jac = diff / np.maximum(norm3(diff), 1e-9)[..., None] * w[..., None]
    h = jac.transpose(0, 2, 1) @ jac + 1e-12 * np.eye(3)
    own_std = np.sqrt(np.trace(np.linalg.inv(h), axis1=1, axis2=2))
    # a node with fewer than 3 links has no mirror test (and no finite own std)
    # a second fit exists when the mirror start did not run back to where it came from
    # (whatever the node's own-links std: a node held only weakly along its neighbours'
    # normal is exactly the one whose two positions both fit)
    # each node's median link σ (NaN without links): its valid slots sorted first (NaN last)
    typical = np.sort(np.where(valid, s[link], np.nan), axis=1)
    cnt = valid.sum(axis=1)
    row = np.arange(nodes.size)
    lo, hi = np.maximum(cnt - 1, 0) // 2, np.minimum(cnt // 2, max(typical.shape[1] - 1, 0))
    med = np.where(cnt > 0, 0.5 * (typical[row, lo] + typical[row, hi]), np.nan) if typical.shape[1] else np.full(nodes.size, np.nan)
    apart = np.linalg.norm(y - x, axis=1) > np.maximum(3.0 * med, 0.3 * own_std)
    there = np.where(apart & (valid.sum(axis=1) >= 3), chi2(y), np.inf)
    return here, there, y


@dataclass(frozen=True)
class MirrorScan:
    """:func:`mirror_test` of every placed node with >= 4 links to placed nodes, at one set
    of positions: the nodes, their χ² here and at the mirror, the mirror positions."""

    nodes: NDArray[np.intp]
    here: NDArray[np.float64]
    there: NDArray[np.float64]
    mirror: NDArray[np.float64]


def mirror_scan(positions: NDArray[np.float64], d: NDArray[np.float64], sigma: NDArray[np.float64]) -> MirrorScan:
    """The mirror test of every placed node with >= 4 links to placed nodes."""
    placed = np.isfinite(positions[:, 0])
    adj = np.isfinite(d) & placed[:, None] & placed[None, :]
    np.fill_diagonal(adj, False)
    i, j = np.nonzero(np.triu(adj, k=1))
    nodes = np.flatnonzero(adj.sum(axis=1) >= 4)
    if not nodes.size:
        return MirrorScan(nodes, np.zeros(0), np.zeros(0), np.zeros((0, 3)))
    here, there, mirror = mirror_test(positions, i, j, d[i, j], sigma[i, j], nodes)
    return MirrorScan(nodes, here, there, mirror)


def mirror_twins_at(
    positions: NDArray[np.float64], d: NDArray[np.float64], sigma: NDArray[np.float64], *,
    scan: MirrorScan | None = None,
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Placed nodes (>= 4 links) with a second position that fits their links about as
    well (Δχ² < ``DECISIVE_CHI2``), and those positions. ``scan``: :func:`mirror_scan` of
    these very positions, made already (:func:`better_mirrors` leaves it)."""
    sc = scan if scan is not None else mirror_scan(positions, d, sigma)
    if not sc.nodes.size:
        return sc.nodes, np.zeros((0, 3))
    twin = np.abs(sc.there - sc.here) < DECISIVE_CHI2
    return sc.nodes[twin], sc.mirror[twin]


def better_mirrors(
    positions: NDArray[np.float64], d: NDArray[np.float64], sigma: NDArray[np.float64], *,
    scans: list[MirrorScan] | None = None,
) -> NDArray[np.intp]:
    """Placed nodes (>= 4 links to placed nodes) whose mirror position fits their links
    better by at least ``DECISIVE_CHI2``: the refinement stopped in a local minimum there.
    ``positions`` is updated in place with those mirrors; their indices are returned. The
    scan is appended to ``scans``: where nothing moved, it is the scan of ``positions``."""
    sc = mirror_scan(positions, d, sigma)
    if scans is not None:
        scans.append(sc)
    if not sc.nodes.size:
        return sc.nodes
    better = sc.there < sc.here - DECISIVE_CHI2
    positions[sc.nodes[better]] = sc.mirror[better]
    return sc.nodes[better]


def held_by_own_links(
    i: NDArray[np.intp], j: NDArray[np.intp], status: NDArray[np.str_], reason: NDArray[np.str_],
    main: NDArray[np.intp], rng: np.random.Generator,
) -> None:
    """Keep localized only the main globally rigid body of the localized UAVs' own links
    (``i``–``j``: the links among ``main``, as indices into it; ``status``/``reason`` (L,),
    changed in place).

    The main part is globally rigid with every one of its UAVs; once some are set aside
    (contradicted, misfitting, mirror twins, placed elsewhere by another fit), a UAV held
    only through them is as doubtful as they are: a flat 8-links swarm's localized UAVs
    sat 7-130 m off with a predicted std of 1-3 m, rigid only through 11 set-aside ones.
    Nothing is built when nothing was set aside (the warm rounds' usual case).
    """
    loc = status[main] == "unique"
    if loc.all() or not loc.any():
        return
    adj = np.zeros((main.size, main.size), dtype=bool)
    kept = loc[i] & loc[j]
    adj[i[kept], j[kept]] = adj[j[kept], i[kept]] = True
    if trilaterable(adj[np.ix_(loc, loc)]):
        return
    comps, _ = rigid_components(adj, rng=rng)
    lost = loc & (uniqueness(adj, comps, rng=rng).status != "unique")
    status[main[lost]] = "ambiguous"
    reason[main[lost]] = "the localized UAVs' own links do not determine it (held through UAVs set aside)"


def _covariance(
    x: NDArray[np.float64], sub: NDArray[np.bool_], sigma: NDArray[np.float64], loc: NDArray[np.bool_],
    status: NDArray[np.str_], reason: NDArray[np.str_], main: NDArray[np.intp],
) -> NDArray[np.float64]:
    """Fisher covariance of the main part in the gauge of ``loc``; a localized UAV it
    leaves undetermined (a degenerate geometry the generic test cannot see) is marked
    ambiguous in ``status``/``reason`` and gets NaN."""
    c = position_covariance(x, sub, sigma, gauge=loc)
    soft = loc & ~np.isfinite(c).all(axis=(1, 2))
    status[main[soft]] = "ambiguous"
    reason[main[soft]] = "the Fisher information at the estimate does not determine it"
    c[soft | ~loc] = np.nan
    return c


@dataclass(frozen=True)
class Verdict:
    """What :func:`check_solution` decided, per node (shape (L,) each)."""

    status: NDArray[np.str_]
    reason: NDArray[np.str_]
    position_cov: NDArray[np.float64]
    main: NDArray[np.intp]
    mirror_ambiguous: int
    misfit: int
    timings: dict[str, float]


def check_solution(
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    positions: NDArray[np.float64],
    *,
    robust: bool,
    rng: np.random.Generator,
    refined: bool = True,
    dependent: NDArray[np.bool_] | None = None,
    alternative: NDArray[np.float64] | None = None,
) -> Verdict:
    """Status, reason and predicted covariance of every node of a refined map.

    Parameters
    ----------
    d : ndarray, shape (L, L)
        Symmetric ranges, ``np.inf`` = missing.
    sigma : ndarray, shape (L, L)
        Their std, metres.
    positions : ndarray, shape (L, 3)
        The refined map (NaN = unplaced); each rigid component in its own frame.
    dependent : ndarray of bool, shape (L,), optional
        UAVs that another, equally good fit of the ranges places elsewhere (a mirror
        twin's or a weakly joined group's other placement, or a second cold start):
        not localized.
    alternative : ndarray, shape (L, 3), optional
        Another plausible fit of the ranges (a second cold start, refined), in the
        map's frame; NaN where it did not place a UAV, inf where it could not be put
        in the map's frame. A UAV it places farther away than max(4 σ of its links,
        5 × its predicted std) is not localized: the ranges do not decide between the
        two beyond the error the result would claim.
    refined : bool
        The map is a least-squares fit of the ranges. A method's own map is not: its
        error is not what the Fisher information predicts, so nothing of it is
        claimed localized (status "ambiguous", with that reason).
    robust : bool
        The map was fitted with a robust loss: isolated misfitting links are NLoS
        outliers the fit discounted, so a UAV is flagged only when more than a quarter
        of its links misfit.
    rng : numpy.random.Generator
    """
    n = d.shape[0]
    t0 = time.perf_counter()
    placed = np.isfinite(positions[:, 0])
    adj = np.isfinite(d) & placed[:, None] & placed[None, :]
    np.fill_diagonal(adj, False)
    comps, _ = rigid_components(adj, rng=rng)
    u = uniqueness(adj, comps, rng=rng)
    t1 = t2 = time.perf_counter()
    status, reason = u.status.copy(), u.reason.astype("<U80")
    status[~placed] = "unplaced"
    reason[~placed] = "no start placed it"
    cov = np.full((n, 3, 3), np.nan)
    main = u.main
    mirror_amb = misfit = 0
    if main.size and not refined:
        status[main] = "ambiguous"
        reason[main] = "not refined: a method's own map is not a least-squares fit, no error bound is claimed"
    elif main.size:
        sub = adj[np.ix_(main, main)]
        i, j = np.nonzero(np.triu(sub, k=1))
        x = positions[main]
        r = d[main[i], main[j]]
        s = sigma[main[i], main[j]]
        z = (np.linalg.norm(x[i] - x[j], axis=1) - r) / s
        # σ may be set a little optimistic: judge misfits on the robust residual scale
        scale = residual_scale(z, cap=np.inf)
        bad = np.abs(z) > OUTLIER_Z * scale
        nbad = np.bincount(i[bad], minlength=main.size) + np.bincount(j[bad], minlength=main.size)
        deg = sub.sum(axis=1)
        flagged = nbad > 0.25 * deg if robust else nbad > 0
        # the whole map must fit: a folded map can fit most links and still be wrong
        # everywhere, so a failed χ² test (on the robust scale, the discounted
        # outliers aside) leaves nothing of the main part localized
        kept = ~bad if robust else np.ones(z.size, dtype=bool)
        fits = fit_is_plausible(0.5 * float(((z[kept] / scale) ** 2).sum()), int(kept.sum()), main.size)
        too_many = robust and bad.sum() > MAX_OUTLIER_FRACTION * bad.size
        here, there, _ = mirror_test(x, i, j, r, s, np.arange(main.size))
        twin = (there - here < DECISIVE_CHI2 * scale**2) & (deg >= 4)
        for mask, text in (
            (twin, "its mirror through its neighbours' plane fits its links as well"),
            (flagged, "its links misfit (a fold or an outlier)"),
        ):
            status[main[mask]] = "ambiguous"
            reason[main[mask]] = text
        if not fits or too_many:
            status[main] = "ambiguous"
            reason[main] = (
                "the map does not fit its ranges (chi-square test failed): a fold"
                if not fits
                else "too many links misfit for outliers alone: a fold"
            )
        # an unplaced UAV whose many links no position fits contradicts the map around it
        against = contradicted(positions, d, sigma)
        if against.size:
            near = (np.isfinite(d[np.ix_(against, main)])).any(axis=0)
            near &= status[main] == "unique"
            status[main[near]] = "ambiguous"
            reason[main[near]] = "links of a UAV that could not be placed contradict its neighbourhood"
        if dependent is not None:
            dep = dependent[main] & (status[main] == "unique")
            status[main[dep]] = "ambiguous"
            reason[main[dep]] = "another fit of the ranges, as good, places it elsewhere (a mirror or a fold)"
        mirror_amb, misfit = int(twin.sum()), int(flagged.sum())
        held_by_own_links(i, j, status, reason, main, rng)
        loc = status[main] == "unique"
        t2 = time.perf_counter()
        length = np.linalg.norm(x[i] - x[j], axis=1)
        typical_len = (np.bincount(i, length, main.size) + np.bincount(j, length, main.size)) / np.maximum(deg, 1)
        link_s = (np.bincount(i, s, main.size) + np.bincount(j, s, main.size)) / np.maximum(deg, 1)
        std = np.zeros(main.size)  # predicted errors: none known until the covariance is
        if 4 <= loc.sum() <= COV_MAX_NODES:
            c = _covariance(x, sub, sigma[np.ix_(main, main)], loc, status, reason, main)
            std = np.sqrt(np.trace(np.where(np.isfinite(c), c, 0.0), axis1=1, axis2=2))
            weak = (status[main] == "unique") & (std > WEAK_STD_FRACTION * typical_len)
            status[main[weak]] = "ambiguous"
            reason[main[weak]] = "std over 5 % of its link lengths: the linear error bound does not hold"
        if alternative is not None:
            with np.errstate(invalid="ignore"):
                moved = np.linalg.norm(alternative[main] - x, axis=1)
            other = (status[main] == "unique") & ~np.isnan(moved) & (moved > np.maximum(4.0 * link_s, 5.0 * std))
            status[main[other]] = "ambiguous"
            reason[main[other]] = "another fit of the ranges, as good, places it elsewhere (a mirror or a fold)"
        kept_loc = status[main] == "unique"
        if 4 <= kept_loc.sum() <= COV_MAX_NODES:
            # the gauge is the localized set: once more if UAVs left it
            c = c if (kept_loc == loc).all() else _covariance(x, sub, sigma[np.ix_(main, main)], kept_loc, status, reason, main)
            cov[main[kept_loc]] = c[kept_loc]
            cov[main[status[main] != "unique"]] = np.nan
    t3 = time.perf_counter()
    return Verdict(
        status=status,
        reason=reason,
        position_cov=cov,
        main=main,
        mirror_ambiguous=mirror_amb,
        misfit=misfit,
        timings={"rigidity": t1 - t0, "checks": t2 - t1, "covariance": t3 - t2},
    )


def resolve_with_prior(
    positions: NDArray[np.float64],
    twins: NDArray[np.bool_],
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    prior: NDArray[np.float64],
    prior_std_m: NDArray[np.float64],
    *,
    gate_sigmas: float = 4.0,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Settle mirror ambiguities with a prior (e.g. the tracks' prediction).

    A UAV that is ambiguous because its mirror through its neighbours' plane fits its
    links as well (on 3 links, or with nearly coplanar neighbours) has two candidate
    positions. With a prior in the map's
    frame (the predicted tracks, aligned on the localized UAVs), the candidate within
    ``gate_sigmas`` of the prior wins when the other lies outside it; the data and the
    prior together then determine the UAV.

    Parameters
    ----------
    positions : ndarray, shape (L, 3)
        The map (NaN = unplaced).
    twins : ndarray of bool, shape (L,)
        The mirror-ambiguous UAVs (see :func:`mirror_twins`).
    d, sigma : ndarray, shape (L, L)
        Symmetric ranges (``inf`` = missing) and their std.
    prior : ndarray, shape (L, 3)
        Prior positions in the map's frame, NaN where none.
    prior_std_m : ndarray, shape (L,)
        Per-axis std of the prior (the prediction's and the map's, combined).

    Returns
    -------
    positions : ndarray, shape (L, 3)
        The map with resolved UAVs moved to their winning candidate.
    resolved : ndarray of bool, shape (L,)
    """
    out = np.asarray(positions, dtype=np.float64).copy()
    resolved = np.zeros(len(out), dtype=bool)
    placed = np.isfinite(out[:, 0])
    cand = np.flatnonzero(np.asarray(twins, dtype=bool) & placed & np.isfinite(prior[:, 0]))
    if not cand.size:
        return out, resolved
    adj = np.isfinite(d) & placed[:, None] & placed[None, :]
    np.fill_diagonal(adj, False)
    cand = cand[adj[cand].sum(axis=1) >= 3]
    i, j = np.nonzero(np.triu(adj, k=1))
    _, _, mirror = mirror_test(out, i, j, d[i, j], sigma[i, j], cand)
    gate = gate_sigmas * np.sqrt(3.0) * prior_std_m[cand]
    near_here = np.linalg.norm(out[cand] - prior[cand], axis=1)
    near_mirror = np.linalg.norm(mirror - prior[cand], axis=1)
    take_mirror = (near_mirror <= gate) & (near_here > gate)
    keep_here = (near_here <= gate) & (near_mirror > gate)
    out[cand[take_mirror]] = mirror[take_mirror]
    resolved[cand[take_mirror | keep_here]] = True
    return out, resolved


def mirror_twins(status: NDArray[np.str_], reason: NDArray[np.str_]) -> NDArray[np.bool_]:
    """The ambiguous UAVs whose alternative is their own mirror image (not a fold of a
    whole part): those a prior position can settle."""
    return (np.asarray(status) == "ambiguous") & (np.char.find(np.asarray(reason, dtype=str), "mirror") >= 0)
