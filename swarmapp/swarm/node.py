"""The simulated swarm and its relay: the air side of DESIGN.md §1.

Every polling round the swarm moves to the round's time, every UAV transmits one
OTFS frame and the others range it (:func:`scenarios.air.poll_round`); the relay
then sends the links its ``[reporting]`` policy chooses (:mod:`scenarios.reporting`;
default all) to the ground station as ``SWARM_RANGE_REPORT`` (or ``SWARM_RANGE_COMPACT``) chunks, the
simulation-only ``SWARM_TRUTH_SIM_ONLY`` chunks (with ``[clocks]`` not ideal, also the
true clocks in ``SWARM_CLOCK_TRUTH_SIM_ONLY``) and one ``SWARM_ROUND_END``. With
``[clocks] model = "tcxo"`` every node keeps its own clock (:class:`scenarios.clocks.ClockModel`,
advanced to each round's time) and the reported ranges are one-way pseudo-ranges
(docs/clocks.md).
The scenario's ``[network]`` packet loss drops packets of the round (reports,
truth and the round end alike) before they reach the socket; HEARTBEATs are not
subject to it. The link has a rate (``[network].link_rate_bps``): the relay paces a
round's packets to it (:class:`mavlink_bridge.pacing.LinkPacer`), so a round takes the
airtime its bytes need, and one that does not fit its period is late or cut
(``[network].overflow``, :func:`run_swarm`). The simulation-only truth travels beside
the simulated link: sent first, unpaced, never cut.

Round trigger: by default the swarm free-runs, one round every
``[rounds].period_s`` of wall time (simulated time = round × period). With
``--poll`` it waits for ``SWARM_POLL`` from the ground station and runs the round
asked for; a poll for a round it already sent re-sends that round (the station
lost it).

It stops after ``[rounds].count`` rounds (or ``--rounds``), on SIGINT/SIGTERM, or
when a ground station that was heard goes silent for ``--peer-timeout`` seconds
(it reports it and exits cleanly). Its last act is a HEARTBEAT with
``MAV_STATE_POWEROFF``, which tells the station the run is over.

Faults on purpose (:class:`SwarmFaults`, for the fault campaign ``swarmloc chaos``):
``--silent-uav UAV:FIRST:LAST`` turns a UAV's radio off for rounds FIRST..LAST
(it neither transmits nor receives; its truth is still sent, for scoring);
``--die-mid-round R`` kills the relay (SIGKILL, no goodbye) after it has sent half
of round R's packets; ``--start-round N`` starts at round N, as a relay restarted
after a crash resumes (the motion is replayed to that round's time).
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mavlink_bridge import messages
from mavlink_bridge.messages import MAV_STATE_ACTIVE, MAV_STATE_POWEROFF
from swarmapp.lifecycle import stop_on_signals
from swarmloc.errors import ConfigError
from swarmloc.validate import check_int

__all__ = ["RelayClocks", "RoundLink", "SwarmFaults", "SwarmNode", "SwarmOptions", "link_summary", "run_node", "run_swarm"]

log = logging.getLogger(__name__)

SWARM_SYSID = 1
RELAY_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER: the relay
MAV_TYPE_ONBOARD_CONTROLLER = 18


@dataclass(frozen=True)
class SwarmFaults:
    """Faults the swarm injects on purpose (see the module docstring).

    Attributes
    ----------
    silent : tuple of (uav, first, last)
        UAV ``uav`` is silent in rounds ``first`` .. ``last`` (inclusive).
    die_mid_round : int or None
        Kill the relay half-way through sending this round.
    """

    silent: tuple[tuple[int, int, int], ...] = ()
    die_mid_round: int | None = None

    def __post_init__(self) -> None:
        for entry in self.silent:
            if (
                len(entry) != 3
                or not all(isinstance(x, int) and x >= 0 for x in entry)
                or entry[1] > entry[2]
            ):
                raise ConfigError(
                    f"SwarmFaults.silent entries must be (uav, first, last) ints >= 0 with "
                    f"first <= last; got {entry!r}"
                )
        if self.die_mid_round is not None:
            check_int("SwarmFaults.die_mid_round", self.die_mid_round, lo=0)

    @classmethod
    def parse_silent(cls, text: str) -> tuple[int, int, int]:
        """``"UAV:FIRST:LAST"`` → ``(uav, first, last)``."""
        try:
            uav, first, last = (int(x) for x in text.split(":"))
        except ValueError:
            raise ConfigError(f"--silent-uav must look like UAV:FIRST:LAST (ints); got {text!r}") from None
        return uav, first, last

    def silent_mask(self, round_idx: int, size: int) -> np.ndarray | None:
        """UAVs silent in ``round_idx``, shape (size,); ``None`` if none is."""
        ids = [u for u, first, last in self.silent if first <= round_idx <= last]
        if not ids:
            return None
        mask = np.zeros(size, dtype=bool)
        mask[ids] = True
        return mask


@dataclass
class SentRound:
    round: int
    packets: list[Any]
    dropped: int
    links: int
    ranging_s: float


class SwarmNode:
    """The swarm's motion, its polling rounds and the relay's packet list.

    Parameters
    ----------
    scenario : scenarios.model.Scenario
    """

    def __init__(self, scenario: Any, *, faults: SwarmFaults | None = None, flight: Any = None) -> None:
        from scenarios.air import BaroModel, PacketLossModel
        from scenarios.clocks import ClockModel
        from scenarios.motion import SwarmMotion
        from scenarios.reporting import LinkReporter

        self.scenario = scenario
        self.faults = faults or SwarmFaults()
        for uav, _, _ in self.faults.silent:
            if uav >= scenario.size:
                raise ConfigError(f"--silent-uav UAV must be < the swarm size {scenario.size}; got {uav}")
        self.motion = SwarmMotion.from_scenario(scenario)
        self.air_rng = scenario.rng("air")
        self.loss = PacketLossModel.from_scenario(scenario)
        self.baro = BaroModel.from_scenario(scenario)
        self.reporter = LinkReporter.from_scenario(scenario)  # [reporting]: which links are sent
        # [clocks]: every node's own clock (issue 15); None with ideal clocks (nothing changes)
        self.clocks = ClockModel.from_scenario(scenario)
        # compact reports with own clocks: the station's broadcast estimates, to code residuals
        self.clock_table = (
            RelayClocks(scenario.nodes) if self.clocks is not None and self.reporter.message == "compact" else None
        )
        self.period_s = float(scenario.rounds.period_s)
        self._cache: dict[int, SentRound] = {}
        self.flight = flight  # scenarios.autopilot.FlightSim: the UAVs' autopilots (None: none)
        self.flight_log: list[tuple[int, float, np.ndarray, np.ndarray]] = []

    def make_round(self, round_idx: int) -> SentRound:
        """Move to the round's time, range, choose the links to report (``[reporting]``), and
        build the packets that survive the network."""
        from scenarios.air import frame_seconds, poll_round, slot_times, world_state

        if round_idx in self._cache:  # a re-poll: the same round again, same loss draw
            return self._cache[round_idx]
        t_round = round_idx * self.period_s
        if t_round < self.motion.t_s - 1e-9:
            raise ConfigError(
                f"swarm: round {round_idx} (t = {t_round:g} s) is before the swarm's time "
                f"{self.motion.t_s:g} s"
            )
        self.motion.advance(t_round - self.motion.t_s)
        t0 = time.perf_counter()
        # NED truth; the beacons are nodes L .. L + B - 1 (scenarios.air.world_state)
        box_p, box_v = self.motion.positions, self.motion.velocities
        if self.flight is not None:
            self.flight.advance(t_round)
            self.flight_log.append((round_idx, t_round, *self.flight.errors()))
            if self.flight.guidance == "onboard":  # the UAVs fly on their own estimates
                box_p, box_v = self.flight.box_positions(), self.flight.box_velocities()
        pos, vel = world_state(self.scenario, box_p, box_v)
        # each link at its transmitter's slot in the order SWARM_POLL announced
        timed = self.scenario.ranging.timing == "timed"
        clock: dict[str, Any] = {}
        if self.clocks is not None:  # each link time-stamped on its receiver's clock: pseudo-ranges
            self.clocks.advance(t_round)
            clock = {"clock_offsets_s": self.clocks.offsets_s, "clock_skews": self.clocks.skews}
        meas = poll_round(
            self.scenario, pos, vel, self.air_rng,
            silent=self.faults.silent_mask(round_idx, self.scenario.nodes),
            slot_s=slot_times(round_idx, len(pos), frame_seconds(self.scenario)) if timed else None,
            **clock,
        )
        ranging_s = time.perf_counter() - t0
        ranges = meas.ranges
        age = 0
        if self.clock_table is not None:  # compact reports of residuals (SWARM_RANGE_COMPACT_CLOCKED)
            slots = slot_times(round_idx, len(pos), frame_seconds(self.scenario)) if timed else np.zeros(len(pos))
            age, ranges = self.clock_table.residuals(round_idx, t_round, slots, ranges)
        chosen = self.reporter.select(ranges, meas.snr_db, clocked=age > 0)  # None: every measured link
        back = None
        if age:  # residuals: each chosen link's reverse rides in it, free (a pair link)
            back, too_far = _pair_backs(ranges, chosen)
            if too_far > RelayClocks.MAX_OUTSIDE * max(int(np.count_nonzero(~np.isnan(back))) + too_far, 1):
                # the estimate is too far off for the pair links (round 1 after round 0's skews, 0.1 ppm:
                # 30 m a second): dropping those reverses would bias the clock solve toward the estimate
                log.info("swarm: round %d: %d pair links beyond their %g m; sent as measured", round_idx, too_far,
                         messages.PAIR_BACK_MAX_M)
                age, back, ranges = 0, None, meas.ranges
                chosen = self.reporter.select(ranges, meas.snr_db)
        if chosen is not None:
            ranges = np.where(chosen, ranges, np.inf)
        reports = messages.encode_round(
            round_idx, ranges, meas.doppler_hz, meas.snr_db, meas.quality.astype(np.uint8),
            message=self.reporter.message, **({"clock_age": age, "back_m": back} if age else {}),
        )
        truth: list[Any] = messages.encode_truth(round_idx, pos, vel, t_round)
        if self.clocks is not None:  # the true clocks at the round's start, for scoring only
            truth += messages.encode_clock_truth(round_idx, self.clocks.offsets_s, self.clocks.skews)
        size = self.scenario.size
        baro = [] if self.baro is None else messages.encode_baro(round_idx, self.baro.read(t_round, pos[:size]))
        end = messages.round_end(round_idx, meas.size, reports, truth, sim_time_s=t_round)
        packets: list[Any] = [*reports, *truth, *baro, end]
        lost = self.loss.drops(len(packets))
        kept = [p for p, drop in zip(packets, lost, strict=True) if not drop]
        out = SentRound(round_idx, kept, int(lost.sum()), sum(len(r.tx) for r in reports), ranging_s)
        self._cache = {round_idx: out}  # only the latest round can be re-polled
        return out


class RelayClocks:
    """The station's clock estimates as the relay received them, to code residuals (issue 15).

    Free-running clocks drift apart (0.5 ppm: 150 m of pseudo-range a second), so after a
    few seconds a receiver's pseudo-ranges span kilometres and its compact reports split by
    their 1966 m span. The relay hears every node's estimate (``SWARM_CLOCK_ESTIMATE`` is a
    broadcast): :meth:`residuals` removes the clocks' term predicted from the latest
    complete one (:func:`localization.clocks.predicted_clock_bias_m`, the decoded values),
    and the reports name its age (``SWARM_RANGE_COMPACT_CLOCKED``); the station adds back
    the same prediction from the same decoded values. The residual is the distance plus the
    estimate's error (ns: decimetres), so it stays within the span.

    Parameters
    ----------
    nodes : int
        Nodes (UAVs, then beacons) an estimate must cover to be used.
    """

    #: At most this share of a round's links may fall outside the span as residuals (each is
    #: then not reported); more means the estimate does not fit the clocks: the round is sent
    #: as measured (based reports).
    MAX_OUTSIDE = 0.01

    def __init__(self, nodes: int) -> None:
        self.nodes = int(nodes)
        self._chunks: dict[int, list[Any]] = {}
        self.latest: tuple[int, float, np.ndarray, np.ndarray] | None = None  # (round, time_s, offsets_s, skews)
        self.outside = 0  # links not reported: their residual fell outside the span

    def take(self, msg: Any) -> None:
        """Keep one ``SWARM_CLOCK_ESTIMATE`` chunk; a round whose chunks cover every node becomes
        the latest (if newer)."""
        if self.latest is not None and msg.round <= self.latest[0]:
            return
        chunks = self._chunks.setdefault(msg.round, [])
        chunks.append(msg)
        done = messages.clock_estimate_arrays(chunks, self.nodes)
        if done is not None:
            self.latest = (msg.round, *done)
            self._chunks = {r: c for r, c in self._chunks.items() if r > msg.round}

    def residuals(self, round_idx: int, t_s: float, slot_s: np.ndarray, ranges: np.ndarray) -> tuple[int, np.ndarray]:
        """``(clock_age, ranges)``: the round's pseudo-ranges minus the latest estimate's
        predicted clock term, links outside ``[0, COMPACT_RANGE_SPAN_M)`` as residuals not
        reported (``inf``); ``(0, ranges)`` unchanged without an estimate of age 1 .. 255, or
        when more than :data:`MAX_OUTSIDE` of the links would fall outside."""
        from localization.clocks import predicted_clock_bias_m

        if self.latest is None or not 1 <= round_idx - self.latest[0] <= messages.MAX_CLOCK_AGE:
            return 0, ranges
        est_round, est_t, off, skew = self.latest
        if ranges.shape != (self.nodes, self.nodes):
            return 0, ranges
        resid = ranges - predicted_clock_bias_m(t_s, slot_s, est_t, off, skew)
        measured = np.isfinite(ranges)
        np.fill_diagonal(measured, False)
        inside = measured & (resid >= 0.0) & (resid < messages.COMPACT_RANGE_SPAN_M)
        outside = int(np.count_nonzero(measured & ~inside))
        if outside > self.MAX_OUTSIDE * max(int(np.count_nonzero(measured)), 1):
            log.warning("swarm: round %d: %d links outside the span as residuals of the clock estimate of round %d; "
                        "sent as measured", round_idx, outside, est_round)
            return 0, ranges
        self.outside += outside
        out = np.where(inside, resid, np.inf)
        np.fill_diagonal(out, np.diag(ranges))
        return round_idx - est_round, out


def _pair_backs(residuals: np.ndarray, chosen: np.ndarray | None) -> tuple[np.ndarray, int]:
    """``(back, too_far)``: (L, L) ``[rx, tx]``, for each chosen link whose reverse was measured
    and not chosen, the reverse's residual minus its own (NaN: none), within what a pair link
    carries (``messages.PAIR_BACK_MAX_M``); and how many reverses lay beyond it (the estimate
    or the motion off by metres: not carried). The station then has the pair both ways: its
    two-way difference shows the clocks, and the pair's mean halves the noise."""
    sel = np.isfinite(residuals) if chosen is None else chosen & np.isfinite(residuals)
    np.fill_diagonal(sel, False)
    rev = residuals.T
    with np.errstate(invalid="ignore"):
        back = rev - residuals
        has = sel & ~sel.T & np.isfinite(rev)
        ok = has & (np.abs(back) <= messages.PAIR_BACK_MAX_M)
    return np.where(ok, back, np.nan), int(np.count_nonzero(has & ~ok))


