"""Each UAV's companion computer: its own uplink entry → standard MAVLink to its autopilot.

The station's ``SWARM_NAV_ESTIMATE`` reaches the swarm process through its endpoint, which
accepts only packets signed with the link's key and not replayed (signature, signing
timestamp; :mod:`mavlink_bridge.signing`) — forged and replayed packets stop there and are
counted in the endpoint's ``LinkStats``. A :class:`Companion` then forwards a UAV's entry
only if it is also

- **new**: its time is later than the last one forwarded (a re-sent or re-ordered old
  estimate is not, even properly signed) — ``repeated``;
- **fresh**: at most ``max_age_s`` old on the swarm clock, and not from the future —
  ``too_old`` / ``from_future``;
- **plausible**: within ``jump_gate_m`` + 5 σ + 2 ``max_speed`` Δt (a full turn) of the last
  forwarded estimate carried forward by its velocity — ``jumped``; after ``REANCHOR_AFTER`` consecutive gated estimates that
  agree with each other it is the frame that moved (a re-anchored station): the estimate is
  forwarded and ODOMETRY's ``reset_counter`` steps, as it does when the uplink's frame
  epoch changes;
- **placed**: status not ``lost`` — ``lost``.

Time as a by-product (issue 15): the station also sends every node's clock estimate
(``SWARM_CLOCK_ESTIMATE``, signed like the positions). :class:`SharedTime` keeps each
UAV's latest one and turns the UAV's own clock into the swarm's shared time: its clock
minus the estimated offset, carried forward with the estimated skew. In simulation it
scores that against the true clocks: only differences are observable, so the error is
gauge-free (relative between the UAVs).

Keys: :func:`station_key` reads the link key from the key file given to the swarm; it is
the one place to plug in a key store with per-UAV keys.
"""

from __future__ import annotations

import logging
import math
import os
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mavlink_bridge.autopilot import MODES, AutopilotLink, NavFix, encode_fix
from mavlink_bridge.messages import NAV_STATUS, ClockEstimate, NavEstimate
from swarmloc.errors import ConfigError

__all__ = [
    "REANCHOR_AFTER",
    "Companion",
    "CompanionOptions",
    "Companions",
    "SharedTime",
    "check_tlog_dir",
    "parse_autopilot",
    "station_key",
]

log = logging.getLogger(__name__)

REANCHOR_AFTER = 3
"""Consecutive gated estimates, consistent among themselves, that mean the frame moved."""
_FUTURE_S = 0.5  # an estimate may be this far ahead of our clock (the two clocks' jitter)


def station_key(key_file: str | os.PathLike[str] | None) -> bytes | None:
    """The key the station's uplink is signed with (today: the link's one key file)."""
    from mavlink_bridge.signing import read_key_file

    return read_key_file(key_file) if key_file else None


def parse_autopilot(text: str, num_uavs: int) -> tuple[int, str]:
    """``"ID=udpout:HOST:PORT"`` → (uav id, address); the id must be one of the swarm's."""
    from mavlink_bridge.endpoint import parse_address

    uav, sep, address = text.partition("=")
    try:
        uid = int(uav)
    except ValueError:
        uid = -1
    if not sep or uid < 0 or uid >= num_uavs:
        raise ConfigError(
            f"--autopilot ID must be a UAV id in [0, {num_uavs - 1}] as ID=udpout:HOST:PORT; got {text!r}"
        )
    mode, _, _ = parse_address(address)
    if mode != "udpout":
        raise ConfigError(f"--autopilot address must be udpout:HOST:PORT; got {address!r}")
    return uid, address


def check_tlog_dir(path: str) -> Path:
    """``--autopilot-tlog DIR`` must be a writable directory (checked before anything starts)."""
    p = Path(path)
    if not p.is_dir() or not os.access(p, os.W_OK | os.X_OK):
        raise ConfigError(f"--autopilot-tlog must be an existing writable directory; got {path!r}")
    return p


