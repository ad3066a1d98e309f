"""Simulated autopilots and the swarm's closed-loop flight on them.

Each UAV's autopilot is a position/velocity Kalman filter (filterpy, 6 states per UAV)
predicted at ``imu_rate_hz`` with its accelerometer — the true acceleration plus a
constant bias and white noise, integrated — and updated with the external position its
companion forwards (the decoded ODOMETRY: NED position, covariance, and the estimate's
time). That time is in the past (the round's time; the station took the round's latency
to answer), so the filter keeps a history of its states and IMU inputs and fuses a
measurement *at its own time*, then re-predicts to now through the stored IMU samples
(the delayed-horizon scheme of ArduPilot's EKF3). What latency then costs is only the IMU
error accumulated over it, not v × latency.

:class:`FlightSim` flies the swarm: the scenario's motion model is the *plan*; with
``guidance = "truth"`` the UAVs fly it exactly, with ``"onboard"`` each is steered by a
guidance law on its autopilot's estimate, a = a_plan + kp (p_plan − p̂) + kd (v_plan − v̂)
(perfect actuation: the truth's acceleration is the command), so truth leaves the plan by
the estimation error and its latency.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import update as kf_update

from scenarios.model import Scenario
from scenarios.motion import SwarmMotion
from swarmloc.errors import ScenarioError

__all__ = ["AutopilotBank", "FlightSim"]

_HISTORY_S = 5.0  # how far back a delayed measurement may reach
_INIT_STD_M = 2.0  # the autopilots start from the plan with this uncertainty (a last fix)
_BIAS_WALK = 1e-3  # m/s² per √s: the bias the filter lets drift (it is constant in the simulation)


def _ins_matrices(dt: float, accel_std: float, bias_walk: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F, B, Q of the state (position, velocity, accelerometer bias), 9 per UAV, NED, driven
    by the measured acceleration u: p' = v, v' = u − b, b' = white (a slow random walk).

    Q: the accelerometer's noise as piecewise-constant white acceleration per axis
    (filterpy's ``Q_discrete_white_noise``, dim 2) on (p, v), and the bias's walk.
    """
    I3, Z3 = np.eye(3), np.zeros((3, 3))
    F = np.block([[I3, dt * I3, -0.5 * dt * dt * I3], [Z3, I3, -dt * I3], [Z3, Z3, I3]])
    B = np.vstack([0.5 * dt * dt * I3, dt * I3, Z3])
    Q = np.zeros((9, 9))
    Q[:6, :6] = np.kron(Q_discrete_white_noise(dim=2, dt=dt, var=accel_std**2), I3)
    Q[6:, 6:] = bias_walk**2 * dt * I3
    return F, B, Q