nodes_run: list[SwarmNode] = []
"""The node of each :func:`run_swarm` of this process (its flight log is read at the end)."""


def _wait_for_peer(endpoint: Any, stop: threading.Event, timeout_s: float) -> bool:
    """Send heartbeats until the station answers (it learns our address from them)."""
    deadline = time.monotonic() + timeout_s
    while not stop.is_set() and time.monotonic() < deadline:
        endpoint.heartbeat(system_status=MAV_STATE_ACTIVE)
        for msg in endpoint.recv_many(0.2):
            if isinstance(msg, messages.Heartbeat | messages.Poll):
                return True
    if not stop.is_set():
        log.warning("no answer from the ground station after %.0f s; sending anyway", timeout_s)
    return False


@dataclass(frozen=True)
class RoundLink:
    """One round on the relay → station link (``[network]`` rate, overflow).

    Attributes
    ----------
    round : int
    packets, datagrams, bytes : int
        What the relay put on the link (whole MAVLink frames; the simulation-only truth
        travels beside the link and is not counted).
    cut_packets, cut_bytes : int
        Not sent: beyond the period's airtime (``overflow = "drop"``).
    airtime_s : float
        (bytes + overhead per datagram) · 8 / link rate.
    utilisation : float
        airtime / period (> 1: the round does not fit its period).
    late_s : float
        How long after its nominal start (first round + index × period) the round started
        (rounds slip with ``overflow = "late"``; the simulation's own lag counts too).
    """

    round: int
    packets: int
    datagrams: int
    bytes: int
    cut_packets: int
    cut_bytes: int
    airtime_s: float
    utilisation: float
    late_s: float

    @classmethod
    def of(cls, round_idx: int, report: Any, period_s: float, late_s: float) -> RoundLink:
        return cls(
            round=round_idx, packets=report.packets, datagrams=report.datagrams, bytes=report.bytes,
            cut_packets=report.cut_packets, cut_bytes=report.cut_bytes, airtime_s=report.airtime_s,
            utilisation=report.airtime_s / period_s, late_s=late_s,
        )


