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
from collections import deque

import numpy as np
from filterpy.kalman import KalmanFilter

from scenarios.model import Scenario
from scenarios.motion import SwarmMotion
from swarmloc.errors import ScenarioError

__all__ = ["FlightSim", "SimAutopilot"]

_HISTORY_S = 5.0  # how far back a delayed measurement may reach
_INIT_STD_M = 2.0  # the autopilots start from the plan with this uncertainty (a last fix)


def _cv_matrices(dt: float, accel_std: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    I3 = np.eye(3)
    F = np.block([[I3, dt * I3], [np.zeros((3, 3)), I3]])
    B = np.vstack([0.5 * dt * dt * I3, dt * I3])
    Q = B @ B.T * accel_std**2
    return F, B, Q


class SimAutopilot:
    """One UAV's navigation filter: IMU-driven prediction, delayed external positions.

    Parameters
    ----------
    position, velocity : ndarray (3,)
        Initial estimate (NED).
    t_s : float
        Its time.
    dt_s : float
        IMU period.
    accel_std_mps2 : float
        What the filter assumes of its accelerometer's error (noise and bias) per axis.
    """

    def __init__(self, position: np.ndarray, velocity: np.ndarray, *, t_s: float, dt_s: float, accel_std_mps2: float) -> None:
        self.kf = KalmanFilter(dim_x=6, dim_z=3, dim_u=3)
        self.kf.x = np.concatenate([position, velocity]).reshape(6, 1).astype(float)
        self.kf.P = np.diag([_INIT_STD_M**2] * 3 + [1.0] * 3)
        self.kf.F, self.kf.B, self.kf.Q = _cv_matrices(dt_s, accel_std_mps2)
        self.kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        self.t_s = t_s
        self.dt_s = dt_s
        self._hist: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=int(_HISTORY_S / dt_s) + 2)
        self.fused = 0
        self.rejected = 0

    @property
    def position(self) -> np.ndarray:
        return self.kf.x[:3, 0].copy()

    @property
    def velocity(self) -> np.ndarray:
        return self.kf.x[3:, 0].copy()

    def predict(self, accel_measured: np.ndarray) -> None:
        """One IMU step of ``dt_s`` with the measured acceleration."""
        u = np.asarray(accel_measured, dtype=float).reshape(3, 1)
        self._hist.append((self.t_s, self.kf.x.copy(), self.kf.P.copy(), u))
        self.kf.predict(u=u)
        self.t_s += self.dt_s

    def fuse(self, t_meas: float, position: np.ndarray, cov: np.ndarray) -> bool:
        """Fuse an external position of time ``t_meas`` (<= now); ``False`` if too old or unusable."""
        if not (np.isfinite(position).all() and np.isfinite(cov).all()):
            self.rejected += 1
            return False
        hist = self._hist
        if t_meas >= self.t_s - 1e-9 or not hist:
            self.kf.update(np.asarray(position).reshape(3, 1), R=cov)
            self.fused += 1
            return True
        if t_meas < hist[0][0]:
            self.rejected += 1
            return False
        # the stored state at the IMU step nearest the measurement's time
        k = min(range(len(hist)), key=lambda i: abs(hist[i][0] - t_meas))
        _, x, P, _ = hist[k]
        later = list(hist)[k:]
        self.kf.x, self.kf.P = x.copy(), P.copy()
        self.kf.update(np.asarray(position).reshape(3, 1), R=cov)
        # re-predict to now through the same IMU samples, rewriting the history
        for _ in range(len(later)):
            hist.pop()
        t = later[0][0]
        for _, _, _, u in later:
            hist.append((t, self.kf.x.copy(), self.kf.P.copy(), u))
            self.kf.predict(u=u)
            t += self.dt_s
        self.fused += 1
        return True


class FlightSim:
    """The swarm flying its plan, by truth or by its autopilots' estimates (module docstring).

    Positions are NED, shape (L, 3). ``plan`` is the scenario's motion model (its own copy,
    drawn from the same streams as the swarm's, so the plan is the uncontrolled flight).
    """

    def __init__(self, scenario: Scenario) -> None:
        a = scenario.autopilot
        self.scenario = scenario
        self.guidance = a.guidance
        self.dt_s = 1.0 / a.imu_rate_hz
        self.kp, self.kd = a.kp, a.kd
        self.accel_noise = a.accel_noise_mps2
        self.plan = SwarmMotion.from_scenario(scenario)
        rng = scenario.rng("autopilot")
        self._rng = rng
        L = scenario.size
        self.bias = rng.normal(scale=a.accel_bias_mps2, size=(L, 3)) if a.accel_bias_mps2 > 0 else np.zeros((L, 3))
        f = scenario.frame
        self._to_ned, self._vel_to_ned = f.to_ned, f.velocity_to_ned
        self.t_s = 0.0
        self.p_plan, self.v_plan = self._plan_state()
        self.p_true, self.v_true = self.p_plan.copy(), self.v_plan.copy()
        accel_std = math.hypot(a.accel_noise_mps2 * math.sqrt(a.imu_rate_hz / 50.0), a.accel_bias_mps2) + 0.05
        start = self.p_true + rng.normal(scale=_INIT_STD_M, size=(L, 3))
        self.autopilots = [
            SimAutopilot(start[i], self.v_true[i], t_s=0.0, dt_s=self.dt_s, accel_std_mps2=accel_std) for i in range(L)
        ]

    def _plan_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self._to_ned(self.plan.positions), self._vel_to_ned(self.plan.velocities)

    @property
    def estimates(self) -> np.ndarray:
        """The autopilots' position estimates, shape (L, 3)."""
        return np.array([ap.position for ap in self.autopilots])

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
        while self.t_s + self.dt_s <= t_s + 1e-9:
            dt = self.dt_s
            p0, v0 = self.p_plan, self.v_plan
            self.plan.advance(dt)
            self.p_plan, self.v_plan = self._plan_state()
            if self.guidance == "truth":
                a_true = (self.v_plan - v0) / dt
                self.p_true, self.v_true = self.p_plan.copy(), self.v_plan.copy()
            else:
                est = np.array([np.concatenate([ap.position, ap.velocity]) for ap in self.autopilots])
                a_plan = (self.v_plan - v0) / dt
                # the command towards where the plan is *now*, from where we think we are
                a_true = a_plan + self.kp * (p0 - est[:, :3]) + self.kd * (v0 - est[:, 3:])
                self.p_true = self.p_true + self.v_true * dt + 0.5 * a_true * dt * dt
                self.v_true = self.v_true + a_true * dt
            imu = a_true + self.bias + self._rng.normal(scale=self.accel_noise, size=(L, 3))
            for i, ap in enumerate(self.autopilots):
                ap.predict(imu[i])
            self.t_s += dt

    def fuse(self, uav: int, t_meas: float, position: np.ndarray, cov: np.ndarray) -> bool:
        """Uav ``uav``'s autopilot fuses an external position (its ODOMETRY)."""
        return self.autopilots[uav].fuse(t_meas, position, cov)

    def errors(self) -> tuple[np.ndarray, np.ndarray]:
        """(onboard error |p̂ − truth|, flight error |truth − plan|), each shape (L,)."""
        onboard = np.linalg.norm(self.estimates - self.p_true, axis=1)
        flight = np.linalg.norm(self.p_true - self.p_plan, axis=1)
        return onboard, flight
