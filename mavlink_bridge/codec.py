"""Typed SI-unit swarm messages and their MAVLink encoding (the swarm_ranging dialect).

Typed messages (frozen dataclasses, numpy arrays inside, SI units)
------------------------------------------------------------------
========================  ====================  ============================================
class                     MAVLink message       fields
========================  ====================  ============================================
:class:`Poll`             ``SWARM_POLL``        round, num_uavs, schedule_seed, M, N,
                                                delta_f_hz, carrier_hz, pilot_snr_db,
                                                data_to_pilot_db
:class:`RangeReport`      ``SWARM_RANGE_REPORT``  round, rx, tx (n,), range_m (n,),
                                                doppler_hz (n,), snr_db (n,), quality (n,),
                                                chunk; 1 <= n <= 24
:class:`RoundEnd`         ``SWARM_ROUND_END``   round, num_uavs, reports_sent, links_sent,
                                                truth_sent, sim_time_s
:class:`Truth`            ``SWARM_TRUTH_SIM_ONLY``  round, ids (n,), positions (n, 3),
                                                velocities (n, 3), sim_time_s, chunk;
                                                1 <= n <= 9
:class:`Heartbeat`        ``HEARTBEAT``         system_id, component_id, mav_type,
                                                autopilot, system_status
========================  ====================  ============================================

UAV ids are ints in ``0 .. 65534`` (``NO_UAV`` = 65535 is reserved). Round numbers are
uint32.

Quantization on the wire (the XML descriptions say the same)
------------------------------------------------------------
- range: uint32 millimetres, round to nearest (error <= 0.5 mm). ``np.inf`` (heard, no
  valid range) is sent as UINT32_MAX. NaN, negative ranges and ranges above
  ``MAX_RANGE_M`` (1000 km) are rejected with :class:`~swarmloc.errors.ProtocolError`.
  Links that are not measured at all are simply not listed.
- Doppler: int16 hertz (error <= 0.5 Hz); NaN (unknown) <-> INT16_MIN; ``|f| >= 32766.5``
  (incl. +-inf) is sent as +-32767 and decodes as +-inf ("out of range").
- SNR: int8 half-decibels (error <= 0.25 dB); NaN <-> INT8_MIN; ``|snr| >= 63.25`` (incl.
  +-inf) -> +-127 -> +-inf.
- quality: uint8 flags, passed through unchanged (0 = none); the producer defines them.
- truth: float32 metres and m/s (NaN and inf pass through); times: uint64 microseconds.

Encoding and decoding
---------------------
- :func:`encode_round` splits the L x L matrices of one round into :class:`RangeReport`
  chunks (one receiver per message, its measured links 24 at a time);
  :func:`encode_truth` does the same for truth (9 UAVs per message);
  :func:`round_end` builds the matching :class:`RoundEnd`.
- :func:`to_mavlink` makes a pymavlink message object (for ``MAVLink.send`` or any
  pymavlink tool); :func:`from_mavlink` turns a parsed pymavlink message back into a typed
  message (``None`` for message types we do not use) and validates it: ids out of range,
  rx == tx, duplicate ids, bad counts and absurd ranges raise ``ProtocolError`` naming the
  field.
- :func:`pack_payloads` / :func:`decode_payloads` are the bulk (numpy) versions over raw
  payload bytes that :mod:`mavlink_bridge.framing` uses on the wire; they give exactly the
  same results as :func:`to_mavlink` / :func:`from_mavlink`.
- :func:`assemble` turns the reports of one round into the ``(L, L)`` matrices, indexed
  ``[rx, tx]``, that ``localization.localize`` expects (``np.inf`` = missing, diagonal 0).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np

from mavlink_bridge import dialect
from swarmloc.errors import ProtocolError, describe
from swarmloc.validate import check_int

__all__ = [
    "CUSTOM_IDS",
    "ID_HEARTBEAT",
    "ID_POLL",
    "ID_RANGE_REPORT",
    "ID_ROUND_END",
    "ID_TRUTH",
    "LINKS_PER_REPORT",
    "MAV_STATE_ACTIVE",
    "MAV_STATE_POWEROFF",
    "MAX_RANGE_M",
    "MAX_UAV_ID",
    "NO_UAV",
    "UAVS_PER_TRUTH",
    "Heartbeat",
    "Message",
    "Poll",
    "RangeReport",
    "RoundEnd",
    "Truth",
    "assemble",
    "decode_payloads",
    "encode_round",
    "encode_truth",
    "from_mavlink",
    "pack_payloads",
    "round_end",
    "to_mavlink",
    "wire_dtype",
]

#: Links carried by one SWARM_RANGE_REPORT (the largest that fits 255 payload bytes).
LINKS_PER_REPORT = 24
#: UAVs carried by one SWARM_TRUTH_SIM_ONLY.
UAVS_PER_TRUTH = 9
#: Largest valid UAV id; ``NO_UAV`` is reserved.
MAX_UAV_ID = 65534
NO_UAV = 65535
MAX_ROUND = 2**32 - 1
#: Largest range accepted on either side of the wire (anything above is a bug upstream).
MAX_RANGE_M = 1.0e6

ID_POLL = 61000
ID_RANGE_REPORT = 61001
ID_ROUND_END = 61002
ID_TRUTH = 61003
ID_HEARTBEAT = 0
MAV_STATE_ACTIVE = 4
MAV_STATE_POWEROFF = 7
"""``MAV_STATE`` (common.xml) of a HEARTBEAT: running, and — from the swarm — its run is over."""

_RANGE_MISSING = 2**32 - 1
_RANGE_MAX_MM = 10**9
_DOPPLER_UNKNOWN = -32768
_DOPPLER_SAT = 32767
_SNR_UNKNOWN = -128
_SNR_SAT = 127

_F32_MAX = float(np.finfo(np.float32).max)

_NP_TYPES = {
    "char": "S1",
    "uint8_t": "u1",
    "int8_t": "i1",
    "uint16_t": "<u2",
    "int16_t": "<i2",
    "uint32_t": "<u4",
    "int32_t": "<i4",
    "uint64_t": "<u8",
    "int64_t": "<i8",
    "float": "<f4",
    "double": "<f8",
}


def wire_dtype(msgid: int) -> np.dtype:
    """Numpy structured dtype of a custom message's payload, in MAVLink wire order.

    Built from the generated class's field metadata, so it cannot drift from the XML;
    its ``itemsize`` equals the full (untrimmed) payload length.
    """
    return _wire_dtype(msgid)


_DTYPES: dict[int, np.dtype] = {}


def _wire_dtype(msgid: int) -> np.dtype:
    cached = _DTYPES.get(msgid)
    if cached is not None:
        return cached
    cls = dialect.load().mavlink_map[msgid]
    fields = []
    for name, length in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True):
        np_type = _NP_TYPES[cls.fieldtypes[cls.fieldnames.index(name)]]
        fields.append((name, np_type, (length,)) if length else (name, np_type))
    dt = np.dtype(fields)
    if dt.itemsize != cls.unpacker.size:
        raise ProtocolError(f"wire dtype of {cls.msgname} is {dt.itemsize} bytes, not {cls.unpacker.size}")
    _DTYPES[msgid] = dt
    return dt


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


def _check_time(owner: str, value: Any) -> float:
    t = _check_real(owner, "sim_time_s", value)
    if t < 0.0 or t * 1e6 >= 2.0**64:
        raise ProtocolError(f"{owner}.sim_time_s must be >= 0 and < 1.8e13 s; got {describe(value)}")
    return t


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


def _make(cls: type, **values: Any) -> Any:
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
        Seed of the round's transmit order (uint32).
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
        One-way ranges [m]; ``np.inf`` = link heard without a valid range. Finite values
        must lie in ``[0, MAX_RANGE_M]``; NaN is rejected.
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
        set_(self, "round", _check_int(o, "round", self.round, 0, MAX_ROUND))
        set_(self, "rx", _check_int(o, "rx", self.rx, 0, MAX_UAV_ID))
        set_(self, "chunk", _check_int(o, "chunk", self.chunk, 0, 65535))
        tx = _check_ids(o, "tx", self.tx, max_n=LINKS_PER_REPORT)
        if np.any(tx == self.rx):
            raise ProtocolError(f"{o}.tx must not contain rx={self.rx}; got {describe(tx)}")
        n = tx.shape[0]
        rng = _check_float_array(o, "range_m", self.range_m, (n,))
        if np.any(np.isnan(rng)) or np.any(rng < 0.0) or np.any(np.isfinite(rng) & (rng > MAX_RANGE_M)):
            raise ProtocolError(
                f"{o}.range_m must hold ranges in [0, {MAX_RANGE_M:g}] m or inf (missing); "
                f"got {describe(rng)}"
            )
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
class RoundEnd:
    """All reports of a round have been sent (``SWARM_ROUND_END``).

    Attributes
    ----------
    round : int
        Round number (uint32).
    num_uavs : int
        Number of UAVs L in the round, 1..65535.
    reports_sent, links_sent : int
        Number of :class:`RangeReport` messages, and links in them, sent (uint32).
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
        set_(self, "round", _check_int(o, "round", self.round, 0, MAX_ROUND))
        set_(self, "chunk", _check_int(o, "chunk", self.chunk, 0, 65535))
        ids = _check_ids(o, "ids", self.ids, max_n=UAVS_PER_TRUTH)
        n = ids.shape[0]
        set_(self, "ids", ids)
        for name in ("positions", "velocities"):
            arr = _check_float_array(o, name, getattr(self, name), (n, 3))
            if np.any(np.isfinite(arr) & (np.abs(arr) > _F32_MAX)):
                raise ProtocolError(
                    f"{o}.{name} must have finite values of magnitude <= {_F32_MAX:.4g} (float32); "
                    f"got {describe(arr)}"
                )
            set_(self, name, arr)
        set_(self, "sim_time_s", _check_time(o, self.sim_time_s))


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