def link_summary(links: list[RoundLink], *, rate_bps: float, period_s: float) -> str:
    """The relay's end-of-run line on its link: bytes, airtime and utilisation per round."""
    if not links:
        return "link: no rounds sent"
    nbytes = np.array([x.bytes for x in links], dtype=float)
    airtime = np.array([x.airtime_s for x in links])
    late = sum(x.late_s > 0.5 * period_s for x in links)
    cut = [x for x in links if x.cut_packets]
    return (
        f"link {rate_bps / 1e6:g} Mbit/s: {len(links)} rounds, {int(nbytes.sum())} bytes; per round median "
        f"{np.median(nbytes):.0f} bytes, airtime {1e3 * np.median(airtime):.2f} ms (max {1e3 * airtime.max():.2f}), "
        f"utilisation {100 * np.median(airtime) / period_s:.1f} % (max {100 * airtime.max() / period_s:.1f} %); "
        f"{late} rounds started over half a period late; {len(cut)} cut at the period "
        f"({sum(x.cut_packets for x in cut)} packets not sent)"
    )


def _send_round(endpoint: Any, packets: list[Any], *, period_s: float, drop: bool) -> Any:
    """Truth beside the link, then the round's link packets paced (cut at one period with ``drop``)."""
    sim_only = messages.Truth | messages.ClockTruth
    truth = [p for p in packets if isinstance(p, sim_only)]
    link = [p for p in packets if not isinstance(p, sim_only)]
    if truth:
        endpoint.send_paced(truth, paced=False)
    pacer = getattr(endpoint, "pacer", None)
    deadline = pacer.start() + period_s if drop and pacer is not None else None
    return endpoint.send_paced(link, deadline=deadline)


