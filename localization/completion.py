"""Completion of a partially measured (cluster) range matrix.

Two variants (erratum DESIGN.md §6.3):

``"als-d"``
    The paper's alternating least squares on D itself: minimise
    Σ_(i,j)∈Ω (D_ij - u_iᵀ v_j)² + λ(Σ||u_i||² + Σ||v_j||²) by the closed-form
    u_i / v_j ridge updates. D is full rank, so any rank is an approximation; the
    paper gives neither the rank, λ nor K_max, so all three are exposed.
``"edm"``
    The same ALS on the squared ranges D∘D, whose rank is at most 5 for points in
    3-D (DESIGN.md §5), so rank 5 is principled; the completed entries are then
    square-rooted.

Measured entries are always kept as measured: only the missing ones are filled, so a
complete matrix passes through unchanged (and MDS on it is exact).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.sparse.csgraph import csgraph_from_dense, shortest_path

from swarmloc.errors import ConfigError

__all__ = [
    "COMPLETIONS",
    "als",
    "als_random_start",
    "complete_as_printed",
    "complete_many",
    "complete_ranges",
    "shortest_path_ranges",
]

COMPLETIONS = ("edm", "als-d")
DEFAULT_RANK = {"edm": 5, "als-d": 5}
# K_max: 50 sweeps gave the same cluster maps as 100 (median over seeds, L = 50 and
# 200, retention 0.3-0.8) for 25 % less time at retention 0.3, where ALS cannot converge.
DEFAULT_MAX_ITER = 50
# Above this size the start's full SVD costs more than the ALS sweeps.
RANDOMIZED_SVD_ABOVE = 200


def _ridge_rows(
    m: NDArray[np.float64], w: NDArray[np.float64], v: NDArray[np.float64], lam: float
) -> NDArray[np.float64]:
    # u_i = (V_Ωiᵀ V_Ωi + λI)⁻¹ V_Ωiᵀ m_Ωi for every row i (and every batch) at once;
    # m is zero off Ω, so m @ v already sums over Ω only.
    b, n, r = v.shape
    outer = (v[..., :, None] * v[..., None, :]).reshape(b, n, r * r)
    gram = (w @ outer).reshape(b, w.shape[1], r, r) + lam * np.eye(r)
    rhs = m @ v
    return np.linalg.solve(gram, rhs[..., None])[..., 0]


def als(
    m: NDArray[np.float64],
    observed: NDArray[np.bool_],
    *,
    rank: int,
    lam: float = 1e-2,
    max_iter: int = DEFAULT_MAX_ITER,
    tol: float = 1e-3,
    start: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], int]:
    """Regularised alternating least squares, M ≈ U Vᵀ on the observed entries.

    Several matrices of one size can be completed together (a leading batch axis):
    the sweeps are vectorized across the batch, which is what makes the per-cluster
    completion cheap.

    Parameters
    ----------
    m : ndarray, shape (n, n) or (b, n, n)
        Values (anything where not observed).
    observed : ndarray of bool, same shape
    rank : int
        Factor rank r >= 1.
    lam : float
        Ridge weight λ >= 0, applied to each M scaled to unit RMS over its Ω.
    max_iter : int
        K_max, the maximum number of (U, V) sweeps.
    tol : float
        Stop when the relative change of every fit on Ω is below this (1e-3: tighter
        tolerances cost 4-10x the sweeps for < 5 % better cluster maps, measured on
        12-50 node clusters at retention 0.3-0.8).
    start : ndarray, shape of ``m``, optional
        A full guess of M whose rank-r SVD starts the sweeps; default the zero-filled
        M rescaled by 1/(fraction observed).

    Returns
    -------
    estimate : ndarray, shape of ``m``
        U Vᵀ in the units of ``m``.
    iterations : int
    """
    single = m.ndim == 2
    if single:
        m, observed = m[None], observed[None]
        start = None if start is None else start[None]
    w, x, scale, cnt = _unit_rms(m, observed)
    n = x.shape[1]
    r = min(rank, n)
    # Deterministic start: truncated SVD of the zero-filled matrix rescaled by 1/p.
    if start is None:
        # Fraction observed among each matrix's own nodes (padding rows are all unobserved).
        size = np.maximum((w.sum(axis=2) > 0).sum(axis=1), 1)
        xp = x / np.maximum(cnt / size**2, 1e-12)[:, None, None]
    else:
        xp = start / scale[:, None, None]
    if n > RANDOMIZED_SVD_ABOVE:
        from sklearn.utils.extmath import randomized_svd  # lazy: keeps `import localization` light

        parts = [randomized_svd(xi, r, random_state=0) for xi in xp]
        u0 = np.stack([q[0] for q in parts])
        s0 = np.stack([q[1] for q in parts])
        vt0 = np.stack([q[2] for q in parts])
    else:
        u0, s0, vt0 = np.linalg.svd(xp)
    root = np.sqrt(s0[:, :r])[:, None, :]
    u = u0[:, :, :r] * root
    v = np.swapaxes(vt0[:, :r, :], 1, 2) * root
    u, v, it = _sweeps(x, w, u, v, lam=lam, max_iter=max_iter, tol=tol)
    est = scale[:, None, None] * (u @ np.swapaxes(v, 1, 2))
    return (est[0] if single else est), it


def _unit_rms(
    m: NDArray[np.float64], observed: NDArray[np.bool_]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(weights, M / scale zero off Ω, scale, |Ω|) of a batch, scale = RMS over Ω."""
    w = observed.astype(np.float64)
    vals = np.where(observed, m, 0.0)
    cnt = np.maximum(w.sum(axis=(1, 2)), 1.0)
    scale = np.sqrt((vals**2).sum(axis=(1, 2)) / cnt)
    scale[scale == 0] = 1.0
    return w, vals / scale[:, None, None], scale, cnt


