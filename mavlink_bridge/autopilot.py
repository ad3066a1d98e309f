"""Standard MAVLink to an autopilot: ODOMETRY, GPS_INPUT, VISION_POSITION_ESTIMATE.

What a companion computer hands a flight stack (ArduPilot EKF3 external navigation, PX4
EKF2 external vision, ArduPilot ``GPS_TYPE = 14``) is plain MAVLink 2 of the **common**
dialect (``pymavlink.dialects.v20.common``), unsigned as on a local serial link, so any
autopilot, ``mavlogdump.py`` and the C library mavgen makes from ``common.xml`` read it.
Values come in as SI typed arrays (:class:`NavFix`) and leave as packet bytes;
:class:`AutopilotDecoder` turns received bytes back into typed values (the simulated
autopilot flies on exactly the bytes a real one would get).

Conventions, from the message definitions in common.xml:

- ODOMETRY: ``frame_id = MAV_FRAME_LOCAL_NED`` (pose in the station's NED frame),
  ``child_frame_id = MAV_FRAME_BODY_FRD`` (velocity in the body frame: the NED velocity
  rotated by the attitude ``q``), ``time_usec`` the estimate's time on the swarm clock,
  ``pose_covariance`` / ``velocity_covariance`` the upper-right triangle of the 6×6
  covariance of (x, y, z, roll, pitch, yaw) / (vx, vy, vz, rollspeed, pitchspeed,
  yawspeed), row-major (21 floats), NaN where unknown (the attitude is not estimated here),
  ``reset_counter`` stepped when the estimate jumps (a re-anchored frame).
- GPS_INPUT: latitude / longitude / altitude of the NED position from the scenario's datum
  through pymap3d (WGS-84; ``alt`` is the height of the datum's kind — the scenario's
  datum altitude is WGS-84), accuracies from the covariance, fix type from the status.
- VISION_POSITION_ESTIMATE: NED position, attitude, the same 21-float pose covariance.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmloc.errors import ConfigError

__all__ = [
    "GPS_WEEK0",
    "MODES",
    "AutopilotDecoder",
    "AutopilotLink",
    "NavFix",
    "ReceivedFix",
    "encode_fix",
    "from_upper_triangle",
    "upper_triangle",
]

#: Forwarding modes of a companion.
MODES = ("odometry", "gps-input", "vision")

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
MAV_ESTIMATOR_TYPE_MOCAP = 6  # an external positioning system, as motion capture is
GPS_WEEK0 = 2400
"""GPS week of swarm-clock time 0 in GPS_INPUT (the simulation has no calendar)."""
_SECONDS_PER_WEEK = 604_800
# GPS_INPUT_IGNORE_FLAGS: HDOP | VDOP (no satellite geometry to report)
_GPS_IGNORE_DOP = 1 << 1 | 1 << 2
_TRIU = np.triu_indices(6)


def _common() -> Any:
    from pymavlink.dialects.v20 import common

    return common


def upper_triangle(cov6: np.ndarray) -> list[float]:
    """The 21 floats of a 6×6 covariance, upper triangle row-major (MAVLink's layout)."""
    c = np.asarray(cov6, dtype=np.float64)
    if c.shape != (6, 6):
        raise ConfigError(f"upper_triangle: covariance must be 6x6; got {c.shape}")
    return [float(v) for v in c[_TRIU]]


def from_upper_triangle(values: Sequence[float]) -> np.ndarray:
    """The symmetric 6×6 matrix of MAVLink's 21-float upper triangle."""
    out = np.zeros((6, 6))
    out[_TRIU] = np.asarray(values, dtype=np.float64)
    return out + np.triu(out, 1).T


@dataclass(frozen=True)
class NavFix:
    """One UAV's estimate as its companion forwards it (SI units, NED).

    Attributes
    ----------
    time_s : float — the estimate's time on the swarm clock.
    position, velocity : ndarray (3,) — NED [m], [m/s].
    position_cov : ndarray (3, 3) — [m²].
    velocity_std : float — per-axis [m/s]; NaN = unknown.
    status : int — NAV_STATUS code (0 localized, 1 ambiguous, 2 coasting).
    reset_counter : int — stepped when the estimate jumps.
    attitude_q : (w, x, y, z) body FRD → NED, the companion's attitude (level, north in the
        simulation, which has none; a real companion takes it from the autopilot's ATTITUDE).
    """

    time_s: float
    position: np.ndarray
    velocity: np.ndarray
    position_cov: np.ndarray
    velocity_std: float
    status: int
    reset_counter: int = 0
    attitude_q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)


