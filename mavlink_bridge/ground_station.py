"""The ground station: receive rounds, localize, track, score, record.

Data path (DESIGN.md §1)::

    MavlinkEndpoint (UDP, signed, .tlog) ─► RoundAssembler ─► localize ─► SwarmTracker
                                                                   └──► SwarmRecorder (.rrd)

:class:`RoundProcessor` is the part after the assembler and is shared by the live
loop (:func:`serve`) and the replay of a ``.tlog`` (:func:`replay`): both hand it
the same :class:`~mavlink_bridge.assembler.AssembledRound` objects, so a replay
reproduces the live estimates. Truth (``SWARM_TRUTH_SIM_ONLY``) is used for scoring
only — it never reaches ``localize`` or the tracker.

A round that cannot be localized (too few links, graph not rigid, ...) is logged,
recorded as an event and skipped; the tracker coasts through it (its tracks are
shown predicted, the tracker's clock is not moved by a round that brought no map).
Nothing a peer sends can stop the station: bad packets are counted by the link
layer, bad rounds by the assembler, failed rounds here. The tracker is kept
consistent with its clock: a round that arrives after a later one was tracked is
localized and reported but not tracked, and a round whose time goes backwards
restarts the tracks (a restarted swarm, a bad timestamp). A round whose
``SWARM_ROUND_END`` and truth were both lost gets its time from the last round
with a known time and the scenario's round period. A round may announce at most
``MAX_UAVS_FACTOR`` times the scenario's UAVs (its matrices are allocated from
that number, which any key holder can send).

Run control (live):

- the station stops on SIGINT/SIGTERM, after ``--rounds`` rounds, when the swarm
  announces the end of its run (a HEARTBEAT with ``MAV_STATE_POWEROFF``), or, with
  ``exit_on_silence_s``, when a swarm that was heard goes silent that long
  (it was killed, or the link died): it reports it and exits cleanly. A link busy
  with rejected traffic is not silent — a flood must not make the station give up
  its swarm, whose packets the flood crowds out of the socket — so silence counts
  from the last datagram of any kind;
- ``--poll`` makes it drive the swarm with ``SWARM_POLL`` (one round at a time,
  re-polled after the assembly timeout); otherwise the swarm free-runs.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mavlink_bridge import codec
from mavlink_bridge.assembler import AssembledRound, RoundAssembler
from mavlink_bridge.codec import MAV_STATE_ACTIVE, MAV_STATE_POWEROFF
from swarmloc.errors import ConfigError, GeometryError, SwarmlocError

__all__ = [
    "MAV_STATE_POWEROFF",
    "RoundOutcome",
    "RoundProcessor",
    "StationSummary",
    "check_writable",
    "main",
    "max_uavs",
    "replay",
    "replay_main",
    "serve",
]

log = logging.getLogger(__name__)


GROUND_STATION_SYSID = 255
ANCHOR_IDS = np.arange(4)
"""The paper's 4-anchor RMSE uses four UAVs with known positions; here UAVs 0–3."""

CRLB_MAX_UAVS = 600
"""Above this swarm size the per-round CRLB (a dense pseudo-inverse) is skipped."""

MAX_UAVS_FACTOR = 2
"""A round may hold up to this many times the scenario's swarm size (a swarm that grew)."""


def max_uavs(scenario: Any) -> int:
    """The assembler's ``max_uavs`` for a scenario: ``MAX_UAVS_FACTOR`` × L, at least 16."""
    return max(16, MAX_UAVS_FACTOR * int(scenario.size))


