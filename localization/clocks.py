"""The swarm's clocks from its own two-way ranges, and ranges corrected for them (issue 15).

Without GNSS every node k has its own clock, t + θ_k(t), drifting at its skew s_k.
A one-way range rx ← tx sent at t_tx (its slot after the round's start) is
d_rx,tx = D + c·(θ_rx + s_rx·t_tx − θ_tx − s_tx·t_tx). For a pair measured both ways
(with the motion within the round already removed, :func:`localization.ranges.ranges_at_epoch`)

    (d_ij − d_ji) / 2c = (θ_i − θ_j) + (s_i − s_j)·(t_i + t_j)/2 + noise,

σ = √(σ_ij² + σ_ji²)/2c (0.87 ns at σ = 0.37 m). The plain two-way average
(d_ij + d_ji)/2 cancels the offsets but leaves c·(s_i − s_j)·(t_j − t_i)/2: 0.43 m at
1 ppm across a 2.9 ms round (L = 50), 8.7 m across 58 ms (L = 1000).

:class:`ClockTracker` estimates every node's (θ, s) per round and across rounds:

* **state**: per node, (θ_k at the round's start, s_k) with a 2×2 covariance; units
  ns and ppm inside. Between rounds θ += s·Δt, with the process noise of an offset
  random walk (white FM) and a skew random walk (random-walk FM).
* **update**: one weighted least-squares solve over all nodes jointly (a 2N × 2N
  information matrix: the predicted joint state as a prior plus every two-way
  pair of the round), pairs whose residual exceeds ``gate_sigma`` σ dropped and the
  solve repeated once (a liar's or a broken receiver's reports). The joint 2N × 2N
  covariance is kept across rounds: a sparse swarm's long-wavelength offset errors
  are strongly correlated between neighbours, and a filter that kept only per-node
  marginals would take them as independent and stop averaging them down (measured:
  0.76 ns after ten rounds at L = 1000 against a claimed 0.13 ns).
* **cost**: the prediction is O(N²), in place. The update inverts the predicted
  covariance by Cholesky (LAPACK ``potrf`` + ``potri``), adds the pairs' HᵀWH (built
  with ``scipy.sparse``, 4 nonzeros a pair), factors the sum once and solves with that
  factor, the gate's re-solve included (a Woodbury downdate of the same factor); the
  posterior covariance is ``potri`` of it, once. About 2·(2N)³ flops a round: two
  SPD inverses of 2N × 2N, where the first version had four general ones and more
  (``swarmloc bench clocks``; docs/clocks.md). Both inverses are needed by an exact
  filter: the process noise adds to the covariance, the pairs to its inverse.
* **gauge**: only differences are observable. The solution is held at mean zero over
  the nodes the round measured, offsets and skews alike (the priors shifted to that
  gauge first, a hard constraint in the solve, the covariance projected), so compare
  with a truth the same way (:func:`gauge_free_rms`). A node the round did not
  measure keeps its prediction.

It is pure numpy: the station (``swarmapp.station.processor``) and the studies use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import LinAlgError, cho_factor, cho_solve, lapack

from swarmloc.errors import ConfigError, GeometryError, describe

__all__ = [
    "SPEED_OF_LIGHT",
    "ClockEstimate",
    "ClockTracker",
    "clock_bias_m",
    "correct_doppler",
    "correct_ranges",
    "doppler_range_rate",
    "gauge_free_rms",
    "predicted_clock_bias_m",
    "propagate",
    "two_way_pairs",
]

SPEED_OF_LIGHT = 299_792_458.0
_NS = 1e-9
_PPM = 1e-6


@dataclass(frozen=True)
class ClockEstimate:
    """Every node's clock at one round's start, in the mean-zero gauge.

    Attributes
    ----------
    t_s : float
        The round's time (the station's).
    offsets_s, skews : ndarray, shape (N,)
        θ_k (seconds) and s_k (dimensionless, 1e-6 = 1 ppm), minus their means.
    offset_std_s, skew_std : ndarray, shape (N,)
        Their 1-σ uncertainties (the joint solve's marginals, gauge projected).
    pairs : int
        Two-way pairs used this round.
    rejected : int
        Pairs dropped by the residual gate.
    offset_skew_cov_s : ndarray, shape (N,), optional
        Each node's cov(θ_k, s_k) (seconds; gauge projected), what :func:`propagate` needs
        to grow the offset's σ exactly; None = taken as 0.
    kind : str
        ``"sync"``: solved with the round's own pairs (:meth:`ClockTracker.update`);
        ``"propagated"``: an earlier round's estimate carried to ``t_s`` (:func:`propagate`).
    source_t_s : float
        The time of the round whose pairs were solved last (``t_s`` for ``"sync"``).
    """

    t_s: float
    offsets_s: NDArray[np.float64]
    skews: NDArray[np.float64]
    offset_std_s: NDArray[np.float64]
    skew_std: NDArray[np.float64]
    pairs: int
    rejected: int
    offset_skew_cov_s: NDArray[np.float64] | None = None
    kind: str = "sync"
    source_t_s: float = math.nan


def two_way_pairs(
    ranges: ArrayLike, slot_s: ArrayLike, sigma: float | ArrayLike
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The pairs i < j measured both ways: (i, j, y_ns, mid_ms, sigma_ns).

    y = (d_ij − d_ji)/2c in ns, mid = (t_i + t_j)/2 in ms, sigma = √(σ_ij² + σ_ji²)/2c in ns.
    """
    d = np.asarray(ranges, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] != d.shape[1]:
        raise ConfigError(f"clock ranges must be a square (N, N) array; got {describe(ranges)}")
    n = d.shape[0]
    t = np.asarray(slot_s, dtype=np.float64)
    if t.shape != (n,) or not np.isfinite(t).all():
        raise ConfigError(f"clock slot_s must be {n} finite times (s); got {describe(slot_s)}")
    sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), d.shape)
    both = np.isfinite(d) & np.isfinite(d.T)
    i, j = np.nonzero(np.triu(both, k=1))
    y = (d[i, j] - d[j, i]) / (2 * SPEED_OF_LIGHT) / _NS
    mid = 0.5 * (t[i] + t[j]) * 1e3
    s = np.sqrt(sig[i, j] ** 2 + sig[j, i] ** 2) / (2 * SPEED_OF_LIGHT) / _NS
    return i, j, y, mid, s


