"""Replay of a recorded ``.tlog`` through the live decoder, assembler and processor."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mavlink_bridge import messages
from mavlink_bridge.assembler import AssembledRound, RoundAssembler
from mavlink_bridge.framing import PacketDecoder
from mavlink_bridge.tlog import TlogReplay, check_usable
from swarmapp.station.live import RECV_WAIT_S
from swarmapp.station.outputs import ViewerOptions, check_writable, load_key, open_recorder
from swarmapp.station.processor import RoundOutcome, RoundProcessor, StationSummary, max_uavs
from swarmloc.errors import ConfigError

__all__ = ["ReplayOptions", "replay", "run_replay"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplayOptions:
    """``swarmloc replay``: the log, and where the run's key and scenario are if not beside it."""

    tlog: str
    scenario: str | None = None
    key_file: str | None = None
    key_store: str | None = None
    summary: str | None = None
    viewer: ViewerOptions = field(default_factory=ViewerOptions)


def replay(
    tlog_path: str | Path,
    scenario: Any,
    *,
    key: bytes | None = None,
    keys: Any = None,
    recorder: Any | None = None,
    on_outcome: Callable[[RoundOutcome], None] | None = None,
) -> StationSummary:
    """Re-run the station on a recorded ``.tlog``: same decoder, assembler and processor.

    The assembler's clock is the record timestamps (one per received batch), and
    the live loop is followed: a batch is added, then the assembler polled; before
    each batch it is polled as the live loop did while waiting (up to
    ``RECV_WAIT_S`` earlier). Timeouts so replay as they happened live, to within
    that wait.
    """
    source = TlogReplay(tlog_path, key=key, keys=keys)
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
            handle(assembler.poll(ts_us / 1e6 - RECV_WAIT_S), ts_us / 1e6 - RECV_WAIT_S)
            batch_ts = ts_us
        if not isinstance(msg, messages.Heartbeat | messages.Poll):
            handle(assembler.add(msg, ts_us / 1e6), ts_us / 1e6)
    if batch_ts is not None:
        handle(assembler.poll(batch_ts / 1e6), batch_ts / 1e6)
    handle(assembler.flush(), None)
    processor.finish()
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


def run_replay(opts: ReplayOptions) -> int:
    """``swarmloc replay FILE.tlog``: the run's ``.key`` and ``.toml`` beside it are used by default."""
    from scenarios.model import load_scenario

    path = Path(opts.tlog)
    if not path.is_file():
        raise ConfigError(f"replay: FILE.tlog must be an existing file; got {str(path)!r}")
    for option, out in (("rrd", opts.viewer.rrd), ("summary", opts.summary)):
        if out:
            check_writable(out, what=f"--{option}")
    key_file, key_store = opts.key_file, opts.key_store
    if key_file and key_store:
        raise ConfigError("replay: give --key-file (one shared key) or --key-store (a key per UAV), not both")
    beside = path.with_suffix(".keys.json")
    if key_file is None and key_store is None and beside.is_file():
        key_store = str(beside)
        log.info("replay: using the run's key store %s", key_store)
    if key_file is None and key_store is None and path.with_suffix(".key").is_file():
        key_file = str(path.with_suffix(".key"))
        log.info("replay: using the run's signing key %s", key_file)
    scenario_file = opts.scenario
    if scenario_file is None and path.with_suffix(".toml").is_file():
        scenario_file = str(path.with_suffix(".toml"))
        log.info("replay: using the run's scenario %s", scenario_file)
    scenario = load_scenario(scenario_file)
    key = load_key(key_file)
    keys = None
    if key_store:
        from mavlink_bridge.keystore import KeyStore

        keys = KeyStore.load(key_store).station_rings()[1]
    # Garbage is an error, not "replayed 0 rounds": before any output is opened.
    try:
        check_usable(path, PacketDecoder(key=key, keys=keys, check_freshness=False))
    except ConfigError as exc:
        raise ConfigError(f"replay: {exc}") from None
    recorder = open_recorder(opts.viewer, scenario)
    try:
        summary = replay(
            path,
            scenario,
            key=key,
            keys=keys,
            recorder=recorder,
            on_outcome=lambda o: print(o.progress_line(), flush=True),
        )
    finally:
        if recorder is not None:
            recorder.close()
    summary.rrd_path = opts.viewer.rrd
    if opts.summary:
        summary.write(opts.summary)
    print(f"replayed {len(summary.rounds)} rounds from {path}", flush=True)
    return 0