@dataclass
class RoundOutcome:
    """What the station made of one round (one row of the summary).

    RMSEs are NaN without truth; ``status`` is ``"ok"`` or ``"failed"``.
    """

    round: int
    sim_time_s: float
    num_uavs: int
    status: str
    links_received: int
    links_expected: int | None
    reports_received: int
    reports_expected: int | None
    complete: bool
    timed_out: bool
    packet_loss: float
    superseded: bool = False
    placed: int = 0
    components: int = 0
    error: str = ""
    rmse_raw_m: float = math.nan
    rmse_track_m: float = math.nan
    rmse_raw_anchor4_m: float = math.nan
    rmse_track_anchor4_m: float = math.nan
    crlb_m: float = math.nan
    latency_s: dict[str, float] = field(default_factory=dict)
    positions: np.ndarray | None = None
    tracks: np.ndarray | None = None

    def progress_line(self) -> str:
        """The one line per round the station prints."""
        links = f"{self.links_received}/{self.links_expected if self.links_expected is not None else '?'}"
        head = f"round {self.round:4d}  links {links:>11}"
        if self.status != "ok":
            return f"{head}  FAILED: {self.error}"
        rmse = ""
        if math.isfinite(self.rmse_raw_m):
            rmse = f"  rmse {self.rmse_raw_m:7.3f} m"
            if math.isfinite(self.rmse_track_m):
                rmse += f"  tracked {self.rmse_track_m:7.3f} m"
        late = "" if self.complete else ("  (timed out)" if self.timed_out else "  (incomplete)")
        return f"{head}{rmse}  latency {1e3 * self.latency_s.get('total', math.nan):7.1f} ms{late}"

    def to_json(self, *, with_positions: bool) -> dict[str, Any]:
        out = asdict(self)
        for key in ("positions", "tracks"):
            value = out.pop(key)
            if with_positions and value is not None:
                out[key] = np.asarray(value).tolist()
        return out


@dataclass
class StationSummary:
    """Everything a run produced, written as JSON by ``--summary``."""

    rounds: list[RoundOutcome] = field(default_factory=list)
    link: dict[str, Any] = field(default_factory=dict)
    assembler: dict[str, Any] = field(default_factory=dict)
    events: list[str] = field(default_factory=list)
    rrd_path: str | None = None
    tlog_path: str | None = None
    stop_reason: str = ""

    def write(self, path: str | Path, *, with_positions: bool = True) -> None:
        data = {
            "rounds": [r.to_json(with_positions=with_positions) for r in self.rounds],
            "link": self.link,
            "assembler": self.assembler,
            "events": self.events,
            "rrd_path": self.rrd_path,
            "tlog_path": self.tlog_path,
            "stop_reason": self.stop_reason,
        }
        tmp = Path(f"{path}.tmp")
        tmp.write_text(json.dumps(data, indent=1, default=_json_default))
        tmp.replace(path)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")


