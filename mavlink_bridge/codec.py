"""The swarm messages on the wire: quantization, bulk (numpy) payloads, pymavlink objects.

Quantization (the XML descriptions say the same):

- range: uint32 millimetres above the message's ``range_base`` (int32 mm, a MAVLink 2
  extension field), round to nearest (error <= 0.5 mm); ``np.inf`` (heard, no valid
  range) is UINT32_MAX; NaN and beyond ``+-MAX_RANGE_M`` are rejected. The base is 0
  (trimmed off the wire: the packet is the one without the field) when every range of
  the message is >= 0, else the floor of its smallest range in mm, so one-way
  pseudo-ranges (clock offsets, issue 15) may be negative. Links not measured at all
  are not listed.
- Doppler: int16 hertz; NaN (unknown) <-> INT16_MIN; ``|f| >= 32766.5`` -> +-32767 -> +-inf.
- SNR: int8 half-decibels; NaN <-> INT8_MIN; ``|snr| >= 63.25`` -> +-127 -> +-inf.
- quality: uint8 flags, passed through; truth: float32; times: uint64 microseconds.
- compact report (``SWARM_RANGE_COMPACT``, 49 links): 5 packed bytes per link in its
  ``links`` field; when the message's ranges do not all lie in 0 .. 1966 m it travels as
  ``SWARM_RANGE_COMPACT_BASED`` (48 links) with an int32 ``range_base`` [mm], the floor
  of its smallest range (an ideal-clock round sends the packets of before). A link: tx uint16; range uint16 in steps of
  ``COMPACT_RANGE_STEP_M`` = 3 cm above the base, round to nearest (error <= 1.5 cm)
  over 0 .. ``COMPACT_RANGE_SPAN_M`` (1966 m), 65534 = beyond the span (decoded
  ``inf``), 65535 = missing (``inf``); SNR int8 half-decibels as above. A compact report
  of residuals (``CompactReport.clock_age`` >= 1: the clocks' predicted term removed,
  issue 15) travels as ``SWARM_RANGE_COMPACT_CLOCKED`` (49 links from 0, and its uint8
  ``clock_age``).
- clocks (``SWARM_CLOCK_TRUTH_SIM_ONLY``, ``SWARM_CLOCK_ESTIMATE``): offsets int64
  picoseconds (round to nearest, within +-1e12); skews float32 ppm; σ float32 (offset
  in s, skew in ppm), NaN = unknown.
- uplink (``SWARM_NAV_ESTIMATE``): position int32 mm (NaN <-> INT32_MIN); velocity int16
  cm/s (saturating like Doppler); standard deviations uint16 mm (mm/s), rounded *up* so a
  quantized covariance never claims more than the station knows (65535 = unknown);
  correlations int8 steps of 1/127 (-128 = unknown, decoded as 0).

:func:`pack_payloads` / :func:`decode_payloads` work on many raw payloads at once (the
framer's path); :func:`to_mavlink` / :func:`from_mavlink` convert single pymavlink message
objects. The two paths give identical results (tested byte for byte). The typed
messages themselves are in :mod:`mavlink_bridge.messages`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mavlink_bridge import dialect
from mavlink_bridge.messages import (
    COMPACT_RANGE_SPAN_M,
    COMPACT_RANGE_STEP_M,
    LINKS_PER_COMPACT,
    LINKS_PER_COMPACT_BASED,
    LINKS_PER_COMPACT_CLOCKED,
    LINKS_PER_REPORT,
    MAX_UAV_ID,
    PAIR_BACK_STEP_M,
    UAVS_PER_BARO,
    UAVS_PER_CLOCK_ESTIMATE,
    UAVS_PER_CLOCK_TRUTH,
    UAVS_PER_NAV,
    UAVS_PER_TRUTH,
    Baro,
    ClockEstimate,
    ClockTruth,
    CompactReport,
    Heartbeat,
    Message,
    NavEstimate,
    Poll,
    RangeReport,
    RoundEnd,
    Truth,
    make_unchecked,
)
from swarmloc.errors import ProtocolError, describe

__all__ = [
    "COMPACT_LINK",
    "CUSTOM_IDS",
    "ID_BARO",
    "ID_CLOCK_ESTIMATE",
    "ID_CLOCK_TRUTH",
    "ID_HEARTBEAT",
    "ID_NAV",
    "ID_POLL",
    "ID_RANGE_COMPACT",
    "ID_RANGE_COMPACT_BASED",
    "ID_RANGE_COMPACT_CLOCKED",
    "ID_RANGE_REPORT",
    "ID_ROUND_END",
    "ID_TRUTH",
    "decode_payloads",
    "from_mavlink",
    "pack_payloads",
    "report_payload_bytes",
    "to_mavlink",
    "wire_dtype",
]

ID_POLL = 61000
ID_RANGE_REPORT = 61001
ID_ROUND_END = 61002
ID_TRUTH = 61003
ID_BARO = 61004
ID_NAV = 61005
ID_RANGE_COMPACT = 61006
ID_CLOCK_TRUTH = 61007
ID_CLOCK_ESTIMATE = 61008
ID_RANGE_COMPACT_BASED = 61009
ID_RANGE_COMPACT_CLOCKED = 61010
ID_HEARTBEAT = 0

_RANGE_MISSING = 2**32 - 1
_RANGE_MAX_MM = 10**9  # |range_base| and |range_base + range| on the wire, mm
_OFFSET_MAX_PS = 10**12
_DOPPLER_UNKNOWN = -32768
_DOPPLER_SAT = 32767
_SNR_UNKNOWN = -128
_SNR_SAT = 127
_COMPACT_MISSING = 65535
_COMPACT_BEYOND = 65534
_POS_UNKNOWN = -(2**31)
_VEL_UNKNOWN = -32768
_VEL_SAT = 32767
_STD_UNKNOWN = 65535
_CORR_UNKNOWN = -128
# the (row, column) of the correlations xy, xz, yz
_CORR_PAIRS = ((0, 1), (0, 2), (1, 2))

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


#: One packed link of ``SWARM_RANGE_COMPACT.links`` (5 bytes, little-endian).
COMPACT_LINK = np.dtype([("tx", "<u2"), ("range", "<u2"), ("snr", "i1")])


def report_payload_bytes(message: str, links: int, *, based: bool = False) -> int:
    """Payload bytes on the wire of a range report carrying ``links`` links, at most.

    Through the last byte of the last valid link (MAVLink 2 trims trailing zero bytes;
    the unused slots are zeros, a zero last byte may be trimmed too, hence "at most").

    Parameters
    ----------
    message : {"full", "compact"}
        ``SWARM_RANGE_REPORT`` or ``SWARM_RANGE_COMPACT``.
    links : int
        1 .. the message's capacity.
    based : bool
        Whether the message's ``range_base`` is not 0: a full report then carries its whole
        payload, unused slots included, up to the extension field; a compact one is a
        ``SWARM_RANGE_COMPACT_BASED`` (4 more bytes, 48 links).
    """
    msgid, cap, last = (ID_RANGE_REPORT, LINKS_PER_REPORT, "quality") if message == "full" else (
        (ID_RANGE_COMPACT_BASED, LINKS_PER_COMPACT_BASED, "links") if based else (ID_RANGE_COMPACT, LINKS_PER_COMPACT, "links")
    )
    if message not in ("full", "compact") or not 1 <= links <= cap:
        raise ProtocolError(f"report_payload_bytes: message must be full or compact, links in [1, {cap}]; "
                            f"got {message!r}, {links!r}")
    dt = _wire_dtype(msgid)
    if based and message == "full":
        return dt.itemsize
    per_slot = 1 if message == "full" else COMPACT_LINK.itemsize
    return dt.fields[last][1] + per_slot * links


# --------------------------------------------------------------------------- SI <-> wire codes


def _range_to_code(range_m: np.ndarray, base_mm: np.ndarray) -> np.ndarray:
    """uint32 mm above each link's message base (``base_mm`` per link, <= its rounded range)."""
    finite = np.isfinite(range_m)
    mm = np.rint(np.where(finite, range_m, 0.0) * 1e3) - base_mm
    return np.where(finite, mm, _RANGE_MISSING).astype(np.uint32)


