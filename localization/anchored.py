"""The anchored problem: the swarm in a local NED frame from ranges, anchors and baro.

The relative pipeline (:func:`localization.localize`) is the cold start: anchors are just
more nodes in its range matrix. Its map is then put in NED by a rigid fit on the anchors
(only to initialize) and refined jointly:

    min Σ_links ((|p_i − p_j| − r_ij) / σ_ij)² + Σ_i ((−z_i + b − h_i) / σ_h)²

over the free nodes' positions p_i (NED, z down) and the baro offset b, with the anchors'
coordinates fixed — they enter the estimation as known, not through a Procrustes fit of
the result. Baro altitudes h_i = altitude + b + noise share one unknown offset b (the
baro's drift), so they carry altitude *differences*; with anchors b is observable too.
Without anchors the altitudes still fix "up" (no vertical mirror, no fold of a flat
swarm about a horizontal plane); the map is then relative: NED axes up to a horizontal
translation and a rotation about the vertical (and a horizontal mirror), ``frame =
"relative"``.

Anchors suffice when >= 4 of them are not coplanar, or >= 3 (not collinear) with the
ground rule ``above = True``: every UAV is above the anchors' plane, which picks one of
the two mirror images a plane of anchors leaves (:func:`check_anchors`).

Each free node's covariance is the inverse Fisher information of what was measured at
the estimate (:func:`localization.crlb.anchored_covariance`): no gauge with anchors.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.stats
from numpy.typing import ArrayLike, NDArray

from swarmloc.errors import ConfigError
from swarmloc.validate import invalid

from .crlb import anchored_covariance, fisher_information
from .procrustes import planarity, rigid_fit
from .ranges import edge_list
from .verify import DECISIVE_CHI2, mirror_test

__all__ = ["ANCHOR_PLANARITY", "MIN_ANCHOR_SEPARATION_M", "Anchors", "check_anchors", "solve_anchored", "with_anchors"]

log = logging.getLogger(__name__)

ANCHOR_PLANARITY = 0.02
"""Anchor sets thinner than this (third over first singular value) count as coplanar."""
MIN_ANCHOR_SEPARATION_M = 1.0
"""Two anchors closer than this are "at the same place"."""
TRIM_SIGMAS = 4.0
"""After a robust (Huber) fit, links off by more than this many σ are dropped."""
MISFIT_SIGMAS = 5.0
"""A link or altitude off by more than this many σ at the joint solution: its UAVs are not claimed."""
TWIN_FIT_P = 1e-3
"""A mirror twin is settled only if its links' χ² at its better position has a p-value above this."""
PLACE_PASSES = 20
"""Rounds of placing UAVs from their claimed neighbours and their altitude."""
NEIGHBOUR_SPREAD = 0.1
"""Neighbours thinner than this (second over first singular value) are collinear."""
LM_MAX_ITER = 50
DENSE_SOLVE_MAX = 1200
"""Up to this many parameters the normal equations are solved dense."""


@dataclass(frozen=True, eq=False)
class Anchors:
    """Nodes whose NED positions are known: surveyed ground beacons, UAVs with a fix.

    Attributes
    ----------
    ids : ndarray of int, shape (m,)
        Rows of the range matrix.
    positions : ndarray, shape (m, 3)
        NED metres (x north, y east, z down).
    above : bool
        The ground rule: every other node is above the anchors' plane (smaller z),
        which is what makes 3 (or coplanar) anchors enough.
    """

    ids: NDArray[np.intp]
    positions: NDArray[np.float64]
    above: bool = False

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids)
        pos = np.asarray(self.positions, dtype=np.float64)
        if ids.ndim != 1 or (ids.size and ids.dtype.kind not in "iu") or len(set(ids.tolist())) != ids.size:
            raise invalid("anchors.ids", "distinct ints", self.ids)
        if pos.shape != (ids.size, 3) or not np.isfinite(pos).all():
            raise invalid("anchors.positions", f"a finite ({ids.size}, 3) array of NED metres", pos.shape)
        object.__setattr__(self, "ids", ids.astype(np.intp))
        object.__setattr__(self, "positions", pos)
        check_anchors(pos, above=self.above)


def _bad(name: str, allowed: str, got: str) -> ConfigError:
    return ConfigError(f"{name} must be {allowed}; got {got}")