def _sweeps(
    x: NDArray[np.float64],
    w: NDArray[np.float64],
    u: NDArray[np.float64],
    v: NDArray[np.float64],
    *,
    lam: float,
    max_iter: int,
    tol: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], int]:
    """ALS sweeps U ← argmin, V ← argmin on a (b, n, n) batch until converged or K_max."""
    b = x.shape[0]
    wt, xt = np.swapaxes(w, 1, 2), np.swapaxes(x, 1, 2)
    prev = np.full(b, np.inf)
    active = np.arange(b)
    it = 0
    while it < max_iter and active.size:
        it += 1
        # Converged matrices leave the batch; the rest keep sweeping.
        sel = slice(None) if active.size == b else active
        ua = _ridge_rows(x[sel], w[sel], v[sel], lam)
        va = _ridge_rows(xt[sel], wt[sel], ua, lam)
        u[sel], v[sel] = ua, va
        fit = (w[sel] * (x[sel] - ua @ np.swapaxes(va, 1, 2)) ** 2).sum(axis=(1, 2))
        done = (np.abs(prev[sel] - fit) <= tol * np.maximum(fit, 1e-30)) | (fit < 1e-28)
        prev[sel] = fit
        active = active[~done]
    return u, v, it


def shortest_path_ranges(d: NDArray[np.float64]) -> NDArray[np.float64]:
    """All-pairs shortest-path lengths over measured links, shape (n, n); inf if unreachable."""
    graph = csgraph_from_dense(d, null_value=np.inf)
    # "auto" takes Floyd–Warshall on dense graphs (2.2 s vs 8 s for Dijkstra at L=1000, complete).
    return shortest_path(graph, method="auto", directed=False)


def _check(method: str, rank: int | None, lam: float, max_iter: int) -> int:
    if method not in COMPLETIONS:
        raise ConfigError(f"completion must be one of {COMPLETIONS}; got {method!r}")
    rank = DEFAULT_RANK[method] if rank is None else rank
    if not isinstance(rank, int | np.integer) or rank < 1:
        raise ConfigError(f"completion rank must be an int >= 1; got {rank!r}")
    if not lam >= 0 or not isinstance(max_iter, int | np.integer) or max_iter < 1:
        raise ConfigError(
            f"completion needs lam >= 0 and max_iter an int >= 1; got lam={lam!r}, max_iter={max_iter!r}"
        )
    return int(rank)


def complete_many(
    ds: list[NDArray[np.float64]],
    *,
    method: str = "edm",
    rank: int | None = None,
    lam: float = 1e-2,
    max_iter: int = DEFAULT_MAX_ITER,
) -> list[NDArray[np.float64]]:
    """Fill the ``np.inf`` entries of several symmetric range matrices.

    The matrices are zero-padded to one size and completed in one batched ALS run
    (padding rows are unobserved, so they do not touch the real entries).

    Parameters
    ----------
    ds : list of ndarray, each shape (n_c, n_c)
        Metres, ``np.inf`` = missing, zero diagonal (counted as observed).
    method : {"edm", "als-d"}
    rank : int, optional
        Default 5 for both (the EDM rank bound; for ``"als-d"`` an arbitrary choice).
    lam, max_iter
        See :func:`als`.

    Returns
    -------
    list of ndarray
        Symmetric, finite, >= 0, equal to the input wherever it was finite.
    """
    r = _check(method, rank, lam, max_iter)
    out = [d.copy() for d in ds]
    todo = [c for c, d in enumerate(ds) if not np.isfinite(d).all()]
    if not todo:
        return out
    size = max(ds[c].shape[0] for c in todo)
    power = 2 if method == "edm" else 1
    m = np.zeros((len(todo), size, size))
    obs = np.zeros((len(todo), size, size), dtype=bool)
    guess = np.zeros((len(todo), size, size))
    for b, c in enumerate(todo):
        n = ds[c].shape[0]
        fin = np.isfinite(ds[c])
        obs[b, :n, :n] = fin
        m[b, :n, :n] = np.where(fin, ds[c], 0.0) ** power
        # Start from shortest-path lengths for the missing entries: 2-3x fewer sweeps
        # than a zero-filled start, for equal or better completions (measured).
        sp = shortest_path_ranges(ds[c])
        far = sp[np.isfinite(sp)].max()
        guess[b, :n, :n] = np.where(np.isfinite(sp), sp, far) ** power
    est, _ = als(m, obs, rank=r, lam=lam, max_iter=max_iter, start=guess)
    est = 0.5 * (est + np.swapaxes(est, 1, 2))
    est = np.sqrt(np.clip(est, 0.0, None)) if method == "edm" else np.clip(est, 0.0, None)
    for b, c in enumerate(todo):
        n = ds[c].shape[0]
        filled = np.where(obs[b, :n, :n], ds[c], est[b, :n, :n])
        np.fill_diagonal(filled, 0.0)
        out[c] = filled
    return out


