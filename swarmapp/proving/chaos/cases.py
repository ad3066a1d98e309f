"""The campaign's cases: what each injects, how it runs, what it must achieve."""

from __future__ import annotations

import json
import logging
import math
import signal
import subprocess
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mavlink_bridge import codec, messages
from swarmapp.proving.chaos.harness import (
    CASE_SLACK_S,
    Run,
    Station,
    cli_command,
    cli_once,
    rss_kb,
    udp_drops,
)
from swarmapp.proving.chaos.hostile import Hostile, expected_link_counts, send_all
from swarmapp.proving.chaos.peers import PEER_KINDS, run_peer_case
from swarmapp.proving.chaos.proxy import FaultProxy, ProxyFaults
from swarmapp.proving.chaos.scoring import (
    CaseResult,
    Family,
    check_log_not_spammed,
    check_order,
    check_processes,
    collect_rejections,
    expect_one_line_error,
    first_round_after,
    has_map,
    rounds_by_number,
    rounds_heard,
    same_as_clean,
    score_rounds,
)
from swarmapp.proving.chaos.uplink import uplink_cases
from swarmloc.errors import ConfigError

log = logging.getLogger(__name__)


FLOOD_DATAGRAMS = 100_000


FLOOD_RSS_LIMIT_MB = 50.0


LOSS_TARGET = 0.30
"""At this random loss the station must map >= 95 % of rounds at <= 2x the clean RMSE."""


@dataclass(frozen=True)
class Case:
    """One case: a name, a description and how to run it."""

    name: str
    injected: str
    run: Callable[[Case, Family, Path], CaseResult]
    changes: dict[str, Any] = field(default_factory=dict)
    proxy: ProxyFaults | None = None
    swarm_args: tuple[str, ...] = ()
    kind: str = ""  # the hostile input to send, or the bad file's variant
    targets: tuple[str, ...] = ()


def _scenario(case: Case, family: Family) -> Any:
    return family.scenario.updated(case.changes) if case.changes else family.scenario


def _run_time_s(scenario: Any) -> float:
    return scenario.rounds.count * scenario.rounds.period_s


def _run_plain(case: Case, family: Family, root: Path) -> CaseResult:
    """Station, optional proxy, swarm; optional hostile input once a few rounds are done."""
    t0 = time.monotonic()
    scenario = _scenario(case, family)
    res = CaseResult(case.name, case.injected)
    run = Run(root, case.name, scenario, silence_s=family.silence_s)
    rng = np.random.default_rng(zlib.crc32(case.name.encode()))
    try:
        st = run.station()
        port = st.port
        if case.proxy is not None:
            run.proxy = FaultProxy(st.port, case.proxy, rng=rng, capture=40).start()
            port = run.proxy.port
        swarm = run.swarm(port, *case.swarm_args)
        injected: dict[str, Any] = {}
        if case.kind:
            if not st.wait_round(family.hostile_after_round, 60 + _run_time_s(scenario)):
                res.notes = "station never reached the injection round; "
            injected = _inject(case.kind, run, st, family)
            res.notes += injected.get("note", "")
            res.expected = dict(injected.get("expect", {}))
            res.measured.update(injected.get("measured", {}))
        deadline = _run_time_s(scenario) + CASE_SLACK_S
        swarm_ok, _ = run.wait_swarm(swarm, deadline)
        station_ok = st.wait(family.silence_s + 60)
    finally:
        run.kill_all()
    summary = st.summary()
    check_processes(res, run, swarm_ok=[swarm_ok], station_ok=[station_ok])
    rounds = rounds_by_number(summary)
    score_rounds(res, family, rounds, genuine=range(scenario.rounds.count), heard=rounds_heard(st.tlog, run.key))
    res.rejected = collect_rejections([summary])
    if run.proxy is not None:
        c = run.proxy.counts
        res.notes += f"proxy: {c['received']} datagrams in, {c['dropped']} dropped"
        res.notes += f", {c['reordered']} reordered, {c['duplicated']} duplicated"
    check_log_not_spammed(res)
    check_order(res, summary, scenario.rounds.count)
    res.check(summary is not None, "station wrote its summary")
    _case_targets(case, res, rounds, summary, injected, run)
    res.seconds = time.monotonic() - t0
    return res


