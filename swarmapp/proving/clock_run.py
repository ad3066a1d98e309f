"""The station's library path with TCXO clocks, recorded (issue 15): processor + recorder in process.

``swarmloc run`` refuses ``[clocks] model = "tcxo"`` until the wire carries signed
pseudo-ranges (branch ``wire``), so this drives
:class:`~swarmapp.station.processor.RoundProcessor` directly, as
:mod:`swarmapp.proving.station_bench` does: the default scenario (L = 50) with TCXO
clocks and ``otfs-abstract`` ranging (links with Doppler), the UAVs flying straight at
10 m/s, each round polled by :func:`scenarios.air.poll_round` at its slots and handed
over as an :class:`~mavlink_bridge.assembler.AssembledRound` with its Doppler and truth.
The station is given the simulation's clocks (``RoundProcessor.clock_truth``) so that
the recording holds the estimate's error too::

    python -m swarmapp.proving.clock_run out/clocks.rrd 30
    python -m swarmapp.proving.clock_run out/clocks-1000.rrd 12 --scenario swarm-1000 --background true
    python -m swarmapp.proving.clock_run out/ideal-1000.rrd 12 --scenario swarm-1000 --clocks ideal

``--scenario`` takes any scenario (its size, box, ranging, localization and period; the
UAVs fly straight lines through its box instead of its motion model, every measured link
is handed over: no reporting budget), ``--clocks`` its ``[clocks] model`` (default tcxo)
and ``--background`` its ``[clocks] background`` (true | false | auto; default: the
scenario's). Each round prints its clock path (``sync`` / ``propagated``), the station's
ms for the clocks, localization (``localize`` includes the clocks: both are before the
map) and the whole round, the station process's CPU ms (the clock worker's not counted),
and at the end the medians from round 2 on with the clock errors after ``--after``
rounds (10).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["record_clock_run"]


def record_clock_run(
    rrd: str | Path, *, rounds: int = 30, seed: int = 7, scenario: str = "default", clocks: str = "tcxo",
    background: bool | str | None = None,
) -> list[Any]:
    """Fly ``rounds`` rounds of ``scenario`` (name or path) through the station into ``rrd``;
    the outcomes. ``clocks`` / ``background`` set ``[clocks] model`` / ``background``
    (None: the scenario's). The default scenario is given ``otfs-abstract`` ranging."""
    from mavlink_bridge.assembler import AssembledRound
    from scenarios.air import frame_seconds, poll_round, slot_times
    from scenarios.clocks import ClockModel
    from scenarios.model import load_scenario
    from swarmapp.station.outputs import ViewerOptions, open_recorder
    from swarmapp.station.processor import RoundProcessor

    changes: dict[str, object] = {"clocks.model": clocks}
    if scenario == "default":
        changes["ranging.model"] = "otfs-abstract"
    if background is not None:
        changes["clocks.background"] = background
    sc = load_scenario(scenario).updated(changes)
    n, period, frame = sc.size, sc.rounds.period_s, frame_seconds(sc)
    rng = np.random.default_rng(seed)
    # the default scenario's cube flown as a 300 m band (this run's numbers since it was written)
    box = np.array([1000.0, 1000.0, 300.0]) if scenario == "default" else np.asarray(sc.volume.box_m)
    p0 = rng.uniform(0.0, 1.0, (n, 3)) * box
    heading = rng.normal(0.0, 1.0, (n, 3)) * np.array([1.0, 1.0, 0.2])
    vel = 10.0 * heading / np.linalg.norm(heading, axis=1, keepdims=True)
    model, air = ClockModel.from_scenario(sc), sc.rng("air")
    offsets, skews = (model.offsets_s, model.skews) if model is not None else (None, None)
    recorder = open_recorder(ViewerOptions(rrd=str(rrd)), sc)
    station = RoundProcessor(sc, recorder=recorder)
    if model is not None:
        station.clock_truth = lambda rnd: (model.offsets_s, model.skews)
    outcomes = []
    try:
        for r in range(int(rounds)):
            t = r * period
            if model is not None:
                model.advance(t)
                offsets, skews = model.offsets_s, model.skews
            p = p0 + vel * t
            slot = slot_times(r, n, frame)
            m = poll_round(sc, p, vel, air, slot_s=slot, clock_offsets_s=offsets, clock_skews=skews)
            rnd = dataclasses.replace(
                AssembledRound.from_ranges(r, m.ranges, truth_positions=p, truth_velocities=vel, sim_time_s=t),
                doppler_hz=m.doppler_hz,
            )
            cpu = time.process_time()
            outcomes.append(station.process(rnd))
            # the station process's own CPU (not the clock worker's): what the round cost its thread
            outcomes[-1].latency_s["station_cpu"] = time.process_time() - cpu
    finally:
        station.finish()
        recorder.close()
    return outcomes


def _line(o: Any) -> str:
    lat = o.latency_s
    kind = getattr(o.clocks, "kind", "-") if o.clocks is not None else "-"
    text = (
        f"round {o.round:3d} {o.status}  rmse {o.rmse_raw_m:.3f} m  clocks {kind:10s} "
        f"offset σ {o.clock_offset_std_ns:.3f} error {o.clock_offset_error_ns:.3f} ns  "
        f"skew σ {o.clock_skew_std_ppm:.5f} error {o.clock_skew_error_ppm:.5f} ppm  "
        f"range-rate {o.range_rate_rmse_raw_mps:.1f} -> {o.range_rate_rmse_mps:.1f} m/s  "
        f"ms: clocks {1e3 * lat.get('clocks', math.nan):.0f} localize {1e3 * lat.get('localize', math.nan):.0f} "
        f"total {1e3 * lat.get('total', math.nan):.0f} (CPU {1e3 * lat.get('station_cpu', math.nan):.0f})"
    )
    return text + (f"  ({o.clock_reason})" if o.clock_reason else "")


def summary(outcomes: list[Any], *, after: int = 10) -> str:
    """Medians from round 2 on (round 1 has no tracks) and the clock errors at round ``after``."""
    rest = outcomes[1:] or outcomes

    def med(key: str) -> float:
        return 1e3 * float(np.median([o.latency_s.get(key, math.nan) for o in rest]))

    k = min(after, len(outcomes)) - 1
    o = outcomes[k]
    kinds = [getattr(x.clocks, "kind", "-") if x.clocks is not None else "-" for x in outcomes]
    return (
        f"median ms over rounds 2-{len(outcomes)}: clocks {med('clocks'):.0f}  localize {med('localize'):.0f}  "
        f"total {med('total'):.0f}  station CPU {med('station_cpu'):.0f};  rmse median {np.nanmedian([x.rmse_raw_m for x in rest]):.3f} m;  "
        f"round {o.round + 1}: offset error {o.clock_offset_error_ns:.3f} ns (σ {o.clock_offset_std_ns:.3f}), "
        f"skew error {o.clock_skew_error_ppm:.5f} ppm;  paths: "
        + ", ".join(f"{kinds.count(x)} {x}" for x in sorted(set(kinds)))
    )


_OPTIONS = {"--scenario": "default", "--clocks": "tcxo", "--background": None, "--seed": "7", "--after": "10"}


def _parse(argv: list[str]) -> tuple[list[str], dict[str, str | None]]:
    """``RRD [ROUNDS]`` and the ``--name value`` options (the CLI's parser is ``swarmapp.cli``'s only)."""
    from swarmloc.errors import ConfigError

    pos, opts, it = [], dict(_OPTIONS), iter(argv)
    for a in it:
        if a in opts:
            value = next(it, None)
            if value is None:
                raise ConfigError(f"clock_run {a} needs a value")
            opts[a] = value
        elif a.startswith("--"):
            raise ConfigError(f"clock_run option must be one of {', '.join(_OPTIONS)}; got {a!r}")
        else:
            pos.append(a)
    if not 1 <= len(pos) <= 2:
        raise ConfigError(f"clock_run takes RRD [ROUNDS]; got {pos}")
    if opts["--background"] not in (None, "true", "false", "auto"):
        raise ConfigError(f"clock_run --background must be true, false or auto; got {opts['--background']!r}")
    return pos, opts


def main(argv: list[str]) -> int:
    from swarmloc.entry import limit_blas_threads
    from swarmloc.errors import SwarmlocError

    try:
        pos, opts = _parse(argv)
    except SwarmlocError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    limit_blas_threads(1)
    bg = opts["--background"]
    background = None if bg is None else {"true": True, "false": False}.get(bg, "auto")
    outcomes = record_clock_run(pos[0], rounds=int(pos[1]) if len(pos) > 1 else 30, seed=int(opts["--seed"]),
                                scenario=str(opts["--scenario"]), clocks=str(opts["--clocks"]), background=background)
    for o in outcomes:
        print(_line(o))
    print(summary(outcomes, after=int(opts["--after"])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