Message: TypeAlias = Poll | RangeReport | RoundEnd | Truth | Heartbeat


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
) -> list[RangeReport]:
    """Split one round's measurements into :class:`RangeReport` chunks.

    Parameters
    ----------
    round : int
        Round number.
    ranges : ndarray, shape (L, L)
        ``ranges[rx, tx]`` in metres; ``np.inf`` = not measured (not sent). The diagonal
        is ignored. NaN, negative values and values above ``MAX_RANGE_M`` are rejected.
    doppler_hz, snr_db : ndarray, shape (L, L), optional
        Per-link Doppler [Hz] and SNR [dB]; NaN (or ``None`` for all) = unknown.
    quality : ndarray of ints in [0, 255], shape (L, L), optional
        Per-link quality flags; ``None`` = 0.

    Returns
    -------
    list of RangeReport
        Receiver by receiver in increasing id, each receiver's measured links in
        increasing transmitter id, 24 per report, ``chunk`` counting from 0 per receiver.
        Receivers that measured nothing get no report.
    """
    r = _check_int("encode_round", "round", round, 0, MAX_ROUND)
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
    bad = offdiag & (np.isnan(rng) | (rng < 0.0) | (np.isfinite(rng) & (rng > MAX_RANGE_M)))
    if np.any(bad):
        i, j = np.argwhere(bad)[0]
        raise ProtocolError(
            f"encode_round: ranges[{i}, {j}] must be in [0, {MAX_RANGE_M:g}] m or inf; got {rng[i, j]!r}"
        )
    measured = offdiag & np.isfinite(rng)
    rx_idx, tx_idx = np.nonzero(measured)  # row-major: receivers in order, tx sorted
    counts = np.bincount(rx_idx, minlength=L)
    tx_all = tx_idx.astype(np.uint16)
    rng_all, dop_all = rng[rx_idx, tx_idx], dop[rx_idx, tx_idx]
    snr_all, q_all = snr[rx_idx, tx_idx], qual[rx_idx, tx_idx]
    reports: list[RangeReport] = []
    start = 0
    for rx, n in enumerate(counts.tolist()):
        for chunk, lo in enumerate(range(start, start + n, LINKS_PER_REPORT)):
            hi = min(lo + LINKS_PER_REPORT, start + n)
            reports.append(
                _make(
                    RangeReport, round=r, rx=rx, chunk=chunk, tx=tx_all[lo:hi], range_m=rng_all[lo:hi],
                    doppler_hz=dop_all[lo:hi], snr_db=snr_all[lo:hi], quality=q_all[lo:hi],
                )
            )
        start += n
    return reports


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