def _case_targets(
    case: Case, res: CaseResult, rounds: dict[int, dict[str, Any]], summary: dict[str, Any] | None,
    injected: dict[str, Any], run: Run,
) -> None:
    sent = max(res.rounds_sent, 1)
    for target in case.targets:
        if target == "all-rounds":
            res.check(not res.lost, "every round heard is reported")
        elif target == "map-95":
            res.check(res.rounds_ok >= 0.95 * sent, f"map in >= 95 % of rounds ({res.rounds_ok}/{sent})")
        elif target == "rmse-2x":
            res.check(res.rmse_ratio <= 2.0, f"RMSE <= 2x clean ({res.rmse_ratio:.2f})")
        elif target == "identical":
            res.check(same_as_clean(rounds, run), "genuine rounds identical to the clean run")
        elif target == "counts":
            for kind, want in injected.get("expect", {}).items():
                got = res.rejected.get(kind, 0)
                res.check(got == want, f"{kind}: {got} counted, {want} injected")
            for kind, lo in injected.get("expect_min", {}).items():
                got = res.rejected.get(kind, 0)
                res.check(got >= lo, f"{kind}: {got} counted, >= {lo} expected")
        elif target == "flood":
            res.check(injected.get("rss_growth_mb", math.inf) <= FLOOD_RSS_LIMIT_MB,
                      f"RSS growth <= {FLOOD_RSS_LIMIT_MB:g} MB")
            after = first_round_after(run.stations[0].tlog, run.key, injected.get("flood_end_unix_s", math.inf))
            res.check(after is not None and after in rounds and has_map(rounds[after]),
                      f"the first round after the flood (round {after}) is localized")
        elif target == "silent-ok":
            res.check(res.rounds_ok == res.rounds_out == res.rounds_sent, "every round localized")


def _inject(kind: str, run: Run, st: Station, family: Family) -> dict[str, Any]:
    """Send one kind of hostile input to the station; return what to expect of it."""
    rng = np.random.default_rng(7)
    h = Hostile(run.key, run.scenario.size, rng=rng)
    current = max(st.rounds_printed(), default=0)
    bogus = current + 200  # a round number the swarm never reaches in this run
    n = 200
    # The assembler's share: ids >= max_uavs (3 in bad_ids, the 65535-UAV round end
    # in absurd), round numbers beyond the jump limit (2) or already done (1).
    asm = {
        "ids": {"asm.uav_id_out_of_range": 3},
        "absurd": {"asm.uav_id_out_of_range": 1},
        "rounds": {"asm.round_too_far_ahead": 2, "asm.round_already_done": 1},
    }
    signed = {
        "ids": lambda: [d for _, d in h.bad_ids(bogus)],
        "absurd": lambda: [d for _, d in h.absurd(bogus + 1)],
        "rounds": lambda: [d for _, d in h.odd_rounds(current)],
    }
    unsigned = {
        "random": lambda: h.random(n),
        "truncated": lambda: h.truncated(n, bogus),
        "bitflip": lambda: h.bitflipped(n, bogus),
        "unsigned": lambda: h.unsigned(n, bogus),
        "forged": lambda: h.forged(n, bogus),
    }
    if kind in (*signed, *unsigned, "mix"):
        kinds = [*unsigned, *signed] if kind == "mix" else [kind]
        datagrams = [d for k in kinds for d in (signed.get(k) or unsigned[k])()]
        # A fresh decoder with the key counts them as the station must (the hostile
        # stream's system id is the campaign's own, so the station has no history of it).
        expect = expected_link_counts(datagrams, run.key)
        send_all(datagrams, st.port)
        expect_min: dict[str, int] = {}
        for k in kinds:
            for name, v in asm.get(k, {}).items():
                expect_min[name] = expect_min.get(name, 0) + v
        return {"expect": expect, "expect_min": expect_min}
    if kind == "absurd-range":
        # Legal on the wire (<= 1000 km) but absurd: one link of a genuine round to come.
        frame = h.signed.frame(codec.ID_RANGE_REPORT, h.report(current + 2, 0, [1], [10**9]))
        send_all([frame], st.port)
        return {"expect": {}, "note": f"one 1e6-m link in round {current + 2}; "}
    if kind == "replayed":
        assert run.proxy is not None
        captured = list(run.proxy.captured)
        from mavlink_bridge.framing import PacketDecoder

        packets = len(PacketDecoder(key=run.key).feed_many(captured))
        send_all(captured, st.port)
        return {"expect": {"replayed": packets, "datagrams_rejected": len(captured)}}
    if kind == "flood":
        return _flood(h, st)
    raise ConfigError(f"chaos: unknown hostile kind {kind!r}")


