"""``swarmloc bench geometry``: flat, wide, radio-limited swarms — accuracy, honesty, latency.

For each swarm of :data:`localization.synthetic.GEOMETRY_CASES` (σ = 1 m) and for the
paper's L = 50 cube at low retention, several seeded trials of the product default
``localize(ranges)``; per case, medians (and worst trial) of:

- RMSE over the localized UAVs (after the best rigid fit on them) against the CRLB of
  the same UAVs on the links used (truth, same gauge) — target ≤ 1.2 (≤ 2 worst);
- coverage, the fraction of UAVs localized, on graphs that are globally rigid — ≥ 0.9;
- silent errors: localized UAVs wrong by more than max(3 m, 5 × ``position_std_m``) — 0;
- mean (error / predicted std)² over localized UAVs — honest std gives ≈ 1 (0.5 … 2);
- wall-clock and CPU latency of one call, and the rigidity analysis' share of it.

Then what baro altitudes buy (:func:`run_baro`): flat 2 km × 2 km × 300 m swarms of 200
UAVs at 8, 10 and 14 links per UAV (a disc radius chosen per trial), where the relative
solution still has false localizations, localized from the ranges alone, with altitudes
(σ_h = 0.7 m, an unknown common offset) beside them, and with them and ``baro_growth``.

Prints Markdown tables. Speed is measured here, never in tests.
"""

from __future__ import annotations

import logging
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TextIO

import numpy as np

from swarmloc.validate import check_choice

from .crlb import localized_bound
from .metrics import localized_errors, silent_errors
from .pipeline import localize
from .rigidity import rigid_components
from .synthetic import box_swarm, geometry_case, measured_ranges, noisy_ranges, random_swarm
from .uniqueness import uniqueness

__all__ = ["BARO_DENSITIES", "CASES", "Trial", "baro_trial", "run", "run_baro", "trial"]

log = logging.getLogger(__name__)

SIGMA_M = 1.0
CASES = (
    "flat-radio-200",
    "flat-knn-200",
    "corridor-radio-200",
    "cube-radio-300",
    "flat-radio-500",
    "flat-radio-1000",
    "flat-knn-1000",
    "cube-50-r0.15",
    "cube-50-r0.2",
    "cube-50-r0.3",
)


@dataclass(frozen=True)
class Trial:
    """One seeded call of ``localize`` on one case, scored against the truth."""

    case: str
    seed: int
    L: int
    links_per_uav: float
    globally_rigid: bool
    coverage: float
    rmse_m: float
    crlb_m: float
    silent: int
    nees: float
    wall_s: float
    cpu_s: float
    rigidity_s: float
    start: str

    @property
    def ratio(self) -> float:
        return self.rmse_m / self.crlb_m if self.crlb_m > 0 else float("nan")


