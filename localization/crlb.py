"""Cramér–Rao bound of relative (gauge-free) localization from ranges (DESIGN.md §5).

For range-only measurements d_ij = ||p_i - p_j|| + n_ij, n_ij ~ N(0, σ_ij²), the
Fisher information is J = Σ_(i,j)∈E σ_ij⁻² g_ij g_ijᵀ with g_ij = u_ij in block i and
-u_ij in block j (u_ij the unit vector from j to i). J has a 6-dimensional null space
(3 translations, 3 rotations) for a rigid 3-D graph; the bound on the RMSE of any
unbiased estimator measured in the minimum-norm gauge (which Procrustes alignment on
all nodes approximates) is sqrt(tr(J⁺) / L).
"""

from __future__ import annotations

import logging
from contextlib import nullcontext

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_limits

from swarmloc.errors import ConfigError, GeometryError

from .banded import BANDED_ABOVE, BANDED_MAX_DEGREE, node_covariance_banded
from .ranges import link_sigma

__all__ = [
    "anchored_covariance",
    "fisher_information",
    "gauge_basis",
    "gauge_free_inverse",
    "link_position_covariance",
    "localized_bound",
    "position_covariance",
    "regularized_inverse_covariance",
    "relative_rmse_bound",
]

log = logging.getLogger(__name__)

GAUGE_DIM = 6
DENSE_TWO_THREADS = 500
"""Nodes from which the dense covariance factorizes with two BLAS threads."""
# Relative Cholesky pivot below which a direction counts as unobservable (flexible).
FLEX_TOL = 1e-10
FLOOR_BIAS_MAX = 1e-4
""":func:`regularized_inverse_covariance` declines where its first-order floor term is
larger than this fraction of a node's variance (a weak or flexible mode)."""


