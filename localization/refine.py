"""Global refinement: weighted nonlinear least squares on all measured ranges.

minimise Σ_(i,j)∈E ρ( ((||p_i - p_j|| - d_ij) / σ_ij)² ), the maximum-likelihood fit for
Gaussian range noise (ρ = identity, ``loss="linear"``), with weights 1/σ_ij², or a
Huber ρ (``loss="huber"``) that caps the pull of NLoS outliers beyond
``huber_scale``·σ. Solved by scipy's trust-region reflective Levenberg–Marquardt with
an analytic sparse Jacobian (six non-zeros per link) and LSMR, so the cost per
iteration is linear in the number of links. The 6-dimensional gauge (rigid motions)
is left free: the trust region damps it and the returned map's frame is arbitrary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from swarmloc.errors import ConfigError

from .ranges import link_sigma

__all__ = [
    "CHI2_SLACK", "LOSSES", "OUTLIER_Z", "SIGMA_SLACK", "RefineInfo", "fit_is_plausible", "refine_positions", "refine_robust",
    "residual_scale", "scaled_residuals",
]

LOSSES = ("linear", "huber")


@dataclass(frozen=True)
class RefineInfo:
    """Outcome of :func:`refine_positions`.

    Attributes
    ----------
    cost_initial, cost : float
        ½ Σ ρ(r²) at the start and the end (residuals in units of σ).
    nfev : int
        Residual evaluations.
    status : int
        scipy's ``least_squares`` status (> 0 converged).
    plausible : bool
        :func:`fit_is_plausible` of the final cost (False flags a local minimum).
    """

    cost_initial: float
    cost: float
    nfev: int
    status: int
    plausible: bool = True


SIGMA_SLACK = 1.25
"""How much wider than σ the bulk of a fit's residuals may be (:func:`residual_scale`)
before its χ² test fails. A σ set optimistic scales every residual alike, so the
residuals' median moves; a fold adds large residuals on a minority of links, and the
median does not."""
CHI2_SLACK = 1.25
"""A large fit's χ² may exceed its degrees of freedom by this factor. The six-sigma
slack of the χ² distribution is 8.5 % of ν at ν = 10⁴: tighter than a radio's σ is ever
known, and heavier tails than Gaussian (the OTFS link's p99 is 2.8 σ, not 2.6) fill it.
Measured: an otfs-abstract swarm-1000 round fitted on σ = 0.5 m has χ² 11 817 on
ν = 10 538 (1.12 ν) with a median residual of 0.6 σ: without this slack every start of
the round failed the test, the cold path tried each whole-swarm start in turn (30–50 s)
and marked all 1000 UAVs ambiguous. Folds sit orders of magnitude above; local ones are
the per-UAV misfit and mirror tests' (:mod:`localization.verify`)."""


def residual_scale(z: ArrayLike, cap: float = SIGMA_SLACK) -> float:
    """The residuals' robust scale in units of σ, ``1.4826 · median |z|``, clipped to
    [1, ``cap``]: how much wider than σ the bulk of the residuals is (``cap=np.inf``:
    the scale the misfit and mirror tests judge residuals on)."""
    a = np.abs(np.asarray(z, dtype=np.float64))
    a = a[np.isfinite(a)]
    if not a.size:
        return 1.0
    return float(np.clip(1.4826 * np.median(a), 1.0, cap))


def fit_is_plausible(cost: float, n_links: int, n_nodes: int, scale: float = 1.0) -> bool:
    """Chi-square test of a converged fit: is it the global minimum, not a fold?

    At the maximum-likelihood map 2·cost ~ χ²(ν), ν = E - (3n - 6) (residuals in units
    of σ). A fit is accepted when 2·cost / scale² <= max(ν + 6·sqrt(2ν) + 10,
    ``CHI2_SLACK`` · ν): six standard deviations of slack, and on a large fit a χ² a
    quarter above ν; local minima (folded maps) sit orders of magnitude above.
    ``scale`` (:func:`residual_scale` of the fit's residuals, at most ``SIGMA_SLACK``)
    forgives a σ set a little optimistic; a σ wrong by more still fails the test.
    """
    dof = max(n_links - (3 * n_nodes - 6), 1)
    return bool(2.0 * cost / scale**2 <= max(dof + 6.0 * np.sqrt(2.0 * dof) + 10.0, CHI2_SLACK * dof))


def scaled_residuals(
    x: NDArray[np.float64],
    i: NDArray[np.intp],
    j: NDArray[np.intp],
    d: NDArray[np.float64],
    sigma: float | ArrayLike = 1.0,
) -> NDArray[np.float64]:
    """(||p_i - p_j|| - d_ij) / σ_ij for positions of shape (n, 3); shape (E,)."""
    diff = x[i] - x[j]
    return (np.sqrt((diff**2).sum(axis=1)) - d) / link_sigma(sigma, i, j)


def refine_positions(
    x0: NDArray[np.float64],
    i: NDArray[np.intp],
    j: NDArray[np.intp],
    d: NDArray[np.float64],
    *,
    sigma: float | ArrayLike = 1.0,
    loss: str = "linear",
    huber_scale: float = 1.345,
    max_nfev: int | None = None,
    ftol: float = 1e-8,
) -> tuple[NDArray[np.float64], RefineInfo]:
    """Refine positions on measured links by sparse Levenberg–Marquardt.

    Parameters
    ----------
    x0 : ndarray, shape (n, 3)
        Initial map (finite).
    i, j : ndarray of int, shape (E,)
        Link endpoints.
    d : ndarray, shape (E,)
        Measured ranges, metres.
    sigma : float or ndarray
        Range noise std in metres: scalar, per link (E,), or (n, n); weights 1/σ².
    loss : {"linear", "huber"}
    huber_scale : float
        Huber threshold in units of σ (1.345 = 95 % Gaussian efficiency).
    max_nfev : int, optional
        Evaluation budget, default 50 + 5·sqrt(n).
    ftol : float
        Relative cost-change tolerance.

    Returns
    -------
    positions : ndarray, shape (n, 3)
    info : RefineInfo
    """
    if loss not in LOSSES:
        raise ConfigError(f"loss must be one of {LOSSES}; got {loss!r}")
    if not huber_scale > 0:
        raise ConfigError(f"huber_scale must be > 0 (units of σ); got {huber_scale!r}")
    n = x0.shape[0]
    inv = 1.0 / link_sigma(sigma, i, j)
    m = i.size
    cols = np.concatenate(
        [3 * i[:, None] + np.arange(3), 3 * j[:, None] + np.arange(3)], axis=1
    ).ravel()
    indptr = np.arange(0, 6 * m + 1, 6)

    def unit(x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        p = x.reshape(n, 3)
        diff = p[i] - p[j]
        dist = np.sqrt((diff**2).sum(axis=1))
        return diff / np.maximum(dist, 1e-12)[:, None], dist

    def fun(x: NDArray[np.float64]) -> NDArray[np.float64]:
        _, dist = unit(x)
        return (dist - d) * inv

    def jac(x: NDArray[np.float64]) -> scipy.sparse.csr_matrix:
        u, _ = unit(x)
        g = u * inv[:, None]
        # Row e holds u/σ at p_i and -u/σ at p_j: a fixed CSR structure, new data.
        data = np.concatenate([g, -g], axis=1).ravel()
        return scipy.sparse.csr_matrix((data, cols, indptr), shape=(m, 3 * n))

    budget = max_nfev if max_nfev is not None else int(50 + 5 * np.sqrt(n))
    if loss == "linear" and (n <= DIRECT_MAX_NODES or 2 * m <= DIRECT_MAX_DEGREE * n):
        # small or sparse: a direct solve of each step; its cost does not grow with
        # the conditioning, which folded starts and flat swarms make poor (LSMR took
        # hundreds of iterations per step on an L = 50 map at retention 0.15)
        x, cost, nfev, status = lm_direct(np.asarray(x0, dtype=np.float64), i, j, d, inv, max_iter=budget, ftol=ftol)
        r0 = fun(np.asarray(x0, dtype=np.float64).ravel())
        info = RefineInfo(
            cost_initial=float(0.5 * (r0**2).sum()),
            cost=cost,
            nfev=nfev,
            status=status,
            plausible=fit_is_plausible(cost, m, n, residual_scale(fun(x.ravel()))),
        )
        return x, info
    res = least_squares(
        fun,
        np.asarray(x0, dtype=np.float64).ravel(),
        jac=jac,
        method="trf",
        tr_solver="lsmr",
        loss=loss,
        f_scale=huber_scale,
        x_scale=1.0,
        ftol=ftol,
        xtol=1e-12,
        gtol=1e-12,
        max_nfev=budget,
    )
    r0 = fun(np.asarray(x0, dtype=np.float64).ravel())
    info = RefineInfo(
        cost_initial=float(0.5 * (r0**2).sum()) if loss == "linear" else float("nan"),
        cost=float(res.cost),
        nfev=int(res.nfev),
        status=int(res.status),
        plausible=fit_is_plausible(float(res.cost), m, n, residual_scale(res.fun)),
    )
    return res.x.reshape(n, 3), info


DIRECT_MAX_NODES = 150
DIRECT_MAX_DEGREE = 16
"""The Gaussian fit uses :func:`lm_direct` up to this many nodes, or up to this mean
number of links per node (dense graphs factor slowly; LSMR is cheap on them)."""
DENSE_LM_VARS = 450
"""Below this many unknowns the damped normal equations are solved dense (Cholesky):
building a sparse matrix and its LU costs more than the solve."""


class _CscPattern:
    """The CSC structure ``scipy.sparse.csc_matrix((vals, (rows, cols)))`` builds for one
    fixed set of (row, col) entries, and where it sums each entry: ``matrix(vals)`` gives
    that matrix's values to the bit (the same order of summation) without sorting and
    merging the entries again at every step of a fit whose pattern does not change."""

    def __init__(self, rows: NDArray[np.intp], cols: NDArray[np.intp], size: int) -> None:
        # coo → csc scatters the entries by column, stably; sort_indices then orders each
        # column's row indices (its permutation depends on the indices only); duplicates
        # are then summed in that order. Probing with the entries' own positions as values
        # gives the order.
        counts = np.bincount(cols, minlength=size)
        indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        order = np.argsort(cols, kind="stable")
        probe = scipy.sparse.csc_matrix(
            (order.astype(np.float64), rows[order].astype(np.int32), indptr), shape=(size, size)
        )
        probe.has_sorted_indices = False
        probe.sort_indices()
        self.perm = probe.data.astype(np.intp)
        col_of = np.repeat(np.arange(size), counts)
        first = np.ones(rows.size, dtype=bool)
        first[1:] = (probe.indices[1:] != probe.indices[:-1]) | (col_of[1:] != col_of[:-1])
        self.group = np.cumsum(first) - 1
        self.indices = probe.indices[first]
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(col_of[first], minlength=size))]).astype(np.int32)
        self.diag = np.flatnonzero(self.indices == np.repeat(np.arange(size), np.diff(self.indptr)))
        self.size = size

    def matrix(self, vals: NDArray[np.float64]) -> scipy.sparse.csc_matrix:
        data = np.bincount(self.group, weights=vals[self.perm], minlength=self.indices.size)
        return scipy.sparse.csc_matrix((data, self.indices, self.indptr), shape=(self.size, self.size))

    def plus_diagonal(self, h: scipy.sparse.csc_matrix, add: NDArray[np.float64]) -> scipy.sparse.csc_matrix | None:
        """``h + diags(add)`` as scipy computes it, or None where that would drop an
        entry of ``h`` that is exactly 0 (the caller then lets scipy do it)."""
        if self.diag.size != self.size or not h.data.all():
            return None
        data = h.data.copy()
        data[self.diag] += add
        return scipy.sparse.csc_matrix((data, self.indices, self.indptr), shape=(self.size, self.size))