class RoundProcessor:
    """Localize, track, score and record assembled rounds, one at a time.

    Parameters
    ----------
    scenario : scenarios.model.Scenario
        Localization options (``[localization]``), tracker settings (``[tracking]``)
        and the round period (for a round that arrives without its time). Nothing
        else of it is used: the swarm's truth arrives in messages.
    recorder : viz.recording.SwarmRecorder, optional
        Where each round is logged.
    on_outcome : callable, optional
        Called with every :class:`RoundOutcome` (the CLI prints its progress line).
    """

    def __init__(
        self,
        scenario: Any,
        *,
        recorder: Any | None = None,
        on_outcome: Callable[[RoundOutcome], None] | None = None,
    ) -> None:
        from localization.tracking import SwarmTracker

        self.options = scenario.localization.options()
        self.range_sigma = scenario.localization.range_sigma_m
        self.range_sigma = float(scenario.localization.range_sigma_m)
        self.period_s = float(scenario.rounds.period_s)
        self._time_ref: tuple[int, float] | None = None  # (round, sim time) last known
        self._tracked_round: int | None = None
        self.tracker = (
            SwarmTracker(**scenario.tracking.tracker_options()) if scenario.tracking.enabled else None
        )
        self.recorder = recorder
        self.on_outcome = on_outcome
        self.summary = StationSummary()
        self._last_round: int | None = None
        self._silent: set[int] = set()

    # ------------------------------------------------------------------ events

    def event(self, round_idx: int, text: str, *, level: str = "warning") -> None:
        """Log one event (once), to the log, the summary and the recording."""
        getattr(log, "info" if level == "info" else "warning")("round %d: %s", round_idx, text)
        self.summary.events.append(f"round {round_idx}: {text}")
        if self.recorder is not None:
            self.recorder.log_event(round_idx, text, level=level)

    # ------------------------------------------------------------------ one round

    def process(
        self, rnd: AssembledRound, *, link_stats: dict[str, Any] | None = None, now_s: float | None = None
    ) -> RoundOutcome:
        """Turn one assembled round into an outcome (never raises on bad data).

        ``now_s`` (the assembler's clock when the round was handed out) gives
        ``latency_s["assembly_wait"]``: how long after its last packet the round closed.
        """
        from localization import localize

        t0 = time.perf_counter()
        sim_time = self._sim_time(rnd)
        expected = rnd.reports_expected
        loss = (
            (rnd.reports_lost or 0) / expected if expected else (math.nan if expected is None else 0.0)
        )
        out = RoundOutcome(
            round=rnd.round,
            sim_time_s=sim_time,
            num_uavs=rnd.num_uavs,
            status="ok",
            links_received=rnd.links_received,
            links_expected=rnd.links_expected,
            reports_received=rnd.reports_received,
            reports_expected=expected,
            complete=rnd.complete,
            timed_out=rnd.timed_out,
            packet_loss=float(loss),
            superseded=rnd.superseded,
        )
        if self._last_round is not None and rnd.round > self._last_round + 1:
            self.event(rnd.round, f"{rnd.round - self._last_round - 1} round(s) never arrived before this one")
        self._last_round = rnd.round if self._last_round is None else max(self._last_round, rnd.round)
        if rnd.timed_out or rnd.superseded:
            self.event(
                rnd.round,
                f"round {'timed out' if rnd.timed_out else 'closed incomplete: a later round completed'}: "
                f"{rnd.reports_received} of {expected if expected is not None else '?'} reports, "
                f"SWARM_ROUND_END {'received' if expected is not None else 'missing'}",
            )
        if now_s is not None:
            out.latency_s["assembly_wait"] = max(0.0, now_s - rnd.last_seen_s)
        silent = set(self._silent_nodes(rnd).tolist())
        # Said when it changes, not every round: a UAV off for 1000 rounds is two events.
        went, back = sorted(silent - self._silent), sorted(self._silent - silent)
        if went:
            self.event(rnd.round, f"UAV(s) went silent (heard nobody, heard by nobody): {_ids(np.array(went))}")
        if back:
            self.event(rnd.round, f"UAV(s) heard again: {_ids(np.array(back))}", level="info")
        self._silent = silent

        res = None
        try:
            if rnd.num_uavs < 4:
                raise ConfigError(f"round {rnd.round}: num_uavs must be >= 4 to localize; got {rnd.num_uavs}")
            res = localize(
                rnd.ranges, self.options, range_sigma=self.range_sigma, random_state=rnd.round
            )
            if not len(res.components):
                raise GeometryError(
                    f"round {rnd.round}: no rigid group of >= 4 UAVs in {rnd.links_received} links"
                )
        except SwarmlocError as exc:
            res = None
            out.status, out.error = "failed", str(exc)
            self.event(rnd.round, f"not localized: {exc}")
        t_loc = time.perf_counter()
        if res is not None and rnd.sim_time_s is not None and (
            self._time_ref is None or rnd.round > self._time_ref[0]
        ):
            # Only a round that localized anchors the time of rounds without one:
            # a lone (possibly hostile) message never does.
            self._time_ref = (rnd.round, sim_time)
        if res is not None:
            out.latency_s.update({f"localize.{k}": v for k, v in res.timings.items() if k != "total"})
            out.latency_s["localize"] = t_loc - t0
            out.placed = rnd.num_uavs - len(res.unplaced)
            out.components = len(res.components)
            out.positions = res.positions
            if len(res.components) > 1 or len(res.unplaced):
                self.event(
                    rnd.round,
                    f"graph not rigid: {len(res.components)} component(s), "
                    f"{len(res.unplaced)} UAV(s) unplaced {_ids(res.unplaced)}",
                )
        update = self._track(out, rnd, res) if self.tracker is not None else None
        out.latency_s["track"] = time.perf_counter() - t_loc
        # Scoring and recording use the truth, which a peer sends too: never fatal.
        try:
            self._score(out, rnd, res)
        except SwarmlocError as exc:
            self.event(rnd.round, f"not scored: {exc}")
        t_rec = time.perf_counter()
        try:
            self._record(out, rnd, res, update, link_stats or {})
        except SwarmlocError as exc:
            self.event(rnd.round, f"not recorded: {exc}")
        out.latency_s["record"] = time.perf_counter() - t_rec
        out.latency_s["total"] = time.perf_counter() - t0
        self.summary.rounds.append(out)
        if self.on_outcome is not None:
            self.on_outcome(out)
        return out

    def _sim_time(self, rnd: AssembledRound) -> float:
        """The round's simulation time; without one, extrapolated at the scenario's period."""
        if rnd.sim_time_s is not None:
            return float(rnd.sim_time_s)
        ref_round, ref_t = self._time_ref if self._time_ref is not None else (0, 0.0)
        return max(0.0, ref_t + (rnd.round - ref_round) * self.period_s)

    def _track(self, out: RoundOutcome, rnd: AssembledRound, res: Any) -> Any:
        """Feed the tracker (see the module docstring); set ``out.tracks``; return the update."""
        tracker, t = self.tracker, out.sim_time_s
        if self._tracked_round is not None and rnd.round <= self._tracked_round:
            self.event(rnd.round, f"arrived after round {self._tracked_round}: localized, not tracked")
            return None
        if tracker.t_s is not None and t < tracker.t_s:
            self.event(rnd.round, f"sim time {t:g} s is before the tracks' {tracker.t_s:g} s: tracks restarted")
            tracker.restart()
        try:
            if res is None:
                out.tracks = tracker.predicted(t)
                return None
            update = tracker.update(t, res.positions, components=res.components)
        except SwarmlocError as exc:
            self.event(rnd.round, f"tracker: {exc}")
            return None
        self._tracked_round = rnd.round
        out.tracks = update.positions
        return update

    @staticmethod
    def _silent_nodes(rnd: AssembledRound) -> np.ndarray:
        heard = np.isfinite(rnd.ranges)
        np.fill_diagonal(heard, False)
        return np.flatnonzero(~heard.any(axis=0) & ~heard.any(axis=1))

    def _score(self, out: RoundOutcome, rnd: AssembledRound, res: Any) -> None:
        """Scores against the simulation-only truth, if it arrived."""
        from localization.crlb import relative_rmse_bound
        from localization.metrics import anchor_rmse, gauge_free_rmse
        from localization.ranges import symmetrized_sigma

        truth = rnd.truth_positions
        if truth is None or res is None:
            return
        t0 = time.perf_counter()
        known = ~np.isnan(truth).any(axis=1)
        single = len(res.components) == 1
        out.rmse_raw_m = gauge_free_rmse(res.positions, truth, components=res.components)
        if out.tracks is not None:
            out.rmse_track_m = gauge_free_rmse(out.tracks, truth)
        if single and known[ANCHOR_IDS].all():
            try:
                out.rmse_raw_anchor4_m = anchor_rmse(res.positions, truth, ANCHOR_IDS)
                if out.tracks is not None:
                    out.rmse_track_anchor4_m = anchor_rmse(out.tracks, truth, ANCHOR_IDS)
            except SwarmlocError:  # anchors unplaced or coplanar this round
                pass
        if rnd.num_uavs <= CRLB_MAX_UAVS and known.all():
            sigma = symmetrized_sigma(rnd.ranges, self.range_sigma)  # two-way pairs: σ/√2
            try:  # the bound takes the range matrix itself: a link is measured either way
                out.crlb_m = float(relative_rmse_bound(truth, rnd.ranges, sigma))
            except SwarmlocError:
                out.crlb_m = math.inf
        out.latency_s["score"] = time.perf_counter() - t0

    def _record(
        self, out: RoundOutcome, rnd: AssembledRound, res: Any, update: Any, link_stats: dict[str, Any]
    ) -> None:
        if self.recorder is None:
            return
        from localization.metrics import align

        truth = rnd.truth_positions
        estimate = tracks = None
        if res is not None:
            estimate = res.positions
            if truth is not None and len(res.components) == 1 and out.placed >= 4:
                estimate = align(res.positions, truth)
        if out.tracks is not None:
            tracks = out.tracks
            if truth is not None and np.isfinite(tracks).all(axis=1).sum() >= 4:
                tracks = align(tracks, truth)
        metrics = {
            "rmse_raw_m": out.rmse_raw_m,
            "rmse_tracked_m": out.rmse_track_m,
            "rmse_raw_anchor4_m": out.rmse_raw_anchor4_m,
            "crlb_m": out.crlb_m,
            "links_received": float(out.links_received),
            "packet_loss": out.packet_loss,
            "rejected_packets": float(link_stats.get("rejected", math.nan)),
        }
        metrics |= {f"latency/{k}_s": v for k, v in out.latency_s.items()}
        nan_map = np.full((rnd.num_uavs, 3), np.nan)
        self.recorder.log_round(
            rnd.round,
            out.sim_time_s,
            estimate=estimate if estimate is not None else nan_map,
            clusters=res.clusters if res is not None else None,
            public_nodes=res.public_nodes if res is not None else None,
            truth=truth,
            tracks=tracks,
            ranges=rnd.ranges,
            metrics=metrics,
        )


