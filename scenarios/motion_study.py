"""``swarmloc experiment motion``: links measured at their own slot time, and the fix.

A polling round lasts L frame times (L · 57.9 µs: 2.9 ms at L = 50, 58 ms at
L = 1000). Each UAV transmits in its slot of the round's order
(:func:`scenarios.air.slot_times`), so link rx ← tx is measured at the transmitter's
slot time, and the two directions of a pair up to a round apart. Per swarm size and
speed, seeded trials of three variants on the same swarm and the same noise draws:

- ``snapshot``: every link at the round's start (what the simulation did before);
- ``timed``: each link at its slot time, localized as if it were at the start;
- ``compensated``: the timed links brought to the start with velocities known to
  ``VELOCITY_STD_MPS`` per axis (what a station's tracks give), their σ widened by
  that uncertainty (:func:`localization.ranges.ranges_at_epoch`).

Positions are scored at the round's start: RMSE over the localized UAVs after the best
rigid fit on them, and the CRLB of the same UAVs in the same gauge, for the links and σ
each variant hands to ``localize`` (σ = 0.37 m per direction, the OTFS frame's ranging σ at 25 dB). UAVs fly
in random horizontal directions at the asked speed (pairs close at up to twice it).
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .trials import StudyOutput, run_parallel, trial_rng, write_csv

__all__ = ["MOTION_CASES", "motion_study"]

FRAME_S = 32 / 552.3e3
"""One transmit slot: the default OTFS frame N/Δf."""
SIGMA_M = 0.37
VELOCITY_STD_MPS = 0.3
"""Per-axis std of the velocities used for the compensation (a station's tracks after a
few rounds: ~0.1–0.3 m/s on the default scenario)."""
MOTION_CASES: dict[int, dict[str, Any]] = {
    # L: the swarm box (metres) and radio range (metres; inf = every pair)
    50: {"size": (1000.0, 1000.0, 300.0), "radio": np.inf},
    200: {"size": (2000.0, 2000.0, 300.0), "radio": 450.0},
    1000: {"size": (3000.0, 3000.0, 300.0), "radio": 300.0},
}
SPEEDS = (10.0, 20.0)
VARIANTS = ("snapshot", "timed", "compensated")


def _directed_ranges(p: np.ndarray, v: np.ndarray, slot: np.ndarray, mask: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Ranges ``[rx, tx]`` at ``slot[tx]`` (zeros = all at the start), noise added."""
    from scenarios.air import link_geometry

    d = link_geometry(p, v, slot)[0] + noise
    out = np.where(mask, np.maximum(d, 0.0), np.inf)
    np.fill_diagonal(out, 0.0)
    return out


def _motion_trial(point: int, trial: int, seed: int, n_uavs: int, speed: float) -> list[dict[str, Any]]:
    from localization import localize
    from localization.crlb import localized_bound
    from localization.metrics import localized_errors
    from localization.ranges import ranges_at_epoch, symmetrized_sigma
    from localization.synthetic import box_swarm, radio_graph
    from scenarios.air import slot_times

    rng = trial_rng(seed, point, trial)
    case = MOTION_CASES[n_uavs]
    truth = box_swarm(n_uavs, size_m=case["size"], rng=rng)
    heading = rng.uniform(0, 2 * np.pi, n_uavs)
    vel = speed * np.column_stack([np.cos(heading), np.sin(heading), np.zeros(n_uavs)])
    mask = radio_graph(truth, case["radio"]) if np.isfinite(case["radio"]) else ~np.eye(n_uavs, dtype=bool)
    noise = SIGMA_M * rng.standard_normal((n_uavs, n_uavs))
    slots = slot_times(trial, n_uavs, FRAME_S)
    v_known = vel + VELOCITY_STD_MPS * rng.standard_normal(vel.shape)
    rows = []
    for variant in VARIANTS:
        d = _directed_ranges(truth, vel, np.zeros(n_uavs) if variant == "snapshot" else slots, mask, noise)
        sigma: Any = SIGMA_M
        if variant == "compensated":
            d, sigma = ranges_at_epoch(d, slots, truth, v_known, SIGMA_M, velocity_std_mps=VELOCITY_STD_MPS)
        t0 = time.perf_counter()
        res = localize(d, range_sigma=sigma, random_state=trial)
        wall = time.perf_counter() - t0
        loc = res.localized
        err = localized_errors(res.positions, truth, loc)
        rmse = float(np.sqrt(np.nanmean(err[loc] ** 2))) if loc.sum() >= 4 else float("nan")
        bound = localized_bound(truth, mask, res.positions, loc, symmetrized_sigma(d, sigma))
        rows.append({
            "L": n_uavs,
            "speed_mps": speed,
            "round_ms": n_uavs * FRAME_S * 1e3,
            "trial": trial,
            "variant": variant,
            "links_per_uav": float(mask.sum() / n_uavs),
            "coverage": float(loc.mean()),
            "rmse_m": rmse,
            "crlb_m": bound,
            "rmse_over_crlb": rmse / bound if bound > 0 else float("nan"),
            "latency_s": wall,
        })
    return rows