def lm_direct(
    x0: NDArray[np.float64],
    i: NDArray[np.intp],
    j: NDArray[np.intp],
    d: NDArray[np.float64],
    inv: NDArray[np.float64],
    *,
    max_iter: int = 50,
    ftol: float = 1e-8,
    free: NDArray[np.bool_] | None = None,
    give_up_above: float | None = None,
) -> tuple[NDArray[np.float64], float, int, int]:
    """Levenberg–Marquardt with a sparse direct solve of the damped normal equations.

    (JᵀJ + λ·diag(JᵀJ)) δ = −Jᵀr, JᵀJ assembled from its 3 × 3 link blocks and factored
    by SuperLU. Unlike an iterative (LSMR) step, its cost does not grow with the
    conditioning — which is what a swarm much wider than it is thick has. The damping
    also keeps the 6 gauge directions (JᵀJ's null space) finite.
    With ``free`` (bool, (n,)) only those nodes move; the others are held fixed.
    With ``give_up_above`` (a cost ½Σr²) the fit stops as soon as its cost is above it
    by more than the remaining iterations could remove at the last step's decrease
    (decreases shrink as a fit converges): for a caller that only asks whether the cost
    ends below that value.
    Returns positions, final cost ½Σr², evaluations, and a scipy-like status
    (1 = converged on ``ftol``, 0 = iteration budget, 2 = no step decreased the cost,
    3 = given up above ``give_up_above``).
    """
    n = x0.shape[0]
    x = np.asarray(x0, dtype=np.float64).copy()
    mov = np.ones(n, dtype=bool) if free is None else np.asarray(free, dtype=bool)
    var = np.full(n, -1)
    var[mov] = np.arange(int(mov.sum()))
    nv = int(mov.sum())
    fi, fj = mov[i], mov[j]
    a3 = 3 * var[i][:, None] + np.arange(3)
    b3 = 3 * var[j][:, None] + np.arange(3)

    def blk(r: NDArray, c: NDArray, use: NDArray) -> tuple[NDArray, NDArray]:
        r, c = r[use], c[use]
        return np.broadcast_to(r[:, :, None], (r.shape[0], 3, 3)).ravel(), np.broadcast_to(
            c[:, None, :], (r.shape[0], 3, 3)
        ).ravel()

    both = fi & fj
    parts = (blk(a3, a3, fi), blk(b3, b3, fj), blk(a3, b3, both), blk(b3, a3, both))
    rows = np.concatenate([p[0] for p in parts])
    cols = np.concatenate([p[1] for p in parts])
    # the gradient's flat slots: the moving ends' coordinates, i-ends then j-ends (a
    # bincount sums each slot in this order, as np.add.at did, at a fraction of its cost)
    g_slot = np.concatenate([a3[fi].ravel(), b3[fj].ravel()])
    w = inv**2
    dense = 3 * nv <= DENSE_LM_VARS
    if dense:  # loop-invariant: each block entry's flat index in JᵀJ, and LAPACK's Cholesky
        flat = rows * (3 * nv) + cols
        potrf, potrs = scipy.linalg.get_lapack_funcs(("potrf", "potrs"), (w,))
    else:
        pattern = _CscPattern(rows, cols, 3 * nv)

    def evaluate(xx: NDArray) -> tuple[NDArray, NDArray, float]:
        diff = xx[i] - xx[j]
        dist = np.sqrt((diff**2).sum(axis=1))
        r = (dist - d) * inv
        return r, diff / np.maximum(dist, 1e-12)[:, None], float(0.5 * (r**2).sum())

    r, u, cost = evaluate(x)
    nfev, lam, status = 1, 1e-4, 0
    for it in range(max_iter):
        uu = (w[:, None, None] * u[:, :, None] * u[:, None, :]).reshape(-1, 9)
        vals = np.concatenate([uu[fi].ravel(), uu[fj].ravel(), -uu[both].ravel(), -uu[both].ravel()])
        if dense:
            h = np.bincount(flat, weights=vals, minlength=(3 * nv) ** 2).reshape(3 * nv, 3 * nv)
        else:
            h = pattern.matrix(vals)
        ge = (r * inv)[:, None] * u
        g = np.bincount(g_slot, weights=np.concatenate([ge[fi].ravel(), -ge[fj].ravel()]), minlength=3 * nv)
        diag = h.diagonal().copy()
        # the gauge (rigid motions) has no curvature: a floor of 1e-6 of the mean
        # curvature keeps the damped system well conditioned (rcond ~1e-20 with 1e-9)
        floor = 1e-6 * max(float(diag.mean()), 1e-300)
        while True:
            try:
                if dense:
                    # what cho_factor / cho_solve call, without their per-call checks
                    damped = h.copy()
                    damped.flat[:: 3 * nv + 1] += lam * diag + floor
                    c, info = potrf(damped, lower=False, overwrite_a=True, clean=False)
                    if info > 0:
                        raise np.linalg.LinAlgError("JᵀJ + damping is not positive definite")
                    step, _ = potrs(c, -g.ravel(), lower=False)
                else:
                    damped = pattern.plus_diagonal(h, lam * diag + floor)
                    if damped is None:
                        damped = h + scipy.sparse.diags(lam * diag + floor)
                    step = scipy.sparse.linalg.splu(
                        damped.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True}
                    ).solve(-g.ravel())
            except (RuntimeError, np.linalg.LinAlgError):  # singular: more damping
                lam *= 10.0
                continue
            trial = x.copy()
            trial[mov] += step.reshape(nv, 3)
            r_t, u_t, cost_t = evaluate(trial)
            nfev += 1
            if cost_t < cost:
                break
            lam *= 10.0
            if lam > 1e12:
                return x, cost, nfev, 2
        converged = cost - cost_t <= ftol * cost
        decrease = cost - cost_t
        x, r, u, cost = trial, r_t, u_t, cost_t
        lam = max(lam / 10.0, 1e-7)
        if converged:
            status = 1
            break
        if give_up_above is not None and cost - give_up_above > (max_iter - it - 1) * decrease:
            status = 3
            break
    return x, cost, nfev, status


