"""Warm localization: this round's ranges fitted from the tracks' prediction (issue 18).

The cold path (:func:`localization.localize`) builds a map from nothing every round:
seconds at L = 1000. A station that tracks every UAV already knows where the swarm
should be. :func:`warm_localize` starts there:

1. **Start.** The prediction (the tracks' frame). A predicted UAV most of whose links
   contradict the prediction far beyond its spread is taken out first (a track that
   followed a bad map node): fitted from there it could hold the fit in a local minimum.
2. **Fit.** The same objective as the cold refinement (:mod:`localization.refine`):
   with ``loss="huber"`` a Huber fit, the links beyond ``OUTLIER_Z`` σ trimmed (never
   leaving a UAV under ``MIN_INLIER_DEGREE`` links), then the Gaussian ML fit on the
   rest (trimmed links that fit it are taken back); with ``loss="linear"`` the Gaussian
   fit on every link. A small fit with many links a UAV (mean leverage at most
   ``GAUSSIAN_FIRST_LEVERAGE``) fits the Gaussian first: where every link's leverage
   says the Huber stage would trim none (:func:`_huber_would_trim`), that stage's end,
   the Gaussian fit from its point, is the minimum already found — 3 steps instead of 5
   at L = 50; elsewhere the Huber stage runs as above, from the prediction. Solved by
   Gauss–Newton steps, each by conjugate gradients on JᵀWJ
   (3 × 3 blocks per link, scipy.sparse) preconditioned with a factor of the normal
   matrix at the start — banded Cholesky (LAPACK, in single precision: it only
   preconditions) with the UAVs in reverse Cuthill–McKee order, SuperLU where the band
   is wide: one factorization a fit, or the last round's (the same UAVs,
   ``FACTOR_MAX_USES``), 3–4 steps from starts 0.3–3 m off at L = 1000 (measured);
   where they do not converge, the cold refinement's damped LM
   (:func:`localization.refine.lm_direct`) from there. Below ``DENSE_LM_VARS`` unknowns
   each step is exact instead (the dense normal matrix's lower triangle, LAPACK
   ``potrf``). The gauge (rigid motions, no curvature) gets a floor of 1e-6 of the mean
   curvature in the factor and is projected out of its input and output: the map stays
   in the prediction's frame, and since nothing pulls towards the prediction the result
   is the ranges' map — no fusion with the prior (the tracker fuses it later, once).
3. **Residual test.** The fit must explain the ranges: the χ² test of the cold path
   (:func:`localization.refine.fit_is_plausible`) on the kept links, at most
   ``MAX_OUTLIER_FRACTION`` of the links trimmed, and per UAV its links' χ² within
   the ``PER_UAV_QUANTILE`` upper quantile of χ²(its degree), and no more than a quarter
   of its links beyond ``OUTLIER_Z`` robust σ. A UAV that fails is taken out; it, the
   UAVs without a prediction (new, or back after their track was dropped) and those
   taken out at the start are trilaterated onto the fitted map
   (:func:`localization.sync.place_leftovers`, decisive: a UAV whose mirror fits as well
   stays unplaced) and everything is fitted again. More than ``MAX_REPLACED`` (or
   ``REPLACED_FRACTION``) such UAVs, a misfit in the last fit, a failed χ² test or no
   convergence: :class:`WarmFallback` with the reason, and the caller runs the cold path.
4. **Verdict** (the contract of :class:`~localization.pipeline.LocalizationResult`):
   *uniqueness* — a trilateration growth from a 4-clique over the kept links
   (sufficient for generic global rigidity: a UAV on 4 links into a globally rigid body
   has one position; 1–2 ms at L = 1000); where it does not cover every fitted UAV, the
   full test (:func:`localization.rigidity.rigid_components` +
   :func:`localization.uniqueness.uniqueness`) runs, every such round — a k-nearest
   swarm's links change ~4 % a round, so an analysis of an earlier graph never holds
   exactly. *Mirrors* — :func:`localization.verify.mirror_test`, judged on the robust
   residual scale as in :func:`localization.verify.check_solution`, repeated for the UAVs
   that lost a link since their last test (an added link lowers the Δχ² by its own
   residual at most; a removed one can take all of it), whose last Δχ² was under
   ``MIRROR_SAFE`` × ``DECISIVE_CHI2``, and for every UAV at least every ``MIRROR_EVERY``
   rounds; the others keep their last Δχ². Then the unplaced UAVs whose links contradict
   the map (:func:`localization.sync.contradicted`) take their neighbours out.
   *Covariance* (``position_std_m``) — the Fisher information at the fit
   (:func:`localization.crlb.position_covariance`, banded above 250 UAVs: 0.15–0.3 s at
   L = 1000), recomputed when a UAV became localized that the cached one had not, the
   cached gauge holds more than ``COV_GAUGE_SLACK`` more UAVs, the links changed by more
   than ``COV_MAX_CHURN`` (symmetric difference over this round's), it is
   ``COV_MAX_AGE`` rounds old, or below ``COV_ALWAYS_BELOW`` localized UAVs (the dense
   route costs a few ms); otherwise the cached blocks rotated into this map's frame
   (Σ' = R Σ Rᵀ, R from the rigid fit of the two maps on the localized UAVs). Measured on
   a moving L = 1000 k-nearest swarm: a 5-round-old covariance's RMS std within 2.2 % of
   the fresh one, per UAV within 0.91–1.09 (5–95 %). A computed covariance of a
   Gaussian-first fit (step 2) comes from that fit's own last factor, inverted
   (:func:`localization.crlb.regularized_inverse_covariance`: the floor taken out to first
   order, within ~3e-6 of the exact blocks) — the leverage test needed the inverse anyway.
   With a :class:`CovarianceService`
   (the station's worker process) the recompute runs beside the round, which goes on with
   the cached one (:class:`WarmCache`). The UAVs whose std exceeds
   ``WEAK_STD_FRACTION`` of their link lengths are not localized, as on the cold path.

The anchored (NED) path is not warm yet: with anchors the station stays cold.
"""

from __future__ import annotations

import inspect
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import reverse_cuthill_mckee
from scipy.special import chdtri

from swarmloc.errors import ConfigError, GeometryError, SwarmlocError

from .crlb import (
    block_slots,
    gauge_basis,
    gauge_free_inverse,
    link_position_covariance,
    regularized_inverse_covariance,
)
from .options import LocalizeOptions
from .pipeline import LocalizationResult
from .procrustes import rigid_fit
from .ranges import as_range_matrix
from .refine import (
    DENSE_LM_VARS,
    MIN_INLIER_DEGREE,
    OUTLIER_Z,
    fit_is_plausible,
    lm_direct,
    residual_scale,
)
from .rigidity import rigid_components
from .sync import contradicted, place_leftovers
from .uniqueness import uniqueness
from .verify import (
    DECISIVE_CHI2,
    MAX_OUTLIER_FRACTION,
    WEAK_STD_FRACTION,
    held_by_own_links,
    mirror_test,
)

__all__ = ["CovarianceService", "WarmCache", "WarmFallback", "link_covariance", "warm_localize"]

