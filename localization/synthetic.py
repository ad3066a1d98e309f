"""Synthetic swarms and range matrices for tests, benchmarks and experiments.

The paper's setting (Fig. 4): L UAVs uniform in a 1000 m cube; each link kept with
probability ``retention`` (the same for both directions), iid Gaussian range noise.
The swarms people fly: UAVs uniform in a wide, thin box (an altitude band over
kilometres), each pair measured when it is within radio range
(:func:`radio_graph`) or among either UAV's k nearest (:func:`knn_graph`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from swarmloc.errors import ConfigError

__all__ = [
    "GEOMETRY_CASES",
    "box_swarm",
    "geometry_case",
    "knn_graph",
    "measured_ranges",
    "noisy_ranges",
    "radio_graph",
    "random_swarm",
    "true_ranges",
]


def random_swarm(L: int, *, side_m: float = 1000.0, rng: np.random.Generator) -> NDArray[np.float64]:
    """Uniform random positions in the cube ``[0, side_m]^3``.

    Parameters
    ----------
    L : int
        Number of UAVs, >= 1.
    side_m : float
        Cube side in metres, > 0.
    rng : numpy.random.Generator

    Returns
    -------
    ndarray, shape (L, 3)
    """
    if not isinstance(L, int | np.integer) or L < 1:
        raise ConfigError(f"random_swarm L must be an int >= 1; got {L!r}")
    if not np.isfinite(side_m) or side_m <= 0:
        raise ConfigError(f"random_swarm side_m must be a finite float > 0; got {side_m!r}")
    return rng.uniform(0.0, side_m, size=(int(L), 3))


def true_ranges(positions: NDArray[np.float64]) -> NDArray[np.float64]:
    """Exact Euclidean distance matrix, shape (L, L), of positions of shape (L, 3)."""
    p = np.asarray(positions, dtype=np.float64)
    return np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))


def noisy_ranges(
    positions: NDArray[np.float64],
    *,
    sigma_m: float,
    retention: float,
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    """Symmetric range matrix with random link removal and Gaussian noise.

    Each unordered pair is kept with probability ``retention`` (removed links are
    ``np.inf`` in both directions); a kept link gets ``d_ij + n_ij`` with
    ``n_ij ~ N(0, sigma_m²)``, the same value both ways, clipped at 0 m so the matrix
    is always a valid input to :func:`localization.localize`.

    Parameters
    ----------
    positions : ndarray, shape (L, 3)
    sigma_m : float
        Range noise standard deviation in metres, >= 0.
    retention : float
        Probability in [0, 1] that a link is measured.
    rng : numpy.random.Generator

    Returns
    -------
    ndarray, shape (L, L)
        Zero diagonal, ``np.inf`` for unmeasured links.
    """
    if not np.isfinite(sigma_m) or sigma_m < 0:
        raise ConfigError(f"noisy_ranges sigma_m must be a finite float >= 0; got {sigma_m!r}")
    if not 0.0 <= retention <= 1.0:
        raise ConfigError(f"noisy_ranges retention must be in [0, 1]; got {retention!r}")
    d = true_ranges(positions)
    n = d.shape[0]
    iu = np.triu_indices(n, k=1)
    vals = d[iu] + sigma_m * rng.standard_normal(iu[0].size)
    keep = rng.random(iu[0].size) < retention
    vals = np.where(keep, np.maximum(vals, 0.0), np.inf)
    out = np.zeros((n, n))
    out[iu] = vals
    out.T[iu] = vals
    return out


def box_swarm(
    L: int, *, size_m: tuple[float, float, float], rng: np.random.Generator
) -> NDArray[np.float64]:
    """Uniform random positions in the box ``[0, x] × [0, y] × [0, z]``, shape (L, 3).

    ``size_m = (2000, 2000, 300)`` is a swarm in a 300 m altitude band over 2 km.
    """
    if not isinstance(L, int | np.integer) or L < 1:
        raise ConfigError(f"box_swarm L must be an int >= 1; got {L!r}")
    size = np.asarray(size_m, dtype=np.float64)
    if size.shape != (3,) or not (np.isfinite(size).all() and (size > 0).all()):
        raise ConfigError(f"box_swarm size_m must be three finite lengths > 0 m; got {size_m!r}")
    return rng.uniform(0.0, 1.0, size=(int(L), 3)) * size


def radio_graph(positions: NDArray[np.float64], radius_m: float) -> NDArray[np.bool_]:
    """Pairs closer than ``radius_m`` (a disc radio model), symmetric, zero diagonal."""
    if not np.isfinite(radius_m) or radius_m <= 0:
        raise ConfigError(f"radio_graph radius_m must be finite metres > 0; got {radius_m!r}")
    mask = true_ranges(positions) < radius_m
    np.fill_diagonal(mask, False)
    return mask


def knn_graph(positions: NDArray[np.float64], k: int) -> NDArray[np.bool_]:
    """Pairs where either UAV is among the other's ``k`` nearest, symmetric."""
    n = len(positions)
    if not isinstance(k, int | np.integer) or not 1 <= k < n:
        raise ConfigError(f"knn_graph k must be an int in [1, L-1] = [1, {n - 1}]; got {k!r}")
    d = true_ranges(positions)
    np.fill_diagonal(d, np.inf)
    nearest = np.argpartition(d, k - 1, axis=1)[:, :k]
    mask = np.zeros((n, n), dtype=bool)
    mask[np.repeat(np.arange(n), k), nearest.ravel()] = True
    return mask | mask.T