def _ids(idx: np.ndarray, limit: int = 12) -> str:
    ids = [int(i) for i in np.asarray(idx).ravel()]
    text = ", ".join(map(str, ids[:limit]))
    return f"[{text}{', ...' if len(ids) > limit else ''}]"


# ---------------------------------------------------------------------- live loop


_RECV_WAIT_S = 0.05
"""The live loop's longest wait for packets (heartbeats, polls and timeouts in between)."""


@dataclass
class ServeOptions:
    """Run control of :func:`serve` (see the module docstring)."""

    max_rounds: int | None = None
    exit_on_silence_s: float | None = None
    heartbeat_period_s: float = 1.0
    poll_first_round: int = 0
    poll_message: Callable[[int], codec.Poll] | None = None
    ready: Callable[[tuple[str, int]], None] | None = None


def serve(
    endpoint: Any,
    assembler: RoundAssembler,
    processor: RoundProcessor,
    *,
    options: ServeOptions,
    stop: threading.Event,
) -> str:
    """Receive and process rounds until told to stop; return why it stopped."""
    if options.ready is not None:
        options.ready(endpoint.local_address)
    last_heartbeat = -math.inf
    last_heard: float | None = None
    next_poll_round = options.poll_first_round
    poll_sent_at = -math.inf
    done = 0
    reason = "stopped"
    now = time.monotonic()

    def handle(rounds: list[AssembledRound]) -> None:
        nonlocal done, next_poll_round, poll_sent_at
        for rnd in rounds:
            processor.process(rnd, link_stats=endpoint.stats.as_dict(), now_s=now)
            done += 1
            if rnd.round >= next_poll_round:
                next_poll_round = rnd.round + 1
                poll_sent_at = -math.inf

    while not stop.is_set():
        now = time.monotonic()
        if now - last_heartbeat >= options.heartbeat_period_s:
            endpoint.heartbeat(system_status=MAV_STATE_ACTIVE)
            last_heartbeat = now
        if (
            options.poll_message is not None
            and endpoint.peer is not None
            and now - poll_sent_at >= assembler.timeout_s
        ):
            endpoint.send(options.poll_message(next_poll_round))
            poll_sent_at = now
        datagrams = endpoint.stats.datagrams
        msgs = endpoint.recv_many(_RECV_WAIT_S)
        now = time.monotonic()
        if last_heard is not None and endpoint.stats.datagrams > datagrams:
            last_heard = now
        finished = False
        for msg in msgs:
            last_heard = now
            if isinstance(msg, codec.Heartbeat):
                if msg.system_status == MAV_STATE_POWEROFF:
                    finished = True
                continue
            if isinstance(msg, codec.Poll):
                continue
            handle(assembler.add(msg, now))
        # After the batch: what waited in the socket while we were busy is not silence.
        handle(assembler.poll(now))
        if finished:
            reason = "the swarm ended its run"
            break
        if options.max_rounds is not None and done >= options.max_rounds:
            reason = f"{done} rounds done"
            break
        if (
            options.exit_on_silence_s is not None
            and last_heard is not None
            and now - last_heard > options.exit_on_silence_s
        ):
            reason = f"the swarm went silent (nothing for {options.exit_on_silence_s:g} s)"
            processor.event(processor._last_round or 0, reason)
            break
    handle(assembler.flush())
    return reason