def _flood(h: Hostile, st: Station) -> dict[str, Any]:
    """100 000 garbage datagrams as fast as one socket sends them; RSS sampled meanwhile."""
    pid = st.proc.pid
    before = rss_kb(pid) or 0
    peak = [before]
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            rss = rss_kb(pid)
            if rss:
                peak[0] = max(peak[0], rss)
            time.sleep(0.02)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    drops0 = udp_drops(st.port) or 0
    pool = [*h.random(900), *h.truncated(50, 10**5), *h.bitflipped(50, 10**5)]
    t0 = time.monotonic()
    sent = send_all((pool[i % len(pool)] for i in range(FLOOD_DATAGRAMS)), st.port)
    send_s = time.monotonic() - t0
    flood_end = time.time()
    drops = (udp_drops(st.port) or 0) - drops0
    last = max(st.rounds_printed(), default=-1)
    st.wait_round(last + 3, 30)  # processing resumes: rounds after the flood
    done.set()
    sampler.join()
    drops = max(drops, (udp_drops(st.port) or 0) - drops0)
    growth_mb = (peak[0] - before) / 1024
    return {
        "rss_growth_mb": growth_mb,
        "flood_end_unix_s": flood_end,
        "measured": {"rss_before_mb": before / 1024, "rss_peak_mb": peak[0] / 1024, "rss_growth_mb": growth_mb,
                     "flood_sent": sent, "kernel_drops": drops, "send_s": send_s},
        "note": f"flood {sent} datagrams in {send_s:.1f} s; kernel dropped {drops}; "
                f"RSS {before / 1024:.0f} MB → peak {peak[0] / 1024:.0f} MB (+{growth_mb:.1f} MB)",
        # Every flood datagram the kernel delivered was rejected and counted once; the
        # kernel's drops (genuine ones included) bound how many did not arrive.
        "expect_min": {"datagrams_rejected": max(0, sent - drops)},
    }


def _run_relay_restart(case: Case, family: Family, root: Path) -> CaseResult:
    """The relay dies half-way through a round; a new relay resumes at the next round."""
    t0 = time.monotonic()
    scenario = _scenario(case, family)
    res = CaseResult(case.name, case.injected)
    # The station must outlast the gap while the new relay starts.
    run = Run(root, case.name, scenario, silence_s=30.0)
    die = family.hostile_after_round + 1
    try:
        st = run.station()
        first = run.swarm(st.port, "--die-mid-round", str(die))
        ok0, _ = run.wait_swarm(first, _run_time_s(scenario) + CASE_SLACK_S)
        second = run.swarm(st.port, "--start-round", str(die + 1))
        ok1, _ = run.wait_swarm(second, _run_time_s(scenario) + CASE_SLACK_S)
        station_ok = st.wait(60)
    finally:
        run.kill_all()
    check_processes(res, run, swarm_ok=[ok0, ok1], station_ok=[station_ok],
                     expect_swarm_rc=[-signal.SIGKILL, 0])
    summary = st.summary()
    rounds = rounds_by_number(summary)
    score_rounds(res, family, rounds, genuine=range(scenario.rounds.count))
    res.rejected = collect_rejections([summary])
    half = rounds.get(die, {})
    res.notes = (
        f"round {die}: {half.get('links_received', 0)}/{half.get('links_expected') or '?'} links, "
        f"{half.get('status', 'missing')}"
    )
    res.check(res.rounds_out == res.rounds_sent, "every round reported (the cut one incomplete)")
    check_order(res, summary, scenario.rounds.count)
    after = [has_map(rounds[r]) for r in range(die + 1, scenario.rounds.count) if r in rounds]
    res.check(bool(after) and all(after), "every round after the restart localized")
    check_log_not_spammed(res)
    res.seconds = time.monotonic() - t0
    return res


