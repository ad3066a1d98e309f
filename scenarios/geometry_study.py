"""``swarmloc experiment geometry``: every method on flat, wide and compact swarms, by density.

Swarms of L UAVs uniform in a flat box (an altitude band of 300 m over kilometres) or in
a cube, each pair measured when closer than a radio range chosen per trial so that the
swarm has the asked mean number of links per UAV (6 … 40), σ = 1 m. Per trial and
method: the RMSE over the UAVs the method claims (``localized``) against the CRLB of
the same UAVs on the links the map used, the coverage (fraction localized), the
false-localization rate (localized UAVs wrong by more than max(3 m, 5 × their
predicted std)) and, as the paper reports it, the gauge-free RMSE over every placed
UAV against the CRLB of the largest rigid part. With distance-limited links, spectral
clustering finds spatial clusters — the setting the paper's pipeline was made for.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from .trials import StudyOutput, run_parallel, trial_rng, write_csv

__all__ = ["GEOMETRIES", "GEOMETRY_CURVES", "geometry_study"]

GEOMETRIES: dict[str, tuple[float, float, float]] = {
    "flat": (2000.0, 2000.0, 300.0),
    "cube": (1000.0, 1000.0, 1000.0),
}
GEOMETRY_CURVES: dict[str, dict[str, Any]] = {
    # label (what a reader sees: CSV, legend, docs): localize() options
    "paper (as printed)": {"method": "paper", "refine": False},
    "proposed (errata fixed)": {"method": "proposed", "refine": False},
    "MDS-MAP": {"method": "mds-map", "refine": False},
    "MDS-MAP(P)": {"method": "mds-map-p", "refine": False},
    "paper + refinement": {"method": "paper", "refine": True},
    "ours: proposed + refinement": {"method": "proposed", "refine": True},
    "ours: patch-sync + refinement": {"method": "patch-sync", "refine": True},
}
"""The paper's pipeline as printed and with its errata fixed, and both baselines, as
their own maps; the refinement (ours) from the printed map, from the errata-fixed one
(the product default) and from the patch-synchronization start."""
DENSITIES = (6, 8, 10, 14, 20, 30, 40)
QUICK_DENSITIES = (8, 14, 30)
SIGMA_M = 1.0


def _radio_graph_with_degree(truth: np.ndarray, links_per_uav: float) -> np.ndarray:
    """The disc graph whose radius gives ``links_per_uav`` links per UAV on average."""
    n = len(truth)
    dist = np.linalg.norm(truth[:, None] - truth[None], axis=2)
    iu = np.triu_indices(n, k=1)
    pairs = np.sort(dist[iu])
    radius = pairs[min(round(links_per_uav * n / 2), pairs.size) - 1]
    mask = dist <= radius
    np.fill_diagonal(mask, False)
    return mask


def _geometry_trial(
    point: int, trial: int, seed: int, geometry: str, n_uavs: int, links_per_uav: float, curves: tuple[str, ...]
) -> list[dict[str, Any]]:
    from localization import localize
    from localization.crlb import localized_bound, relative_rmse_bound
    from localization.metrics import gauge_free_rmse, localized_errors, silent_errors
    from localization.rigidity import rigid_components
    from localization.synthetic import box_swarm, measured_ranges
    from localization.uniqueness import uniqueness

    rng = trial_rng(seed, point, trial)
    truth = box_swarm(n_uavs, size_m=GEOMETRIES[geometry], rng=rng)
    mask = _radio_graph_with_degree(truth, links_per_uav)
    ranges = measured_ranges(truth, mask, sigma_m=SIGMA_M, rng=rng)
    comps, _ = rigid_components(mask)
    graph = uniqueness(mask, comps)
    core = comps[0] if comps else np.arange(0)
    bound = float(relative_rmse_bound(truth[core], mask[np.ix_(core, core)], SIGMA_M)) if core.size else float("inf")
    base = {
        "geometry": geometry,
        "L": n_uavs,
        "links_per_uav": float(mask.sum() / n_uavs),
        "target_links_per_uav": links_per_uav,
        "trial": trial,
        "globally_rigid": bool((graph.status == "unique").all()),
        "unique_by_graph": float((graph.status == "unique").mean()),
        "crlb_m": bound,
    }
    rows = []
    for label in curves:
        t0 = time.perf_counter()
        error = ""
        try:
            res = localize(ranges, range_sigma=SIGMA_M, random_state=trial, **GEOMETRY_CURVES[label])
            loc = res.localized
            err = localized_errors(res.positions, truth, loc)
            rmse_loc = float(np.sqrt(np.nanmean(err[loc] ** 2))) if loc.sum() >= 4 else float("nan")
            bound_loc = localized_bound(truth, mask, res.positions, loc, SIGMA_M)
            false = silent_errors(err, res.position_std_m)
            placed = np.isfinite(res.positions[:, 0])
            gf = gauge_free_rmse(res.positions, truth, components=res.components) if placed.sum() >= 4 else float("nan")
            coverage = float(loc.mean())
            start = ",".join(str(r["start"]) for r in res.info.get("refine", []))
        except ValueError as exc:  # a SwarmlocError: this trial failed for this method
            rmse_loc = gf = bound_loc = float("nan")
            false, coverage, start, error = 0, 0.0, "", str(exc)
        rows.append(
            base
            | {
                "method": label,
                "coverage": coverage,
                "false_localized": false,
                "false_rate": false / n_uavs,
                "rmse_localized_m": rmse_loc,
                "crlb_localized_m": bound_loc,
                "rmse_localized_over_crlb": rmse_loc / bound_loc if np.isfinite(bound_loc) and bound_loc > 0 else float("nan"),
                "rmse_gauge_free_m": gf,
                "start_kept": start,
                "latency_s": time.perf_counter() - t0,
                "error": error,
            }
        )
    return rows


def geometry_study(
    out_dir: Path,
    *,
    quick: bool = False,
    trials: int | None = None,
    seed: int = 0,
    n_jobs: int = -1,
    progress: bool = False,
    ranging: str = "gaussian",
    n_uavs: int | None = None,
    scheduler: str | None = None,
) -> StudyOutput:
    """Sweep links per UAV for the flat and the cube geometry; CSV + figure.

    ``scheduler``: a Dask cluster for the trials (:func:`scenarios.trials.run_parallel`).
    ``ranging`` is accepted for the CLI's uniformity; the study's ranges are Gaussian
    (σ = 1 m) so that the geometry, not the radio, is what varies.
    """
    from viz.figures import plot_geometry

    del ranging
    densities = QUICK_DENSITIES if quick else DENSITIES
    n = n_uavs if n_uavs is not None else (80 if quick else 200)
    reps = trials if trials is not None else (1 if quick else 10)
    curves = tuple(GEOMETRY_CURVES)
    tasks = []
    point = 0
    for geometry in GEOMETRIES:
        for k in densities:
            for t in range(reps):
                tasks.append((point, t, seed, geometry, n, float(k), curves))
            point += 1
    rows = run_parallel(
        _geometry_trial, tasks, n_jobs=n_jobs, description="geometry", progress=progress, scheduler=scheduler
    )
    csv_path = write_csv(out_dir / "geometry.csv", rows)
    png_path = out_dir / "geometry.png"
    plot_geometry(rows, png_path)
    return StudyOutput(csv_path=csv_path, png_path=png_path, rows=rows)
