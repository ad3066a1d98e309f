"""``swarmloc bench station``: where a ground-station round's time goes, per stage.

For each case (a packaged scenario at L = 50, 200 and 1000) the simulated swarm
(:class:`swarmapp.swarm.node.SwarmNode`) makes ``rounds`` consecutive rounds; each is
framed and signed as the relay sends it, then run through the station's receive
path in this process — :class:`~mavlink_bridge.framing.PacketDecoder` and
:class:`~mavlink_bridge.assembler.RoundAssembler` (**decode + assemble**) — and
:meth:`~swarmapp.station.processor.RoundProcessor.process` with a ``.rrd`` recorder
and, where the scenario has a world frame, the uplink framed and signed. The stages
are the processor's own ``latency_s`` (``localize`` — warm or cold, as the round
went — ``track``, ``score`` (against the simulation's truth), ``record``,
``total``; ``other`` is the rest of ``total``) plus decode + assemble and the uplink's
framing and signing, timed here. No socket: the bench measures the station's work, not the kernel's.

Each stage is reported as the median and the maximum over the rounds after the
first (the station's steady state), the first round apart (a cold start, no
tracks), and the station's time per round against two yardsticks: the ranging air
time of one polling round, L × the OTFS frame time (57.9 µs at the paper's
numerics), and the round period. Wall-clock milliseconds — on a shared machine, run it quiet — and
the station process's CPU time per round (``cpu``), which waiting for a core does not add to.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

__all__ = ["StationCase", "measure_case", "run"]

STAGES = ("decode", "localize", "track", "score", "record", "uplink", "other", "total", "cpu")
"""Wall-clock stages, then ``cpu``: the station process's CPU time for the round, all its threads
(decode + process + uplink, ``time.process_time``; worker processes beside it — the score's
CRLB, the warm covariance's recompute — not counted): on a shared machine the wall
stages include the time the station waited for a core, its CPU time does not."""


@dataclass(frozen=True)
class StationCase:
    """One benchmark case: a packaged scenario (or a path), optionally changed."""

    label: str
    scenario: str
    changes: dict[str, object] = field(default_factory=dict)


CASES = (
    StationCase("L=50 default", "default"),
    StationCase("L=200 flat-knn", "flat-knn"),
    StationCase("L=1000 swarm-1000", "swarm-1000"),
)


@dataclass
class CaseResult:
    """Per-round stage times (seconds) of one case, and what the rounds did."""

    label: str
    size: int
    air_time_s: float
    period_s: float
    stages: dict[str, list[float]]
    paths: list[str]
    localized: list[int]
    rmse_m: list[float]
    crlb_m: list[float]


def _scenario(case: StationCase, rounds: int) -> Any:
    from scenarios.model import load_scenario

    scenario = load_scenario(case.scenario)
    return scenario.updated({"rounds.count": rounds, **case.changes})


def measure_case(case: StationCase, *, rounds: int, workdir: Path) -> CaseResult:
    """Run ``rounds`` rounds of ``case`` through the station in this process."""
    from mavlink_bridge import framing, messages
    from mavlink_bridge.assembler import RoundAssembler
    from scenarios.air import frame_seconds
    from swarmapp.station.outputs import ViewerOptions, open_recorder
    from swarmapp.station.processor import RoundProcessor, max_uavs
    from swarmapp.swarm.node import SwarmNode

    scenario = _scenario(case, rounds)
    key = bytes(range(32))
    encoder = framing.PacketEncoder(system_id=1, component_id=191, key=key)
    decoder = framing.PacketDecoder(key=key)
    uplink_encoder = framing.PacketEncoder(system_id=255, component_id=190, key=key)
    uplink_s: list[float] = []

    def on_uplink(msgs: list[Any]) -> None:
        t = time.perf_counter()
        uplink_encoder.encode(msgs)
        uplink_s.append(time.perf_counter() - t)

    recorder = open_recorder(ViewerOptions(rrd=str(workdir / f"{scenario.size}.rrd")), scenario)
    processor = RoundProcessor(scenario, recorder=recorder, on_uplink=on_uplink)
    assembler = RoundAssembler(timeout_s=scenario.network.assembly_timeout_s, max_uavs=max_uavs(scenario))
    node = SwarmNode(scenario)
    stages: dict[str, list[float]] = {name: [] for name in STAGES}
    paths: list[str] = []
    localized: list[int] = []
    outcomes: list[Any] = []
    try:
        for r in range(rounds):
            wire = encoder.encode(node.make_round(r).packets)
            now = float(r) * scenario.rounds.period_s
            t0, c0 = time.perf_counter(), time.process_time()
            done = []
            for msg in decoder.feed_many(wire):
                if not isinstance(msg, messages.Heartbeat | messages.Poll):
                    done += assembler.add(msg, now)
            done += assembler.poll(now)
            t_decode = time.perf_counter() - t0
            if len(done) != 1 or done[0].round != r:
                raise AssertionError(f"{case.label}: round {r} did not assemble alone: {[d.round for d in done]}")
            n_uplink = len(uplink_s)
            out = processor.process(done[0], now_s=now)
            lat = out.latency_s
            up = sum(uplink_s[n_uplink:])
            stages["decode"].append(t_decode)
            stages["localize"].append(lat.get("localize", math.nan))
            stages["track"].append(lat.get("track", math.nan))
            stages["record"].append(lat.get("record", math.nan))
            stages["uplink"].append(up if len(uplink_s) > n_uplink else math.nan)
            stages["score"].append(lat.get("score", math.nan))
            named = sum(v for k, v in lat.items() if k in ("localize", "track", "score", "record"))
            stages["other"].append(lat["total"] - named)
            stages["total"].append(t_decode + lat["total"] + up)
            stages["cpu"].append(time.process_time() - c0)
            paths.append("failed" if out.status != "ok" else out.path.split(":")[0])
            localized.append(int(out.localized))
            outcomes.append(out)
            processor.wait_for_score()  # outside the timed stages: every round scored against its own bound
    finally:
        processor.finish()
        recorder.close()
    return CaseResult(
        label=case.label,
        size=scenario.size,
        air_time_s=scenario.size * frame_seconds(scenario),
        period_s=float(scenario.rounds.period_s),
        stages=stages,
        paths=paths,
        localized=localized,
        rmse_m=[float(o.rmse_raw_m) for o in outcomes],
        crlb_m=[float(o.crlb_m) for o in outcomes],  # read at the end: a large swarm's is filled in late
    )


def _ms(values: list[float]) -> str:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if not a.size:
        return f"{'-':>15}"
    return f"{1e3 * np.median(a):>7.1f} ({1e3 * a.max():>5.0f})"


def write_table(results: list[CaseResult], out: TextIO) -> None:
    """The per-stage table: median (max) ms over the rounds after the first, then round 0."""
    out.write(f"{'case':<20} {'rounds':>6} " + " ".join(f"{s:>15}" for s in STAGES)
              + f" {'air ms':>7} {'tot/air':>8} {'tot/period':>10} {'round 0 ms':>11}\n")
    for res in results:
        steady = {k: v[1:] for k, v in res.stages.items()}
        total = np.median(np.asarray(steady["total"])) if steady["total"] else math.nan
        out.write(
            f"{res.label:<20} {len(res.paths):>6} " + " ".join(_ms(steady[s]) for s in STAGES)
            + f" {1e3 * res.air_time_s:>7.1f} {total / res.air_time_s:>8.2f} {total / res.period_s:>10.3f}"
            + f" {1e3 * res.stages['total'][0]:>11.0f}\n"
        )
    out.write(
        "\n(ms per round, wall clock: median (max) over the rounds after the first; round 0 = the cold first\n"
        " round. decode = framing + CRC + signature + validation + assembly; localize = the processor's\n"
        " localize stage (warm or cold as the round went); uplink = framing + signing the SWARM_NAV_ESTIMATEs\n"
        " ('-': no world frame, no uplink); air = L x the OTFS frame time, one ranging round's air time;\n"
        " tot/air and tot/period: median station time per round over the air time and the round period;\n"
        " cpu = the station process's CPU time for the round, decode to uplink, without its worker processes)\n\n"
    )
    out.write(f"{'case':<20} {'localize paths (rounds)':<40} {'localized':>10} {'RMSE m':>8} {'RMSE/CRLB':>10}\n")
    for res in results:
        counts: dict[str, int] = {}
        for p in res.paths:
            counts[p] = counts.get(p, 0) + 1
        text = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
        rmse, crlb = np.asarray(res.rmse_m, dtype=float), np.asarray(res.crlb_m, dtype=float)
        ok = np.isfinite(rmse) & np.isfinite(crlb) & (crlb > 0)
        med = float(np.median(rmse[ok])) if ok.any() else math.nan
        ratio = float(np.median(rmse[ok] / crlb[ok])) if ok.any() else math.nan
        out.write(f"{res.label:<20} {text:<40} {int(np.median(res.localized)):>10} {med:>8.3f} {ratio:>10.3f}\n")
    out.write("(medians over all rounds; RMSE = the round's map over its localized UAVs after the best rigid fit,\n"
              " CRLB = the bound of the graph the station localized)\n")


def run(*, quick: bool, out: TextIO, cases: tuple[StationCase, ...] = CASES) -> list[CaseResult]:
    """Print the station benchmark to ``out`` (quick: fewer rounds, L = 1000 skipped)."""
    rounds = 4 if quick else 12
    chosen = cases[:2] if quick else cases
    out.write(f"Ground-station round, stage by stage ({rounds} rounds per case, in-process, signed)\n\n")
    results = []
    with tempfile.TemporaryDirectory(prefix="swarmloc-bench-station-") as tmp:
        for case in chosen:
            results.append(measure_case(case, rounds=rounds, workdir=Path(tmp)))
    write_table(results, out)
    return results
