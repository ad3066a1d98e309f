"""Kalman tracks of the swarm across polling rounds, in one fixed relative frame.

Each round's map from ``localize`` lives in its own arbitrary frame: ranges fix a
swarm's shape, never its translation, rotation or handedness. :class:`SwarmTracker`
keeps one constant-velocity Kalman filter per UAV (``filterpy.kalman.KalmanFilter``,
state ``[x, y, z, vx, vy, vz]``) and, every round:

1. predicts every track to the round's time;
2. aligns the new map to the predicted positions with a robust weighted
   orthogonal Procrustes fit (rotation *or reflection*, plus translation; no
   scale, since ranges carry it): iteratively reweighted least squares with
   Cauchy weights, so a few badly placed nodes do not pull the frame;
3. gates each aligned node against its track (Mahalanobis distance of the
   innovation) and updates the tracks that pass;
4. opens tracks for UAVs seen for the first time, re-opens a track whose
   measurements were gated out ``reopen_after_rounds`` rounds in a row (the track
   is lost, not the map), and drops tracks unseen for more than
   ``max_coast_rounds`` rounds.

Gauge. The first map placing at least four non-coplanar UAVs defines the frame:
centred, on its principal axes, each axis' sign making the third moment positive (so
it does not depend on the frame ``localize`` returned); later maps are aligned to the
tracks, so the frame never flips or jumps. Ranging cannot observe the swarm's common
translation or rotation, so after every update the rigid part of the velocity
increments is removed and the rigid part of the velocities bled off (10 s time
constant): the frame moves and turns with the swarm (a Tisserand frame) and does not
drift. If every track is dropped, the next map defines the frame anew.

Every array is indexed by UAV id in rows, shape ``(L, 3)``; a row of NaN in a map
means "not placed this round".
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from localization.procrustes import RigidTransform, planarity, rigid_fit
from swarmloc.errors import GeometryError, describe
from swarmloc.validate import check_int, check_real

__all__ = ["SwarmTracker", "TrackerUpdate", "robust_rigid_fit"]

log = logging.getLogger(__name__)

_DIM = 3
# Smallest ratio of the third to the first singular value of a centred point set
# for it to fix a 3-D orthogonal transform (rules out collinear/coplanar sets).
_PLANARITY_TOL = 1e-3
# Median of a chi distribution with 3 degrees of freedom: turns the median 3-D
# residual norm into a per-axis standard deviation.
_CHI3_MEDIAN = 1.5382
# Cauchy weight scale, in per-axis standard deviations.
_CAUCHY_C = 3.0
# Inliers of the final refit: residual norm within this many per-axis standard
# deviations (a 3-D Gaussian residual exceeds 4σ with probability 0.1 %).
_INLIER_SIGMAS = 4.0
# Time constant with which the tracks' rigid velocity field is bled to zero.
_GAUGE_TIME_S = 10.0


@dataclass(frozen=True, eq=False)
class TrackerUpdate:
    """The tracker's state after one round.

    Attributes
    ----------
    t_s : float
        Time of the round.
    status : str
        ``"initialized"`` (this map defined the frame), ``"aligned"`` (the map
        was aligned and used) or ``"coasted"`` (no usable map: tracks predicted only).
    positions : ndarray, shape (L, 3)
        Tracked positions in the tracker's frame; NaN rows where no track exists;
        the aligned measurement for ``gated`` rows that are not ``outliers``.
    velocities : ndarray, shape (L, 3)
        Tracked velocities (relative to the swarm's mean motion, see the gauge).
    position_std_m : ndarray, shape (L,)
        Per-axis RMS standard deviation of each tracked position (NaN without a track).
    aligned_measurement : ndarray, shape (L, 3)
        The round's map mapped into the tracker's frame (all NaN when coasted).
    inliers : ndarray of bool, shape (L,)
        Nodes whose measurement updated (or opened) their track this round.
    opened : ndarray of bool, shape (L,)
        Tracks opened or re-opened this round.
    gated : ndarray of bool, shape (L,)
        Measurements outside their track's gate this round, track kept and
        coasting (in doubt: a bad map node or a manoeuvre). Their ``positions`` row
        is the aligned measurement, unless they are also ``outliers``.
    outliers : ndarray of bool, shape (L,)
        Gated measurements farther from the prediction than any manoeuvre could
        take the UAV (``max_speed_mps``): a bad map node; ``positions`` keeps the
        track's prediction.
    transform : RigidTransform or None
        Round frame → tracker frame; None when coasted (identity for a map already in
        the tracker's frame).
    position_cov : ndarray, shape (L, 3, 3) or None
        Each track's position covariance (NaN without a track).
    """

    t_s: float
    status: str
    positions: np.ndarray
    velocities: np.ndarray
    position_std_m: np.ndarray
    aligned_measurement: np.ndarray
    inliers: np.ndarray
    opened: np.ndarray
    gated: np.ndarray
    outliers: np.ndarray
    transform: RigidTransform | None
    position_cov: np.ndarray | None = None


@dataclass
class _Track:
    kf: KalmanFilter
    missed: int = 0  # consecutive rounds without a measurement
    rejected: int = 0  # consecutive rounds with the measurement gated out
    last_rejected: np.ndarray | None = None  # the previous gated-out measurement


def _centred_rank_ok(points: np.ndarray) -> bool:
    return planarity(points) > _PLANARITY_TOL


def _weighted_fit(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> RigidTransform:
    # Reflections allowed: MDS maps are defined only up to a reflection (DESIGN §6.5).
    return rigid_fit(src, dst, weights=w, planarity_tol=0.0)


def robust_rigid_fit(
    src: np.ndarray,
    dst: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    min_scale_m: float = 1e-6,
    max_iter: int = 20,
) -> tuple[RigidTransform, np.ndarray]:
    """Rigid transform (reflection allowed) taking ``src`` onto ``dst``, robust to outliers.

    Iteratively reweighted least squares: weighted orthogonal Procrustes, then
    Cauchy weights ``1 / (1 + (r / (3 σ))²)`` on the residual norms r, with σ the
    median residual norm over the median of a 3-DOF chi distribution (a per-axis
    standard deviation, at least ``min_scale_m``); finally a plain weighted fit on
    the points with r <= 4 σ.

    Parameters
    ----------
    src, dst : ndarray, shape (n, 3)
        Corresponding points, n >= 4, ``src`` not coplanar.
    weights : ndarray, shape (n,), optional
        Prior weights (> 0), e.g. inverse variances.
    min_scale_m : float
        Floor on σ so that exact data do not divide by zero.
    max_iter : int
        IRLS iterations at most.

    Returns
    -------
    transform : RigidTransform
        ``dst ≈ transform.apply(src)``.
    residuals : ndarray, shape (n,)
        Residual norms ``|transform.apply(src) − dst|`` in metres.

    Raises
    ------
    GeometryError
        Fewer than 4 points, or ``src`` collinear/coplanar.
    """
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    if src.ndim != 2 or src.shape[1] != _DIM or src.shape != dst.shape:
        raise GeometryError(
            f"robust_rigid_fit src and dst must both be (n, 3); got {src.shape} and {dst.shape}"
        )
    if not _centred_rank_ok(src):
        raise GeometryError(
            f"robust_rigid_fit needs >= 4 non-coplanar points; got {src.shape[0]} points"
            " (or a collinear/coplanar set)"
        )
    prior = np.ones(src.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    transform = _weighted_fit(src, dst, prior)
    for _ in range(max_iter):
        r = np.linalg.norm(transform.apply(src) - dst, axis=1)
        sigma = max(float(np.median(r)) / _CHI3_MEDIAN, min_scale_m)
        w_new = prior / (1.0 + (r / (_CAUCHY_C * sigma)) ** 2)
        heavy = w_new > 1e-3 * w_new.max()
        if not heavy.all() and not _centred_rank_ok(src[heavy]):  # all of src: checked above
            break
        new = _weighted_fit(src, dst, w_new)
        converged = np.allclose(new.rotation, transform.rotation, atol=1e-9) and np.allclose(
            new.translation, transform.translation, atol=1e-9
        )
        transform = new
        if converged:
            break
    # Final least-squares refit on the inliers with their prior weights only: the
    # residuals of the kept points then have zero weighted mean and zero moment,
    # so feeding them to the Kalman filters adds no common drift (see the gauge).
    r = np.linalg.norm(transform.apply(src) - dst, axis=1)
    sigma = max(float(np.median(r)) / _CHI3_MEDIAN, min_scale_m)
    keep = r <= _INLIER_SIGMAS * sigma
    if _centred_rank_ok(src[keep]):
        transform = _weighted_fit(src[keep], dst[keep], prior[keep])
    return transform, np.linalg.norm(transform.apply(src) - dst, axis=1)


def _groups(components: Sequence[np.ndarray] | None, valid: np.ndarray) -> list[np.ndarray]:
    """Disjoint row groups with their own frames, valid rows only, largest first."""
    n = valid.shape[0]
    if components is None:
        return [np.flatnonzero(valid)]
    groups = []
    used = np.zeros(n, dtype=bool)
    for comp in components:
        idx = np.asarray(comp)
        if idx.ndim != 1 or (
            idx.size and (idx.dtype.kind not in "iu" or idx.min() < 0 or idx.max() >= n)
        ):
            raise GeometryError(
                f"SwarmTracker.update components must be int index arrays in [0, {n}); "
                f"got {describe(comp)}"
            )
        if np.any(used[idx]):
            raise GeometryError("SwarmTracker.update components must be disjoint")
        used[idx] = True
        groups.append(idx[valid[idx]].astype(int))
    return sorted(groups, key=len, reverse=True)


def _canonical_frame(points: np.ndarray) -> RigidTransform:
    """The gauge: centroid at the origin, principal axes, positive third moments."""
    mean = points.mean(axis=0)
    centred = points - mean
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    axes = vt.T  # columns: principal directions, largest variance first
    coords = centred @ axes
    for k in range(_DIM):
        skew = float(np.sum(coords[:, k] ** 3))
        if abs(skew) < 1e-12 * max(float(np.sum(np.abs(coords[:, k]) ** 3)), 1e-300):
            # Symmetric along this axis: fall back to the sign of the farthest point.
            skew = float(coords[np.argmax(np.abs(coords[:, k])), k])
        if skew < 0:
            axes[:, k] = -axes[:, k]
    return RigidTransform(rotation=axes.T, translation=-mean @ axes)


class SwarmTracker:
    """Constant-velocity Kalman tracks of every UAV, fed one relative map per round.

    Parameters
    ----------
    accel_std_mps2 : float
        Standard deviation of the white acceleration noise per axis (> 0); sets Q
        (filterpy's ``Q_discrete_white_noise``, piecewise-constant acceleration).
    meas_std_m : float
        Per-axis standard deviation of a node's position in a round's map (> 0): R for
        the nodes whose map gives no covariance (:meth:`update`'s ``covariances``; the
        station passes the map's own, so a flat swarm's weakly placed nodes are not gated).
    gate_sigma : float
        Innovation gate: a measurement with Mahalanobis distance above this is
        rejected (> 0). 4 rejects ~0.1 % of good 3-D measurements.
    max_coast_rounds : int
        Drop a track after more than this many rounds without a measurement (>= 0).
    reopen_after_rounds : int
        Re-open a track at its measurement after this many consecutive gated-out
        rounds (>= 1).
    init_velocity_std_mps : float
        Per-axis velocity standard deviation of a new track (> 0): it starts at
        zero velocity, i.e. at the swarm's mean motion.
    max_speed_mps : float
        Fastest a UAV moves relative to the swarm (> 0). A gated measurement
        farther from its prediction than a full reversal at this speed could take
        it (2 · max_speed · dt, plus the gate) is a bad map node, not a manoeuvre.

    Notes
    -----
    See the module docstring for the round's steps and the frame's gauge.
    :meth:`predicted` looks ahead without changing any state (a round that failed),
    and :meth:`restart` also forgets the clock.
    """

    def __init__(
        self,
        *,
        accel_std_mps2: float,
        meas_std_m: float,
        gate_sigma: float = 4.0,
        max_coast_rounds: int = 5,
        reopen_after_rounds: int = 2,
        init_velocity_std_mps: float = 10.0,
        max_speed_mps: float = 20.0,
    ) -> None:
        for name, value in (
            ("accel_std_mps2", accel_std_mps2),
            ("meas_std_m", meas_std_m),
            ("gate_sigma", gate_sigma),
            ("init_velocity_std_mps", init_velocity_std_mps),
            ("max_speed_mps", max_speed_mps),
        ):
            check_real(f"SwarmTracker.{name}", value, lo=0, lo_open=True)
        for name, value, lo in (
            ("max_coast_rounds", max_coast_rounds, 0),
            ("reopen_after_rounds", reopen_after_rounds, 1),
        ):
            check_int(f"SwarmTracker.{name}", value, lo=lo)
        self.accel_std_mps2 = float(accel_std_mps2)
        self.meas_std_m = float(meas_std_m)
        self.gate_sigma = float(gate_sigma)
        self.max_coast_rounds = int(max_coast_rounds)
        self.reopen_after_rounds = int(reopen_after_rounds)
        self.init_velocity_std_mps = float(init_velocity_std_mps)
        self.max_speed_mps = float(max_speed_mps)
        self._tracks: dict[int, _Track] = {}
        self._t: float | None = None
        self._last_dt = 0.0
        self._size = 0
        self._H = np.hstack([np.eye(_DIM), np.zeros((_DIM, _DIM))])
        self._R = self.meas_std_m**2 * np.eye(_DIM)
        self._fixed_frame = False  # the tracks are in a world frame (anchored maps)
        self._Rs: np.ndarray | None = None  # this round's per-UAV measurement covariances
        self._stack: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # see _arrays

    # ------------------------------------------------------------------ state

    @property
    def t_s(self) -> float | None:
        """Time of the last round (None before the first)."""
        return self._t

    @property
    def track_ids(self) -> np.ndarray:
        """Ids (row indices) of the live tracks, sorted."""
        return np.array(sorted(self._tracks), dtype=int)

    @property
    def positions(self) -> np.ndarray:
        """Tracked positions, shape (L, 3); NaN rows without a track."""
        return self._collect(0)

    @property
    def velocities(self) -> np.ndarray:
        """Tracked velocities, shape (L, 3); NaN rows without a track."""
        return self._collect(_DIM)

    @property
    def position_std_m(self) -> np.ndarray:
        """Per-axis RMS std of each tracked position, shape (L,); NaN without a track."""
        return self._position_std()

    @property
    def velocity_std_mps(self) -> np.ndarray:
        """Per-axis RMS std of each tracked velocity, shape (L,); NaN without a track."""
        return self._std(_DIM)

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The live tracks' ids, states (m, 6) and covariances (m, 6, 6), read-only.

        Stacked once per state: every getter and the next :meth:`update` read the same
        stack (at L = 1000 a stacking is ~4 ms of Python, and a station round reads the
        tracks 6–8 times); whatever changes a track drops it (:meth:`_changed`)."""
        if self._stack is None:
            ids = np.fromiter(self._tracks, dtype=int, count=len(self._tracks))
            tracks = self._tracks.values()
            x = np.array([t.kf.x[:, 0] for t in tracks]).reshape(-1, 2 * _DIM)
            p = np.array([t.kf.P for t in tracks]).reshape(-1, 2 * _DIM, 2 * _DIM)
            self._set_stack(ids, x, p)
        return self._stack

    def _changed(self) -> None:
        """The tracks changed: the next read stacks them again."""
        self._stack = None

    def _set_stack(self, ids: np.ndarray, x: np.ndarray, p: np.ndarray) -> None:
        """The stack of states the tracks were just given, row for row (read-only)."""
        for a in (ids, x, p):
            a.setflags(write=False)
        self._stack = (ids, x, p)

    def _state(self) -> dict[str, np.ndarray]:
        """Positions, velocities, position std and covariance, (L, …) NaN without a track,
        from one stacking of the tracks (each getter alone stacks them again)."""
        ids, x, p = self._arrays()
        pos, vel = np.full((self._size, _DIM), np.nan), np.full((self._size, _DIM), np.nan)
        std, cov = np.full(self._size, np.nan), np.full((self._size, _DIM, _DIM), np.nan)
        pos[ids], vel[ids] = x[:, :_DIM], x[:, _DIM:]
        cov[ids] = p[:, :_DIM, :_DIM]
        std[ids] = np.sqrt(np.trace(cov[ids], axis1=1, axis2=2) / _DIM)
        return {"positions": pos, "velocities": vel, "position_std_m": std, "position_cov": cov}

    def _collect(self, offset: int) -> np.ndarray:
        out = np.full((self._size, _DIM), np.nan)
        ids, x, _ = self._arrays()
        out[ids] = x[:, offset : offset + _DIM]
        return out

    def _std(self, offset: int) -> np.ndarray:
        out = np.full(self._size, np.nan)
        ids, _, p = self._arrays()
        block = p[:, offset : offset + _DIM, offset : offset + _DIM]
        out[ids] = np.sqrt(np.trace(block, axis1=1, axis2=2) / _DIM)
        return out

    @property
    def fixed_frame(self) -> bool:
        """The tracks are in a world frame fixed by anchored maps (``in_frame=True``)."""
        return self._fixed_frame

    @property
    def position_cov(self) -> np.ndarray:
        """Each track's position covariance, shape (L, 3, 3); NaN without a track."""
        return self._cov(0)

    @property
    def velocity_cov(self) -> np.ndarray:
        """Each track's velocity covariance, shape (L, 3, 3); NaN without a track."""
        return self._cov(_DIM)

    def _cov(self, offset: int) -> np.ndarray:
        out = np.full((self._size, _DIM, _DIM), np.nan)
        ids, _, p = self._arrays()
        out[ids] = p[:, offset : offset + _DIM, offset : offset + _DIM]
        return out

    def _meas_cov(self, i: int) -> np.ndarray:
        """Node i's measurement covariance this round: its map's, else ``meas_std_m``²."""
        if self._Rs is not None and i < len(self._Rs) and np.isfinite(self._Rs[i]).all():
            return self._Rs[i]
        return self._R

    def _position_std(self) -> np.ndarray:
        return self._std(0)

    # ------------------------------------------------------------------ filter pieces

    def _new_filter(self, z: np.ndarray, previous: np.ndarray | None = None, node: int | None = None) -> KalmanFilter:
        """A filter at z: one-point (zero velocity, wide) or two-point from ``previous``.

        Two-point initiation uses the measurement one round period earlier:
        v = (z − z_prev)/dt, var(v) = 2r/dt², cov(p, v) = r/dt (r = meas variance).
        """
        kf = KalmanFilter(dim_x=2 * _DIM, dim_z=_DIM)
        kf.H = self._H.copy()
        r = self._R.copy() if node is None else self._meas_cov(node).copy()
        kf.R = r
        dt = self._last_dt
        if previous is None or dt <= 0:
            kf.x = np.concatenate([z, np.zeros(_DIM)])[:, None]
            kf.P = np.block([[r, np.zeros((_DIM, _DIM))], [np.zeros((_DIM, _DIM)), self.init_velocity_std_mps**2 * np.eye(_DIM)]])
        else:
            kf.x = np.concatenate([z, (z - previous) / dt])[:, None]
            kf.P = np.block([[r, r / dt], [r / dt, 2 * r / dt**2]])
        return kf

    def _dt(self, t_s: float) -> float:
        """Time since the last round (0 before the first); ``t_s`` checked."""
        if not isinstance(t_s, int | float) or not math.isfinite(t_s):
            raise GeometryError(f"SwarmTracker t_s must be a finite number; got {describe(t_s)}")
        if self._t is not None and t_s < self._t:
            raise GeometryError(
                f"SwarmTracker t_s must not go backwards: last {self._t}, got {t_s}"
            )
        return 0.0 if self._t is None else float(t_s) - self._t

    def _advance(self, t_s: float) -> None:
        dt = self._dt(t_s)
        self._t = float(t_s)
        self._last_dt = dt
        if dt == 0.0 or not self._tracks:
            return
        F = np.eye(2 * _DIM)
        F[:_DIM, _DIM:] = dt * np.eye(_DIM)
        # Piecewise-constant white acceleration, state ordered [x, y, z, vx, vy, vz].
        Q = Q_discrete_white_noise(
            dim=2, dt=dt, var=self.accel_std_mps2**2, block_size=_DIM, order_by_dim=False
        )
        # filterpy's predict (x ← F x, P ← F P Fᵀ + Q) for every track at once
        ids, xs, ps = self._arrays()
        x = F @ xs[:, :, None]
        p = F @ ps @ F.T + Q
        for t, xi, pi in zip(self._tracks.values(), x, p, strict=True):
            t.kf.x, t.kf.P = xi, pi
        self._set_stack(ids, x[:, :, 0], p)  # the tracks' new states are these rows

    def _result(
        self,
        status: str,
        aligned: np.ndarray,
        inliers: np.ndarray,
        opened: np.ndarray,
        transform: RigidTransform | None,
        gated: np.ndarray | None = None,
        outliers: np.ndarray | None = None,
    ) -> TrackerUpdate:
        def fit(a: np.ndarray, fill: object) -> np.ndarray:
            if a.shape[0] >= self._size:
                return a
            pad = np.full((self._size - a.shape[0], *a.shape[1:]), fill, dtype=a.dtype)
            return np.concatenate([a, pad])

        gated = fit(np.zeros(0, bool) if gated is None else gated, False)
        outliers = fit(np.zeros(0, bool) if outliers is None else outliers, False)
        aligned = fit(aligned, np.nan)
        self._changed()  # the update's last step: the stack of its final state serves the getters
        state = self._state()
        positions = state["positions"]
        # A gated node is in doubt this round: a manoeuvre (the measurement is right)
        # or a bad map node (the track is right). Report the measurement unless the
        # jump is too large for a manoeuvre.
        doubt = gated & ~outliers
        positions[doubt] = aligned[doubt]
        return TrackerUpdate(
            t_s=float(self._t if self._t is not None else math.nan),
            status=status,
            positions=positions,
            velocities=state["velocities"],
            position_std_m=state["position_std_m"],
            aligned_measurement=aligned,
            inliers=fit(inliers, False),
            opened=fit(opened, False),
            gated=gated,
            outliers=outliers,
            transform=transform,
            position_cov=state["position_cov"],
        )

    # ------------------------------------------------------------------ public steps

    def reset(self) -> None:
        """Drop every track; the next map defines the frame anew."""
        self._tracks.clear()
        self._changed()
        self._fixed_frame = False

    def restart(self) -> None:
        """Drop every track and forget the clock: the next round starts afresh at any time.

        For a stream whose time went backwards (a restarted swarm, a bad timestamp),
        which :meth:`update` refuses.
        """
        self._tracks.clear()
        self._changed()
        self._fixed_frame = False
        self._t = None
        self._last_dt = 0.0

    def predicted(self, t_s: float) -> np.ndarray:
        """Where the tracks will be at ``t_s``, without changing any state.

        For a round without a map whose time may not be trusted: the tracker's clock
        does not move.

        Returns
        -------
        ndarray, shape (L, 3)
            Constant-velocity predictions; NaN rows without a track.

        Raises
        ------
        GeometryError
            ``t_s`` not finite, or before the last round.
        """
        dt = self._dt(t_s)
        state = self._state()
        return state["positions"] + dt * state["velocities"]

    def update(
        self,
        t_s: float,
        positions: np.ndarray,
        *,
        components: Sequence[np.ndarray] | None = None,
        covariances: np.ndarray | None = None,
        in_frame: bool = False,
    ) -> TrackerUpdate:
        """Fold one round's map into the tracks.

        Parameters
        ----------
        t_s : float
            Time of the round in seconds (never earlier than the last round).
        positions : ndarray, shape (L, 3)
            The round's map in its own arbitrary frame; NaN rows for UAVs it did not
            place. L may grow between rounds (new UAVs).
        components : sequence of int arrays, optional
            Disjoint groups of rows that each have their own frame (e.g.
            ``LocalizationResult.components``, the rigid components). Each is aligned
            separately; rows in no group are ignored. Default: one group, all rows.
        covariances : ndarray, shape (L, 3, 3), optional
            Each node's position covariance in the round's map (e.g.
            ``LocalizationResult.position_cov``): its measurement noise R, rotated into
            the tracker's frame; rows that are not finite use ``meas_std_m``.
        in_frame : bool
            The map is already in the tracker's (world) frame — an anchored map in NED:
            it is not aligned, and from then on the tracks' frame is fixed (their common
            motion is observed, so the relative frame's velocity gauge is not applied).

        Returns
        -------
        TrackerUpdate
            ``transform`` is the largest aligned group's.
        """
        z = np.asarray(positions, dtype=float)
        if z.ndim != 2 or z.shape[1] != _DIM:
            raise GeometryError(
                f"SwarmTracker.update positions must be (L, 3); got shape {z.shape}"
            )
        if np.any(np.isinf(z)):
            raise GeometryError("SwarmTracker.update positions must be finite or NaN rows; got inf")
        n = z.shape[0]
        if covariances is not None and np.shape(covariances) != (n, _DIM, _DIM):
            raise GeometryError(
                f"SwarmTracker.update covariances must be ({n}, 3, 3); got {np.shape(covariances)}"
            )
        groups = _groups(components, ~np.any(np.isnan(z), axis=1))
        if in_frame:
            groups = [np.flatnonzero(~np.any(np.isnan(z), axis=1))]
        self._advance(t_s)
        cov = None if covariances is None else np.asarray(covariances, dtype=float)
        self._Rs = cov
        self._size = max(self._size, n)
        inliers = np.zeros(n, dtype=bool)
        opened = np.zeros(n, dtype=bool)
        aligned = np.full((n, _DIM), np.nan)

        fits: list[tuple[np.ndarray, RigidTransform]] = []
        if in_frame and groups[0].size:
            if not self._fixed_frame:
                self.reset()  # a world frame replaces the relative one
            self._fixed_frame = True
            identity = RigidTransform(rotation=np.eye(_DIM), translation=np.zeros(_DIM))
            aligned[groups[0]] = z[groups[0]]
            fits.append((groups[0], identity))
        track_ids, states, covs = self._arrays()  # the predicted tracks (after _advance)
        row = np.full(max(n, int(track_ids.max(initial=-1)) + 1), -1)
        row[track_ids] = np.arange(track_ids.size)
        for group in groups if self._tracks and not in_frame else []:
            common = group[row[group] >= 0].astype(int)
            if not _centred_rank_ok(z[common]):
                continue
            predicted = states[row[common], :_DIM]
            # Tracks known better weigh more in the frame fit.
            var = np.trace(covs[row[common], :_DIM, :_DIM], axis1=1, axis2=2) / _DIM
            transform, _ = robust_rigid_fit(
                z[common], predicted, weights=1.0 / (var + self.meas_std_m**2)
            )
            aligned[group] = transform.apply(z[group])
            fits.append((group, transform))
            if cov is not None:
                rot = transform.rotation
                self._Rs = cov.copy() if self._Rs is cov else self._Rs
                self._Rs[group] = rot @ cov[group] @ rot.T

        if in_frame and fits and not self._tracks:
            for i in map(int, fits[0][0]):
                self._tracks[i] = _Track(self._new_filter(aligned[i], node=i))
            inliers[fits[0][0]] = opened[fits[0][0]] = True
            return self._result("initialized", aligned, inliers, opened, fits[0][1])
        if not fits:
            usable = [g for g in groups if _centred_rank_ok(z[g])]
            if not usable:
                # Nothing usable: coast, and let missed rounds count.
                self._count_misses(set())
                return self._result("coasted", aligned, inliers, opened, None)
            if self._tracks:
                log.warning("tracker: too few tracked UAVs in this map; re-anchoring the frame")
            self.reset()
            group = usable[0]
            transform = _canonical_frame(z[group])
            aligned[group] = transform.apply(z[group])
            if cov is not None:
                rot = transform.rotation
                self._Rs = cov.copy()
                self._Rs[group] = rot @ cov[group] @ rot.T
            for i in group:
                self._tracks[int(i)] = _Track(self._new_filter(aligned[i], node=int(i)))
            inliers[group] = opened[group] = True
            return self._result("initialized", aligned, inliers, opened, transform)

        seen: set[int] = set()
        gated = np.zeros(n, dtype=bool)
        outliers = np.zeros(n, dtype=bool)
        before = self._arrays()  # the predicted states (read-only): velocity increments below
        ids = np.concatenate([group for group, _ in fits]).astype(int)
        seen.update(ids.tolist())
        self._update_tracks(ids, aligned, inliers, opened, gated, outliers)
        self._count_misses(seen)
        if not self._fixed_frame:
            self._fix_velocity_gauge(inliers & ~opened, before)
        return self._result("aligned", aligned, inliers, opened, fits[0][1], gated, outliers)

    def _update_tracks(
        self,
        ids: np.ndarray,
        aligned: np.ndarray,
        inliers: np.ndarray,
        opened: np.ndarray,
        gated: np.ndarray,
        outliers: np.ndarray,
    ) -> None:
        """:meth:`_update_track` for many tracks: the gate and filterpy's update (Joseph
        form) batched over the tracks whose measurement passes; the rest one by one."""
        track_ids, states, covs = self._arrays()  # the predicted tracks: no change since _advance
        row = np.full(max(int(ids.max(initial=-1)), int(track_ids.max(initial=-1))) + 1, -1)
        row[track_ids] = np.arange(track_ids.size)
        known = row[ids] >= 0
        idx = ids[known]
        if idx.size:
            x, p = states[row[idx]], covs[row[idx]]  # copies
            r = np.broadcast_to(self._R, (idx.size, _DIM, _DIM)).copy()
            if self._Rs is not None:
                inside = idx < len(self._Rs)
                own = np.zeros(idx.size, dtype=bool)
                own[inside] = np.isfinite(self._Rs[idx[inside]]).all(axis=(1, 2))
                r[own] = self._Rs[idx[own]]
            z = aligned[idx]
            y = z - x[:, :_DIM]
            s_mat = p[:, :_DIM, :_DIM] + r
            d2 = np.einsum("ma,ma->m", y, np.linalg.solve(s_mat, y[..., None])[..., 0])
            ok = d2 <= self.gate_sigma**2
            if ok.any():
                pht = p[ok][:, :, :_DIM]  # P Hᵀ
                k = pht @ np.linalg.inv(s_mat[ok])
                xn = x[ok] + np.einsum("mab,mb->ma", k, y[ok])
                ikh = np.eye(2 * _DIM) - np.concatenate([k, np.zeros_like(k)], axis=2)  # I − K H
                pn = ikh @ p[ok] @ np.transpose(ikh, (0, 2, 1)) + k @ r[ok] @ np.transpose(k, (0, 2, 1))
                for i, xi, pi, ri in zip(idx[ok].tolist(), xn, pn, r[ok], strict=True):
                    track = self._tracks[i]
                    track.kf.x, track.kf.P, track.kf.R = xi[:, None], pi, ri
                    track.rejected = track.missed = 0
                    track.last_rejected = None
                inliers[idx[ok]] = True
            for i in idx[~ok].tolist():
                self._update_track(i, aligned[i], inliers, opened, gated, outliers)
        for i in ids[~known].tolist():
            self._update_track(i, aligned[i], inliers, opened, gated, outliers)

    def _update_track(
        self,
        i: int,
        z: np.ndarray,
        inliers: np.ndarray,
        opened: np.ndarray,
        gated: np.ndarray,
        outliers: np.ndarray,
    ) -> None:
        """Gate and fold one aligned measurement into track i (or open it).

        A measurement outside the gate is either a bad map node (the track is
        right) or a manoeuvre (the measurement is right); one round cannot tell.
        The first gated round keeps the track (coasting) and marks the node
        ``gated``. If the next measurement passes the gate it was an outlier; if it
        is gated too, the UAV changed course: after ``reopen_after_rounds`` gated
        rounds the track is re-opened from the last two measurements (two-point
        initiation), so it resumes with the new velocity. A gated jump too large for
        any manoeuvre (see ``max_speed_mps``) is also flagged in ``outliers``.
        """
        track = self._tracks.get(i)
        if track is None:
            self._tracks[i] = _Track(self._new_filter(z, node=i))
            inliers[i] = opened[i] = True
            return
        kf = track.kf
        r = self._meas_cov(i)
        y = z - kf.x[:_DIM, 0]
        S = kf.P[:_DIM, :_DIM] + r
        d2 = float(y @ np.linalg.solve(S, y))  # squared Mahalanobis distance of the innovation
        if d2 <= self.gate_sigma**2:
            kf.update(z[:, None], R=r)
            track.rejected = 0
            track.missed = 0
            track.last_rejected = None
            inliers[i] = True
            return
        track.rejected += 1
        if track.rejected >= self.reopen_after_rounds:
            log.debug("tracker: re-opening track %d after %d gated rounds", i, track.rejected)
            self._tracks[i] = _Track(self._new_filter(z, track.last_rejected, node=i))
            inliers[i] = opened[i] = True
            return
        track.last_rejected = z.copy()
        gated[i] = True
        reach = 2.0 * self.max_speed_mps * self._last_dt + self.gate_sigma * math.sqrt(np.trace(S))
        outliers[i] = float(np.linalg.norm(y)) > reach

    def _fix_velocity_gauge(self, updated: np.ndarray, before: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        """Keep the tracks' rigid velocity field from carrying the frame away.

        Relative maps cannot observe a common translation or rotation of the whole
        swarm: every map is aligned to the predictions, so a rigid velocity field
        V + ω × (p − c) of the tracks is never corrected by a measurement. Two steps:

        1. the rigid part of this round's velocity *increments* (from the updates
           of the tracks in ``updated``) is removed from them: it comes from the
           alignment's weights, not from the swarm, and would otherwise add up
           round after round to a drift;
        2. the rigid field of all the updated tracks' velocities is bled off with
           a time constant of ``_GAUGE_TIME_S``, so the frame settles to zero mean
           linear and angular velocity (the tracks' Tisserand frame) without the
           sudden kick that subtracting it at once would give every track when one
           re-opened UAV brings in a new velocity.
        """
        keys = np.fromiter(self._tracks, dtype=int, count=len(self._tracks))
        tracks = list(self._tracks.values())
        x = np.array([t.kf.x[:, 0] for t in tracks]).reshape(-1, 2 * _DIM)  # every track, once
        ids_b, states_b, _ = before
        row_b = np.full(max(int(keys.max(initial=-1)), int(ids_b.max(initial=-1))) + 1, -1)
        row_b[ids_b] = np.arange(ids_b.size)
        inside = keys < updated.shape[0]
        sel = np.zeros(keys.size, dtype=bool)
        sel[inside] = updated[keys[inside]]
        sel &= row_b[keys] >= 0
        if sel.sum() < 4:
            return
        p = x[sel, :_DIM]
        centre = p.mean(axis=0)
        r = p - centre
        inertia = np.sum(r * r) * np.eye(_DIM) - r.T @ r
        if np.linalg.cond(inertia) > 1e8:
            return

        def rigid(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            # Least squares V, ω: Σ_i r_i × (v_i − V − ω × r_i) = 0 gives inertia · ω.
            common = v.mean(axis=0)
            return common, np.linalg.solve(inertia, np.cross(r, v - common).sum(axis=0))

        increments = x[sel, _DIM:] - states_b[row_b[keys[sel]], _DIM:]
        common, omega = rigid(increments)
        x[sel, _DIM:] -= common + np.cross(omega, r)
        common, omega = rigid(x[sel, _DIM:])
        bleed = 1.0 - math.exp(-self._last_dt / _GAUGE_TIME_S)
        x[:, _DIM:] -= bleed * (common + np.cross(omega, x[:, :_DIM] - centre))
        for track, xi in zip(tracks, x, strict=True):
            track.kf.x = xi[:, None]

    def _count_misses(self, seen: set[int]) -> None:
        for i in list(self._tracks):
            if i in seen:
                continue
            track = self._tracks[i]
            track.missed += 1
            if track.missed > self.max_coast_rounds:
                log.info("tracker: dropping track %d after %d missed rounds", i, track.missed)
                del self._tracks[i]