@dataclass(frozen=True)
class CompanionOptions:
    """How a companion forwards (see the module docstring)."""

    mode: str = "odometry"
    max_age_s: float = 2.0
    jump_gate_m: float = 15.0
    max_speed_mps: float = 12.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"--autopilot-mode must be one of {', '.join(MODES)}; got {self.mode!r}")
        for name in ("max_age_s", "jump_gate_m", "max_speed_mps"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"CompanionOptions.{name} must be a number > 0; got {v!r}")


class Companion:
    """One UAV's companion: gate its uplink entries, forward the good ones to its link."""

    def __init__(
        self, uav: int, link: AutopilotLink, options: CompanionOptions,
        *, datum: tuple[float, float, float] | None = None,
    ) -> None:
        self.uav = uav
        self.link = link
        self.options = options
        self.datum = datum
        self.counts: Counter[str] = Counter()
        self.reset_counter = 0
        self._last: NavFix | None = None
        self._epoch: int | None = None
        self._gated: list[np.ndarray] = []

    def offer(self, fix: NavFix, epoch: int, now_s: float) -> bool:
        """Forward ``fix`` (this UAV's entry of an authenticated uplink) if it passes."""
        c = self.counts
        last = self._last
        if fix.status == NAV_STATUS["lost"] or not np.isfinite(fix.position).all():
            c["lost"] += 1
            return False
        if last is not None and fix.time_s <= last.time_s:
            c["repeated"] += 1
            return False
        if now_s - fix.time_s > self.options.max_age_s:
            c["too_old"] += 1
            return False
        if fix.time_s > now_s + _FUTURE_S:
            c["from_future"] += 1
            return False
        reset = self._epoch is not None and epoch != self._epoch
        if last is not None and not reset:
            dt = fix.time_s - last.time_s
            v = last.velocity if np.isfinite(last.velocity).all() else np.zeros(3)
            d = float(np.linalg.norm(fix.position - (last.position + v * dt)))
            with np.errstate(invalid="ignore"):
                sigma = math.sqrt(max(0.0, float(np.nansum(np.diag(fix.position_cov) + np.diag(last.position_cov)))))
            # what flight could do: any turn at up to max_speed since the last estimate
            if d > self.options.jump_gate_m + 5.0 * sigma + 2.0 * self.options.max_speed_mps * dt:
                self._gated.append(fix.position)
                spread = np.ptp(np.array(self._gated), axis=0).max() if len(self._gated) > 1 else 0.0
                if len(self._gated) < REANCHOR_AFTER or spread > self.options.jump_gate_m + 30.0:
                    c["jumped"] += 1
                    if len(self._gated) >= REANCHOR_AFTER:
                        self._gated = self._gated[1:]
                    return False
                reset = True  # a consistent new place: the frame moved
        self._gated = []
        if reset:
            self.reset_counter += 1
            c["reset"] += 1
        self._epoch = epoch
        fix = NavFix(
            time_s=fix.time_s, position=fix.position, velocity=fix.velocity, position_cov=fix.position_cov,
            velocity_std=fix.velocity_std, status=fix.status, reset_counter=self.reset_counter,
        )
        self.link.send(encode_fix(fix, self.link.mav, mode=self.options.mode, datum=self.datum))
        self._last = fix
        c["forwarded"] += 1
        return True


