"""The station's round processor: localize, track, score and record one assembled round.

Shared by the live loop (:mod:`swarmapp.station.live`) and the replay of a ``.tlog``
(:mod:`swarmapp.station.replay`): both hand it the same
:class:`~mavlink_bridge.assembler.AssembledRound` objects, so a replay reproduces the live
estimates. Truth (``SWARM_TRUTH_SIM_ONLY``) is used for scoring only — it never reaches
``localize`` or the tracker.

Each round with live, moving tracks is localized *warm* (issue 18): from the tracks'
prediction, a few sparse Gauss–Newton steps on this round's links and the cold path's
residual tests (:func:`localization.warm.warm_localize`); when the warm fit does not
explain the ranges the round falls back to the cold ``localize``, and says why
(``RoundOutcome.path``, an event, ``StationSummary.paths``). The first rounds (no
velocities yet), ``[localization] warm = false`` and anchored (NED) scenarios are cold.

Nothing a peer sends can stop it: a round that cannot be localized is logged, recorded
as an event and skipped, and the tracker coasts through it. The tracker is kept
consistent with its clock: a round arriving after a later one was tracked is localized
but not tracked, and a round whose time goes backwards restarts the tracks. A round
without its time (``SWARM_ROUND_END`` and truth lost) gets it from the last known round
and the scenario's period. A round may announce at most ``MAX_UAVS_FACTOR`` times the
scenario's UAVs (its matrices are allocated from that number).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mavlink_bridge.assembler import AssembledRound
from swarmloc.errors import ConfigError, GeometryError, SwarmlocError

__all__ = ["RoundOutcome", "RoundProcessor", "StationSummary", "max_uavs"]

log = logging.getLogger(__name__)


ANCHOR_IDS = np.arange(4)
"""The paper's 4-anchor RMSE uses four UAVs with known positions; here UAVs 0–3."""

CRLB_MAX_UAVS = 1500
"""Above this swarm size the per-round CRLB (per-UAV Fisher blocks) is skipped."""

CRLB_REUSE_ABOVE = 250
CRLB_MAX_AGE = 5
"""Above ``CRLB_REUSE_ABOVE`` UAVs (the banded Fisher route: 0.2–0.3 s a round at L = 1000)
the score's CRLB is computed in a worker process beside the station
(:mod:`swarmapp.station.bound`), anew every ``CRLB_MAX_AGE`` rounds or sooner when the
localized count changes by more than 1 %; in between, and while one is computed, the
last value is used (the swarm's geometry changes by a few % of its links a round)."""

WARM_REACH_M = 15.0
"""A warm start from the tracks' last positions alone (no velocity yet) when no UAV can be
farther than this from them: the sparse refinement converges from ~30 m of error, not
from ~100 m (issue 11's measurement), so half of that, with margin."""

CLOCK_BACKGROUND_ABOVE = 300
"""``[clocks] background = "auto"``: the clock filter is updated in a worker process
(:mod:`swarmapp.station.clockworker`) from this many nodes on. Below, one update costs
< 50 ms (18 ms at L = 200 under load, ``swarmloc bench clocks``; it grows as N³) and a
propagated estimate would only add error (docs/clocks.md)."""

MAX_UAVS_FACTOR = 2
"""A round may hold up to this many times the scenario's swarm size (a swarm that grew)."""


def max_uavs(scenario: Any) -> int:
    """The assembler's ``max_uavs`` for a scenario: ``MAX_UAVS_FACTOR`` × L, at least 16."""
    return max(16, MAX_UAVS_FACTOR * int(scenario.size))


