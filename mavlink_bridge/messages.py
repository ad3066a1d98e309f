"""Typed SI-unit swarm messages, and a round's matrices split into them and put back.

========================  ========================  ==========================================
class                     MAVLink message           fields
========================  ========================  ==========================================
:class:`Poll`             ``SWARM_POLL``            round, num_uavs, schedule_seed, M, N,
                                                    delta_f_hz, carrier_hz, pilot_snr_db,
                                                    data_to_pilot_db
:class:`RangeReport`      ``SWARM_RANGE_REPORT``    round, rx, tx (n,), range_m (n,),
                                                    doppler_hz (n,), snr_db (n,), quality (n,),
                                                    chunk; 1 <= n <= 24
:class:`CompactReport`    ``SWARM_RANGE_COMPACT``   round, rx, tx (n,), range_m (n,), snr_db (n,),
                          (``_BASED`` for           chunk, clock_age; 1 <= n <= 49 (3 cm, 0 .. 1966 m;
                          pseudo-ranges,            based: n <= 48, 1966 m above the message's base;
                          ``_CLOCKED`` for          clocked, clock_age >= 1: ranges minus the clocks'
                          residuals)                predicted term, 0 .. 1966 m)
:class:`RoundEnd`         ``SWARM_ROUND_END``       round, num_uavs, reports_sent, links_sent,
                                                    truth_sent, sim_time_s
:class:`Truth`            ``SWARM_TRUTH_SIM_ONLY``  round, ids (n,), positions (n, 3),
                                                    velocities (n, 3), sim_time_s, chunk; n <= 9
:class:`ClockTruth`       ``SWARM_CLOCK_TRUTH_      round, ids (n,), offsets_s (n,), skews (n,),
                          SIM_ONLY``                chunk; n <= 17
:class:`Baro`             ``SWARM_BARO``            round, ids (n,), altitude_m (n,), chunk; n <= 40
:class:`NavEstimate`      ``SWARM_NAV_ESTIMATE``    round, time_s, ids (n,), positions (n, 3),
                                                    velocities (n, 3), position_cov (n, 3, 3),
                                                    velocity_std (n,), status (n,), epoch,
                                                    chunk; n <= 7 (station -> swarm)
:class:`ClockEstimate`    ``SWARM_CLOCK_ESTIMATE``  round, time_s, ids (n,), offsets_s (n,),
                                                    offset_std_s (n,), skews (n,), skew_std (n,),
                                                    chunk; n <= 10 (station -> swarm)
:class:`Heartbeat`        ``HEARTBEAT``             system_id, component_id, mav_type,
                                                    autopilot, system_status
========================  ========================  ==========================================

Frozen dataclasses validated in ``__post_init__`` (a bad field raises
:class:`~swarmloc.errors.ProtocolError` naming it). UAV ids are ints in ``0 .. 65534``
(``NO_UAV`` = 65535 is reserved); round numbers are uint32. :func:`encode_round` /
:func:`encode_truth` split a round's ``(L, L)`` matrices into messages (``encode_round``
in full or compact reports); :func:`assemble` puts reports of both kinds back into the
matrices, indexed ``[rx, tx]``, that ``localize`` expects.

Ranges are one-way *pseudo*-ranges: with the nodes' own clocks (``[clocks]``, issue 15)
a range is the distance plus c·(θ_rx − θ_tx), which may be negative or far beyond the
distance (1 µs of offset is 300 m). Reports carry values in ``[-MAX_RANGE_M,
MAX_RANGE_M]``; on the wire a full report counts its ranges from a base, and a compact
one whose ranges do not all lie in the span from 0 travels as ``SWARM_RANGE_COMPACT_BASED``
(:mod:`mavlink_bridge.codec`); :func:`encode_round` splits a receiver's links so that
every compact message's ranges fit its span.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np

from swarmloc.errors import ProtocolError, describe
from swarmloc.validate import check_int

__all__ = [
    "COMPACT_RANGE_SPAN_M",
    "COMPACT_RANGE_STEP_M",
    "CUSTOM_TYPES",
    "LINKS_PER_COMPACT",
    "LINKS_PER_COMPACT_BASED",
    "LINKS_PER_COMPACT_CLOCKED",
    "LINKS_PER_REPORT",
    "MAV_STATE_ACTIVE",
    "MAV_STATE_POWEROFF",
    "MAX_CLOCK_AGE",
    "MAX_RANGE_M",
    "MAX_ROUND",
    "MAX_UAV_ID",
    "NAV_STATUS",
    "NO_UAV",
    "PAIR_BACK_MAX_M",
    "PAIR_BACK_STEP_M",
    "REPORT_KINDS",
    "UAVS_PER_BARO",
    "UAVS_PER_CLOCK_ESTIMATE",
    "UAVS_PER_CLOCK_TRUTH",
    "UAVS_PER_NAV",
    "UAVS_PER_TRUTH",
    "Baro",
    "ClockEstimate",
    "ClockTruth",
    "CompactReport",
    "Heartbeat",
    "Message",
    "NavEstimate",
    "Poll",
    "RangeReport",
    "Report",
    "RoundEnd",
    "Truth",
    "assemble",
    "clock_estimate_arrays",
    "encode_baro",
    "encode_clock_estimate",
    "encode_clock_truth",
    "encode_nav",
    "encode_round",
    "encode_truth",
    "round_end",
]

_F32_MAX = float(np.finfo(np.float32).max)

#: Links carried by one SWARM_RANGE_REPORT (the largest that fits 255 payload bytes).
LINKS_PER_REPORT = 24
#: Links carried by one SWARM_RANGE_COMPACT (5 bytes each in its 245-byte ``links`` field).
LINKS_PER_COMPACT = 49
#: Links carried by one SWARM_RANGE_COMPACT_BASED (240 bytes of links beside its 4-byte
#: ``range_base``): the compact report of pseudo-ranges.
LINKS_PER_COMPACT_BASED = 48
#: Largest ``CompactReport.clock_age`` (uint8): rounds back to the clock estimate a
#: ``SWARM_RANGE_COMPACT_CLOCKED`` names.
MAX_CLOCK_AGE = 255
#: Links carried by one SWARM_RANGE_COMPACT_CLOCKED (240 bytes of links beside its clock_age and pairs).
LINKS_PER_COMPACT_CLOCKED = 48
#: Step [m] of a pair link's ``back`` (int8, -127 .. 127; SWARM_RANGE_COMPACT_CLOCKED).
PAIR_BACK_STEP_M = 0.05
#: Largest |back| a pair link carries [m].
PAIR_BACK_MAX_M = 127 * PAIR_BACK_STEP_M
#: Range step of SWARM_RANGE_COMPACT [m]: the quantization error is at most half of it.
COMPACT_RANGE_STEP_M = 0.03
#: Ranges up to this [m] above the message's base fit SWARM_RANGE_COMPACT (codes 0 .. 65533,
#: round to nearest); longer ones travel saturated and arrive as missing (``inf``), but
#: :func:`encode_round` never makes one (it splits a receiver's links by their span).
COMPACT_RANGE_SPAN_M = 65533.5 * COMPACT_RANGE_STEP_M
#: The two report messages ``encode_round`` can make.
REPORT_KINDS = ("full", "compact")
#: UAVs carried by one SWARM_TRUTH_SIM_ONLY.
UAVS_PER_TRUTH = 9
#: Nodes carried by one SWARM_CLOCK_TRUTH_SIM_ONLY.
UAVS_PER_CLOCK_TRUTH = 17
#: Nodes carried by one SWARM_CLOCK_ESTIMATE (the uplink).
UAVS_PER_CLOCK_ESTIMATE = 10
#: Largest clock offset either clock message carries [s] (1e12 ps on the wire).
MAX_CLOCK_OFFSET_S = 1.0
#: UAVs carried by one SWARM_BARO.
UAVS_PER_BARO = 40
#: UAVs carried by one SWARM_NAV_ESTIMATE (the uplink).
UAVS_PER_NAV = 7
#: SWARM_NAV_ESTIMATE status codes.
NAV_STATUS = {"localized": 0, "ambiguous": 1, "coasting": 2, "lost": 3}
#: Largest valid UAV id; ``NO_UAV`` is reserved.
MAX_UAV_ID = 65534
NO_UAV = 65535
MAX_ROUND = 2**32 - 1
#: Largest range magnitude accepted on either side of the wire (anything above is a bug
#: upstream); a pseudo-range may be as negative.
MAX_RANGE_M = 1.0e6

MAV_STATE_ACTIVE = 4
MAV_STATE_POWEROFF = 7
"""``MAV_STATE`` (common.xml) of a HEARTBEAT: running, and — from the swarm — its run is over."""


# --------------------------------------------------------------------------- typed messages


def _check_int(owner: str, name: str, value: Any, lo: int, hi: int) -> int:
    return check_int(f"{owner}.{name}", value, lo=lo, hi=hi, error=ProtocolError)


def _check_real(owner: str, name: str, value: Any, *, positive: bool = False, f32: bool = False) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ProtocolError(f"{owner}.{name} must be a finite number; got {describe(value)}") from None
    if not math.isfinite(out) or (positive and out <= 0.0) or (f32 and abs(out) > _F32_MAX):
        what = "a finite number > 0" if positive else "a finite number"
        if f32:
            what += f" of magnitude <= {_F32_MAX:.4g} (float32)"
        raise ProtocolError(f"{owner}.{name} must be {what}; got {describe(value)}")
    return out


def _check_time(owner: str, value: Any, name: str = "sim_time_s") -> float:
    """A time in seconds that the wire carries as uint64 µs."""
    t = _check_real(owner, name, value)
    if t < 0.0 or t * 1e6 >= 2.0**64:
        raise ProtocolError(f"{owner}.{name} must be >= 0 and < 1.8e13 s; got {describe(value)}")
    return t


def _set_round_chunk(owner: str, msg: Any) -> None:
    """A chunked message's ``round`` (uint32) and ``chunk`` (uint16), checked and set."""
    object.__setattr__(msg, "round", _check_int(owner, "round", msg.round, 0, MAX_ROUND))
    object.__setattr__(msg, "chunk", _check_int(owner, "chunk", msg.chunk, 0, 65535))