def _bases_mm(range_m: np.ndarray, counts: np.ndarray, span_m: float) -> np.ndarray:
    """Every message's ``range_base`` [mm] at once (``range_m``: the messages' ranges
    concatenated, ``counts`` >= 1 each): 0 when its finite ranges all lie in
    ``[0, span_m)`` (or it has none), else the floor of the smallest in mm — as
    :func:`mavlink_bridge.messages.compact_base_mm` (``span_m`` inf: a full report)."""
    finite = np.isfinite(range_m)
    starts = np.cumsum(counts) - counts
    low = np.minimum.reduceat(np.where(finite, range_m, np.inf), starts)
    high = np.maximum.reduceat(np.where(finite, range_m, -np.inf), starts)
    from_zero = ~np.isfinite(low) | ((low >= 0.0) & (high < span_m))
    return np.where(from_zero, 0, np.floor(np.where(from_zero, 0.0, low) * 1e3)).astype(np.int64)


def _compact_range_code(range_m: np.ndarray, base_mm: np.ndarray) -> np.ndarray:
    finite = np.isfinite(range_m)
    above = np.where(finite, range_m, 0.0) - base_mm / 1e3
    beyond = finite & (above >= COMPACT_RANGE_SPAN_M)
    code = np.rint(np.where(finite & ~beyond, above, 0.0) / COMPACT_RANGE_STEP_M)
    return np.where(finite, np.where(beyond, _COMPACT_BEYOND, code), _COMPACT_MISSING).astype(np.uint16)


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