class ClockTracker:
    """Per-node Kalman clock model (offset, skew) fed by each round's two-way ranges.

    Parameters
    ----------
    offset_prior_s : float
        A-priori std of an unseen node's offset (> 0), seconds.
    skew_prior_ppm : float
        A-priori std of an unseen node's skew (> 0), ppm.
    offset_walk_s_per_sqrt_s, skew_walk_ppm_per_sqrt_s : float
        The clocks' random walks (>= 0) as ``[clocks]`` states them; the process noise.
    gate_sigma : float
        A pair whose residual exceeds this many σ is dropped (> 0).
    """

    def __init__(
        self,
        *,
        offset_prior_s: float = 1e-4,
        skew_prior_ppm: float = 2.0,
        offset_walk_s_per_sqrt_s: float = 1e-10,
        skew_walk_ppm_per_sqrt_s: float = 1e-4,
        gate_sigma: float = 6.0,
    ) -> None:
        for name, value, lo in (
            ("offset_prior_s", offset_prior_s, 0.0),
            ("skew_prior_ppm", skew_prior_ppm, 0.0),
            ("gate_sigma", gate_sigma, 0.0),
        ):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > lo):
                raise ConfigError(f"ClockTracker {name} must be a finite number > 0; got {describe(value)}")
        for name, value in (("offset_walk_s_per_sqrt_s", offset_walk_s_per_sqrt_s),
                            ("skew_walk_ppm_per_sqrt_s", skew_walk_ppm_per_sqrt_s)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"ClockTracker {name} must be a finite number >= 0; got {describe(value)}")
        self.prior = np.array([float(offset_prior_s) / _NS, float(skew_prior_ppm)]) ** 2
        self.q_offset = (float(offset_walk_s_per_sqrt_s) / _NS) ** 2  # ns²/s
        self.q_skew = float(skew_walk_ppm_per_sqrt_s) ** 2  # ppm²/s
        self.gate = float(gate_sigma)
        self.t_s: float | None = None
        self.x = np.zeros((0, 2))  # (θ ns, s ppm) per node
        self.C = np.zeros((0, 0))  # joint covariance, order [θ (N); s (N)]
        self._uncoupled = True  # C is 2 × 2 per node (no pairs solved yet): inverted in closed form
        self.estimate: ClockEstimate | None = None

    # ------------------------------------------------------------------ filter
    @property
    def nodes(self) -> int:
        return int(self.x.shape[0])

    def _grow(self, n: int) -> None:
        """New nodes enter with the a-priori, uncorrelated."""
        old = self.nodes
        if n <= old:
            return
        C = np.zeros((2 * n, 2 * n))
        idx = np.r_[np.arange(old), n + np.arange(old)]
        C[np.ix_(idx, idx)] = self.C
        new = np.arange(old, n)
        C[new, new], C[n + new, n + new] = self.prior[0], self.prior[1]
        self.x = np.vstack([self.x, np.zeros((n - old, 2))])
        self.C = C

    def _predict(self, t_s: float) -> None:
        """θ += s·Δt for every node, C ← F C Fᵀ + Q in place (O(N²))."""
        if self.t_s is None:
            self.t_s = float(t_s)
            return
        dt = float(t_s) - self.t_s
        if dt < 0:
            raise ConfigError(f"ClockTracker.update t_s must not go backwards: last {self.t_s}, got {t_s}")
        n = self.nodes
        a = 1e3 * dt  # ns of offset per ppm of skew over dt seconds
        self.x = self.x @ np.array([[1.0, 0.0], [a, 1.0]])  # θ += a·s
        # F = [[I, aI], [0, I]]: C_θθ += a(C_θs + C_sθ) + a²C_ss, C_θs += a·C_ss, C_sθ += a·C_ss
        C = self.C
        ss = C[n:, n:]
        C[:n, :n] += a * (C[:n, n:] + C[n:, :n]) + (a * a) * ss
        C[:n, n:] += a * ss
        C[n:, :n] += a * ss
        d = np.arange(n)
        C[d, d] += self.q_offset * dt + self.q_skew * a * a * dt / 3
        C[d, n + d] += self.q_skew * a * dt / 2
        C[n + d, d] += self.q_skew * a * dt / 2
        C[n + d, n + d] += self.q_skew * dt
        self.t_s = float(t_s)

    def update(
        self, t_s: float, ranges: ArrayLike, slot_s: ArrayLike, sigma: float | ArrayLike
    ) -> ClockEstimate:
        """One round: predict every node to ``t_s``, solve with the round's two-way pairs.

        The pairs whose residual exceeds ``gate_sigma`` σ after the first solve are
        dropped and the solve repeated once (with the first solve's Cholesky factor and a
        low-rank downdate when few pairs went and every node kept one; else refactored).

        Parameters
        ----------
        t_s : float
            The round's start (not before the last), seconds.
        ranges : array_like, shape (N, N)
            Directed ranges ``[rx, tx]`` brought to the round's start for motion, metres;
            ``inf`` = not measured. Beacons are nodes like the UAVs.
        slot_s : array_like, shape (N,)
            Each node's transmit time after the round's start (``scenarios.air.slot_times``).
        sigma : float or array_like, shape (N, N)
            Std of each directed range, metres.
        """
        i, j, y, mid, s = two_way_pairs(ranges, slot_s, sigma)
        self._grow(np.asarray(ranges).shape[0])
        self._predict(t_s)
        n = self.nodes
        ok = np.isfinite(y) & (s > 0)
        w = 1.0 / np.where(ok, s, 1.0) ** 2
        solve = _JointSolve(self.x, self.C, i, j, np.where(ok, y, 0.0), mid, w, uncoupled=self._uncoupled)
        keep = ok
        x = solve.solve(keep)
        if x is not None:
            r = (y - (x[i, 0] - x[j, 0]) - (x[i, 1] - x[j, 1]) * mid) * np.sqrt(w)
            new = keep & (np.abs(r) <= self.gate)
            if new.sum() != keep.sum():
                x = solve.resolve(new)  # None if the gate left no pair: the prediction stays
                keep = new
        if x is not None:
            self.x, self.C = x, solve.covariance()
            self._uncoupled = False
        seen = solve.seen
        var = self._gauge_free_variances(self.C, seen)
        self.estimate = ClockEstimate(
            t_s=float(t_s),
            offsets_s=self.x[:, 0] * _NS,
            skews=self.x[:, 1] * _PPM,
            offset_std_s=np.sqrt(var[:n]) * _NS,
            skew_std=np.sqrt(var[n:2 * n]) * _PPM,
            pairs=int(keep.sum()),
            rejected=int(ok.sum() - keep.sum()),
            offset_skew_cov_s=var[2 * n:] * _NS * _PPM,
            source_t_s=float(t_s),
        )
        return self.estimate

    @classmethod
    def from_estimate(cls, estimate: ClockEstimate, **options: float) -> ClockTracker:
        """A tracker that starts from ``estimate``'s per-node marginals (a restart).

        The joint correlations between nodes are not in a :class:`ClockEstimate`, so the
        restarted covariance is 2 × 2 per node: its marginals are the estimate's, the
        long-wavelength modes are held tighter than they were, and the next rounds'
        pairs rebuild the correlations (the station's fallback when its clock worker
        died, :mod:`swarmapp.station.clockworker`). ``options`` as for the constructor.
        """
        tracker = cls(**options)
        n = estimate.offsets_s.size
        cov = np.zeros(n) if estimate.offset_skew_cov_s is None else estimate.offset_skew_cov_s / (_NS * _PPM)
        d = np.arange(n)
        C = np.zeros((2 * n, 2 * n))
        C[d, d] = (estimate.offset_std_s / _NS) ** 2
        C[n + d, n + d] = (estimate.skew_std / _PPM) ** 2
        C[d, n + d] = C[n + d, d] = cov
        tracker.x = np.stack([estimate.offsets_s / _NS, estimate.skews / _PPM], axis=1)
        tracker.C, tracker.t_s, tracker.estimate = C, float(estimate.t_s), estimate
        return tracker

    @staticmethod
    def _gauge_free_variances(C: np.ndarray, seen: np.ndarray) -> np.ndarray:
        """diag(J C Jᵀ): the variances of every θ and s minus their mean over ``seen``, then
        each node's θ–s covariance in the same gauge; shape (3n,)."""
        n = seen.size
        out = np.empty(3 * n)
        g = seen / seen.sum() if seen.any() else np.zeros(n)
        for k, (rows, cols) in enumerate(((slice(0, n), slice(0, n)), (slice(n, 2 * n), slice(n, 2 * n)),
                                          (slice(0, n), slice(n, 2 * n)))):
            sub = C[rows, cols]
            cg = sub @ g
            # the diagonal of (I − 1gᵀ) sub (I − g1ᵀ); sub is symmetric but for the θ–s block
            two = 2 * cg if k < 2 else cg + g @ sub
            out[k * n:(k + 1) * n] = np.diag(sub) - two + g @ cg
        return out

    def correct(self, ranges: ArrayLike, slot_s: ArrayLike) -> NDArray[np.float64]:
        """:func:`correct_ranges` with the last estimate (ranges unchanged before any)."""
        if self.estimate is None:
            return np.array(ranges, dtype=np.float64)
        e = self.estimate
        n = np.asarray(ranges).shape[0]
        return correct_ranges(ranges, slot_s, e.offsets_s[:n], e.skews[:n])


