"""``swarmloc run``: both processes on loopback UDP, live progress, a summary table.

The runner starts the ground station (``swarmloc ground-station``) on a free
loopback port, then the swarm (``swarmloc swarm``) pointed at it, both as real
child processes that talk only MAVLink over UDP. With signing on (the
scenario's ``[network].signing``) every run gets a fresh key store, a key per UAV
(:mod:`mavlink_bridge.keystore`), written to a temporary directory that goes with
the run; its ``keys.json`` is copied next to the ``.tlog`` (``RUN.keys.json``, mode
0600), and the scenario too (``RUN.toml``), so that ``swarmloc replay RUN.tlog`` can
verify and re-run the log with nothing else. The station's per-round lines are shown as they come; at the end
the station's summary (a JSON file) becomes the table.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from swarmapp.report import fmt, median
from swarmapp.run.processes import (
    GRACE_S,
    RECORDING_GRACE_S,
    Children,
    RunStopped,
    start_station,
    start_swarm,
)
from swarmapp.run.soak import SOAK_MIN_ROUNDS, link_totals, soak_verdict, soak_windows
from swarmapp.station.outputs import ViewerOptions, check_writable
from swarmloc.validate import check_int, check_real

__all__ = ["POLL_PEER_TIMEOUT_S", "RunOptions", "RunPaths", "peer_timeout", "print_summary", "run", "start_processes"]

log = logging.getLogger(__name__)

OUT_DIR = Path("swarmloc-out")

POLL_PEER_TIMEOUT_S = 300.0
"""``--poll``'s least peer timeout: a polled swarm is silent while the station works on a round
(a cold round 0 of swarm-1000 takes 2-35 s on a loaded 2-core machine, docs/clocks.md)."""


class RunPaths:
    """Where a run writes its outputs."""

    def __init__(self, scenario_name: str, *, rrd: str | None, tlog: str | None, signing: bool) -> None:
        stem = OUT_DIR / scenario_name
        self.rrd = Path(rrd) if rrd else stem.with_suffix(".rrd")
        self.tlog = Path(tlog) if tlog else stem.with_suffix(".tlog")
        self.keys = self.tlog.with_suffix(".keys.json") if signing else None
        self.key_store: Path | None = None  # the run's temporary store, once made
        self.scenario = self.tlog.with_suffix(".toml")
        check_writable(self.rrd, what="--rrd")
        check_writable(self.tlog, what="--tlog")
        self._tmp = tempfile.TemporaryDirectory(prefix="swarmloc-run-")
        self.summary = Path(self._tmp.name) / "summary.json"

    def make_keys(self, num_uavs: int) -> None:
        """A fresh key per UAV for this run (temporary), its store kept beside the ``.tlog``."""
        from mavlink_bridge.keystore import KeyStore, write_private

        if self.keys is None:
            return
        store = KeyStore.generate(range(num_uavs))
        self.key_store = store.write(Path(self._tmp.name) / "keys")
        write_private(self.keys, store.to_json(), overwrite=True)

    def cleanup(self) -> None:
        self._tmp.cleanup()


def _port_args(viewer: ViewerOptions) -> list[str]:
    """The station's ``--web-port`` / ``--grpc-port`` for ``swarmloc run``'s own."""
    out: list[str] = []
    for flag, port in (("--web-port", viewer.web_port), ("--grpc-port", viewer.grpc_port)):
        if port is not None:
            out += [flag, str(port)]
    return out


def start_processes(
    scenario_arg: str,
    *,
    paths: RunPaths,
    rounds: int | None,
    exit_on_silence_s: float,
    spawn: bool = False,
    serve: bool = False,
    poll: bool = False,
    viewer_args: Sequence[str] = (),
    ready_timeout_s: float = 120.0,
    stdout: TextIO | None = None,
    children: Children | None = None,
) -> tuple[subprocess.Popen[str], subprocess.Popen[str], list[str]]:
    """Start the station, wait for its port, start the swarm; return both and the station's lines.

    The station's output lines are copied to ``stdout`` (if given) by a thread and
    collected in the returned list as they arrive. Both are added to ``children``.
    ``viewer_args`` (e.g. ``--web-port 0``) go to the station as they are.
    """
    gs, port, lines = start_station(
        scenario_arg, tlog=paths.tlog, summary=paths.summary, key=None, key_store=paths.key_store, rrd=paths.rrd,
        exit_on_silence_s=exit_on_silence_s, ready_timeout_s=ready_timeout_s, stdout=stdout,
        extra_args=[*(["--spawn"] if spawn else []), *(["--serve"] if serve else []), *(["--poll"] if poll else []),
                    *viewer_args],
    )
    if children is not None:
        children.add(gs, grace_s=RECORDING_GRACE_S if paths.rrd else GRACE_S)
    swarm = start_swarm(
        scenario_arg, port, key=None, key_store=paths.key_store, rounds=rounds, peer_timeout_s=exit_on_silence_s,
        extra_args=["--poll"] if poll else [],
    )
    if children is not None:
        children.add(swarm)
    return gs, swarm, lines


TABLE_ROUNDS = 40
"""A longer run's per-round table shows its first and last ``TABLE_ROUNDS // 2`` rounds."""


