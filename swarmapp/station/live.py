"""The station's live loop: receive rounds over UDP and hand them to the processor.

``swarmloc ground-station`` stops on SIGINT/SIGTERM, after ``rounds`` rounds, when the
swarm announces the end of its run (a HEARTBEAT with ``MAV_STATE_POWEROFF``), or, with
``exit_on_silence_s``, when a swarm that was heard goes silent that long: it reports it
and exits cleanly. A link busy with rejected traffic is not silent (a flood must not make
the station give up its swarm), so silence counts from the last datagram of any kind.
With ``poll`` the station drives the swarm with ``SWARM_POLL`` (one round at a time,
re-polled after the assembly timeout); otherwise the swarm free-runs.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mavlink_bridge import messages
from mavlink_bridge.assembler import AssembledRound, RoundAssembler
from mavlink_bridge.messages import MAV_STATE_ACTIVE, MAV_STATE_POWEROFF
from swarmapp.lifecycle import stop_on_signals
from swarmapp.station.outputs import ViewerOptions, check_writable, load_key, open_recorder
from swarmapp.station.processor import RoundProcessor, max_uavs
from swarmloc.errors import ConfigError
from swarmloc.validate import check_int, check_real

__all__ = ["RECV_WAIT_S", "ServeOptions", "StationOptions", "rss_mb", "run_station", "serve"]

log = logging.getLogger(__name__)

GROUND_STATION_SYSID = 255
GROUND_STATION_COMPID = 190  # MAV_COMP_ID_MISSIONPLANNER: a GCS


@dataclass(frozen=True)
class StationOptions:
    """``swarmloc ground-station``: where to listen, what to write, when to stop."""

    listen: str = "udpin:127.0.0.1:14550"
    key_file: str | None = None
    key_store: str | None = None
    scenario: str | None = None
    rounds: int | None = None
    summary: str | None = None
    tlog: str | None = None
    exit_on_silence_s: float | None = None
    poll: bool = False
    insecure: bool = False
    viewer: ViewerOptions = field(default_factory=ViewerOptions)

    def __post_init__(self) -> None:
        if self.insecure and (self.key_file or self.key_store):
            raise ConfigError("--insecure means no key; got it together with --key-file/--key-store")
        if self.key_file and self.key_store:
            raise ConfigError("give --key-file (one shared key) or --key-store (a key per UAV), not both")
        if self.rounds is not None:
            check_int("--rounds", self.rounds, lo=1)
        if self.exit_on_silence_s is not None:
            check_real("--exit-on-silence", self.exit_on_silence_s, lo=0, lo_open=True)


RECV_WAIT_S = 0.05
"""The live loop's longest wait for packets (heartbeats, polls and timeouts in between)."""


@dataclass
class ServeOptions:
    """Run control of :func:`serve` (see the module docstring)."""

    max_rounds: int | None = None
    exit_on_silence_s: float | None = None
    heartbeat_period_s: float = 1.0
    poll_first_round: int = 0
    poll_message: Callable[[int], messages.Poll] | None = None
    ready: Callable[[tuple[str, int]], None] | None = None
    on_tick: Callable[[], None] | None = None
    """Called once per loop turn, between batches (the key store's rotation check)."""
    link_rate_bps: float | None = None
    """The scenario's link rate: each round's received bytes as airtime (None: not accounted)."""
    datagram_overhead_bytes: int = 0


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

    first: list[float] = []  # (wall, sim time) of the first round processed

    def beat() -> None:
        nonlocal last_heartbeat
        t = time.monotonic()
        if t - last_heartbeat >= options.heartbeat_period_s:
            endpoint.heartbeat(system_status=MAV_STATE_ACTIVE)
            last_heartbeat = t

    def handle(rounds: list[AssembledRound]) -> None:
        nonlocal done, next_poll_round, poll_sent_at
        for rnd in rounds:
            out = processor.process(rnd, link_stats=endpoint.stats.as_dict(), now_s=now)
            if options.poll_message is not None:
                # polled rounds come back to back: the score's bound (at nice +19) would
                # never run; the next poll waits for it (sim-only scoring, not the round)
                processor.wait_for_score()
            _account(out, endpoint, options, processor.period_s, first)
            done += 1
            if rnd.round >= next_poll_round:
                next_poll_round = rnd.round + 1
                poll_sent_at = -math.inf
            # between rounds too: a station working through a backlog is busy, not silent
            # (the swarm stops when it hears nothing for its peer timeout)
            beat()

    while not stop.is_set():
        now = time.monotonic()
        if options.on_tick is not None:
            options.on_tick()
        beat()
        if (
            options.poll_message is not None
            and endpoint.peer is not None
            and now - poll_sent_at >= assembler.timeout_s
        ):
            endpoint.send(options.poll_message(next_poll_round))
            poll_sent_at = now
        datagrams = endpoint.stats.datagrams
        msgs = endpoint.recv_many(RECV_WAIT_S)
        now = time.monotonic()
        if last_heard is not None and endpoint.stats.datagrams > datagrams:
            last_heard = now
        finished = False
        for msg in msgs:
            last_heard = now
            if isinstance(msg, messages.Heartbeat):
                if msg.system_status == MAV_STATE_POWEROFF:
                    finished = True
                continue
            if isinstance(msg, messages.Poll):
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