def _fill_report_header(rec: np.ndarray, objs: Sequence[RangeReport | CompactReport]) -> tuple[np.ndarray, np.ndarray]:
    """Round, rx, chunk and count of each report; returns the (message, slot) index of
    every link, in the order of the reports' concatenated arrays."""
    n = len(objs)
    counts = np.fromiter((o.tx.shape[0] for o in objs), dtype=np.int64, count=n)
    rec["round"] = [o.round for o in objs]
    rec["rx"] = [o.rx for o in objs]
    rec["chunk"] = [o.chunk for o in objs]
    rec["count"] = counts
    rows = np.repeat(np.arange(n), counts)
    cols = np.arange(rows.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    return rows, cols


def _fill_reports(rec: np.ndarray, objs: Sequence[RangeReport]) -> None:
    rows, cols = _fill_report_header(rec, objs)
    range_m = np.concatenate([o.range_m for o in objs])
    base = _bases_mm(range_m, rec["count"].astype(np.int64), np.inf)
    rec["range_base"] = base
    rec["tx"][rows, cols] = np.concatenate([o.tx for o in objs])
    rec["range"][rows, cols] = _range_to_code(range_m, base[rows])
    rec["doppler"][rows, cols] = _saturating_code(
        np.concatenate([o.doppler_hz for o in objs]), 1.0, _DOPPLER_UNKNOWN, _DOPPLER_SAT, np.int16
    )
    rec["snr"][rows, cols] = _saturating_code(
        np.concatenate([o.snr_db for o in objs]), 2.0, _SNR_UNKNOWN, _SNR_SAT, np.int8
    )
    rec["quality"][rows, cols] = np.concatenate([o.quality for o in objs])


def _fill_compact(rec: np.ndarray, objs: Sequence[CompactReport]) -> None:
    rows, cols = _fill_report_header(rec, objs)
    links = rec["links"].view(COMPACT_LINK)  # (n, 49 or 48): the packed links, in place
    links["tx"][rows, cols] = np.concatenate([o.tx for o in objs])
    range_m = np.concatenate([o.range_m for o in objs])
    base = _bases_mm(range_m, rec["count"].astype(np.int64), COMPACT_RANGE_SPAN_M)
    if "range_base" in rec.dtype.names:  # SWARM_RANGE_COMPACT_BASED (pack_payloads sorted them)
        rec["range_base"] = base
    links["range"][rows, cols] = _compact_range_code(range_m, base[rows])
    links["snr"][rows, cols] = _saturating_code(
        np.concatenate([o.snr_db for o in objs]), 2.0, _SNR_UNKNOWN, _SNR_SAT, np.int8
    )
    if "clock_age" in rec.dtype.names:  # SWARM_RANGE_COMPACT_CLOCKED: residuals, base 0; pair links first
        rec["clock_age"] = [o.clock_age for o in objs]
        for i, o in enumerate(objs):
            back = getattr(o, "back_m", None)
            p = 0 if back is None else int(np.count_nonzero(~np.isnan(back)))
            rec["pairs"][i] = p
            if p:
                links["snr"][i, :p] = np.rint(back[:p] / PAIR_BACK_STEP_M).astype(np.int8)


def _fill_chunk_head(rec: np.ndarray, i: int, o: Any) -> int:
    """Record ``i``'s round, chunk, count and ids from a chunked per-UAV message; its count."""
    n = int(o.ids.shape[0])
    rec["round"][i] = o.round
    rec["chunk"][i] = o.chunk
    rec["count"][i] = n
    rec["ids"][i, :n] = o.ids
    return n


def _fill_truth(rec: np.ndarray, objs: Sequence[Truth]) -> None:
    for i, o in enumerate(objs):
        n = _fill_chunk_head(rec, i, o)
        rec["sim_time"][i] = _time_code(o.sim_time_s)
        rec["position"][i, : 3 * n] = o.positions.ravel()
        rec["velocity"][i, : 3 * n] = o.velocities.ravel()


def _fill_baro(rec: np.ndarray, objs: Sequence[Baro]) -> None:
    for i, o in enumerate(objs):
        n = _fill_chunk_head(rec, i, o)
        rec["altitude"][i, :n] = o.altitude_m


def _offset_code(offsets_s: np.ndarray) -> np.ndarray:
    return np.rint(offsets_s * 1e12).astype(np.int64)


def _fill_clock_truth(rec: np.ndarray, objs: Sequence[ClockTruth]) -> None:
    for i, o in enumerate(objs):
        n = _fill_chunk_head(rec, i, o)
        rec["offset"][i, :n] = _offset_code(o.offsets_s)
        rec["skew"][i, :n] = o.skews * 1e6


def _fill_clock_estimate(rec: np.ndarray, objs: Sequence[ClockEstimate]) -> None:
    for i, o in enumerate(objs):
        n = _fill_chunk_head(rec, i, o)
        rec["time_usec"][i] = _time_code(o.time_s)
        rec["offset"][i, :n] = _offset_code(o.offsets_s)
        rec["offset_std"][i, :n] = o.offset_std_s
        rec["skew"][i, :n] = o.skews * 1e6
        rec["skew_std"][i, :n] = o.skew_std * 1e6


def _std_code(std: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", over="ignore"):
        mm = np.ceil(np.where(np.isfinite(std), std, np.inf) * 1e3)
        return np.where(mm < _STD_UNKNOWN, mm, _STD_UNKNOWN).astype(np.uint16)


def _fill_nav(rec: np.ndarray, objs: Sequence[NavEstimate]) -> None:
    for i, o in enumerate(objs):
        n = _fill_chunk_head(rec, i, o)
        rec["time_usec"][i] = _time_code(o.time_s)
        rec["epoch"][i] = o.epoch
        pos = o.positions.ravel()
        rec["position"][i, : 3 * n] = np.where(np.isnan(pos), _POS_UNKNOWN, np.rint(np.nan_to_num(pos) * 1e3))
        rec["velocity"][i, : 3 * n] = _saturating_code(o.velocities.ravel(), 100.0, _VEL_UNKNOWN, _VEL_SAT, np.int16)
        with np.errstate(invalid="ignore"):
            std = np.sqrt(np.diagonal(o.position_cov, axis1=1, axis2=2))  # (n, 3)
        rec["position_std"][i, : 3 * n] = _std_code(std).ravel()
        corr = np.full((n, 3), _CORR_UNKNOWN, dtype=np.int16)
        for k, (a, b) in enumerate(_CORR_PAIRS):
            with np.errstate(invalid="ignore", divide="ignore"):
                c = o.position_cov[:, a, b] / (std[:, a] * std[:, b])
            ok = np.isfinite(c)
            corr[ok, k] = np.rint(np.clip(c[ok], -1.0, 1.0) * 127)
        rec["correlation"][i, : 3 * n] = corr.ravel()
        rec["velocity_std"][i, :n] = _std_code(o.velocity_std)
        rec["status"][i, :n] = o.status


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


_BASED = "compact_based"  # the pack_payloads group of SWARM_RANGE_COMPACT_BASED
_CLOCKED = "compact_clocked"  # and of SWARM_RANGE_COMPACT_CLOCKED
_FILLERS: dict[Any, tuple[int, Any]] = {
    RangeReport: (ID_RANGE_REPORT, _fill_reports),
    CompactReport: (ID_RANGE_COMPACT, _fill_compact),
    Truth: (ID_TRUTH, _fill_truth),
    Baro: (ID_BARO, _fill_baro),
    NavEstimate: (ID_NAV, _fill_nav),
    _BASED: (ID_RANGE_COMPACT_BASED, _fill_compact),
    _CLOCKED: (ID_RANGE_COMPACT_CLOCKED, _fill_compact),
    ClockTruth: (ID_CLOCK_TRUTH, _fill_clock_truth),
    ClockEstimate: (ID_CLOCK_ESTIMATE, _fill_clock_estimate),
    Poll: (ID_POLL, _fill_scalars),
    RoundEnd: (ID_ROUND_END, _fill_scalars),
}


def _compact_needs_base(objs: Sequence[CompactReport]) -> np.ndarray:
    """Per compact report: whether its ranges need a base (not all in the span from 0);
    such a report carries at most ``LINKS_PER_COMPACT_BASED`` links."""
    counts = np.fromiter((o.tx.shape[0] for o in objs), dtype=np.int64, count=len(objs))
    based = _bases_mm(np.concatenate([o.range_m for o in objs]), counts, COMPACT_RANGE_SPAN_M) != 0
    too_many = based & (counts > LINKS_PER_COMPACT_BASED)
    if too_many.any():
        k = int(np.argmax(too_many))
        raise ProtocolError(
            f"CompactReport of rx={objs[k].rx}: pseudo-ranges outside 0 .. {COMPACT_RANGE_SPAN_M:g} m travel in "
            f"SWARM_RANGE_COMPACT_BASED, at most {LINKS_PER_COMPACT_BASED} links; got {int(counts[k])} "
            f"(encode_round splits them)"
        )
    return based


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
    groups: dict[Any, list[int]] = {}
    for i, o in enumerate(objs):
        if type(o) not in _FILLERS:
            raise ProtocolError(f"pack_payloads: cannot pack a {type(o).__name__}")
        groups.setdefault(type(o), []).append(i)
    if CompactReport in groups:  # the ones whose ranges need a base: SWARM_RANGE_COMPACT_BASED
        idx = groups.pop(CompactReport)
        reps = [objs[i] for i in idx]
        clocked = np.fromiter((getattr(o, "clock_age", 0) > 0 for o in reps), dtype=bool, count=len(reps))
        based = _compact_needs_base(reps) & ~clocked  # a clocked one's residuals lie in the span (CompactReport)
        for key, pick in ((CompactReport, ~based & ~clocked), (_BASED, based), (_CLOCKED, clocked)):
            if pick.any():
                groups[key] = [i for i, b in zip(idx, pick.tolist(), strict=True) if b]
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


def _link_checks(count: np.ndarray, rx: np.ndarray, tx: np.ndarray, width: int) -> dict[str, np.ndarray]:
    """Per record, which rule of a range report's header and tx ids failed (bool (n,) each):
    ``count`` out of [1, width], ``rx`` / ``tx`` not a UAV id, ``self`` (tx == rx),
    ``dup`` (a tx repeated); ``valid`` (n, width) marks the slots in use."""
    valid = np.arange(width)[None, :] < count[:, None]
    # Unused slots get distinct negative keys so that only real ids can collide.
    keyed = np.sort(np.where(valid, tx, -1 - np.arange(width)[None, :]), axis=1)
    return {
        "valid": valid,
        "count": (count < 1) | (count > width),
        "rx": rx > MAX_UAV_ID,
        "tx": np.any(valid & (tx > MAX_UAV_ID), axis=1),
        "self": np.any(valid & (tx == rx[:, None]), axis=1),
        "dup": np.any(np.diff(keyed, axis=1) == 0, axis=1),
    }


def _decode_reports(rec: np.ndarray) -> list[RangeReport | ProtocolError]:
    n = rec.shape[0]
    count = rec["count"].astype(np.int64)
    rx = rec["rx"].astype(np.int64)
    code = rec["range"]
    base = rec["range_base"].astype(np.int64)
    value = base[:, None] + code.astype(np.int64)
    checks = _link_checks(count, rx, rec["tx"].astype(np.int64), LINKS_PER_REPORT)
    bad_base = np.abs(base) > _RANGE_MAX_MM
    bad_range = np.any(checks["valid"] & (np.abs(value) > _RANGE_MAX_MM) & (code != _RANGE_MISSING), axis=1)
    bad_header = checks["count"] | checks["rx"] | checks["tx"] | checks["self"] | checks["dup"]
    bad = bad_header | bad_base | bad_range
    range_m = np.where(code == _RANGE_MISSING, np.inf, value / 1000.0)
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
            out.append(
                _report_error("SWARM_RANGE_REPORT", LINKS_PER_REPORT, i, counts, rxs, flat_tx, checks)
                if bad_header[i] else _base_error("SWARM_RANGE_REPORT", int(base[i]))
                if bad_base[i] else _error(
                    "SWARM_RANGE_REPORT", "range",
                    f"must give range_base + range within +-{_RANGE_MAX_MM} mm, or be {_RANGE_MISSING} (missing); "
                    f"got range_base {int(base[i])} and {describe(code[i, : counts[i]].tolist())}",
                )
            )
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


def _decode_compact(rec: np.ndarray, *, based: bool = False, clocked: bool = False) -> list[CompactReport | ProtocolError]:
    """``SWARM_RANGE_COMPACT`` (49 links from 0) or, ``based``, ``SWARM_RANGE_COMPACT_BASED``,
    or, ``clocked``, ``SWARM_RANGE_COMPACT_CLOCKED`` (48 residuals from 0, a clock_age >= 1, the pair links first)."""
    name, width = ("SWARM_RANGE_COMPACT_BASED", LINKS_PER_COMPACT_BASED) if based else (
        ("SWARM_RANGE_COMPACT_CLOCKED", LINKS_PER_COMPACT_CLOCKED) if clocked else ("SWARM_RANGE_COMPACT", LINKS_PER_COMPACT)
    )
    n = rec.shape[0]
    count = rec["count"].astype(np.int64)
    rx = rec["rx"].astype(np.int64)
    links = np.ascontiguousarray(rec["links"]).view(COMPACT_LINK)  # (n, width)
    checks = _link_checks(count, rx, links["tx"].astype(np.int64), width)
    bad_header = checks["count"] | checks["rx"] | checks["tx"] | checks["self"] | checks["dup"]
    age = rec["clock_age"].astype(np.int64) if clocked else np.zeros(n, dtype=np.int64)
    pairs = rec["pairs"].astype(np.int64) if clocked else np.zeros(n, dtype=np.int64)
    bad_age = np.zeros(n, dtype=bool)
    if clocked:  # the first `pairs` links carry a back code in -127 .. 127 (-128 is invalid)
        in_pairs = np.arange(width)[None, :] < pairs[:, None]
        bad_age = (age < 1) | (pairs > count) | np.any(in_pairs & (links["snr"] == -128), axis=1)
    bad_header = bad_header | bad_age
    base = rec["range_base"].astype(np.int64) if based else np.zeros(n, dtype=np.int64)
    bad_base = np.abs(base) > _RANGE_MAX_MM
    code = links["range"]
    # codes 65534 (beyond the span) and 65535 (missing) both mean inf; any other code is a
    # range above the base, which must stay within +-MAX_RANGE_M
    value = base[:, None] / 1e3 + code * COMPACT_RANGE_STEP_M
    bad_range = np.any(checks["valid"] & (code < _COMPACT_BEYOND) & (np.abs(value) > _RANGE_MAX_MM / 1e3), axis=1)
    bad = bad_header | bad_base | bad_range
    range_m = np.where(code >= _COMPACT_BEYOND, np.inf, value)
    snr = _code_to_saturating(links["snr"], 0.5, _SNR_UNKNOWN, _SNR_SAT)
    back = None
    if clocked:  # the first `pairs` links carry the reverse's back in their SNR byte
        is_pair = np.arange(width)[None, :] < pairs[:, None]
        code_b = links["snr"].astype(np.int64)
        back = np.where(is_pair, code_b * PAIR_BACK_STEP_M, np.nan)
        snr = np.where(is_pair, np.nan, snr)
        flat_back = back.ravel()
    flat_tx = np.array(links["tx"]).ravel()
    flat_range, flat_snr = range_m.ravel(), snr.ravel()
    bad_list = bad.tolist()
    rounds, rxs, chunks, counts = rec["round"].tolist(), rx.tolist(), rec["chunk"].tolist(), count.tolist()
    new, set_dict = object.__new__, object.__setattr__
    out: list[CompactReport | ProtocolError] = []
    for i in range(n):
        if bad_list[i]:
            out.append(
                (_error(name, "clock_age", f"must be an int in [1, 255] (the clock estimate's age); got {int(age[i])}")
                 if age[i] < 1 else _error(name, "pairs", f"must be <= count {counts[i]}; got {int(pairs[i])}")
                 if pairs[i] > counts[i] else _error(
                     name, "links", f"pair links' back codes must be in [-127, 127]; got -128 in the first {int(pairs[i])}"))
                if bad_age[i] else _report_error(name, width, i, counts, rxs, flat_tx, checks)
                if bad_header[i] else _base_error(name, int(base[i]))
                if bad_base[i] else _error(
                    name, "links",
                    f"ranges must decode within +-{_RANGE_MAX_MM / 1e3:g} m above range_base {int(base[i])} mm; "
                    f"got codes {describe(code[i, : counts[i]].tolist())}",
                )
            )
            continue
        lo = i * width
        hi = lo + counts[i]
        obj = new(CompactReport)
        set_dict(obj, "__dict__", {
            "round": rounds[i], "rx": rxs[i], "tx": flat_tx[lo:hi], "range_m": flat_range[lo:hi],
            "snr_db": flat_snr[lo:hi], "chunk": chunks[i],
            **({"clock_age": int(age[i]), "back_m": flat_back[lo:hi] if pairs[i] else None} if clocked else {}),
        })
        out.append(obj)
    return out


def _base_error(name: str, base: int) -> ProtocolError:
    return _error(name, "range_base", f"must be within +-{_RANGE_MAX_MM} mm; got {base}")


def _report_error(
    name: str, width: int, i: int, counts: list[int], rxs: list[int], flat_tx: np.ndarray,
    checks: dict[str, np.ndarray],
) -> ProtocolError:
    """The error naming the first failed header or tx check of record ``i`` (one of them failed)."""
    c = counts[i]
    if checks["count"][i]:
        return _error(name, "count", f"must be in [1, {width}]; got {c}")
    if checks["rx"][i]:
        return _error(name, "rx", f"must be a UAV id in [0, {MAX_UAV_ID}]; got {rxs[i]}")
    ids = describe(flat_tx[i * width : i * width + c].tolist())
    if checks["tx"][i]:
        return _error(name, "tx", f"must hold UAV ids in [0, {MAX_UAV_ID}]; got {ids}")
    if checks["self"][i]:
        return _error(name, "tx", f"must not contain rx={rxs[i]}; got {ids}")
    return _error(name, "tx", f"must not repeat an id; got {ids}")


def _chunk_ids(name: str, rec: np.ndarray, i: int, per_message: int) -> np.ndarray | ProtocolError:
    """Record ``i``'s UAV ids (its ``count`` first entries of ``ids``), or the error
    naming the field that failed: the count, an id out of range, a repeated id."""
    c = int(rec["count"][i])
    if not 1 <= c <= per_message:
        return _error(name, "count", f"must be in [1, {per_message}]; got {c}")
    ids = rec["ids"][i, :c].copy()
    if ids.max() > MAX_UAV_ID:
        return _error(name, "ids", f"must hold UAV ids in [0, {MAX_UAV_ID}]; got {describe(ids.tolist())}")
    if np.unique(ids).shape[0] != c:
        return _error(name, "ids", f"must not repeat an id; got {describe(ids.tolist())}")
    return ids


def _per_chunk(
    name: str, rec: np.ndarray, per_message: int, build: Callable[[int, np.ndarray], Any]
) -> list[Any]:
    """Every record of a chunked per-UAV message: its ids (:func:`_chunk_ids`), then
    ``build(i, ids)`` — the message, or the :class:`ProtocolError` of a bad field."""
    out: list[Any] = []
    for i in range(rec.shape[0]):
        ids = _chunk_ids(name, rec, i, per_message)
        out.append(ids if isinstance(ids, ProtocolError) else build(i, ids))
    return out


def _decode_truth(rec: np.ndarray) -> list[Truth | ProtocolError]:
    with np.errstate(invalid="ignore"):  # signalling NaNs from the wire become quiet NaNs
        position = rec["position"].astype(np.float64)
        velocity = rec["velocity"].astype(np.float64)

    def build(i: int, ids: np.ndarray) -> Truth:
        c = ids.shape[0]
        return make_unchecked(
            Truth, round=int(rec["round"][i]), chunk=int(rec["chunk"][i]), ids=ids,
            positions=position[i, : 3 * c].reshape(c, 3),
            velocities=velocity[i, : 3 * c].reshape(c, 3),
            sim_time_s=int(rec["sim_time"][i]) / 1e6,
        )

    return _per_chunk("SWARM_TRUTH_SIM_ONLY", rec, UAVS_PER_TRUTH, build)


def _decode_baro(rec: np.ndarray) -> list[Baro | ProtocolError]:
    with np.errstate(invalid="ignore"):
        altitude = rec["altitude"].astype(np.float64)

    def build(i: int, ids: np.ndarray) -> Baro:
        return make_unchecked(Baro, round=int(rec["round"][i]), chunk=int(rec["chunk"][i]), ids=ids,
                              altitude_m=altitude[i, : ids.shape[0]])

    return _per_chunk("SWARM_BARO", rec, UAVS_PER_BARO, build)


def _decode_nav(rec: np.ndarray) -> list[NavEstimate | ProtocolError]:
    name = "SWARM_NAV_ESTIMATE"

    def build(i: int, ids: np.ndarray) -> NavEstimate | ProtocolError:
        c = ids.shape[0]
        status = rec["status"][i, :c].copy()
        if status.max() > 3:
            return _error(name, "status", f"must hold codes in [0, 3]; got {describe(status.tolist())}")
        pcode = rec["position"][i, : 3 * c].astype(np.int64)
        pos = np.where(pcode == _POS_UNKNOWN, np.nan, pcode / 1e3).reshape(c, 3)
        vel = _code_to_saturating(rec["velocity"][i, : 3 * c], 0.01, _VEL_UNKNOWN, _VEL_SAT).reshape(c, 3)
        scode = rec["position_std"][i, : 3 * c].reshape(c, 3)
        std = np.where(scode == _STD_UNKNOWN, np.nan, scode / 1e3)
        corr = rec["correlation"][i, : 3 * c].reshape(c, 3).astype(np.float64)
        corr = np.where(corr == _CORR_UNKNOWN, 0.0, corr / 127.0)
        cov = std[:, :, None] * std[:, None, :]
        for k, (a, b) in enumerate(_CORR_PAIRS):
            cov[:, a, b] *= corr[:, k]
            cov[:, b, a] *= corr[:, k]
        vcode = rec["velocity_std"][i, :c]
        vstd = np.where(vcode == _STD_UNKNOWN, np.nan, vcode / 1e3)
        return make_unchecked(
            NavEstimate, round=int(rec["round"][i]), time_s=int(rec["time_usec"][i]) / 1e6, ids=ids,
            positions=pos, velocities=vel, position_cov=cov, velocity_std=vstd, status=status,
            epoch=int(rec["epoch"][i]), chunk=int(rec["chunk"][i]),
        )

    return _per_chunk(name, rec, UAVS_PER_NAV, build)


def _decode_offsets(name: str, field: str, rec: np.ndarray, i: int, c: int) -> np.ndarray | ProtocolError:
    code = rec[field][i, :c].astype(np.int64)
    if np.any(np.abs(code) > _OFFSET_MAX_PS):
        return _error(name, field, f"must be within +-{_OFFSET_MAX_PS} ps; got {describe(code.tolist())}")
    return code / 1e12


def _decode_ppm(
    name: str, field: str, rec: np.ndarray, i: int, c: int, *, std: bool, unit: str = "ppm"
) -> np.ndarray | ProtocolError:
    with np.errstate(invalid="ignore"):
        ppm = rec[field][i, :c].astype(np.float64)
    bad = np.isinf(ppm) | (ppm < 0.0) if std else ~np.isfinite(ppm)
    if np.any(bad):
        what = "standard deviations >= 0 or NaN" if std else "finite skews"
        return _error(name, field, f"must hold {what} ({unit}); got {describe(ppm.tolist())}")
    return ppm * 1e-6


def _first_error(*values: Any) -> ProtocolError | None:
    return next((v for v in values if isinstance(v, ProtocolError)), None)


def _decode_clock_truth(rec: np.ndarray) -> list[ClockTruth | ProtocolError]:
    name = "SWARM_CLOCK_TRUTH_SIM_ONLY"

    def build(i: int, ids: np.ndarray) -> ClockTruth | ProtocolError:
        c = ids.shape[0]
        offsets = _decode_offsets(name, "offset", rec, i, c)
        skews = _decode_ppm(name, "skew", rec, i, c, std=False)
        return _first_error(offsets, skews) or make_unchecked(
            ClockTruth, round=int(rec["round"][i]), chunk=int(rec["chunk"][i]), ids=ids, offsets_s=offsets,
            skews=skews,
        )

    return _per_chunk(name, rec, UAVS_PER_CLOCK_TRUTH, build)


def _decode_clock_estimate(rec: np.ndarray) -> list[ClockEstimate | ProtocolError]:
    name = "SWARM_CLOCK_ESTIMATE"

    def build(i: int, ids: np.ndarray) -> ClockEstimate | ProtocolError:
        c = ids.shape[0]
        offsets = _decode_offsets(name, "offset", rec, i, c)
        offset_std = _decode_ppm(name, "offset_std", rec, i, c, std=True, unit="s")  # the same checks
        skews = _decode_ppm(name, "skew", rec, i, c, std=False)
        skew_std = _decode_ppm(name, "skew_std", rec, i, c, std=True)
        return _first_error(offsets, offset_std, skews, skew_std) or make_unchecked(
            ClockEstimate, round=int(rec["round"][i]), chunk=int(rec["chunk"][i]),
            time_s=int(rec["time_usec"][i]) / 1e6, ids=ids, offsets_s=offsets,
            offset_std_s=offset_std * 1e6, skews=skews, skew_std=skew_std,
        )

    return _per_chunk(name, rec, UAVS_PER_CLOCK_ESTIMATE, build)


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
    ID_RANGE_COMPACT: _decode_compact,
    ID_RANGE_COMPACT_BASED: functools.partial(_decode_compact, based=True),
    ID_RANGE_COMPACT_CLOCKED: functools.partial(_decode_compact, clocked=True),
    ID_TRUTH: _decode_truth,
    ID_BARO: _decode_baro,
    ID_NAV: _decode_nav,
    ID_CLOCK_TRUTH: _decode_clock_truth,
    ID_CLOCK_ESTIMATE: _decode_clock_estimate,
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

