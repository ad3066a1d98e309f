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
  0.76 ns after ten rounds at L = 1000 against a claimed 0.13 ns). Cost: two dense
  2N × 2N inversions a round (≈ 1 s at N = 1000 here).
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
from numpy.typing import ArrayLike, NDArray

from swarmloc.errors import ConfigError, describe

__all__ = [
    "SPEED_OF_LIGHT",
    "ClockEstimate",
    "ClockTracker",
    "correct_doppler",
    "correct_ranges",
    "gauge_free_rms",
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
    """

    t_s: float
    offsets_s: NDArray[np.float64]
    skews: NDArray[np.float64]
    offset_std_s: NDArray[np.float64]
    skew_std: NDArray[np.float64]
    pairs: int
    rejected: int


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
        if self.t_s is None:
            self.t_s = float(t_s)
            return
        dt = float(t_s) - self.t_s
        if dt < 0:
            raise ConfigError(f"ClockTracker.update t_s must not go backwards: last {self.t_s}, got {t_s}")
        n = self.nodes
        a = 1e3 * dt  # ns of offset per ppm of skew over dt seconds
        self.x = self.x @ np.array([[1.0, 0.0], [a, 1.0]])  # θ += a·s
        C = self.C
        tt, ts, ss = C[:n, :n], C[:n, n:], C[n:, n:]
        out = np.empty_like(C)
        out[:n, :n] = tt + a * (ts + ts.T) + a * a * ss
        out[:n, n:] = ts + a * ss
        out[n:, :n] = out[:n, n:].T
        out[n:, n:] = ss
        d = np.arange(n)
        out[d, d] += self.q_offset * dt + self.q_skew * a * a * dt / 3
        out[d, n + d] += self.q_skew * a * dt / 2
        out[n + d, d] += self.q_skew * a * dt / 2
        out[n + d, n + d] += self.q_skew * dt
        self.C = out
        self.t_s = float(t_s)

    def update(
        self, t_s: float, ranges: ArrayLike, slot_s: ArrayLike, sigma: float | ArrayLike
    ) -> ClockEstimate:
        """One round: predict every node to ``t_s``, solve with the round's two-way pairs.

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
        keep = np.isfinite(y) & (s > 0)
        rejected = 0
        for _ in range(2):
            x, C = self._solve(n, i[keep], j[keep], y[keep], mid[keep], s[keep])
            r = (y - (x[i, 0] - x[j, 0]) - (x[i, 1] - x[j, 1]) * mid) / np.where(s > 0, s, 1.0)
            new = keep & (np.abs(r) <= self.gate)
            if new.sum() == keep.sum():
                break
            rejected = int(keep.sum() - new.sum())
            keep = new
        self.x, self.C = x, C
        seen = np.zeros(n, dtype=bool)
        seen[i[keep]] = seen[j[keep]] = True
        var = self._gauge_free_variances(C, seen)
        self.estimate = ClockEstimate(
            t_s=float(t_s),
            offsets_s=x[:, 0] * _NS,
            skews=x[:, 1] * _PPM,
            offset_std_s=np.sqrt(var[:n]) * _NS,
            skew_std=np.sqrt(var[n:]) * _PPM,
            pairs=int(keep.sum()),
            rejected=rejected,
        )
        return self.estimate

    @staticmethod
    def _gauge_free_variances(C: np.ndarray, seen: np.ndarray) -> np.ndarray:
        """diag(J C Jᵀ): the variances of every θ and s minus their mean over ``seen``."""
        n = seen.size
        out = np.empty(2 * n)
        for blk in (slice(0, n), slice(n, 2 * n)):
            sub = C[blk, blk]
            if seen.any():
                g = seen / seen.sum()
                cg = sub @ g
                out[blk] = np.diag(sub) - 2 * cg + g @ cg
            else:
                out[blk] = np.diag(sub)
        return out

    def _solve(
        self, n: int, i: np.ndarray, j: np.ndarray, y: np.ndarray, mid: np.ndarray, s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Joint WLS over all n nodes: the joint prior + the pairs, mean zero over the
        measured nodes. Unknowns [θ (n); s (n)]. Returns the state and its covariance."""
        seen = np.zeros(n, dtype=bool)
        seen[i] = seen[j] = True
        if not seen.any():
            return self.x.copy(), self.C.copy()
        x0 = self.x - self.x[seen].mean(axis=0)  # the prior in this round's gauge
        prior = np.concatenate([x0[:, 0], x0[:, 1]])
        lam = np.linalg.inv(self.C)
        eta = lam @ prior
        # pairs: row with +1 at θ_i, −1 at θ_j, +mid at s_i, −mid at s_j
        w = 1.0 / s**2
        cols = np.stack([i, j, n + i, n + j], axis=1)
        vals = np.stack([np.ones_like(mid), -np.ones_like(mid), mid, -mid], axis=1)
        for a in range(4):
            np.add.at(eta, cols[:, a], w * vals[:, a] * y)
            for b in range(4):
                np.add.at(lam, (cols[:, a], cols[:, b]), w * vals[:, a] * vals[:, b])
        # gauge: mean zero over the measured nodes, θ and s alike (the common mode is not
        # observable); the penalty makes it hard, the kept covariance stays invertible
        m = int(seen.sum())
        g = np.zeros((2, 2 * n))
        g[0, :n][seen] = g[1, n:][seen] = 1.0 / m
        lam += float(np.max(np.diag(lam))) * m * (g.T @ g)
        C = np.linalg.inv(lam)
        C = 0.5 * (C + C.T)
        sol = C @ eta
        sol[:n] -= sol[:n][seen].mean()
        sol[n:] -= sol[n:][seen].mean()
        return np.stack([sol[:n], sol[n:]], axis=1), C

    def correct(self, ranges: ArrayLike, slot_s: ArrayLike) -> NDArray[np.float64]:
        """:func:`correct_ranges` with the last estimate (ranges unchanged before any)."""
        if self.estimate is None:
            return np.array(ranges, dtype=np.float64)
        e = self.estimate
        n = np.asarray(ranges).shape[0]
        return correct_ranges(ranges, slot_s, e.offsets_s[:n], e.skews[:n])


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
    at_tx = th[:, None] + s[:, None] * t[None, :]
    bias = SPEED_OF_LIGHT * (at_tx - np.diag(at_tx)[None, :])
    seen = np.isfinite(d)
    np.fill_diagonal(seen, False)
    d[seen] = np.maximum(d[seen] - bias[seen], 0.0)
    return d


def correct_doppler(doppler_hz: ArrayLike, skews: ArrayLike, carrier_hz: float) -> NDArray[np.float64]:
    """The Doppler ``[rx, tx]`` without the carrier offset f_c·(s_tx − s_rx) of the clocks."""
    nu = np.array(doppler_hz, dtype=np.float64)
    s = np.asarray(skews, dtype=np.float64)
    return nu - float(carrier_hz) * (s[None, :] - s[:, None])


def gauge_free_rms(estimate: ArrayLike, truth: ArrayLike) -> float:
    """RMS of estimate − truth after removing their mean difference (the unobservable gauge)."""
    e = np.asarray(estimate, dtype=np.float64) - np.asarray(truth, dtype=np.float64)
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean((e - e.mean()) ** 2))) if e.size else math.nan