def print_summary(
    summary: dict[str, Any], *, paths: RunPaths | None, out: TextIO, expected_rounds: int | None = None,
) -> dict[str, float]:
    """Print the per-round table and the totals; return the headline numbers.

    ``expected_rounds`` (what the swarm was to send) counts the rounds that never arrived
    in the soak table, printed from ``SOAK_MIN_ROUNDS`` rounds on.
    """
    from rich.console import Console
    from rich.table import Table

    rounds = summary["rounds"]
    table = Table(title="swarmloc run — per round", show_lines=False)
    for col in (
        "round", "links", "loss", "localized", "raw RMSE", "tracked", "raw 4-anchor", "tracked 4-anchor",
        "CRLB", "localize ms", "track ms", "total ms", "link kB", "airtime ms", "status",
    ):
        table.add_column(col, justify="right")
    half = TABLE_ROUNDS // 2
    for i, r in enumerate(rounds):
        if len(rounds) > TABLE_ROUNDS and half <= i < len(rounds) - half:
            if i == half:
                table.add_row("…", f"{len(rounds) - TABLE_ROUNDS} rounds", *[""] * 13)
            continue
        lat = r.get("latency_s", {})
        table.add_row(
            str(r["round"]),
            f"{r['links_received']}/{r['links_expected'] if r['links_expected'] is not None else '?'}",
            fmt(r["packet_loss"], 1, scale=100) + "%",
            f"{r.get('localized', 0)}/{r['num_uavs'] - r.get('beacons', 0)}" + (f" ({r['ambiguous']} amb)" if r.get("ambiguous") else ""),
            fmt(r["rmse_raw_m"]),
            fmt(r["rmse_track_m"]),
            fmt(r["rmse_raw_anchor4_m"]),
            fmt(r["rmse_track_anchor4_m"]),
            fmt(r["crlb_m"]),
            fmt(lat.get("localize"), 1, scale=1e3),
            fmt(lat.get("track"), 1, scale=1e3),
            fmt(lat.get("total"), 1, scale=1e3),
            fmt(r.get("bytes_received"), 1, scale=1e-3),
            fmt(r.get("airtime_s"), 2, scale=1e3),
            r["status"] if r["status"] == "ok" else f"failed: {r['error'][:40]}",
        )
    console = Console(file=out, width=160)
    console.print(table)
    # The tracker needs a few rounds to settle; the steady state is what it is for.
    steady = rounds[3:] if len(rounds) > 6 else rounds
    head = {
        "rounds": float(len(rounds)),
        "rounds_ok": float(sum(r["status"] == "ok" for r in rounds)),
        "raw_rmse_median_m": median([r["rmse_raw_m"] for r in rounds]),
        "tracked_rmse_median_m": median([r["rmse_track_m"] for r in rounds]),
        "raw_rmse_steady_m": median([r["rmse_raw_m"] for r in steady]),
        "tracked_rmse_steady_m": median([r["rmse_track_m"] for r in steady]),
        "crlb_median_m": median([r["crlb_m"] for r in rounds]),
        "packet_loss_mean": float(np.nanmean([r["packet_loss"] for r in rounds])) if rounds else math.nan,
    }
    stages: dict[str, list[float]] = {}
    for r in rounds:
        for k, v in r.get("latency_s", {}).items():
            stages.setdefault(k, []).append(v)
    ratio = head["tracked_rmse_steady_m"] / head["raw_rmse_steady_m"] if head["raw_rmse_steady_m"] else math.nan
    link = summary.get("link", {})
    lines = [
        f"rounds localized: {int(head['rounds_ok'])}/{int(head['rounds'])}"
        f"   packet loss (reports): {fmt(head['packet_loss_mean'], 1, scale=100)}%"
        f"   packets rejected: {link.get('rejected', '?')}",
        f"UAVs localized per round (median): {median([r.get('localized', 0) for r in rounds]):.0f} of "
        f"{median([r['num_uavs'] - r.get('beacons', 0) for r in rounds]):.0f}; ambiguous {median([r.get('ambiguous', 0) for r in rounds]):.0f}, "
        f"unplaced {median([r.get('unplaced', 0) + r.get('flexible', 0) for r in rounds]):.0f}",
        f"median gauge-free RMSE over localized UAVs: raw {fmt(head['raw_rmse_median_m'])} m, tracked "
        f"{fmt(head['tracked_rmse_median_m'])} m, CRLB {fmt(head['crlb_median_m'])} m",
        f"after round 3: raw {fmt(head['raw_rmse_steady_m'])} m, tracked "
        f"{fmt(head['tracked_rmse_steady_m'])} m (tracked/raw = {fmt(ratio, 2)})",
        "median latency per stage (ms): "
        + ", ".join(f"{k} {1e3 * median(v):.1f}" for k, v in sorted(stages.items())),
    ]
    ned = [r for r in rounds if r.get("frame") == "ned"]
    if ned:  # anchored: errors in NED directly, no fit, against the anchored CRLB
        head |= {
            "ned_rmse_median_m": median([r["rmse_ned_m"] for r in ned]),
            "ned_tracked_rmse_median_m": median([r["rmse_track_ned_m"] for r in ned]),
            "ned_crlb_median_m": median([r["crlb_ned_m"] for r in ned]),
            "ned_rmse_over_crlb_median": median([r["rmse_ned_m"] / r["crlb_ned_m"] for r in ned]),
            "nees_map_mean": float(np.nanmean([r["nees_map"] for r in ned])),
            "nees_track_mean": float(np.nanmean([r["nees_track"] for r in ned])),
        }
        lines.insert(4, (
            f"frame: NED in {len(ned)}/{len(rounds)} rounds; median NED RMSE (no fit): raw "
            f"{fmt(head['ned_rmse_median_m'])} m, tracked {fmt(head['ned_tracked_rmse_median_m'])} m, anchored CRLB "
            f"{fmt(head['ned_crlb_median_m'])} m (raw/CRLB per round, median {fmt(head['ned_rmse_over_crlb_median'], 2)}); "
            f"mean NEES maps {fmt(head['nees_map_mean'], 2)}, tracks {fmt(head['nees_track_mean'], 2)} (3 = honest)"
        ))
    else:
        lines.insert(4, "frame: relative (no anchors): maps and tracks in an arbitrary rigid frame")
    clocks = summary.get("clocks") or {}
    if clocks.get("rounds_scored"):  # [clocks] not ideal: the station's estimate against the true clocks
        head |= {f"clock_{k}": v for k, v in clocks.items()}
        lines.append(
            f"clocks (gauge-free RMS over the nodes, {int(clocks['rounds_scored'])} rounds scored): offset error median "
            f"{fmt(clocks['offset_err_median_ns'])} ns, round 10 {fmt(clocks['offset_err_round10_ns'])} ns; skew error "
            f"median {fmt(clocks['skew_err_median_ppm'], 5)} ppm, round 10 {fmt(clocks['skew_err_round10_ppm'], 5)} ppm"
        )
    link_head = link_totals(rounds, summary.get("network", {}))
    head |= {f"link_{k}" if not k.startswith("link_") else k: v for k, v in link_head.items()}
    if math.isfinite(link_head["link_rate_bps"]):
        lines.append(
            f"link {link_head['link_rate_bps'] / 1e6:g} Mbit/s: {link_head['bytes_received'] / 1e6:.3f} MB received, "
            f"airtime {link_head['airtime_total_s']:.3f} s; per round median {fmt(link_head['bytes_per_round_median'], 0)} "
            f"bytes, airtime {fmt(link_head['airtime_median_s'], 2, scale=1e3)} ms (max "
            f"{fmt(link_head['airtime_max_s'], 2, scale=1e3)}), utilisation {fmt(link_head['utilisation_median'], 1, scale=100)} % "
            f"of the period (max {fmt(link_head['utilisation_max'], 1, scale=100)} %; "
            f"{int(link_head['rounds_over_period'])} rounds over it)"
        )
    if paths is not None:
        lines.append(f"recording: {paths.rrd}   (view: rerun {paths.rrd})")
        lines.append(
            f"raw stream: {paths.tlog}   (replay: swarmloc replay {paths.tlog})"
            + (f"   keys (one per UAV): {paths.keys}" if paths.keys else "")
        )
    for line in lines:
        console.print(line, highlight=False)
    if len(rounds) >= SOAK_MIN_ROUNDS:
        head |= _print_soak(rounds, expected_rounds, console)
    head["tracked_over_raw"] = ratio
    return head