class Companions:
    """Every UAV's companion in the swarm process, fed the authenticated uplink."""

    def __init__(self, companions: dict[int, Companion]) -> None:
        self.by_uav = companions
        self.received = 0

    @classmethod
    def open(
        cls,
        scenario: Any,
        *,
        autopilots: dict[int, str],
        tlog_dir: str | None,
        options: CompanionOptions,
        sinks: dict[int, Callable[[bytes], None]] | None = None,
    ) -> Companions:
        """Links for the UAVs with ``--autopilot``, with a sink (simulated autopilot), or —
        with ``--autopilot-tlog`` and neither — every UAV, to its ``.tlog`` only."""
        sinks = sinks or {}
        uavs = set(autopilots) | set(sinks)
        if tlog_dir is not None and not uavs:
            uavs = set(range(scenario.size))
        f = scenario.frame
        datum = (f.datum_lat_deg, f.datum_lon_deg, f.datum_alt_m)
        out = {}
        for u in sorted(uavs):
            link = AutopilotLink(
                autopilots.get(u),
                tlog_path=None if tlog_dir is None else Path(tlog_dir) / f"uav-{u}.tlog",
                system_id=u % 255 + 1,  # the vehicle's system id; ids in the swarm may exceed 255
                sink=sinks.get(u),
            )
            out[u] = Companion(u, link, options, datum=datum)
        return cls(out)

    def handle(self, nav: NavEstimate, now_s: float) -> int:
        """Offer each of ``nav``'s entries to its UAV's companion; return how many were forwarded."""
        self.received += 1
        sent = 0
        for k, uav in enumerate(nav.ids.tolist()):
            comp = self.by_uav.get(uav)
            if comp is None:
                continue
            fix = NavFix(
                time_s=nav.time_s, position=nav.positions[k], velocity=nav.velocities[k],
                position_cov=nav.position_cov[k], velocity_std=float(nav.velocity_std[k]), status=int(nav.status[k]),
            )
            sent += comp.offer(fix, nav.epoch, now_s)
        return sent

    def counts(self) -> dict[str, int]:
        total: Counter[str] = Counter()
        for c in self.by_uav.values():
            total.update(c.counts)
        return dict(total)

    def close(self) -> None:
        for c in self.by_uav.values():
            c.link.close()


class SharedTime:
    """Each UAV's share of the swarm's time base, from ``SWARM_CLOCK_ESTIMATE`` (module docstring).

    Parameters
    ----------
    uavs : int
        UAVs 0 .. uavs-1 (the estimate's beacons are not kept).
    """

    def __init__(self, uavs: int) -> None:
        self.uavs = int(uavs)
        self.latest: dict[int, tuple[float, float, float]] = {}  # uav -> (time_s, offset_s, skew)
        self.errors: dict[int, dict[int, float]] = {}  # round -> uav -> shared time − true time [s]
        self.received = 0

    def shared_time(self, uav: int, local_s: float) -> float:
        """UAV ``uav``'s shared time when its own clock reads ``local_s``: with the estimate
        θ(t) = offset + skew·(t − t0), local = t + θ(t) solved for t."""
        t0, off, skew = self.latest[uav]
        return (local_s - off + skew * t0) / (1.0 + skew)

    def take(self, est: ClockEstimate, now_s: float, true_offsets_s: np.ndarray | None = None) -> None:
        """Keep ``est``'s entries (newer than the ones held); with the nodes' true offsets at
        ``now_s`` (simulation), score each UAV's shared time then."""
        self.received += 1
        for k, uav in enumerate(est.ids.tolist()):
            if uav >= self.uavs or (uav in self.latest and self.latest[uav][0] > est.time_s):
                continue
            self.latest[uav] = (est.time_s, float(est.offsets_s[k]), float(est.skews[k]))
            if true_offsets_s is not None and uav < len(true_offsets_s):
                local = now_s + float(true_offsets_s[uav])
                self.errors.setdefault(est.round, {})[uav] = self.shared_time(uav, local) - now_s

    def report(self, *, at_round: int = 10) -> dict[str, Any]:
        """Per round the gauge-free RMS of the UAVs' shared-time errors [ns]; their median,
        the ``at_round``-th round's and the last's."""
        rms = []
        for r in sorted(self.errors):
            e = np.array(list(self.errors[r].values()))
            if e.size >= 2:
                rms.append((r, float(np.sqrt(np.mean((e - e.mean()) ** 2))) * 1e9, e.size))
        out: dict[str, Any] = {"estimates_received": self.received, "uavs": len(self.latest), "rounds_scored": len(rms)}
        if rms:
            out |= {
                "error_median_ns": float(np.median([x for _, x, _ in rms])),
                f"error_round{at_round}_ns": rms[at_round - 1][1] if len(rms) >= at_round else math.nan,
                "error_last_ns": rms[-1][1],
                "per_round": [{"round": r, "error_ns": x, "uavs": n} for r, x, n in rms],
            }
        return out