@dataclass
class RoundOutcome:
    """What the station made of one round (one row of the summary).

    RMSEs are NaN without truth; ``status`` is ``"ok"`` or ``"failed"``. The raw
    RMSE and the CRLB are over the *localized* UAVs (placed and uniquely determined);
    ``localized``/``ambiguous``/``flexible``/``unplaced`` count the UAVs by their status,
    ``resolved_by_track`` the ambiguous ones the tracks' prediction settled.

    ``frame`` is the map's: "ned" (anchored) or "relative". ``num_uavs`` counts every node
    of the round, ``beacons`` of them the scenario's beacons (not counted or scored).
    ``rmse_ned_m`` / ``rmse_track_ned_m`` are the errors in NED directly (no fit) beside
    ``crlb_ned_m``, the anchored CRLB of the same UAVs (Fisher information at the truth,
    anchors fixed, baro included);
    ``nees_map`` / ``nees_track`` are the mean eᵀP⁻¹e of the maps and the tracks (3 if
    their covariances are honest).
    ``clock_*`` (``[clocks]`` not ideal, issue 15): the round's clock estimate
    (:class:`localization.clocks.ClockEstimate`: every node's offset and skew at the
    round's start, mean-zero gauge, and their σ), the RMS of its offset σ (ns) and skew σ
    (ppm), and the two-way pairs it used; NaN / None / 0 with ideal clocks.
    ``clocks.kind`` is ``"sync"`` (solved with this round's pairs) or ``"propagated"`` (the
    clock worker's last finished estimate carried to this round, :mod:`swarmapp.station.clockworker`);
    ``clock_reason`` says why a background station solved the round synchronously.
    ``clock_offset_error_ns`` / ``clock_skew_error_ppm``: its gauge-free RMS error against the
    simulation's clocks — those the swarm sends beside the ranges
    (``SWARM_CLOCK_TRUTH_SIM_ONLY``), or ``RoundProcessor.clock_truth`` in a process that
    runs the station beside the simulation (:func:`clock_scores` sums them up over a run).
    ``range_rate_mps`` (``[clocks]`` not ideal, links that carried a Doppler): each link's
    Doppler ``[rx, tx]`` as range-rate (m/s, positive = receding) with the carrier offset
    of the estimated skews, f_c·(ŝ_tx − ŝ_rx), removed (at 5.1 GHz 1 ppm is 5.1 kHz, i.e.
    294 m/s); ``range_rate_rmse_mps`` / ``range_rate_rmse_raw_mps`` its RMS error against
    the truth's radial speeds, corrected and as reported, over ``range_rate_links`` links.
    ``path`` is how the round was localized (issue 18): ``"warm"`` (from the tracks'
    prediction, :func:`localization.warm.warm_localize`), ``"cold"`` (``localize``: no
    live tracks, ``[localization] warm = false``, anchors) or ``"fallback: <reason>"``
    (the warm fit did not explain the ranges; the cold map was used).
    ``bytes_received`` / ``datagrams_received`` are the datagrams that carried the round's
    link messages (the live endpoint counts them; 0 in a replay), ``airtime_s`` and
    ``link_utilisation`` those at the scenario's link rate (:meth:`account_link`).
    ``lag_s`` is how far behind the swarm's schedule the station finished the round
    (wall time since the first round minus sim time since it), ``rss_mb`` the station's
    resident memory then (the soak, issue 18).
    ``latency_s``: seconds per stage, wall clock (``total`` = the whole :meth:`RoundProcessor.process`),
    and ``cpu``, the station process's CPU time in it (all its threads; its worker processes
    not counted), ``cpu_localize`` / ``cpu_track`` / ``cpu_record`` that of the stages (the
    first from the round's start, as ``localize``; ``cpu_record`` to its end): on a shared
    machine the wall-clock times include waiting for a core.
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
    localized: int = 0
    ambiguous: int = 0
    flexible: int = 0
    unplaced: int = 0
    resolved_by_track: int = 0
    error: str = ""
    rmse_raw_m: float = math.nan
    rmse_track_m: float = math.nan
    rmse_raw_anchor4_m: float = math.nan
    rmse_track_anchor4_m: float = math.nan
    crlb_m: float = math.nan
    frame: str = "relative"
    beacons: int = 0
    rmse_ned_m: float = math.nan
    rmse_track_ned_m: float = math.nan
    crlb_ned_m: float = math.nan
    nees_map: float = math.nan
    nees_track: float = math.nan
    clock_offset_std_ns: float = math.nan
    clock_skew_std_ppm: float = math.nan
    clock_pairs: int = 0
    clocks: Any = None
    clock_offset_error_ns: float = math.nan
    clock_skew_error_ppm: float = math.nan
    clock_reason: str = ""
    range_rate_mps: np.ndarray | None = None
    range_rate_rmse_mps: float = math.nan
    range_rate_rmse_raw_mps: float = math.nan
    range_rate_links: int = 0
    uplink_uavs: int = 0
    path: str = ""
    bytes_received: int = 0
    datagrams_received: int = 0
    airtime_s: float = math.nan
    link_utilisation: float = math.nan
    lag_s: float = math.nan
    rss_mb: float = math.nan
    latency_s: dict[str, float] = field(default_factory=dict)
    positions: np.ndarray | None = None
    tracks: np.ndarray | None = None

    def account_link(self, nbytes: int, datagrams: int, *, rate_bps: float, overhead_bytes: int, period_s: float) -> None:
        """The round's received link bytes (``[network]``): airtime = (bytes + overhead · datagrams) · 8 / rate,
        utilisation = airtime / period."""
        self.bytes_received, self.datagrams_received = int(nbytes), int(datagrams)
        self.airtime_s = (nbytes + overhead_bytes * datagrams) * 8.0 / rate_bps
        self.link_utilisation = self.airtime_s / period_s

    def progress_line(self) -> str:
        """The one line per round the station prints."""
        links = f"{self.links_received}/{self.links_expected if self.links_expected is not None else '?'}"
        head = f"round {self.round:4d}  links {links:>11}"
        if self.status != "ok":
            return f"{head}  FAILED: {self.error}"
        counts = f"  loc {self.localized:4d} amb {self.ambiguous:3d} unpl {self.unplaced + self.flexible:3d}"
        rmse = ""
        if math.isfinite(self.rmse_raw_m):
            rmse = f"  rmse {self.rmse_raw_m:7.3f} m"
            if math.isfinite(self.rmse_track_m):
                rmse += f"  tracked {self.rmse_track_m:7.3f} m"
        if self.frame == "ned" and math.isfinite(self.rmse_ned_m):
            rmse += f"  NED rmse {self.rmse_ned_m:6.3f} m crlb {self.crlb_ned_m:6.3f} m"
        if math.isfinite(self.clock_offset_error_ns):
            rmse += f"  clock {self.clock_offset_error_ns:6.3f} ns {self.clock_skew_error_ppm:.5f} ppm"
        late = "" if self.complete else ("  (timed out)" if self.timed_out else "  (incomplete)")
        path = f"  {self.path.split(':')[0]}" if self.path else ""
        return f"{head}{counts}{rmse}  latency {1e3 * self.latency_s.get('total', math.nan):7.1f} ms{path}{late}"

    def to_json(self, *, with_positions: bool) -> dict[str, Any]:
        out = asdict(self)
        for key in ("positions", "tracks", "range_rate_mps"):
            value = out.pop(key)
            if with_positions and value is not None:
                out[key] = np.asarray(value).tolist()
        clocks = out.pop("clocks")  # per node, like the positions
        if with_positions and clocks is not None:
            out["clocks"] = {k: np.asarray(v).tolist() for k, v in clocks.items()}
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
    security: dict[str, Any] = field(default_factory=dict)
    paths: dict[str, Any] = field(default_factory=lambda: {"warm": 0, "cold": 0, "fallback": 0, "reasons": {}})
    """Rounds localized warm, cold and by a fallback (issue 18), and each fallback reason's count."""

    def count_path(self, path: str) -> None:
        """Count one round's localization path (``RoundOutcome.path``)."""
        kind, _, reason = path.partition(": ")
        self.paths[kind] = self.paths.get(kind, 0) + 1
        if reason:
            self.paths["reasons"][reason] = self.paths["reasons"].get(reason, 0) + 1
    network: dict[str, Any] = field(default_factory=dict)
    """The scenario's link: ``link_rate_bps``, ``datagram_overhead_bytes``, ``period_s``."""

    def write(self, path: str | Path, *, with_positions: bool = True) -> None:
        data = {
            "rounds": [r.to_json(with_positions=with_positions) for r in self.rounds],
            "link": self.link,
            "assembler": self.assembler,
            "events": self.events,
            "rrd_path": self.rrd_path,
            "tlog_path": self.tlog_path,
            "stop_reason": self.stop_reason,
            "security": self.security,
            "paths": self.paths,
            "network": self.network,
            "clocks": clock_scores([
                {"clock_offset_error_ns": r.clock_offset_error_ns, "clock_skew_error_ppm": r.clock_skew_error_ppm}
                for r in self.rounds
            ]),
        }
        tmp = Path(f"{path}.tmp")
        tmp.write_text(json.dumps(data, indent=1, default=_json_default))
        tmp.replace(path)


def clock_scores(rounds: list[dict[str, Any]], *, at_round: int = 10) -> dict[str, float]:
    """The clock estimate's errors over a run's rounds (``RoundOutcome`` dicts): median over
    the scored rounds, and at the ``at_round``-th scored round (NaN if fewer; issue 15)."""
    scored = [r for r in rounds if math.isfinite(r.get("clock_offset_error_ns", math.nan))]
    nth = scored[at_round - 1] if len(scored) >= at_round else None
    return {
        "rounds_scored": float(len(scored)),
        "offset_err_median_ns": float(np.median([r["clock_offset_error_ns"] for r in scored])) if scored else math.nan,
        "skew_err_median_ppm": float(np.median([r["clock_skew_error_ppm"] for r in scored])) if scored else math.nan,
        f"offset_err_round{at_round}_ns": nth["clock_offset_error_ns"] if nth else math.nan,
        f"skew_err_round{at_round}_ppm": nth["clock_skew_error_ppm"] if nth else math.nan,
    }