def _replayed_rounds(tlog: Path, run: Run, tag: str) -> dict[int, dict[str, Any]]:
    out = run.dir / f"{tag}-replay.json"
    subprocess.run(
        [*cli_command(), "replay", str(tlog), "--key-file", str(run.key_path),
         "--scenario", str(run.scenario_path), "--summary", str(out)],
        capture_output=True, text=True, timeout=300,
    )
    return rounds_by_number(json.loads(out.read_text())) if out.is_file() else {}


def _run_station_restart(case: Case, family: Family, root: Path) -> CaseResult:
    """The station is killed (SIGKILL) mid-run and restarted on the same port.

    The swarm runs until the new station has reported a few rounds (however long it
    took to start), then is stopped with SIGTERM.
    """
    t0 = time.monotonic()
    scenario = _scenario(case, family).updated({"rounds.count": 10_000})
    res = CaseResult(case.name, case.injected)
    run = Run(root, case.name, scenario, silence_s=family.silence_s)
    kill_after = family.hostile_after_round
    try:
        st0 = run.station()
        swarm = run.swarm(st0.port, peer_timeout_s=60.0)
        st0.wait_round(kill_after, 120)
        st0.proc.send_signal(signal.SIGKILL)
        ok0 = st0.wait(10)
        printed0 = st0.rounds_printed()
        st1 = run.station(port=st0.port)
        deadline = time.monotonic() + 120
        while len(st1.rounds_printed()) < 6 and time.monotonic() < deadline and st1.proc.poll() is None:
            time.sleep(0.05)
        swarm.send_signal(signal.SIGTERM)
        swarm_ok, _ = run.wait_swarm(swarm, 60)
        ok1 = st1.wait(family.silence_s + 60)
    finally:
        run.kill_all()
    check_processes(res, run, swarm_ok=[swarm_ok], station_ok=[ok0, ok1],
                     expect_station_rc=[-signal.SIGKILL, 0])
    summary = st1.summary()
    rounds1 = rounds_by_number(summary)
    # What the killed station received is in its .tlog: every round it printed must
    # replay from there (and those it was still assembling when killed are there too).
    replay0 = _replayed_rounds(st0.tlog, run, st0.tag)
    missing0 = [r for r in printed0 if r not in replay0]
    heard = rounds_heard(st0.tlog, run.key) | rounds_heard(st1.tlog, run.key)
    last = max(heard, default=-1)
    gap = [r for r in range(last + 1) if r not in heard]
    rounds = {**replay0, **rounds1}
    score_rounds(res, family, rounds, genuine=sorted(heard), heard=heard)
    res.rejected = collect_rejections([summary])
    first1 = min(rounds1, default=None)
    res.notes = (
        f"killed after round {max(printed0, default=-1)}; restarted station's first round {first1}; "
        f"{len(gap)} round(s) sent while no station listened"
    )
    if missing0:
        res.lost = f"killed station's .tlog misses rounds {missing0}"
    res.check(not missing0, "the killed station's .tlog reproduces every round it printed")
    res.check(not res.lost, "every round heard by a station reported")
    check_order(res, summary, scenario.rounds.count)
    later = [has_map(rounds1[r]) for r in rounds1 if first1 is not None and r > first1]
    res.check(len(later) >= 4 and all(later), "the restarted station localizes every later round")
    check_log_not_spammed(res)
    res.seconds = time.monotonic() - t0
    return res


