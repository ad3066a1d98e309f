"""Rigid (orthogonal Procrustes / Umeyama) alignment of two point sets.

The paper's text speaks of a rotation, but its printed R = U Vᵀ has no determinant
fix, so it admits reflections — as it must: classical MDS returns a map only up to
an *orthogonal* transform, so the alignment must allow det(R) = -1 (DESIGN.md §6.5).
``reflection=False`` restricts to SO(3), which neither the paper as printed nor our
pipeline does (kept to measure what the restriction costs). With reflections
allowed a fit needs at least four points that are not coplanar; degenerate sets
raise :class:`GeometryError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from swarmloc.errors import GeometryError, describe

__all__ = ["RigidTransform", "planarity", "rigid_fit"]


@dataclass(frozen=True)
class RigidTransform:
    """``x ↦ scale · x @ rotation.T + translation`` on row vectors.

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        Orthogonal; determinant -1 when the fit reflected.
    translation : ndarray, shape (3,)
    scale : float
    """

    rotation: NDArray[np.float64]
    translation: NDArray[np.float64]
    scale: float = 1.0

    def __post_init__(self) -> None:
        if np.shape(self.rotation) != (3, 3) or np.shape(self.translation) != (3,):
            raise GeometryError(
                "RigidTransform needs rotation (3, 3) and translation (3,); "
                f"got {np.shape(self.rotation)} and {np.shape(self.translation)}"
            )
        r = np.asarray(self.rotation, dtype=np.float64)
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-6):
            raise GeometryError(f"RigidTransform.rotation must be an orthogonal 3×3 matrix; got {describe(r)}")
        if not self.scale > 0:
            raise GeometryError(f"RigidTransform.scale must be > 0; got {self.scale!r}")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", np.asarray(self.translation, dtype=np.float64))

    @property
    def reflection(self) -> bool:
        """True when the transform mirrors (det(rotation) < 0)."""
        return bool(np.linalg.det(self.rotation) < 0)

    def apply(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Transform points of shape (n, 3) (NaN rows stay NaN)."""
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation


def planarity(points: NDArray[np.float64]) -> float:
    """Thickness of a point set: third over first singular value of the centred points.

    0 for coplanar (or collinear) sets, about 0.3–1 for well spread 3-D sets.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.shape[0] < 4:
        return 0.0
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    return float(s[2] / s[0]) if s[0] > 0 else 0.0


def rigid_fit(
    source: NDArray[np.float64],
    target: NDArray[np.float64],
    *,
    reflection: bool = True,
    scale: bool = False,
    planarity_tol: float = 1e-6,
    weights: NDArray[np.float64] | None = None,
) -> RigidTransform:
    """Least-squares transform mapping ``source`` rows onto ``target`` rows (Umeyama 1991).

    Minimizes Σ w_i |s R x_i + t − y_i|² (w_i = 1 without ``weights``).

    Parameters
    ----------
    source, target : ndarray, shape (n, 3)
        Corresponding points, ``n >= 4``.
    reflection : bool
        Allow det(R) = -1 (the default, §6.5, as the paper's printed R = U Vᵀ);
        False restricts to SO(3).
    scale : bool
        Also fit a uniform scale (MDS-MAP(P)'s "best linear transformation").
    planarity_tol : float
        Sets thinner than this (:func:`planarity`) are degenerate.
    weights : ndarray, shape (n,), optional
        Weights w_i > 0 of the point pairs (e.g. inverse variances).

    Returns
    -------
    RigidTransform

    Raises
    ------
    GeometryError
        Fewer than 4 points, shape mismatch, or coplanar/collinear points (with
        reflections allowed such a set cannot tell a reflection from its mirror).
    """
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise GeometryError(
            f"rigid_fit needs source and target of equal shape (n, 3); got {src.shape} and {dst.shape}"
        )
    n = src.shape[0]
    if n < 4:
        raise GeometryError(f"rigid_fit needs n >= 4 corresponding points; got n={n}")
    thick = min(planarity(src), planarity(dst))
    if thick <= planarity_tol:
        raise GeometryError(
            f"rigid_fit points are coplanar or collinear: planarity {thick:.3g} <= "
            f"planarity_tol={planarity_tol:.3g} (n={n})"
        )
    if weights is None:
        mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
        a, b = src - mu_s, dst - mu_d
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (n,) or not np.all(np.isfinite(w)) or not np.all(w > 0):
            raise GeometryError(f"rigid_fit weights must be {n} finite values > 0; got {describe(w)}")
        wn = w / w.sum()
        mu_s, mu_d = wn @ src, wn @ dst
        sw = np.sqrt(wn)[:, None]
        a, b = sw * (src - mu_s), sw * (dst - mu_d)
    # Umeyama eq. (38)-(41): Σ = Bᵀ A / n, R = U S Vᵀ with S fixing det only in SO(3).
    u, sv, vt = np.linalg.svd(b.T @ a)
    fix = np.ones(3)
    if not reflection and np.linalg.det(u @ vt) < 0:
        fix[2] = -1.0
    rot = (u * fix) @ vt
    s = float((sv * fix).sum() / (a**2).sum()) if scale else 1.0
    return RigidTransform(rotation=rot, translation=mu_d - s * mu_s @ rot.T, scale=s)