def _with_clock_sigma(sigma: Any, offset_std_s: np.ndarray, n: int) -> np.ndarray:
    """A corrected link's σ widened by its clock correction's: c·√(σθ_rx² + σθ_tx²), the
    marginals' sum (an upper bound: neighbours' errors are positively correlated). Some
    ns in a round-0 estimate of a sparse swarm (a metre); ~0.15 ns (< 1 % of a 0.5 m
    σ) once the clocks have converged."""
    from otfs import SPEED_OF_LIGHT

    var = np.where(np.isfinite(offset_std_s), offset_std_s, 0.0) ** 2
    clock_m2 = SPEED_OF_LIGHT**2 * (var[:, None] + var[None, :])
    return np.sqrt(np.broadcast_to(np.asarray(sigma, dtype=np.float64) ** 2, (n, n)) + clock_m2)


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
        on_uplink: Callable[[list[Any]], None] | None = None,
    ) -> None:
        from localization.tracking import SwarmTracker

        self.options = scenario.localization.options()
        self.warm = bool(getattr(scenario.localization, "warm", True))
        self._warm_cache = self._warm_covariance_cache(scenario)
        self._path_latency: dict[str, float] = {}
        self._crlb_last: tuple[int, int, int, float] | None = None  # (round, L, localized, CRLB)
        from swarmapp.station.bound import BoundWorker

        self._bounds = BoundWorker()  # a large swarm's score CRLB, beside the station
        self.range_sigma = float(scenario.localization.range_sigma_m)
        self.period_s = float(scenario.rounds.period_s)
        # links measured at their transmit slots: brought to the round's start (issue 17)
        from scenarios.air import frame_seconds

        self._timed = scenario.ranging.timing == "timed"
        self.compensate = self._timed and scenario.localization.motion_compensation
        self.frame_s = frame_seconds(scenario)
        self.prior_speed = float(scenario.motion.speed_mps + scenario.motion.jitter_mps)
        self._epoch: tuple[np.ndarray, Any] | None = None  # this round's (ranges, σ) as localized
        self._corrected: tuple[int, np.ndarray] | None = None  # (round, its clock-corrected ranges)
        self.clocks = self._clock_tracker(scenario)
        self._clocks_sent: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}  # round -> the uplinked estimate, decoded
        self.carrier_hz = float(scenario.otfs.carrier_hz)
        self.clock_truth: Callable[[AssembledRound], tuple[np.ndarray, np.ndarray] | None] | None = None
        """The simulation's (offsets_s, skews) of a round, for scoring the clock estimate, when
        the station runs beside the simulation (studies, in-process runs); None on the wire."""
        # the world frame: beacons (nodes L .. L + B - 1) and the baro the UAVs report
        self.anchors = scenario.anchors_model()
        self.altitude_sigma = float(scenario.baro.noise_m) if scenario.baro.enabled else None
        self._time_ref: tuple[int, float] | None = None  # (round, sim time) last known
        self._tracked_round: int | None = None
        self.tracker = (
            SwarmTracker(**scenario.tracking.tracker_options()) if scenario.tracking.enabled else None
        )
        self.recorder = recorder
        self.on_outcome = on_outcome
        self.on_uplink = on_uplink  # the round's SWARM_NAV_ESTIMATEs go here (swarmapp.station.uplink)
        self.frame_epoch = 0  # stepped when the tracks restart: the swarm's reset_counter
        self._said_relative = False
        self.summary = StationSummary()
        self._last_round: int | None = None
        self._silent: set[int] = set()
        self._rejects_seen: dict[str, int] = {}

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
        t0, c0 = time.perf_counter(), time.process_time()
        rnd = self._clock_prediction_added(rnd)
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
        from localization.ranges import directed_links

        links = directed_links(rnd.ranges)  # the round's measured links, found once (issue 18: O(links))
        silent = set(self._silent_nodes(rnd.num_uavs, links).tolist())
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
            ranges, sigma = self._epoch = self._drop_contradicted(
                rnd, *self._clocks_removed(out, rnd, sim_time, *self._at_epoch(rnd, sim_time, links)), links=links
            )
            res = self._localize(out, rnd, sim_time, ranges, sigma)
            if not len(res.components):
                raise GeometryError(
                    f"round {rnd.round}: no rigid group of >= 4 UAVs in {rnd.links_received} links"
                )
        except SwarmlocError as exc:
            res = None
            out.status, out.error = "failed", str(exc)
            self.event(rnd.round, f"not localized: {exc}")
        t_loc, c_loc = time.perf_counter(), time.process_time()
        if res is not None and rnd.sim_time_s is not None and (
            self._time_ref is None or rnd.round > self._time_ref[0]
        ):
            # Only a round that localized anchors the time of rounds without one:
            # a lone (possibly hostile) message never does.
            self._time_ref = (rnd.round, sim_time)
        if res is not None:
            out.latency_s.update({f"localize.{k}": v for k, v in res.timings.items() if k != "total"})
            out.latency_s.update(self._path_latency)
            out.latency_s["localize"] = t_loc - t0
            out.placed = rnd.num_uavs - len(res.unplaced)
            out.components = len(res.components)
            out.positions = res.positions
            out.frame = res.frame
            uav = self._uavs(rnd.num_uavs)
            out.beacons = int((~uav).sum())
            for name in ("localized", "ambiguous", "flexible", "unplaced"):
                setattr(out, name, int((uav & (res.status == ("unique" if name == "localized" else name))).sum()))
            if out.ambiguous:
                reasons = sorted(set(res.info["status_reason"][res.status == "ambiguous"].tolist()))
                self.event(rnd.round, f"{out.ambiguous} UAV(s) not uniquely determined: {'; '.join(reasons)}")
            if len(res.components) > 1 or len(res.unplaced):
                self.event(
                    rnd.round,
                    f"graph not rigid: {len(res.components)} component(s), "
                    f"{len(res.unplaced)} UAV(s) unplaced {_ids(res.unplaced)}",
                )
        update = self._track(out, rnd, res) if self.tracker is not None else None
        out.latency_s["track"] = time.perf_counter() - t_loc
        c_track = time.process_time()
        if self.on_uplink is not None and self.tracker is not None:
            self._uplink(out, rnd, res, update)
        if out.clocks is not None and out.clock_pairs:
            self._uplink_clocks(out, rnd)
        # Scoring and recording use the truth, which a peer sends too: never fatal.
        try:
            self._score(out, rnd, res)
        except SwarmlocError as exc:
            self.event(rnd.round, f"not scored: {exc}")
        t_rec, c_rec = time.perf_counter(), time.process_time()
        try:
            self._record(out, rnd, res, update, link_stats or {})
        except SwarmlocError as exc:
            self.event(rnd.round, f"not recorded: {exc}")
        out.latency_s["record"] = time.perf_counter() - t_rec
        out.latency_s["total"] = time.perf_counter() - t0
        c_end = time.process_time()
        out.latency_s["cpu"] = c_end - c0  # waiting for a core is in total, not here
        # the main stages' CPU too (set after the recording: not plotted per round)
        out.latency_s |= {"cpu_localize": c_loc - c0, "cpu_track": c_track - c_loc, "cpu_record": c_end - c_rec}
        if self.recorder is not None:  # known only now, after the round was recorded
            self.recorder.log_metrics(
                rnd.round, {f"latency/{k}_ms": 1e3 * out.latency_s[k] for k in ("record", "total", "cpu")}
            )
        if out.path:
            self.summary.count_path(out.path)
        self.summary.rounds.append(out)
        if self.on_outcome is not None:
            self.on_outcome(out)
        return out

    def _localize(self, out: RoundOutcome, rnd: AssembledRound, t: float, ranges: np.ndarray, sigma: Any) -> Any:
        """The round's map: warm from the tracks' prediction when there are live tracks,
        else (or when the warm fit fails its residual test) cold. Sets ``out.path`` and
        ``localize.warm`` / ``localize.cold`` (seconds) in ``self._path_latency``."""
        from localization import localize
        from localization.warm import WarmFallback, warm_localize

        self._path_latency = {}
        world = self._world(rnd)
        tracker = self.tracker
        reason = ""
        vstd = self._tracks_move(t) if self.warm and not world else None
        if vstd is not None:
            t0 = time.perf_counter()
            try:
                # a track that never got a velocity (seen once) predicts no better than a new
                # UAV — unless the UAV cannot have gone far since (WARM_REACH_M)
                pred = tracker.predicted(t)
                if not self._near_enough(t):
                    pred[~(vstd < 0.5 * tracker.init_velocity_std_mps)] = np.nan
                res = warm_localize(
                    ranges, pred, self.options, range_sigma=sigma, cache=self._warm_cache, random_state=rnd.round,
                )
                reason = "" if res.localized.sum() >= 4 else f"{int(res.localized.sum())} UAV(s) localized warm"
            except SwarmlocError as exc:  # WarmFallback, or anything else the warm path met: cold
                reason = str(exc) if isinstance(exc, WarmFallback) else f"warm path failed: {exc}"
            self._path_latency["localize.warm"] = time.perf_counter() - t0
            if not reason:
                out.path = "warm"
                return res
            self.event(rnd.round, f"warm localization fell back to cold: {reason}", level="info")
        t0 = time.perf_counter()
        res = localize(ranges, self.options, range_sigma=sigma, random_state=rnd.round, **world)
        self._path_latency["localize.cold"] = time.perf_counter() - t0
        if self.warm and not world:
            self._warm_cache.seed(res, ranges, sigma)  # the next warm round reuses its covariance
        out.path = f"fallback: {reason}" if reason else "cold"
        return res

    def _tracks_move(self, t: float) -> np.ndarray | None:
        """The tracks' velocity std when they can start a warm round: >= 4 live tracks,
        most with a velocity (seen twice: a one-round track's prediction is off by the
        UAV's speed × period), at a time ``t`` they do not postdate; else None."""
        tracker = self.tracker
        if tracker is None or tracker.t_s is None or t < tracker.t_s or len(tracker.track_ids) < 4:
            return None
        vstd = tracker.velocity_std_mps
        return vstd if np.nanmedian(vstd) < 0.5 * tracker.init_velocity_std_mps or self._near_enough(t) else None

    def _near_enough(self, t: float) -> bool:
        """Since the tracks' last update no UAV can have moved more than ``WARM_REACH_M``
        (the scenario's speed × the time): their last positions are a warm start even
        without velocities (the second round of a run)."""
        return self.tracker is not None and self.tracker.t_s is not None and (
            self.prior_speed * (t - self.tracker.t_s) <= WARM_REACH_M
        )

    def _at_epoch(self, rnd: AssembledRound, t: float, links: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, Any]:
        """The round's ranges at its start and their σ (issue 17); ``links`` are the
        round's measured ones (:func:`localization.ranges.directed_links`).

        With timed links, each is brought to the round's start by the tracks' predicted
        motion, its σ widened by their velocity uncertainty; a UAV without a track
        (the first rounds) has no known motion: its links keep their value, their σ
        widened by the scenario's speed as the velocity's a-priori std, so that the
        first rounds' fits are honest about what the motion within a round can do.
        """
        if not self.compensate:
            return rnd.ranges, self.range_sigma
        from localization.ranges import ranges_at_epoch
        from scenarios.air import slot_times

        n = rnd.num_uavs
        pos, vel, vstd = np.zeros((n, 3)), np.zeros((n, 3)), np.full(n, self.prior_speed)
        tracker = self.tracker
        if tracker is not None and tracker.t_s is not None and t >= tracker.t_s:
            pred = tracker.predicted(t)
            m = min(n, len(pred))
            pred, v, sv = pred[:m], tracker.velocities[:m], tracker.velocity_std_mps[:m]
            has = np.isfinite(pred[:, 0]) & np.isfinite(v[:, 0]) & np.isfinite(sv)
            idx = np.flatnonzero(has)
            pos[idx], vel[idx], vstd[idx] = pred[idx], v[idx], sv[idx]
            if self.anchors is not None and tracker.fixed_frame:  # beacons stand still where surveyed (NED)
                keep = self.anchors.ids < n
                ids = self.anchors.ids[keep]
                pos[ids], vel[ids], vstd[ids] = self.anchors.positions[keep], 0.0, 0.0
        slots = slot_times(rnd.round, n, self.frame_s)
        return ranges_at_epoch(rnd.ranges, slots, pos, vel, self.range_sigma, velocity_std_mps=vstd, links=links)

    @staticmethod
    def _clock_tracker(scenario: Any) -> Any:
        """Every node's own clock (issue 15): estimated from the two-way pairs when the
        scenario's clocks are not ideal (:class:`~swarmapp.station.clockworker.StationClocks`,
        in a worker process per ``[clocks] background``); None (nothing done) with ideal clocks."""
        c = scenario.clocks
        if c.model == "ideal":
            return None
        from swarmapp.station.clockworker import StationClocks

        background = getattr(c, "background", False)
        if background == "auto":
            background = scenario.nodes >= CLOCK_BACKGROUND_ABOVE
        options = {"offset_walk_s_per_sqrt_s": c.offset_walk_s_per_sqrt_s,
                   "skew_walk_ppm_per_sqrt_s": c.skew_walk_ppm_per_sqrt_s}
        return StationClocks(options, background=bool(background), period_s=float(scenario.rounds.period_s))

    def _clocks_removed(
        self, out: RoundOutcome, rnd: AssembledRound, t: float, ranges: np.ndarray, sigma: Any
    ) -> tuple[np.ndarray, Any]:
        """The epoch's ranges without the clocks' c·(θ_rx − θ_tx): estimated from this
        round's two-way pairs and the earlier rounds (issue 15, docs/clocks.md)."""
        if self.clocks is None:
            return ranges, sigma
        from localization.clocks import correct_ranges
        from scenarios.air import slot_times

        n = rnd.num_uavs
        slots = slot_times(rnd.round, n, self.frame_s) if self._timed else np.zeros(n)
        t0 = time.perf_counter()
        try:
            sol = self.clocks.solve(rnd.round, t, ranges, slots, sigma)
        finally:
            out.latency_s["clocks"] = time.perf_counter() - t0
            for text in self.clocks.take_events():
                self.event(rnd.round, text)
        est = sol.estimate
        out.clocks, out.clock_reason = est, sol.reason
        # a late round: the last estimate, taken back to it (not filtered, not scored)
        self._score_clocks(out, rnd, slots, est, truth=not sol.late)
        if not sol.late:
            out.clock_pairs = est.pairs
            out.clock_offset_std_ns = float(np.sqrt(np.mean(est.offset_std_s[:n] ** 2))) * 1e9
            out.clock_skew_std_ppm = float(np.sqrt(np.mean(est.skew_std[:n] ** 2))) * 1e6
        corrected = correct_ranges(ranges, slots, est.offsets_s[:n], est.skews[:n])
        self._corrected = (rnd.round, corrected)  # for the recording and the mirror resolution
        return corrected, (sigma if sol.late else _with_clock_sigma(sigma, est.offset_std_s[:n], n))

    def _score_clocks(self, out: RoundOutcome, rnd: AssembledRound, slots: np.ndarray, est: Any, *, truth: bool) -> None:
        """The range-rates and, with ``truth`` and ``clock_truth``, the estimate's error; never
        fatal to the round (an event says what could not be scored)."""
        n = rnd.num_uavs
        try:
            self._range_rates(out, rnd, slots, est.skews[:n])
            clocks = None
            if truth and self.clock_truth is not None:
                clocks = self.clock_truth(rnd)
            elif truth and rnd.truth_clock_offsets_s is not None:  # sent beside the ranges (simulation only)
                clocks = (rnd.truth_clock_offsets_s, rnd.truth_clock_skews)
            if clocks is not None:
                from localization.clocks import gauge_free_rms

                m = min(n, len(clocks[0]))
                errors = (gauge_free_rms(est.offsets_s[:m], clocks[0][:m]) * 1e9,
                          gauge_free_rms(est.skews[:m], clocks[1][:m]) * 1e6)
                out.clock_offset_error_ns, out.clock_skew_error_ppm = errors
        except ValueError as exc:  # SwarmlocError, or numpy's on a truth of the wrong shape
            self.event(rnd.round, f"clocks not scored: {exc}")

    def _range_rates(self, out: RoundOutcome, rnd: AssembledRound, slots: np.ndarray, skews: np.ndarray) -> None:
        """The round's Doppler as range-rate without the clocks' carrier offset (issue 15),
        scored against the truth's radial speeds at each link's slot where truth came."""
        from localization.clocks import correct_doppler, doppler_range_rate

        nu = rnd.doppler_hz
        if nu is None or not np.isfinite(nu).any():
            return  # no Doppler (Gaussian ranging, compact reports)
        out.range_rate_mps = doppler_range_rate(correct_doppler(nu, skews, self.carrier_hz), self.carrier_hz)
        p, v = rnd.truth_positions, rnd.truth_velocities
        if p is None or v is None:
            return
        from scenarios.air import link_geometry

        true_rate = link_geometry(p, v, slots)[1]
        ok = np.isfinite(out.range_rate_mps) & np.isfinite(true_rate) & ~np.eye(len(p), dtype=bool)
        if ok.any():
            raw = doppler_range_rate(nu, self.carrier_hz)
            out.range_rate_links = int(ok.sum())
            out.range_rate_rmse_mps = float(np.sqrt(np.mean((out.range_rate_mps - true_rate)[ok] ** 2)))
            out.range_rate_rmse_raw_mps = float(np.sqrt(np.mean((raw - true_rate)[ok] ** 2)))

    def _drop_contradicted(
        self, rnd: AssembledRound, ranges: np.ndarray, sigma: Any, *, links: tuple[np.ndarray, np.ndarray]
    ) -> tuple[np.ndarray, Any]:
        """The round without the reports of UAVs that most of their two-way peers
        contradict (their rows); what the others measured of them stays. Said as an event.
        ``links``: the round's measured links as it arrived (the corrections before keep
        a measured range measured; one that is not is skipped)."""
        from localization.ranges import contradicting_reporters

        liars = contradicting_reporters(ranges, sigma, links=links)
        if not liars.size:
            return ranges, sigma
        self.event(
            rnd.round,
            f"reports of UAV(s) {_ids(liars)} contradict most of their peers' two-way ranges: "
            "their reports are not used, their peers' ranges of them are",
        )
        out = np.array(ranges, dtype=np.float64)
        out[liars, :] = np.inf
        out[liars, liars] = 0.0
        return out, sigma

    def _world(self, rnd: AssembledRound) -> dict[str, Any]:
        """``localize``'s anchors and altitudes for this round (none in a relative scenario)."""
        kw: dict[str, Any] = {}
        if self.anchors is not None and int(self.anchors.ids.max()) < rnd.num_uavs:
            kw["anchors"] = self.anchors
        if self.altitude_sigma is not None and rnd.baro_altitude_m is not None:
            kw["altitudes"], kw["altitude_sigma"] = rnd.baro_altitude_m, self.altitude_sigma
        return kw

    def _uavs(self, n: int) -> np.ndarray:
        """(n,) bool: the rows that are UAVs, not beacons."""
        uav = np.ones(n, dtype=bool)
        if self.anchors is not None:
            uav[self.anchors.ids[self.anchors.ids < n]] = False
        return uav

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
            self.frame_epoch += 1
        try:
            if res is None:
                out.tracks = tracker.predicted(t)
                return None
            # Only localized UAVs update their tracks; a mirror-ambiguous one does when
            # the prediction tells its two candidates apart.
            uav = self._uavs(len(res.positions))
            measured = np.where((res.localized & uav)[:, None], res.positions, np.nan)
            resolved = self._resolve(res, rnd, t)
            if resolved is not None:
                measured = np.where(resolved[1][:, None], resolved[0], measured)
                out.resolved_by_track = int(resolved[1].sum())
                if out.resolved_by_track:
                    self.event(
                        rnd.round,
                        f"{out.resolved_by_track} mirror-ambiguous UAV(s) settled by the tracks' prediction: "
                        f"{_ids(np.flatnonzero(resolved[1]))}",
                        level="info",
                    )
            if res.frame == "ned":  # anchored: no alignment, the map's covariance is R
                update = tracker.update(t, measured, covariances=res.position_cov, in_frame=True)
            else:  # R is each UAV's covariance in the map (rotated into the tracks' frame by the fit)
                update = tracker.update(t, measured, components=res.components, covariances=res.position_cov)
        except SwarmlocError as exc:
            self.event(rnd.round, f"tracker: {exc}")
            return None
        self._tracked_round = rnd.round
        out.tracks = update.positions
        return update

    def _uplink(self, out: RoundOutcome, rnd: AssembledRound, res: Any, update: Any) -> None:
        """Send the round's tracked NED estimates to the swarm; a relative station sends none."""
        from swarmapp.station.uplink import round_estimates

        if self.tracker.t_s is None or (update is None and res is not None):
            return
        try:
            msgs = round_estimates(
                rnd.round, out.sim_time_s, self.tracker, update, res, self._uavs(max(rnd.num_uavs, 1)),
                epoch=self.frame_epoch,
            )
        except SwarmlocError as exc:
            self.event(rnd.round, f"uplink: {exc}")
            return
        if not msgs:
            if not self._said_relative:
                self._said_relative = True
                self.event(rnd.round, "frame relative (no anchors): no positions sent to the swarm", level="info")
            return
        out.uplink_uavs = int(sum(int((m.status != 3).sum()) for m in msgs))
        self.on_uplink(msgs)

    def _uplink_clocks(self, out: RoundOutcome, rnd: AssembledRound) -> None:
        """Send the round's clock estimate to the swarm (``SWARM_CLOCK_ESTIMATE``): its shared
        time base, in either frame (issue 15). Kept as the swarm decodes it (the real codec,
        there and back), uplinked or not (a replay), for :meth:`_clock_prediction_added`."""
        from mavlink_bridge import codec, messages
        from swarmapp.station.uplink import clock_estimates

        try:
            msgs = clock_estimates(rnd.round, out.sim_time_s, out.clocks)
        except SwarmlocError as exc:
            self.event(rnd.round, f"clock uplink: {exc}")
            return
        decoded = codec.decode_payloads(codec.ID_CLOCK_ESTIMATE, [p for _, p in codec.pack_payloads(msgs)])
        kept = messages.clock_estimate_arrays([m for m in decoded if not isinstance(m, Exception)], rnd.num_uavs)
        if kept is not None:
            self._clocks_sent[rnd.round] = kept
            for old in [r for r in self._clocks_sent if r < rnd.round - messages.MAX_CLOCK_AGE]:
                del self._clocks_sent[old]
        if self.on_uplink is not None:
            self.on_uplink(msgs)

    def _clock_prediction_added(self, rnd: AssembledRound) -> AssembledRound:
        """``rnd`` with the relay's residuals turned back into pseudo-ranges (issue 15,
        ``SWARM_RANGE_COMPACT_CLOCKED``): each link of ``clock_age`` a gets the clocks' term
        predicted from the estimate this station sent for round ``round - a``, as the relay
        decoded it (:func:`localization.clocks.predicted_clock_bias_m`, the same floats as the
        relay's). A link naming an estimate the station does not hold is dropped (an event)."""
        if rnd.clock_age is None:
            return rnd
        from dataclasses import replace

        from localization.clocks import predicted_clock_bias_m
        from scenarios.air import slot_times

        n = rnd.num_uavs
        ranges = rnd.ranges.copy()
        slots = slot_times(rnd.round, n, self.frame_s) if self._timed else np.zeros(n)
        for age in np.unique(rnd.clock_age[rnd.clock_age > 0]).tolist():
            sel = rnd.clock_age == age
            kept = self._clocks_sent.get(rnd.round - age)
            if kept is None or kept[1].shape != (n,):
                ranges[sel] = np.inf
                self.event(rnd.round, f"{int(np.count_nonzero(sel))} links dropped: coded against the clock estimate "
                                      f"of round {rnd.round - age}, which this station does not hold")
                continue
            ranges[sel] += predicted_clock_bias_m(rnd.round * self.period_s, slots, *kept)[sel]
        return replace(rnd, ranges=ranges)

    def _resolve(self, res: Any, rnd: AssembledRound, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The map with mirror-ambiguous UAVs settled by the predicted tracks, and which."""
        from localization.metrics import align
        from localization.ranges import as_range_matrix, symmetrized_sigma
        from localization.verify import mirror_twins, resolve_with_prior

        tracker = self.tracker
        twins = mirror_twins(res.status, res.info["status_reason"])
        if not twins.any() or tracker.t_s is None:
            return None
        n = len(res.positions)
        prediction = np.full((n, 3), np.nan)
        pred = tracker.predicted(t)
        prediction[: min(n, len(pred))] = pred[:n]
        std = np.full(n, np.nan)
        tstd = tracker.position_std_m
        std[: min(n, len(tstd))] = tstd[:n]
        anchor = res.localized & np.isfinite(prediction[:, 0])
        if anchor.sum() < 4:
            return None
        # the prediction in the map's frame: the rigid fit on the localized UAVs
        try:
            prior = align(prediction, np.where(anchor[:, None], res.positions, np.nan))
        except SwarmlocError:
            return None
        spread = np.sqrt(std**2 + float(np.nanmedian(res.position_std_m[res.localized])) ** 2)
        raw = self._clock_free(rnd)
        d = as_range_matrix(raw)
        sigma = symmetrized_sigma(raw, self.range_sigma)
        return resolve_with_prior(res.positions, twins, d, sigma, prior, spread)

    def _clock_free(self, rnd: AssembledRound) -> np.ndarray:
        """The round's ranges, without the clocks' term when ``[clocks]`` is not ideal (the
        epoch's corrected ranges: raw one-way pseudo-ranges may be negative); else as
        received."""
        done = self._corrected
        return done[1] if done is not None and done[0] == rnd.round else rnd.ranges

    @staticmethod
    def _silent_nodes(n: int, links: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """The nodes in no measured link ``(rx, tx)``, of ``n``."""
        rx, tx = links
        return np.flatnonzero((np.bincount(rx, minlength=n) == 0) & (np.bincount(tx, minlength=n) == 0))

    def _score(self, out: RoundOutcome, rnd: AssembledRound, res: Any) -> None:
        """Scores against the simulation-only truth, if it arrived."""
        from localization.crlb import localized_bound
        from localization.metrics import anchor_rmse, gauge_free_rmse, localized_errors

        truth = rnd.truth_positions
        if truth is None or res is None:
            return
        t0 = time.perf_counter()
        known = ~np.isnan(truth).any(axis=1)
        single = len(res.components) == 1
        loc = res.localized & known & self._uavs(len(known))
        if loc.sum() >= 4:
            err = localized_errors(res.positions, truth, loc)
            out.rmse_raw_m = float(np.sqrt(np.nanmean(err[loc] ** 2)))
        if out.tracks is not None:
            out.rmse_track_m = gauge_free_rmse(np.where(self._uavs(len(out.tracks))[:, None], out.tracks, np.nan), truth[: len(out.tracks)])
        if single and known[ANCHOR_IDS].all():
            try:
                out.rmse_raw_anchor4_m = anchor_rmse(res.positions, truth, ANCHOR_IDS)
                if out.tracks is not None:
                    out.rmse_track_anchor4_m = anchor_rmse(out.tracks, truth, ANCHOR_IDS)
            except SwarmlocError:  # anchors unplaced or coplanar this round
                pass
        if rnd.num_uavs <= CRLB_MAX_UAVS and known.all() and loc.sum() >= 4:
            # the bound of the same UAVs, on the links the map used, same gauge (two-way pairs: σ/√2)
            self._harvest_bound()
            last = self._crlb_last
            large = rnd.num_uavs > CRLB_REUSE_ABOVE
            fresh = (
                last is not None and last[1] == rnd.num_uavs and 0 <= rnd.round - last[0] < CRLB_MAX_AGE
                and abs(int(loc.sum()) - last[2]) <= 0.01 * loc.sum()
            )
            if large and not self._bounds.failed:
                # a large swarm's bound is computed beside the station (swarmapp.station.bound):
                # this round is scored against the latest one, and a new one is started when
                # that is old or the localized set moved
                if last is not None and last[1] == rnd.num_uavs:
                    out.crlb_m = last[3]
                if not fresh and not self._bounds.busy:
                    key = (rnd.round, rnd.num_uavs, int(loc.sum()))
                    self._bounds.submit(out, key, truth, np.isfinite(rnd.ranges), res.positions, loc, self._sigma(rnd))
            else:
                try:
                    out.crlb_m = localized_bound(truth, np.isfinite(rnd.ranges), res.positions, loc, self._sigma(rnd))
                except SwarmlocError:
                    out.crlb_m = math.inf
                self._crlb_last = (rnd.round, rnd.num_uavs, int(loc.sum()), out.crlb_m)
        if res.frame == "ned" and loc.any():
            self._score_ned(out, rnd, res, loc, known)
        out.latency_s["score"] = time.perf_counter() - t0

    def _harvest_bound(self, *, wait: bool = False, close: bool = False) -> None:
        """Keep the score's CRLB finished beside the station as the latest; ``wait`` for
        the one running, ``close`` the worker after it (the run's end)."""
        done = self._bounds.close() if close else self._bounds.harvest(wait=wait)
        if done is not None:
            (r, n, nloc), value = done
            self._crlb_last = (r, n, nloc, value)

    def wait_for_score(self) -> None:
        """Wait for the score's CRLB being computed beside the station (a benchmark's
        rounds come back to back: a bound at nice +19 would otherwise rarely finish)."""
        self._harvest_bound(wait=True)

    def finish(self) -> None:
        """End of the run: the score's CRLB still being computed is waited for (it fills
        its round's outcome in the summary), and its worker stopped; so are the warm
        covariance's and the clocks'."""
        self._harvest_bound(close=True)
        if self._warm_cache.background is not None:
            self._warm_cache.background.close()
        if self.clocks is not None:
            self.clocks.close()

    def _warm_covariance_cache(self, scenario: Any) -> Any:
        """The warm rounds' covariance cache (localization.warm); for a swarm whose warm
        covariance takes the banded route, with its recompute in a worker process beside
        the station (:mod:`swarmapp.station.covariance`), started now so that it is ready
        when the first recompute is due (2–3 rounds after the cold start's: the tracks'
        velocities narrow the links' σ, ``localization.warm.COV_MAX_SIGMA_CHANGE``)."""
        from localization.warm import COV_ALWAYS_BELOW, WarmCache

        if not self.warm or int(scenario.size) < COV_ALWAYS_BELOW or scenario.anchors_model() is not None:  # anchored: cold
            return WarmCache()
        from swarmapp.station.covariance import CovarianceWorker

        worker = CovarianceWorker()
        worker.start()
        return WarmCache(background=worker)

    def _sigma(self, rnd: AssembledRound) -> np.ndarray:
        """Each symmetrized range's σ as this round was localized (for its CRLB)."""
        from localization.ranges import symmetrized_sigma

        ranges, sigma = self._epoch if self._epoch is not None else (rnd.ranges, self.range_sigma)
        return symmetrized_sigma(ranges, sigma)

    def _score_ned(self, out: RoundOutcome, rnd: AssembledRound, res: Any, loc: np.ndarray, known: np.ndarray) -> None:
        """An anchored round's errors in NED (no fit), its anchored CRLB and NEES."""
        from localization.crlb import anchored_covariance
        from localization.metrics import nees

        truth = rnd.truth_positions
        err = res.positions[loc] - truth[loc]
        out.rmse_ned_m = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
        out.nees_map = float(np.mean(nees(err, res.position_cov[loc])))
        tracks = out.tracks
        if tracks is not None and self.tracker is not None and self.tracker.fixed_frame:
            n = min(len(tracks), len(truth))
            ok = np.zeros(len(truth), dtype=bool)
            ok[:n] = np.isfinite(tracks[:n, 0]) & known[:n] & self._uavs(len(truth))[:n]
            if ok.any():
                terr = tracks[ok] - truth[ok]
                out.rmse_track_ned_m = float(np.sqrt(np.mean(np.sum(terr**2, axis=1))))
                out.nees_track = float(np.mean(nees(terr, self.tracker.position_cov[ok])))
        if known.all() and rnd.num_uavs <= CRLB_MAX_UAVS:
            sigma = self._sigma(rnd)
            placed = ~np.isnan(res.positions).any(axis=1)
            used = np.isfinite(rnd.ranges) & placed[:, None] & placed[None, :]
            idx = np.flatnonzero(placed)
            fixed = ~self._uavs(len(truth))[idx]
            baro = rnd.baro_altitude_m if self.altitude_sigma is not None else None
            cov = anchored_covariance(
                truth[idx], used[np.ix_(idx, idx)], sigma[np.ix_(idx, idx)], fixed=fixed,
                altitude_sigma=self.altitude_sigma if baro is not None else None,
                has_altitude=None if baro is None else np.isfinite(baro[idx]),
            )
            out.crlb_ned_m = float(np.sqrt(np.mean(np.trace(cov[loc[idx]], axis1=1, axis2=2))))

    def _record(
        self, out: RoundOutcome, rnd: AssembledRound, res: Any, update: Any, link_stats: dict[str, Any]
    ) -> None:
        if self.recorder is None:
            return
        from localization.procrustes import rigid_fit

        truth = rnd.truth_positions
        estimate = tracks = cov = where = None
        if res is not None:
            # what the station claims: the localized UAVs (ambiguous ones are marked by
            # status, not shown as estimates)
            estimate = np.where(res.localized[:, None], res.positions, np.nan)
            where, cov = res.positions, res.position_cov
            if truth is not None and out.localized >= 4 and res.frame != "ned":  # NED needs no fit
                use = np.isfinite(estimate).all(axis=1) & np.isfinite(truth).all(axis=1)
                tf = rigid_fit(estimate[use], truth[use])  # = localization.metrics.align
                estimate, where = tf.apply(estimate), tf.apply(res.positions)
                cov = tf.rotation @ cov @ tf.rotation.T  # Σ' = R Σ Rᵀ
        if out.tracks is not None:
            tracks = out.tracks
            fixed = self.tracker is not None and self.tracker.fixed_frame
            if truth is not None and np.isfinite(tracks).all(axis=1).sum() >= 4 and not fixed:
                from localization.metrics import align

                tracks = align(tracks, truth)
        if where is not None:  # an unplaced UAV is marked at its track, else its truth
            for fill in (tracks, truth):
                if fill is not None and len(fill) == len(where):
                    where = np.where(np.isfinite(where).all(axis=1)[:, None], where, fill)
        ned = out.frame == "ned"  # the accuracy plot is in NED (no fit) when the round is
        metrics = {
            "accuracy/rmse_raw_m": out.rmse_ned_m if ned else out.rmse_raw_m,
            "accuracy/rmse_tracked_m": out.rmse_track_ned_m if ned else out.rmse_track_m,
            "paper/rmse_raw_anchor4_m": out.rmse_raw_anchor4_m,  # recorded, not in the default layout
            "accuracy/crlb_m": out.crlb_ned_m if ned else out.crlb_m,
            "network/links_received": float(out.links_received),
            "network/rejected_packets": float(link_stats.get("rejected", math.nan)),
            "fractions/localized_fraction": out.localized / max(rnd.num_uavs - out.beacons, 1),
            "fractions/ambiguous_fraction": out.ambiguous / max(rnd.num_uavs - out.beacons, 1),
            "fractions/packet_loss": out.packet_loss,
        }
        for k, v in out.latency_s.items():  # the main stages in one plot, the rest apart
            group = "latency" if k in ("localize", "track", "record", "total") else "stages"
            metrics[f"{group}/{k.removeprefix('localize.')}_ms"] = 1e3 * v
        # the UAVs' rows only: beacons (the last rows) are drawn as anchors
        uav = self._uavs(rnd.num_uavs)

        def rows(a: Any) -> Any:
            return a[uav] if a is not None and len(a) == len(uav) else a

        def nodes(sets: Any) -> Any:
            return None if sets is None else [np.asarray(c)[uav[np.asarray(c)]] for c in sets]

        self.recorder.log_round(
            rnd.round,
            out.sim_time_s,
            estimate=rows(estimate) if estimate is not None else np.full((int(uav.sum()), 3), np.nan),
            clusters=nodes(res.clusters) if res is not None else None,
            public_nodes=nodes(res.public_nodes) if res is not None else None,
            truth=rows(truth),
            tracks=rows(tracks),
            ranges=self._uav_block(self._clock_free(rnd), uav),
            metrics=metrics,
            status=rows(res.status) if res is not None else None,
            status_positions=rows(where),
            position_cov=rows(cov),
            anchors=self.anchors.positions if self.anchors is not None and out.frame == "ned" else None,
        )
        if out.clocks is not None and out.clock_pairs:  # this round's clock estimate (issue 15)
            self.recorder.log_clocks(
                rnd.round, out.sim_time_s, offsets_s=out.clocks.offsets_s[: rnd.num_uavs][uav],
                skews=out.clocks.skews[: rnd.num_uavs][uav], offset_std_ns=out.clock_offset_std_ns,
                skew_std_ppm=out.clock_skew_std_ppm, pairs=out.clock_pairs,
                offset_error_ns=out.clock_offset_error_ns, skew_error_ppm=out.clock_skew_error_ppm,
            )
        self._record_events(out, rnd, res, link_stats)

    @staticmethod
    def _uav_block(ranges: np.ndarray, uav: np.ndarray) -> np.ndarray:
        """The UAVs' rows and columns of a round's (L, L) ranges: the matrix itself when
        every node is a UAV (an L × L copy costs ~4 ms at L = 1000; nothing here writes
        to a round's ranges after it was recorded)."""
        return ranges if uav.all() else ranges[np.ix_(uav, uav)]

    def _record_events(self, out: RoundOutcome, rnd: AssembledRound, res: Any, link_stats: dict[str, Any]) -> None:
        """The round in one line, and the packets rejected since the last round, to the recording only."""
        if out.status == "ok" and res is not None:
            # accuracy first: the table's column is cut at the right
            line = ""
            ned = out.frame == "ned"
            raw, crlb = (out.rmse_ned_m, out.crlb_ned_m) if ned else (out.rmse_raw_m, out.crlb_m)
            tracked = out.rmse_track_ned_m if ned else out.rmse_track_m
            if math.isfinite(raw):
                line = f"{'NED ' if ned else ''}RMSE {raw:.3f} m"
                if math.isfinite(crlb) and crlb > 0:
                    line += f" = {raw / crlb:.2f} × {'anchored ' if ned else ''}CRLB {crlb:.3f} m"
                if math.isfinite(tracked):
                    line += f", tracked {tracked:.3f} m"
                line += "; "
            line += (
                f"{out.localized}/{rnd.num_uavs - out.beacons} localized, {out.ambiguous} ambiguous, {out.flexible} flexible, "
                f"{out.unplaced} unplaced; {len(res.clusters)} clusters"
            )
            self.recorder.log_event(rnd.round, line, level="info", sim_time_s=out.sim_time_s)
        new = {k: int(link_stats[k]) - self._rejects_seen.get(k, 0) for k in _REJECTIONS if k in link_stats}
        self._rejects_seen.update({k: int(link_stats[k]) for k in _REJECTIONS if k in link_stats})
        if any(n > 0 for n in new.values()):
            detail = ", ".join(f"{k} {n}" for k, n in new.items() if n > 0)
            self.recorder.log_event(
                rnd.round, f"{sum(new.values())} packet(s) rejected since the last round: {detail}",
                sim_time_s=out.sim_time_s,
            )


_REJECTIONS = (
    "bad_prefix", "bad_header", "truncated", "bad_crc", "unknown_msgid", "decode_error",
    "unsigned", "bad_signature", "replayed", "stale", "invalid",
)
"""``LinkStats`` rejection counters, by name (a missing one is skipped)."""


def _ids(idx: np.ndarray, limit: int = 12) -> str:
    ids = [int(i) for i in np.asarray(idx).ravel()]
    text = ", ".join(map(str, ids[:limit]))
    return f"[{text}{', ...' if len(ids) > limit else ''}]"