def _rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix body → NED of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _pose_cov(fix: NavFix) -> np.ndarray:
    cov = np.full((6, 6), np.nan)  # attitude unknown
    cov[:3, :3] = fix.position_cov
    return cov


def _quality(status: int) -> int:
    # ODOMETRY.quality: 0 = failed, 100 = best
    return {0: 100, 1: 25, 2: 50}.get(int(status), 0)


def _fix_type(status: int) -> int:
    # GPS_FIX_TYPE: localized -> 3D fix; coasting (a prediction) -> 2D; ambiguous -> no fix
    return {0: 3, 2: 2, 1: 1}.get(int(status), 0)


def encode_fix(
    fix: NavFix,
    mav: Any,
    *,
    mode: str = "odometry",
    datum: tuple[float, float, float] | None = None,
) -> Any:
    """The common-dialect message object of ``fix`` (pack it with ``msg.pack(mav)``).

    ``mav`` is a ``pymavlink.dialects.v20.common.MAVLink`` (its ids and sequence are used);
    ``datum`` (lat °, lon °, alt m) is needed for ``mode="gps-input"``.
    """
    t_us = round(fix.time_s * 1e6)
    p, v = np.asarray(fix.position, float), np.asarray(fix.velocity, float)
    if mode == "odometry":
        v_body = _rotation(fix.attitude_q).T @ v
        vcov = np.full((6, 6), np.nan)
        vcov[:3, :3] = np.eye(3) * fix.velocity_std**2  # isotropic: the same in any frame
        return mav.odometry_encode(
            t_us, MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD, float(p[0]), float(p[1]), float(p[2]),
            [float(x) for x in fix.attitude_q], float(v_body[0]), float(v_body[1]), float(v_body[2]),
            math.nan, math.nan, math.nan, upper_triangle(_pose_cov(fix)), upper_triangle(vcov),
            int(fix.reset_counter) % 256, MAV_ESTIMATOR_TYPE_MOCAP, _quality(fix.status),
        )
    if mode == "vision":
        return mav.vision_position_estimate_encode(
            t_us, float(p[0]), float(p[1]), float(p[2]), 0.0, 0.0, 0.0, upper_triangle(_pose_cov(fix)),
            int(fix.reset_counter) % 256,
        )
    if mode == "gps-input":
        import pymap3d

        if datum is None:
            raise ConfigError("encode_fix: mode 'gps-input' needs the scenario's datum; got None")
        lat, lon, alt = pymap3d.ned2geodetic(float(p[0]), float(p[1]), float(p[2]), *datum)
        c = np.asarray(fix.position_cov, float)
        week, ms = divmod(round(fix.time_s * 1000), _SECONDS_PER_WEEK * 1000)
        fix_type = _fix_type(fix.status)
        return mav.gps_input_encode(
            t_us, 0, _GPS_IGNORE_DOP, ms, GPS_WEEK0 + week, fix_type,
            round(lat * 1e7), round(lon * 1e7), float(alt), 0.0, 0.0,
            float(v[0]), float(v[1]), float(v[2]),
            float(fix.velocity_std) if math.isfinite(fix.velocity_std) else 0.0,
            float(math.sqrt(c[0, 0] + c[1, 1])), float(math.sqrt(c[2, 2])),
            10 if fix_type == 3 else 0,  # a pseudo count: ArduPilot wants >= 6 for a 3-D fix
        )
    raise ConfigError(f"autopilot mode must be one of {', '.join(MODES)}; got {mode!r}")