def _print_soak(rounds: list[dict[str, Any]], expected: int | None, console: Any) -> dict[str, float]:
    """The soak table (windows of 10 % of the rounds) and its verdict; return the verdict."""
    from rich.table import Table

    windows = soak_windows(rounds, expected)
    table = Table(title="swarmloc run — soak (windows of 10 % of the rounds)", show_lines=False)
    for col in ("rounds", "RSS MB", "p50 ms", "p99 ms", "lag p99 ms", "lost", "failed", "incomplete"):
        table.add_column(col, justify="right")
    for w in windows:
        table.add_row(
            f"{int(w['first'])}–{int(w['last'])}", fmt(w["rss_mb"], 1), fmt(w["p50_ms"], 1), fmt(w["p99_ms"], 1),
            fmt(w["lag_p99_ms"], 1), f"{int(w['lost'])}", f"{int(w['failed'])}", f"{int(w['incomplete'])}",
        )
    console.print(table)
    verdict = soak_verdict(windows, rounds)
    console.print(
        f"soak: RSS {fmt(verdict['rss_first_round_mb'], 1)} MB at the first round, growth "
        f"{fmt(verdict['rss_growth_mb'], 1)} MB from the first window to the last "
        f"({fmt(verdict['rss_growth_since_first_round_mb'], 1)} MB since the first round); p99 latency last/first window "
        f"{fmt(verdict['p99_last_over_first'], 2)}; rounds lost {int(verdict['rounds_lost'])}, failed "
        f"{int(verdict['rounds_failed'])}, incomplete {int(verdict['rounds_incomplete'])}",
        highlight=False,
    )
    return {f"soak_{k}": v for k, v in verdict.items()}


