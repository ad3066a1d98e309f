"""The ``swarmloc`` command line: a table from command to function (:data:`COMMANDS`).

Each function turns its ``argparse`` namespace into the typed options of a library
function; nothing below this module sees the namespace. Imports are lazy, so
``swarmloc --help`` is fast. This is every process's entry point: it restores the
default SIGINT handling and sets the BLAS thread limit once. A
:class:`swarmloc.errors.SwarmlocError` (bad input) becomes one line on stderr and exit
status 1; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence

from swarmapp.station.outputs import ViewerOptions
from swarmloc.entry import (
    limit_blas_threads,
    quiet_rerun_footer_notice,
    restore_default_sigint,
    tune_allocator,
)
from swarmloc.errors import ConfigError, SwarmlocError

log = logging.getLogger(__name__)

POLL_PEER_TIMEOUT_S = 300.0
"""``swarmloc run --poll``'s least ``--peer-timeout`` (mirrors :data:`swarmapp.run.runner.POLL_PEER_TIMEOUT_S`,
which ``--help`` does not import)."""


def _viewer(args: argparse.Namespace) -> ViewerOptions:
    if args.web_port is not None and not args.serve:
        raise ConfigError(f"--web-port needs --serve (the web viewer); got --web-port {args.web_port} without it")
    if args.grpc_port is not None and not (args.serve or args.spawn):
        raise ConfigError(f"--grpc-port needs --serve or --spawn; got --grpc-port {args.grpc_port} with neither")
    return ViewerOptions(
        rrd=args.rrd, spawn=args.spawn, serve=args.serve, web_port=args.web_port, grpc_port=args.grpc_port
    )


def _run(args: argparse.Namespace) -> int:
    from swarmapp.run.runner import RunOptions, run

    return run(RunOptions(
        scenario=args.scenario, rounds=args.rounds, tlog=args.tlog, summary=args.summary,
        viewer=_viewer(args), period_s=args.period, poll=args.poll, peer_timeout_s=args.peer_timeout,
    ))


def _ground_station(args: argparse.Namespace) -> int:
    from swarmapp.station.live import StationOptions, run_station

    return run_station(StationOptions(
        listen=args.listen, key_file=args.key_file, key_store=args.key_store, scenario=args.scenario,
        rounds=args.rounds,
        summary=args.summary, tlog=args.tlog, exit_on_silence_s=args.exit_on_silence,
        poll=args.poll, insecure=args.insecure, viewer=_viewer(args),
    ))


def _swarm(args: argparse.Namespace) -> int:
    from swarmapp.swarm.node import SwarmFaults, SwarmOptions, run_node

    faults = SwarmFaults(
        silent=tuple(SwarmFaults.parse_silent(t) for t in args.silent_uav or ()),
        die_mid_round=args.die_mid_round,
    )
    return run_node(SwarmOptions(
        scenario=args.scenario, connect=args.connect, key_file=args.key_file, key_store=args.key_store,
        rounds=args.rounds,
        poll=args.poll, peer_timeout_s=args.peer_timeout, start_round=args.start_round, faults=faults,
        autopilots=tuple(args.autopilot or ()), autopilot_tlog=args.autopilot_tlog,
        autopilot_mode=args.autopilot_mode, flight_summary=args.flight_summary,
    ))


def _replay(args: argparse.Namespace) -> int:
    from swarmapp.station.replay import ReplayOptions, run_replay

    return run_replay(ReplayOptions(
        tlog=args.tlog, scenario=args.scenario, key_file=args.key_file, key_store=args.key_store,
        summary=args.summary,
        viewer=_viewer(args),
    ))


def _keygen(args: argparse.Namespace) -> int:
    from swarmloc.errors import ConfigError

    if args.swarm is None:
        if args.file is None or args.rotate:
            raise ConfigError("keygen takes FILE, or --swarm SCENARIO DIR [--rotate]; got neither")
        from mavlink_bridge.signing import write_key_file

        write_key_file(args.file, overwrite=args.force)
        print(f"wrote a 32-byte signing key to {args.file} (mode 0600)")
        return 0
    if args.file is not None:
        raise ConfigError(f"keygen takes FILE or --swarm SCENARIO DIR, not both; got FILE {args.file!r}")
    from swarmapp.run.keys import keygen_swarm

    return keygen_swarm(args.swarm[0], args.swarm[1], rotate=args.rotate, force=args.force)


def _chaos(args: argparse.Namespace) -> int:
    from swarmapp.proving.chaos import run_chaos

    return run_chaos(quick=args.quick, out=args.out, cases=args.case, jobs=args.jobs)


def _bench(args: argparse.Namespace) -> int:
    if args.target == "localization":
        from localization import bench
    elif args.target == "geometry":
        from localization import geobench as bench
    elif args.target == "otfs":
        from otfs import bench
    elif args.target == "viz":
        from viz import bench
    elif args.target == "station":
        from swarmapp.proving import station_bench as bench
    elif args.target == "clocks":
        from scenarios import clock_bench as bench
    else:
        from swarmapp.proving import bench
    if args.case and args.target != "geometry":
        raise ConfigError(f"--case applies to bench geometry only; got --case with bench {args.target}")
    if args.case:
        bench.run(quick=args.quick, out=sys.stdout, cases=args.case)
    else:
        bench.run(quick=args.quick, out=sys.stdout)
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from otfs.abstract import regenerate

    given = {"links_per_node": args.links_per_node, "seed": args.seed}
    tables = regenerate(args.out, **{k: v for k, v in given.items() if v is not None})
    meta = tables.meta
    print(f"otfs-abstract tables: {meta['links']} links in {meta['seconds']:.0f} s")
    return 0


def _experiment(args: argparse.Namespace) -> int:
    from scenarios.studies import run_study

    return run_study(
        args.name, out=args.out, quick=args.quick, trials=args.trials, seed=args.seed, jobs=args.jobs,
        ranging=args.ranging, backend=args.backend, scheduler=args.scheduler,
    )


COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "run": _run,
    "ground-station": _ground_station,
    "swarm": _swarm,
    "replay": _replay,
    "keygen": _keygen,
    "chaos": _chaos,
    "bench": _bench,
    "calibrate": _calibrate,
    "experiment": _experiment,
}
"""Each command and the function that unpacks its arguments into typed options."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarmloc",
        description="Relative localization of a UAV swarm from OTFS ranging over MAVLink.",
    )
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def live_options(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--rrd", metavar="PATH", help="write the Rerun recording here")
        sp.add_argument("--tlog", metavar="PATH", help="write the raw MAVLink stream here")
        group = sp.add_mutually_exclusive_group()
        group.add_argument("--spawn", action="store_true", help="open a native Rerun viewer")
        group.add_argument("--serve", action="store_true", help="serve the Rerun web viewer")
        port_options(sp, web=True)

    def port_options(sp: argparse.ArgumentParser, *, web: bool) -> None:
        if web:
            sp.add_argument("--web-port", type=int, metavar="PORT",
                            help="web viewer's HTTP port with --serve (default 9090; 0 = a free one, printed)")
        else:
            sp.set_defaults(web_port=None)
        sp.add_argument("--grpc-port", type=int, metavar="PORT",
                        help="gRPC port: the served stream's with --serve (default 9877), the native viewer's "
                        "with --spawn (default 9876); 0 = a free one, printed")

    sp = sub.add_parser("run", help="run a scenario end to end (swarm + ground station)")
    sp.add_argument("scenario", nargs="?", default=None, help="scenario TOML (default: embedded)")
    sp.add_argument("--rounds", type=int, default=None, help="override the number of rounds")
    sp.add_argument("--period", type=float, default=None, metavar="S",
                    help="override the round period [rounds].period_s (e.g. a soak: --rounds 2000 --period 0.15)")
    sp.add_argument("--summary", metavar="FILE.json", help="also keep the station's per-round JSON")
    sp.add_argument(
        "--poll", action="store_true",
        help="the station polls each round (SWARM_POLL) once it is done with the previous one, instead of a "
        "free-running swarm: for a station slower than the period (e.g. swarm-1000 on a small machine)",
    )
    sp.add_argument(
        "--peer-timeout", type=float, default=None, metavar="S",
        help="each process stops when the other is silent this long (default: 3 periods + 2 s, at least 5 s; "
        f"with --poll at least {POLL_PEER_TIMEOUT_S:g} s, since a polled swarm waits while the station works)",
    )
    live_options(sp)

    sp = sub.add_parser("ground-station", help="receive, localize, track and record")
    sp.add_argument("--listen", default="udpin:127.0.0.1:14550", help="pymavlink address")
    sp.add_argument("--key-file", metavar="F", help="one shared signing key (64 hex characters)")
    sp.add_argument("--key-store", metavar="KEYS.json", help="a key per UAV (swarmloc keygen --swarm)")
    sp.add_argument("--scenario", default=None, help="scenario TOML for localization options")
    sp.add_argument("--rounds", type=int, default=None, help="stop after this many rounds")
    sp.add_argument("--summary", metavar="FILE.json", help="write every round's outcome here")
    sp.add_argument(
        "--exit-on-silence", type=float, default=None, metavar="S",
        help="stop cleanly when a swarm that was heard is silent for S seconds",
    )
    sp.add_argument("--poll", action="store_true", help="drive the swarm with SWARM_POLL")
    sp.add_argument(
        "--insecure", action="store_true",
        help="allow listening off loopback without a key (unsigned packets from anyone are accepted)",
    )
    live_options(sp)

    sp = sub.add_parser("swarm", help="the simulated swarm and its relay")
    sp.add_argument("scenario", help="scenario TOML")
    sp.add_argument("--connect", default="udpout:127.0.0.1:14550", help="pymavlink address")
    sp.add_argument("--key-file", metavar="F", help="one shared signing key (64 hex characters)")
    sp.add_argument("--key-store", metavar="KEYS.json", help="a key per UAV (swarmloc keygen --swarm)")
    sp.add_argument("--rounds", type=int, default=None, help="override the number of rounds")
    sp.add_argument("--poll", action="store_true", help="run a round only when polled")
    sp.add_argument(
        "--peer-timeout", type=float, default=5.0, metavar="S",
        help="stop cleanly when the ground station, once heard, is silent for S seconds",
    )
    sp.add_argument("--start-round", type=int, default=0, metavar="N", help="first round to run (a restart)")
    loop = sp.add_argument_group("the loop back to the UAVs (anchored scenarios)")
    loop.add_argument(
        "--autopilot", action="append", metavar="ID=udpout:HOST:PORT",
        help="forward UAV ID's estimates to this autopilot as common-dialect MAVLink (repeatable)",
    )
    loop.add_argument("--autopilot-tlog", metavar="DIR", help="write each forwarded stream as DIR/uav-ID.tlog")
    loop.add_argument(
        "--autopilot-mode", choices=["odometry", "gps-input", "vision"], default="odometry",
        help="ODOMETRY (default), GPS_INPUT or VISION_POSITION_ESTIMATE",
    )
    loop.add_argument("--flight-summary", metavar="FILE.json", help="write the onboard/flight errors here")
    faults = sp.add_argument_group("faults on purpose (swarmloc chaos)")
    faults.add_argument(
        "--silent-uav", action="append", metavar="UAV:FIRST:LAST",
        help="this UAV's radio is off in rounds FIRST..LAST (repeatable)",
    )
    faults.add_argument("--die-mid-round", type=int, metavar="R", help="kill the relay half-way through round R")

    sp = sub.add_parser("replay", help="re-run the ground station on a recorded .tlog")
    sp.add_argument("tlog", help="FILE.tlog")
    sp.add_argument("--rrd", metavar="PATH", help="write a Rerun recording of the replay")
    sp.add_argument("--scenario", default=None, help="scenario TOML for localization options")
    sp.add_argument("--key-file", metavar="F", help="signing key (default: FILE.key if present)")
    sp.add_argument("--key-store", metavar="KEYS.json", help="key store (default: FILE.keys.json if present)")
    sp.add_argument("--summary", metavar="FILE.json", help="write every round's outcome here")
    sp.add_argument("--spawn", action="store_true", help="open a native Rerun viewer")
    port_options(sp, web=False)
    sp.set_defaults(serve=False)

    sp = sub.add_parser(
        "keygen", help="write a 32-byte MAVLink signing key (64 hex chars), or a key per UAV (--swarm)",
    )
    sp.add_argument("file", nargs="?", default=None, help="one shared key")
    sp.add_argument(
        "--swarm", nargs=2, metavar=("SCENARIO", "DIR"),
        help="a key per UAV of SCENARIO, the station's and the relay's, and DIR/keys.json (all mode 0600)",
    )
    sp.add_argument("--rotate", action="store_true",
                    help="with --swarm: replace every key, one generation up (running processes switch)")
    sp.add_argument("--force", action="store_true", help="overwrite an existing file")

    sp = sub.add_parser("chaos", help="fault campaign")
    sp.add_argument("--quick", action="store_true", help="a few cases on a small swarm")
    sp.add_argument("--out", default=None, metavar="DIR", help="working directory and results (chaos.json/.csv)")
    sp.add_argument("--case", action="append", metavar="NAME", help="run only this case (repeatable)")
    sp.add_argument("--jobs", type=int, default=1, help="cases run at once after the clean reference")

    sp = sub.add_parser("bench", help="benchmarks (print tables)")
    sp.add_argument("target", choices=["localization", "geometry", "otfs", "mavlink", "viz", "station", "clocks"])
    sp.add_argument("--quick", action="store_true", help="a small, fast version")
    sp.add_argument("--case", action="append", metavar="NAME",
                    help="geometry only: run only this case (repeatable; no baro table), e.g. flat-knn-200")

    sp = sub.add_parser(
        "calibrate",
        help="regenerate the otfs-abstract link tables from the full OTFS simulation (~4 min)",
    )
    sp.add_argument("--out", default=None, metavar="FILE",
                    help="default: the packaged otfs/data/abstract.npz")
    sp.add_argument("--links-per-node", type=int, default=None,
                    help="links per (SNR, data/pilot, fractional delay) node (default 1536)")
    sp.add_argument("--seed", type=int, default=None, help="default: the packaged tables' seed")

    sp = sub.add_parser(
        "experiment",
        help="the paper's experiments and ours: CSV + PNG; curves 'paper (as printed)', "
        "'proposed (errata fixed)', MDS-MAP, MDS-MAP(P), 'ours: proposed + refinement'",
    )
    sp.add_argument("name", choices=["retention", "size", "isac", "clusters", "ablation", "timing", "geometry", "motion", "clocks"])
    sp.add_argument("--quick", action="store_true", help="CI-sized run")
    sp.add_argument("--out", default="out", help="output directory")
    sp.add_argument("--trials", type=int, default=None, help="trials per point")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--ranging", choices=["gaussian", "otfs"], default="gaussian")
    sp.add_argument("--jobs", type=int, default=-1, help="joblib n_jobs (-1 = all cores)")
    sp.add_argument(
        "--backend",
        default=None,
        help="joblib backend: loky (default), threading or multiprocessing",
    )
    sp.add_argument(
        "--scheduler",
        default=None,
        metavar="tcp://HOST:PORT | local:N",
        help="run the trials on a Dask cluster: a running scheduler, or N local worker "
        "processes (pip install -e '.[dask]'); same CSV as without it",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    restore_default_sigint()
    quiet_rerun_footer_notice()
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    # One BLAS thread for every command: the work is many small dense problems, run
    # beside other processes (station and swarm, trials); and the C heap keeps its freed
    # blocks for the next arrays. See swarmloc.entry.
    limit_blas_threads(1)
    tune_allocator()
    try:
        return int(COMMANDS[args.command](args) or 0)
    except SwarmlocError as exc:
        print(f"swarmloc {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"swarmloc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