MAX_STEPS = 10
"""Gauss–Newton steps per stage at most (a good start converges in 2–4)."""
CG_ITER = 30
CG_RTOL = 1e-2
"""Conjugate-gradient iterations per Gauss–Newton step at most, and their relative tolerance."""
_CG_TOL = "rtol" if "rtol" in inspect.signature(scipy.sparse.linalg.cg).parameters else "tol"  # scipy < 1.12: tol
ATTEMPTS = 3
"""Fits per round at most: the predicted UAVs; again with the new and re-placed ones; a
last one to confirm them (misfits there: a fold)."""
LM_STEPS = 50
"""Damped LM steps at most where the chord steps did not converge (the cold refinement's)."""
HUBER_STEPS = 3
HUBER_TOL = 0.05
"""The Huber stage only has to find the outliers: at most this many steps, or until no
UAV moves by more than this fraction of the median σ (its IRLS converges slowly on a
fixed factor)."""
TRIM_MARGIN = 0.5
"""A small fit's Huber stage is skipped when, at the Gaussian fit, every link's predicted
Huber residual (from its leverage, :func:`_huber_would_trim`) is this many σ inside
``OUTLIER_Z``: that stage would trim nothing, and the Gaussian fit from its point is the
one already found. Measured on 1188 fits of captured warm rounds (L = 50 all pairs and
L = 100 ten nearest) with 1–3 links made outliers of 3–50 σ: the same links trimmed as
by the Huber stage in every one (with 0: 7 differ)."""
GAUSSIAN_FIRST_LEVERAGE = 0.25
"""…and only where the links' mean leverage (3L − 6)/links is at most this: with fewer
links a UAV, leverages near 0.5 inflate the predicted residuals of ordinary links, the
test fails in a third of clean rounds (L = 100, 12 links a UAV) and each of those pays
for both fits (measured: 5 % slower than the Huber stage always)."""
STEP_TOL = 1e-3
"""Converged when no UAV moves by more than this fraction of the median link σ."""
PER_UAV_QUANTILE = 1e-4
"""A UAV misfits when its links' χ² exceeds this upper quantile of χ²(its degree)."""
MAX_REPLACED = 5
REPLACED_FRACTION = 0.02
"""More misfitting UAVs than max(``MAX_REPLACED``, this fraction of the fitted ones): a fold."""
MIRROR_SAFE = 10.0
MIRROR_EVERY = 5
"""A UAV's mirror test is repeated when it lost a link, its last Δχ² was under
``MIRROR_SAFE`` × ``DECISIVE_CHI2``, or every ``MIRROR_EVERY`` rounds (by id, in turn)."""
COV_MAX_AGE = 5
"""Rounds a cached covariance is reused at most."""
COV_MAX_CHURN = 0.5
"""Fraction of links changed since the cached covariance beyond which it is recomputed."""
COV_MAX_SIGMA_CHANGE = 0.1
"""Relative change of the links' median σ since the cached covariance beyond which it is
recomputed: the first rounds' σ is widened for the motion not yet tracked (issue 17), a
covariance seeded there is ~30 % too wide once the tracks have velocities (measured,
swarm-1000)."""
COV_GAUGE_SLACK = 0.01
"""A cached covariance whose gauge held up to this fraction more UAVs is still reused."""
COV_ALWAYS_BELOW = 250
"""Below this many localized UAVs the covariance is recomputed every round (dense, cheap)."""
COV_BESIDE_AGE = 3
COV_STALE_AGE = 8
"""With a :class:`CovarianceService` (``WarmCache.background``): from ``COV_BESIDE_AGE``
rounds on the recompute runs beside the caller — it lands 1–2 rounds later, by about
``COV_MAX_AGE`` as inline — and the cached covariance is used until it is in, up to
``COV_STALE_AGE`` rounds; an older one is computed inline. Measured on swarm-1000 (the
cached one rotated into each round's frame, against a fresh one): RMS std 0.8 % low
after 1 round, 2.7 % after 5, 4.3 % after 7 (per UAV 5–95 %: 0.90–1.02 at 7)."""
FACTOR_MAX_USES = 1
FACTOR_MAX_SOLVES = 8.0
"""A normal-matrix factor serves the next round's fit of the same UAVs as its
preconditioner (their links and positions change a few % a round): at most this many
times, and only while its last fit took at most ``FACTOR_MAX_SOLVES`` preconditioner
solves per Gauss–Newton step. At L = 1000 (swarm-1000, CPU, loaded machine) a fresh
factor takes 2–3 solves a step, one a round old ~4.5 (the fit 15 % cheaper: no ~35 ms
factorization), two rounds old ~7 (no cheaper than a fresh one): every other round
factors anew."""
BAND_FRACTION = 0.25
"""The normal matrix is factored in band storage when its half-bandwidth (UAVs in reverse
Cuthill–McKee order) is at most this fraction of its order; a wider one by SuperLU."""
_FLOOR = 1e-6
"""Diagonal floor of the normal matrix, relative to its mean curvature (holds the gauge)."""


class WarmFallback(SwarmlocError):
    """The warm fit does not explain the ranges: run the cold path. ``str()`` is why."""


class CovarianceService(Protocol):
    """Computes :func:`link_covariance` beside the caller, one at a time
    (:class:`swarmapp.station.covariance.CovarianceWorker`: a worker process)."""

    @property
    def busy(self) -> bool:
        """A covariance is being computed."""

    @property
    def failed(self) -> bool:
        """The service cannot compute (no worker, or it broke): compute inline."""

    def submit(
        self, positions: NDArray[np.float64], i: NDArray[np.intp], j: NDArray[np.intp], s: NDArray[np.float64],
        gauge: NDArray[np.bool_],
    ) -> bool:
        """Start ``link_covariance(positions, i, j, s, gauge)``; False if it could not."""

    def harvest(self) -> NDArray[np.float64] | None:
        """The finished (L, 3, 3) covariance, once; None while it runs (or none is)."""


@dataclass
class _Pending:
    """What a covariance computed beside the round was submitted with (its round's map)."""

    positions: NDArray[np.float64]
    gauge: NDArray[np.bool_]
    links: NDArray[np.int64]
    i: NDArray[np.intp]
    j: NDArray[np.intp]
    round: int
    sigma: float


@dataclass
class WarmCache:
    """What one warm round hands the next: the covariance last computed, the map, the
    localized set (its gauge) and the links it was computed on, and the UAVs its weak-std
    rule took out (``soft``: those the Fisher information does not determine); each UAV's
    last mirror-test Δχ² and the links it was tested on. Counters: covariance
    ``computed`` / ``reused`` (``computed_beside`` of the computed ones by ``background``),
    UAVs ``mirror_tested``, normal-matrix ``factors`` (``factor``: the last one, which the
    next fits of the same UAVs use as their preconditioner, ``FACTOR_MAX_USES``).

    ``background`` (optional): a :class:`CovarianceService`. A recompute due by age
    (``COV_BESIDE_AGE``) or σ is then run by it while the round uses the cached covariance
    (up to ``COV_STALE_AGE`` rounds old), and a UAV localized for the first time since the cached one is not
    localized until its block is in (one to two rounds): the round never waits for the
    banded Fisher route (0.3–0.6 s at L = 1000)."""

    positions: NDArray[np.float64] | None = None
    cov: NDArray[np.float64] | None = None
    gauge: NDArray[np.bool_] | None = None
    weak: NDArray[np.bool_] | None = None
    soft: NDArray[np.bool_] | None = None
    sigma: float = float("nan")
    background: CovarianceService | None = None
    pending: _Pending | None = None
    computed_beside: int = 0
    factor: _Precond | None = None
    factors: int = 0
    links: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    age: int = 0
    reused: int = 0
    computed: int = 0
    mirror_gap: NDArray[np.float64] | None = None
    mirror_keys: NDArray[np.int64] | None = None
    rounds: int = 0
    mirror_tested: int = 0

    def seed(self, result: LocalizationResult, ranges: ArrayLike, range_sigma: float | ArrayLike = 1.0) -> None:
        """Start from a cold round's map (the station's first rounds, a fallback): its
        covariance is what the next warm round reuses, rotated into its frame, under the
        same rules as a warm round's own (a newly localized UAV, churn, age) — instead of
        computing it again one round later (0.3–0.7 s at L = 1000). ``range_sigma`` as the
        round was localized with (the links' median σ is kept: ``COV_MAX_SIGMA_CHANGE``)."""
        loc = np.asarray(result.localized, dtype=bool)
        cov = result.position_cov
        if loc.sum() < 4 or cov is None or not np.isfinite(cov[loc]).all():
            return
        n = loc.size
        d = np.asarray(ranges, dtype=np.float64)
        placed = np.isfinite(result.positions[:, 0])
        both = (np.isfinite(d) | np.isfinite(d.T)) & placed[:, None] & placed[None, :]
        a, b = np.nonzero(np.triu(both, k=1))
        self.positions, self.cov, self.gauge = result.positions.copy(), cov.copy(), loc.copy()
        self.weak = np.zeros(n, dtype=bool)  # the cold path's weak UAVs are not localized already
        self.soft = np.zeros(n, dtype=bool)
        self.links, self.age = np.sort(a.astype(np.int64) * n + b), 0
        lk = _Links(d, range_sigma)
        self.sigma = float(np.median(_placed_links(lk, result.positions)[2]))
        self.pending = None  # a covariance still computed beside is of an older map: dropped
        self.factor = None  # nor does an earlier warm round's factor serve after a cold one