def propagate(
    estimate: ClockEstimate,
    t_s: float,
    *,
    offset_walk_s_per_sqrt_s: float = 1e-10,
    skew_walk_ppm_per_sqrt_s: float = 1e-4,
) -> ClockEstimate:
    """``estimate`` carried to ``t_s`` without new pairs: θ + s·Δt, σ grown (``kind="propagated"``).

    Each node's marginal is predicted as :class:`ClockTracker` predicts it:
    var θ' = var θ + 2Δt·cov(θ, s) + Δt²·var s + q_θ·Δt + q_s·Δt³/3, var s' = var s + q_s·Δt
    (q the random walks squared, |Δt| for a time before the estimate's). The extra
    error is the skew's error times Δt plus the walks: at the defaults after ten rounds
    (skew σ ≈ 1.3e-4 ppm, walks 1e-10 s/√s and 1e-4 ppm/√s) one second adds
    1.3e-4 ppm × 1 s = 0.13 ns (4 cm of one-way range), the offset walk 0.1 ns and the
    skew walk 0.06 ns, in quadrature 0.17 ns: the 0.15 ns of a fresh L = 1000 estimate
    becomes ≈ 0.23 ns. The two-way average cancels the offsets, so a pair measured both
    ways keeps only the skew's part, c·δs·(t_j − t_i)/2: 2 mm across a 58 ms round.
    """
    dt = float(t_s) - float(estimate.t_s)
    h = abs(dt)
    q_th = float(offset_walk_s_per_sqrt_s) ** 2  # s²/s
    q_s = (float(skew_walk_ppm_per_sqrt_s) * _PPM) ** 2  # 1/s
    cov = np.zeros_like(estimate.offsets_s) if estimate.offset_skew_cov_s is None else estimate.offset_skew_cov_s
    var_th = estimate.offset_std_s**2 + 2 * dt * cov + dt * dt * estimate.skew_std**2 + q_th * h + q_s * h**3 / 3
    return ClockEstimate(
        t_s=float(t_s),
        offsets_s=estimate.offsets_s + estimate.skews * dt,
        skews=estimate.skews.copy(),
        offset_std_s=np.sqrt(np.maximum(var_th, 0.0)),
        skew_std=np.sqrt(estimate.skew_std**2 + q_s * h),
        pairs=estimate.pairs,
        rejected=estimate.rejected,
        offset_skew_cov_s=cov + dt * estimate.skew_std**2 + np.sign(dt) * q_s * h * h / 2,
        kind="propagated",
        source_t_s=estimate.source_t_s,
    )


