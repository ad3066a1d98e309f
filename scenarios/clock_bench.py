"""``swarmloc bench clocks``: the station's clock estimator, milliseconds per round.

For L = 50, 200 and 1000 (the swarms of ``experiment clocks``,
:data:`scenarios.clock_study.CLOCK_CASES`) a seeded swarm with TCXO clocks flies
``rounds`` polling rounds ``PERIOD_S`` apart through :func:`scenarios.air.poll_round`
(Gaussian ranging); each round's pseudo-ranges go to
:meth:`localization.clocks.ClockTracker.update`, and only that call is timed. The
table gives the median and the maximum over the rounds after the first (the first
round's prior is diagonal) and the round's pairs, and, as a check that the fast path
is the same estimator, the clock errors after the last round. Wall-clock
milliseconds: on a shared machine, run it quiet and say the load.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, TextIO

import numpy as np

__all__ = ["ClockBenchResult", "clock_rounds", "measure", "run"]

SIZES = (50, 200, 1000)


@dataclass(frozen=True)
class ClockBenchResult:
    """One size's per-round update times (seconds) and the final clock errors."""

    size: int
    update_s: list[float]
    pairs: int
    offset_rms_ns: float
    skew_rms_ppm: float
    offset_std_ns: float


def clock_rounds(n_uavs: int, rounds: int, *, seed: int = 0) -> tuple[Any, Iterator[tuple[float, np.ndarray, np.ndarray]]]:
    """A seeded still swarm of ``n_uavs`` with TCXO clocks (``experiment clocks``' case).

    Returns the :class:`scenarios.clocks.ClockModel` (its truth is the current round's)
    and an iterator of ``(t_s, ranges, slot_s)`` per round.
    """
    from localization.synthetic import box_swarm
    from scenarios.air import frame_seconds, poll_round, slot_times
    from scenarios.clock_study import CLOCK_CASES, OFFSET_STD_S, PERIOD_S, SIGMA_M, SKEW_STD_PPM
    from scenarios.clocks import ClockModel
    from scenarios.model import scenario_from_dict

    case = CLOCK_CASES[n_uavs]
    rng = np.random.default_rng(seed)
    truth = box_swarm(n_uavs, size_m=case["size"], rng=rng)
    sc = scenario_from_dict({
        "seed": seed,
        "swarm": {"size": n_uavs},
        "ranging": {"model": "gaussian", "sigma_m": SIGMA_M, "retention": 1.0, "max_range_m": case["radio"]},
        "clocks": {"model": "tcxo", "offset_std_s": OFFSET_STD_S, "skew_std_ppm": SKEW_STD_PPM},
    })
    clocks = ClockModel.from_scenario(sc)
    air, frame, vel = sc.rng("air"), frame_seconds(sc), np.zeros_like(truth)

    def gen() -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
        for r in range(rounds):
            clocks.advance(r * PERIOD_S)
            slot = slot_times(r, n_uavs, frame)
            m = poll_round(sc, truth, vel, air, slot_s=slot, clock_offsets_s=clocks.offsets_s, clock_skews=clocks.skews)
            yield r * PERIOD_S, m.ranges, slot

    return clocks, gen()


def measure(n_uavs: int, *, rounds: int, seed: int = 0) -> ClockBenchResult:
    """Time ``ClockTracker.update`` on ``rounds`` rounds of one swarm."""
    from localization.clocks import ClockTracker, gauge_free_rms
    from scenarios.clock_study import SIGMA_M

    clocks, gen = clock_rounds(n_uavs, rounds, seed=seed)
    tracker = ClockTracker()
    times: list[float] = []
    est = None
    for t, ranges, slot in gen:
        t0 = time.perf_counter()
        est = tracker.update(t, ranges, slot, SIGMA_M)
        times.append(time.perf_counter() - t0)
    assert est is not None
    return ClockBenchResult(
        size=n_uavs,
        update_s=times,
        pairs=est.pairs,
        offset_rms_ns=gauge_free_rms(est.offsets_s, clocks.offsets_s) * 1e9,
        skew_rms_ppm=gauge_free_rms(est.skews, clocks.skews) * 1e6,
        offset_std_ns=float(np.sqrt(np.mean(est.offset_std_s**2))) * 1e9,
    )


def write_table(results: list[ClockBenchResult], out: TextIO) -> None:
    """ms per update (median, max over the rounds after the first; round 1 apart)."""
    out.write(f"{'L':>5} {'rounds':>6} {'pairs':>6} {'ms/update':>10} {'max ms':>7} {'round 1 ms':>10} "
              f"{'offset RMS ns':>13} {'(claimed)':>9} {'skew RMS ppm':>12}\n")
    for r in results:
        steady = np.asarray(r.update_s[1:] or r.update_s)
        out.write(
            f"{r.size:>5} {len(r.update_s):>6} {r.pairs:>6} {1e3 * np.median(steady):>10.1f} "
            f"{1e3 * steady.max():>7.1f} {1e3 * r.update_s[0]:>10.1f} {r.offset_rms_ns:>13.3f} "
            f"{r.offset_std_ns:>9.3f} {r.skew_rms_ppm:>12.5f}\n"
        )
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    out.write(
        "\n(ms per ClockTracker.update, wall clock, one BLAS thread: median and max over the rounds after\n"
        " the first; round 1 = the first round, diagonal prior. Clock errors: gauge-free RMS after the last\n"
        f" round, the tracker's claimed sigma in brackets. Load average at the end: {load:.2f})\n"
    )


def run(*, quick: bool, out: TextIO, sizes: tuple[int, ...] = SIZES) -> list[ClockBenchResult]:
    """Print the clock benchmark to ``out`` (quick: 4 rounds, L = 1000 skipped)."""
    rounds = 4 if quick else 10
    chosen = tuple(n for n in sizes if not (quick and n > 200))
    out.write(f"Clock estimator (localization.clocks.ClockTracker), {rounds} rounds per size, still swarm\n\n")
    results = [measure(n, rounds=rounds) for n in chosen]
    write_table(results, out)
    return results