def measured_ranges(
    positions: NDArray[np.float64], mask: NDArray[np.bool_], *, sigma_m: float, rng: np.random.Generator
) -> NDArray[np.float64]:
    """Symmetric range matrix of the links in ``mask`` with N(0, σ²) noise, ``inf`` elsewhere."""
    if not np.isfinite(sigma_m) or sigma_m < 0:
        raise ConfigError(f"measured_ranges sigma_m must be a finite float >= 0; got {sigma_m!r}")
    d = true_ranges(positions)
    n = d.shape[0]
    iu = np.triu_indices(n, k=1)
    vals = np.maximum(d[iu] + sigma_m * rng.standard_normal(iu[0].size), 0.0)
    vals = np.where(np.asarray(mask)[iu], vals, np.inf)
    out = np.zeros((n, n))
    out[iu] = vals
    out.T[iu] = vals
    return out


GEOMETRY_CASES: dict[str, dict[str, object]] = {
    # name: the box (metres), and either a radio range (metres) or k nearest
    "flat-radio-200": {"L": 200, "size": (2000.0, 2000.0, 300.0), "radio": 450.0},
    "flat-knn-200": {"L": 200, "size": (1500.0, 1500.0, 300.0), "knn": 10},
    "corridor-radio-200": {"L": 200, "size": (4000.0, 600.0, 300.0), "radio": 450.0},
    "cube-radio-300": {"L": 300, "size": (1000.0, 1000.0, 1000.0), "radio": 350.0},
    "flat-radio-500": {"L": 500, "size": (3000.0, 3000.0, 300.0), "radio": 450.0},
    "flat-radio-1000": {"L": 1000, "size": (3000.0, 3000.0, 300.0), "radio": 300.0},
    "flat-knn-1000": {"L": 1000, "size": (3000.0, 3000.0, 300.0), "knn": 12},
}
"""Named swarms of realistic geometry: an altitude band over kilometres, links limited
by radio range or to each UAV's k nearest (10–30 links per UAV)."""


def geometry_case(
    name: str, *, sigma_m: float, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Truth (L, 3) and a noisy range matrix of a :data:`GEOMETRY_CASES` swarm."""
    if name not in GEOMETRY_CASES:
        raise ConfigError(f"geometry case must be one of {sorted(GEOMETRY_CASES)}; got {name!r}")
    case = GEOMETRY_CASES[name]
    truth = box_swarm(int(case["L"]), size_m=case["size"], rng=rng)  # type: ignore[arg-type]
    if "radio" in case:
        mask = radio_graph(truth, float(case["radio"]))  # type: ignore[arg-type]
    else:
        mask = knn_graph(truth, int(case["knn"]))  # type: ignore[call-overload]
    return truth, measured_ranges(truth, mask, sigma_m=sigma_m, rng=rng)