def motion_study(
    out_dir: Path,
    *,
    quick: bool = False,
    trials: int | None = None,
    seed: int = 0,
    n_jobs: int = -1,
    progress: bool = False,
    ranging: str = "gaussian",
    scheduler: str | None = None,
) -> StudyOutput:
    """Snapshot vs timed vs compensated links at L = 50, 200, 1000 and 10, 20 m/s; CSV + figure.

    ``ranging`` is accepted for the CLI's uniformity; the ranges are Gaussian.
    """
    from viz.figures import plot_motion

    del ranging
    sizes = (50, 200) if quick else tuple(MOTION_CASES)
    reps = trials if trials is not None else (1 if quick else 4)
    tasks = []
    for point, (n, speed) in enumerate((n, s) for n in sizes for s in SPEEDS):
        tasks += [(point, t, seed, n, speed) for t in range(reps)]
    rows = run_parallel(_motion_trial, tasks, n_jobs=n_jobs, description="motion", progress=progress, scheduler=scheduler)
    csv_path = write_csv(out_dir / "motion.csv", rows)
    png_path = out_dir / "motion.png"
    plot_motion(rows, png_path)
    return StudyOutput(csv_path=csv_path, png_path=png_path, rows=rows)


def motion_table(rows: list[dict[str, Any]]) -> str:
    """Median RMSE and CRLB per (L, speed, variant), and each variant over the snapshot."""
    lines = [
        "| L | round | speed | snapshot RMSE / CRLB (coverage) | timed | compensated | timed / snapshot | compensated / snapshot |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    keys = sorted({(r["L"], r["speed_mps"]) for r in rows})
    for n, s in keys:
        med = {}
        for v in VARIANTS:
            sel = [r for r in rows if r["L"] == n and r["speed_mps"] == s and r["variant"] == v]
            with warnings.catch_warnings():  # a variant that localized nothing: NaN, said as coverage 0
                warnings.simplefilter("ignore", RuntimeWarning)
                med[v] = (
                    float(np.nanmedian([r["rmse_m"] for r in sel])),
                    float(np.nanmedian([r["crlb_m"] for r in sel])),
                    float(np.mean([r["coverage"] for r in sel])),
                )
        cells = " | ".join(f"{med[v][0]:.3f} / {med[v][1]:.3f} m ({med[v][2]:.2f})" for v in VARIANTS)
        lines.append(
            f"| {n} | {n * FRAME_S * 1e3:.1f} ms | {s:g} m/s | {cells} | "
            f"{med['timed'][0] / med['snapshot'][0]:.2f} | {med['compensated'][0] / med['snapshot'][0]:.2f} |"
        )
    return "\n".join(lines)