class AutopilotLink:
    """Where one UAV's forwarded stream goes: a UDP peer and/or a ``.tlog``.

    Parameters
    ----------
    address : str or None — ``udpout:HOST:PORT`` of the autopilot (or its router).
    tlog_path : path or None — every packet sent, as a ``.tlog`` (8-byte big-endian µs + packet).
    sink : callable or None — also hand every packet's bytes here (the simulated autopilot).
    system_id, component_id : the companion's MAVLink ids (the vehicle's system id; 197 =
        MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, the component that sends external navigation).
    """

    def __init__(
        self,
        address: str | None,
        *,
        tlog_path: str | os.PathLike[str] | None = None,
        system_id: int = 1,
        component_id: int = 197,
        clock: Callable[[], float] | None = None,
        sink: Callable[[bytes], None] | None = None,
    ) -> None:
        import socket
        import time

        from mavlink_bridge.endpoint import parse_address
        from mavlink_bridge.tlog import TlogWriter

        self._clock = clock or time.time
        self._sink = sink
        self.mav = _common().MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.sent = 0
        self._sock = None
        self._peer = None
        if address is not None:
            mode, host, port = parse_address(address)
            if mode != "udpout":
                raise ConfigError(f"--autopilot address must be udpout:HOST:PORT; got {address!r}")
            family, _, _, _, self._peer = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
            self._sock = socket.socket(family, socket.SOCK_DGRAM)
            self._sock.setblocking(False)
        self._tlog = TlogWriter(tlog_path) if tlog_path is not None else None

    def send(self, msg: Any) -> bytes:
        """Pack and send one message; return its bytes."""
        packet = bytes(msg.pack(self.mav))
        if self._sock is not None:
            try:
                self._sock.sendto(packet, self._peer)
            except OSError:
                pass  # an autopilot that is not up yet: the stream is loss tolerant
        if self._tlog is not None:
            self._tlog.write(packet, timestamp_us=int(self._clock() * 1e6))
        if self._sink is not None:
            self._sink(packet)
        self.sent += 1
        return packet

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
        if self._tlog is not None:
            self._tlog.close()


@dataclass(frozen=True)
class ReceivedFix:
    """What an autopilot gets out of an ODOMETRY (SI, NED)."""

    time_s: float
    position: np.ndarray
    velocity_ned: np.ndarray
    position_cov: np.ndarray
    reset_counter: int
    quality: int
    system_id: int


class AutopilotDecoder:
    """Parse common-dialect bytes as an autopilot would; ODOMETRY → :class:`ReceivedFix`."""

    def __init__(self) -> None:
        self._mav = _common().MAVLink(None)
        self.other = 0
        self.bad = 0

    def feed(self, data: bytes) -> list[ReceivedFix]:
        out: list[ReceivedFix] = []
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises bare MAVError and friends
            self.bad += 1
            return out
        for m in msgs:
            if m.get_type() != "ODOMETRY" or m.frame_id != MAV_FRAME_LOCAL_NED:
                self.other += 1
                continue
            cov = from_upper_triangle(m.pose_covariance)[:3, :3]
            q = np.asarray(m.q, dtype=float)
            v = np.array([m.vx, m.vy, m.vz], dtype=float)
            if m.child_frame_id == MAV_FRAME_BODY_FRD and np.isfinite(q).all():
                v = _rotation(q) @ v
            out.append(ReceivedFix(
                time_s=m.time_usec / 1e6, position=np.array([m.x, m.y, m.z], dtype=float), velocity_ned=v,
                position_cov=cov, reset_counter=int(m.reset_counter), quality=int(m.quality),
                system_id=m.get_srcSystem(),
            ))
        return out