def run_swarm(
    scenario: Any,
    endpoint: Any,
    *,
    rounds: int,
    poll: bool,
    stop: threading.Event,
    peer_timeout_s: float = 5.0,
    connect_timeout_s: float = 10.0,
    on_round: Any = None,
    start_round: int = 0,
    faults: SwarmFaults | None = None,
    keys: Any = None,
    node: SwarmNode | None = None,
    on_uplink: Any = None,
    on_clock: Any = None,
) -> str:
    """Run rounds ``start_round`` .. ``rounds - 1`` over ``endpoint``; return why it stopped.

    ``keys`` (a :class:`mavlink_bridge.keystore.StoreWatcher`) is asked before every
    round whether the key store was rotated; a new generation signs from the first round
    boundary ``ROTATION_DELAY_S`` after it was seen. ``on_uplink(msg, swarm_time_s)`` gets
    every authenticated ``SWARM_NAV_ESTIMATE`` (the companions, :mod:`swarmapp.swarm.companion`),
    ``on_clock(msg, swarm_time_s, true_offsets_s)`` every ``SWARM_CLOCK_ESTIMATE`` (with the
    nodes' true clock offsets then; None with ideal clocks).

    The round's link packets go through the endpoint's pacer (``endpoint.pacer``, the
    scenario's ``[network].link_rate_bps``); a round that needs more airtime than its
    period is late (``[network].overflow = "late"``: the next round starts once the
    link is free) or cut (``"drop"``: what is not off the link one period after the
    round's first byte is never sent). Simulated time stays round × period either way.
    ``on_round(sent, link)`` gets each :class:`SentRound` and its :class:`RoundLink`.
    """
    node = node or SwarmNode(scenario, faults=faults)
    nodes_run.append(node)
    rotation = _KeyRotation(keys) if keys is not None else None
    heard_station = _wait_for_peer(endpoint, stop, connect_timeout_s)
    start = time.monotonic()
    last_heartbeat = -math.inf
    last_heard = time.monotonic()
    next_round = start_round
    due = start  # free-running: when the next round starts (slips when the link is late)
    drop = scenario.network.overflow == "drop"
    overflowed = 0
    round_wall = time.monotonic()  # wall time of the latest round made
    reason = f"{rounds - start_round} rounds sent"
    while not stop.is_set():
        now = time.monotonic()
        if now - last_heartbeat >= 1.0:
            endpoint.heartbeat(system_status=MAV_STATE_ACTIVE)
            last_heartbeat = now
        requested: list[int] = []
        for msg in endpoint.recv_many(0.0):
            last_heard = time.monotonic()
            heard_station = True
            if isinstance(msg, messages.Poll):
                requested.append(msg.round)
            elif isinstance(msg, messages.NavEstimate) and on_uplink is not None:
                # the swarm clock: the latest round's sim time, run on by the wall clock
                # up to the next round's (a swarm running late does not outrun its rounds)
                on_uplink(msg, node.motion.t_s + min(node.period_s, time.monotonic() - round_wall))
            elif isinstance(msg, messages.ClockEstimate):
                if node.clock_table is not None:  # the relay codes residuals with it
                    node.clock_table.take(msg)
                if on_clock is None:
                    continue
                now_s = node.motion.t_s + min(node.period_s, time.monotonic() - round_wall)
                clocks = node.clocks
                on_clock(msg, now_s, None if clocks is None else clocks.offsets_at(now_s - clocks.t_s))
        if heard_station and time.monotonic() - last_heard > peer_timeout_s:
            reason = f"the ground station went silent (nothing for {peer_timeout_s:g} s)"
            log.warning("swarm: %s; stopping", reason)
            break
        if poll:
            todo = [r for r in requested if r < rounds and r <= next_round]
            if not todo:
                if next_round >= rounds:
                    break
                stop.wait(0.01)
                continue
            round_idx = max(todo)
        else:
            if next_round >= rounds:
                break
            if now < due:
                stop.wait(min(0.05, due - now))
                continue
            round_idx = next_round
        if rotation is not None:
            rotation.at_round_boundary(endpoint, round_idx)
        late_s = max(0.0, time.monotonic() - (start + (round_idx - start_round) * node.period_s))
        sent = node.make_round(round_idx)
        round_wall = time.monotonic()
        if round_idx == node.faults.die_mid_round:
            _send_round(endpoint, sent.packets[: len(sent.packets) // 2], period_s=node.period_s, drop=drop)
            log.warning("swarm: fault injected: the relay dies in the middle of round %d", round_idx)
            os.kill(os.getpid(), signal.SIGKILL)
        link = RoundLink.of(round_idx, _send_round(endpoint, sent.packets, period_s=node.period_s, drop=drop),
                            node.period_s, late_s)
        if link.utilisation > 1.0:
            overflowed += 1
            if overflowed == 1:
                log.warning(
                    "swarm: round %d needs %.0f ms of link for %d bytes at %g Mbit/s, more than its period "
                    "%g s: %s", round_idx, 1e3 * link.airtime_s, link.bytes + link.cut_bytes,
                    scenario.network.link_rate_bps / 1e6, node.period_s,
                    "the rest of such rounds is cut (overflow = 'drop')" if drop else "rounds slip (overflow = 'late')",
                )
        elif link.cut_packets and overflowed == 0:
            overflowed += 1
            log.warning("swarm: round %d: %d packets did not fit the period and were cut", round_idx, link.cut_packets)
        next_round = max(next_round, round_idx + 1)
        # late: the next round once the link is free (rounds slip); drop: on schedule
        due = due + node.period_s if drop else max(due + node.period_s, _link_free(endpoint))
        if on_round is not None:
            on_round(sent, link)
        if not poll and time.monotonic() > due:
            log.info("swarm: round %d took longer than the round period", round_idx)
    if stop.is_set():
        reason = "stopped by signal"
    for _ in range(3):  # the end-of-run heartbeat, sent thrice against loss
        endpoint.heartbeat(system_status=MAV_STATE_POWEROFF)
        time.sleep(0.02)
    return reason


def _link_free(endpoint: Any) -> float:
    """When the endpoint's link has sent everything handed to it (-inf without a pacer)."""
    pacer = getattr(endpoint, "pacer", None)
    return pacer.free_at if pacer is not None else -math.inf


ROTATION_DELAY_S = 2.0
"""A rotated key store signs from the first round boundary this long after the swarm saw it:
time for the station (which looks every loop turn, but may be busy with a round) to load it
first, so that no round is sent under keys the station does not know yet."""


class _KeyRotation:
    """Switches the endpoint to a rotated key store at a round boundary (a bad one keeps the keys)."""

    def __init__(self, watcher: Any) -> None:
        self.watcher = watcher
        self.pending: Any = None
        self.seen_at = 0.0

    def at_round_boundary(self, endpoint: Any, round_idx: int) -> None:
        try:
            new = self.watcher.poll()
        except ConfigError as exc:
            log.warning("swarm: round %d: key rotation refused: %s", round_idx, exc)
            new = None
        if new is not None:
            self.pending, self.seen_at = new, time.monotonic()
        if self.pending is not None and time.monotonic() - self.seen_at >= ROTATION_DELAY_S:
            sign, verify = self.pending.swarm_rings()
            endpoint.encoder.set_keys(sign)
            endpoint.decoder.rotate(verify)
            log.warning("swarm: round %d on: keys of generation %d", round_idx, self.pending.generation)
            self.pending = None


@dataclass(frozen=True)
class SwarmOptions:
    """``swarmloc swarm``: the scenario, where the station is, and the faults on purpose."""

    scenario: str
    connect: str = "udpout:127.0.0.1:14550"
    key_file: str | None = None
    key_store: str | None = None
    rounds: int | None = None
    poll: bool = False
    peer_timeout_s: float = 5.0
    start_round: int = 0
    faults: SwarmFaults = field(default_factory=SwarmFaults)
    autopilots: tuple[str, ...] = ()
    autopilot_tlog: str | None = None
    autopilot_mode: str = "odometry"
    flight_summary: str | None = None


def run_node(opts: SwarmOptions) -> int:
    """``swarmloc swarm SCENARIO --connect ...``."""
    from mavlink_bridge.endpoint import MavlinkEndpoint
    from mavlink_bridge.pacing import LinkPacer
    from mavlink_bridge.signing import read_key_file
    from scenarios.model import load_scenario

    scenario = load_scenario(opts.scenario)
    net = scenario.network
    rounds = scenario.rounds.count if opts.rounds is None else opts.rounds
    check_int("--rounds", rounds, lo=1)
    start_round = check_int("--start-round", opts.start_round, lo=0, hi=rounds - 1)
    if opts.key_file and opts.key_store:
        raise ConfigError("swarm: give --key-file (one shared key) or --key-store (a key per UAV), not both")
    key = read_key_file(opts.key_file) if opts.key_file else None
    watcher = sign = verify = None
    if opts.key_store:
        from mavlink_bridge.keystore import KeyStore, StoreWatcher

        store = KeyStore.load(opts.key_store)
        missing = sorted(set(range(scenario.nodes)) - set(store.uavs))
        if missing:
            raise ConfigError(f"--key-store {opts.key_store} must hold a key for every node (UAVs, then beacons) 0..{scenario.nodes - 1}; "
                              f"got none for {len(missing)} (first: {missing[0]})")
        watcher = StoreWatcher(opts.key_store, store)
        sign, verify = store.swarm_rings()
    if scenario.network.signing and key is None and sign is None:
        log.warning("scenario %r asks for signing but no --key-file was given: sending unsigned", scenario.name)
    from swarmapp.swarm.companion import open_loop

    # checks --autopilot* first; the uplink is authenticated by the key file or the key store
    loop = open_loop(scenario, opts, authenticated=key is not None or verify is not None)
    stop = threading.Event()
    stop_on_signals(stop)
    links: list[RoundLink] = []

    def on_round(sent: SentRound, link: RoundLink) -> None:
        links.append(link)
        log.info(
            "round %d: %d packets sent (%d bytes, %.1f ms of link, %.0f %% of the period), %d cut at the period, "
            "%d dropped by the network model, %d links",
            sent.round, link.packets, link.bytes, 1e3 * link.airtime_s, 100 * link.utilisation, link.cut_packets,
            sent.dropped, sent.links,
        )

    with MavlinkEndpoint(
        opts.connect,
        key=key,
        sign_keys=sign,
        verify_keys=verify,
        system_id=SWARM_SYSID,
        component_id=RELAY_COMPID,
        mav_type=MAV_TYPE_ONBOARD_CONTROLLER,
        pacer=LinkPacer(net.link_rate_bps, overhead_bytes=net.datagram_overhead_bytes),
        mtu_bytes=net.mtu_bytes,
    ) as endpoint:
        reason = run_swarm(
            scenario,
            endpoint,
            rounds=rounds,
            poll=opts.poll,
            stop=stop,
            peer_timeout_s=opts.peer_timeout_s,
            start_round=start_round,
            faults=opts.faults,
            keys=watcher,
            node=SwarmNode(scenario, faults=opts.faults, flight=loop.flight),
            on_uplink=loop.on_uplink,
            on_clock=loop.on_clock,
            on_round=on_round,
        )
        stats = endpoint.stats
        print(
            f"swarm stopped: {reason}; sent {stats.sent_packets} packets "
            f"({stats.sent_bytes / 1e6:.2f} MB)\n"
            + link_summary(links, rate_bps=net.link_rate_bps, period_s=scenario.rounds.period_s),
            flush=True,
        )
        loop.finish(nodes_run[-1] if nodes_run else None, link=stats)
    return 0