@dataclass
class _Fit:
    x: NDArray[np.float64]
    keep: NDArray[np.bool_]
    z: NDArray[np.float64]
    steps: int
    # a Gaussian-first fit's (nothing trimmed: every link of every fitted UAV), else None
    inverse: _NormalInverse | None = None


def _unique(keys: NDArray[np.int64]) -> NDArray[np.int64]:
    """``np.unique`` of integer keys by one sort: numpy 2.4's hash-based unique takes
    ~5 ms on a round's 27 000 directed link keys, a sort 0.8 ms (measured)."""
    k = np.sort(keys)
    return k[np.concatenate([[True], k[1:] != k[:-1]])] if k.size else k


class _Links:
    """One round's links, each once (``i < j``), symmetrized as :func:`as_range_matrix` and
    :func:`symmetrized_sigma` do, from the directed (L, L) matrix without its dense copies
    (those cost ~40 ms at L = 1000, measured); the dense ones built only when needed
    (trilateration, contradiction test, covariance)."""

    def __init__(self, ranges: ArrayLike, sigma: float | ArrayLike) -> None:
        raw = np.asarray(ranges, dtype=np.float64) if isinstance(ranges, np.ndarray) else None
        n = raw.shape[0] if raw is not None and raw.ndim == 2 else 0
        # one pass each over the (L, L) matrices: a NaN makes min() NaN, and every
        # comparison with NaN is False (three passes each at L = 1000 cost ~3 ms, measured)
        if (
            raw is None or raw.ndim != 2 or raw.shape != (n, n) or n < 4 or not raw.min() >= 0
            or (np.diagonal(raw) != 0).any()
        ):
            as_range_matrix(ranges)  # its precise error for the malformed matrix
            raw = np.asarray(ranges, dtype=np.float64)
            n = raw.shape[0]
        sig = np.asarray(sigma, dtype=np.float64)
        if sig.ndim == 2 and sig.shape != raw.shape:
            raise ConfigError(f"range_sigma must be a float or an {raw.shape} array; got shape {sig.shape}")
        if sig.ndim not in (0, 2) or not (sig.min() > 0 and sig.max() < np.inf):
            raise ConfigError(f"range_sigma must be finite metres > 0; got shape {sig.shape}")
        self.raw, self.sigma, self.n = raw, sig, n
        fi, fj = np.nonzero(np.isfinite(raw))
        off = fi != fj
        key = _unique(np.minimum(fi[off], fj[off]).astype(np.int64) * n + np.maximum(fi[off], fj[off]))
        self.i, self.j = (key // n).astype(np.intp), (key % n).astype(np.intp)
        dij, dji = raw[self.i, self.j], raw[self.j, self.i]
        fwd, bwd = np.isfinite(dij), np.isfinite(dji)
        self.r = np.where(fwd & bwd, 0.5 * (dij + dji), np.where(fwd, dij, dji))
        if sig.ndim == 0:
            sij = sji = np.full(key.size, float(sig))
        else:
            sij, sji = sig[self.i, self.j], sig[self.j, self.i]
        two = fwd & bwd & (dij != dji)  # an exactly equal pair is one measurement written twice
        self.s = np.where(two, 0.5 * np.sqrt(sij**2 + sji**2), np.where(fwd, sij, sji))
        self.degree = np.bincount(self.i, minlength=n) + np.bincount(self.j, minlength=n)
        self._dense: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None

    def dense(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The symmetric (L, L) ranges (``inf`` = none) and their σ."""
        if self._dense is None:
            d = np.full((self.n, self.n), np.inf)
            sig = np.ones((self.n, self.n))
            d[self.i, self.j] = d[self.j, self.i] = self.r
            sig[self.i, self.j] = sig[self.j, self.i] = self.s
            np.fill_diagonal(d, 0.0)
            self._dense = (d, sig)
        return self._dense


def _edges(
    gi: NDArray[np.intp], gj: NDArray[np.intp], nodes: NDArray[np.intp], n: int
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.bool_]]:
    """The round's links (``gi < gj``, L-indices) among ``nodes``, as indices into ``nodes``,
    and which of the round's links they are."""
    local = np.full(n, -1)
    local[nodes] = np.arange(nodes.size)
    a, b = local[gi], local[gj]
    use = (a >= 0) & (b >= 0)
    return a[use], b[use], use


def _normal_factor(x: NDArray[np.float64], i: NDArray[np.intp], j: NDArray[np.intp], inv: NDArray[np.float64]) -> tuple:
    """A factor of JᵀJ + floor at x (a marker for a small problem), and the orthonormal
    gauge basis at x (the normal matrix's null space; None for a small problem, whose
    exact steps need none).

    Banded Cholesky (:class:`_BandFactor`) when the UAVs in reverse Cuthill–McKee order
    give a narrow band (a swarm's local graph); SuperLU for a wide one."""
    n = x.shape[0]
    # the mean curvature: each link adds |∂r/∂p|² = 1/σ² at both of its ends
    floor = _FLOOR * max(2.0 * float((inv**2).sum()) / (3 * n), 1e-300)
    if 3 * n <= DENSE_LM_VARS:  # small: dense exact steps are cheaper than a sparse LU and CG
        return _DenseFactor(floor), None
    diff = x[i] - x[j]
    g = diff / np.maximum(np.linalg.norm(diff, axis=1), 1e-12)[:, None] * inv[:, None]
    basis = gauge_basis(x)
    band = _BandFactor.build(n, i, j, g, floor)
    if band is not None:
        return _Precond(band, basis, floor / _FLOOR, np.zeros(0, dtype=np.intp)), basis
    m = i.size
    cols = np.concatenate([3 * i[:, None] + np.arange(3), 3 * j[:, None] + np.arange(3)], axis=1).ravel()
    jac = scipy.sparse.csr_matrix((np.concatenate([g, -g], axis=1).ravel(), cols, np.arange(0, 6 * m + 1, 6)), shape=(m, 3 * n))
    h = (jac.T @ jac).tocsc() + scipy.sparse.diags(np.full(3 * n, floor))
    lu = scipy.sparse.linalg.splu(h.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
    return _Precond(lu, basis, floor / _FLOOR, np.zeros(0, dtype=np.intp)), basis


class _BandFactor:
    """Cholesky factor of JᵀJ + floor in band storage (LAPACK ``pbtrf``), the UAVs in
    reverse Cuthill–McKee order (:func:`scipy.sparse.csgraph.reverse_cuthill_mckee`).

    A swarm's range graph is local: at L = 1000 (swarm-1000, 13 500 links) the half-band
    is ~450 of 3000 coordinates and the factor costs ~30 ms, a solve ~1 ms — SuperLU's
    LU of the same matrix (minimum degree on AᵀA + A) ~55 ms and ~1.6 ms (measured).

    The factor is in single precision (``spbtrf``; double where that one is not positive
    definite): it only preconditions conjugate gradients on the exact (double) normal
    operator, so its round-off changes neither the minimum nor — measured on swarm-1000
    rounds — the number of solves a step (3.04 both), and it costs ~19 ms instead of ~32,
    its solves ~25 % less (half the memory traffic). Its round-off in the gauge directions
    is projected out of every solve (:meth:`_Precond.operator`)."""

    def __init__(self, cb: NDArray[np.float64], dof: NDArray[np.intp]) -> None:
        self.cb, self.dof = cb, dof  # the band factor; dof[k] = the coordinate at band row k

    @classmethod
    def build(
        cls, n: int, i: NDArray[np.intp], j: NDArray[np.intp], g: NDArray[np.float64], floor: float
    ) -> _BandFactor | None:
        """The factor of Σ_links g gᵀ at (ii), (jj), −g gᵀ at (ij), plus ``floor`` on the
        diagonal; None when the band is wider than ``BAND_FRACTION`` of the order (or the
        matrix is not positive definite: the caller factors it otherwise)."""
        adj = scipy.sparse.coo_matrix((np.ones(i.size), (i, j)), shape=(n, n)).tocsr()
        order = reverse_cuthill_mckee((adj + adj.T).tocsr(), symmetric_mode=True)
        rank = np.empty(n, dtype=np.intp)
        rank[order] = np.arange(n)
        lo, hi = np.minimum(rank[i], rank[j]), np.maximum(rank[i], rank[j])
        size = 3 * n
        bw = 3 * int((hi - lo).max(initial=0)) + 2
        if bw > BAND_FRACTION * size:
            return None
        blk = (g[:, :, None] * g[:, None, :]).reshape(-1, 9)  # g gᵀ, row-major (a, b)
        a, b = np.divmod(np.arange(9), 3)
        low = np.flatnonzero(a >= b)
        # band storage ab[r − c, c] of the lower triangle, filled in single precision
        # (the factor's, below) without a float64 band of (b + 1)·3L (~11 MB at L = 1000):
        # each link's off-diagonal block −g gᵀ at (hi, lo) written once (the links are
        # unique, so no two share a place), the diagonal blocks summed per node (a
        # bincount over 9·L) and their lower triangles written at 3·node + (a, b)
        rows = (3 * (hi - lo)[:, None] + (a - b)) * size + 3 * lo[:, None] + b
        node_blk = np.bincount(
            (np.concatenate([lo, hi])[:, None] * 9 + np.arange(9)).ravel(), np.concatenate([blk, blk]).ravel(), 9 * n
        ).reshape(n, 9)
        node_blk[:, [0, 4, 8]] += floor
        diag = 3 * np.arange(n)[:, None] + ((a - b) * size + b)[low]
        for dtype in (np.float32, np.float64):  # single precision first; where it is not positive definite, double
            ab = np.zeros((bw + 1) * size, dtype=dtype)
            ab[rows.ravel()] = -blk.ravel()
            ab[diag.ravel()] = node_blk[:, low].ravel()
            try:
                cb = scipy.linalg.cholesky_banded(
                    ab.reshape(bw + 1, size), lower=True, overwrite_ab=True, check_finite=False
                )
            except np.linalg.LinAlgError:
                continue
            return cls(cb, (3 * order[:, None] + np.arange(3)).ravel())
        return None

    def solve(self, v: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.empty_like(v)
        rhs = v[self.dof].astype(self.cb.dtype)
        out[self.dof] = scipy.linalg.cho_solve_banded((self.cb, True), rhs, check_finite=False)
        return out


@dataclass(frozen=True)
class _DenseFactor:
    """A small problem's marker in place of the factor: its steps are exact Gauss–Newton
    steps, the dense normal matrix (plus ``floor``) factored by Cholesky each step."""

    floor: float


def _cholesky(lower: NDArray[np.float64]) -> NDArray[np.float64]:
    """The upper Cholesky factor U (UᵀU = A) of A symmetric positive definite given by its
    lower triangle (the upper one is not read): LAPACK ``potrf`` directly, without
    :func:`scipy.linalg.cho_factor`'s checks and copies (a small fit's step: ~50 µs of its
    ~200 at 150 unknowns, measured). Raises LinAlgError when A is not positive definite."""
    # the transpose is Fortran-ordered (no copy); its upper triangle is ``lower``'s lower one
    c, info = scipy.linalg.lapack.dpotrf(lower.T, lower=0, clean=0, overwrite_a=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"the normal matrix is not positive definite (potrf info {info})")
    return c


def _cholesky_solve(c: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """x = A⁻¹ b from :func:`_cholesky`'s factor of A (LAPACK ``potrs``)."""
    x, info = scipy.linalg.lapack.dpotrs(c, b, lower=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"potrs failed (info {info})")
    return x


@dataclass
class _Precond:
    """A factor of JᵀJ + floor (``solver``: :class:`_BandFactor` or SuperLU) at its own
    point, the orthonormal gauge basis there, and its mean curvature; ``nodes`` are the
    fitted UAVs (L-indices) it was built for, ``uses`` the fits it served since, and
    ``solves`` / ``steps`` its last fit's preconditioner solves and Gauss–Newton steps."""

    solver: object
    basis: NDArray[np.float64]
    curvature: float
    nodes: NDArray[np.intp]
    uses: int = 0
    solves: int = 0
    steps: int = 0
    built: int = -1  # the cache's round count when it was factored (that round's attempts share it)

    def operator(self, basis: NDArray[np.float64]) -> scipy.sparse.linalg.LinearOperator:
        """The preconditioner for JᵀWJ at a point whose gauge basis is ``basis``.

        The factor's null space is the rigid motions at its own point: a vector's part
        along them would come back amplified by 1/floor, so it is taken out first and
        scaled by the mean curvature instead, (JᵀJ + c N₀N₀ᵀ)⁻¹; at another point (a
        factor of an earlier round) input and output are then projected onto that
        point's non-rigid motions: symmetric, positive definite there (what CG needs)."""
        n0, c = self.basis, self.curvature
        same = basis is n0

        def solve(v: NDArray[np.float64]) -> NDArray[np.float64]:
            self.solves += 1
            if same:  # output projected too: a float32 factor's round-off would move the frame
                out = self.solver.solve(v - n0 @ (n0.T @ v))
                return out - n0 @ (n0.T @ out)
            v = v - basis @ (basis.T @ v)
            g = n0.T @ v
            out = self.solver.solve(v - n0 @ g) + n0 @ g / c
            return out - basis @ (basis.T @ out)

        size = n0.shape[0]
        return scipy.sparse.linalg.LinearOperator((size, size), matvec=solve, dtype=np.float64)


def _gauss_newton(
    x: NDArray[np.float64], i: NDArray[np.intp], j: NDArray[np.intp], r: NDArray[np.float64], s: NDArray[np.float64],
    keep: NDArray[np.bool_], factor: tuple, huber: float | None, tol: float, max_steps: int = MAX_STEPS,
    factor_out: list | None = None,
) -> tuple[NDArray[np.float64], int, bool]:
    """Gauss–Newton steps on the kept links, each solved by conjugate gradients
    (scipy.sparse.linalg.cg) on JᵀWJ at the current point, preconditioned by the start's
    factor (:class:`_Precond`): a few CG iterations a step. ``huber`` = Huber scale in σ
    (IRLS weights W), None = Gaussian (W = I). Returns x, steps, converged; a small
    problem's last Cholesky factor of JᵀWJ + floor and the point it was made at are left
    in ``factor_out`` (a list)."""
    n = x.shape[0]
    lu, basis = factor
    ik, jk, rk, inv = i[keep], j[keep], r[keep], 1.0 / s[keep]
    m = ik.size
    cols = np.concatenate([3 * ik[:, None] + np.arange(3), 3 * jk[:, None] + np.arange(3)], axis=1).ravel()
    indptr = np.arange(0, 6 * m + 1, 6)
    small = isinstance(lu, _DenseFactor)  # a few hundred unknowns: exact steps, dense
    precond = None if small else lu.operator(basis)
    ones = np.ones(m)  # the Gaussian weights (never written)
    if not small:
        # J and Jᵀ keep their sparsity pattern through the steps: built once, their values
        # written in place each step (Jᵀ's through the permutation the transpose makes) —
        # a CSR transpose per step cost ~0.7 ms at 13 500 links, its matvecs as CSC 3 × (measured)
        jac = scipy.sparse.csr_matrix((np.arange(1.0, 6 * m + 1), cols, indptr), shape=(m, 3 * n))
        jt = jac.T.tocsr()
        to_jt = jt.data.astype(np.intp) - 1

    def evaluate(p: NDArray[np.float64]) -> tuple[float, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        diff = p[ik] - p[jk]
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))  # not linalg.norm: ~half the time at 1000 links
        np.maximum(dist, 1e-12, out=dist)
        z = (dist - rk) * inv
        if huber is None:
            w, cost = ones, 0.5 * float(z @ z)
        else:
            a = np.abs(z)
            w = np.minimum(1.0, huber / np.maximum(a, 1e-300))
            cost = 0.5 * float(np.where(a <= huber, z * z, 2 * huber * a - huber**2).sum())
        diff /= dist[:, None]
        return cost, z, w, diff

    if small:
        # the dense (3n)² normal matrix, its lower triangle only (LAPACK's Cholesky reads no
        # more; node p's coordinate a is 3p + a): each link's block (hi, lo) written where
        # it lands (a pair is one link: no two write the same entry), the diagonal blocks
        # summed over each node's links in a (n, 9) bincount and written whole — half the
        # work of one bincount over the (3n)² entries (measured at 1000 links)
        size = 3 * n
        off = block_slots(n, np.maximum(ik, jk), np.minimum(ik, jk))
        ends9 = (np.concatenate([ik, jk])[:, None] * 9 + np.arange(9)).ravel()
        dblk = block_slots(n, np.arange(n), np.arange(n))
        diag = np.arange(size) * (size + 1)
    cost, z, w, u = evaluate(x)
    for step_no in range(1, max_steps + 1):
        g = u * inv[:, None]
        if small:
            ge = (w * z)[:, None] * g  # Jᵀ W z, each link's ±ge at its two ends' coordinates
            grad = np.bincount(cols, np.concatenate([ge, -ge], axis=1).ravel(), size)
            blk = ((w * inv**2)[:, None, None] * u[:, :, None] * u[:, None, :]).reshape(m, 9)
            h = np.zeros(size * size)
            h[off] = -blk
            h[dblk] = np.bincount(ends9, np.concatenate([blk, blk]).ravel(), 9 * n).reshape(n, 9)
            h[diag] += lu.floor
            # the gradient is orthogonal to this point's rigid motions (JᵀWJ's null space here):
            # no projection (the start's basis would put a part of it there, 1/floor-amplified)
            chol = _cholesky(h.reshape(size, size))
            step = -_cholesky_solve(chol, grad)
            if factor_out is not None:
                factor_out[:] = [chol, x]  # the last only, and where it was made (each step's kept alive cost page faults: ~0.3 ms a step)
        else:
            vals = np.concatenate([g, -g], axis=1).ravel()
            jac.data[:] = vals
            jt.data[:] = vals[to_jt]
            grad = jt @ (w * z)
            normal = scipy.sparse.linalg.LinearOperator(
                (3 * n, 3 * n), matvec=lambda v, jac=jac, jt=jt, w=w: jt @ (w * (jac @ v)), dtype=np.float64
            )
            step, _ = scipy.sparse.linalg.cg(normal, -grad, M=precond, maxiter=CG_ITER, **{_CG_TOL: CG_RTOL})
        step = step.reshape(n, 3)
        if not small:
            lu.steps += 1
        if float(np.abs(step).max()) < tol:  # at the minimum: the cost change is round-off
            return x + step, step_no, True
        for _ in range(4):  # halve a step that does not decrease the cost
            trial = x + step
            c_t, z_t, w_t, u_t = evaluate(trial)
            if c_t <= cost:
                break
            step = 0.5 * step
        else:
            return x, step_no, False
        x, cost, z, w, u = trial, c_t, z_t, w_t, u_t
        if float(np.abs(step).max()) < tol:
            return x, step_no, True
    return x, max_steps, False


def _gaussian(
    x: NDArray[np.float64], i: NDArray[np.intp], j: NDArray[np.intp], r: NDArray[np.float64], s: NDArray[np.float64],
    keep: NDArray[np.bool_], lu: tuple, tol: float, steps: int,
) -> tuple[NDArray[np.float64], int, bool]:
    """The Gaussian fit on the kept links: chord steps on the start's factor; where they
    do not converge (a start far off: the factor no longer fits), the cold refinement's
    damped LM (:func:`localization.refine.lm_direct`, a factor per step) from there."""
    x, k, ok = _gauss_newton(x, i, j, r, s, keep, lu, None, tol)
    steps += k
    if ok:
        return x, steps, True
    x, _, nfev, status = lm_direct(x, i[keep], j[keep], r[keep], 1.0 / s[keep], max_iter=LM_STEPS)
    return x, steps + nfev, status == 1


def _factor(
    cache: WarmCache, nodes: NDArray[np.intp], x0: NDArray[np.float64], i: NDArray[np.intp],
    j: NDArray[np.intp], s: NDArray[np.float64],
) -> tuple:
    """The fit's preconditioner: the cached factor of the same UAVs while it serves
    (``FACTOR_MAX_USES`` later rounds, ``FACTOR_MAX_SOLVES``; a round's later attempts — a
    UAV placed again — share a factor made in that round), applied at x0's gauge; else a
    new one."""
    last = cache.factor
    this_round = last is not None and last.built == cache.rounds
    if (
        last is not None and (this_round or last.uses < FACTOR_MAX_USES) and np.array_equal(last.nodes, nodes)
        and last.solves <= FACTOR_MAX_SOLVES * max(last.steps, 1)
    ):
        last.uses += 0 if this_round else 1
        last.solves = last.steps = 0
        return last, gauge_basis(x0)
    factor = _normal_factor(x0, i, j, 1.0 / s)
    if isinstance(factor[0], _Precond):
        factor[0].nodes, factor[0].built = nodes.copy(), cache.rounds
        cache.factor = factor[0]
        cache.factors += 1
    return factor


def _fit(
    x0: NDArray[np.float64], i: NDArray[np.intp], j: NDArray[np.intp], r: NDArray[np.float64],
    s: NDArray[np.float64], opts: LocalizeOptions, factor: tuple,
) -> _Fit:
    """The cold refinement's objective from a warm start (see the module docstring, step 2);
    ``factor`` from :func:`_factor`."""
    tol = STEP_TOL * float(np.median(s))
    lu = factor
    keep = np.ones(i.size, dtype=bool)
    x, steps = x0, 0
    if opts.loss == "huber" and isinstance(lu[0], _DenseFactor) and (3 * len(x0) - 6) <= GAUSSIAN_FIRST_LEVERAGE * i.size:
        # small and many links a UAV: the Gaussian fit first; where the Huber stage would
        # trim nothing it is the fit (that stage, then the Gaussian fit from its point: 5
        # steps at L = 50, where this takes 3)
        last: list = []
        xg, steps, ok = _gauss_newton(x0, i, j, r, s, keep, lu, None, tol, factor_out=last)
        inverse = _NormalInverse.of(*last, lu[0].floor) if ok else None
        if inverse is not None and not _huber_would_trim(xg, i, j, r, s, inverse, opts.huber_scale):
            z = (np.linalg.norm(xg[i] - xg[j], axis=1) - r) / s
            return _Fit(x=xg, keep=keep, z=z, steps=steps, inverse=inverse)
    if opts.loss == "huber":
        x, k, _ = _gauss_newton(x, i, j, r, s, keep, lu, opts.huber_scale, HUBER_TOL * float(np.median(s)), HUBER_STEPS)
        steps += k
        z = np.abs((np.linalg.norm(x[i] - x[j], axis=1) - r) / s)
        degree = np.bincount(i, minlength=len(x)) + np.bincount(j, minlength=len(x))
        for e in np.argsort(-z):
            if z[e] <= OUTLIER_Z:
                break
            if degree[i[e]] > MIN_INLIER_DEGREE and degree[j[e]] > MIN_INLIER_DEGREE:
                keep[e] = False
                degree[i[e]] -= 1
                degree[j[e]] -= 1
    x, steps, ok = _gaussian(x, i, j, r, s, keep, lu, tol, steps)
    if ok and not keep.all():  # links trimmed on the looser Huber fit that fit now: back in
        z = np.abs((np.linalg.norm(x[i] - x[j], axis=1) - r) / s)
        back = ~keep & (z <= OUTLIER_Z)
        if back.any():
            keep |= back
            x, steps, ok = _gaussian(x, i, j, r, s, keep, lu, tol, steps)
    if not ok:
        raise WarmFallback(f"the warm fit did not converge ({steps} Gauss–Newton steps, then damped LM)")
    z = (np.linalg.norm(x[i] - x[j], axis=1) - r) / s
    return _Fit(x=x, keep=keep, z=z, steps=steps)


@dataclass(frozen=True)
class _NormalInverse:
    """A small Gaussian fit's (JᵀJ + floor)⁻¹ with the gauge taken out
    (:func:`localization.crlb.gauge_free_inverse`: ``x``, and the gauge ``basis``), at the
    point of its last factor: the links' leverages and the covariance come from it."""

    x: NDArray[np.float64]
    basis: NDArray[np.float64]
    floor: float

    @classmethod
    def of(cls, chol: NDArray[np.float64], at: NDArray[np.float64], floor: float) -> _NormalInverse | None:
        """From the factor :func:`_gauss_newton` left (None where LAPACK's ``potri`` fails)."""
        inv, info = scipy.linalg.lapack.dpotri(chol, lower=0)  # its upper triangle
        if info != 0:
            return None
        x, basis = gauge_free_inverse(inv, floor, at)
        return cls(x=x, basis=basis, floor=floor)


def _huber_would_trim(
    x: NDArray[np.float64], i: NDArray[np.intp], j: NDArray[np.intp], r: NDArray[np.float64],
    s: NDArray[np.float64], inverse: _NormalInverse, huber: float,
) -> bool:
    """Whether the Huber stage might trim a link, judged at the Gaussian fit ``x`` from
    its normal matrix's inverse.

    Weighting one link by w moves its residual from z to z / (1 − (1 − w) h), h its
    leverage gᵀ(JᵀJ)⁺g (Sherman–Morrison, the linear model); at the Huber fit
    w = c/|z_H|, so |z_H| = (|z| − c·h)/(1 − h) for |z| > c (c = ``huber``). True when
    that exceeds ``OUTLIER_Z`` − ``TRIM_MARGIN`` for any link — the margin for what the
    one-link linear model leaves out (the other downweighted links, the curvature)."""
    n = x.shape[0]
    diff = x[i] - x[j]
    dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    z = np.abs(dist - r) / s
    out = np.flatnonzero(z > huber)  # the links Huber downweights: the only ones it can move out
    if not out.size:
        return False
    blocks = inverse.x.reshape(n, 3, n, 3)
    a, b, z = i[out], j[out], z[out]
    g = diff[out] / (dist[out] * s[out])[:, None]
    hab = blocks[a, :, b, :]
    core = blocks[a, :, a, :] + blocks[b, :, b, :] - hab - hab.transpose(0, 2, 1)
    lev = np.einsum("ma,mab,mb->m", g, core, g)
    with np.errstate(divide="ignore", invalid="ignore"):
        pred = (z - huber * lev) / (1.0 - lev)
    return bool(((lev >= 1.0) | ~(pred <= OUTLIER_Z - TRIM_MARGIN)).any())


def _misfits(fit: _Fit, i: NDArray[np.intp], j: NDArray[np.intp], n: int, robust: bool) -> NDArray[np.intp]:
    """Fitted UAVs (local indices) whose links the fit does not explain."""
    z2 = np.where(fit.keep, fit.z**2, 0.0)
    deg = np.bincount(i[fit.keep], minlength=n) + np.bincount(j[fit.keep], minlength=n)
    chi = np.bincount(i, z2, n) + np.bincount(j, z2, n)
    bad_chi = (deg > 0) & (chi > chdtri(np.maximum(deg, 1), PER_UAV_QUANTILE))  # scipy.stats' chi2.isf, ~30 × cheaper
    scale = residual_scale(fit.z[fit.keep], cap=np.inf)
    bad = np.abs(fit.z) > OUTLIER_Z * scale
    nbad = np.bincount(i[bad], minlength=n) + np.bincount(j[bad], minlength=n)
    alldeg = np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
    flagged = nbad > 0.25 * alldeg if robust else nbad > 0
    return np.flatnonzero(bad_chi | flagged)


def _off_prediction(x0: NDArray[np.float64], links: _Links) -> NDArray[np.intp]:
    """Predicted UAVs most of whose links contradict the prediction far beyond its own
    spread (a track that followed a bad map node, or a fold): fitted from there, one
    such UAV can hold the whole fit in a local minimum."""
    use = np.isfinite(x0[links.i, 0]) & np.isfinite(x0[links.j, 0])
    if not use.any():
        return np.zeros(0, dtype=np.intp)
    a, b = links.i[use], links.j[use]
    z = np.abs((np.linalg.norm(x0[a] - x0[b], axis=1) - links.r[use]) / links.s[use])
    scale = residual_scale(z, cap=np.inf)  # the prediction's own error, in σ
    gross = z > 2.0 * OUTLIER_Z * scale
    n = len(x0)
    deg = np.bincount(a, minlength=n) + np.bincount(b, minlength=n)
    many = np.bincount(a[gross], minlength=n) + np.bincount(b[gross], minlength=n)
    return np.flatnonzero((deg > 0) & (many > 0.5 * deg))


def _check_fit(fit: _Fit, n: int) -> None:
    """The whole map must fit its ranges (the cold path's tests); else WarmFallback."""
    kept = int(fit.keep.sum())
    cost = 0.5 * float((fit.z[fit.keep] ** 2).sum())
    scale = residual_scale(fit.z[fit.keep])
    if not fit_is_plausible(cost, kept, n, scale):
        raise WarmFallback(
            f"the warm fit does not explain the ranges: chi-square {2 * cost:.0f} on {kept} links of {n} UAVs "
            f"(residual scale {scale:.2f} sigma)"
        )
    trimmed = fit.keep.size - kept
    if trimmed > MAX_OUTLIER_FRACTION * fit.keep.size:
        raise WarmFallback(f"{trimmed} of {fit.keep.size} links misfit at the warm fit: more than outliers (a fold)")


def _trilateration_body(n: int, i: NDArray[np.intp], j: NDArray[np.intp]) -> NDArray[np.bool_]:
    """Nodes a 4-clique grown by nodes with >= 4 links into it reaches.

    On a dense (n, n) bool adjacency: each node enters once, so the growth costs
    O(n²) bool operations in all — 1–2 ms at L = 1000, less than CSR slicing (measured)."""
    adj = np.zeros((n, n), dtype=bool)
    adj[i, j] = adj[j, i] = True
    body = np.zeros(n, dtype=bool)
    deg = adj.sum(axis=1)
    seed = None
    for v in np.argsort(-deg)[:5]:
        nb = np.flatnonzero(adj[v])
        sub = adj[np.ix_(nb, nb)]
        common = (sub.astype(np.int32) @ sub.astype(np.int32)) * sub  # linked neighbours, common neighbours
        pairs = np.argwhere(np.triu(common, k=1) > 0)
        if pairs.size:
            a, b = pairs[0]
            c = np.flatnonzero(sub[a] & sub[b])[0]
            seed = [int(v), int(nb[a]), int(nb[b]), int(nb[c])]
            break
    if seed is None:
        return body
    body[seed] = True
    count = adj[seed].sum(axis=0)
    while True:
        add = np.flatnonzero(~body & (count >= 4))
        if not add.size:
            return body
        body[add] = True
        count += adj[add].sum(axis=0)


@dataclass
class _Verdict:
    status: NDArray[np.str_]
    reason: NDArray[np.str_]
    comps: list[NDArray[np.intp]]
    mirror: int


def _verdict(
    n: int, fitted: NDArray[np.intp], x: NDArray[np.float64], i: NDArray[np.intp], j: NDArray[np.intp],
    r: NDArray[np.float64], s: NDArray[np.float64], keep: NDArray[np.bool_], rng: np.random.Generator,
    cache: WarmCache,
) -> _Verdict:
    """Status of every UAV (graph and mirror tests) for a warm fit of ``fitted``."""
    status = np.full(n, "unplaced", dtype="<U9")
    reason = np.full(n, "no start placed it", dtype="<U80")
    ik, jk = i[keep], j[keep]
    body = _trilateration_body(fitted.size, ik, jk)
    if body.all():
        status[fitted], reason[fitted] = "unique", "globally rigid"
        comps = [fitted]
    else:
        adj = np.zeros((fitted.size, fitted.size), dtype=bool)
        adj[ik, jk] = adj[jk, ik] = True
        local, _ = rigid_components(adj, rng=rng)
        u = uniqueness(adj, local, rng=rng)
        status[fitted], reason[fitted] = u.status, u.reason
        comps = [fitted[c] for c in local]
    main = np.flatnonzero(status[fitted] == "unique")
    zk = (np.linalg.norm(x[ik] - x[jk], axis=1) - r[keep]) / s[keep]
    scale = residual_scale(zk, cap=np.inf)  # as the cold checks judge it
    deg = np.bincount(ik, minlength=fitted.size) + np.bincount(jk, minlength=fitted.size)
    gap = _mirror_gaps(cache, n, fitted, x, ik, jk, r[keep], s[keep], main) / scale**2
    twin = (gap < DECISIVE_CHI2) & (deg[main] >= 4)
    status[fitted[main[twin]]] = "ambiguous"
    reason[fitted[main[twin]]] = "its mirror through its neighbours' plane fits its links as well"
    return _Verdict(status=status, reason=reason, comps=comps, mirror=int(twin.sum()))


def _mirror_gaps(
    cache: WarmCache, n: int, fitted: NDArray[np.intp], x: NDArray[np.float64], ik: NDArray[np.intp],
    jk: NDArray[np.intp], r: NDArray[np.float64], s: NDArray[np.float64], main: NDArray[np.intp],
) -> NDArray[np.float64]:
    """χ²(mirror) − χ²(here) of the ``main`` UAVs (:func:`localization.verify.mirror_test`),
    retested only where it may have changed (module docstring): the UAVs that lost a link,
    whose last gap was within ``MIRROR_SAFE`` × ``DECISIVE_CHI2``, or whose turn it is
    (every UAV at least every ``MIRROR_EVERY`` rounds); the others keep their last gap."""
    ids = fitted[main]
    a, b = fitted[ik], fitted[jk]
    keys = _unique(np.minimum(a, b).astype(np.int64) * n + np.maximum(a, b))
    cache.rounds += 1
    if cache.mirror_gap is None or len(cache.mirror_gap) != n:
        cache.mirror_gap, cache.mirror_keys = np.full(n, -np.inf), np.zeros(0, dtype=np.int64)
    # a link added can lower a UAV's Δχ² by its own residual only (the mirror's χ² gains a
    # term too); a link removed can take all of it (the one neighbour off the plane)
    gone = np.setdiff1d(cache.mirror_keys, keys, assume_unique=True)
    lost = np.zeros(n, dtype=bool)
    lost[gone // n] = lost[gone % n] = True
    redo = (
        lost[ids]
        | (cache.mirror_gap[ids] < MIRROR_SAFE * DECISIVE_CHI2)
        | (ids % MIRROR_EVERY == cache.rounds % MIRROR_EVERY)
    )
    here, there, _ = mirror_test(x, ik, jk, r, s, main[redo])
    cache.mirror_gap[ids[redo]] = there - here
    cache.mirror_keys = keys
    cache.mirror_tested += int(redo.sum())
    return cache.mirror_gap[ids].copy()


def link_covariance(
    positions: NDArray[np.float64], i: NDArray[np.intp], j: NDArray[np.intp], s: NDArray[np.float64],
    gauge: NDArray[np.bool_],
) -> NDArray[np.float64]:
    """(L, 3, 3) covariance of the placed UAVs (NaN rows elsewhere) from the links ``i``–``j``
    (each once) of std ``s``, in the rigid fit's gauge on ``gauge``
    (:func:`localization.crlb.link_position_covariance`, banded above 250 UAVs)."""
    n = len(positions)
    idx = np.flatnonzero(np.isfinite(positions[:, 0]))
    local = np.full(n, -1)
    local[idx] = np.arange(idx.size)
    a, b = local[i], local[j]
    use = (a >= 0) & (b >= 0)
    cov = np.full((n, 3, 3), np.nan)
    cov[idx] = link_position_covariance(positions[idx], a[use], b[use], 1.0 / s[use] ** 2, gauge[idx])
    return cov


def _install(
    cache: WarmCache, positions: NDArray[np.float64], cov: NDArray[np.float64], gauge: NDArray[np.bool_],
    links: NDArray[np.int64], i: NDArray[np.intp], j: NDArray[np.intp], age: int, sigma: float,
) -> None:
    """Cache a covariance computed at ``positions`` on ``gauge``, with the UAVs it does not
    determine (``soft``) and those whose std exceeds ``WEAK_STD_FRACTION`` of their links'
    lengths (``weak``, ``i``–``j`` the fitted links)."""
    n = len(positions)
    soft = gauge & ~np.isfinite(cov).all(axis=(1, 2))
    length = np.linalg.norm(positions[i] - positions[j], axis=1)
    deg = np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
    typical = (np.bincount(i, length, n) + np.bincount(j, length, n)) / np.maximum(deg, 1)
    std = np.sqrt(np.trace(np.where(np.isfinite(cov), cov, 0.0), axis1=1, axis2=2))
    cache.weak = gauge & ~soft & (std > WEAK_STD_FRACTION * typical)
    cache.positions, cache.cov, cache.gauge, cache.soft = positions.copy(), cov, gauge.copy(), soft
    cache.links, cache.age, cache.sigma = links, age, sigma
    cache.computed += 1


def _collect(cache: WarmCache, n: int) -> None:
    """Install the covariance the background service finished, if it is of this swarm's map."""
    service = cache.background
    if service is None or not service.busy:
        return
    cov = service.harvest()
    if cov is None and not service.failed:
        return  # still running
    job, cache.pending = cache.pending, None
    if cov is None or job is None or len(job.positions) != n or cov.shape != (n, 3, 3):
        return  # failed, or of a map a cold round or an inline recompute replaced
    _install(cache, job.positions, cov, job.gauge, job.links, job.i, job.j, cache.rounds - job.round, job.sigma)
    cache.computed_beside += 1


def _covariance(
    cache: WarmCache, positions: NDArray[np.float64], round_links: _Links,
    status: NDArray[np.str_], reason: NDArray[np.str_], links: NDArray[np.int64], i: NDArray[np.intp],
    j: NDArray[np.intp], inverse: _NormalInverse | None = None,
) -> tuple[NDArray[np.float64], str]:
    """(L, 3, 3) covariance of the localized UAVs, computed, reused, or reused while its
    recompute runs beside (module docstring, :class:`WarmCache`); ``status``/``reason``
    updated for the UAVs it does not determine or finds weak. ``links`` are this round's
    as sorted keys a·L + b, ``i``, ``j`` its endpoints (L-indices); ``inverse``: the fit's
    normal matrix inverse over every placed UAV and all their links, which a computed
    covariance is taken from (:func:`localization.crlb.regularized_inverse_covariance`)."""
    n = len(positions)
    loc = status == "unique"
    cov = np.full((n, 3, 3), np.nan)
    if loc.sum() < 4:
        return cov, "none"
    _collect(cache, n)
    # the cached gauge may hold a few more UAVs (those that left the localized set): the
    # rigid fit over ~all the same UAVs hardly moves; a newly localized UAV has no block
    known = cache.gauge is not None and len(cache.gauge) == n and cache.cov is not None
    new = loc & ~cache.gauge if known else loc
    slack = known and (cache.gauge & ~loc).sum() <= COV_GAUGE_SLACK * loc.sum()
    churn = np.setxor1d(links, cache.links, assume_unique=True).size / max(links.size, 1)
    placed = _placed_links(round_links, positions)
    sigma = float(np.median(placed[2])) if placed[2].size else float("nan")
    shifted = not abs(sigma / cache.sigma - 1.0) <= COV_MAX_SIGMA_CHANGE  # NaN (unknown): shifted
    large = loc.sum() >= COV_ALWAYS_BELOW and churn <= COV_MAX_CHURN and slack
    service = cache.background
    beside = service is not None and not service.failed and large
    if beside and (cache.age >= COV_BESIDE_AGE or new.any() or shifted) and cache.pending is None:
        if service.submit(positions, *placed, loc):
            cache.pending = _Pending(positions.copy(), loc.copy(), links, i, j, cache.rounds, sigma)
    if large and (cache.age < COV_STALE_AGE if beside else cache.age < COV_MAX_AGE and not shifted) and (
        not new.any() or beside
    ):
        # a newly localized UAV waits for its block (computed beside); the others' are rotated in
        status[new] = "ambiguous"
        reason[new] = "newly localized: its covariance is computed beside the round, localized once it is in"
        use = loc & ~new
        tf = rigid_fit(cache.positions[use], positions[use], planarity_tol=0.0)
        cov[use] = tf.rotation @ cache.cov[use] @ tf.rotation.T
        how = "reused"
        cache.age += 1
        cache.reused += 1
    else:
        cov = _from_inverse(inverse, positions, loc)
        if cov is None:
            cov = link_covariance(positions, *placed, loc)
        _install(cache, positions, cov.copy(), loc, links, i, j, 0, sigma)
        cache.pending = None  # a covariance still computed beside would be older than this one
        how = "computed"
    soft = cache.soft & (status == "unique")
    status[soft] = "ambiguous"
    reason[soft] = "the Fisher information at the estimate does not determine it"
    weak = cache.weak & (status == "unique")
    status[weak] = "ambiguous"
    reason[weak] = "std over 5 % of its link lengths: the linear error bound does not hold"
    cov[status != "unique"] = np.nan
    return cov, how


def _from_inverse(
    inverse: _NormalInverse | None, positions: NDArray[np.float64], gauge: NDArray[np.bool_]
) -> NDArray[np.float64] | None:
    """:func:`link_covariance` from the fit's normal matrix inverse (made over the placed
    UAVs, in order, and all their links); None where there is none or it declines."""
    idx = np.flatnonzero(np.isfinite(positions[:, 0]))
    if inverse is None or inverse.basis.shape[0] != 3 * idx.size:
        return None
    part = regularized_inverse_covariance(inverse.x, inverse.floor, inverse.basis, gauge[idx])
    if part is None:
        return None
    cov = np.full((len(positions), 3, 3), np.nan)
    cov[idx] = part
    return cov


def _placed_links(
    links: _Links, positions: NDArray[np.float64]
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
    """The round's links between placed UAVs (each once, L-indices) and their σ."""
    placed = np.isfinite(positions[:, 0])
    use = placed[links.i] & placed[links.j]
    return links.i[use], links.j[use], links.s[use]


def warm_localize(
    ranges: ArrayLike,
    prediction: ArrayLike,
    options: LocalizeOptions | None = None,
    *,
    range_sigma: float | ArrayLike = 1.0,
    cache: WarmCache | None = None,
    random_state: int = 0,
) -> LocalizationResult:
    """One round's relative map, fitted from a predicted map (see the module docstring).

    Parameters
    ----------
    ranges : array_like, shape (L, L)
        As for :func:`localization.localize` (``inf`` = not measured).
    prediction : array_like, shape (M, 3)
        Where the UAVs should be now (the tracks' prediction, their frame); NaN rows (and
        rows beyond M) for UAVs without one.
    options : LocalizeOptions, optional
        ``loss`` and ``huber_scale`` are used (the cold refinement's), ``method`` is
        reported.
    range_sigma : float or array_like (L, L)
        Std of one directed range, metres (symmetrized as the cold path does).
    cache : WarmCache, optional
        The covariance reused across rounds (updated in place).
    random_state : int
        Seeds the full rigidity test when it runs.

    Returns
    -------
    LocalizationResult
        In the prediction's frame (``frame = "relative"``); ``info["warm"]`` has the
        steps, trimmed links, re-placed UAVs, whether the covariance was reused and
        how many rounds old it is (``covariance_age``, 0 when computed this round).

    Raises
    ------
    WarmFallback
        The fit does not explain the ranges (folded prediction, too many misfits, no
        convergence, too few predicted UAVs): ``str()`` says why. Run the cold path.
    RangeMatrixError, ConfigError
        Malformed ranges, prediction or σ.
    """
    t0 = time.perf_counter()
    opts = options or LocalizeOptions()
    lk = _Links(ranges, range_sigma)
    n = lk.n
    pred = np.asarray(prediction, dtype=np.float64)
    if pred.ndim != 2 or pred.shape[1] != 3 or np.isinf(pred).any():
        raise ConfigError(f"warm_localize prediction must be (M, 3) finite or NaN rows; got shape {pred.shape}")
    x0 = np.full((n, 3), np.nan)
    x0[: min(n, len(pred))] = pred[:n]
    heard = lk.degree > 0
    x0[~heard] = np.nan
    if np.isfinite(x0[:, 0]).sum() < max(4, n // 2):
        raise WarmFallback(f"only {int(np.isfinite(x0[:, 0]).sum())} of {n} UAVs have a prediction")
    new = int((heard & ~np.isfinite(x0[:, 0])).sum())
    timings: dict[str, float] = {}
    rng = np.random.default_rng(random_state)
    cache = cache if cache is not None else WarmCache()
    off = _off_prediction(x0, lk)
    if off.size > max(MAX_REPLACED, REPLACED_FRACTION * n):
        raise WarmFallback(f"{off.size} UAV(s)' links contradict the prediction: the prediction is folded")
    x0[off] = np.nan  # placed again from the fitted others, like new UAVs
    replaced = int(off.size)
    misfit = np.zeros(0, dtype=np.intp)
    for attempt in range(ATTEMPTS):
        fitted = np.flatnonzero(np.isfinite(x0[:, 0]))
        i, j, use = _edges(lk.i, lk.j, fitted, n)
        if fitted.size < 4 or i.size < 6:
            raise WarmFallback(f"{fitted.size} predicted UAVs with {i.size} links: nothing to fit")
        r, s = lk.r[use], lk.s[use]
        t1 = time.perf_counter()
        factor = _factor(cache, fitted, x0[fitted], i, j, s)
        try:
            fit = _fit(x0[fitted], i, j, r, s, opts, factor)
        except WarmFallback:
            if factor[1] is factor[0].basis if isinstance(factor[0], _Precond) else True:
                raise  # a fresh factor's fit: its verdict stands
            cache.factor = None  # an earlier round's factor did not serve: fitted again on a fresh one
            fit = _fit(x0[fitted], i, j, r, s, opts, _factor(cache, fitted, x0[fitted], i, j, s))
        timings["fit"] = timings.get("fit", 0.0) + time.perf_counter() - t1
        _check_fit(fit, fitted.size)
        bad = _misfits(fit, i, j, fitted.size, opts.loss == "huber")
        if bad.size > max(MAX_REPLACED, REPLACED_FRACTION * fitted.size):
            raise WarmFallback(
                f"{bad.size} UAV(s)' links misfit at the warm fit{' after re-placing' if attempt else ''}: "
                "the prediction is folded there"
            )
        if bad.size and attempt == ATTEMPTS - 1:
            # a few UAVs still misfit after being placed again: they are not localized
            # this round (as the cold path's misfit UAVs), the rest of the map stands
            misfit = fitted[bad]
            break
        replaced += int(bad.size)
        # new UAVs, and those whose track was wrong, trilaterated onto the fitted map
        # (decisively: a UAV whose mirror fits as well waits), then everything refitted
        grown = np.full((n, 3), np.nan)
        grown[fitted] = fit.x
        grown[fitted[bad]] = np.nan
        before = np.isfinite(grown[:, 0]).sum()
        for _ in range(n if attempt < ATTEMPTS - 1 and (heard & ~np.isfinite(grown[:, 0])).any() else 0):
            nxt = place_leftovers(grown, *lk.dense())
            if np.isfinite(nxt[:, 0]).sum() == np.isfinite(grown[:, 0]).sum():
                break
            grown = nxt
        if not bad.size and np.isfinite(grown[:, 0]).sum() == before:
            break
        x0 = grown
    t2 = time.perf_counter()
    positions = np.full((n, 3), np.nan)
    positions[fitted] = fit.x
    v = _verdict(n, fitted, fit.x, i, j, r, s, fit.keep, rng, cache)
    v.status[misfit] = "ambiguous"
    v.reason[misfit] = "its links misfit at the warm fit, placed again (a fold or an outlier)"
    placed = np.isfinite(positions[:, 0])
    to_map = np.bincount(lk.i[placed[lk.j]], minlength=n) + np.bincount(lk.j[placed[lk.i]], minlength=n)
    against = contradicted(positions, *lk.dense()) if (~placed & (to_map >= 4)).any() else np.zeros(0, np.intp)
    if against.size:
        near = np.isfinite(lk.dense()[0][against]).any(axis=0) & (v.status == "unique")
        v.status[near] = "ambiguous"
        v.reason[near] = "links of a UAV that could not be placed contradict its neighbourhood"
    held_by_own_links(i[fit.keep], j[fit.keep], v.status, v.reason, fitted, rng)  # as the cold checks
    timings["checks"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    a, b = fitted[i[fit.keep]], fitted[j[fit.keep]]
    links = np.sort(np.minimum(a, b).astype(np.int64) * n + np.maximum(a, b))
    cov, cov_how = _covariance(cache, positions, lk, v.status, v.reason, links, fitted[i], fitted[j], fit.inverse)
    timings["covariance"] = time.perf_counter() - t3
    try:
        result = LocalizationResult(
            positions=positions,
            clusters=[fitted],
            public_nodes=[],
            components=v.comps,
            unplaced=np.flatnonzero(np.isnan(positions[:, 0])),
            timings={**timings, "total": time.perf_counter() - t0},
            method=opts.method,
            info={
                "status_reason": v.reason,
                "mirror_ambiguous": v.mirror,
                "misfit_nodes": 0,
                "warm": {
                    "steps": fit.steps, "trimmed": int((~fit.keep).sum()), "new": new, "replaced": replaced,
                    "covariance": cov_how, "covariance_age": cache.age if cov_how == "reused" else 0,
                },
            },
            status=v.status,
            position_cov=cov,
        )
    except ConfigError as exc:  # an internal inconsistency, not the caller's data
        raise GeometryError(f"warm_localize built an invalid result: {exc}") from exc
    return result