def _account(out: Any, endpoint: Any, options: ServeOptions, period_s: float, first: list[float]) -> None:
    """A processed round's link bytes and airtime, how far behind schedule it was, the station's RSS."""
    if options.link_rate_bps is not None and hasattr(endpoint, "take_round_bytes"):
        out.account_link(
            *endpoint.take_round_bytes(out.round), rate_bps=options.link_rate_bps,
            overhead_bytes=options.datagram_overhead_bytes, period_s=period_s,
        )
    wall = time.monotonic()
    if not first:
        first.extend((wall, out.sim_time_s))
    out.lag_s = (wall - first[0]) - (out.sim_time_s - first[1])
    out.rss_mb = rss_mb()


def rss_mb() -> float:
    """This process's resident memory in MB (``/proc/self/statm``; NaN where there is none)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * _PAGE / 1e6
    except (OSError, ValueError, IndexError):
        return math.nan


_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def _warm_up() -> None:
    """Import and run the localizer once, so the first real round is not charged for it."""
    from localization import localize
    from localization.synthetic import noisy_ranges, random_swarm

    rng = np.random.default_rng(0)
    localize(noisy_ranges(random_swarm(12, rng=rng), sigma_m=1.0, retention=1.0, rng=rng))


def _poll_factory(scenario: Any) -> Callable[[int], messages.Poll]:
    """``SWARM_POLL`` for a round, carrying the OTFS parameters the scenario puts in force."""
    o = scenario.otfs

    def make(round_idx: int) -> messages.Poll:
        return messages.Poll(
            round=round_idx, num_uavs=scenario.size, schedule_seed=round_idx, M=o.M, N=o.N,
            delta_f_hz=o.delta_f_hz, carrier_hz=o.carrier_hz, pilot_snr_db=o.pilot_snr_db,
            data_to_pilot_db=o.data_to_pilot_db,
        )

    return make


def check_exposure(listen: str, *, signed: bool, insecure: bool) -> str | None:
    """Refuse an unsigned station off loopback unless ``insecure``; return the warning to repeat.

    Unsigned, anyone who can reach the port can feed the map (PX4's "no key, accept
    everything" gap); on loopback only this machine can.
    """
    from mavlink_bridge.endpoint import is_loopback

    if signed or is_loopback(listen):
        return None
    if not insecure:
        raise ConfigError(
            f"--listen {listen} is not a loopback address and no key was given: anyone who reaches it "
            "could feed the map. Make keys with `swarmloc keygen --swarm SCENARIO DIR` (then --key-store "
            "DIR/keys.json) or `swarmloc keygen FILE` (then --key-file FILE), or pass --insecure"
        )
    return f"INSECURE: listening on {listen} without a key (--insecure): unsigned packets from anyone are accepted"


def _key_rotation(path: str, store: Any, endpoint: Any, processor: RoundProcessor) -> Callable[[], None]:
    """A check, every loop turn (a stat), of whether the key store was rotated (mavlink_bridge.keystore).

    A new generation is verified from then on; the previous one stays valid until the
    swarm's first packet under a changed key (its next round) or ``PREVIOUS_KEYS_S``.
    A store that changed but cannot be used keeps the keys in use, and says so once.
    """
    from mavlink_bridge.keystore import StoreWatcher

    watcher = StoreWatcher(path, store)

    def tick() -> None:
        try:
            new = watcher.poll()
        except ConfigError as exc:
            processor.event(processor._last_round or 0, f"key rotation refused: {exc}")
            return
        if new is None:
            return
        sign, verify = new.station_rings()
        changed = endpoint.decoder.rotate(verify)
        endpoint.encoder.set_keys(sign)
        processor.summary.security["key_generation"] = new.generation
        text = f"keys rotated to generation {new.generation} ({changed} keys changed)"
        print(text, flush=True)
        processor.event(processor._last_round or 0, text, level="info")

    return tick


def run_station(opts: StationOptions) -> int:
    """``swarmloc ground-station``: run until stopped; exit 0 on a clean stop."""
    from mavlink_bridge.endpoint import MavlinkEndpoint
    from scenarios.model import load_scenario

    scenario = load_scenario(opts.scenario)
    key = load_key(opts.key_file)
    store = None
    sign = verify = None
    if opts.key_store:
        from mavlink_bridge.keystore import KeyStore

        store = KeyStore.load(opts.key_store)
        sign, verify = store.station_rings()
    insecure = check_exposure(opts.listen, signed=key is not None or store is not None, insecure=opts.insecure)
    for option, path in (("rrd", opts.viewer.rrd), ("tlog", opts.tlog), ("summary", opts.summary)):
        if path:
            check_writable(path, what=f"--{option}")
    _warm_up()
    stop = threading.Event()
    stop_on_signals(stop)
    endpoint = MavlinkEndpoint(
        opts.listen,
        key=key,
        sign_keys=sign,
        verify_keys=verify,
        require_signing=key is not None or store is not None,
        system_id=GROUND_STATION_SYSID,
        component_id=GROUND_STATION_COMPID,
        tlog_path=opts.tlog,
        tlog_sent=True,  # both directions: what the swarm sent and the uplink
    )
    recorder = None
    processor: RoundProcessor | None = None
    reason = "error"

    def write_summary() -> None:
        processor.finish()  # a score still being computed beside the station fills its round
        processor.summary.link = endpoint.stats.as_dict()
        processor.summary.stop_reason = reason
        if opts.summary:
            processor.summary.write(opts.summary)

    try:
        recorder = open_recorder(opts.viewer, scenario)
        processor = RoundProcessor(
            scenario,
            recorder=recorder,
            on_outcome=lambda o: print(o.progress_line(), flush=True),
            on_uplink=endpoint.send_many,
        )
        processor.summary.rrd_path = opts.viewer.rrd
        processor.summary.tlog_path = opts.tlog
        processor.summary.security = {
            "signing": "per-UAV keys" if store else "shared key" if key is not None else "off",
            "key_generation": store.generation if store else None, "insecure": insecure is not None,
        }
        if insecure:
            print(insecure, flush=True)
            processor.event(0, insecure)  # into the summary and the recording
        assembler = RoundAssembler(timeout_s=scenario.network.assembly_timeout_s, max_uavs=max_uavs(scenario))
        options = ServeOptions(
            max_rounds=opts.rounds,
            exit_on_silence_s=opts.exit_on_silence_s,
            poll_message=_poll_factory(scenario) if opts.poll else None,
            ready=lambda addr: print(f"listening udp {addr[0]}:{addr[1]}", flush=True),
            on_tick=_key_rotation(opts.key_store, store, endpoint, processor) if store else None,
            link_rate_bps=scenario.network.link_rate_bps,
            datagram_overhead_bytes=scenario.network.datagram_overhead_bytes,
        )
        processor.summary.network = {
            "link_rate_bps": scenario.network.link_rate_bps,
            "datagram_overhead_bytes": scenario.network.datagram_overhead_bytes,
            "period_s": scenario.rounds.period_s,
        }
        reason = serve(endpoint, assembler, processor, options=options, stop=stop)
        processor.summary.assembler = {
            "rejected": dict(assembler.rejected),
            "duplicates": assembler.duplicates,
            "rounds_completed": assembler.rounds_completed,
            "rounds_superseded": assembler.rounds_superseded,
            "rounds_timed_out": assembler.rounds_timed_out,
        }
        if opts.viewer.serve and not stop.is_set():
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
    if insecure:
        print(insecure, flush=True)
    return 0