def complete_ranges(
    d: NDArray[np.float64],
    *,
    method: str = "edm",
    rank: int | None = None,
    lam: float = 1e-2,
    max_iter: int = DEFAULT_MAX_ITER,
) -> NDArray[np.float64]:
    """Fill the ``np.inf`` entries of one symmetric range matrix (shape (n, n)).

    See :func:`complete_many`; a complete matrix is returned unchanged.
    """
    return complete_many([d], method=method, rank=rank, lam=lam, max_iter=max_iter)[0]


def als_random_start(
    m: NDArray[np.float64],
    observed: NDArray[np.bool_],
    *,
    rank: int,
    lam: float,
    max_iter: int,
    rng: np.random.Generator,
    tol: float = 1e-3,
) -> tuple[NDArray[np.float64], int]:
    """:func:`als` on one (n, n) matrix from a random start, as the paper prints it.

    V₀ has i.i.d. N(0, 1) entries on the unit-RMS matrix (the first sweep solves U
    from it, so U₀ does not matter); the sweeps, λ and K_max are those of :func:`als`.

    Returns
    -------
    estimate : ndarray, shape (n, n)
        U Vᵀ in the units of ``m`` (not symmetric).
    iterations : int
    """
    w, x, scale, _ = _unit_rms(m[None], observed[None])
    n = x.shape[1]
    r = min(rank, n)
    v = rng.standard_normal((1, n, r))
    u = np.zeros_like(v)
    u, v, it = _sweeps(x, w, u, v, lam=lam, max_iter=max_iter, tol=tol)
    return scale[0] * (u[0] @ v[0].T), it


def complete_as_printed(
    d: NDArray[np.float64],
    *,
    rank: int,
    lam: float,
    max_iter: int,
    rng: np.random.Generator,
    squared: bool = False,
    shortest_path_start: bool = False,
    keep_measured: bool = False,
) -> NDArray[np.float64]:
    """The paper's completion of one cluster's range matrix, D̂ = U Vᵀ (§III-B).

    As printed: ALS on D itself from a random start, and the estimate D̂ = U Vᵀ
    replaces the whole matrix — measured entries and the diagonal included, and not
    symmetric. The three keywords switch on, one at a time, the deviations that
    :func:`complete_many` makes (erratum DESIGN.md §6.3), for the ablation study.

    Parameters
    ----------
    d : ndarray, shape (n, n)
        Symmetric ranges in metres, ``np.inf`` = missing, zero diagonal (observed).
    rank, lam, max_iter
        ALS rank r, ridge λ (on the unit-RMS matrix) and K_max: the paper gives none.
    rng : numpy.random.Generator
        Draws the random start.
    squared : bool
        Complete D∘D instead of D (then D̂ = √max(U Vᵀ, 0)).
    shortest_path_start : bool
        Start from the SVD of the shortest-path-filled matrix (:func:`complete_many`'s start).
    keep_measured : bool
        Keep measured entries, fill only the missing ones with the symmetric part of
        U Vᵀ, zero diagonal (:func:`complete_many`'s output).

    Returns
    -------
    ndarray, shape (n, n)
        Finite; symmetric only with ``keep_measured``.
    """
    r = _check("als-d", rank, lam, max_iter)
    power = 2 if squared else 1
    fin = np.isfinite(d)
    m = np.where(fin, d, 0.0) ** power
    if shortest_path_start:
        sp = shortest_path_ranges(d)
        far = sp[np.isfinite(sp)].max()
        guess = np.where(np.isfinite(sp), sp, far) ** power
        est, _ = als(m, fin, rank=r, lam=lam, max_iter=max_iter, start=guess)
    else:
        est, _ = als_random_start(m, fin, rank=r, lam=lam, max_iter=max_iter, rng=rng)
    if keep_measured:
        est = 0.5 * (est + est.T)
    if squared:
        est = np.sqrt(np.clip(est, 0.0, None))
    if keep_measured:
        est = np.where(fin, d, np.clip(est, 0.0, None))
        np.fill_diagonal(est, 0.0)
    return est