OUTLIER_Z = 5.0
"""A link whose residual after the Huber fit exceeds this many σ is an outlier. With
Gaussian noise the largest of ~10⁵ residuals is ≈ 4.4σ; NLoS excess paths of
+20…200 m at σ ≈ 0.35 m are ≥ 50σ."""
MIN_INLIER_DEGREE = 4
TRIM_BATCH = 0.02
"""At most this fraction of the links is cut per pass."""


def refine_robust(
    x0: NDArray[np.float64],
    i: NDArray[np.intp],
    j: NDArray[np.intp],
    d: NDArray[np.float64],
    *,
    sigma: float | ArrayLike = 1.0,
    huber_scale: float = 1.345,
    outlier_z: float = OUTLIER_Z,
    ftol_huber: float = 1e-3,
    max_passes: int = 40,
) -> tuple[NDArray[np.float64], RefineInfo, NDArray[np.bool_]]:
    """Huber fit, then outlier links trimmed, then the Gaussian ML fit on the rest.

    The Huber loss alone still lets every NLoS link pull linearly and costs ~5 %
    efficiency on clean links. So: (1) a Huber fit to a loose tolerance; (2) while
    the largest |residual| exceeds ``outlier_z``·σ, the links above half of it (at
    most 2 % of the links per pass, never leaving a node with fewer than 4) are
    dropped and the remaining links refitted by Gaussian least squares. Cutting
    only the clearly worst links per pass matters on small swarms, where one NLoS
    link distorts the whole map and raises innocent residuals too (masking). On
    clean data nothing is dropped and the result is the ordinary maximum-likelihood
    fit.

    Measured (8 rounds each, OTFS ranging, median gauge-free RMSE): ``default.toml``
    (L = 50; clean 0.204 m) with 5 % NLoS links (+20…200 m) 0.203 m and 15 %
    0.222 m, against 0.218 m / 0.423 m for the Huber fit alone and 15.6 m / 26.8 m
    for the linear fit; ``tiny.toml`` (L = 12) with 5 % NLoS: every round within
    0.03 m of its clean value (the Huber fit alone: up to 16 m).

    Returns
    -------
    positions : ndarray, shape (n, 3)
    info : RefineInfo
        Of the final fit; ``plausible`` is judged on the inliers.
    inliers : ndarray of bool, shape (E,)
    """
    n = x0.shape[0]
    s = link_sigma(sigma, i, j)
    x, info = refine_positions(x0, i, j, d, sigma=s, loss="huber", huber_scale=huber_scale, ftol=ftol_huber)
    keep = np.ones(i.size, dtype=bool)
    degree = np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
    batch = max(1, int(np.ceil(TRIM_BATCH * i.size)))
    fitted = False
    for _ in range(max_passes):
        z = np.abs(scaled_residuals(x, i, j, d, s))
        z[~keep] = 0.0
        worst = float(z.max())
        dropped = 0
        if worst > outlier_z:
            # One bad link inflates its neighbours' residuals (masking): cut only the
            # clearly worst ones, then refit and look again.
            cut = max(outlier_z, 0.5 * worst)
            for e in np.argsort(-z)[:batch]:
                if z[e] <= cut:
                    break
                if degree[i[e]] > MIN_INLIER_DEGREE and degree[j[e]] > MIN_INLIER_DEGREE:
                    keep[e] = False
                    degree[i[e]] -= 1
                    degree[j[e]] -= 1
                    dropped += 1
        if dropped or not fitted:  # the Gaussian ML fit on the links kept
            x, info = refine_positions(x, i[keep], j[keep], d[keep], sigma=s[keep], loss="linear")
            fitted = True
        if not dropped:
            break
    return x, info, keep