class ClosedLoop:
    """The swarm process's side of the loop: uplink → companions → (simulated) autopilots.

    ``flight`` (a :class:`scenarios.autopilot.FlightSim`) runs when the scenario is anchored:
    every UAV has a simulated autopilot fed, through an in-process sink, the very ODOMETRY
    bytes its companion sends. The scenario's ``[autopilot]`` uplink loss and station death
    are applied to the authenticated uplink before the companions see it.
    """

    def __init__(self, scenario: Any, flight: Any, companions: Companions | None, *, summary: str | None) -> None:
        from mavlink_bridge.autopilot import AutopilotDecoder

        self.scenario = scenario
        self.flight = flight
        self.companions = companions
        self.summary_path = summary
        a = scenario.autopilot
        self.loss = a.uplink_loss
        self.dies_at = a.station_dies_at_s if a.station_dies_at_s >= 0 else math.inf
        self._rng = scenario.rng("uplink")
        self._decoders: dict[int, AutopilotDecoder] = {}
        self.uplink: Counter[str] = Counter()
        self.ages_s: list[float] = []  # uplink latency: arrival on the swarm clock − estimate time
        self.last_uplink_s: float | None = None
        self.shared_time = SharedTime(scenario.size)

    def sink(self, uav: int) -> Callable[[bytes], None]:
        """The simulated autopilot's serial port: bytes → decoded ODOMETRY → its filter."""
        from mavlink_bridge.autopilot import AutopilotDecoder

        dec = self._decoders.setdefault(uav, AutopilotDecoder())

        def take(data: bytes) -> None:
            for fix in dec.feed(data):
                self.flight.fuse(uav, fix.time_s, fix.position, fix.position_cov)

        return take

    def on_uplink(self, msg: NavEstimate, now_s: float) -> None:
        self.uplink["received"] += 1
        if now_s >= self.dies_at:
            self.uplink["after_station_death"] += 1
            return
        self.ages_s.append(now_s - msg.time_s)
        self.last_uplink_s = now_s
        if self.loss > 0 and self._rng.random() < self.loss:
            self.uplink["lost"] += 1
            return
        if self.flight is not None:
            self.flight.advance(now_s)
        if self.companions is not None:
            self.companions.handle(msg, now_s)

    def on_clock(self, msg: ClockEstimate, now_s: float, true_offsets_s: np.ndarray | None = None) -> None:
        """An authenticated ``SWARM_CLOCK_ESTIMATE`` at swarm time ``now_s`` (and, in simulation,
        every node's true clock offset then): each UAV's shared time (:class:`SharedTime`)."""
        self.uplink["clock_received"] += 1
        if now_s >= self.dies_at:
            return
        self.shared_time.take(msg, now_s, true_offsets_s)

    def report(self, node: Any, link: Any = None) -> dict[str, Any]:
        """Onboard and flight errors over the run, the shared time, and what the companions did."""
        out: dict[str, Any] = {"uplink": dict(self.uplink)}
        if self.shared_time.received:
            out["shared_time"] = self.shared_time.report()
        if link is not None:
            out["link"] = {k: getattr(link, k) for k in ("accepted", "bad_signature", "replayed", "unsigned", "stale", "invalid")}
        if self.ages_s:
            out["uplink_age_median_s"] = float(np.median(self.ages_s))
            out["uplink_age_max_s"] = float(np.max(self.ages_s))
        if self.companions is not None:
            out["companions"] = self.companions.counts()
        if node is None or not node.flight_log:
            return out
        onboard = np.array([e for _, _, e, _ in node.flight_log])  # (rounds, L)
        flight = np.array([f for _, _, _, f in node.flight_log])
        steady = slice(3, None) if len(onboard) > 6 else slice(None)
        out |= {
            "guidance": self.flight.guidance,
            "rounds": len(onboard),
            "onboard_error_median_m": float(np.median(onboard[steady])),
            "onboard_error_p95_m": float(np.percentile(onboard[steady], 95)),
            "onboard_error_max_m": float(onboard.max()),
            "flight_error_median_m": float(np.median(flight[steady])),
            "flight_error_p95_m": float(np.percentile(flight[steady], 95)),
            "flight_error_max_m": float(flight.max()),
            "uavs_lost": int((onboard > 10.0).any(axis=0).sum()),
            "onboard_error_last_m": float(np.median(onboard[-1])),
            "per_round": [
                {"round": r, "t_s": t, "onboard_median_m": float(np.median(e)), "flight_median_m": float(np.median(f))}
                for r, t, e, f in node.flight_log
            ],
        }
        end = node.flight_log[-1][1]
        heard = self.last_uplink_s
        if heard is None or end - heard > 2.0 * self.scenario.rounds.period_s:
            since = 0.0 if heard is None else heard
            out["coasting"] = (
                f"no uplink since t = {since:.1f} s: the autopilots coasted on the IMU for the last "
                f"{end - since:.1f} s (onboard error then {out['onboard_error_last_m']:.3f} m, median)"
            )
        return out

    def finish(self, node: Any, link: Any = None) -> None:
        import json

        if self.companions is not None:
            self.companions.close()
        rep = self.report(node, link)
        if "rounds" in rep:
            print(
                f"flight ({rep['guidance']} guidance, {rep['rounds']} rounds, after round 3): onboard error "
                f"median {rep['onboard_error_median_m']:.3f} m, p95 {rep['onboard_error_p95_m']:.3f} m, max "
                f"{rep['onboard_error_max_m']:.3f} m; flight error median {rep['flight_error_median_m']:.3f} m, "
                f"p95 {rep['flight_error_p95_m']:.3f} m, max {rep['flight_error_max_m']:.3f} m; UAVs lost "
                f"(onboard error > 10 m): {rep['uavs_lost']}",
                flush=True,
            )
        if self.uplink or self.companions is not None:
            age = (
                f"; estimate age on arrival median {rep['uplink_age_median_s']:.3f} s, max {rep['uplink_age_max_s']:.3f} s"
                if self.ages_s else ""
            )
            print(f"uplink: {dict(self.uplink)}{age}; companions: {rep.get('companions', {})}", flush=True)
        if "coasting" in rep:
            print(f"status: {rep['coasting']}", flush=True)
        shared = rep.get("shared_time", {})
        if shared.get("rounds_scored"):
            print(
                f"shared time (SWARM_CLOCK_ESTIMATE, {shared['rounds_scored']} rounds, {shared['uavs']} UAVs): "
                f"gauge-free RMS error between the UAVs' clocks median {shared['error_median_ns']:.3f} ns, "
                f"round 10 {shared['error_round10_ns']:.3f} ns, last {shared['error_last_ns']:.3f} ns",
                flush=True,
            )
        if self.summary_path:
            Path(self.summary_path).write_text(json.dumps(rep, indent=1))


