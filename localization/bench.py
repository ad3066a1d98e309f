"""``swarmloc bench localization``: accuracy and latency of every method.

For each swarm size L and retention ratio (σ = 1 m, L UAVs uniform in a 1000 m cube,
links kept at random, :mod:`localization.synthetic`), several seeded trials; per
method: median gauge-free RMSE, median RMSE / CRLB, median wall-clock latency of one
``localize`` call (and its process CPU time, which is less disturbed by other jobs on a
shared machine) and the latency's ratio to the polling round's air time L × 57.9 µs
(one OTFS frame per UAV, DESIGN.md §5). The unrefined rows are each method's own map
(``refine=False``; only "paper" is the paper's algorithm as printed); the last row is the
product default, ``localize(ranges)`` (``method="proposed"``, refined).
Prints a Markdown table.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import TextIO

import numpy as np
from threadpoolctl import threadpool_limits

from .crlb import relative_rmse_bound
from .metrics import gauge_free_rmse
from .options import METHOD_LABELS
from .pipeline import localize
from .synthetic import noisy_ranges, random_swarm

__all__ = ["FRAME_TIME_S", "BenchRow", "measure", "run"]

log = logging.getLogger(__name__)

FRAME_TIME_S = 57.9e-6
SIGMA_M = 1.0
SIDE_M = 1000.0
RETENTIONS = (0.3, 0.5, 0.8, 1.0)
# (method, refine) rows, in table order.
ROWS = (
    ("paper", False),
    ("proposed", False),
    ("proposed-fix", False),
    ("mds-map", False),
    ("mds-map-p", False),
    ("proposed", True),
)


@dataclass(frozen=True)
class BenchRow:
    """Medians over the seeds of one (L, retention, method, refine) cell."""

    L: int
    retention: float
    method: str
    refine: bool
    rmse_m: float
    rmse_over_crlb: float
    latency_s: float
    cpu_s: float
    unplaced: float

    @property
    def air_ratio(self) -> float:
        """Latency over the round's air time L × 57.9 µs (≤ 1 = keeps up in real time)."""
        return self.latency_s / (self.L * FRAME_TIME_S)


def measure(L: int, retention: float, seeds: int) -> list[BenchRow]:
    """Run every row of the table for one (L, retention) cell over ``seeds`` seeds."""
    acc: dict[tuple[str, bool], list[tuple[float, float, float, float, int]]] = {r: [] for r in ROWS}
    for seed in range(seeds):
        rng = np.random.default_rng([L, round(100 * retention), seed])
        truth = random_swarm(L, side_m=SIDE_M, rng=rng)
        ranges = noisy_ranges(truth, sigma_m=SIGMA_M, retention=retention, rng=rng)
        with threadpool_limits(limits=1):  # as localize does; spin-waits hurt on a shared box
            bound = relative_rmse_bound(truth, ranges, SIGMA_M)
        for method, refine in ROWS:
            t0, c0 = time.perf_counter(), time.process_time()
            res = localize(ranges, method=method, refine=refine, range_sigma=SIGMA_M)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            err = gauge_free_rmse(res.positions, truth, components=res.components)
            acc[(method, refine)].append((err, err / bound, dt, dc, res.unplaced.size))
    rows = []
    for (method, refine), vals in acc.items():
        v = np.array(vals, dtype=np.float64)
        med = np.median(v, axis=0)
        rows.append(BenchRow(L, retention, method, refine, *med))
    return rows


def _table(rows: list[BenchRow]) -> str:
    head = (
        "| L | retention | method | refine | RMSE (m) | RMSE/CRLB | latency (ms) | CPU (ms) "
        "| latency/air time | unplaced |\n"
        "|---:|---:|---|---|---:|---:|---:|---:|---:|---:|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r.L} | {r.retention:.1f} | {METHOD_LABELS[r.method]} | {'yes' if r.refine else 'no'} | "
            f"{r.rmse_m:.3g} | {r.rmse_over_crlb:.3g} | {1e3 * r.latency_s:.1f} | "
            f"{1e3 * r.cpu_s:.1f} | {r.air_ratio:.2f} | {r.unplaced:g} |"
        )
    return "\n".join(lines)


def run(*, quick: bool, out: TextIO) -> None:
    """Measure and print the table (``quick``: L = 50 only, 2 seeds, for CI)."""
    plan = [(50, 2)] if quick else [(50, 7), (200, 5), (1000, 3)]
    t0 = time.perf_counter()
    rows: list[BenchRow] = []
    for L, seeds in plan:
        for retention in RETENTIONS:
            rows.extend(measure(L, retention, seeds))
            log.info("bench L=%d retention=%.1f done after %.1f s", L, retention, time.perf_counter() - t0)
    seeds_txt = ", ".join(f"L={L}: {s}" for L, s in plan)
    out.write(
        f"localization bench: sigma = {SIGMA_M:g} m, uniform {SIDE_M:g} m cube, random link "
        f"retention; medians over seeds ({seeds_txt}); RMSE gauge-free (best rigid fit); "
        f"air time = L x {1e6 * FRAME_TIME_S:.1f} us\n\n"
    )
    out.write(_table(rows) + "\n\n")
    out.write(f"total bench time {time.perf_counter() - t0:.1f} s\n")