def _wait_for_summary(gs: subprocess.Popen[str], paths: RunPaths) -> bool:
    """With ``--serve``: print the summary once the station wrote it; the viewer stays up."""
    while gs.poll() is None and not paths.summary.is_file():
        time.sleep(0.1)
    if gs.poll() is not None:
        return False
    print_summary(json.loads(paths.summary.read_text()), paths=paths, out=sys.stdout)
    return True


@dataclass(frozen=True)
class RunOptions:
    """``swarmloc run``: the scenario (a packaged name or a file), the outputs, the viewer."""

    scenario: str | None = None
    rounds: int | None = None
    tlog: str | None = None
    summary: str | None = None
    viewer: ViewerOptions = field(default_factory=ViewerOptions)
    period_s: float | None = None
    """Overrides the scenario's ``[rounds].period_s`` (both processes get the changed scenario)."""
    poll: bool = False
    """The station polls each round (``SWARM_POLL``) when it is done with the previous one."""
    peer_timeout_s: float | None = None
    """Each process stops when the other is silent this long (None: :func:`peer_timeout`)."""

    def __post_init__(self) -> None:
        if self.rounds is not None:
            check_int("--rounds", self.rounds, lo=1)
        if self.period_s is not None:
            check_real("--period", self.period_s, lo=0, lo_open=True)
        if self.peer_timeout_s is not None:
            check_real("--peer-timeout", self.peer_timeout_s, lo=0, lo_open=True)