_DOWNDATE_MAX = 64
"""At most this many gated pairs are removed by a low-rank downdate of the first solve's
factor (Woodbury); more, or a node that lost all its pairs, and the system is refactored."""


class _JointSolve:
    """One round's joint weighted least squares over all nodes, in information form.

    Unknowns [θ (n) ns; s (n) ppm]. Λ = C⁻¹ (the predicted prior; a refactoring after
    the gate computes it again) +
    HᵀWH (the pairs: a row with +1 at θ_i, −1 at θ_j, +mid at s_i, −mid at s_j; built
    sparse) + a penalty that holds θ and s at mean zero over the measured nodes. Λ is
    Cholesky-factored (LAPACK ``potrf``); the posterior covariance is ``potri`` of that
    factor, computed once after the gate.
    """

    def __init__(self, x: np.ndarray, C: np.ndarray, i: np.ndarray, j: np.ndarray,
                 y: np.ndarray, mid: np.ndarray, w: np.ndarray, *, uncoupled: bool = False) -> None:
        self.x, self.C, self.uncoupled = x, C, uncoupled
        self.n = x.shape[0]
        self.i, self.j, self.y, self.mid, self.w = i, j, y, mid, w
        self.seen = np.zeros(self.n, dtype=bool)
        self._lam_prior: np.ndarray | None = None
        self._factor: np.ndarray | None = None
        self._update: tuple[np.ndarray, np.ndarray] | None = None  # Woodbury (Z, S⁻¹): C += Z S⁻¹ Zᵀ
        self._eta = np.zeros(0)
        self._keep = np.zeros(0, dtype=bool)

    def _rows(self, sel: np.ndarray) -> sp.csr_matrix:
        """H of the selected pairs, (pairs, 2n), 4 nonzeros a row."""
        i, j, mid, n = self.i[sel], self.j[sel], self.mid[sel], self.n
        m = int(i.size)
        cols = np.stack([i, j, n + i, n + j], axis=1).ravel()
        vals = np.stack([np.ones(m), -np.ones(m), mid, -mid], axis=1).ravel()
        return sp.csr_matrix((vals, (np.repeat(np.arange(m), 4), cols)), shape=(m, 2 * n))

    def solve(self, keep: np.ndarray) -> np.ndarray | None:
        """The state with the pairs ``keep``, shape (n, 2); None if they measure no node."""
        n = self.n
        self.seen = np.zeros(n, dtype=bool)
        self.seen[self.i[keep]] = self.seen[self.j[keep]] = True
        seen = self.seen
        if not seen.any():
            return None
        if self._lam_prior is None:
            self._lam_prior = (
                _blockwise_inverse(self.C) if self.uncoupled else _spd_inverse(self.C, "predicted covariance")
            )
        x0 = self.x - self.x[seen].mean(axis=0)  # the prior in this round's gauge
        prior = np.concatenate([x0[:, 0], x0[:, 1]])
        lam, self._lam_prior = self._lam_prior, None  # used up: factored in place below
        eta = lam @ prior
        H = self._rows(keep)
        w = self.w[keep]
        M = (H.T @ sp.diags(w) @ H).tocoo()
        lam[M.row, M.col] += M.data
        eta += H.T @ (w * self.y[keep])
        # gauge: mean zero over the measured nodes, θ and s alike (the common mode is not
        # observable); the penalty makes it hard, the kept covariance stays invertible
        m = int(seen.sum())
        idx = np.flatnonzero(seen)
        pen = float(np.max(np.diag(lam))) / m  # = max diag(Λ)·m·gᵀg with g = 1/m on the seen
        if m == n:  # every node measured (the usual round): two blocks, no fancy indexing
            lam[:n, :n] += pen
            lam[n:, n:] += pen
        else:
            for blk in (idx, n + idx):
                lam[np.ix_(blk, blk)] += pen
        self._factor = _cholesky(lam, "clock information matrix", overwrite=True)
        self._eta, self._keep, self._update = eta, keep, None
        return self._state(lapack.dpotrs(self._factor, eta, lower=1)[0])

    def resolve(self, keep: np.ndarray) -> np.ndarray | None:
        """The state after the gate dropped pairs from the last :meth:`solve`'s ``keep``.

        Woodbury on the same factor when at most ``_DOWNDATE_MAX`` pairs went and every
        node kept one (the prior, its gauge and the penalty are then unchanged):
        (Λ − UᵀWU)⁻¹ = Λ⁻¹ + Λ⁻¹Uᵀ (W⁻¹ − UΛ⁻¹Uᵀ)⁻¹ UΛ⁻¹. Otherwise a new :meth:`solve`.
        """
        seen = np.zeros(self.n, dtype=bool)
        seen[self.i[keep]] = seen[self.j[keep]] = True
        gone = self._keep & ~keep
        if int(gone.sum()) > _DOWNDATE_MAX or not np.array_equal(seen, self.seen) or self._update is not None:
            return self.solve(keep)
        U = self._rows(gone).toarray()  # (r, 2n)
        w = self.w[gone]
        Z = lapack.dpotrs(self._factor, U.T, lower=1)[0]  # Λ⁻¹Uᵀ
        try:  # W⁻¹ − UΛ⁻¹Uᵀ is positive definite iff the downdated Λ is
            cs = cho_factor(np.diag(1.0 / w) - U @ Z, lower=True)
        except LinAlgError:
            return self.solve(keep)
        self._eta = self._eta - U.T @ (w * self.y[gone])
        b = lapack.dpotrs(self._factor, self._eta, lower=1)[0]
        self._update = (Z, cho_solve(cs, np.eye(len(w))))
        self._keep = keep
        return self._state(b + Z @ cho_solve(cs, U @ b))

    def _state(self, sol: np.ndarray) -> np.ndarray:
        n, seen = self.n, self.seen
        sol[:n] -= sol[:n][seen].mean()
        sol[n:] -= sol[n:][seen].mean()
        return np.stack([sol[:n], sol[n:]], axis=1)

    def covariance(self) -> np.ndarray:
        """The posterior covariance Λ⁻¹ of the last solve."""
        assert self._factor is not None
        C = _potri(self._factor, overwrite=True)
        self._factor = None
        if self._update is not None:
            Z, S_inv = self._update
            C += Z @ S_inv @ Z.T
        return C