def check_anchors(positions: ArrayLike, *, above: bool, name: str = "anchors") -> None:
    """Raise :class:`ConfigError` unless these anchors fix a NED frame.

    Enough: >= 4 not coplanar, or >= 3 not collinear with ``above``; no two closer than
    :data:`MIN_ANCHOR_SEPARATION_M`.
    """
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    m = p.shape[0]
    need = "3 (not collinear, with the ground rule above = true)" if above else "4 (not coplanar)"
    if m < (3 if above else 4):
        raise _bad(name, f">= {need} anchors", f"{m} anchor(s)")
    gap = np.linalg.norm(p[:, None] - p[None, :], axis=2) + np.diag(np.full(m, np.inf))
    if gap.min() < MIN_ANCHOR_SEPARATION_M:
        a, b = np.unravel_index(np.argmin(gap), gap.shape)
        raise _bad(
            name, f"anchors at least {MIN_ANCHOR_SEPARATION_M:g} m apart",
            f"anchors {a} and {b} {gap[a, b]:.3g} m apart",
        )
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if s[1] < ANCHOR_PLANARITY * s[0]:
        raise _bad(name, f">= {need} anchors", "collinear anchors")
    if not above and s[2] < ANCHOR_PLANARITY * s[0]:
        raise _bad(
            name, "4 or more anchors not coplanar (or the ground rule above = true)",
            f"coplanar anchors (thickness {s[2] / s[0]:.3g} < {ANCHOR_PLANARITY})",
        )


