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
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["record_clock_run"]


def record_clock_run(rrd: str | Path, *, rounds: int = 30, seed: int = 7) -> list[Any]:
    """Fly ``rounds`` rounds through the station into ``rrd``; the outcomes."""
    from mavlink_bridge.assembler import AssembledRound
    from scenarios.air import frame_seconds, poll_round, slot_times
    from scenarios.clocks import ClockModel
    from scenarios.model import load_scenario
    from swarmapp.station.outputs import ViewerOptions, open_recorder
    from swarmapp.station.processor import RoundProcessor

    sc = load_scenario("default").updated({"clocks.model": "tcxo", "ranging.model": "otfs-abstract"})
    n, period, frame = sc.size, sc.rounds.period_s, frame_seconds(sc)
    rng = np.random.default_rng(seed)
    p0 = rng.uniform(0.0, 1.0, (n, 3)) * np.array([1000.0, 1000.0, 300.0])
    heading = rng.normal(0.0, 1.0, (n, 3)) * np.array([1.0, 1.0, 0.2])
    vel = 10.0 * heading / np.linalg.norm(heading, axis=1, keepdims=True)
    clocks, air = ClockModel.from_scenario(sc), sc.rng("air")
    recorder = open_recorder(ViewerOptions(rrd=str(rrd)), sc)
    station = RoundProcessor(sc, recorder=recorder)
    station.clock_truth = lambda rnd: (clocks.offsets_s, clocks.skews)
    outcomes = []
    try:
        for r in range(int(rounds)):
            t = r * period
            clocks.advance(t)
            p = p0 + vel * t
            slot = slot_times(r, n, frame)
            m = poll_round(sc, p, vel, air, slot_s=slot, clock_offsets_s=clocks.offsets_s, clock_skews=clocks.skews)
            rnd = dataclasses.replace(
                AssembledRound.from_ranges(r, m.ranges, truth_positions=p, truth_velocities=vel, sim_time_s=t),
                doppler_hz=m.doppler_hz,
            )
            outcomes.append(station.process(rnd))
    finally:
        station.finish()
        recorder.close()
    return outcomes


def main(argv: list[str]) -> int:
    from swarmloc.entry import limit_blas_threads

    limit_blas_threads(1)
    rounds = int(argv[1]) if len(argv) > 1 else 30
    for o in record_clock_run(argv[0], rounds=rounds):
        print(
            f"round {o.round:3d} {o.status}  rmse {o.rmse_raw_m:.3f} m  offset σ {o.clock_offset_std_ns:.3f} "
            f"error {o.clock_offset_error_ns:.3f} ns  skew σ {o.clock_skew_std_ppm:.5f} error "
            f"{o.clock_skew_error_ppm:.5f} ppm  range-rate {o.range_rate_rmse_raw_mps:.1f} -> "
            f"{o.range_rate_rmse_mps:.1f} m/s"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