def _cholesky(a: np.ndarray, what: str, *, overwrite: bool = False) -> np.ndarray:
    """The lower Cholesky factor of the symmetric positive definite ``a`` (LAPACK potrf).

    ``a.T`` is handed over (the same matrix, Fortran-ordered: no transposing copy);
    with ``overwrite`` the factor is computed in ``a``'s memory.
    """
    c, info = lapack.dpotrf(a.T, lower=1, clean=0, overwrite_a=int(overwrite))
    if info != 0:
        raise GeometryError(f"{what} must be positive definite; potrf failed at column {info} of {a.shape[0]}")
    return c


def _potri(c: np.ndarray, *, overwrite: bool = False) -> np.ndarray:
    """(L Lᵀ)⁻¹ from the lower factor L, both triangles filled (in ``c`` with ``overwrite``)."""
    inv, info = lapack.dpotri(c, lower=1, overwrite_c=int(overwrite))
    if info != 0:
        raise GeometryError(f"clock information matrix is singular; potri failed at column {info}")
    _fill_upper(inv)
    return inv


def _spd_inverse(a: np.ndarray, what: str) -> np.ndarray:
    """a⁻¹ of a symmetric positive definite matrix by Cholesky (potrf + potri)."""
    return _potri(_cholesky(a, what), overwrite=True)