def _plane(points: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centre and unit normal of the best plane, the normal pointing up (−z in NED)."""
    c = points.mean(axis=0)
    normal = np.linalg.svd(points - c, full_matrices=False)[2][2]
    return c, (normal if normal[2] < 0 else -normal)


def _initial_ned(
    rel: NDArray[np.float64], anchors: Anchors, placed: NDArray[np.bool_]
) -> NDArray[np.float64] | None:
    """The relative map in NED by a rigid fit on the placed anchors (an initial guess)."""
    ids = anchors.ids[placed[anchors.ids]]
    if ids.size < 3:
        return None
    src, dst = rel[ids], anchors.positions[placed[anchors.ids]]
    others = placed.copy()
    others[anchors.ids] = False
    thick = planarity(dst) > ANCHOR_PLANARITY if ids.size >= 4 else False
    if thick:
        return rigid_fit(src, dst, planarity_tol=0.0).apply(rel)
    if not anchors.above:
        return None
    # Coplanar anchors: the proper fit and its mirror through their plane both fit them;
    # the ground rule keeps the one with the UAVs above it.
    x = rigid_fit(src, dst, reflection=False, planarity_tol=0.0).apply(rel)
    c, up = _plane(dst)
    h = (x[others] - c) @ up
    if np.sum(h > 0) < np.sum(h < 0):
        x = x - 2.0 * ((x - c) @ up)[:, None] * up
    return x


def _initial_vertical(
    rel: NDArray[np.float64], nodes: NDArray[np.intp], altitudes: NDArray[np.float64]
) -> NDArray[np.float64] | None:
    """The relative map rotated so that −z follows the baro altitudes (no anchors).

    h ≈ a·p + c by least squares over the nodes with an altitude: a is "up" in the map's
    frame. x then points along the map's largest horizontal spread (deterministic).
    """
    ok = nodes[np.isfinite(altitudes[nodes])]
    if ok.size < 4:
        return None
    a_mat = np.column_stack([rel[ok], np.ones(ok.size)])
    coef, *_ = np.linalg.lstsq(a_mat, altitudes[ok], rcond=None)
    up = coef[:3]
    if not 0.5 < np.linalg.norm(up) < 2.0:  # altitudes that do not fit the map's scale
        return None
    down = -up / np.linalg.norm(up)
    c = rel[nodes].mean(axis=0)
    flat = (rel[nodes] - c) - np.outer((rel[nodes] - c) @ down, down)
    e1 = np.linalg.svd(flat, full_matrices=False)[2][0]
    e1 = e1 - (e1 @ down) * down
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(down, e1)
    rot = np.vstack([e1, e2, down])
    x = (rel - c) @ rot.T
    x[:, 2] += -np.nanmean(altitudes[ok]) - np.mean(x[ok, 2])
    return x


@dataclass
class _Problem:
    """The joint least-squares problem: free nodes' coordinates (+ the baro offset)."""

    x_fixed: NDArray[np.float64]  # (L, 3) all positions; free rows are overwritten
    free: NDArray[np.intp]
    i: NDArray[np.intp]
    j: NDArray[np.intp]
    r: NDArray[np.float64]
    s: NDArray[np.float64]
    alt_nodes: NDArray[np.intp]
    alt_h: NDArray[np.float64]
    alt_s: NDArray[np.float64]
    offset: bool
    b_fixed: float = 0.0  # the baro offset when it is not a parameter

    def __post_init__(self) -> None:
        n = self.x_fixed.shape[0]
        self.col = np.full(n, -1)
        self.col[self.free] = np.arange(self.free.size)
        self.m = 3 * self.free.size + int(self.offset)

    def unpack(self, theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
        x = self.x_fixed.copy()
        x[self.free] = theta[: 3 * self.free.size].reshape(-1, 3)
        return x, float(theta[-1]) if self.offset else self.b_fixed

    def residuals(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        x, b = self.unpack(theta)
        dist = np.linalg.norm(x[self.i] - x[self.j], axis=1)
        alt = (-x[self.alt_nodes, 2] + b - self.alt_h) / self.alt_s
        return np.concatenate([(dist - self.r) / self.s, alt])

    def jacobian(self, theta: NDArray[np.float64]) -> scipy.sparse.csr_matrix:
        x, _ = self.unpack(theta)
        diff = x[self.i] - x[self.j]
        u = diff / np.maximum(np.linalg.norm(diff, axis=1), 1e-9)[:, None] / self.s[:, None]
        e = self.i.size
        rows, cols, vals = [], [], []
        for node, sign in ((self.i, 1.0), (self.j, -1.0)):
            c = self.col[node]
            k = np.flatnonzero(c >= 0)
            rows.append(np.repeat(k, 3))
            cols.append((3 * c[k][:, None] + np.arange(3)).ravel())
            vals.append((sign * u[k]).ravel())
        c = self.col[self.alt_nodes]
        k = np.flatnonzero(c >= 0)
        rows.append(e + k)
        cols.append(3 * c[k] + 2)
        vals.append(-1.0 / self.alt_s[k])
        if self.offset:
            rows.append(e + np.arange(self.alt_nodes.size))
            cols.append(np.full(self.alt_nodes.size, self.m - 1))
            vals.append(1.0 / self.alt_s)
        return scipy.sparse.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(e + self.alt_nodes.size, self.m),
        )

    def solve(self, x0: NDArray[np.float64], b0: float, loss: str, f_scale: float) -> tuple[NDArray[np.float64], float]:
        """Levenberg–Marquardt on the sparse normal equations (Huber by IRLS weights).

        The start is within a few σ of the optimum (the relative pipeline's refined map),
        so plain LM converges in a handful of steps; without anchors the horizontal gauge
        (translation, rotation about the vertical) is held by a tiny ridge.
        """
        theta = np.concatenate([x0[self.free].ravel(), [b0] if self.offset else []])

        def weights(z: NDArray[np.float64]) -> NDArray[np.float64]:
            if loss == "linear":
                return np.ones_like(z)
            return np.minimum(1.0, f_scale / np.maximum(np.abs(z), 1e-12))  # Huber IRLS

        def cost(t: NDArray[np.float64]) -> float:
            z = self.residuals(t)
            w = weights(z)
            return float(np.sum(np.where(w < 1, 2 * f_scale * np.abs(z) - f_scale**2, z**2)))

        lam, c = 1e-3, cost(theta)
        for _ in range(LM_MAX_ITER):
            z = self.residuals(theta)
            sw = np.sqrt(weights(z))
            jac = scipy.sparse.diags(sw) @ self.jacobian(theta)
            a = (jac.T @ jac).tocsc()
            g = jac.T @ (sw * z)
            diag = a.diagonal()
            ridge = 1e-9 * float(diag.mean() or 1.0)
            while True:
                step = _solve_spd(a + scipy.sparse.diags(lam * diag + ridge), -g)
                trial = theta + step
                c_new = cost(trial)
                if c_new <= c:
                    break
                lam *= 4.0
                if lam > 1e8:
                    return self.unpack(theta)
            theta, done = trial, c - c_new <= 1e-10 * max(c, 1.0) or np.abs(step).max() < 1e-7
            c, lam = c_new, max(lam / 3.0, 1e-9)
            if done:
                break
        return self.unpack(theta)


def _solve_spd(a: scipy.sparse.spmatrix, b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Solve a symmetric positive definite sparse system (dense Cholesky when small)."""
    import scipy.linalg
    import scipy.sparse.linalg

    try:
        if a.shape[0] <= DENSE_SOLVE_MAX:
            return scipy.linalg.cho_solve(scipy.linalg.cho_factor(a.toarray(), check_finite=False), b, check_finite=False)
        step = scipy.sparse.linalg.spsolve(a, b)
    except (np.linalg.LinAlgError, RuntimeError):
        return np.zeros_like(b)  # no step: the fit stops where it is
    return np.where(np.isfinite(step), step, 0.0)


def solve_anchored(
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    positions: NDArray[np.float64],
    status: NDArray[np.str_],
    reason: NDArray[np.str_],
    components: list[NDArray[np.intp]],
    *,
    anchors: Anchors | None,
    altitudes: NDArray[np.float64] | None,
    altitude_sigma: float | NDArray[np.float64],
    loss: str = "linear",
    huber_scale: float = 1.345,
    grow: bool = False,
) -> dict[str, object]:
    """Refine a relative map into NED with anchors fixed and baro altitudes as measurements.

    Parameters
    ----------
    d, sigma : ndarray, shape (L, L)
        The symmetric range matrix (inf = missing) and each link's σ.
    positions, status, reason, components
        The relative pipeline's result (its map is the start).
    anchors : Anchors or None
    altitudes : ndarray, shape (L,), or None
        Baro altitudes in metres (up), NaN where none came; a common unknown offset.
    altitude_sigma : float or ndarray (L,)
        Std of one baro altitude, metres.
    loss, huber_scale
        As the refinement's; a Huber fit is followed by a Gaussian fit on the links
        within :data:`TRIM_SIGMAS`.
    grow : bool
        With altitudes, claim and place UAVs from >= 3 claimed neighbours and their
        altitude (:func:`_grow_with_altitude`, :func:`_place_with_altitude`).

    Returns
    -------
    dict
        ``positions`` (L, 3), ``status``, ``reason``, ``position_cov`` (L, 3, 3), ``frame``
        ("ned" or "relative"), ``baro_offset_m``, ``mirrors_resolved``, ``trimmed_links``,
        ``misfits`` (UAVs no longer claimed because a link or altitude misfits by > 5 σ),
        ``grown_with_baro`` (UAVs claimed by :func:`_grow_with_altitude`),
        ``placed_with_baro`` (UAVs no start placed, placed by :func:`_place_with_altitude`);
        or ``frame = "relative"`` and ``positions = None`` when nothing could be done
        (too few anchors placed and no altitudes): the relative result stands.
    """
    n = d.shape[0]
    if anchors is not None and anchors.ids.size and anchors.ids.max() >= n:
        raise ConfigError(f"anchors.ids must be < the range matrix size {n}; got {anchors.ids.max()}")
    h = None if altitudes is None else np.asarray(altitudes, dtype=np.float64)
    if h is not None and h.shape != (n,):
        raise ConfigError(f"altitudes must have shape ({n},); got {h.shape}")
    s_alt = np.broadcast_to(np.asarray(altitude_sigma, dtype=np.float64), (n,))
    if h is not None and not np.all(np.isfinite(s_alt) & (s_alt > 0)):
        raise ConfigError(f"altitude_sigma must be finite metres > 0; got {altitude_sigma!r}")
    placed = np.isfinite(positions[:, 0])
    fixed = np.zeros(n, dtype=bool)
    if anchors is not None:
        fixed[anchors.ids] = True
    # the rigid component holding most placed anchors (or the largest) is the one solved
    def anchors_in(c: NDArray[np.intp]) -> int:
        return int((fixed[c] & placed[c]).sum())

    comp = max(components, key=lambda c: (anchors_in(c), len(c))) if components else np.zeros(0, np.intp)
    x0 = None
    frame = "relative"
    if anchors is not None and comp.size:
        inside = np.zeros(n, dtype=bool)
        inside[comp] = True
        x0 = _initial_ned(positions, anchors, placed & inside)
        frame = "ned" if x0 is not None else "relative"
    if x0 is None and h is not None and comp.size:
        x0 = _initial_vertical(positions, comp[placed[comp]], h)
    if x0 is None:
        return {"positions": None, "frame": "relative"}
    free_mask = np.zeros(n, dtype=bool)
    free_mask[comp] = True
    free_mask &= placed & ~fixed
    if frame == "ned":
        x0[anchors.ids] = anchors.positions
        use = free_mask | fixed
    else:  # no anchors in NED: every placed node of the component is free
        free_mask[comp] = placed[comp]
        use = free_mask.copy()
    alt_ok = np.isfinite(h) if h is not None else np.zeros(n, dtype=bool)
    offset = frame == "ned" and bool((use & alt_ok).any())
    b0 = float(np.median(h[use & alt_ok] + x0[use & alt_ok, 2])) if offset else 0.0
    robust = "linear" if loss == "linear" else "huber"

    status = np.asarray(status).copy()
    reason = np.asarray(reason, dtype=object).copy()

    def fit_part(
        x: NDArray[np.float64], b: float, part: NDArray[np.bool_], among: NDArray[np.bool_], with_offset: bool,
    ) -> tuple[NDArray[np.float64], float, tuple[NDArray, ...], int]:
        """The fit of the ``part`` nodes on their links among ``among`` (Huber, then
        Gaussian on the links within TRIM_SIGMAS); the offset a parameter or held."""
        free = np.flatnonzero(part)
        ii, jj, rr = edge_list(np.where(among[:, None] & among[None, :], d, np.inf))
        keep = part[ii] | part[jj]
        ii, jj, rr = ii[keep], jj[keep], rr[keep]
        ss = sigma[ii, jj]
        alt_nodes = np.flatnonzero(among & alt_ok)

        def problem(i_, j_, r_, s_) -> _Problem:  # type: ignore[no-untyped-def]
            return _Problem(x, free, i_, j_, r_, s_, alt_nodes, h[alt_nodes] if h is not None else np.zeros(0),
                            s_alt[alt_nodes], with_offset, b_fixed=b)

        x, b = problem(ii, jj, rr, ss).solve(x, b, robust, huber_scale)
        dropped = 0
        if robust != "linear":
            z = np.abs(np.linalg.norm(x[ii] - x[jj], axis=1) - rr) / ss
            ok = z <= TRIM_SIGMAS
            dropped = int((~ok).sum())
            ii, jj, rr, ss = ii[ok], jj[ok], rr[ok], ss[ok]
            x, b = problem(ii, jj, rr, ss).solve(x, b, "linear", 1.0)
        return x, b, (ii, jj, rr, ss), dropped

    def fit(x: NDArray[np.float64], b: float) -> tuple[NDArray[np.float64], float, tuple[NDArray, ...], int]:
        """The joint fit of the free nodes: first the claimed ones (and anchors) on their
        own links, then the rest with those held. A placed UAV the relative checks did
        not claim (flexible, or set aside: a fold's) would otherwise pull the claimed map
        with its links: on a flat 8-links swarm 21 claimed UAVs sat 5-14 m off, std 1 m."""
        core = use & ((status == "unique") | fixed)
        stages = [(free_mask & core, core, offset), (free_mask & ~core, use, False)]
        if not (free_mask & core).any():
            stages = [(free_mask, use, offset)]
        links, dropped = [], 0
        for part, among, with_offset in stages:
            if part.any():
                x, b, lk, dr = fit_part(x, b, part, among, with_offset)
                links.append(lk)
                dropped += dr
        if not links:
            links = [(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0), np.zeros(0))]
        ii, jj, rr, ss = (np.concatenate([lk[k] for lk in links]) for k in range(4))
        return x, b, (ii, jj, rr, ss, np.flatnonzero(use & alt_ok)), dropped

    x, b, (i, j, r, s, alt_nodes), trimmed = fit(x0, b0)

    # mirror twins of the relative map: the altitudes (and anchors' links) may choose
    resolved = 0
    twins = np.flatnonzero(free_mask & (status == "ambiguous")
                           & (np.char.find(np.asarray(reason, dtype=str), "mirror") >= 0))
    if twins.size:
        here, there, mirror = mirror_test(x, i, j, r, s, twins)
        # the twin's own links must fit where it is settled: two points meet three spheres,
        # and a position the refinement left between them (a poor local minimum) has a
        # mirror as poor, which the altitude would "settle" all the same
        n_links = np.bincount(np.concatenate([i, j]), minlength=n)[twins]
        links_ok = np.minimum(here, there) <= scipy.stats.chi2.isf(TWIN_FIT_P, np.maximum(n_links, 1))
        # and it hangs on >= 3 claimed UAVs (or anchors): on unclaimed ones it is no better placed than they
        claimed = use & ((status == "unique") | fixed)
        to_claimed = np.bincount(np.concatenate([i[claimed[j]], j[claimed[i]]]), minlength=n)[twins]
        links_ok &= to_claimed >= 3
        if h is not None:
            dz_here = np.where(np.isfinite(h[twins]), ((-x[twins, 2] + b - h[twins]) / s_alt[twins]) ** 2, 0.0)
            dz_there = np.where(np.isfinite(h[twins]), ((-mirror[:, 2] + b - h[twins]) / s_alt[twins]) ** 2, 0.0)
            here, there = here + dz_here, there + dz_there
        better_there = there < here - DECISIVE_CHI2
        settled = (np.abs(there - here) >= DECISIVE_CHI2) & links_ok
        reason[twins[~links_ok]] = "mirror twin whose links misfit at both positions, or not on 3 claimed UAVs"
        if better_there.any():
            x[twins[better_there]] = mirror[better_there]
        status[twins[settled]] = "unique"
        reason[twins[settled]] = "mirror twin settled by " + ("baro and anchors" if frame == "ned" else "baro")
        resolved = int(settled.sum())
        if better_there.any():
            x, b, (i, j, r, s, alt_nodes), trimmed = fit(x, b)

    grown = placed_with_baro = 0
    if h is not None and grow:
        grown = _grow_with_altitude(x, b, i, j, r, s, h, s_alt, status, reason, free_mask, fixed & use)
        # UAVs no start placed: trilaterated from >= 3 claimed neighbours and their altitude
        for _ in range(PLACE_PASSES):
            known = use & ((status == "unique") | fixed)
            new, pos = _place_with_altitude(x, b, d, sigma, h, s_alt, known, ~use & ~fixed & alt_ok)
            if not new.size:
                break
            x[new] = pos
            use[new] = free_mask[new] = True
            status[new] = "unique"
            reason[new] = "placed by >= 3 localized neighbours and its baro altitude"
            placed_with_baro += int(new.size)
            x, b, (i, j, r, s, alt_nodes), trimmed = fit(x, b)
            grown += _grow_with_altitude(x, b, i, j, r, s, h, s_alt, status, reason, free_mask, fixed & use)
    free = np.flatnonzero(free_mask)

    # a UAV whose links or baro the joint fit cannot explain is not claimed (a fold the
    # ranges alone fitted, which the altitudes contradict)
    z_link = np.abs(np.linalg.norm(x[i] - x[j], axis=1) - r) / s
    misfit = np.zeros(n, dtype=bool)
    misfit[i[z_link > MISFIT_SIGMAS]] = misfit[j[z_link > MISFIT_SIGMAS]] = True
    if h is not None:
        z_alt = np.abs(-x[alt_nodes, 2] + b - h[alt_nodes]) / s_alt[alt_nodes]
        misfit[alt_nodes[z_alt > MISFIT_SIGMAS]] = True
    misfit &= free_mask & (status == "unique")
    status[misfit] = "ambiguous"
    reason[misfit] = "misfit at the " + ("anchored" if frame == "ned" else "baro") + " solution (> 5 σ)"

    measured = np.zeros((n, n), dtype=bool)
    measured[i, j] = measured[j, i] = True
    ss = np.ones((n, n))
    ss[i, j] = ss[j, i] = s
    def covariance(nodes: NDArray[np.bool_]) -> NDArray[np.float64]:
        sub = np.flatnonzero(nodes)
        if frame == "ned":
            return anchored_covariance(
                x[sub], measured[np.ix_(sub, sub)], ss[np.ix_(sub, sub)], fixed=fixed[sub],
                altitude_sigma=None if h is None else s_alt[sub],
                has_altitude=None if h is None else np.isfinite(h[sub]), offset=offset,
            )
        return _relative_vertical_covariance(x[sub], measured[np.ix_(sub, sub)], ss[np.ix_(sub, sub)],
                                             s_alt[sub], np.isfinite(h[sub]))

    cov = np.full((n, 3, 3), np.nan)
    cov[use] = covariance(use)  # what a UAV not claimed is worth (a twin the tracks settle)
    # a claimed UAV's error bound: from the claimed UAVs' (and anchors') own links only,
    # as they were fitted
    core = use & ((status == "unique") | fixed)
    if core.any() and not core[use].all():
        cov[core] = covariance(core)
    out_pos = np.full((n, 3), np.nan)
    out_pos[use] = x[use]
    # what is not tied to the solved component has no position in this frame
    lost = placed & ~use
    if frame == "ned" and anchors is not None:
        out_pos[anchors.ids] = anchors.positions
        cov[anchors.ids] = 0.0
        status[anchors.ids] = "unique"
        reason[anchors.ids] = "anchor: position known"
        lost[anchors.ids] = False
    status[lost] = "unplaced"
    reason[lost] = "not in the anchored component"
    singular = ~np.isfinite(cov).all(axis=(1, 2)) | (np.diagonal(cov, axis1=1, axis2=2) < 0).any(axis=1)
    singular &= status == "unique"
    status[singular] = "flexible"
    reason[singular] = "Fisher information singular at the anchored estimate"
    status[np.isnan(out_pos[:, 0])] = "unplaced"
    log.debug("anchored: frame %s, %d free, %d mirrors settled, baro offset %.2f m", frame, free.size, resolved, b)
    return {
        "positions": out_pos, "status": status, "reason": reason.astype(str), "position_cov": cov,
        "frame": frame, "baro_offset_m": b if offset else float("nan"), "mirrors_resolved": resolved,
        "trimmed_links": trimmed, "misfits": int(misfit.sum()), "grown_with_baro": grown,
        "placed_with_baro": placed_with_baro,
    }


def _grow_with_altitude(
    x: NDArray[np.float64], b: float, i: NDArray[np.intp], j: NDArray[np.intp], r: NDArray[np.float64],
    s: NDArray[np.float64], h: NDArray[np.float64], s_alt: NDArray[np.float64], status: NDArray[np.str_],
    reason: NDArray[np.object_], free: NDArray[np.bool_], fixed: NDArray[np.bool_],
) -> int:
    """Claim the UAVs that ranges to >= 3 claimed neighbours and their altitude determine.

    Three spheres about neighbours that are not collinear meet in two points, mirror
    images through the neighbours' plane; the altitude picks one (unless that plane is
    vertical). So a UAV the relative checks could not claim (not globally rigid on ranges
    alone) is determined once >= 3 of its neighbours are, if its links to them and its
    altitude fit (<= 5 σ each, and the links' χ² at p >= TWIN_FIT_P) and its mirror fits them
    decisively worse (Δχ² >= 25). Grown
    outwards from the claimed UAVs (and the anchors), pass by pass. Returns how many.
    """
    total = 0
    for _ in range(50):
        known = (status == "unique") | fixed
        cand = np.flatnonzero(free & ~known & (status != "unplaced") & np.isfinite(h))
        if not cand.size:
            break
        to_known = (np.isin(i, cand) & known[j]) | (np.isin(j, cand) & known[i])
        ii, jj, rr, ss = i[to_known], j[to_known], r[to_known], s[to_known]
        deg = np.bincount(np.concatenate([ii, jj]), minlength=len(x))
        cand = cand[deg[cand] >= 3]
        if not cand.size:
            break
        here, there, mirror = mirror_test(x, ii, jj, rr, ss, cand)
        alt_here = ((-x[cand, 2] + b - h[cand]) / s_alt[cand]) ** 2
        alt_there = ((-mirror[:, 2] + b - h[cand]) / s_alt[cand]) ** 2
        ok = np.zeros(cand.size, dtype=bool)
        for k, node in enumerate(cand):
            links = (ii == node) | (jj == node)
            nb = np.where(ii[links] == node, jj[links], ii[links])
            z = np.abs(np.linalg.norm(x[nb] - x[node], axis=1) - rr[links]) / ss[links]
            spread = np.linalg.svd(x[nb] - x[nb].mean(axis=0), compute_uv=False)
            fits = (z.max() <= MISFIT_SIGMAS and alt_here[k] <= MISFIT_SIGMAS**2
                    and float(np.sum(z**2)) <= scipy.stats.chi2.isf(TWIN_FIT_P, z.size))
            apart = spread[1] > NEIGHBOUR_SPREAD * spread[0]  # not collinear: two points, not a circle
            ok[k] = fits and apart and (there[k] + alt_there[k]) - (here[k] + alt_here[k]) >= DECISIVE_CHI2
        if not ok.any():
            break
        status[cand[ok]] = "unique"
        reason[cand[ok]] = "determined by >= 3 localized neighbours and its baro altitude"
        total += int(ok.sum())
    return total


def _place_with_altitude(
    x: NDArray[np.float64], b: float, d: NDArray[np.float64], sigma: NDArray[np.float64],
    h: NDArray[np.float64], s_alt: NDArray[np.float64], known: NDArray[np.bool_], cand: NDArray[np.bool_],
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Positions for unplaced UAVs with >= 3 links to claimed ones, claimed only when decisive.

    Each UAV's position is fitted (Gauss–Newton, its neighbours fixed, its altitude a
    measurement, from 8 starts around them at its baro height) and kept only if its links
    and altitude fit (<= 5 σ), its neighbours are not collinear, and its mirror through
    their plane fits decisively worse (the test of :func:`_grow_with_altitude`).
    """
    out_ids: list[int] = []
    out_pos: list[NDArray[np.float64]] = []
    for k in np.flatnonzero(cand):
        nb = np.flatnonzero(known & np.isfinite(d[k]))
        nb = nb[nb != k]
        if nb.size < 3:
            continue
        q, rr, ss = x[nb], d[k, nb], sigma[k, nb]
        zh = b - h[k]  # NED z from the altitude: -z + b = h
        horiz = np.sqrt(np.maximum(rr**2 - (zh - q[:, 2]) ** 2, 0.0))
        c = q[:, :2].mean(axis=0)
        rad = float(np.median(horiz))
        best, best_cost = None, np.inf
        for ang in np.linspace(0.0, 2 * np.pi, 8, endpoint=False):
            p = np.array([c[0] + rad * np.cos(ang), c[1] + rad * np.sin(ang), zh])
            for _ in range(20):
                diff = p - q
                dist = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
                jac = np.vstack([diff / dist[:, None] / ss[:, None], [0.0, 0.0, -1.0 / s_alt[k]]])
                res = np.concatenate([(dist - rr) / ss, [(-p[2] + b - h[k]) / s_alt[k]]])
                step = np.linalg.lstsq(jac, -res, rcond=None)[0]
                p = p + step
                if np.abs(step).max() < 1e-6:
                    break
            dist = np.linalg.norm(p - q, axis=1)
            cost = float(np.sum(((dist - rr) / ss) ** 2) + ((-p[2] + b - h[k]) / s_alt[k]) ** 2)
            if cost < best_cost:
                best, best_cost = p, cost
        z = np.abs(np.linalg.norm(best - q, axis=1) - rr) / ss
        z_alt = abs(-best[2] + b - h[k]) / s_alt[k]
        spread = np.linalg.svd(q - q.mean(axis=0), compute_uv=False)
        if z.max() > MISFIT_SIGMAS or z_alt > MISFIT_SIGMAS or spread[1] <= NEIGHBOUR_SPREAD * spread[0]:
            continue
        tmp = x.copy()
        tmp[k] = best
        here, there, mirror = mirror_test(tmp, np.full(nb.size, k), nb, rr, ss, np.array([k]))
        there_alt = ((-mirror[0, 2] + b - h[k]) / s_alt[k]) ** 2
        if (there[0] + there_alt) - (here[0] + z_alt**2) >= DECISIVE_CHI2:
            out_ids.append(int(k))
            out_pos.append(best)
    return np.array(out_ids, dtype=np.intp), np.array(out_pos).reshape(-1, 3)


def _relative_vertical_covariance(
    x: NDArray[np.float64], measured: NDArray[np.bool_], sigma: NDArray[np.float64],
    alt_sigma: NDArray[np.float64], has: NDArray[np.bool_],
) -> NDArray[np.float64]:
    """Covariance with altitudes but no anchors: the 3-dim gauge (horizontal translation,
    rotation about the vertical) in the minimum-norm gauge, J⁺ = (J + N Nᵀ)⁻¹ − N Nᵀ."""
    n = x.shape[0]
    info = fisher_information(x, measured, sigma)
    zc = 3 * np.arange(n) + 2
    info[zc, zc] += np.where(has, 1.0 / alt_sigma**2, 0.0)
    c = x - x.mean(axis=0)
    g = np.zeros((n, 3, 3))
    g[:, 0, 0] = g[:, 1, 1] = 1.0
    g[:, :, 2] = np.cross(np.array([0.0, 0.0, 1.0]), c)
    basis, _ = np.linalg.qr(g.reshape(3 * n, 3))
    scale = float(np.trace(info)) / info.shape[0] or 1.0
    try:
        inv = np.linalg.inv(info / scale + basis @ basis.T)
    except np.linalg.LinAlgError:
        return np.full((n, 3, 3), np.inf)
    pinv = (inv - basis @ basis.T) / scale
    blk = pinv.reshape(n, 3, n, 3)
    return blk[np.arange(n), :, np.arange(n), :]


def with_anchors(result: object, d: NDArray[np.float64], sigma: NDArray[np.float64], **kwargs: object) -> object:
    """The :class:`~localization.pipeline.LocalizationResult` ``result`` solved anchored
    (:func:`solve_anchored`), with ``frame`` and ``info["anchored"]`` set."""
    res = result
    out = solve_anchored(
        d, sigma, res.positions, res.status, res.info["status_reason"], res.components, **kwargs  # type: ignore[attr-defined]
    )
    if out["positions"] is None:
        return res
    pos = out.pop("positions")
    info = {**res.info, "status_reason": out.pop("reason"), "anchored": out}  # type: ignore[attr-defined]
    return dataclasses.replace(
        res, positions=pos, unplaced=np.flatnonzero(np.isnan(pos).any(axis=1)),
        status=out.pop("status"), position_cov=out.pop("position_cov"), frame=out["frame"], info=info,
    )