def round_end(
    round: int,
    num_uavs: int,
    reports: Sequence[RangeReport],
    truth: Sequence[Truth] = (),
    *,
    sim_time_s: float = 0.0,
) -> RoundEnd:
    """The :class:`RoundEnd` that closes a round made of ``reports`` and ``truth``."""
    return RoundEnd(
        round=round, num_uavs=num_uavs, reports_sent=len(reports),
        links_sent=sum(len(r.tx) for r in reports), truth_sent=len(truth), sim_time_s=sim_time_s,
    )


def assemble(
    reports: Iterable[RangeReport], num_uavs: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Turn the reports of one round into ``[rx, tx]`` matrices.

    Parameters
    ----------
    reports : iterable of RangeReport
        Any order; a link listed twice keeps its last value (never counted twice).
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
        ranges[rx, tx] = np.concatenate([r.range_m for r in reports])
        doppler[rx, tx] = np.concatenate([r.doppler_hz for r in reports])
        snr[rx, tx] = np.concatenate([r.snr_db for r in reports])
        quality[rx, tx] = np.concatenate([r.quality for r in reports])
    np.fill_diagonal(ranges, 0.0)
    return ranges, doppler, snr, quality


# --------------------------------------------------------------------------- SI <-> wire codes


def _range_to_code(range_m: np.ndarray) -> np.ndarray:
    finite = np.isfinite(range_m)
    mm = np.rint(np.where(finite, range_m, 0.0) * 1e3)
    return np.where(finite, mm, _RANGE_MISSING).astype(np.uint32)


def _saturating_code(values: np.ndarray, scale: float, unknown: int, sat: int, dtype: type) -> np.ndarray:
    nan = np.isnan(values)
    with np.errstate(over="ignore"):  # huge values saturate anyway
        scaled = np.where(nan, 0.0, values) * scale
    # Codes +-sat mean "out of range" and decode as +-inf.
    code = np.where(np.abs(scaled) >= sat - 0.5, np.sign(scaled) * sat, np.rint(scaled))
    return np.where(nan, unknown, code).astype(dtype)


def _code_to_saturating(code: np.ndarray, scale: float, unknown: int, sat: int) -> np.ndarray:
    wide = code.astype(np.int32)
    out = wide * scale
    out[wide == sat] = np.inf
    out[wide == -sat] = -np.inf
    out[wide == unknown] = np.nan
    return out


def _time_code(seconds: float) -> int:
    return round(seconds * 1e6)


# --------------------------------------------------------------------------- bulk payloads


def _fill_reports(rec: np.ndarray, objs: Sequence[RangeReport]) -> None:
    n = len(objs)
    counts = np.fromiter((o.tx.shape[0] for o in objs), dtype=np.int64, count=n)
    rec["round"] = [o.round for o in objs]
    rec["rx"] = [o.rx for o in objs]
    rec["chunk"] = [o.chunk for o in objs]
    rec["count"] = counts
    rows = np.repeat(np.arange(n), counts)
    cols = np.arange(rows.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    rec["tx"][rows, cols] = np.concatenate([o.tx for o in objs])
    rec["range"][rows, cols] = _range_to_code(np.concatenate([o.range_m for o in objs]))
    rec["doppler"][rows, cols] = _saturating_code(
        np.concatenate([o.doppler_hz for o in objs]), 1.0, _DOPPLER_UNKNOWN, _DOPPLER_SAT, np.int16
    )
    rec["snr"][rows, cols] = _saturating_code(
        np.concatenate([o.snr_db for o in objs]), 2.0, _SNR_UNKNOWN, _SNR_SAT, np.int8
    )
    rec["quality"][rows, cols] = np.concatenate([o.quality for o in objs])


def _fill_truth(rec: np.ndarray, objs: Sequence[Truth]) -> None:
    for i, o in enumerate(objs):
        n = o.ids.shape[0]
        rec["round"][i] = o.round
        rec["chunk"][i] = o.chunk
        rec["count"][i] = n
        rec["sim_time"][i] = _time_code(o.sim_time_s)
        rec["ids"][i, :n] = o.ids
        rec["position"][i, : 3 * n] = o.positions.ravel()
        rec["velocity"][i, : 3 * n] = o.velocities.ravel()


# Wire field -> typed attribute for the messages without arrays; times travel in us.
_SCALAR_FIELDS: dict[type, tuple[str, dict[str, str]]] = {
    Poll: ("SWARM_POLL", {
        "round": "round", "num_uavs": "num_uavs", "schedule_seed": "schedule_seed", "otfs_m": "M",
        "otfs_n": "N", "delta_f": "delta_f_hz", "carrier": "carrier_hz", "pilot_snr": "pilot_snr_db",
        "data_to_pilot": "data_to_pilot_db",
    }),
    RoundEnd: ("SWARM_ROUND_END", {
        "round": "round", "num_uavs": "num_uavs", "reports_sent": "reports_sent",
        "links_sent": "links_sent", "truth_sent": "truth_sent", "sim_time": "sim_time_s",
    }),
}


def _fill_scalars(rec: np.ndarray, objs: Sequence[Poll | RoundEnd]) -> None:
    _, fields = _SCALAR_FIELDS[type(objs[0])]
    for wire, attr in fields.items():
        values = [getattr(o, attr) for o in objs]
        rec[wire] = [_time_code(v) for v in values] if wire == "sim_time" else values


_FILLERS = {
    RangeReport: (ID_RANGE_REPORT, _fill_reports),
    Truth: (ID_TRUTH, _fill_truth),
    Poll: (ID_POLL, _fill_scalars),
    RoundEnd: (ID_ROUND_END, _fill_scalars),
}


def pack_payloads(objs: Sequence[Poll | RangeReport | RoundEnd | Truth]) -> list[tuple[int, bytes]]:
    """Full-length (untrimmed) wire payloads of custom typed messages, in bulk.

    Parameters
    ----------
    objs : sequence of Poll, RangeReport, RoundEnd or Truth
        Any mix.

    Returns
    -------
    list of (msgid, payload)
        In input order; ``payload`` is ``wire_dtype(msgid).itemsize`` bytes (the framer
        trims trailing zeros as MAVLink 2 prescribes).
    """
    groups: dict[type, list[int]] = {}
    for i, o in enumerate(objs):
        if type(o) not in _FILLERS:
            raise ProtocolError(f"pack_payloads: cannot pack a {type(o).__name__}")
        groups.setdefault(type(o), []).append(i)
    out: list[tuple[int, bytes]] = [(0, b"")] * len(objs)
    for typ, idx in groups.items():
        msgid, fill = _FILLERS[typ]
        dt = _wire_dtype(msgid)
        rec = np.zeros(len(idx), dtype=dt)
        fill(rec, [objs[i] for i in idx])
        raw = rec.tobytes()
        size = dt.itemsize
        for k, i in enumerate(idx):
            out[i] = (msgid, raw[k * size : (k + 1) * size])
    return out


def _error(msgname: str, field: str, detail: str) -> ProtocolError:
    return ProtocolError(f"{msgname}.{field} {detail}")


def _decode_reports(rec: np.ndarray) -> list[RangeReport | ProtocolError]:
    n = rec.shape[0]
    count = rec["count"].astype(np.int64)
    rx = rec["rx"].astype(np.int64)
    tx = rec["tx"].astype(np.int64)
    code = rec["range"]
    valid = np.arange(LINKS_PER_REPORT)[None, :] < count[:, None]
    bad_count = (count < 1) | (count > LINKS_PER_REPORT)
    bad_rx = rx > MAX_UAV_ID
    bad_tx = np.any(valid & (tx > MAX_UAV_ID), axis=1)
    self_link = np.any(valid & (tx == rx[:, None]), axis=1)
    # Unused slots get distinct negative keys so that only real ids can collide.
    keyed = np.sort(np.where(valid, tx, -1 - np.arange(LINKS_PER_REPORT)[None, :]), axis=1)
    dup_tx = np.any(np.diff(keyed, axis=1) == 0, axis=1)
    bad_range = np.any(valid & (code > _RANGE_MAX_MM) & (code != _RANGE_MISSING), axis=1)
    bad = bad_count | bad_rx | bad_tx | self_link | dup_tx | bad_range
    range_m = np.where(code == _RANGE_MISSING, np.inf, code / 1000.0)
    doppler = _code_to_saturating(rec["doppler"], 1.0, _DOPPLER_UNKNOWN, _DOPPLER_SAT)
    snr = _code_to_saturating(rec["snr"], 0.5, _SNR_UNKNOWN, _SNR_SAT)
    # Contiguous flat copies: slicing a 1-D array is the cheapest per-record step.
    flat_tx = np.array(rec["tx"]).ravel()
    flat_range, flat_doppler, flat_snr = range_m.ravel(), doppler.ravel(), snr.ravel()
    flat_quality = np.array(rec["quality"]).ravel()
    bad_list = bad.tolist()
    rounds, rxs, chunks, counts = rec["round"].tolist(), rx.tolist(), rec["chunk"].tolist(), count.tolist()
    new, set_dict, width = object.__new__, object.__setattr__, LINKS_PER_REPORT
    out: list[RangeReport | ProtocolError] = []
    for i in range(n):
        if bad_list[i]:
            out.append(_report_error(i, counts, rxs, flat_tx, code, bad_count, bad_rx, bad_tx, self_link, dup_tx))
            continue
        lo = i * width
        hi = lo + counts[i]
        obj = new(RangeReport)
        set_dict(obj, "__dict__", {
            "round": rounds[i], "rx": rxs[i], "tx": flat_tx[lo:hi], "range_m": flat_range[lo:hi],
            "doppler_hz": flat_doppler[lo:hi], "snr_db": flat_snr[lo:hi],
            "quality": flat_quality[lo:hi], "chunk": chunks[i],
        })
        out.append(obj)
    return out


def _report_error(
    i: int, counts: list[int], rxs: list[int], flat_tx: np.ndarray, code: np.ndarray,
    bad_count: np.ndarray, bad_rx: np.ndarray, bad_tx: np.ndarray, self_link: np.ndarray,
    dup_tx: np.ndarray,
) -> ProtocolError:
    """The error naming the first failed check of bad record ``i``."""
    name = "SWARM_RANGE_REPORT"
    c = counts[i]
    if bad_count[i]:
        return _error(name, "count", f"must be in [1, {LINKS_PER_REPORT}]; got {c}")
    if bad_rx[i]:
        return _error(name, "rx", f"must be a UAV id in [0, {MAX_UAV_ID}]; got {rxs[i]}")
    ids = describe(flat_tx[i * LINKS_PER_REPORT : i * LINKS_PER_REPORT + c].tolist())
    if bad_tx[i]:
        return _error(name, "tx", f"must hold UAV ids in [0, {MAX_UAV_ID}]; got {ids}")
    if self_link[i]:
        return _error(name, "tx", f"must not contain rx={rxs[i]}; got {ids}")
    if dup_tx[i]:
        return _error(name, "tx", f"must not repeat an id; got {ids}")
    return _error(
        name, "range",
        f"must be <= {_RANGE_MAX_MM} mm or {_RANGE_MISSING} (missing); got {describe(code[i, :c].tolist())}",
    )


def _decode_truth(rec: np.ndarray) -> list[Truth | ProtocolError]:
    name = "SWARM_TRUTH_SIM_ONLY"
    out: list[Truth | ProtocolError] = []
    with np.errstate(invalid="ignore"):  # signalling NaNs from the wire become quiet NaNs
        position = rec["position"].astype(np.float64)
        velocity = rec["velocity"].astype(np.float64)
    for i in range(rec.shape[0]):
        c = int(rec["count"][i])
        if not 1 <= c <= UAVS_PER_TRUTH:
            out.append(_error(name, "count", f"must be in [1, {UAVS_PER_TRUTH}]; got {c}"))
            continue
        ids = rec["ids"][i, :c].copy()
        if ids.max() > MAX_UAV_ID:
            out.append(_error(name, "ids", f"must hold UAV ids in [0, {MAX_UAV_ID}]; got {describe(ids.tolist())}"))
            continue
        if np.unique(ids).shape[0] != c:
            out.append(_error(name, "ids", f"must not repeat an id; got {describe(ids.tolist())}"))
            continue
        out.append(
            _make(
                Truth, round=int(rec["round"][i]), chunk=int(rec["chunk"][i]), ids=ids,
                positions=position[i, : 3 * c].reshape(c, 3),
                velocities=velocity[i, : 3 * c].reshape(c, 3),
                sim_time_s=int(rec["sim_time"][i]) / 1e6,
            )
        )
    return out


def _decode_scalars(cls: type, rec: np.ndarray) -> list[Any]:
    msgname, fields = _SCALAR_FIELDS[cls]
    out: list[Any] = []
    for row in rec.tolist():
        values = dict(zip(rec.dtype.names, row, strict=True))
        kwargs = {attr: values[wire] / 1e6 if wire == "sim_time" else values[wire] for wire, attr in fields.items()}
        try:
            out.append(cls(**kwargs))
        except ProtocolError as exc:
            out.append(ProtocolError(f"{msgname}: {exc}"))
    return out


_DECODERS = {
    ID_RANGE_REPORT: _decode_reports,
    ID_TRUTH: _decode_truth,
    ID_POLL: functools.partial(_decode_scalars, Poll),
    ID_ROUND_END: functools.partial(_decode_scalars, RoundEnd),
}

#: Message ids :func:`decode_payloads` understands.
CUSTOM_IDS = frozenset(_DECODERS)


def decode_payloads(msgid: int, payloads: Sequence[bytes]) -> list[Message | ProtocolError]:
    """Decode and validate many payloads of one custom message type at once.

    Parameters
    ----------
    msgid : int
        One of ``CUSTOM_IDS``.
    payloads : sequence of bytes
        Wire payloads, possibly trimmed of trailing zeros (MAVLink 2), each at most
        ``wire_dtype(msgid).itemsize`` bytes.

    Returns
    -------
    list
        For each payload, the typed message or the :class:`ProtocolError` that rejects it
        (the error is returned, not raised, so one bad packet cannot stop a batch).
    """
    dt = _wire_dtype(msgid)
    size = dt.itemsize
    if any(len(p) > size for p in payloads):
        raise ProtocolError(f"decode_payloads: payloads of message {msgid} must be <= {size} bytes")
    buf = b"".join(p if len(p) == size else p.ljust(size, b"\0") for p in payloads)
    rec = np.frombuffer(buf, dtype=dt, count=len(payloads))
    return _DECODERS[msgid](rec)


# --------------------------------------------------------------------------- pymavlink objects


def to_mavlink(obj: Message, mav: Any) -> Any:
    """Make the pymavlink message object for a typed message.

    Parameters
    ----------
    obj : Poll, RangeReport, RoundEnd, Truth or Heartbeat
        The typed message.
    mav : pymavlink ``MAVLink`` instance of the swarm_ranging dialect
        Only used for its message factory (``mav.<name>_encode``); nothing is sent.

    Returns
    -------
    MAVLink_message
        Ready for ``mav.send(msg)`` or ``msg.pack(mav)``.
    """
    if isinstance(obj, Heartbeat):
        return mav.heartbeat_encode(obj.mav_type, obj.autopilot, 0, 0, obj.system_status)
    if type(obj) not in _FILLERS:
        raise ProtocolError(f"to_mavlink: cannot encode a {type(obj).__name__}")
    msgid, payload = pack_payloads([obj])[0]
    rec = np.frombuffer(payload, dtype=_wire_dtype(msgid))[0]
    cls = dialect.load().mavlink_map[msgid]
    values = []
    for name in cls.fieldnames:
        v = rec[name]
        values.append(v.tolist() if isinstance(v, np.ndarray) else v.item())
    return cls(*values)


def from_mavlink(msg: Any) -> Message | None:
    """Typed message from a pymavlink message object, validated.

    Parameters
    ----------
    msg : MAVLink_message
        As returned by a swarm_ranging ``MAVLink`` parser (or :func:`to_mavlink`).

    Returns
    -------
    Poll, RangeReport, RoundEnd, Truth, Heartbeat or None
        ``None`` for every other message type.

    Raises
    ------
    ProtocolError
        If a field is out of range; the message names the field.
    """
    msgid = msg.get_msgId()
    if msgid == ID_HEARTBEAT:
        return Heartbeat(
            system_id=msg.get_srcSystem(), component_id=msg.get_srcComponent(), mav_type=msg.type,
            autopilot=msg.autopilot, system_status=msg.system_status,
        )
    if msgid not in _DECODERS:
        return None
    rec = np.zeros(1, dtype=_wire_dtype(msgid))
    for name in rec.dtype.names:
        value = getattr(msg, name)
        try:
            rec[name][0] = value
        except (ValueError, OverflowError, TypeError):
            raise ProtocolError(f"{msg.get_type()}.{name} cannot hold {describe(value)}") from None
    result = _DECODERS[msgid](rec)[0]
    if isinstance(result, ProtocolError):
        raise result
    return result

