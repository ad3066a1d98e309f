"""Reassemble polling rounds from typed messages that arrive late, twice, or never.

:class:`RoundAssembler` collects ``RangeReport`` and ``CompactReport`` (the two forms of
a receiver's report, merged into the same matrices), ``Truth``, ``ClockTruth`` (the true
clocks, issue 15) and ``RoundEnd`` messages by round and hands out an :class:`AssembledRound` once the round is

- **complete**: its ``RoundEnd`` and as many distinct reports and truth chunks as it
  announced have arrived (returned by the :meth:`~RoundAssembler.add` that completed it);
- **superseded**: a newer round has started (two of its messages arrived) and nothing
  came for this one for ``superseded_after_s``: the relay sends rounds in order, so the
  rest was lost. This keeps a lossy link from waiting ``timeout_s`` for every round;
- **timed out**: nothing arrived for ``timeout_s`` (:meth:`~RoundAssembler.poll`);
- **evicted**: more than ``max_open_rounds`` are open (the oldest closes, ``timed_out``);
- **flushed**: :meth:`~RoundAssembler.flush` at the end of a stream or replay.

Rounds leave in increasing order. A report is identified by its form, ``rx`` and
``chunk`` (each form numbers its chunks apart), a truth message by its kind and ``chunk``: copies count in ``duplicates``, never twice in a range. The
assembler reads no clock: the caller passes ``now_s`` (monotonic live, the ``.tlog``
stamp in a replay). Rejections are counted by reason in ``rejected``:
``round_already_done``, ``round_too_old`` (beyond ``history``), ``round_too_far_ahead``
(beyond ``max_round_jump``), ``uav_id_out_of_range`` (ids or announced sizes beyond
``max_uavs``, or ids beyond the round's ``num_uavs``) and ``round_end_conflict``.
A round's ``num_uavs`` comes from its ``RoundEnd``, else a ``Poll`` for it, else the
previous round, else the largest id seen + 1.
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass, field

import numpy as np

from mavlink_bridge import messages
from swarmloc.validate import check_int, check_real

__all__ = ["AssembledRound", "RoundAssembler"]

log = logging.getLogger(__name__)


_NOT_A_ROUNDS = (messages.Heartbeat, messages.NavEstimate, messages.ClockEstimate)
_REPORTS = (messages.RangeReport, messages.CompactReport)
_ID_CHUNKS = (messages.Truth, messages.Baro, messages.ClockTruth)
_SIZED = (messages.RoundEnd, messages.Poll)
"""Message kinds :meth:`RoundAssembler.add` tells apart (tuples: a ``A | B`` union is built anew
at every call)."""


@dataclass(frozen=True, eq=False)
class AssembledRound:
    """One polling round as the ground station saw it.

    Attributes
    ----------
    round : int
        Round number.
    num_uavs : int
        L (see the module docstring for where it comes from).
    ranges : ndarray of float64, shape (L, L)
        ``[rx, tx]`` ranges [m]; ``np.inf`` = missing; diagonal 0.
    doppler_hz, snr_db : ndarray of float64, shape (L, L)
        NaN = missing (Doppler also for links of compact reports, which do not carry it).
    quality : ndarray of uint8, shape (L, L)
        0 = missing or not carried (compact reports).
    reports_expected : int or None
        From ``RoundEnd`` (``None`` if it never arrived): reports of both forms.
    reports_received : int
        Distinct reports (full and compact) that arrived.
    links_expected : int or None
        From ``RoundEnd``.
    links_received : int
        Links in the distinct reports received.
    duplicates : int
        Copies of reports, truth chunks or ``RoundEnd`` that arrived again.
    complete : bool
        ``RoundEnd`` arrived and all it announced arrived.
    timed_out : bool
        Closed by ``timeout_s`` (or by eviction), not by completion, supersession or ``flush``.
    truth_positions, truth_velocities : ndarray of float64, shape (L, 3), or None
        Simulation truth, NaN rows for UAVs whose truth did not arrive (or arrived
        with a NaN or inf in it); ``None`` if no truth arrived at all.
    truth_expected : int or None
        From ``RoundEnd``: ``SWARM_TRUTH_SIM_ONLY`` and ``SWARM_CLOCK_TRUTH_SIM_ONLY`` together.
    truth_received : int
        Distinct truth chunks received (of both).
    sim_time_s : float or None
        From ``RoundEnd`` (else from a truth message).
    first_seen_s, last_seen_s : float
        ``now_s`` of the round's first and last message.
    superseded : bool
        Closed incomplete because a newer round had started (module docstring).
    baro_altitude_m : ndarray of float64, shape (L,), or None
        Each UAV's barometric altitude (``SWARM_BARO``), NaN where none arrived; ``None``
        if the round carried no baro at all. Baro chunks are not announced by
        ``RoundEnd``: a lost one leaves NaN, it does not hold the round open.
    truth_clock_offsets_s, truth_clock_skews : ndarray of float64, shape (L,), or None
        SIMULATION ONLY (``SWARM_CLOCK_TRUTH_SIM_ONLY``, issue 15): every node's true clock
        offset [s] and skew at the round's start, NaN where none arrived; ``None`` if the
        round carried no clock truth (ideal clocks).
    clock_age : ndarray of uint8, shape (L, L), or None
        ``[rx, tx]``: the ``clock_age`` of the compact report that carried the link
        (``SWARM_RANGE_COMPACT_CLOCKED``, issue 15): its ``ranges`` entry is a residual, the
        clocks' term predicted from the station's clock estimate of round ``round - age``
        still to be added back (the station's processor does); 0 = a (pseudo-)range as
        measured. ``None`` if no report of the round carried one.
    """

    round: int
    num_uavs: int
    ranges: np.ndarray
    doppler_hz: np.ndarray
    snr_db: np.ndarray
    quality: np.ndarray
    reports_expected: int | None
    reports_received: int
    links_expected: int | None
    links_received: int
    duplicates: int
    complete: bool
    timed_out: bool
    truth_positions: np.ndarray | None
    truth_velocities: np.ndarray | None
    truth_expected: int | None
    truth_received: int
    sim_time_s: float | None
    first_seen_s: float
    last_seen_s: float
    superseded: bool = False
    baro_altitude_m: np.ndarray | None = None
    truth_clock_offsets_s: np.ndarray | None = None
    truth_clock_skews: np.ndarray | None = None
    clock_age: np.ndarray | None = None

    @classmethod
    def from_ranges(
        cls,
        round_idx: int,
        ranges: np.ndarray,
        *,
        truth_positions: np.ndarray | None = None,
        truth_velocities: np.ndarray | None = None,
        sim_time_s: float | None = None,
        links: int | None = None,
    ) -> AssembledRound:
        """A round as if every report of an (L, L) ``[rx, tx]`` range matrix had arrived
        (one per receiver, no Doppler or SNR, quality 1), for feeding
        :class:`~swarmapp.station.processor.RoundProcessor` without a wire (studies,
        tests). ``links`` (default: the finite off-diagonal entries) is what ``RoundEnd``
        announced and what arrived; without ``sim_time_s`` the round has no ``RoundEnd``
        (incomplete, timed out), as when it was lost. ``truth_velocities`` defaults to
        zeros where there is truth."""
        n = ranges.shape[0]
        nan = np.full((n, n), np.nan)
        count = int(np.isfinite(ranges).sum() - np.isfinite(np.diag(ranges)).sum()) if links is None else links
        ended = sim_time_s is not None
        return cls(
            round=round_idx, num_uavs=n, ranges=ranges, doppler_hz=nan, snr_db=nan,
            quality=np.ones((n, n), np.uint8), reports_expected=n, reports_received=n,
            links_expected=count, links_received=count, duplicates=0, complete=ended, timed_out=not ended,
            truth_positions=truth_positions,
            truth_velocities=(
                truth_velocities if truth_velocities is not None
                else None if truth_positions is None else np.zeros_like(truth_positions)
            ),
            truth_expected=None, truth_received=0, sim_time_s=sim_time_s, first_seen_s=0.0, last_seen_s=0.0,
        )

    @property
    def reports_lost(self) -> int | None:
        """Reports announced but not received (``None`` without ``RoundEnd``)."""
        if self.reports_expected is None:
            return None
        return max(0, self.reports_expected - self.reports_received)


@dataclass
class _OpenRound:
    first_seen_s: float
    last_seen_s: float
    reports: dict[tuple[bool, int, int], messages.Report] = field(default_factory=dict)
    truth: dict[int, messages.Truth] = field(default_factory=dict)
    clock_truth: dict[int, messages.ClockTruth] = field(default_factory=dict)
    baro: dict[int, messages.Baro] = field(default_factory=dict)
    end: messages.RoundEnd | None = None
    poll_num_uavs: int | None = None
    duplicates: int = 0
    max_id: int = -1

    def is_complete(self) -> bool:
        return (
            self.end is not None
            and len(self.reports) >= self.end.reports_sent
            and len(self.truth) + len(self.clock_truth) >= self.end.truth_sent
        )


class RoundAssembler:
    """Collect typed messages into rounds (see the module docstring).

    Parameters
    ----------
    timeout_s : float
        A round with no new message for this long is closed by :meth:`poll`; > 0.
    max_uavs : int
        Ids >= this are rejected on arrival (1..65535).
    max_open_rounds : int
        Rounds assembled at once; more evicts the oldest (bounds memory).
    history : int
        Rounds remembered as done, and the oldest round accepted behind the newest.
    max_round_jump : int
        How far ahead of the newest round seen a round number may jump.
    superseded_after_s : float, optional
        An incomplete round older than a started one is closed after this long
        without news (> 0); default ``min(0.05, timeout_s)``. Longer than the
        network's reordering delay, much shorter than a round period.

    Attributes
    ----------
    rejected : dict[str, int]
        Rejected messages by reason.
    duplicates : int
        Duplicate messages over all rounds.
    rounds_completed, rounds_superseded, rounds_timed_out, rounds_flushed : int
        How rounds were closed.
    """

    def __init__(
        self,
        *,
        timeout_s: float,
        max_uavs: int = messages.NO_UAV,
        max_open_rounds: int = 8,
        history: int = 1024,
        max_round_jump: int = 1000,
        superseded_after_s: float | None = None,
    ) -> None:
        check_real("RoundAssembler.timeout_s", timeout_s, lo=0, lo_open=True, what="a number")
        if superseded_after_s is None:
            superseded_after_s = min(0.05, float(timeout_s))
        check_real("RoundAssembler.superseded_after_s", superseded_after_s, lo=0, lo_open=True, what="a number")
        for name, value, lo, hi in (
            ("max_uavs", max_uavs, 1, messages.NO_UAV),
            ("max_open_rounds", max_open_rounds, 1, 10**6),
            ("history", history, 1, 10**9),
            ("max_round_jump", max_round_jump, 1, 2**32),
        ):
            check_int(f"RoundAssembler.{name}", value, lo=lo, hi=hi)
        self.timeout_s = float(timeout_s)
        self.superseded_after_s = float(superseded_after_s)
        self.max_uavs = max_uavs
        self.max_open_rounds = max_open_rounds
        self.history = history
        self.max_round_jump = max_round_jump
        self._open: dict[int, _OpenRound] = {}
        self._held: dict[int, AssembledRound] = {}  # closed, waiting for an older open round
        self._newest_started: int | None = None
        self._done: collections.OrderedDict[int, None] = collections.OrderedDict()
        self._newest: int | None = None
        self._last_num_uavs: int | None = None
        self.rejected: dict[str, int] = collections.defaultdict(int)
        self.duplicates = 0
        self.rounds_completed = 0
        self.rounds_superseded = 0
        self.rounds_timed_out = 0
        self.rounds_flushed = 0

    def _reject(self, reason: str) -> list[AssembledRound]:
        self.rejected[reason] += 1
        return []

    def add(self, msg: messages.Message, now_s: float) -> list[AssembledRound]:
        """Take one typed message; return the rounds it made ready (usually none or one), in order.

        Heartbeats and uplink estimates are ignored; a :class:`~mavlink_bridge.messages.Poll` only records the
        round's ``num_uavs``.
        """
        if isinstance(msg, _NOT_A_ROUNDS):  # the uplink is not a round's
            return []
        r = msg.round
        if r in self._done:
            return self._reject("round_already_done")
        if self._newest is not None:
            if r < self._newest - self.history:
                return self._reject("round_too_old")
            if r > self._newest + self.max_round_jump:
                return self._reject("round_too_far_ahead")
        top = -1
        report = isinstance(msg, _REPORTS)
        if report:
            top = max(msg.rx, int(msg.tx.max()))
        elif isinstance(msg, _ID_CHUNKS):
            top = int(msg.ids.max())
        if top >= self.max_uavs:
            return self._reject("uav_id_out_of_range")
        if isinstance(msg, _SIZED):
            if msg.num_uavs > self.max_uavs:
                return self._reject("uav_id_out_of_range")
        st = self._open.get(r)
        if st is not None and st.end is not None and top >= st.end.num_uavs:
            return self._reject("uav_id_out_of_range")
        if st is None:
            if len(self._open) + len(self._held) >= self.max_open_rounds and self._open:
                self._close(min(self._open), timed_out=True)
                self.rounds_timed_out += 1
            st = self._open[r] = _OpenRound(first_seen_s=now_s, last_seen_s=now_s)
            self._newest = r if self._newest is None else max(self._newest, r)
        st.last_seen_s = max(st.last_seen_s, now_s)
        store: dict | None = None  # a chunked message's place in the round, and its key
        if report:
            store, key = st.reports, (isinstance(msg, messages.CompactReport), msg.rx, msg.chunk)
        elif isinstance(msg, messages.Truth):
            store, key = st.truth, msg.chunk
        elif isinstance(msg, messages.ClockTruth):
            store, key = st.clock_truth, msg.chunk
        elif isinstance(msg, messages.Baro):
            store, key = st.baro, msg.chunk
        if store is not None:
            if key in store:
                st.duplicates += 1
                self.duplicates += 1
            else:
                store[key] = msg
                st.max_id = max(st.max_id, top)
        if isinstance(msg, messages.RoundEnd):
            if st.end is None:
                st.end = msg
            elif (st.end.num_uavs, st.end.reports_sent, st.end.truth_sent) != (
                msg.num_uavs, msg.reports_sent, msg.truth_sent,
            ):
                self.rejected["round_end_conflict"] += 1
            else:
                st.duplicates += 1
                self.duplicates += 1
        elif isinstance(msg, messages.Poll):
            st.poll_num_uavs = msg.num_uavs
        started = len(st.reports) + len(st.truth) + len(st.clock_truth) + (st.end is not None) >= 2
        if started and (self._newest_started is None or r > self._newest_started):
            self._newest_started = r
        if st.is_complete():
            self._close(r, timed_out=False)
            self.rounds_completed += 1
        self._supersede(now_s)
        return self._release()

    def poll(self, now_s: float) -> list[AssembledRound]:
        """Close the rounds idle for ``timeout_s`` (or superseded, see the module docstring)
        at ``now_s``; return the rounds ready, in round order."""
        due = sorted(r for r, st in self._open.items() if now_s - st.last_seen_s >= self.timeout_s)
        self.rounds_timed_out += len(due)
        for r in due:
            self._close(r, timed_out=True)
        self._supersede(now_s)
        return self._release()

    def flush(self) -> list[AssembledRound]:
        """Close and return every open round (end of stream), oldest first."""
        rounds = sorted(self._open)
        self.rounds_flushed += len(rounds)
        for r in rounds:
            self._close(r, timed_out=False)
        return self._release()

    def _supersede(self, now_s: float) -> None:
        """Close the incomplete rounds older than a started one, once they are quiet."""
        if self._newest_started is None or not self._open or min(self._open) >= self._newest_started:
            return  # (every message calls this: ~1000 a round at L = 1000)
        for r in sorted(self._open):
            if r >= self._newest_started:
                break
            if now_s - self._open[r].last_seen_s >= self.superseded_after_s:
                self.rounds_superseded += 1
                self._close(r, timed_out=False, superseded=True)

    def _release(self) -> list[AssembledRound]:
        """Closed rounds that no open round is older than, in round order."""
        if not self._held:
            return []
        oldest_open = min(self._open, default=None)
        ready = sorted(r for r in self._held if oldest_open is None or r < oldest_open)
        return [self._held.pop(r) for r in ready]

    def _close(self, r: int, *, timed_out: bool, superseded: bool = False) -> None:
        """Assemble open round ``r`` and hold it for :meth:`_release`."""
        st = self._open.pop(r)
        self._done[r] = None
        while len(self._done) > self.history:
            self._done.popitem(last=False)
        end = st.end
        if end is not None:
            L = end.num_uavs
        elif st.poll_num_uavs is not None:
            L = st.poll_num_uavs
        elif self._last_num_uavs is not None and self._last_num_uavs > st.max_id:
            L = self._last_num_uavs
        else:
            L = max(st.max_id + 1, 1)
        self._last_num_uavs = L
        reports = list(st.reports.values())
        if st.max_id >= L:  # some ids lie beyond the announced swarm size
            fits = [rep.rx < L and int(rep.tx.max()) < L for rep in reports]
            self.rejected["uav_id_out_of_range"] += fits.count(False)
            reports = [rep for rep, ok in zip(reports, fits, strict=True) if ok]
        ranges, doppler, snr, quality = messages.assemble(reports, L)
        truth_pos = truth_vel = None
        sim_time = end.sim_time_s if end is not None else None
        if st.truth:
            truth_pos = np.full((L, 3), np.nan)
            truth_vel = np.full((L, 3), np.nan)
            for t in st.truth.values():
                keep = t.ids < L
                if not np.all(keep):
                    self.rejected["uav_id_out_of_range"] += 1
                truth_pos[t.ids[keep]] = t.positions[keep]
                truth_vel[t.ids[keep]] = t.velocities[keep]
                if sim_time is None:
                    sim_time = t.sim_time_s
            # Scoring treats a NaN row as "no truth": so is a row with inf in it.
            bad = ~(np.isfinite(truth_pos).all(axis=1) & np.isfinite(truth_vel).all(axis=1))
            truth_pos[bad] = truth_vel[bad] = np.nan
        baro = None
        if st.baro:
            baro = np.full(L, np.nan)
            for b in st.baro.values():
                keep = b.ids < L
                baro[b.ids[keep]] = np.where(np.isfinite(b.altitude_m[keep]), b.altitude_m[keep], np.nan)
        clock_off = clock_skew = None
        if st.clock_truth:
            clock_off, clock_skew = np.full(L, np.nan), np.full(L, np.nan)
            for c in st.clock_truth.values():
                keep = c.ids < L
                clock_off[c.ids[keep]] = c.offsets_s[keep]
                clock_skew[c.ids[keep]] = c.skews[keep]
        complete = st.is_complete() and len(reports) == len(st.reports)
        if not complete:
            log.info(
                "round %d closed incomplete (%s): %d/%s reports", r,
                "superseded" if superseded else "timeout" if timed_out else "flush", len(st.reports),
                end.reports_sent if end is not None else "?",
            )
        self._held[r] = AssembledRound(
            round=r, num_uavs=L, ranges=ranges, doppler_hz=doppler, snr_db=snr, quality=quality,
            reports_expected=end.reports_sent if end is not None else None,
            reports_received=len(st.reports),
            links_expected=end.links_sent if end is not None else None,
            links_received=sum(rep.tx.shape[0] for rep in reports),
            duplicates=st.duplicates, complete=complete, timed_out=timed_out and not complete,
            truth_positions=truth_pos, truth_velocities=truth_vel,
            truth_expected=end.truth_sent if end is not None else None,
            truth_received=len(st.truth) + len(st.clock_truth), sim_time_s=sim_time,
            first_seen_s=st.first_seen_s, last_seen_s=st.last_seen_s,
            superseded=superseded and not complete, baro_altitude_m=baro,
            truth_clock_offsets_s=clock_off, truth_clock_skews=clock_skew, clock_age=_clock_ages(reports, L),
        )


def _clock_ages(reports: list[messages.Report], L: int) -> np.ndarray | None:
    """(L, L) ``[rx, tx]`` clock_age of each link's report (:class:`AssembledRound`), or None
    when no report carried one (every round of ideal clocks)."""
    if not any(getattr(r, "clock_age", 0) for r in reports):
        return None
    age = np.zeros((L, L), dtype=np.uint8)
    for r in reports:  # a pair link's reverse first, as in messages.assemble
        back = getattr(r, "back_m", None)
        if back is not None:
            age[r.tx[~np.isnan(back)].astype(np.int64), r.rx] = r.clock_age
    for r in reports:  # in messages.assemble's order: a link listed twice keeps its last report's age
        age[r.rx, r.tx.astype(np.int64)] = getattr(r, "clock_age", 0)
    return age