def _set_ids(owner: str, msg: Any, max_n: int) -> int:
    """A per-UAV message's ``ids``, checked and set; returns their count."""
    ids = _check_ids(owner, "ids", msg.ids, max_n=max_n)
    object.__setattr__(msg, "ids", ids)
    return int(ids.shape[0])


def _check_ids(owner: str, name: str, value: Any, *, max_n: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 1 or not 1 <= arr.shape[0] <= max_n:
        raise ProtocolError(
            f"{owner}.{name} must be a 1-D array of 1..{max_n} UAV ids; got shape {arr.shape}"
        )
    if arr.dtype.kind not in "iu":
        raise ProtocolError(f"{owner}.{name} must hold integer UAV ids; got dtype {arr.dtype}")
    if arr.min() < 0 or arr.max() > MAX_UAV_ID:
        raise ProtocolError(f"{owner}.{name} must hold ids in [0, {MAX_UAV_ID}]; got {describe(arr)}")
    arr = arr.astype(np.uint16)
    if np.unique(arr).shape[0] != arr.shape[0]:
        raise ProtocolError(f"{owner}.{name} must not repeat an id; got {describe(arr)}")
    return arr


def _check_float_array(owner: str, name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ProtocolError(f"{owner}.{name} must have shape {shape}; got {arr.shape}")
    return arr


def make_unchecked(cls: type, **values: Any) -> Any:
    """Build a frozen dataclass from already-validated values, skipping ``__post_init__``."""
    obj = object.__new__(cls)
    object.__setattr__(obj, "__dict__", values)
    return obj


@dataclass(frozen=True, eq=False)
class Poll:
    """Ground station -> swarm: start polling round ``round`` (``SWARM_POLL``).

    Attributes
    ----------
    round : int
        Round number (uint32).
    num_uavs : int
        Number of UAVs L in the round (ids ``0 .. L-1``), 1..65535.
    schedule_seed : int
        Seed of the round's transmit order (uint32): node k transmits in slot
        ``numpy.random.default_rng(seed).permutation(nodes)``.index(k), one OTFS frame
        each (``scenarios.air.slot_times``); the station sends the round number.
    M, N : int
        OTFS delay and Doppler bins, 1..65535.
    delta_f_hz, carrier_hz : float
        Subcarrier spacing and carrier [Hz], > 0 (sent as float32 / float64).
    pilot_snr_db, data_to_pilot_db : float
        Pilot SNR and data-to-pilot power ratio [dB] (float32 on the wire).
    """

    round: int
    num_uavs: int
    schedule_seed: int
    M: int
    N: int
    delta_f_hz: float
    carrier_hz: float
    pilot_snr_db: float
    data_to_pilot_db: float

    def __post_init__(self) -> None:
        o = "Poll"
        set_ = object.__setattr__
        set_(self, "round", _check_int(o, "round", self.round, 0, MAX_ROUND))
        set_(self, "num_uavs", _check_int(o, "num_uavs", self.num_uavs, 1, NO_UAV))
        set_(self, "schedule_seed", _check_int(o, "schedule_seed", self.schedule_seed, 0, 2**32 - 1))
        set_(self, "M", _check_int(o, "M", self.M, 1, 65535))
        set_(self, "N", _check_int(o, "N", self.N, 1, 65535))
        set_(self, "delta_f_hz", _check_real(o, "delta_f_hz", self.delta_f_hz, positive=True, f32=True))
        set_(self, "carrier_hz", _check_real(o, "carrier_hz", self.carrier_hz, positive=True))
        set_(self, "pilot_snr_db", _check_real(o, "pilot_snr_db", self.pilot_snr_db, f32=True))
        set_(self, "data_to_pilot_db", _check_real(o, "data_to_pilot_db", self.data_to_pilot_db, f32=True))


def _check_links(report: Any, o: str, max_n: int) -> tuple[np.ndarray, np.ndarray]:
    """A report's header (round, rx, chunk: set on it) and its tx ids and ranges, checked
    alike for every report message; returns (tx, range_m)."""
    set_ = object.__setattr__
    set_(report, "round", _check_int(o, "round", report.round, 0, MAX_ROUND))
    set_(report, "rx", _check_int(o, "rx", report.rx, 0, MAX_UAV_ID))
    set_(report, "chunk", _check_int(o, "chunk", report.chunk, 0, 65535))
    tx = _check_ids(o, "tx", report.tx, max_n=max_n)
    if np.any(tx == report.rx):
        raise ProtocolError(f"{o}.tx must not contain rx={report.rx}; got {describe(tx)}")
    rng = _check_float_array(o, "range_m", report.range_m, (tx.shape[0],))
    if np.any(np.isnan(rng)) or np.any(rng == -np.inf) or np.any(np.isfinite(rng) & (np.abs(rng) > MAX_RANGE_M)):
        raise ProtocolError(
            f"{o}.range_m must hold (pseudo-)ranges in [-{MAX_RANGE_M:g}, {MAX_RANGE_M:g}] m or inf (missing); "
            f"got {describe(rng)}"
        )
    return tx, rng


@dataclass(frozen=True, eq=False)
class RangeReport:
    """Links measured by one receiver in one round (``SWARM_RANGE_REPORT``).

    Attributes
    ----------
    round : int
        Round number (uint32).
    rx : int
        Receiving UAV id, 0..65534.
    tx : ndarray of uint16, shape (n,)
        Transmitting UAV ids, unique, none equal to ``rx``; 1 <= n <= 24.
    range_m : ndarray of float64, shape (n,)
        One-way (pseudo-)ranges [m]; ``np.inf`` = link heard without a valid range. Finite
        values must lie in ``[-MAX_RANGE_M, MAX_RANGE_M]``; NaN is rejected.
    doppler_hz : ndarray of float64, shape (n,)
        Doppler shift [Hz]; NaN = unknown, +-inf = beyond +-32766.5 Hz.
    snr_db : ndarray of float64, shape (n,)
        Post-detection SNR [dB]; NaN = unknown, +-inf = beyond +-63.25 dB.
    quality : ndarray of uint8, shape (n,)
        Producer-defined quality flags (0 = none).
    chunk : int
        Index of this report among receiver ``rx``'s reports of the round (uint16).
    """

    round: int
    rx: int
    tx: np.ndarray
    range_m: np.ndarray
    doppler_hz: np.ndarray
    snr_db: np.ndarray
    quality: np.ndarray
    chunk: int = 0

    def __post_init__(self) -> None:
        o = "RangeReport"
        set_ = object.__setattr__
        tx, rng = _check_links(self, o, LINKS_PER_REPORT)
        n = tx.shape[0]
        quality = np.asarray(self.quality)
        if quality.shape != (n,) or quality.dtype.kind not in "iu" or (
            n and (quality.min() < 0 or quality.max() > 255)
        ):
            raise ProtocolError(
                f"{o}.quality must be {n} integers in [0, 255]; got {describe(quality)}"
            )
        set_(self, "tx", tx)
        set_(self, "range_m", rng)
        set_(self, "doppler_hz", _check_float_array(o, "doppler_hz", self.doppler_hz, (n,)))
        set_(self, "snr_db", _check_float_array(o, "snr_db", self.snr_db, (n,)))
        set_(self, "quality", quality.astype(np.uint8))


@dataclass(frozen=True, eq=False)
class CompactReport:
    """Links measured by one receiver in one round, compactly (``SWARM_RANGE_COMPACT``).

    The same links as :class:`RangeReport` in about half the bytes: ranges in steps of
    ``COMPACT_RANGE_STEP_M`` (3 cm, error <= 1.5 cm) over ``COMPACT_RANGE_SPAN_M``
    (1966 m) above the message's base, SNR in 0.5 dB steps, no Doppler and no quality flags.

    Attributes
    ----------
    round : int
        Round number (uint32).
    rx : int
        Receiving UAV id, 0..65534.
    tx : ndarray of uint16, shape (n,)
        Transmitting UAV ids, unique, none equal to ``rx``; 1 <= n <= 49 (48 if based).
    range_m : ndarray of float64, shape (n,)
        One-way (pseudo-)ranges [m]; ``np.inf`` = heard without a valid range. Finite
        values must lie in ``[-MAX_RANGE_M, MAX_RANGE_M]``. If they all lie in
        ``[0, COMPACT_RANGE_SPAN_M)`` the report is a ``SWARM_RANGE_COMPACT``; else it is
        a ``SWARM_RANGE_COMPACT_BASED`` (at most 48 links) whose base is the floor of the
        smallest (in mm), and those beyond ``COMPACT_RANGE_SPAN_M`` above it are sent
        saturated and decode as ``inf``. NaN is rejected.
    snr_db : ndarray of float64, shape (n,)
        Post-detection SNR [dB]; NaN = unknown, +-inf = beyond +-63.25 dB.
    chunk : int
        Index of this report among receiver ``rx``'s compact reports of the round (uint16).
    clock_age : int
        0 (default): ``range_m`` are the measured (pseudo-)ranges. 1 .. 255: they are the
        residuals after the clocks' term predicted from the station's clock estimate of
        round ``round - clock_age`` was removed (``SWARM_RANGE_COMPACT_CLOCKED``, issue 15);
        finite ones must then lie in ``[0, COMPACT_RANGE_SPAN_M)``; at most 48 links.
    back_m : ndarray of float64, shape (n,), or None
        ``clock_age`` >= 1 only: per link, the reverse link's residual minus this one's [m]
        (a *pair link*: the reverse tx <- rx is ``range_m + back_m``), NaN = none; the pair
        links come first, |back| <= ``PAIR_BACK_MAX_M``, and their SNR is not carried.
        None (default): none.
    """

    round: int
    rx: int
    tx: np.ndarray
    range_m: np.ndarray
    snr_db: np.ndarray
    chunk: int = 0
    clock_age: int = 0
    back_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        o = "CompactReport"
        set_ = object.__setattr__
        tx, rng = _check_links(self, o, LINKS_PER_COMPACT)
        n = tx.shape[0]
        set_(self, "tx", tx)
        set_(self, "range_m", rng)
        set_(self, "snr_db", _check_float_array(o, "snr_db", self.snr_db, (n,)))
        set_(self, "clock_age", _check_int(o, "clock_age", self.clock_age, 0, MAX_CLOCK_AGE))
        fin = rng[np.isfinite(rng)]
        if self.clock_age and fin.size and (fin.min() < 0.0 or fin.max() >= COMPACT_RANGE_SPAN_M):
            raise ProtocolError(
                f"{o}.range_m with clock_age {self.clock_age} (residuals) must lie in [0, {COMPACT_RANGE_SPAN_M:g}) m "
                f"or be inf; got {describe(rng)}"
            )
        if self.clock_age and n > LINKS_PER_COMPACT_CLOCKED:
            raise ProtocolError(f"{o}.tx with clock_age must hold at most {LINKS_PER_COMPACT_CLOCKED} links; got {n}")
        if self.back_m is not None:
            back = _check_float_array(o, "back_m", self.back_m, (n,))
            has = ~np.isnan(back)
            if not self.clock_age or np.any(has[1:] & ~has[:-1]) or np.any(np.abs(back[has]) > PAIR_BACK_MAX_M + 1e-9):
                raise ProtocolError(
                    f"{o}.back_m must be NaN or within +-{PAIR_BACK_MAX_M:g} m, the pair links first, and only with "
                    f"clock_age >= 1; got {describe(back)} with clock_age {self.clock_age}"
                )
            set_(self, "back_m", back)


@dataclass(frozen=True, eq=False)
class RoundEnd:
    """All reports of a round have been sent (``SWARM_ROUND_END``).

    Attributes
    ----------
    round : int
        Round number (uint32).
    num_uavs : int
        Number of UAVs L in the round, 1..65535.
    reports_sent, links_sent : int
        Number of range messages (:class:`RangeReport` and :class:`CompactReport`
        together), and links in them, sent (uint32).
    truth_sent : int
        Number of :class:`Truth` messages sent (uint16; 0 outside simulation).
    sim_time_s : float
        Simulation time of the round [s], >= 0 (microseconds on the wire).
    """

    round: int
    num_uavs: int
    reports_sent: int
    links_sent: int
    truth_sent: int
    sim_time_s: float

    def __post_init__(self) -> None:
        o = "RoundEnd"
        set_ = object.__setattr__
        set_(self, "round", _check_int(o, "round", self.round, 0, MAX_ROUND))
        set_(self, "num_uavs", _check_int(o, "num_uavs", self.num_uavs, 1, NO_UAV))
        set_(self, "reports_sent", _check_int(o, "reports_sent", self.reports_sent, 0, 2**32 - 1))
        set_(self, "links_sent", _check_int(o, "links_sent", self.links_sent, 0, 2**32 - 1))
        set_(self, "truth_sent", _check_int(o, "truth_sent", self.truth_sent, 0, 65535))
        set_(self, "sim_time_s", _check_time(o, self.sim_time_s))


@dataclass(frozen=True, eq=False)
class Truth:
    """SIMULATION ONLY: ground truth of up to 9 UAVs (``SWARM_TRUTH_SIM_ONLY``).

    Used for scoring, never for estimation.

    Attributes
    ----------
    round : int
        Round number (uint32).
    ids : ndarray of uint16, shape (n,)
        UAV ids, unique; 1 <= n <= 9.
    positions : ndarray of float64, shape (n, 3)
        Positions [m] in the simulation frame (float32 on the wire; NaN/inf pass through).
    velocities : ndarray of float64, shape (n, 3)
        Velocities [m/s] in the simulation frame.
    sim_time_s : float
        Simulation time of the sample [s], >= 0.
    chunk : int
        Index of this message among the round's truth messages (uint16).
    """

    round: int
    ids: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    sim_time_s: float
    chunk: int = 0

    def __post_init__(self) -> None:
        o = "Truth"
        set_ = object.__setattr__
        _set_round_chunk(o, self)
        n = _set_ids(o, self, UAVS_PER_TRUTH)
        for name in ("positions", "velocities"):
            arr = _check_float_array(o, name, getattr(self, name), (n, 3))
            if np.any(np.isfinite(arr) & (np.abs(arr) > _F32_MAX)):
                raise ProtocolError(
                    f"{o}.{name} must have finite values of magnitude <= {_F32_MAX:.4g} (float32); "
                    f"got {describe(arr)}"
                )
            set_(self, name, arr)
        set_(self, "sim_time_s", _check_time(o, self.sim_time_s))


@dataclass(frozen=True, eq=False)
class Baro:
    """Barometric altitudes of up to 40 UAVs (``SWARM_BARO``).

    Attributes
    ----------
    round : int
        Round number (uint32).
    ids : ndarray of uint16, shape (n,)
        UAV ids, unique; 1 <= n <= 40.
    altitude_m : ndarray of float64, shape (n,)
        Baro altitude [m], up, with the offset all UAVs share (float32 on the wire).
    chunk : int
        Index of this message among the round's baro messages (uint16).
    """

    round: int
    ids: np.ndarray
    altitude_m: np.ndarray
    chunk: int = 0

    def __post_init__(self) -> None:
        o = "Baro"
        set_ = object.__setattr__
        _set_round_chunk(o, self)
        n = _set_ids(o, self, UAVS_PER_BARO)
        alt = _check_float_array(o, "altitude_m", self.altitude_m, (n,))
        if np.any(np.isfinite(alt) & (np.abs(alt) > _F32_MAX)):
            raise ProtocolError(f"{o}.altitude_m must have magnitude <= {_F32_MAX:.4g} (float32); got {describe(alt)}")
        set_(self, "altitude_m", alt)


def _check_offsets(owner: str, name: str, value: Any, n: int) -> np.ndarray:
    arr = _check_float_array(owner, name, value, (n,))
    if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > MAX_CLOCK_OFFSET_S):
        raise ProtocolError(
            f"{owner}.{name} must hold finite clock offsets within +-{MAX_CLOCK_OFFSET_S:g} s; got {describe(arr)}"
        )
    return arr


def _check_skews(owner: str, name: str, value: Any, n: int, *, std: bool = False) -> np.ndarray:
    arr = _check_float_array(owner, name, value, (n,))
    ppm = arr * 1e6
    bad = np.isinf(arr) | (np.abs(ppm) > _F32_MAX) if std else ~np.isfinite(arr) | (np.abs(ppm) > _F32_MAX)
    if std:
        bad |= arr < 0.0
    if np.any(bad):
        what = "standard deviations >= 0 or NaN (unknown)" if std else "finite skews"
        raise ProtocolError(f"{owner}.{name} must hold {what} (float32 ppm on the wire); got {describe(arr)}")
    return arr


@dataclass(frozen=True, eq=False)
class ClockTruth:
    """SIMULATION ONLY: the true clocks of up to 17 nodes (``SWARM_CLOCK_TRUTH_SIM_ONLY``).

    Used for scoring the station's clock estimate, never for estimation.

    Attributes
    ----------
    round : int
        Round number (uint32); the clocks are those at its start (its ``sim_time``).
    ids : ndarray of uint16, shape (n,)
        Node ids (UAVs, then beacons), unique; 1 <= n <= 17.
    offsets_s : ndarray of float64, shape (n,)
        θ_k: the node's clock minus true time [s], within +-1 s (1 ps on the wire).
    skews : ndarray of float64, shape (n,)
        s_k: fractional frequency error (1e-6 = 1 ppm; float32 ppm on the wire).
    chunk : int
        Index of this message among the round's clock truth messages (uint16).
    """

    round: int
    ids: np.ndarray
    offsets_s: np.ndarray
    skews: np.ndarray
    chunk: int = 0

    def __post_init__(self) -> None:
        o = "ClockTruth"
        set_ = object.__setattr__
        _set_round_chunk(o, self)
        n = _set_ids(o, self, UAVS_PER_CLOCK_TRUTH)
        set_(self, "offsets_s", _check_offsets(o, "offsets_s", self.offsets_s, n))
        set_(self, "skews", _check_skews(o, "skews", self.skews, n))


@dataclass(frozen=True, eq=False)
class ClockEstimate:
    """Ground station -> swarm: estimated clocks of up to 10 nodes (``SWARM_CLOCK_ESTIMATE``).

    The swarm's shared time base, a by-product of the two-way ranges: node k's shared
    time is its own clock minus ``offsets_s[k] + skews[k]·(t − time_s)``. Only
    differences between nodes are observable (mean-zero gauge over the nodes measured).

    Attributes
    ----------
    round : int
        Round the estimate comes from (uint32).
    time_s : float
        Swarm clock time of the estimate [s] (the round's ``sim_time``; us on the wire).
    ids : ndarray of uint16, shape (n,)
        Node ids, unique; 1 <= n <= 10.
    offsets_s : ndarray of float64, shape (n,)
        Offsets [s] within +-1 s (1 ps on the wire).
    offset_std_s : ndarray of float64, shape (n,)
        Their σ [s] (float32); NaN = unknown.
    skews, skew_std : ndarray of float64, shape (n,)
        Skews (fractional, 1e-6 = 1 ppm) and their σ (float32 ppm on the wire; σ NaN = unknown).
    chunk : int
        Index of this message among the round's clock estimate messages (uint16).
    """

    round: int
    time_s: float
    ids: np.ndarray
    offsets_s: np.ndarray
    offset_std_s: np.ndarray
    skews: np.ndarray
    skew_std: np.ndarray
    chunk: int = 0

    def __post_init__(self) -> None:
        o = "ClockEstimate"
        set_ = object.__setattr__
        _set_round_chunk(o, self)
        set_(self, "time_s", _check_time(o, self.time_s, "time_s"))
        n = _set_ids(o, self, UAVS_PER_CLOCK_ESTIMATE)
        set_(self, "offsets_s", _check_offsets(o, "offsets_s", self.offsets_s, n))
        std = _check_float_array(o, "offset_std_s", self.offset_std_s, (n,))
        if np.any(np.isinf(std)) or np.any(std < 0.0) or np.any(std > _F32_MAX):
            raise ProtocolError(f"{o}.offset_std_s must hold standard deviations >= 0 or NaN; got {describe(std)}")
        set_(self, "offset_std_s", std)
        set_(self, "skews", _check_skews(o, "skews", self.skews, n))
        set_(self, "skew_std", _check_skews(o, "skew_std", self.skew_std, n, std=True))


@dataclass(frozen=True, eq=False)
class NavEstimate:
    """Ground station -> swarm: tracked NED estimates of up to 7 UAVs (``SWARM_NAV_ESTIMATE``).

    Attributes
    ----------
    round : int
        Round the estimates come from (uint32).
    time_s : float
        Swarm clock time of the estimates [s] (the round's ``sim_time``; us on the wire).
    ids : ndarray of uint16, shape (n,)
        UAV ids, unique; 1 <= n <= 7.
    positions, velocities : ndarray of float64, shape (n, 3)
        NED position [m] (1 mm on the wire) and velocity [m/s] (1 cm/s); NaN = unknown.
    position_cov : ndarray of float64, shape (n, 3, 3)
        Position covariance [m²]; on the wire its standard deviations (1 mm, rounded up)
        and correlations (1/127); NaN diagonal = unknown.
    velocity_std : ndarray of float64, shape (n,)
        Per-axis RMS velocity standard deviation [m/s]; NaN = unknown.
    status : ndarray of uint8, shape (n,)
        :data:`NAV_STATUS` codes (0 localized, 1 ambiguous, 2 coasting, 3 lost).
    epoch : int
        Frame epoch (uint8), stepped when the station re-anchors its tracks.
    chunk : int
        Index of this message among the round's estimate messages (uint16).
    """

    round: int
    time_s: float
    ids: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    position_cov: np.ndarray
    velocity_std: np.ndarray
    status: np.ndarray
    epoch: int = 0
    chunk: int = 0

    def __post_init__(self) -> None:
        o = "NavEstimate"
        set_ = object.__setattr__
        _set_round_chunk(o, self)
        set_(self, "epoch", _check_int(o, "epoch", self.epoch, 0, 255))
        set_(self, "time_s", _check_time(o, self.time_s, "time_s"))
        n = _set_ids(o, self, UAVS_PER_NAV)
        pos = _check_float_array(o, "positions", self.positions, (n, 3))
        if np.any(np.abs(pos[np.isfinite(pos)]) > 2.1e6) or np.any(np.isinf(pos)):
            raise ProtocolError(f"{o}.positions must be within +-2.1e6 m or NaN; got {describe(pos)}")
        set_(self, "positions", pos)
        set_(self, "velocities", _check_float_array(o, "velocities", self.velocities, (n, 3)))
        set_(self, "position_cov", _check_float_array(o, "position_cov", self.position_cov, (n, 3, 3)))
        set_(self, "velocity_std", _check_float_array(o, "velocity_std", self.velocity_std, (n,)))
        status = np.asarray(self.status)
        if status.shape != (n,) or status.dtype.kind not in "iu" or status.min() < 0 or status.max() > 3:
            raise ProtocolError(f"{o}.status must be {n} codes in [0, 3]; got {describe(status)}")
        set_(self, "status", status.astype(np.uint8))


@dataclass(frozen=True)
class Heartbeat:
    """A standard MAVLink ``HEARTBEAT`` (so ordinary MAVLink tools see our processes).

    Attributes
    ----------
    system_id, component_id : int
        Sender's MAVLink ids (from the packet header; ignored when sending — the endpoint's
        own ids are used).
    mav_type, autopilot, system_status : int
        ``MAV_TYPE``, ``MAV_AUTOPILOT`` and ``MAV_STATE`` enum values.
    """

    system_id: int = 0
    component_id: int = 0
    mav_type: int = 6  # MAV_TYPE_GCS
    autopilot: int = 8  # MAV_AUTOPILOT_INVALID
    system_status: int = MAV_STATE_ACTIVE

    def __post_init__(self) -> None:
        o = "Heartbeat"
        _check_int(o, "system_id", self.system_id, 0, 255)
        _check_int(o, "component_id", self.component_id, 0, 255)
        _check_int(o, "mav_type", self.mav_type, 0, 255)
        _check_int(o, "autopilot", self.autopilot, 0, 255)
        _check_int(o, "system_status", self.system_status, 0, 255)


Message: TypeAlias = (
    Poll | RangeReport | CompactReport | RoundEnd | Truth | Baro | NavEstimate | ClockTruth | ClockEstimate | Heartbeat
)
#: The typed messages of our dialect (packed in bulk by :mod:`mavlink_bridge.codec`).
CUSTOM_TYPES = (Poll, RangeReport, CompactReport, RoundEnd, Truth, Baro, NavEstimate, ClockTruth, ClockEstimate)
#: A receiver's report of its links, in either form.
Report: TypeAlias = RangeReport | CompactReport


# --------------------------------------------------------------------------- rounds <-> chunks


def _check_matrix(name: str, value: Any, shape: tuple[int, int] | None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1] or (shape is not None and arr.shape != shape):
        want = f"shape {shape}" if shape is not None else "a square (L, L) shape"
        raise ProtocolError(f"encode_round: {name} must have {want}; got {arr.shape}")
    return arr


def encode_round(
    round: int,
    ranges: np.ndarray,
    doppler_hz: np.ndarray | None = None,
    snr_db: np.ndarray | None = None,
    quality: np.ndarray | None = None,
    *,
    message: str = "full",
    clock_age: int = 0,
    back_m: np.ndarray | None = None,
) -> list[Report]:
    """Split one round's measurements into :class:`RangeReport` (or :class:`CompactReport`) chunks.

    Parameters
    ----------
    round : int
        Round number.
    ranges : ndarray, shape (L, L)
        ``ranges[rx, tx]`` one-way (pseudo-)ranges in metres; ``np.inf`` = not measured
        (not sent). The diagonal is ignored. NaN and values beyond ``+-MAX_RANGE_M`` are
        rejected.
    doppler_hz, snr_db : ndarray, shape (L, L), optional
        Per-link Doppler [Hz] and SNR [dB]; NaN (or ``None`` for all) = unknown.
    quality : ndarray of ints in [0, 255], shape (L, L), optional
        Per-link quality flags; ``None`` = 0.
    message : {"full", "compact"}
        ``"full"``: :class:`RangeReport`, 24 links each. ``"compact"``:
        :class:`CompactReport`, 49 links each (48 based); Doppler and quality are not carried.
    clock_age : int
        Compact only: 0 (default), or 1 .. 255 when ``ranges`` are residuals after the
        clocks' term predicted from the clock estimate of round ``round - clock_age``
        (every finite one in ``[0, COMPACT_RANGE_SPAN_M)``): every report carries it
        (``SWARM_RANGE_COMPACT_CLOCKED``, 48 links, in transmitter order).
    back_m : ndarray, shape (L, L), optional
        With ``clock_age``: ``back_m[rx, tx]`` makes link rx <- tx a pair link carrying the
        reverse tx <- rx as ``ranges[rx, tx] + back_m[rx, tx]`` (NaN = none); a receiver's
        pair links come first. The reverse itself must not be in ``ranges``.

    Returns
    -------
    list of RangeReport or CompactReport
        Receiver by receiver in increasing id, ``chunk`` counting from 0 per receiver.
        Receivers that measured nothing get no report. A receiver whose ranges all fit
        the message's span from 0 (full: all >= 0; compact: all in ``[0,
        COMPACT_RANGE_SPAN_M)``, every range with ideal clocks and a radio range under
        1966 m) has its links in increasing transmitter id, ``width`` a message, as
        before pseudo-ranges. Any other receiver (:func:`pack_links`) has its links
        sorted by range; full reports take them 24 at a time, compact ones as many as
        fit 48 links and ``COMPACT_RANGE_SPAN_M`` above the message's base
        (``SWARM_RANGE_COMPACT_BASED``), so that no link travels saturated.
    """
    if message not in REPORT_KINDS:
        raise ProtocolError(f"encode_round: message must be one of {', '.join(REPORT_KINDS)}; got {message!r}")
    r = _check_int("encode_round", "round", round, 0, MAX_ROUND)
    age = _check_int("encode_round", "clock_age", clock_age, 0, MAX_CLOCK_AGE if message == "compact" else 0)
    rng = _check_matrix("ranges", ranges, None)
    L = rng.shape[0]
    if L - 1 > MAX_UAV_ID:
        raise ProtocolError(f"encode_round: at most {MAX_UAV_ID + 1} UAVs; got L={L}")
    dop = np.full((L, L), np.nan) if doppler_hz is None else _check_matrix("doppler_hz", doppler_hz, (L, L))
    snr = np.full((L, L), np.nan) if snr_db is None else _check_matrix("snr_db", snr_db, (L, L))
    if quality is None:
        qual = np.zeros((L, L), dtype=np.uint8)
    else:
        q = np.asarray(quality)
        if q.shape != (L, L) or q.dtype.kind not in "iu" or (q.size and (q.min() < 0 or q.max() > 255)):
            raise ProtocolError(f"encode_round: quality must be (L, L) ints in [0, 255]; got {describe(q)}")
        qual = q.astype(np.uint8)
    offdiag = ~np.eye(L, dtype=bool)
    bad = offdiag & (np.isnan(rng) | (rng == -np.inf) | (np.isfinite(rng) & (np.abs(rng) > MAX_RANGE_M)))
    if np.any(bad):
        i, j = np.argwhere(bad)[0]
        raise ProtocolError(
            f"encode_round: ranges[{i}, {j}] must be in [-{MAX_RANGE_M:g}, {MAX_RANGE_M:g}] m or inf; "
            f"got {rng[i, j]!r}"
        )
    measured = offdiag & np.isfinite(rng)
    if age and np.any(measured & ((rng < 0.0) | (rng >= COMPACT_RANGE_SPAN_M))):
        i, j = np.argwhere(measured & ((rng < 0.0) | (rng >= COMPACT_RANGE_SPAN_M)))[0]
        raise ProtocolError(
            f"encode_round: with clock_age {age} ranges[{i}, {j}] (a residual) must be in "
            f"[0, {COMPACT_RANGE_SPAN_M:g}) m or inf; got {rng[i, j]!r}"
        )
    rx_idx, tx_idx = np.nonzero(measured)  # row-major: receivers in order, tx sorted
    back_all = None
    if back_m is not None:
        if not age:
            raise ProtocolError("encode_round: back_m (pair links) needs clock_age >= 1")
        back = _check_matrix("back_m", back_m, (L, L))
        back_all = back[rx_idx, tx_idx]
        order = np.lexsort((tx_idx, np.isnan(back_all), rx_idx))  # per receiver: the pair links first
        rx_idx, tx_idx, back_all = rx_idx[order], tx_idx[order], back_all[order]
    counts = np.bincount(rx_idx, minlength=L)
    tx_all = tx_idx.astype(np.uint16)
    rng_all, dop_all = rng[rx_idx, tx_idx], dop[rx_idx, tx_idx]
    snr_all, q_all = snr[rx_idx, tx_idx], qual[rx_idx, tx_idx]
    compact = message == "compact"
    width = (LINKS_PER_COMPACT_CLOCKED if age else LINKS_PER_COMPACT) if compact else LINKS_PER_REPORT
    reports: list[Report] = []
    sorted_rows = _rows_to_sort(rng_all, counts, message).tolist()
    start = 0
    for rx, n in enumerate(counts.tolist()):
        seg = rng_all[start : start + n]
        if sorted_rows[rx]:  # pseudo-ranges: sorted, split by span
            order = start + np.argsort(seg, kind="stable")
            tx_all[start : start + n], rng_all[start : start + n] = tx_all[order], rng_all[order]
            dop_all[start : start + n], snr_all[start : start + n] = dop_all[order], snr_all[order]
            q_all[start : start + n] = q_all[order]
            bounds = start + pack_links(rng_all[start : start + n], message)
        else:
            bounds = np.append(np.arange(start, start + n, width), start + n)
        for chunk, (lo, hi) in enumerate(zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True)):
            if compact:
                rep: Report = make_unchecked(
                    CompactReport, round=r, rx=rx, chunk=chunk, tx=tx_all[lo:hi], range_m=rng_all[lo:hi],
                    snr_db=snr_all[lo:hi], **({"clock_age": age} if age else {}),
                    **({"back_m": back_all[lo:hi]} if back_all is not None else {}),
                )
            else:
                rep = make_unchecked(
                    RangeReport, round=r, rx=rx, chunk=chunk, tx=tx_all[lo:hi], range_m=rng_all[lo:hi],
                    doppler_hz=dop_all[lo:hi], snr_db=snr_all[lo:hi], quality=q_all[lo:hi],
                )
            reports.append(rep)
        start += n
    return reports