def _mask_and_weights(
    positions: ArrayLike, measured: ArrayLike, sigma: float | ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.isfinite(p).all():
        raise GeometryError(f"positions must be a finite (L, 3) array; got shape {p.shape}")
    n = p.shape[0]
    m = np.asarray(measured)
    if m.shape != (n, n):
        raise GeometryError(f"measured must have shape ({n}, {n}) like positions; got {m.shape}")
    mask = m.astype(bool) if m.dtype == bool else np.isfinite(m.astype(np.float64))
    mask = np.triu(mask | mask.T, k=1)
    i, j = np.nonzero(mask)
    s = np.asarray(sigma, dtype=np.float64)
    if s.ndim == 2 and s.shape != (n, n):
        raise ConfigError(f"sigma must be a float or an ({n}, {n}) array; got shape {s.shape}")
    return p, i, j, 1.0 / link_sigma(s, i, j, name="sigma") ** 2


def fisher_information(
    positions: ArrayLike, measured: ArrayLike, sigma: float | ArrayLike
) -> NDArray[np.float64]:
    """Dense Fisher information of all coordinates.

    Parameters
    ----------
    positions : array_like, shape (L, 3)
        True positions.
    measured : array_like, shape (L, L)
        Boolean mask of measured links, or a range matrix with ``np.inf`` = missing.
    sigma : float or array_like, shape (L, L)
        Range noise standard deviation in metres (scalar or per link).

    Returns
    -------
    ndarray, shape (3L, 3L)
        Coordinates ordered ``(x_0, y_0, z_0, x_1, ...)``.
    """
    return _fisher_links(*_mask_and_weights(positions, measured, sigma))


def _fisher_links(
    p: NDArray[np.float64], i: NDArray[np.intp], j: NDArray[np.intp], w: NDArray[np.float64]
) -> NDArray[np.float64]:
    """:func:`fisher_information` from the links ``i``–``j`` (each once) of weight 1/σ² ``w``."""
    n = p.shape[0]
    size = 3 * n
    diff = p[i] - p[j]
    u = diff / np.sqrt(np.einsum("ij,ij->i", diff, diff))[:, None]
    flat = ((w[:, None] * u)[:, :, None] * u[:, None, :]).reshape(-1, 9)
    # g gᵀ puts -uuᵀ on the (i,j) and (j,i) blocks (each pair once) and +uuᵀ on the
    # diagonal blocks, which sum over a node's links (one bincount: np.add.at is ~10 ×
    # slower); every block written at its entries' flat indices (0.31 → 0.26 ms at L = 50
    # against (L, 3, L, 3) fancy indexing, measured)
    out = np.zeros(size * size)
    out[block_slots(n, i, j)] = -flat
    out[block_slots(n, j, i)] = -flat
    ends = (np.concatenate([i, j])[:, None] * 9 + np.arange(9)).ravel()
    nodes = np.arange(n)
    out[block_slots(n, nodes, nodes)] = np.bincount(ends, np.concatenate([flat, flat]).ravel(), 9 * n).reshape(n, 9)
    return out.reshape(size, size)


def block_slots(n: int, a: ArrayLike, b: ArrayLike) -> NDArray[np.intp]:
    """Where the 3 × 3 blocks (a, b) of a flat (3n × 3n) matrix lie (node p's coordinate c
    is 3p + c): one row of 9 flat indices per pair, block entry (r, c) at 3r + c."""
    size = 3 * n
    k9 = (np.arange(3)[:, None] * size + np.arange(3)).ravel()
    return ((3 * size) * np.asarray(a) + 3 * np.asarray(b))[:, None] + k9


def gauge_basis(positions: ArrayLike) -> NDArray[np.float64]:
    """Orthonormal basis N, shape (3L, 6), of the gauge: 3 translations and 3 rotations.

    These motions change no range, so they span the null space of J for a rigid graph.
    """
    p = np.asarray(positions, dtype=np.float64)
    n = p.shape[0]
    c = p - p.mean(axis=0)
    gauge = np.zeros((n, 3, GAUGE_DIM))
    gauge[:, [0, 1, 2], [0, 1, 2]] = 1.0
    # the rotations e_a × c, written out (np.cross costs ~50 µs a call in its axis handling)
    x, y, z = c[:, 0], c[:, 1], c[:, 2]
    gauge[:, 1, 3], gauge[:, 2, 3] = -z, y  # e_x × c = (0, −z, y)
    gauge[:, 0, 4], gauge[:, 2, 4] = z, -x  # e_y × c = (z, 0, −x)
    gauge[:, 0, 5], gauge[:, 1, 5] = -y, x  # e_z × c = (−y, x, 0)
    basis, _ = np.linalg.qr(gauge.reshape(3 * n, GAUGE_DIM))
    return basis


def localized_bound(
    truth: ArrayLike, measured: ArrayLike, positions: ArrayLike, localized: ArrayLike, sigma: float | ArrayLike
) -> float:
    """The CRLB a map's localized UAVs are scored against: RMS over them of the
    :func:`position_covariance` at the truth, on the links among the UAVs the map placed
    (finite ``positions``), in the gauge of the localized UAVs. NaN below 4 localized.

    ``measured`` and ``sigma`` (a float or (L, L)) are those of the whole round.
    """
    loc = np.asarray(localized, dtype=bool)
    if loc.sum() < 4:
        return float("nan")
    placed = np.flatnonzero(np.isfinite(np.asarray(positions, dtype=np.float64)[:, 0]))
    sel = np.ix_(placed, placed)
    s = np.asarray(sigma, dtype=np.float64)
    cov = position_covariance(
        np.asarray(truth, dtype=np.float64)[placed], np.asarray(measured)[sel], s[sel] if s.ndim == 2 else s,
        gauge=loc[placed],
    )
    return float(np.sqrt(np.mean(np.trace(cov[loc[placed]], axis1=1, axis2=2))))


def relative_rmse_bound(
    positions: ArrayLike, measured: ArrayLike, sigma: float | ArrayLike
) -> float:
    """Gauge-free RMSE bound ``sqrt(tr(J⁺) / L)`` in metres.

    Parameters are those of :func:`fisher_information`.

    Returns
    -------
    float
        ``np.inf`` when J has more than the 6 gauge null directions (a flexible or
        disconnected graph: some motion is unobservable, no finite bound exists).
    """
    jm = fisher_information(positions, measured, sigma)
    p = np.asarray(positions, dtype=np.float64)
    n = p.shape[0]
    basis = gauge_basis(p)
    # range(J) ⊥ N, so (J + N Nᵀ)⁻¹ = J⁺ + N Nᵀ and tr(J⁺) = tr((J + N Nᵀ)⁻¹) - 6: one
    # Cholesky and one triangular inverse instead of a full eigendecomposition.
    scale = float(np.trace(jm)) / jm.shape[0] or 1.0
    a = jm / scale + basis @ basis.T
    try:
        u = scipy.linalg.cholesky(a, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        return _flexible(n)
    piv = np.diag(u) ** 2
    if piv.min() <= FLEX_TOL * piv.max():
        return _flexible(n)
    uinv, info = scipy.linalg.lapack.dtrtri(u, lower=0)
    if info != 0:
        return _flexible(n)
    tr = (float((uinv**2).sum()) - GAUGE_DIM) / scale
    return float(np.sqrt(max(tr, 0.0) / n))


def _flexible(n: int) -> float:
    log.info("Fisher information of %d nodes has more than %d null directions: bound is inf", n, GAUGE_DIM)
    return float("inf")


def position_covariance(
    positions: ArrayLike,
    measured: ArrayLike,
    sigma: float | ArrayLike,
    *,
    gauge: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Each node's 3 × 3 position covariance predicted by the Fisher information.

    The error measured after the best rigid fit on the ``gauge`` nodes (linearized:
    e ↦ Q e with Q = I − N (N_gᵀ N_g)⁻¹ N_gᵀ S_g, which removes the rigid motion that
    best explains the error on those nodes) has covariance Q J⁺ Qᵀ. With ``gauge`` =
    all nodes this is J⁺ itself, whose blocks' traces sum to the CRLB's tr(J⁺).

    Parameters
    ----------
    positions : array_like, shape (L, 3)
        Where to evaluate J (the estimate, or the truth for a bound).
    measured, sigma
        As for :func:`fisher_information`.
    gauge : array_like of bool, shape (L,), optional
        Nodes the rigid fit uses (default: all).

    Returns
    -------
    ndarray, shape (L, 3, 3)
        ``inf`` everywhere when J has more than the 6 gauge null directions.
    """
    p, i, j, w = _mask_and_weights(positions, measured, sigma)
    g = np.ones(p.shape[0], dtype=bool) if gauge is None else np.asarray(gauge, dtype=bool)
    return link_position_covariance(p, i, j, w, g)


def link_position_covariance(
    p: NDArray[np.float64], i: NDArray[np.intp], j: NDArray[np.intp], w: NDArray[np.float64],
    gauge: NDArray[np.bool_],
) -> NDArray[np.float64]:
    """:func:`position_covariance` from an edge list: the links ``i``–``j`` (each once,
    node indices of ``p``), their weights 1/σ² ``w``, the rigid fit's ``gauge`` nodes —
    what the warm path holds, without the (L, L) masks the public form takes.

    Parameters
    ----------
    p : ndarray, shape (L, 3)
        Finite positions where J is evaluated.
    i, j : ndarray of int, shape (E,)
    w : ndarray, shape (E,)
        1/σ² per link (finite, > 0).
    gauge : ndarray of bool, shape (L,)

    Returns
    -------
    ndarray, shape (L, 3, 3)
        ``inf`` everywhere when J has more than the 6 gauge null directions.
    """
    n = p.shape[0]
    if p.ndim != 2 or p.shape[1] != 3 or not np.isfinite(p).all():
        raise GeometryError(f"positions must be a finite (L, 3) array; got shape {p.shape}")
    if gauge.shape != (n,):
        raise GeometryError(f"gauge must be a bool array of shape ({n},); got {gauge.shape}")
    g = gauge
    basis = gauge_basis(p)
    if n > BANDED_ABOVE and 2 * i.size <= BANDED_MAX_DEGREE * n:  # a dense graph has no narrow band
        out = node_covariance_banded(p, i, j, w, g, basis)
        return np.full((n, 3, 3), np.inf) if out is None else out
    jm = _fisher_links(p, i, j, w)
    scale = float(np.trace(jm)) / jm.shape[0] or 1.0
    a = jm / scale + basis @ basis.T
    # A large dense factorization gains from a second BLAS thread (0.72 s instead of
    # 1.31 s at L = 1000, measured); the small ones everywhere else do not.
    threads = threadpool_limits(limits=2, user_api="blas") if n >= DENSE_TWO_THREADS else nullcontext()
    with threads:
        try:
            u = scipy.linalg.cholesky(a, lower=False, check_finite=False)
        except np.linalg.LinAlgError:
            return np.full((n, 3, 3), np.inf)
        piv = np.diag(u) ** 2
        if piv.min() <= FLEX_TOL * piv.max():
            return np.full((n, 3, 3), np.inf)
        uinv, info = scipy.linalg.lapack.dtrtri(u, lower=0)
    if info != 0:
        return np.full((n, 3, 3), np.inf)
    # (J/s + N Nᵀ)⁻¹ = s J⁺ + N Nᵀ, and (J/s + N Nᵀ)⁻¹ = U⁻¹ U⁻ᵀ
    rows = uinv.reshape(n, 3, 3 * n)
    nb = basis.reshape(n, 3, GAUGE_DIM)
    # each node's 3 × 3 blocks by batched matmul (BLAS; einsum's loop was ~0.3 ms at L = 50)
    blocks = (rows @ rows.transpose(0, 2, 1) - nb @ nb.transpose(0, 2, 1)) / scale
    if g.all():
        return blocks
    k = _gauge_projector(basis, g)
    km = ((k @ uinv) @ uinv.T - (k @ basis) @ basis.T) / scale  # K J⁺, (6, 3L)
    return _in_gauge(blocks, km, k, basis)


def _gauge_projector(basis: NDArray[np.float64], g: NDArray[np.bool_]) -> NDArray[np.float64]:
    """K = (N_gᵀ N_g)⁻¹ N_gᵀ S_g (6 × 3L): the rigid motion fitted to a displacement on the
    gauge nodes ``g`` (S_g keeps their rows)."""
    ng = np.where(np.repeat(g, 3)[:, None], basis, 0.0)
    return np.linalg.solve(ng.T @ ng, ng.T)


def _in_gauge(
    blocks: NDArray[np.float64], km: NDArray[np.float64], k: NDArray[np.float64], basis: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The diagonal blocks of Q M Qᵀ (Q = I − N K: the rigid fit on the gauge nodes taken
    out) from M's diagonal blocks and K M: M − N K M − (N K M)ᵀ + N (K M Kᵀ) Nᵀ."""
    n = blocks.shape[0]
    nb = basis.reshape(n, 3, GAUGE_DIM)
    kmk = km @ k.T
    kmb = km.reshape(GAUGE_DIM, n, 3).transpose(1, 0, 2)  # (L, 6, 3): K M restricted to node i
    cross = nb @ kmb
    return blocks - cross - np.transpose(cross, (0, 2, 1)) + (nb @ kmk) @ nb.transpose(0, 2, 1)


def gauge_free_inverse(
    inverse: NDArray[np.float64], floor: float, positions: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """X = (JᵀWJ + f I)⁻¹ − N Nᵀ/f, whole and symmetric, and the gauge basis N at
    ``positions`` — from the upper triangle of (JᵀWJ + f I)⁻¹ (as LAPACK's ``potri`` leaves
    it) at those positions, what a small Gauss–Newton fit factored anyway.

    The floor lifts the 6 gauge directions to 1/f; taken out with the gauge basis at the
    same point, X = Σ vvᵀ/(λ + f) over the other modes: J⁺ = X + f X² + f² X³ + …
    (:func:`regularized_inverse_covariance`), and gᵀXg = gᵀJ⁺g to first order for a link's
    row g, which has no part along the gauge (a leverage)."""
    basis = gauge_basis(positions)
    x = np.triu(inverse)
    x += np.triu(inverse, 1).T
    x -= (basis / floor) @ basis.T
    return x, basis


def regularized_inverse_covariance(
    x: NDArray[np.float64], floor: float, basis: NDArray[np.float64], gauge: NDArray[np.bool_]
) -> NDArray[np.float64] | None:
    """:func:`link_position_covariance` from :func:`gauge_free_inverse`'s X and N instead
    of factoring the Fisher matrix again: J⁺ to first order in the floor, X + f X², with
    the relative size of that term (f tr (X²)ᵢᵢ / tr Xᵢᵢ, each node) as the test — above
    ``FLOOR_BIAS_MAX`` a mode is weak or flexible next to the floor: then None, and the
    exact route must be taken. Measured on captured L = 50 warm rounds (X from the fit's
    last factor, a step of < 1e-3 σ before its end): blocks within 3e-6 (relative) of
    :func:`link_position_covariance` at the end, whole gauge or part of it."""
    n = basis.shape[0] // 3
    rows = x.reshape(n, 3, 3 * n)
    idx = np.arange(n)
    xii = x.reshape(n, 3, n, 3)[idx, :, idx, :]
    sq = rows @ rows.transpose(0, 2, 1)  # (X²)ᵢᵢ: X is symmetric
    trace = np.trace(xii, axis1=1, axis2=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        bias = floor * np.trace(sq, axis1=1, axis2=2) / trace
    if not (trace.min() > 0 and bias.max() <= FLOOR_BIAS_MAX):
        return None
    blocks = xii + floor * sq
    g = np.asarray(gauge, dtype=bool)
    if g.all():
        return blocks
    k = _gauge_projector(basis, g)
    kx = k @ x
    return _in_gauge(blocks, kx + floor * (kx @ x), k, basis)


def anchored_covariance(
    positions: ArrayLike,
    measured: ArrayLike,
    sigma: float | ArrayLike,
    *,
    fixed: ArrayLike,
    altitude_sigma: float | ArrayLike | None = None,
    has_altitude: ArrayLike | None = None,
    offset: bool = True,
) -> NDArray[np.float64]:
    """Each node's 3 × 3 covariance when some nodes' positions are known (anchors).

    The Fisher information of the free nodes' coordinates from the ranges (anchors'
    coordinates fixed, so their links still inform) and, with ``altitude_sigma``, from
    barometric altitudes h_i = −z_i + b + n_i (NED: z down), b an unknown offset common
    to all UAVs (``offset=True``, marginalized) or known (``offset=False``). With enough
    anchors there is no gauge: the covariance is the plain inverse J⁻¹ (no fit afterwards).

    Parameters
    ----------
    positions : array_like, shape (L, 3)
        NED metres, where J is evaluated (the truth for the bound, the estimate for the
        predicted error).
    measured, sigma
        As for :func:`fisher_information`.
    fixed : array_like of bool, shape (L,)
        Nodes with known positions; their rows of the result are zero.
    altitude_sigma : float or array_like (L,), optional
        Std of each node's baro altitude, metres; None = no altitudes.
    has_altitude : array_like of bool, shape (L,), optional
        Nodes whose altitude was measured (default: every free node).
    offset : bool
        The baro offset b is unknown (estimated jointly).

    Returns
    -------
    ndarray, shape (L, 3, 3)
        ``inf`` on the free nodes when J is singular (too few anchors or links).
    """
    p, i, j, w = _mask_and_weights(positions, measured, sigma)
    n = p.shape[0]
    fix = np.asarray(fixed, dtype=bool)
    if fix.shape != (n,):
        raise GeometryError(f"fixed must be a bool array of shape ({n},); got {fix.shape}")
    free = np.flatnonzero(~fix)
    col = np.full(n, -1)
    col[free] = np.arange(free.size)
    m = 3 * free.size
    alt = altitude_sigma is not None
    extra = int(alt and offset)
    info = np.zeros((m + extra, m + extra))
    diff = p[i] - p[j]
    u = diff / np.linalg.norm(diff, axis=1, keepdims=True)
    # g = ±u in the blocks of the free endpoints (an anchor's block is not a parameter)
    ci, cj = col[i], col[j]
    blocks = w[:, None, None] * u[:, :, None] * u[:, None, :]
    jj = np.zeros((free.size, 3, free.size, 3))
    for a, b_ in ((ci, cj), (cj, ci)):
        k = a >= 0
        np.add.at(jj, (a[k], slice(None), a[k], slice(None)), blocks[k])
        k &= b_ >= 0
        np.add.at(jj, (a[k], slice(None), b_[k], slice(None)), -blocks[k])
    info[:m, :m] = jj.reshape(m, m)
    if alt:
        s_alt = np.broadcast_to(np.asarray(altitude_sigma, dtype=np.float64), (n,))
        has = ~fix if has_altitude is None else np.asarray(has_altitude, dtype=bool)
        wa = np.where(has, 1.0 / s_alt**2, 0.0)
        # residual −z_i + b − h_i: ∂/∂z_i = −1 (free nodes), ∂/∂b = +1
        zc = 3 * col[free] + 2
        info[zc, zc] += wa[free]
        if offset:
            info[m, m] += wa.sum()
            info[zc, m] -= wa[free]
            info[m, zc] -= wa[free]
    out = np.zeros((n, 3, 3))
    try:
        c = scipy.linalg.cho_factor(info, check_finite=False)
        inv = scipy.linalg.cho_solve(c, np.eye(info.shape[0]), check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        out[free] = np.inf
        return out
    d = np.diag(info)
    if d.size and np.min(np.abs(np.diag(c[0])) ** 2) <= FLEX_TOL * max(float(d.max()), 1e-300):
        out[free] = np.inf
        return out
    blk = inv[:m, :m].reshape(free.size, 3, free.size, 3)
    out[free] = blk[np.arange(free.size), :, np.arange(free.size), :]
    return out