def _blockwise_inverse(C: np.ndarray) -> np.ndarray:
    """C⁻¹ of a covariance that is 2 × 2 per node ([θ_k, s_k] only correlated with each other)."""
    n = C.shape[0] // 2
    d = np.arange(n)
    a, b, c = C[d, d], C[d, n + d], C[n + d, n + d]
    det = a * c - b * b
    if not (det > 0).all() or not (a > 0).all():
        raise GeometryError("predicted covariance must be positive definite; a node's 2 x 2 block is not")
    out = np.zeros_like(C)
    out[d, d], out[n + d, n + d] = c / det, a / det
    out[d, n + d] = out[n + d, d] = -b / det
    return out


def _fill_upper(a: np.ndarray, block: int = 256) -> None:
    """Copy the lower triangle onto the upper one, in place, a block of columns at a time."""
    n = a.shape[0]
    for k in range(0, n, block):
        e = min(n, k + block)
        a[k:e, e:] = a[e:, k:e].T
        sub = a[k:e, k:e]
        iu = np.triu_indices(e - k, 1)
        sub[iu] = sub.T[iu]


def clock_bias_m(slot_s: ArrayLike, offsets_s: ArrayLike, skews: ArrayLike, *, what: str = "clock_bias_m") -> NDArray[np.float64]:
    """The clocks' term of every directed range, (N, N) ``[rx, tx]`` metres:
    c·(θ_rx − θ_tx + (s_rx − s_tx)·t_tx), θ at the round's start, t_tx the transmitter's slot."""
    t, th, s = _clock_arrays(slot_s, offsets_s, skews, what)
    at_tx = th[:, None] + s[:, None] * t[None, :]
    return SPEED_OF_LIGHT * (at_tx - np.diag(at_tx)[None, :])