def _rows_to_sort(rng_all: np.ndarray, counts: np.ndarray, message: str) -> np.ndarray:
    """Per receiver (its ``counts[rx]`` finite ranges, concatenated in ``rng_all``): whether
    its ranges do not all travel from base 0 (full: some < 0; compact: some outside
    ``[0, COMPACT_RANGE_SPAN_M)``), so :func:`encode_round` sorts and packs them."""
    out = np.zeros(counts.shape[0], dtype=bool)
    some = counts > 0
    if not some.any():
        return out
    starts = (np.cumsum(counts) - counts)[some]
    low = np.minimum.reduceat(rng_all, starts) < 0.0
    if message == "compact":
        low |= np.maximum.reduceat(rng_all, starts) >= COMPACT_RANGE_SPAN_M
    out[some] = low
    return out


def compact_base_mm(range_m: np.ndarray) -> int:
    """The ``range_base`` [mm] of a compact (or full) message of ``range_m``: 0 when its
    finite ranges all lie in ``[0, COMPACT_RANGE_SPAN_M)`` (full: all >= 0), else the floor
    of the smallest in mm."""
    fin = range_m[np.isfinite(range_m)]
    if not fin.size or (fin.min() >= 0.0 and fin.max() < COMPACT_RANGE_SPAN_M):
        return 0
    return math.floor(float(fin.min()) * 1e3)