def _case(name: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng([zlib.crc32(name.encode()), seed])
    if name.startswith("cube-50-r"):
        truth = random_swarm(50, side_m=1000.0, rng=rng)
        return truth, noisy_ranges(truth, sigma_m=SIGMA_M, retention=float(name.split("-r")[1]), rng=rng)
    return geometry_case(name, sigma_m=SIGMA_M, rng=rng)


def trial(name: str, seed: int) -> Trial:
    """Run and score one trial."""
    truth, ranges = _case(name, seed)
    t0, c0 = time.perf_counter(), time.process_time()
    res = localize(ranges, range_sigma=SIGMA_M, random_state=seed)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = len(truth)
    loc = res.localized
    err = localized_errors(res.positions, truth, loc)
    std = res.position_std_m
    measured = np.isfinite(ranges) & ~np.eye(n, dtype=bool)
    if loc.sum() >= 4:
        bound = localized_bound(truth, measured, res.positions, loc, SIGMA_M)
        rmse = float(np.sqrt(np.nanmean(err[loc] ** 2)))
        nees = float(np.nanmean((err[loc] / std[loc]) ** 2))
    else:
        bound = rmse = nees = float("nan")
    comps, _ = rigid_components(measured)
    verdict = uniqueness(measured, comps)
    return Trial(
        case=name,
        seed=seed,
        L=n,
        links_per_uav=float(measured.sum() / n),
        globally_rigid=bool((verdict.status == "unique").all()),
        coverage=float(loc.mean()),
        rmse_m=rmse,
        crlb_m=bound,
        silent=silent_errors(err, std),
        nees=nees,
        wall_s=wall,
        cpu_s=cpu,
        rigidity_s=float(res.timings.get("rigidity", 0.0)),
        start=",".join(str(r["start"]) for r in res.info.get("refine", [])),
    )


def _table(trials: list[Trial]) -> str:
    head = (
        "| case | trials | links/UAV | RMSE/CRLB median (worst) | coverage min (rigid graphs) "
        "| silent errors | mean (err/std)² | latency ms median (max) | CPU ms | rigidity share |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    )
    lines = [head]
    for name in dict.fromkeys(t.case for t in trials):
        ts = [t for t in trials if t.case == name]
        ratio = np.array([t.ratio for t in ts])
        rigid_cov = [t.coverage for t in ts if t.globally_rigid]
        wall = np.array([t.wall_s for t in ts])
        lines.append(
            f"| {name} | {len(ts)} | {np.median([t.links_per_uav for t in ts]):.1f} | "
            f"{np.nanmedian(ratio):.2f} ({np.nanmax(ratio):.2f}) | "
            f"{(min(rigid_cov) if rigid_cov else float('nan')):.2f} ({len(rigid_cov)}) | "
            f"{sum(t.silent for t in ts)} | {np.nanmean([t.nees for t in ts]):.2f} | "
            f"{1e3 * np.median(wall):.0f} ({1e3 * wall.max():.0f}) | "
            f"{1e3 * np.median([t.cpu_s for t in ts]):.0f} | "
            f"{np.median([t.rigidity_s / t.wall_s for t in ts]):.0%} |"
        )
    return "\n".join(lines)


def run(
    *, quick: bool, out: TextIO, seeds: int | None = None, cases: Sequence[str] | None = None
) -> list[Trial]:
    """Measure and print the table (``quick``: the L <= 300 cases, 2 seeds each).

    ``cases`` (names from :data:`CASES`): only those, and not the baro table — to measure
    one case's latency, e.g. ``swarmloc bench geometry --case flat-knn-200``. The first
    case's first trial is localized once untimed before the trials (the process's warm-up).
    """
    for name in cases or ():
        check_choice("geometry bench case", name, CASES)
    picked = list(cases) if cases else [c for c in CASES if quick is False or not any(s in c for s in ("500", "1000"))]
    n_seeds = seeds if seeds is not None else (2 if quick else 10)
    t0 = time.perf_counter()
    # one untimed call first: a process's first localize pays its imports and first calls
    # (~0.4 s; a station pays them once, at its first round), which no trial should carry
    localize(_case(picked[0], 0)[1], range_sigma=SIGMA_M, random_state=0)
    trials = []
    for name in picked:
        for seed in range(n_seeds):
            trials.append(trial(name, seed))
        log.info("geometry bench %s done after %.1f s", name, time.perf_counter() - t0)
    out.write(
        f"geometry bench: sigma = {SIGMA_M:g} m, {n_seeds} seeds per case; RMSE over localized "
        "UAVs against the CRLB of the same UAVs on the links used\n\n"
    )
    out.write(_table(trials) + "\n\n")
    if not cases:
        run_baro(seeds=n_seeds, out=out)
    out.write(f"total bench time {time.perf_counter() - t0:.1f} s\n")
    return trials


BARO_DENSITIES = (8, 10, 14)
BARO_SIGMA_M = 0.7
BARO_OFFSET_M = 20.0


def _disc_with_degree(truth: np.ndarray, links_per_uav: float) -> np.ndarray:
    """The disc graph whose radius gives ``links_per_uav`` links per UAV on average."""
    n = len(truth)
    dist = np.linalg.norm(truth[:, None] - truth[None], axis=2)
    pairs = np.sort(dist[np.triu_indices(n, k=1)])
    mask = dist <= pairs[min(round(links_per_uav * n / 2), pairs.size) - 1]
    np.fill_diagonal(mask, False)
    return mask


def baro_trial(links_per_uav: float, seed: int) -> dict[str, dict[str, float]]:
    """One flat swarm, localized without and with baro altitudes; per variant: coverage,
    false localizations (wrong by > max(3 m, 5 σ_pred)), RMSE over the localized UAVs
    after the best rigid fit, its mean (err/std)², and the wall time."""
    rng = np.random.default_rng([zlib.crc32(b"baro"), int(links_per_uav), seed])
    truth = box_swarm(200, size_m=(2000.0, 2000.0, 300.0), rng=rng)
    truth[:, 2] = -truth[:, 2] - 100.0  # NED: the band 100-400 m above the datum
    mask = _disc_with_degree(truth, links_per_uav)
    ranges = measured_ranges(truth, mask, sigma_m=SIGMA_M, rng=rng)
    alt = -truth[:, 2] + BARO_OFFSET_M + BARO_SIGMA_M * rng.standard_normal(len(truth))
    out: dict[str, dict[str, float]] = {"links_per_uav": {"value": float(mask.sum() / len(truth))}}
    baro = {"altitudes": alt, "altitude_sigma": BARO_SIGMA_M}
    for name, kw in (("ranges", {}), ("ranges + baro", baro), ("ranges + baro, grown", {**baro, "baro_growth": True})):
        t0 = time.perf_counter()
        res = localize(ranges, range_sigma=SIGMA_M, random_state=seed, **kw)
        wall = time.perf_counter() - t0
        loc = res.localized
        err = localized_errors(res.positions, truth, loc)
        std = res.position_std_m
        out[name] = {
            "coverage": float(loc.mean()),
            "false": float(silent_errors(err, std)),
            "rmse_m": float(np.sqrt(np.nanmean(err[loc] ** 2))) if loc.sum() >= 4 else float("nan"),
            "nees1": float(np.nanmean((err[loc] / std[loc]) ** 2)) if loc.sum() >= 4 else float("nan"),
            "wall_s": wall,
        }
    return out


def run_baro(*, seeds: int, out: TextIO) -> list[tuple[int, int, dict[str, dict[str, float]]]]:
    """What baro buys on flat swarms at 8-14 links per UAV: a Markdown table."""
    rows = [(d, k, baro_trial(d, k)) for d in BARO_DENSITIES for k in range(seeds)]
    out.write(
        f"baro on flat swarms: L = 200, 2 km x 2 km x 300 m, range sigma {SIGMA_M:g} m, baro sigma "
        f"{BARO_SIGMA_M:g} m (unknown common offset), {seeds} seeds per density\n\n"
        "| links/UAV | variant | coverage mean (min) | false localizations (trials) | RMSE median | "
        "mean (err/std)² | latency median |\n|---:|---|---:|---:|---:|---:|---:|\n"
    )
    for d in BARO_DENSITIES:
        ts = [t for dd, _, t in rows if dd == d]
        lpu = np.median([t["links_per_uav"]["value"] for t in ts])
        for name in ("ranges", "ranges + baro", "ranges + baro, grown"):
            v = [t[name] for t in ts]
            cov = np.array([x["coverage"] for x in v])
            false = np.array([x["false"] for x in v])
            out.write(
                f"| {lpu:.1f} | {name} | {cov.mean():.2f} ({cov.min():.2f}) | {int(false.sum())} ({int((false > 0).sum())}) | "
                f"{np.nanmedian([x['rmse_m'] for x in v]):.3f} m | {np.nanmean([x['nees1'] for x in v]):.2f} | "
                f"{1e3 * np.median([x['wall_s'] for x in v]):.0f} ms |\n"
            )
    return rows


if __name__ == "__main__":  # python -m localization.geobench --baro SEEDS
    import sys

    from swarmloc.entry import limit_blas_threads, tune_allocator

    limit_blas_threads(1)
    tune_allocator()
    run_baro(seeds=int(sys.argv[2]) if len(sys.argv) > 2 else 10, out=sys.stdout)