def _open_recorder(args: argparse.Namespace, num_uavs: int | None) -> Any:
    if not (args.rrd or getattr(args, "spawn", False) or getattr(args, "serve", False)):
        return None
    from viz.recording import SwarmRecorder

    rec = SwarmRecorder(
        rrd_path=args.rrd,
        spawn=getattr(args, "spawn", False),
        serve=getattr(args, "serve", False),
        num_uavs=num_uavs,
    )
    live = rec.live
    if live.web_url:
        print(f"web viewer: {live.web_url}", flush=True)
    for problem in live.problems:
        print(f"viewer: {problem}", file=sys.stderr, flush=True)
    return rec


def check_writable(path: str | Path, *, what: str) -> Path:
    """Fail early, with one clear line, if an output file cannot be written.

    Creates the parent directories (as the writers would) and opens the file for
    appending; a file that did not exist is removed again. Called before anything
    is received, so a bad path loses nothing.

    Raises
    ------
    ConfigError
        Naming the option ``what`` (e.g. ``"--rrd"``), the path and the reason.
    """
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{what} must name a file, not a directory; got {str(p)!r}")
    existed = p.exists()
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with open(p, "ab"):
            pass
    except (FileExistsError, NotADirectoryError):
        raise ConfigError(f"{what} {str(p)!r} cannot be written: a parent is not a directory") from None
    except OSError as exc:
        raise ConfigError(f"{what} {str(p)!r} cannot be written: {exc.strerror or exc}") from None
    if not existed:
        p.unlink()
    return p