def pack_links(sorted_m: np.ndarray, message: str) -> np.ndarray:
    """Message boundaries of a receiver's links sorted by (pseudo-)range.

    Parameters
    ----------
    sorted_m : ndarray, shape (n,)
        The receiver's ranges [m], ascending (``inf`` last), n >= 1.
    message : {"full", "compact"}
        Full: 24 links a message (any span fits one). Compact (based): at most 48 links, and every
        finite range less than ``COMPACT_RANGE_SPAN_M`` above the message's base
        (:func:`compact_base_mm` of the message: the floor of its first range in mm).

    Returns
    -------
    ndarray of int, shape (messages + 1,)
        ``0 = b_0 < b_1 < ... = n``: message k carries ``sorted_m[b_k:b_k+1]``.
    """
    n = sorted_m.shape[0]
    if message == "full":
        return np.unique(np.append(np.arange(0, n, LINKS_PER_REPORT), n))
    bounds = [0]
    lo = 0
    while lo < n:
        first = float(sorted_m[lo])
        if not math.isfinite(first):
            hi = min(lo + LINKS_PER_COMPACT_BASED, n)  # missing ranges: any base
        else:
            base = math.floor(first * 1e3) / 1e3
            limit = base + COMPACT_RANGE_SPAN_M
            hi = lo + int(np.searchsorted(sorted_m[lo : lo + LINKS_PER_COMPACT_BASED], limit, side="left"))
            # inf (missing) fits any base: the ones right after this span ride along
            while hi < min(lo + LINKS_PER_COMPACT_BASED, n) and not math.isfinite(float(sorted_m[hi])):
                hi += 1
            hi = max(hi, lo + 1)
        bounds.append(hi)
        lo = hi
    return np.asarray(bounds, dtype=np.int64)