def _run_bad_scenario(case: Case, family: Family, root: Path) -> CaseResult:
    """A malformed / truncated scenario file through run, ground-station and swarm."""
    t0 = time.monotonic()
    res = CaseResult(case.name, case.injected)
    d = root / case.name
    d.mkdir(parents=True, exist_ok=True)
    bad = d / "bad.toml"
    if case.kind == "truncated":
        from scenarios.model import packaged_scenarios

        src = packaged_scenarios()["default"]
        text = src.read_text()
        cut = text.index("box_m = [") + len("box_m = [1000.0")
        bad.write_text(text[:cut])
    else:
        bad.write_text('name = "bad"\n[swarm\nsize = 12\n[motion]\nspeed_mps = "fast"\n')
    for what, args in (
        ("run", ("run", str(bad))),
        ("ground-station", ("ground-station", "--scenario", str(bad), "--listen", "udpin:127.0.0.1:0")),
        ("swarm", ("swarm", str(bad))),
    ):
        expect_one_line_error(res, cli_once(*args), what, "bad.toml")
    res.seconds = time.monotonic() - t0
    return res


def _run_unwritable_rrd(case: Case, family: Family, root: Path) -> CaseResult:
    t0 = time.monotonic()
    res = CaseResult(case.name, case.injected)
    bad_rrd = "/proc/swarmloc-chaos/x.rrd"  # not creatable, even for root
    clean = root / "clean"
    for what, args in (
        ("run", ("run", str(clean / "scenario.toml"), "--rrd", bad_rrd)),
        ("ground-station", ("ground-station", "--scenario", str(clean / "scenario.toml"), "--rrd", bad_rrd,
                            "--listen", "udpin:127.0.0.1:0")),
        ("replay", ("replay", str(clean / "station0.tlog"), "--key-file", str(clean / "run.key"),
                    "--scenario", str(clean / "scenario.toml"), "--rrd", bad_rrd)),
    ):
        expect_one_line_error(res, cli_once(*args), what, "--rrd")
    res.check(not (Path("swarmloc-out") / "x.rrd").exists(), "no stray output")
    res.seconds = time.monotonic() - t0
    return res


def _run_truncated_tlog(case: Case, family: Family, root: Path) -> CaseResult:
    """Replay the clean run's .tlog cut in the middle of a record."""
    from mavlink_bridge.tlog import iter_tlog
    from mavlink_bridge.wire import parse_header

    t0 = time.monotonic()
    res = CaseResult(case.name, case.injected)
    clean = root / "clean"
    data = (clean / "station0.tlog").read_bytes()
    cut = int(0.6 * len(data))
    d = root / case.name
    d.mkdir(parents=True, exist_ok=True)
    path = d / "cut.tlog"
    path.write_bytes(data[:cut] + b"\x00\x05\x9f")  # and 3 bytes of a record that never ended
    # Rounds whose SWARM_ROUND_END lies wholly before the cut must replay exactly.
    whole: list[int] = []
    offset = 0
    for _, packet in iter_tlog(clean / "station0.tlog"):
        offset += 8 + len(packet)
        if offset > cut:
            break
        header = parse_header(packet)
        if header is not None and header.msgid == codec.ID_ROUND_END:
            end = codec.decode_payloads(codec.ID_ROUND_END, [header.payload(packet)])[0]
            if isinstance(end, messages.RoundEnd):
                whole.append(end.round)
    summary = d / "replay.json"
    proc = cli_once("replay", str(path), "--key-file", str(clean / "run.key"), "--scenario",
                     str(clean / "scenario.toml"), "--summary", str(summary))
    if "Traceback" in proc.stderr:
        res.crashed = "replay: traceback"
    res.check(proc.returncode == 0, f"replay of a truncated .tlog exits 0 (got {proc.returncode})")
    rounds = rounds_by_number(json.loads(summary.read_text())) if summary.is_file() else {}
    clean_rounds = rounds_by_number(json.loads((clean / "station0.json").read_text()))
    res.rounds_sent = len(whole)
    res.rounds_out = sum(r in rounds for r in whole)
    res.rounds_ok = sum(has_map(rounds[r]) for r in whole if r in rounds)
    same = all(
        r in rounds and np.allclose(np.asarray(rounds[r]["positions"], float),
                                    np.asarray(clean_rounds[r]["positions"], float), atol=1e-9)
        for r in whole if clean_rounds.get(r, {}).get("positions") is not None
    )
    res.check(same, "every round wholly before the cut replays exactly")
    missing = [r for r in whole if r not in rounds]
    if missing:
        res.lost = f"rounds {missing} not replayed"
    told = "truncated" in (proc.stdout + proc.stderr).lower() or "damaged" in (proc.stdout + proc.stderr).lower()
    res.check(told, "the damage is reported")
    res.log_lines = len(proc.stderr.splitlines())
    res.notes = f"cut at {cut} of {len(data)} bytes; {len(whole)} whole rounds before the cut"
    res.seconds = time.monotonic() - t0
    return res