def _warm_up() -> None:
    """Import and run the localizer once, so the first real round is not charged for it."""
    from localization import localize
    from localization.synthetic import noisy_ranges, random_swarm

    rng = np.random.default_rng(0)
    localize(noisy_ranges(random_swarm(12, rng=rng), sigma_m=1.0, retention=1.0, rng=rng))


def _poll_factory(scenario: Any) -> Callable[[int], codec.Poll]:
    """``SWARM_POLL`` for a round, carrying the OTFS parameters the scenario puts in force."""
    o = scenario.otfs

    def make(round_idx: int) -> codec.Poll:
        return codec.Poll(
            round=round_idx, num_uavs=scenario.size, schedule_seed=round_idx, M=o.M, N=o.N,
            delta_f_hz=o.delta_f_hz, carrier_hz=o.carrier_hz, pilot_snr_db=o.pilot_snr_db,
            data_to_pilot_db=o.data_to_pilot_db,
        )

    return make


def _load_key(path: str | None) -> bytes | None:
    if not path:
        return None
    from mavlink_bridge.signing import read_key_file

    return read_key_file(path)


def _install_stop_handlers(stop: threading.Event) -> None:
    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)


def main(args: argparse.Namespace) -> int:
    """``swarmloc ground-station``: run until stopped; exit 0 on a clean stop."""
    from mavlink_bridge.endpoint import MavlinkEndpoint
    from scenarios.model import load_scenario

    scenario = load_scenario(args.scenario)
    key = _load_key(args.key_file)
    for option in ("rrd", "tlog", "summary"):
        if getattr(args, option, None):
            check_writable(getattr(args, option), what=f"--{option}")
    _warm_up()
    if args.rounds is not None and args.rounds < 1:
        raise ConfigError(f"--rounds must be an int >= 1; got {args.rounds}")
    stop = threading.Event()
    _install_stop_handlers(stop)
    endpoint = MavlinkEndpoint(
        args.listen,
        key=key,
        require_signing=key is not None,
        system_id=GROUND_STATION_SYSID,
        component_id=190,  # MAV_COMP_ID_MISSIONPLANNER: a GCS
        tlog_path=args.tlog,
    )
    recorder = None
    processor: RoundProcessor | None = None
    reason = "error"

    def write_summary() -> None:
        processor.summary.link = endpoint.stats.as_dict()
        processor.summary.stop_reason = reason
        if getattr(args, "summary", None):
            processor.summary.write(args.summary)

    try:
        recorder = _open_recorder(args, scenario.size)
        processor = RoundProcessor(
            scenario,
            recorder=recorder,
            on_outcome=lambda o: print(o.progress_line(), flush=True),
        )
        processor.summary.rrd_path = args.rrd
        processor.summary.tlog_path = args.tlog
        assembler = RoundAssembler(timeout_s=scenario.network.assembly_timeout_s, max_uavs=max_uavs(scenario))
        options = ServeOptions(
            max_rounds=args.rounds,
            exit_on_silence_s=getattr(args, "exit_on_silence", None),
            poll_message=_poll_factory(scenario) if getattr(args, "poll", False) else None,
            ready=lambda addr: print(f"listening udp {addr[0]}:{addr[1]}", flush=True),
        )
        reason = serve(endpoint, assembler, processor, options=options, stop=stop)
        processor.summary.assembler = {
            "rejected": dict(assembler.rejected),
            "duplicates": assembler.duplicates,
            "rounds_completed": assembler.rounds_completed,
            "rounds_superseded": assembler.rounds_superseded,
            "rounds_timed_out": assembler.rounds_timed_out,
        }
        if getattr(args, "serve", False) and not stop.is_set():
            # The web viewer lives in this process: keep it up for whoever is watching.
            write_summary()
            print(f"{reason}; the web viewer keeps serving the recording (Ctrl-C to stop)", flush=True)
            stop.wait()
    finally:
        endpoint.close()
        if recorder is not None:
            recorder.close()
        if processor is not None:
            write_summary()
    stats = endpoint.stats
    print(
        f"stopped: {reason}; {len(processor.summary.rounds)} rounds; packets accepted "
        f"{stats.accepted}, rejected {stats.rejected} (unsigned {stats.unsigned}, "
        f"bad signature {stats.bad_signature}, replayed {stats.replayed}, invalid {stats.invalid})",
        flush=True,
    )
    return 0