def _clock_arrays(slot_s: ArrayLike, offsets_s: ArrayLike, skews: ArrayLike, what: str) -> tuple[np.ndarray, ...]:
    """slot_s, offsets_s, skews as float64 arrays of one shape (N,), or a ConfigError naming ``what``."""
    t = np.asarray(slot_s, dtype=np.float64)
    th, s = np.asarray(offsets_s, dtype=np.float64), np.asarray(skews, dtype=np.float64)
    n = t.shape[0] if t.ndim == 1 else -1
    if t.ndim != 1 or th.shape != (n,) or s.shape != (n,):
        raise ConfigError(
            f"{what} needs slot_s, offsets_s, skews of one shape (N,); "
            f"got {describe(slot_s)}, {describe(offsets_s)}, {describe(skews)}"
        )
    return t, th, s


def predicted_clock_bias_m(
    t_s: float, slot_s: ArrayLike, estimate_t_s: float, offsets_s: ArrayLike, skews: ArrayLike
) -> NDArray[np.float64]:
    """:func:`clock_bias_m` of a clock estimate made at ``estimate_t_s``, carried to the round
    starting at ``t_s`` with its skews (θ + s·(t_s − estimate_t_s)).

    The relay removes it from its pseudo-ranges before coding them and the station adds it
    back (``SWARM_RANGE_COMPACT_CLOCKED``, docs/clocks.md): both call this with the same
    decoded numbers, so both get the same floats, bit for bit.
    """
    t, th, s = _clock_arrays(slot_s, offsets_s, skews, "predicted_clock_bias_m")
    return clock_bias_m(t, th + s * (float(t_s) - float(estimate_t_s)), s, what="predicted_clock_bias_m")