def encode_truth(
    round: int,
    positions: np.ndarray,
    velocities: np.ndarray,
    sim_time_s: float,
    *,
    ids: np.ndarray | None = None,
) -> list[Truth]:
    """Split a round's ground truth into :class:`Truth` chunks of 9 UAVs.

    Parameters
    ----------
    round : int
        Round number.
    positions, velocities : ndarray, shape (L, 3)
        Truth in metres and m/s.
    sim_time_s : float
        Simulation time [s].
    ids : ndarray of int, shape (L,), optional
        UAV id of each row; default ``0 .. L-1``.

    Returns
    -------
    list of Truth
        Chunks in row order, ``chunk`` counting from 0.
    """
    pos = np.asarray(positions, dtype=np.float64)
    vel = np.asarray(velocities, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3 or vel.shape != pos.shape:
        raise ProtocolError(
            f"encode_truth: positions and velocities must both be (L, 3); got {pos.shape}, {vel.shape}"
        )
    L = pos.shape[0]
    id_arr = np.arange(L) if ids is None else np.asarray(ids)
    if id_arr.shape != (L,):
        raise ProtocolError(f"encode_truth: ids must have shape ({L},); got {id_arr.shape}")
    return [
        Truth(
            round=round, ids=id_arr[lo : lo + UAVS_PER_TRUTH], positions=pos[lo : lo + UAVS_PER_TRUTH],
            velocities=vel[lo : lo + UAVS_PER_TRUTH], sim_time_s=sim_time_s, chunk=k,
        )
        for k, lo in enumerate(range(0, L, UAVS_PER_TRUTH))
    ]


def encode_baro(round: int, altitude_m: np.ndarray, *, ids: np.ndarray | None = None) -> list[Baro]:
    """Split a round's baro altitudes (shape (n,), metres) into :class:`Baro` chunks of 40;
    ``ids`` default ``0 .. n-1``; NaN readings are left out."""
    alt = np.asarray(altitude_m, dtype=np.float64)
    id_arr = np.arange(alt.shape[0]) if ids is None else np.asarray(ids)
    if alt.ndim != 1 or id_arr.shape != alt.shape:
        raise ProtocolError(f"encode_baro: altitude_m and ids must be (n,); got {alt.shape}, {id_arr.shape}")
    ok = ~np.isnan(alt)
    alt, id_arr = alt[ok], id_arr[ok]
    return [
        Baro(round=round, ids=id_arr[lo : lo + UAVS_PER_BARO], altitude_m=alt[lo : lo + UAVS_PER_BARO], chunk=k)
        for k, lo in enumerate(range(0, alt.shape[0], UAVS_PER_BARO))
    ]


def encode_clock_truth(
    round: int, offsets_s: np.ndarray, skews: np.ndarray, *, ids: np.ndarray | None = None
) -> list[ClockTruth]:
    """Split a round's true clocks (offsets [s] and skews, shape (n,), at the round's start;
    ``ids`` default ``0 .. n-1``) into :class:`ClockTruth` chunks of 17, in row order."""
    off = np.asarray(offsets_s, dtype=np.float64)
    skew = np.asarray(skews, dtype=np.float64)
    id_arr = np.arange(off.shape[0]) if ids is None else np.asarray(ids)
    if off.ndim != 1 or skew.shape != off.shape or id_arr.shape != off.shape:
        raise ProtocolError(
            f"encode_clock_truth: offsets_s, skews and ids must all be (n,); got {off.shape}, {skew.shape}, {id_arr.shape}"
        )
    k = UAVS_PER_CLOCK_TRUTH
    return [
        ClockTruth(round=round, ids=id_arr[lo : lo + k], offsets_s=off[lo : lo + k], skews=skew[lo : lo + k], chunk=c)
        for c, lo in enumerate(range(0, off.shape[0], k))
    ]


def clock_estimate_arrays(chunks: Iterable[ClockEstimate], num_nodes: int) -> tuple[float, np.ndarray, np.ndarray] | None:
    """One round's :class:`ClockEstimate` chunks put back together: ``(time_s, offsets_s,
    skews)``, shape (num_nodes,) each, or None unless every node ``0 .. num_nodes - 1`` is
    in them (all chunks of one round; ids beyond are ignored). Values as decoded, copied."""
    off, skew = np.full(num_nodes, np.nan), np.full(num_nodes, np.nan)
    time_s = math.nan
    for c in chunks:
        keep = c.ids < num_nodes
        ids = c.ids[keep].astype(np.int64)
        off[ids], skew[ids] = c.offsets_s[keep], c.skews[keep]
        time_s = c.time_s
    if not (np.isfinite(off).all() and np.isfinite(skew).all()):
        return None
    return time_s, off, skew


def encode_clock_estimate(
    round: int,
    time_s: float,
    offsets_s: np.ndarray,
    offset_std_s: np.ndarray,
    skews: np.ndarray,
    skew_std: np.ndarray,
    *,
    ids: np.ndarray | None = None,
) -> list[ClockEstimate]:
    """Split a round's clock estimate (rows of shape (n,), ids default ``0 .. n-1``) into
    :class:`ClockEstimate` chunks of 10, in row order."""
    off = np.asarray(offsets_s, dtype=np.float64)
    n = off.shape[0] if off.ndim == 1 else -1
    id_arr = np.arange(n) if ids is None else np.asarray(ids)
    cols = [np.asarray(a, dtype=np.float64) for a in (offset_std_s, skews, skew_std)]
    if off.ndim != 1 or id_arr.shape != off.shape or any(c.shape != off.shape for c in cols):
        raise ProtocolError(
            f"encode_clock_estimate: offsets_s, offset_std_s, skews, skew_std and ids must all be (n,); "
            f"got {off.shape}, {', '.join(str(c.shape) for c in cols)}, {id_arr.shape}"
        )
    k = UAVS_PER_CLOCK_ESTIMATE
    return [
        ClockEstimate(
            round=round, time_s=time_s, ids=id_arr[lo : lo + k], offsets_s=off[lo : lo + k],
            offset_std_s=cols[0][lo : lo + k], skews=cols[1][lo : lo + k], skew_std=cols[2][lo : lo + k], chunk=c,
        )
        for c, lo in enumerate(range(0, n, k))
    ]


def encode_nav(
    round: int,
    time_s: float,
    positions: np.ndarray,
    velocities: np.ndarray,
    position_cov: np.ndarray,
    velocity_std: np.ndarray,
    status: np.ndarray,
    *,
    ids: np.ndarray | None = None,
    epoch: int = 0,
) -> list[NavEstimate]:
    """Split a round's tracked estimates (rows of shape (n, ...), ids default ``0 .. n-1``)
    into :class:`NavEstimate` chunks of 7, in row order."""
    pos = np.asarray(positions, dtype=np.float64)
    n = pos.shape[0] if pos.ndim == 2 else -1
    id_arr = np.arange(n) if ids is None else np.asarray(ids)
    if pos.shape != (n, 3) or id_arr.shape != (n,):
        raise ProtocolError(f"encode_nav: positions must be (n, 3) and ids (n,); got {pos.shape}, {id_arr.shape}")
    k = UAVS_PER_NAV
    return [
        NavEstimate(
            round=round, time_s=time_s, ids=id_arr[lo : lo + k], positions=pos[lo : lo + k],
            velocities=np.asarray(velocities)[lo : lo + k], position_cov=np.asarray(position_cov)[lo : lo + k],
            velocity_std=np.asarray(velocity_std)[lo : lo + k], status=np.asarray(status)[lo : lo + k],
            epoch=epoch, chunk=c,
        )
        for c, lo in enumerate(range(0, n, k))
    ]


def round_end(
    round: int,
    num_uavs: int,
    reports: Sequence[Report],
    truth: Sequence[Truth | ClockTruth] = (),
    *,
    sim_time_s: float = 0.0,
) -> RoundEnd:
    """The :class:`RoundEnd` that closes a round made of ``reports`` (full and compact
    alike: both count in ``reports_sent`` and ``links_sent``) and ``truth`` (the
    simulation-only :class:`Truth` and :class:`ClockTruth` together: ``truth_sent``)."""
    return RoundEnd(
        round=round, num_uavs=num_uavs, reports_sent=len(reports),
        links_sent=sum(len(r.tx) for r in reports), truth_sent=len(truth), sim_time_s=sim_time_s,
    )


def assemble(
    reports: Iterable[Report], num_uavs: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Turn the reports of one round into ``[rx, tx]`` matrices.

    Parameters
    ----------
    reports : iterable of RangeReport or CompactReport
        Any order, any mix; a link listed twice keeps its last value (never counted
        twice). A compact report's links get NaN Doppler and quality 0 (not carried).
    num_uavs : int
        L; every id must be < L.

    Returns
    -------
    ranges : ndarray of float64, shape (L, L)
        Metres; ``np.inf`` = missing; diagonal 0 (what ``localization.localize`` expects).
    doppler_hz, snr_db : ndarray of float64, shape (L, L)
        NaN where not reported.
    quality : ndarray of uint8, shape (L, L)
        0 where not reported.
    """
    L = _check_int("assemble", "num_uavs", num_uavs, 1, NO_UAV)
    reports = list(reports)
    ranges = np.full((L, L), np.inf)
    doppler = np.full((L, L), np.nan)
    snr = np.full((L, L), np.nan)
    quality = np.zeros((L, L), dtype=np.uint8)
    if reports:
        counts = np.fromiter((r.tx.shape[0] for r in reports), dtype=np.int64, count=len(reports))
        rx = np.repeat(np.fromiter((r.rx for r in reports), dtype=np.int64, count=len(reports)), counts)
        tx = np.concatenate([r.tx for r in reports]).astype(np.int64)
        if rx.max() >= L or tx.max() >= L:
            bad = int(max(rx.max(), tx.max()))
            raise ProtocolError(f"assemble: UAV ids must be < num_uavs={L}; got id {bad}")
        pair = [r for r in reports if getattr(r, "back_m", None) is not None]
        if pair:  # pair links (SWARM_RANGE_COMPACT_CLOCKED): the reverse tx <- rx, before the direct links
            for r in pair:
                has = ~np.isnan(r.back_m)
                back_tx = r.tx[has].astype(np.int64)
                if back_tx.size and back_tx.max() >= L:
                    raise ProtocolError(f"assemble: UAV ids must be < num_uavs={L}; got id {int(back_tx.max())}")
                ranges[back_tx, r.rx] = r.range_m[has] + r.back_m[has]
        ranges[rx, tx] = np.concatenate([r.range_m for r in reports])
        snr[rx, tx] = np.concatenate([r.snr_db for r in reports])
        # compact reports carry no Doppler and no quality: NaN and 0, as for a missing link
        doppler[rx, tx] = np.concatenate(
            [r.doppler_hz if isinstance(r, RangeReport) else np.full(r.tx.shape[0], np.nan) for r in reports]
        )
        quality[rx, tx] = np.concatenate(
            [r.quality if isinstance(r, RangeReport) else np.zeros(r.tx.shape[0], np.uint8) for r in reports]
        )
    np.fill_diagonal(ranges, 0.0)
    return ranges, doppler, snr, quality