class AutopilotBank:
    """Every UAV's navigation filter: IMU-driven prediction, delayed external positions.

    One filter per UAV (state: NED position, velocity, accelerometer bias), predicted together (the same F, B, Q
    for all; ``x ← F x + B u``, ``P ← F P Fᵀ + Q`` as filterpy's ``predict``) and updated
    one at a time with filterpy's ``update``. A history of states and IMU inputs over
    the last ``_HISTORY_S`` lets a measurement be fused at its own time and the filter
    re-predicted to now (module docstring).

    Parameters
    ----------
    positions, velocities : ndarray (L, 3) — the initial estimates.
    dt_s : float — the IMU period.
    accel_std_mps2 : float — what the filters assume of their accelerometers' error.
    """

    def __init__(
        self, positions: np.ndarray, velocities: np.ndarray, *, dt_s: float, accel_std_mps2: float,
        bias_std_mps2: float,
    ) -> None:
        L = positions.shape[0]
        self.x = np.hstack([positions, velocities, np.zeros((L, 3))]).astype(float)
        self.P = np.tile(np.diag([_INIT_STD_M**2] * 3 + [1.0] * 3 + [max(bias_std_mps2, 1e-4) ** 2] * 3), (L, 1, 1))
        self.F, self.B, self.Q = _ins_matrices(dt_s, accel_std_mps2, _BIAS_WALK)
        self.H = np.hstack([np.eye(3), np.zeros((3, 6))])
        self.dt_s = dt_s
        self.step = 0  # IMU steps since t = 0
        n = int(_HISTORY_S / dt_s) + 2
        self._hx = np.zeros((n, L, 9))
        self._hP = np.zeros((n, L, 9, 9))
        self._hu = np.zeros((n, L, 3))
        self.fused = np.zeros(L, dtype=int)
        self.rejected = np.zeros(L, dtype=int)

    def predict(self, accel_measured: np.ndarray) -> None:
        """One IMU step for every UAV; ``accel_measured`` shape (L, 3)."""
        k = self.step % len(self._hx)
        self._hx[k], self._hP[k], self._hu[k] = self.x, self.P, accel_measured
        self.x = self.x @ self.F.T + accel_measured @ self.B.T
        self.P = self.F @ self.P @ self.F.T + self.Q
        self.step += 1

    def fuse(self, uav: int, t_meas: float, position: np.ndarray, cov: np.ndarray) -> bool:
        """Fuse UAV ``uav``'s external position of time ``t_meas``; ``False`` if unusable or too old."""
        if not (np.isfinite(position).all() and np.isfinite(cov).all()):
            self.rejected[uav] += 1
            return False
        back = self.step - round(t_meas / self.dt_s)  # IMU steps since the measurement
        n = len(self._hx)
        if back >= min(n, self.step + 1):
            self.rejected[uav] += 1
            return False
        z = np.asarray(position, dtype=float).reshape(3, 1)
        if back <= 0:
            x, P = kf_update(self.x[uav].reshape(9, 1), self.P[uav], z, cov, self.H)
            self.x[uav], self.P[uav] = x[:, 0], P
        else:
            k0 = self.step - back
            x, P = kf_update(self._hx[k0 % n, uav].reshape(9, 1), self._hP[k0 % n, uav], z, cov, self.H)
            x = x[:, 0]
            for k in range(k0, self.step):  # re-predict through the stored IMU samples
                self._hx[k % n, uav], self._hP[k % n, uav] = x, P
                x = self.F @ x + self.B @ self._hu[k % n, uav]
                P = self.F @ P @ self.F.T + self.Q
            self.x[uav], self.P[uav] = x, P
        self.fused[uav] += 1
        return True