def campaign_family(quick: bool) -> Family:
    from scenarios.model import load_scenario

    if quick:
        base = load_scenario("tiny").updated({"rounds.count": 8, "rounds.period_s": 0.25})
        return Family(base, silence_s=3.0, hostile_after_round=2)
    return Family(load_scenario("default"), silence_s=4.0, hostile_after_round=3)


def campaign_cases(quick: bool, family: Family) -> list[Case]:
    L = family.scenario.size
    n = family.scenario.rounds.count
    short = {} if quick else {"rounds.count": 10}
    loss = ("all-rounds", "map-95", "rmse-2x")
    hostile = ("all-rounds", "identical", "counts")

    def udp(p: float, burst: float = 1.0, targets: tuple[str, ...] = loss) -> Case:
        faults = ProxyFaults(loss=p, burst_length=burst)
        kind = "random" if burst == 1.0 else "burst"
        return Case(f"udp-{kind}-{round(100 * p)}", faults.describe(), _run_plain, proxy=faults, targets=targets)

    def hostile_case(kind: str, what: str, targets: tuple[str, ...] = hostile, **kw: Any) -> Case:
        return Case(f"hostile-{kind}", what, _run_plain, changes=short, kind=kind, targets=targets, **kw)

    silent = Case(
        "uav-silent", f"UAV 3 silent from round 2 on; UAV {L - 5} silent in rounds 2-4, then back",
        _run_plain, swarm_args=("--silent-uav", f"3:2:{n}", "--silent-uav", f"{L - 5}:2:4"),
        targets=("all-rounds", "silent-ok", "rmse-2x"),
    )
    nlos = [
        Case(f"nlos-{p}-{loss_name}", f"{p} % NLoS links, +20…200 m, refine loss {loss_name}", _run_plain,
             changes={"ranging.nlos_fraction": p / 100, "localization.loss": loss_name},
             targets=("all-rounds", "rmse-2x") if (p == 5 and loss_name == "huber") else ("all-rounds",))
        for p in (5, 15) for loss_name in (("huber",) if quick else ("linear", "huber"))
    ]
    restart = [
        Case("relay-restart", "relay killed mid-round, new relay resumes at the next round", _run_relay_restart),
        Case("station-restart", "station SIGKILLed mid-run, restarted on the same port", _run_station_restart),
    ]
    files = [
        Case("bad-toml", "malformed scenario TOML (run, ground-station, swarm)", _run_bad_scenario),
        Case("truncated-toml", "scenario TOML cut mid-value", _run_bad_scenario, kind="truncated"),
        Case("truncated-tlog", ".tlog cut at 60 % mid-record, replayed", _run_truncated_tlog),
        Case("unwritable-rrd", "--rrd under /proc (run, ground-station, replay)", _run_unwritable_rrd),
    ]
    # Peer attacks aim at 8 rounds from 3 after the injection round: 16 rounds hold them.
    peers = [Case(name, what, run_peer_case, changes={"rounds.count": 20 if name == "peer-flood" else 16})
             for name, what in PEER_KINDS.items()]
    flood = hostile_case(
        "flood", f"{FLOOD_DATAGRAMS} garbage datagrams on loopback, as fast as possible",
        targets=("all-rounds", "flood", "counts"),
    )
    if quick:
        # The run must outlast the flood: 8 rounds of 0.25 s ended before 100 000 datagrams
        # were sent on a loaded machine, and the datagrams after the station's exit were
        # neither counted nor dropped (the case then failed). 20 rounds leave ~4 s for it.
        flood = Case(flood.name, flood.injected, _run_plain, changes={"rounds.count": 20}, kind="flood",
                     targets=flood.targets)
        # 12 UAVs fill 3 datagrams a round: one lost datagram is a third of the round,
        # so the loss and NLoS targets (stated for default.toml) are the full campaign's;
        # here the invariants are checked and the numbers reported.
        nlos[0] = Case(nlos[0].name, nlos[0].injected, _run_plain, changes=nlos[0].changes,
                       targets=("all-rounds",))
        return [
            Case("clean", "nothing", _run_plain, targets=("all-rounds",)),
            udp(LOSS_TARGET, targets=("all-rounds",)),
            Case("udp-burst-reorder-dup", "30 % loss in bursts of ~4, 10 % reordered, 10 % duplicated",
                 _run_plain, proxy=ProxyFaults(loss=0.3, burst_length=4.0, reorder=0.1, duplicate=0.1),
                 targets=("all-rounds",)),
            silent,
            nlos[0],
            hostile_case("mix", "random, truncated, bit-flipped, unsigned, forged; signed bad ids, "
                         "absurd values, odd round numbers"),
            flood,
            *peers,
            *restart,
            *files,
            *uplink_cases(Case, quick=True),
        ]
    hostile_cases = [
        hostile_case("random", "200 random datagrams (1…1472 bytes)"),
        hostile_case("truncated", "200 signed frames cut short"),
        hostile_case("bitflip", "200 signed frames with 1-3 bits flipped"),
        hostile_case("unsigned", "200 valid but unsigned frames"),
        hostile_case("forged", "200 frames signed with a wrong key"),
        hostile_case("replayed", "40 captured genuine datagrams sent again", proxy=ProxyFaults()),
        hostile_case("ids", "signed: rx/tx >= L, rx = L, rx = tx, tx = 65535, repeated tx, truth id >= L"),
        hostile_case("absurd", "signed: range 4.3e6 m, count 0/200, truth NaN/1e9 m, "
                     "round end 65535 UAVs/1e13 s, poll NaN"),
        hostile_case("rounds", "signed: round 0, +500, +1e6, 2^32-1"),
        hostile_case("absurd-range", "signed: one extra link of 1e6 m (legal) in a genuine round",
                     targets=("all-rounds",)),
    ]
    return [
        Case("clean", "nothing", _run_plain, targets=("all-rounds",)),
        udp(0.0, targets=("all-rounds", "identical")),
        udp(0.10), udp(LOSS_TARGET), udp(0.50, targets=("all-rounds",)),
        udp(0.10, 4.0, ("all-rounds",)), udp(0.30, 4.0, ("all-rounds",)), udp(0.50, 4.0, ("all-rounds",)),
        Case("udp-reorder-20", "20 % reordered (by 3)", _run_plain, proxy=ProxyFaults(reorder=0.2),
             targets=("all-rounds", "map-95", "rmse-2x")),
        Case("udp-duplicate-20", "20 % duplicated", _run_plain, proxy=ProxyFaults(duplicate=0.2),
             targets=("all-rounds", "identical")),
        Case("packet-loss-30", "scenario [network] packet_loss 0.3 (per MAVLink packet)", _run_plain,
             changes={"network.packet_loss": 0.3}, targets=loss),
        silent,
        *nlos,
        *restart,
        *hostile_cases,
        flood,
        *peers,
        *files,
        *uplink_cases(Case),
    ]