def peer_timeout(opts: RunOptions, period_s: float) -> float:
    """How long either process waits for a silent other one: ``--peer-timeout``, else 3 periods
    + 2 s (at least 5 s), and with ``--poll`` at least :data:`POLL_PEER_TIMEOUT_S`."""
    if opts.peer_timeout_s is not None:
        return float(opts.peer_timeout_s)
    silence = max(5.0, 3.0 * period_s + 2.0)
    return max(silence, POLL_PEER_TIMEOUT_S) if opts.poll else silence


def run(opts: RunOptions) -> int:
    """``swarmloc run [SCENARIO]``: both processes, their progress, the summary table.

    SIGTERM or SIGINT stops the run: both are forwarded to the children, which are
    reaped before this returns. With ``--serve`` a signal after the summary is the
    normal end (the viewer was kept up until then).
    """
    from scenarios.model import load_scenario, packaged_scenarios

    scenario = load_scenario(opts.scenario)  # validate here: one clear error before any process
    scenario_arg = opts.scenario or "default"
    if not Path(scenario_arg).is_file():  # a packaged name: both processes get its path
        scenario_arg = str(packaged_scenarios()[scenario_arg])
    paths = RunPaths(scenario.name, rrd=opts.viewer.rrd, tlog=opts.tlog, signing=scenario.network.signing)
    paths.make_keys(scenario.nodes)  # the beacons report like UAVs: a key each
    # A copy of the scenario beside the log: `swarmloc replay RUN.tlog` then needs nothing else.
    if opts.period_s is not None:  # --period: the changed scenario, which both processes then read
        import tomli_w

        scenario = scenario.updated({"rounds.period_s": opts.period_s})
        paths.scenario.write_text(tomli_w.dumps(scenario.to_dict()))
        scenario_arg = str(paths.scenario)
    else:
        shutil.copyfile(scenario_arg, paths.scenario)
    silence = peer_timeout(opts, scenario.rounds.period_s)
    t0 = time.monotonic()
    print(
        f"swarmloc run: scenario {scenario.name!r} — {scenario.description}\n"
        f"  {scenario.size} UAVs, {opts.rounds or scenario.rounds.count} rounds every "
        f"{scenario.rounds.period_s:g} s"
        f"{' (polled: each round once the station is done with the last)' if opts.poll else ''}, "
        f"signing {'on, a key per UAV' if paths.keys else 'off'}",
        flush=True,
    )
    interrupted = served = False
    swarm_out = ""
    children = Children()
    with children.forwarding():
        try:
            gs, swarm, _ = start_processes(
                scenario_arg, paths=paths, rounds=opts.rounds, exit_on_silence_s=silence,
                spawn=opts.viewer.spawn, serve=opts.viewer.serve, poll=opts.poll, stdout=sys.stdout,
                children=children, viewer_args=_port_args(opts.viewer),
            )
            swarm_out, _ = swarm.communicate()
            if opts.viewer.serve:  # the station keeps the web viewer up: show the summary meanwhile
                served = _wait_for_summary(gs, paths)
                if served:  # said only once `served` is set: a Ctrl-C from here on is the normal end
                    print(f"wall time {time.monotonic() - t0:.1f} s; viewer still up — Ctrl-C to stop", flush=True)
            gs.wait()
        except RunStopped:
            interrupted = not served
    if interrupted:
        print(f"swarmloc run: {signal.Signals(children.signalled or signal.SIGTERM).name}: stopped", file=sys.stderr)
        if not children.procs:
            paths.cleanup()
            return 1
        gs, swarm = children.procs[0], children.procs[-1]
        if swarm.stdout is not None and not swarm.stdout.closed:
            with contextlib.suppress(OSError, ValueError):
                swarm_out = swarm.stdout.read()
    if swarm_out:
        print(swarm_out.strip(), flush=True)
    code = 0 if (gs.returncode == 0 and swarm.returncode == 0 and not interrupted) else 1
    if not paths.summary.is_file():
        print("swarmloc run: the ground station wrote no summary", file=sys.stderr)
        paths.cleanup()
        return 1
    summary = json.loads(paths.summary.read_text())
    if opts.summary:
        shutil.copyfile(paths.summary, opts.summary)
    if not served:  # with --serve it was printed while the viewer stayed up
        print_summary(summary, paths=paths, out=sys.stdout, expected_rounds=opts.rounds or scenario.rounds.count)
    print(f"wall time {time.monotonic() - t0:.1f} s; exit status {code}", flush=True)
    paths.cleanup()
    return code