def correct_ranges(
    ranges: ArrayLike, slot_s: ArrayLike, offsets_s: ArrayLike, skews: ArrayLike
) -> NDArray[np.float64]:
    """Remove the clocks from directed ranges: d_rx,tx − c·(θ_rx − θ_tx + (s_rx − s_tx)·t_tx).

    Clipped at 0 (a corrected range of two very close nodes may come out a few cm below).
    """
    d = np.array(ranges, dtype=np.float64)
    n = d.shape[0]
    t = np.asarray(slot_s, dtype=np.float64)
    th, s = np.asarray(offsets_s, dtype=np.float64), np.asarray(skews, dtype=np.float64)
    if t.shape != (n,) or th.shape != (n,) or s.shape != (n,):
        raise ConfigError(
            f"correct_ranges needs slot_s, offsets_s, skews of shape ({n},); "
            f"got {describe(slot_s)}, {describe(offsets_s)}, {describe(skews)}"
        )
    bias = clock_bias_m(t, th, s)
    seen = np.isfinite(d)
    np.fill_diagonal(seen, False)
    d[seen] = np.maximum(d[seen] - bias[seen], 0.0)
    return d


def correct_doppler(doppler_hz: ArrayLike, skews: ArrayLike, carrier_hz: float) -> NDArray[np.float64]:
    """The Doppler ``[rx, tx]`` without the carrier offset f_c·(s_tx − s_rx) of the clocks."""
    nu = np.array(doppler_hz, dtype=np.float64)
    s = np.asarray(skews, dtype=np.float64)
    return nu - float(carrier_hz) * (s[None, :] - s[:, None])


def doppler_range_rate(doppler_hz: ArrayLike, carrier_hz: float) -> NDArray[np.float64]:
    """The range-rate ṙ = −c·ν/f_c (m/s, positive = receding: ``scenarios.air.link_geometry``'s
    radial speed) of each link's Doppler ν ``[rx, tx]`` (positive = approaching)."""
    return -SPEED_OF_LIGHT * np.asarray(doppler_hz, dtype=np.float64) / float(carrier_hz)


def gauge_free_rms(estimate: ArrayLike, truth: ArrayLike) -> float:
    """RMS of estimate − truth after removing their mean difference (the unobservable gauge)."""
    e = np.asarray(estimate, dtype=np.float64) - np.asarray(truth, dtype=np.float64)
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean((e - e.mean()) ** 2))) if e.size else math.nan
