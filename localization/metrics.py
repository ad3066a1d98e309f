"""Accuracy of a relative map against the truth (DESIGN.md §6.7).

A relative map is defined only up to a rigid motion (and, from ranges, a reflection),
so errors are measured after aligning it onto the truth: on every node (the
*gauge-free* RMSE, which the CRLB bounds) or on a few known anchors (the paper's
figure, four UAVs). NaN rows (nodes the localizer could not place) are ignored.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmloc.errors import GeometryError

from .procrustes import rigid_fit

__all__ = ["align", "anchor_rmse", "gauge_free_rmse", "localized_errors", "nees", "rmse", "silent_errors"]


def _pair(estimate: ArrayLike, truth: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    est = np.asarray(estimate, dtype=np.float64)
    tru = np.asarray(truth, dtype=np.float64)
    if est.shape != tru.shape or est.ndim != 2 or est.shape[1] != 3:
        raise GeometryError(
            f"estimate and truth must both have shape (L, 3); got {est.shape} and {tru.shape}"
        )
    return est, tru


def _valid(est: NDArray[np.float64], tru: NDArray[np.float64]) -> NDArray[np.bool_]:
    return ~(np.isnan(est).any(axis=1) | np.isnan(tru).any(axis=1))


def align(
    estimate: ArrayLike, truth: ArrayLike, *, anchors: ArrayLike | None = None
) -> NDArray[np.float64]:
    """Map ``estimate`` onto ``truth`` by the best rigid transform, reflection allowed.

    Parameters
    ----------
    estimate, truth : array_like, shape (L, 3)
        NaN rows are left NaN and not used for the fit.
    anchors : array_like of int, optional
        Indices the transform is fitted on (the paper's known UAVs); default every
        placed node.

    Returns
    -------
    ndarray, shape (L, 3)
        The whole estimate transformed.

    Raises
    ------
    GeometryError
        Fewer than 4 usable (non-NaN) fit points, or coplanar ones.
    """
    est, tru = _pair(estimate, truth)
    use = _valid(est, tru)
    if anchors is not None:
        sel = np.zeros(len(est), dtype=bool)
        sel[np.asarray(anchors, dtype=np.intp)] = True
        use &= sel
    tf = rigid_fit(est[use], tru[use])
    return tf.apply(est)


def rmse(a: ArrayLike, b: ArrayLike) -> float:
    """Root-mean-square 3-D distance between rows, ignoring rows with a NaN in either.

    ``sqrt(mean_i ||a_i - b_i||²)``; NaN when no row is usable.
    """
    x, y = _pair(a, b)
    use = _valid(x, y)
    if not use.any():
        return float("nan")
    return float(np.sqrt(((x[use] - y[use]) ** 2).sum(axis=1).mean()))


def gauge_free_rmse(
    estimate: ArrayLike,
    truth: ArrayLike,
    *,
    components: Sequence[ArrayLike] | None = None,
) -> float:
    """RMSE after the best rigid fit on all placed nodes (what the CRLB bounds).

    Parameters
    ----------
    estimate, truth : array_like, shape (L, 3)
    components : sequence of int arrays, optional
        Node sets each in its own frame (``LocalizationResult.components``); each is
        aligned separately and the RMSE pools all of them.
    """
    est, tru = _pair(estimate, truth)
    if components is None:
        return rmse(align(est, tru), tru)
    out = np.full_like(est, np.nan)
    for comp in components:
        idx = np.asarray(comp, dtype=np.intp)
        out[idx] = align(est[idx], tru[idx])
    return rmse(out, tru)


def anchor_rmse(estimate: ArrayLike, truth: ArrayLike, anchors: ArrayLike) -> float:
    """The paper's figure: align on the known ``anchors`` (e.g. 4 UAVs), RMSE on all nodes."""
    est, tru = _pair(estimate, truth)
    return rmse(align(est, tru, anchors=anchors), tru)


def localized_errors(
    positions: ArrayLike, truth: ArrayLike, localized: ArrayLike
) -> NDArray[np.float64]:
    """Per-node 3-D error after the best rigid fit on the localized nodes (NaN elsewhere).

    What ``LocalizationResult.position_std_m`` predicts; needs >= 4 localized nodes.
    """
    est, tru = _pair(positions, truth)
    loc = np.asarray(localized, dtype=bool)
    if loc.sum() < 4:
        return np.full(len(est), np.nan)
    fitted = align(np.where(loc[:, None], est, np.nan), tru)
    return np.where(loc, np.linalg.norm(fitted - tru, axis=1), np.nan)


def silent_errors(errors: ArrayLike, std: ArrayLike, *, floor_m: float = 3.0, k: float = 5.0) -> int:
    """Localized nodes whose error exceeds max(floor_m, k × predicted std): claims that lie."""
    e = np.asarray(errors, dtype=np.float64)
    s = np.asarray(std, dtype=np.float64)
    ok = np.isfinite(e)
    limit = np.where(np.isfinite(s[ok]), k * np.where(np.isfinite(s[ok]), s[ok], 0.0), np.inf)
    return int((e[ok] > np.maximum(floor_m, limit)).sum())


def nees(errors: ArrayLike, covariances: ArrayLike) -> NDArray[np.float64]:
    """Normalized estimation error squared eᵀ P⁻¹ e per row (3 on average if P is honest).

    Parameters
    ----------
    errors : array_like, shape (n, 3)
        Estimate − truth, in the frame of the covariance (no fit: the anchored case).
    covariances : array_like, shape (n, 3, 3)
        Each estimate's predicted covariance.
    """
    e = np.asarray(errors, dtype=np.float64)
    p = np.asarray(covariances, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] != 3 or p.shape != (e.shape[0], 3, 3):
        raise GeometryError(f"nees needs errors (n, 3) and covariances (n, 3, 3); got {e.shape} and {p.shape}")
    if not e.shape[0]:
        return np.zeros(0)
    return np.einsum("ia,ia->i", e, np.linalg.solve(p, e[:, :, None])[:, :, 0])
