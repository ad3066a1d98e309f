"""``swarmloc run``: both processes on loopback UDP, live progress, a summary table.

The runner starts the ground station (``swarmloc ground-station``) on a free
loopback port, then the swarm (``swarmloc swarm``) pointed at it, both as real
child processes that talk only MAVLink over UDP. With signing on (the
scenario's ``[network].signing``) a fresh key is written next to the ``.tlog``
(``RUN.key``, mode 0600), and the scenario is copied there (``RUN.toml``), so
that ``swarmloc replay RUN.tlog`` can verify and re-run the log with nothing else. The station's per-round lines are shown as they come; at the end
the station's summary (a JSON file) becomes the table.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from swarmloc.errors import ConfigError

__all__ = ["RunPaths", "print_summary", "run", "start_processes", "start_station", "start_swarm"]

log = logging.getLogger(__name__)

OUT_DIR = Path("swarmloc-out")


class RunPaths:
    """Where a run writes its outputs."""

    def __init__(self, scenario_name: str, *, rrd: str | None, tlog: str | None, signing: bool) -> None:
        stem = OUT_DIR / scenario_name
        self.rrd = Path(rrd) if rrd else stem.with_suffix(".rrd")
        self.tlog = Path(tlog) if tlog else stem.with_suffix(".tlog")
        self.key = self.tlog.with_suffix(".key") if signing else None
        self.scenario = self.tlog.with_suffix(".toml")
        from mavlink_bridge.ground_station import check_writable

        check_writable(self.rrd, what="--rrd")
        check_writable(self.tlog, what="--tlog")
        self._tmp = tempfile.TemporaryDirectory(prefix="swarmloc-run-")
        self.summary = Path(self._tmp.name) / "summary.json"

    def cleanup(self) -> None:
        self._tmp.cleanup()


def _cli() -> list[str]:
    return [sys.executable, "-m", "mavlink_bridge.cli"]


def start_station(
    scenario_arg: str,
    *,
    tlog: Path | str,
    summary: Path | str,
    key: Path | str | None,
    exit_on_silence_s: float,
    rrd: Path | str | None = None,
    listen: str = "udpin:127.0.0.1:0",
    extra_args: Sequence[str] = (),
    ready_timeout_s: float = 120.0,
    stdout: TextIO | None = None,
    stderr: Any = None,
) -> tuple[subprocess.Popen[str], int, list[str]]:
    """Start ``swarmloc ground-station`` and wait until it listens; return it, its port, its lines.

    The station's output lines are copied to ``stdout`` (if given) by a thread and
    collected in the returned list as they arrive; ``stderr`` goes where the
    ``subprocess`` argument says (default: ours).
    """
    gs_cmd = [
        *_cli(), "ground-station", "--listen", listen, "--scenario", scenario_arg,
        "--tlog", str(tlog), "--summary", str(summary), "--exit-on-silence", f"{exit_on_silence_s:g}",
        *(["--key-file", str(key)] if key else []), *(["--rrd", str(rrd)] if rrd else []), *extra_args,
    ]
    gs = subprocess.Popen(gs_cmd, stdout=subprocess.PIPE, stderr=stderr, text=True, bufsize=1, env=_env())
    assert gs.stdout is not None
    port = None
    lines: list[str] = []
    deadline = time.monotonic() + ready_timeout_s
    while time.monotonic() < deadline:
        line = gs.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip("\n"))
        if line.startswith("listening udp "):
            port = int(line.rsplit(":", 1)[1])
            break
        if stdout is not None:
            print(line, end="", file=stdout, flush=True)
    if port is None:
        gs.kill()
        gs.wait()
        raise ConfigError("swarmloc run: the ground station did not start: " + " | ".join(lines[-5:]))

    def pump() -> None:
        assert gs.stdout is not None
        for line in gs.stdout:
            lines.append(line.rstrip("\n"))
            if stdout is not None:
                print(line, end="", file=stdout, flush=True)

    threading.Thread(target=pump, daemon=True).start()
    return gs, port, lines


def start_swarm(
    scenario_arg: str,
    port: int,
    *,
    key: Path | str | None,
    rounds: int | None,
    peer_timeout_s: float,
    extra_args: Sequence[str] = (),
    stdout: Any = subprocess.PIPE,
    stderr: Any = None,
) -> subprocess.Popen[str]:
    """Start ``swarmloc swarm`` sending to ``udpout:127.0.0.1:PORT``."""
    swarm_cmd = [
        *_cli(), "swarm", scenario_arg, "--connect", f"udpout:127.0.0.1:{port}",
        *(["--key-file", str(key)] if key else []), *(["--rounds", str(rounds)] if rounds is not None else []),
        "--peer-timeout", f"{peer_timeout_s:g}", *extra_args,
    ]
    return subprocess.Popen(swarm_cmd, stdout=stdout, stderr=stderr, text=True, env=_env())


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONUNBUFFERED="1")


def start_processes(
    scenario_arg: str,
    *,
    paths: RunPaths,
    rounds: int | None,
    exit_on_silence_s: float,
    spawn: bool = False,
    serve: bool = False,
    poll: bool = False,
    ready_timeout_s: float = 120.0,
    stdout: TextIO | None = None,
) -> tuple[subprocess.Popen[str], subprocess.Popen[str], list[str]]:
    """Start the station, wait for its port, start the swarm; return both and the station's lines.

    The station's output lines are copied to ``stdout`` (if given) by a thread and
    collected in the returned list as they arrive.
    """
    gs, port, lines = start_station(
        scenario_arg, tlog=paths.tlog, summary=paths.summary, key=paths.key, rrd=paths.rrd,
        exit_on_silence_s=exit_on_silence_s, ready_timeout_s=ready_timeout_s, stdout=stdout,
        extra_args=[*(["--spawn"] if spawn else []), *(["--serve"] if serve else []), *(["--poll"] if poll else [])],
    )
    swarm = start_swarm(
        scenario_arg, port, key=paths.key, rounds=rounds, peer_timeout_s=exit_on_silence_s,
        extra_args=["--poll"] if poll else [],
    )
    return gs, swarm, lines


def _fmt(x: Any, scale: float = 1.0, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x * scale:.{digits}f}"


def _median(values: list[float]) -> float:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    return float(np.median(v)) if v.size else math.nan


def print_summary(summary: dict[str, Any], *, paths: RunPaths | None, out: TextIO) -> dict[str, float]:
    """Print the per-round table and the totals; return the headline numbers."""
    from rich.console import Console
    from rich.table import Table

    rounds = summary["rounds"]
    table = Table(title="swarmloc run — per round", show_lines=False)
    for col in (
        "round", "links", "loss", "raw RMSE", "tracked", "raw 4-anchor", "tracked 4-anchor",
        "CRLB", "localize ms", "track ms", "total ms", "status",
    ):
        table.add_column(col, justify="right")
    for r in rounds:
        lat = r.get("latency_s", {})
        table.add_row(
            str(r["round"]),
            f"{r['links_received']}/{r['links_expected'] if r['links_expected'] is not None else '?'}",
            _fmt(r["packet_loss"], 100, 1) + "%",
            _fmt(r["rmse_raw_m"]),
            _fmt(r["rmse_track_m"]),
            _fmt(r["rmse_raw_anchor4_m"]),
            _fmt(r["rmse_track_anchor4_m"]),
            _fmt(r["crlb_m"]),
            _fmt(lat.get("localize"), 1e3, 1),
            _fmt(lat.get("track"), 1e3, 1),
            _fmt(lat.get("total"), 1e3, 1),
            r["status"] if r["status"] == "ok" else f"failed: {r['error'][:40]}",
        )
    console = Console(file=out, width=160)
    console.print(table)
    # The tracker needs a few rounds to settle; the steady state is what it is for.
    steady = rounds[3:] if len(rounds) > 6 else rounds
    head = {
        "rounds": float(len(rounds)),
        "rounds_ok": float(sum(r["status"] == "ok" for r in rounds)),
        "raw_rmse_median_m": _median([r["rmse_raw_m"] for r in rounds]),
        "tracked_rmse_median_m": _median([r["rmse_track_m"] for r in rounds]),
        "raw_rmse_steady_m": _median([r["rmse_raw_m"] for r in steady]),
        "tracked_rmse_steady_m": _median([r["rmse_track_m"] for r in steady]),
        "crlb_median_m": _median([r["crlb_m"] for r in rounds]),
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
        f"   packet loss (reports): {_fmt(head['packet_loss_mean'], 100, 1)}%"
        f"   packets rejected: {link.get('rejected', '?')}",
        f"median gauge-free RMSE: raw {_fmt(head['raw_rmse_median_m'])} m, tracked "
        f"{_fmt(head['tracked_rmse_median_m'])} m, CRLB {_fmt(head['crlb_median_m'])} m",
        f"after round 3: raw {_fmt(head['raw_rmse_steady_m'])} m, tracked "
        f"{_fmt(head['tracked_rmse_steady_m'])} m (tracked/raw = {_fmt(ratio, 1, 2)})",
        "median latency per stage (ms): "
        + ", ".join(f"{k} {1e3 * _median(v):.1f}" for k, v in sorted(stages.items())),
    ]
    if paths is not None:
        lines.append(f"recording: {paths.rrd}   (view: rerun {paths.rrd})")
        lines.append(
            f"raw stream: {paths.tlog}   (replay: swarmloc replay {paths.tlog})"
            + (f"   signing key: {paths.key}" if paths.key else "")
        )
    for line in lines:
        console.print(line, highlight=False)
    head["tracked_over_raw"] = ratio
    return head


def _serve_until_interrupted(gs: subprocess.Popen[str], paths: RunPaths, t0: float) -> None:
    """With ``--serve``: print the summary once the station wrote it, then wait for Ctrl-C."""
    while gs.poll() is None and not paths.summary.is_file():
        time.sleep(0.1)
    if gs.poll() is not None:
        return
    print_summary(json.loads(paths.summary.read_text()), paths=paths, out=sys.stdout)
    print(f"wall time {time.monotonic() - t0:.1f} s; viewer still up — Ctrl-C to stop", flush=True)
    try:
        gs.wait()
    except KeyboardInterrupt:
        gs.send_signal(signal.SIGINT)  # also when no terminal delivered it
        gs.wait(timeout=30)


def run(args: argparse.Namespace) -> int:
    """``swarmloc run [SCENARIO]``."""
    from mavlink_bridge.signing import write_key_file
    from scenarios.model import load_scenario, packaged_scenarios

    scenario = load_scenario(args.scenario)  # validate here: one clear error before any process
    scenario_arg = args.scenario or "default"
    if not Path(scenario_arg).is_file():  # a packaged name: both processes get its path
        scenario_arg = str(packaged_scenarios()[scenario_arg])
    if args.rounds is not None and args.rounds < 1:
        raise ConfigError(f"--rounds must be an int >= 1; got {args.rounds}")
    paths = RunPaths(scenario.name, rrd=args.rrd, tlog=args.tlog, signing=scenario.network.signing)
    if paths.key is not None:
        write_key_file(paths.key, overwrite=True)
    # A copy of the scenario beside the log: `swarmloc replay RUN.tlog` then needs nothing else.
    shutil.copyfile(scenario_arg, paths.scenario)
    silence = max(5.0, 3.0 * scenario.rounds.period_s + 2.0)
    t0 = time.monotonic()
    print(
        f"swarmloc run: scenario {scenario.name!r} — {scenario.description}\n"
        f"  {scenario.size} UAVs, {args.rounds or scenario.rounds.count} rounds every "
        f"{scenario.rounds.period_s:g} s, signing {'on' if paths.key else 'off'}",
        flush=True,
    )
    gs, swarm, _ = start_processes(
        scenario_arg, paths=paths, rounds=args.rounds, exit_on_silence_s=silence,
        spawn=args.spawn, serve=args.serve, stdout=sys.stdout,
    )
    interrupted = False
    try:
        swarm_out, _ = swarm.communicate()
        if args.serve:  # the station keeps the web viewer up: show the summary meanwhile
            _serve_until_interrupted(gs, paths, t0)
        gs.wait()
    except KeyboardInterrupt:  # the terminal sent SIGINT to the children as well
        interrupted = True
        for p in (swarm, gs):
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.terminate()
                p.wait()
        swarm_out = ""
    if swarm_out:
        print(swarm_out.strip(), flush=True)
    code = 0 if (gs.returncode == 0 and swarm.returncode == 0 and not interrupted) else 1
    if not paths.summary.is_file():
        print("swarmloc run: the ground station wrote no summary", file=sys.stderr)
        paths.cleanup()
        return 1
    summary = json.loads(paths.summary.read_text())
    if getattr(args, "summary", None):
        shutil.copyfile(paths.summary, args.summary)
    if not args.serve:  # with --serve it was printed while the viewer stayed up
        print_summary(summary, paths=paths, out=sys.stdout)
    print(f"wall time {time.monotonic() - t0:.1f} s; exit status {code}", flush=True)
    paths.cleanup()
    return code