class FlightSim:
    """The swarm flying its plan, by truth or by its autopilots' estimates (module docstring).

    Positions are NED, shape (L, 3). ``plan`` is the scenario's motion model, a copy of the
    swarm's advanced round by round exactly as the swarm advances its own (same draws, so
    at the rounds' times the plan *is* the swarm's uncontrolled flight, bit for bit).
    Between two rounds the reference is the straight segment between them; the truth is
    integrated from its acceleration as the IMU sees it (``p += v dt + a dt²/2``), and with
    ``guidance = "truth"`` that acceleration is the one impulse per round that lands the
    UAV on the plan's next round position exactly — so the air side's truth, and every
    number of a truth-guided run, is that of a run without autopilots.
    """

    def __init__(self, scenario: Scenario) -> None:
        a = scenario.autopilot
        self.scenario = scenario
        self.guidance = a.guidance
        self.dt_s = 1.0 / a.imu_rate_hz
        self.period_s = float(scenario.rounds.period_s)
        self.steps = round(self.period_s / self.dt_s)
        if self.steps < 1 or abs(self.steps * self.dt_s - self.period_s) > 1e-9:
            raise ScenarioError(
                f"autopilot.imu_rate_hz × rounds.period_s must be a whole number of IMU samples per round; "
                f"got {a.imu_rate_hz:g} × {self.period_s:g}"
            )
        self.kp, self.kd = a.kp, a.kd
        self.accel_noise = a.accel_noise_mps2
        self.plan = SwarmMotion.from_scenario(scenario)
        rng = scenario.rng("autopilot")
        self._rng = rng
        L = scenario.size
        self.bias = rng.normal(scale=a.accel_bias_mps2, size=(L, 3)) if a.accel_bias_mps2 > 0 else np.zeros((L, 3))
        f = scenario.frame
        self._to_ned, self._vel_to_ned = f.to_ned, f.velocity_to_ned
        self.step = 0  # IMU steps since t = 0
        self.t_s = 0.0
        p0, v0 = self._plan_state()
        self.p_true, self.v_true = p0.copy(), v0.copy()
        self._seg = (0, p0, p0, np.zeros_like(p0))  # (first step, start, end, velocity)
        self._v_seg_prev = v0.copy()
        self.p_plan, self.v_plan = p0.copy(), v0.copy()
        start = self.p_true + rng.normal(scale=_INIT_STD_M, size=(L, 3))
        self.autopilots = AutopilotBank(
            start, self.v_true.copy(), dt_s=self.dt_s, accel_std_mps2=max(a.accel_noise_mps2, 1e-3),
            bias_std_mps2=a.accel_bias_mps2,
        )

    def _plan_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self._to_ned(self.plan.positions), self._vel_to_ned(self.plan.velocities)

    def _next_segment(self) -> None:
        """The plan's next round: advanced as the swarm advances its motion (same dt)."""
        k = self.step // self.steps + 1  # the round this segment ends at
        start = self._seg[2]
        self.plan.advance(k * self.period_s - self.plan.t_s)
        end, _ = self._plan_state()
        self._v_seg_prev = self._seg[3]
        self._seg = (self.step, start, end, (end - start) / self.period_s)

    @property
    def estimates(self) -> np.ndarray:
        """The autopilots' position estimates, shape (L, 3)."""
        return self.autopilots.x[:, :3].copy()

    def box_positions(self) -> np.ndarray:
        """Truth in the box's coordinates (what the motion model and the air side use)."""
        p = self.p_true.copy()
        p[:, 2] = -p[:, 2] - self.scenario.frame.floor_alt_m
        return p

    def box_velocities(self) -> np.ndarray:
        v = self.v_true.copy()
        v[:, 2] = -v[:, 2]
        return v

    def advance(self, t_s: float) -> None:
        """Fly to ``t_s`` in IMU steps (a time already passed is a no-op)."""
        if not math.isfinite(t_s):
            raise ScenarioError(f"FlightSim.advance t_s must be finite; got {t_s!r}")
        L = self.scenario.size
        dt, n = self.dt_s, self.steps
        while (self.step + 1) * dt <= t_s + 1e-9:
            if self.step % n == 0:
                self._next_segment()
            first, start, end, v_seg = self._seg
            j = self.step - first  # steps into the segment
            # the reference: the plan's straight segment between its two rounds
            p_ref = start + v_seg * (j * dt)
            if self.guidance == "truth":
                if j == 0:  # the one impulse that lands the truth on the plan's next round
                    v_new = (end - self.p_true - 0.5 * self.v_true * dt) / ((n - 0.5) * dt)
                    a_true = (v_new - self.v_true) / dt
                else:
                    a_true = np.zeros((L, 3))
            else:
                x = self.autopilots.x
                a_ff = (v_seg - self._v_seg_prev) / dt if j == 0 else 0.0
                a_true = a_ff + self.kp * (p_ref - x[:, :3]) + self.kd * (v_seg - x[:, 3:6])
            self.p_true = self.p_true + self.v_true * dt + 0.5 * a_true * dt * dt
            self.v_true = self.v_true + a_true * dt
            imu = a_true + self.bias + self._rng.normal(scale=self.accel_noise, size=(L, 3))
            self.autopilots.predict(imu)
            self.step += 1
            self.t_s = self.step * dt
            if self.guidance == "truth" and self.step % n == 0:
                self.p_true = end.copy()  # exact (float rounding only)
            self.p_plan = start + v_seg * ((j + 1) * dt)
            self.v_plan = v_seg

    def fuse(self, uav: int, t_meas: float, position: np.ndarray, cov: np.ndarray) -> bool:
        """UAV ``uav``'s autopilot fuses an external position (its ODOMETRY)."""
        return self.autopilots.fuse(uav, t_meas, position, cov)

    def errors(self) -> tuple[np.ndarray, np.ndarray]:
        """(onboard error |p̂ − truth|, flight error |truth − plan|), each shape (L,)."""
        onboard = np.linalg.norm(self.estimates - self.p_true, axis=1)
        flight = np.linalg.norm(self.p_true - self.p_plan, axis=1)
        return onboard, flight