def open_loop(scenario: Any, opts: Any, *, authenticated: bool) -> ClosedLoop:
    """Check the swarm's ``--autopilot*`` options and open its side of the loop (before anything runs).

    Companions forward only authenticated estimates: real ``--autopilot`` links need the
    swarm's endpoint to verify the station's signature (a key file or a key store).
    """
    autopilots = dict(parse_autopilot(t, scenario.size) for t in opts.autopilots)
    tlog_dir = str(check_tlog_dir(opts.autopilot_tlog)) if opts.autopilot_tlog else None
    if opts.flight_summary and not Path(opts.flight_summary).resolve().parent.is_dir():
        raise ConfigError(f"--flight-summary must be in an existing directory; got {opts.flight_summary!r}")
    options = CompanionOptions(
        mode=opts.autopilot_mode, max_age_s=scenario.autopilot.max_age_s, jump_gate_m=scenario.autopilot.jump_gate_m,
        max_speed_mps=scenario.tracking.max_speed_mps,
    )
    if (autopilots or tlog_dir) and not authenticated:
        raise ConfigError(
            "--autopilot/--autopilot-tlog need --key-file or --key-store: a UAV forwards only signed estimates; got neither"
        )
    flight = None
    if scenario.anchors_model() is not None:
        from scenarios.autopilot import FlightSim

        flight = FlightSim(scenario)
    loop = ClosedLoop(scenario, flight, None, summary=opts.flight_summary)
    sinks = {}
    if flight is not None and authenticated and opts.autopilot_mode == "odometry":
        sinks = {u: loop.sink(u) for u in range(scenario.size)}
    if autopilots or tlog_dir or sinks:
        loop.companions = Companions.open(scenario, autopilots=autopilots, tlog_dir=tlog_dir, options=options, sinks=sinks)
    return loop
