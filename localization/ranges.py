"""Range-matrix checks and symmetrization (DESIGN.md §3–§4).

A range matrix is ``(L, L)`` in metres: ``ranges[i, j]`` is the range receiver ``i``
measured of transmitter ``j``, ``np.inf`` where nothing was measured, ``0`` on the
diagonal. One-way ranging (d = c·τ) assumes the UAVs' clocks are synchronized
(DESIGN.md §6.8); the matrix we receive already holds metres.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmloc.errors import ConfigError, RangeMatrixError, describe

__all__ = [
    "as_range_matrix",
    "contradicting_reporters",
    "directed_links",
    "edge_list",
    "link_sigma",
    "measured_mask",
    "ranges_at_epoch",
    "symmetrized_sigma",
]

MIN_NODES = 4


def as_range_matrix(ranges: ArrayLike) -> NDArray[np.float64]:
    """Validate a range matrix and return its symmetrized copy.

    Where both directions were measured the two values are averaged; where only
    one was, it is used for both.

    Parameters
    ----------
    ranges : array_like, shape (L, L)
        Metres; ``np.inf`` = not measured; zero diagonal; may be asymmetric.

    Returns
    -------
    ndarray, shape (L, L)
        Symmetric float64 copy, ``np.inf`` where neither direction was measured.

    Raises
    ------
    RangeMatrixError
        Not 2-D square, ``L < 4``, NaN, negative values, non-finite values other than
        ``+inf``, or a non-zero diagonal.
    """
    try:
        d = np.array(ranges, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise RangeMatrixError(
            f"ranges must be a numeric (L, L) array; got {describe(ranges)}"
        ) from exc
    if d.ndim != 2 or d.shape[0] != d.shape[1]:
        raise RangeMatrixError(f"ranges must be a square (L, L) array; got shape {d.shape}")
    n = d.shape[0]
    if n < MIN_NODES:
        raise RangeMatrixError(f"ranges must hold L >= {MIN_NODES} nodes; got L={n}")
    nan = np.argwhere(np.isnan(d))
    if nan.size:
        i, j = nan[0]
        raise RangeMatrixError(
            f"ranges must not contain NaN (use np.inf for 'not measured'); "
            f"got NaN at [{i}, {j}] ({len(nan)} entries)"
        )
    bad_inf = np.argwhere(np.isneginf(d))
    if bad_inf.size:
        i, j = bad_inf[0]
        raise RangeMatrixError(
            f"ranges must be finite metres >= 0 or +inf (not measured); got -inf at [{i}, {j}]"
        )
    neg = np.argwhere(d < 0)
    if neg.size:
        i, j = neg[0]
        raise RangeMatrixError(
            f"ranges must be >= 0 metres; got {float(d[i, j])!r} at [{i}, {j}] ({len(neg)} entries)"
        )
    diag = np.diagonal(d)
    nz = np.flatnonzero(diag != 0)
    if nz.size:
        i = nz[0]
        raise RangeMatrixError(
            f"ranges must have a zero diagonal (a node's range to itself); "
            f"got ranges[{i}, {i}]={float(diag[i])!r}"
        )
    fwd, bwd = np.isfinite(d), np.isfinite(d.T)
    both = fwd & bwd
    out = np.where(fwd, d, d.T)
    out[both] = 0.5 * (d[both] + d.T[both])
    return out


def symmetrized_sigma(ranges: ArrayLike, sigma: float | ArrayLike) -> NDArray[np.float64]:
    """Noise std of each entry of :func:`as_range_matrix`'s output, metres, shape (L, L).

    A pair measured in both directions with two different values is the mean of two
    independent ranges, so its std is ``sqrt(σ_ij² + σ_ji²) / 2`` (σ/√2 for equal
    σ); a pair measured once keeps that direction's σ. Weighting the refinement and
    the CRLB with this is what makes a two-way-ranged swarm's bound right (with the
    one-way σ it is √2 too pessimistic). Exactly equal values in both directions are
    taken as one measurement written twice (an already symmetric matrix): two
    independent noisy ranges are never bit-identical.

    Parameters
    ----------
    ranges : array_like, shape (L, L)
        The raw (possibly asymmetric) range matrix, ``np.inf`` = not measured.
    sigma : float or array_like, shape (L, L)
        Std of one directed measurement ``ranges[i, j]``.
    """
    d = np.asarray(ranges, dtype=np.float64)
    sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), d.shape)
    fwd, bwd = np.isfinite(d), np.isfinite(d.T)
    both = fwd & bwd & (d != d.T)
    out = np.where(fwd, sig, sig.T)
    out[both] = 0.5 * np.sqrt(sig[both] ** 2 + sig.T[both] ** 2)
    return out


def ranges_at_epoch(
    ranges: ArrayLike,
    slot_s: ArrayLike,
    positions: ArrayLike,
    velocities: ArrayLike,
    sigma: float | ArrayLike,
    *,
    velocity_std_mps: float | ArrayLike = 0.0,
    links: tuple[NDArray[np.intp], NDArray[np.intp]] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Bring every directed range to the round's epoch, from predicted motion.

    Link ``rx ← tx`` was measured ``slot_s[tx]`` after the epoch; to first order its
    range then was d(0) + ḋ·t with ḋ = u·(v_rx − v_tx), u the unit vector tx → rx.
    The predicted positions give u (a metre of position error tilts u by a
    milliradian at 1 km: negligible) and the velocities give ḋ, so
    d(0) = d(t) − ḋ·t. A velocity error δv adds (δḋ·t)² to the range's variance,
    δḋ² = σ_v,rx² + σ_v,tx² (per-axis stds): returned as the links' new σ. A link
    whose ḋ cannot be formed (a NaN or coincident position or velocity) keeps its
    value, its σ still widened: give an unknown UAV velocity 0 and an a-priori std.

    Parameters
    ----------
    ranges : array_like, shape (L, L)
        Raw directed ranges ``[rx, tx]``, metres, ``inf`` = not measured.
    slot_s : array_like, shape (L,)
        Each node's transmit time after the epoch, seconds.
    positions, velocities : array_like, shape (L, 3)
        Predicted at the epoch (any common frame: ḋ is frame-free); NaN rows unknown.
    sigma : float or array_like, shape (L, L)
        Std of each directed range as measured.
    velocity_std_mps : float or array_like, shape (L,)
        Per-axis std of each predicted velocity.
    links : (rx, tx) int arrays, optional
        The measured links (:func:`directed_links` of ``ranges``, made once a round by
        a caller that needs them more than once); default: found here.

    Returns
    -------
    ranges, sigma : ndarray, shape (L, L)
        New arrays; only the measured links' entries differ from the inputs'.
    """
    d = np.asarray(ranges, dtype=np.float64)
    n = d.shape[0]
    t = np.asarray(slot_s, dtype=np.float64)
    p = np.asarray(positions, dtype=np.float64)
    v = np.asarray(velocities, dtype=np.float64)
    if t.shape != (n,) or p.shape != (n, 3) or v.shape != (n, 3):
        raise ConfigError(
            f"ranges_at_epoch needs slot_s (L,) and positions, velocities (L, 3) for L = {n}; "
            f"got {describe(slot_s)}, {describe(positions)}, {describe(velocities)}"
        )
    sv = np.broadcast_to(np.asarray(velocity_std_mps, dtype=np.float64), (n,))
    # the measured links only: a 1000-UAV round has ~1.4 % of the pairs
    rx, tx = directed_links(d) if links is None else links
    dp = p[rx] - p[tx]
    dist = np.linalg.norm(dp, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.einsum("ij,ij->i", dp, v[rx] - v[tx]) / dist
    dt = t[tx]
    ok = np.isfinite(rate) & (dist > 0)
    out = d.copy()
    out[rx[ok], tx[ok]] = d[rx[ok], tx[ok]] - rate[ok] * dt[ok]
    s = np.asarray(sigma, dtype=np.float64)
    sig = np.full(d.shape, float(s)) if s.ndim == 0 else np.array(np.broadcast_to(s, d.shape))
    sig[rx, tx] = np.sqrt(sig[rx, tx] ** 2 + (sv[rx] ** 2 + sv[tx] ** 2) * dt**2)
    return out, sig


def contradicting_reporters(
    ranges: ArrayLike,
    sigma: float | ArrayLike,
    *,
    k_sigma: float = 8.0,
    slack_m: float = 1.0,
    min_pairs: int = 3,
    links: tuple[NDArray[np.intp], NDArray[np.intp]] | None = None,
) -> NDArray[np.intp]:
    """Receivers whose ranges most of their two-way peers contradict.

    Row ``u`` of the matrix is what UAV ``u`` reported; column ``u`` is what the others
    measured of it. A pair measured both ways disagrees when
    ``|d_uv − d_vu| > k_sigma · sqrt(σ_uv² + σ_vu²) + slack_m`` (NLoS biases both
    directions alike and does not count). An honest UAV disagrees only with the liars
    among its peers; a UAV whose reports are false (a captured radio, a broken
    receiver, another UAV's report replayed under its id) disagrees with nearly all.
    Returned: the UAVs with at least ``min_pairs`` two-way pairs of which more than
    half disagree — their rows should not be used; their peers' measurements of them
    (the columns) still are.

    Works on the measured links only (O(links), not O(L²)): ``links`` are candidate
    ``(rx, tx)`` pairs, e.g. :func:`directed_links` of the round as it arrived (an
    entry of ``ranges`` that is no longer finite there is skipped); default: the
    measured links of ``ranges``.
    """
    d = np.asarray(ranges, dtype=np.float64)
    n = d.shape[0]
    rx, tx = directed_links(d) if links is None else links
    fwd, back = d[rx, tx], d[tx, rx]
    two = np.isfinite(fwd) & np.isfinite(back) & (rx != tx)
    rx, tx, fwd, back = rx[two], tx[two], fwd[two], back[two]
    s = np.asarray(sigma, dtype=np.float64)
    if s.ndim == 0:
        var = 2.0 * float(s) ** 2
    else:
        s = np.broadcast_to(s, d.shape)
        var = s[rx, tx] ** 2 + s[tx, rx] ** 2
    with np.errstate(invalid="ignore"):
        bad = np.abs(fwd - back) > k_sigma * np.sqrt(var) + slack_m
    pairs = np.bincount(rx, minlength=n)
    disagree = np.bincount(rx[bad], minlength=n)
    return np.flatnonzero((pairs >= min_pairs) & (disagree > 0.5 * pairs))


def directed_links(ranges: ArrayLike) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The measured directed links of an ``(L, L)`` range matrix: finite, off the diagonal.

    Returns
    -------
    rx, tx : ndarray of int, shape (E,)
        Row-major order (as ``np.nonzero`` gives them), so ``ranges[rx, tx]`` are the
        measured ranges.
    """
    d = np.asarray(ranges)
    n = d.shape[0]
    flat = np.flatnonzero(np.isfinite(d))
    flat = flat[flat % (n + 1) != 0]  # the diagonal's flat indices are the multiples of L + 1
    return np.divmod(flat, n)


def measured_mask(ranges: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Boolean ``(L, L)`` mask of measured off-diagonal links of a symmetric range matrix."""
    mask = np.isfinite(ranges)
    np.fill_diagonal(mask, False)
    return mask


def edge_list(
    ranges: NDArray[np.float64],
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
    """Measured links of a symmetric range matrix, each once (``i < j``).

    Returns
    -------
    i, j : ndarray of int, shape (E,)
    d : ndarray of float, shape (E,)
        Measured ranges in metres.
    """
    i, j = np.nonzero(np.triu(np.isfinite(ranges), k=1))
    return i, j, ranges[i, j]


def link_sigma(
    sigma: float | ArrayLike,
    i: NDArray[np.intp],
    j: NDArray[np.intp],
    *,
    name: str = "range_sigma",
) -> NDArray[np.float64]:
    """Range-noise standard deviation of each link ``(i[e], j[e])``, metres.

    Parameters
    ----------
    sigma : float or array_like
        One value for all links, one per link (shape (E,)), or an (L, L) matrix.
    i, j : ndarray of int, shape (E,)
    name : str
        Parameter name for the error message.

    Returns
    -------
    ndarray, shape (E,)

    Raises
    ------
    ConfigError
        Wrong shape, or a value that is not finite and > 0 on some link.
    """
    s = np.asarray(sigma, dtype=np.float64)
    if s.ndim == 0:
        out = np.full(i.size, float(s))
    elif s.ndim == 1 and s.size == i.size:
        out = s.copy()
    elif s.ndim == 2:
        out = s[i, j]
    else:
        raise ConfigError(
            f"{name} must be a float, one value per link or an (L, L) array; got shape {s.shape}"
        )
    if not (np.isfinite(out).all() and (out > 0).all()):
        raise ConfigError(f"{name} must be finite and > 0 metres on every measured link")
    return out