# ---------------------------------------------------------------------- replay


def replay(
    tlog_path: str | Path,
    scenario: Any,
    *,
    key: bytes | None = None,
    recorder: Any | None = None,
    on_outcome: Callable[[RoundOutcome], None] | None = None,
) -> StationSummary:
    """Re-run the station on a recorded ``.tlog``: same decoder, assembler and processor.

    The assembler's clock is the record timestamps (one per received batch), and
    the live loop is followed: a batch is added, then the assembler polled; before
    each batch it is polled as the live loop did while waiting (up to
    ``_RECV_WAIT_S`` earlier). Timeouts so replay as they happened live, to within
    that wait.
    """
    from mavlink_bridge.tlog import TlogReplay

    source = TlogReplay(tlog_path, key=key)
    assembler = RoundAssembler(timeout_s=scenario.network.assembly_timeout_s, max_uavs=max_uavs(scenario))
    processor = RoundProcessor(scenario, recorder=recorder, on_outcome=on_outcome)
    processor.summary.tlog_path = str(tlog_path)

    def handle(rounds: list[AssembledRound], now_s: float | None) -> None:
        for rnd in rounds:
            processor.process(rnd, link_stats=source.stats.as_dict(), now_s=now_s)

    batch_ts = None
    for ts_us, msg in source:
        if ts_us != batch_ts:
            if batch_ts is not None:
                handle(assembler.poll(batch_ts / 1e6), batch_ts / 1e6)
            handle(assembler.poll(ts_us / 1e6 - _RECV_WAIT_S), ts_us / 1e6 - _RECV_WAIT_S)
            batch_ts = ts_us
        if not isinstance(msg, codec.Heartbeat | codec.Poll):
            handle(assembler.add(msg, ts_us / 1e6), ts_us / 1e6)
    if batch_ts is not None:
        handle(assembler.poll(batch_ts / 1e6), batch_ts / 1e6)
    handle(assembler.flush(), None)
    processor.summary.link = source.stats.as_dict()
    processor.summary.stop_reason = "end of log"
    ts = source.tlog_stats
    if ts.truncated_tail_bytes or ts.corrupt_bytes:
        processor.event(
            processor._last_round or 0,
            f"damaged .tlog: last record truncated ({ts.truncated_tail_bytes} bytes), "
            f"{ts.corrupt_bytes} corrupt bytes skipped in {ts.resyncs} resync(s); "
            f"{ts.records} records replayed",
        )
    return processor.summary


def replay_main(args: argparse.Namespace) -> int:
    """``swarmloc replay FILE.tlog``."""
    from scenarios.model import load_scenario

    path = Path(args.tlog)
    if not path.is_file():
        raise ConfigError(f"replay: FILE.tlog must be an existing file; got {str(path)!r}")
    for option in ("rrd", "summary"):
        if getattr(args, option, None):
            check_writable(getattr(args, option), what=f"--{option}")
    key_file = args.key_file
    if key_file is None and path.with_suffix(".key").is_file():
        key_file = str(path.with_suffix(".key"))
        log.info("replay: using the run's signing key %s", key_file)
    scenario_file = args.scenario
    if scenario_file is None and path.with_suffix(".toml").is_file():
        scenario_file = str(path.with_suffix(".toml"))
        log.info("replay: using the run's scenario %s", scenario_file)
    scenario = load_scenario(scenario_file)
    recorder = _open_recorder(args, scenario.size)
    try:
        summary = replay(
            path,
            scenario,
            key=_load_key(key_file),
            recorder=recorder,
            on_outcome=lambda o: print(o.progress_line(), flush=True),
        )
    finally:
        if recorder is not None:
            recorder.close()
    summary.rrd_path = args.rrd
    if getattr(args, "summary", None):
        summary.write(args.summary)
    print(f"replayed {len(summary.rounds)} rounds from {path}", flush=True)
    return 0
