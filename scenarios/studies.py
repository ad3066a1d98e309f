"""The paper's experiments (DESIGN.md §7) behind ``swarmloc experiment``.

Each study is a grid of independent trials. A trial draws its own generator from
``SeedSequence([seed, point, trial])``, and the rows are put back in task order
before anything is aggregated, so a run is deterministic for a seed whatever the
number of workers, where they run, or the order they finish in.

Trials run locally through :class:`joblib.Parallel` (``n_jobs``, and the CLI's
``--backend``), or on a Dask distributed cluster with ``scheduler=`` (the CLI's
``--scheduler``): ``"tcp://HOST:PORT"`` connects to a running scheduler,
``"local:N"`` starts a :class:`distributed.LocalCluster` of N single-threaded worker
processes for the run (``pip install -e '.[dask]'``). Each trial is one task;
a worker that dies takes its running trials with it and the scheduler runs them
again elsewhere (``distributed.scheduler.allowed-failures``, 3 by default), so the
sweep goes on. Workers must be able to import this package (the same install).

Every study writes ``<name>.csv`` (one row per trial and curve) and
``<name>.png`` into the output directory and returns the paths.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from localization.paper import DEVIATIONS
from swarmloc.errors import ConfigError

from .geometry_study import geometry_study
from .motion_study import motion_study
from .trials import StudyOutput, run_parallel, trial_rng, write_csv

__all__ = [
    "ABLATION_CURVES",
    "RETENTION_CURVES",
    "StudyOutput",
    "ablation_study",
    "clusters_study",
    "isac_study",
    "retention_study",
    "run_study",
    "size_study",
    "start_counts",
    "timing_study",
]

log = logging.getLogger(__name__)

SIDE_M = 1000.0
"""Cube side of the paper's swarm (Fig. 4/5)."""

PAPER = "paper (as printed)"
PROPOSED = "proposed (errata fixed)"
OURS = "ours: proposed + refinement"

RETENTION_CURVES: dict[str, dict[str, Any]] = {
    # label (what a reader sees: CSV, legends, docs): localize() keyword arguments
    PAPER: {"method": "paper", "refine": False},
    PROPOSED: {"method": "proposed", "refine": False},
    "proposed-Fix k=6 (errata fixed)": {"method": "proposed-fix", "refine": False},
    "MDS-MAP": {"method": "mds-map", "refine": False},
    "MDS-MAP(P)": {"method": "mds-map-p", "refine": False},
    "paper + refinement": {"method": "paper", "refine": True},
    OURS: {"method": "proposed", "refine": True},
}
"""The curves of Fig. 4/5: the paper's algorithm as printed, the same pipeline with
the errata fixed (eigengap k and k = 6), the two baselines (as their papers give
them), all without refinement; then the global refinement (ours) started from the
printed map, and from the errata-fixed one (our default)."""


ABLATION_RETENTIONS = (0.5, 0.8)
ABLATION_CURVES: dict[str, dict[str, Any]] = {
    PAPER: {"method": "paper", "refine": False},
    **{
        f"printed + {name}": {"method": "paper", "refine": False, "paper_deviations": (name,)}
        for name in DEVIATIONS
    },
    "printed + all of proposed's deviations": {
        "method": "paper",
        "refine": False,
        "paper_deviations": tuple(d for d in DEVIATIONS if d != "so3"),
    },
    PROPOSED: {"method": "proposed", "refine": False},
}
"""The ablation: the printed algorithm, each deviation of ``"proposed"`` switched on
alone (:data:`localization.paper.DEVIATIONS`), all of them together, and
``"proposed"`` itself."""


def _curve_options(label: str) -> dict[str, Any]:
    if label in RETENTION_CURVES:
        return RETENTION_CURVES[label]
    if label in ABLATION_CURVES:
        return ABLATION_CURVES[label]
    raise ConfigError(
        f"curve must be one of {sorted(RETENTION_CURVES) + sorted(ABLATION_CURVES)}; got {label!r}"
    )


def _median_by(rows: list[dict[str, Any]], keys: Sequence[str], value: str) -> dict[tuple, float]:
    """Median of ``value`` over the rows sharing ``keys`` (NaN and inf, i.e. failures, excluded)."""
    groups: dict[tuple, list[float]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in keys), []).append(float(row[value]))
    out = {}
    for key, vals in groups.items():
        v = np.asarray(vals)
        v = v[np.isfinite(v)]
        out[key] = float(np.median(v)) if v.size else float("nan")
    return out


# ---------------------------------------------------------------- ranges


def _ranges_for(
    positions: np.ndarray, *, ranging: str, sigma_m: float, retention: float, rng: np.random.Generator
) -> tuple[np.ndarray, float]:
    """A symmetric measured range matrix and the noise σ the refinement should assume.

    ``gaussian``: iid N(0, σ²) on every kept link (the benchmark's model).
    ``otfs``: each kept unordered link ranged once through :func:`otfs.simulate_links`
    at the paper's OTFS parameters (static swarm, zero radial speed); undetected
    links are missing. The assumed σ is then what the link model achieves at that
    SNR and data/pilot ratio (:func:`otfs.sweep.achieved_range_sigma_m`: 0.518 m at
    the defaults), not the delay CRLB (0.372 m), which the receiver does not reach.
    """
    from localization.synthetic import noisy_ranges, true_ranges

    if ranging == "gaussian":
        return noisy_ranges(positions, sigma_m=sigma_m, retention=retention, rng=rng), sigma_m
    from otfs import OtfsConfig, simulate_links
    from otfs.sweep import achieved_range_sigma_m

    cfg = OtfsConfig()
    d = true_ranges(positions)
    n = len(positions)
    iu = np.triu_indices(n, k=1)
    keep = rng.random(iu[0].size) < retention
    links = simulate_links(d[iu][keep], np.zeros(int(keep.sum())), cfg, rng=rng)
    r = np.full((n, n), np.inf)
    np.fill_diagonal(r, 0.0)
    vals = np.full(iu[0].size, np.inf)
    vals[keep] = links.range_m
    r[iu] = vals
    r[iu[1], iu[0]] = vals
    return r, achieved_range_sigma_m(cfg)


def _anchors(positions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Four random UAVs that are not close to coplanar (the paper's known anchors)."""
    from localization.procrustes import planarity

    n = len(positions)
    for _ in range(100):
        a = rng.choice(n, size=4, replace=False)
        if planarity(positions[a]) > 0.05:
            return np.sort(a)
    return np.arange(4)


def _score(
    res: Any, truth: np.ndarray, anchors: np.ndarray
) -> tuple[float, float, float]:
    """Gauge-free RMSE, the paper's 4-anchor RMSE, and the fraction of nodes placed."""
    from localization.metrics import anchor_rmse, gauge_free_rmse

    placed = 1.0 - len(res.unplaced) / len(truth)
    if len(res.components) != 1 or len(res.unplaced):
        # several frames, or holes: no single rigid fit exists for the whole swarm
        gf = gauge_free_rmse(res.positions, truth, components=res.components)
        return gf, float("nan"), placed
    gf = gauge_free_rmse(res.positions, truth)
    return gf, anchor_rmse(res.positions, truth, anchors), placed


# ---------------------------------------------------------------- Fig. 4 / Fig. 5


def _localization_trial(
    point: int,
    trial: int,
    seed: int,
    n_uavs: int,
    retention: float,
    ranging: str,
    sigma_m: float,
    curves: tuple[str, ...],
) -> list[dict[str, Any]]:
    from localization import localize
    from localization.crlb import relative_rmse_bound
    from localization.rigidity import rigid_components
    from localization.synthetic import random_swarm

    rng = trial_rng(seed, point, trial)
    truth = random_swarm(n_uavs, side_m=SIDE_M, rng=rng)
    ranges, sigma = _ranges_for(truth, ranging=ranging, sigma_m=sigma_m, retention=retention, rng=rng)
    anchors = _anchors(truth, rng)
    measured = np.isfinite(ranges) & ~np.eye(n_uavs, dtype=bool)
    # The bound of the largest rigid part (a node on < 3 links has no finite bound and
    # is unplaced by every method; the RMSEs below are over placed nodes too).
    comps, _ = rigid_components(measured)
    core = comps[0] if comps else np.arange(0)
    bound = (
        float(relative_rmse_bound(truth[core], measured[np.ix_(core, core)], sigma))
        if core.size
        else float("inf")
    )
    base = {
        "L": n_uavs,
        "retention": retention,
        "trial": trial,
        "ranging": ranging,
        "links": int(measured.sum() // 2),
        "rigid_core": len(core),
        "range_sigma_m": sigma,
        "crlb_m": bound,
    }
    rows = []
    for label in curves:
        kwargs = _curve_options(label)
        t0 = time.perf_counter()
        error = ""
        try:
            res = localize(ranges, random_state=trial, range_sigma=sigma, **kwargs)
            gf, a4, placed = _score(res, truth, anchors)
            # which start the refinement kept, per rigid component (names as the pipeline gives them)
            start = ";".join(str(r["start"]) for r in res.info.get("refine", []))
        except ValueError as exc:  # a SwarmlocError: this trial failed for this method
            gf, a4, placed, error, start = float("nan"), float("nan"), 0.0, str(exc), ""
        latency = time.perf_counter() - t0
        rows.append(
            base
            | {
                "method": label,
                "localize_method": kwargs["method"],
                "refine": bool(kwargs.get("refine", True)),
                "refine_start": start,
                "rmse_gauge_free_m": gf,
                "rmse_anchor4_m": a4,
                "placed_fraction": placed,
                "rmse_over_crlb": gf / bound if np.isfinite(bound) and bound > 0 else float("nan"),
                "latency_s": latency,
                "error": error,
            }
        )
    return rows


def _localization_sweep(
    *,
    name: str,
    sizes: Sequence[int],
    retentions: Sequence[float],
    trials: int,
    seed: int,
    ranging: str,
    sigma_m: float,
    curves: Sequence[str],
    n_jobs: int,
    progress: bool,
    scheduler: str | None = None,
) -> list[dict[str, Any]]:
    tasks = []
    point = 0
    for n in sizes:
        for r in retentions:
            for t in range(trials):
                tasks.append((point, t, seed, int(n), float(r), ranging, sigma_m, tuple(curves)))
            point += 1
    return run_parallel(
        _localization_trial, tasks, n_jobs=n_jobs, description=name, progress=progress,
        scheduler=scheduler,
    )


def start_counts(rows: list[dict[str, Any]], keys: Sequence[str]) -> list[dict[str, Any]]:
    """How often the refinement kept each start, per curve and ``keys`` (e.g. retention).

    One row per (curve, *keys, start) with ``trials`` = trials whose refined map came
    from that start (a trial with several rigid components counts once per
    component); the names are whatever the pipeline's ``info["refine"][k]["start"]``
    gave (e.g. "method" = the clustered map itself, "edm", "mds-map").
    """
    counts: dict[tuple, int] = {}
    for row in rows:
        for start in filter(None, str(row.get("refine_start", "")).split(";")):
            key = (row["method"], *(row[k] for k in keys), start)
            counts[key] = counts.get(key, 0) + 1
    return [
        dict(zip(("method", *keys, "start", "trials"), (*key, n), strict=True))
        for key, n in sorted(counts.items(), key=lambda kv: tuple(map(str, kv[0])))
    ]


def retention_study(
    out_dir: Path,
    *,
    quick: bool = False,
    trials: int | None = None,
    seed: int = 0,
    ranging: str = "gaussian",
    sigma_m: float = 1.0,
    n_jobs: int = -1,
    progress: bool = True,
    scheduler: str | None = None,
) -> StudyOutput:
    """Fig. 4: RMSE vs retention 0.2…1.0 at L = 50 for every curve, with the CRLB."""
    from viz.figures import plot_rmse_vs_retention

    retentions = [0.2, 0.5, 1.0] if quick else [round(0.2 + 0.1 * i, 1) for i in range(9)]
    trials = trials or (3 if quick else 50)
    rows = _localization_sweep(
        name="retention", sizes=[50], retentions=retentions, trials=trials, seed=seed,
        ranging=ranging, sigma_m=sigma_m, curves=list(RETENTION_CURVES), n_jobs=n_jobs,
        progress=progress, scheduler=scheduler,
    )
    csv_path = write_csv(out_dir / "retention.csv", rows)
    starts = write_csv(out_dir / "retention_starts.csv", start_counts(rows, ["retention"]))
    png_path = out_dir / "retention.png"
    gf = _median_by(rows, ["method", "retention"], "rmse_gauge_free_m")
    a4 = _median_by(rows, ["method", "retention"], "rmse_anchor4_m")
    crlb = _median_by(rows, ["retention"], "crlb_m")
    curves = {m: [gf[(m, r)] for r in retentions] for m in RETENTION_CURVES}
    curves |= {f"{m}, 4-anchor": [a4[(m, r)] for r in retentions] for m in (PAPER, "MDS-MAP")}
    plot_rmse_vs_retention(
        retentions,
        curves,
        crlb=[crlb[(r,)] for r in retentions],
        ylabel="median RMSE (m), gauge-free unless marked",
        title=f"L = 50, {ranging} ranging, {trials} trials per point",
        path=png_path,
    )
    return StudyOutput(csv_path, png_path, rows, extra=(starts,))


def size_study(
    out_dir: Path,
    *,
    quick: bool = False,
    trials: int | None = None,
    seed: int = 0,
    ranging: str = "gaussian",
    sigma_m: float = 1.0,
    n_jobs: int = -1,
    progress: bool = True,
    scheduler: str | None = None,
) -> StudyOutput:
    """Fig. 5: RMSE over retention × swarm size, one heatmap per curve."""
    from viz.figures import plot_rmse_heatmaps

    sizes = [20, 50] if quick else [20, 50, 100, 200]
    retentions = [0.3, 1.0] if quick else [0.2, 0.3, 0.4, 0.6, 0.8, 1.0]
    trials = trials or (2 if quick else 10)
    rows = _localization_sweep(
        name="size", sizes=sizes, retentions=retentions, trials=trials, seed=seed,
        ranging=ranging, sigma_m=sigma_m, curves=list(RETENTION_CURVES), n_jobs=n_jobs,
        progress=progress, scheduler=scheduler,
    )
    csv_path = write_csv(out_dir / "size.csv", rows)
    starts = write_csv(out_dir / "size_starts.csv", start_counts(rows, ["L", "retention"]))
    png_path = out_dir / "size.png"
    gf = _median_by(rows, ["method", "L", "retention"], "rmse_gauge_free_m")
    crlb = _median_by(rows, ["L", "retention"], "crlb_m")
    grids = {
        m: np.array([[gf[(m, n, r)] for r in retentions] for n in sizes]) for m in RETENTION_CURVES
    }
    grids["CRLB"] = np.array([[crlb[(n, r)] for r in retentions] for n in sizes])
    plot_rmse_heatmaps(
        retentions, sizes, grids,
        title=f"median gauge-free RMSE (m), {ranging} ranging, {trials} trials per cell",
        path=png_path,
    )
    return StudyOutput(csv_path, png_path, rows, extra=(starts,))


# ---------------------------------------------------------------- Fig. 6


ISAC_RECEIVERS = {"pilot-only (paper)": False, "data-aided": True}
"""Fig. 6 receivers: channel estimated from the embedded pilot alone (the paper), and
one decision-directed re-estimate from the whole decided frame (ours, beside it)."""


def _isac_trial(point: int, seed: int, ratio_db: float, n_links: int, receiver: str) -> list[dict[str, Any]]:
    from otfs import OtfsConfig
    from otfs.sweep import sweep_data_to_pilot

    cfg = OtfsConfig(data_aided=ISAC_RECEIVERS[receiver])
    # the paper's Fig. 6 swarm: links 10 … 1800 m, UAV-like radial speeds
    rows = sweep_data_to_pilot([ratio_db], n_links, cfg, trial_rng(seed, point, 0), workers=1)
    return [{"receiver": receiver} | row for row in rows]


def isac_study(
    out_dir: Path,
    *,
    quick: bool = False,
    trials: int | None = None,
    seed: int = 0,
    n_jobs: int = -1,
    progress: bool = True,
    scheduler: str | None = None,
) -> StudyOutput:
    """Fig. 6: BER and ranging RMSE vs data/pilot power −20…0 dB, with theory lines.

    ``trials`` here is the number of links (frames) per data/pilot point; both
    receivers see the same links (same seed per point).
    """
    from viz.figures import plot_isac

    ratios = [-20.0, -10.0, -5.0, 0.0] if quick else [float(x) for x in range(-20, 1)]
    n_links = trials or (2000 if quick else 20000)
    tasks = [(p, seed, r, n_links, rx) for rx in ISAC_RECEIVERS for p, r in enumerate(ratios)]
    rows = run_parallel(
        _isac_trial, tasks, n_jobs=n_jobs, description="isac", progress=progress, scheduler=scheduler
    )
    csv_path = write_csv(out_dir / "isac.csv", rows)
    png_path = out_dir / "isac.png"
    by = {rx: [r for r in rows if r["receiver"] == rx] for rx in ISAC_RECEIVERS}
    paper, aided = by["pilot-only (paper)"], by["data-aided"]
    plot_isac(
        ratios,
        [r["ber"] for r in paper],
        [r["range_rmse_m"] for r in paper],
        ber_theory=[r["ber_theory"] for r in paper],
        ranging_crlb_m=[r["range_crlb_m"] for r in paper],
        label="pilot-only (paper)",
        extra={"data-aided": ([r["ber"] for r in aided], [r["range_rmse_m"] for r in aided])},
        title=f"OTFS ISAC trade-off, {n_links} links per point (M = N = 32, 25 dB pilot SNR)",
        path=png_path,
    )
    return StudyOutput(csv_path, png_path, rows)


# ---------------------------------------------------------------- the printed algorithm, ablated


def ablation_study(
    out_dir: Path,
    *,
    quick: bool = False,
    trials: int | None = None,
    seed: int = 0,
    ranging: str = "gaussian",
    sigma_m: float = 1.0,
    n_jobs: int = -1,
    progress: bool = True,
    scheduler: str | None = None,
) -> StudyOutput:
    """Each deviation of "proposed" from the printed algorithm switched on alone.

    L = 50, retention 0.5 and 0.8, the same swarms and ranges for every row
    (same seeds as Fig. 4's points would not be: the point index differs).
    """
    from viz.figures import plot_ablation

    trials = trials or (2 if quick else 50)
    rows = _localization_sweep(
        name="ablation", sizes=[20 if quick else 50], retentions=list(ABLATION_RETENTIONS),
        trials=trials, seed=seed, ranging=ranging, sigma_m=sigma_m,
        curves=list(ABLATION_CURVES), n_jobs=n_jobs, progress=progress, scheduler=scheduler,
    )
    csv_path = write_csv(out_dir / "ablation.csv", rows)
    png_path = out_dir / "ablation.png"
    gf = _median_by(rows, ["method", "retention"], "rmse_gauge_free_m")
    table = {m: [gf[(m, r)] for r in ABLATION_RETENTIONS] for m in ABLATION_CURVES}
    plot_ablation(
        table, list(ABLATION_RETENTIONS),
        title=f"L = {rows[0]['L']}, {ranging} ranging, median of {trials} trials",
        path=png_path,
    )
    return StudyOutput(csv_path, png_path, rows)


# ---------------------------------------------------------------- coarse timing

TIMING_SNRS_DB = (0.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 20.0, 25.0, 30.0)


def _timing_trial(point: int, seed: int, snr_db: float, n_links: int, timing: str) -> list[dict[str, Any]]:
    from otfs import OtfsConfig, simulate_links
    from otfs.config import SPEED_OF_LIGHT
    from otfs.theory import range_crlb_m
    from otfs.timing import acquire

    cfg = OtfsConfig(pilot_snr_db=snr_db, timing=timing)
    rng = trial_rng(seed, point, 0)
    d = rng.uniform(10.0, 2000.0, n_links)
    v = rng.uniform(-30.0, 30.0, n_links)
    nu = -v * cfg.carrier_hz / SPEED_OF_LIGHT
    acq = acquire(d / SPEED_OF_LIGHT, cfg, rng, snr_db=snr_db, doppler_hz=nu)
    u = d / SPEED_OF_LIGHT / cfg.sample_period_s
    err = (acq.offset_samples + cfg.timing_backoff_samples - np.round(u))[acq.locked]
    far = d > cfg.wrap_m
    links = simulate_links(d[far], v[far], cfg, rng=rng, workers=1)
    det = links.detected
    rerr = links.range_m[det] - d[far][det]
    slip = np.abs(rerr) >= cfg.delay_bin_m
    fine = rerr[~slip]
    crlb = float(range_crlb_m(cfg, snr_db))
    rmse = float(np.sqrt(np.mean(fine**2))) if fine.size else float("nan")
    return [
        {
            "timing": timing,
            "pilot_snr_db": snr_db,
            "preamble_sample_snr_db": float(snr_db) + 10 * np.log10(
                (1 + cfg.data_symbols * cfg.data_to_pilot) / (cfg.N * cfg.M)
            ) + cfg.preamble_power_db,
            "links": n_links,
            "lock_probability": float(acq.locked.mean()),
            "integer_error_rate": float(np.mean(err != 0)) if err.size else float("nan"),
            "integer_error_max": int(np.abs(err).max()) if err.size else -1,
            "far_links": int(far.sum()),
            "far_detected_fraction": float(det.mean()) if det.size else float("nan"),
            "far_whole_sample_errors": int(slip.sum()),
            "far_aliased": int(np.sum(np.abs(rerr) >= cfg.wrap_m / 2)),
            "far_range_rmse_m": rmse,
            "range_crlb_m": crlb,
            "far_rmse_over_crlb": rmse / crlb,
        }
    ]


def timing_study(
    out_dir: Path,
    *,
    quick: bool = False,
    trials: int | None = None,
    seed: int = 0,
    n_jobs: int = -1,
    progress: bool = True,
    scheduler: str | None = None,
) -> StudyOutput:
    """Coarse acquisition from the waveform (and its fast model) per pilot SNR.

    ``trials`` = links per SNR (10–2000 m, ±30 m/s): lock probability and integer
    error of the acquisition alone; then the links beyond the 543 m wrap through the
    whole receiver: detections, whole-sample slips, aliased ranges, RMSE vs CRLB.
    """
    from viz.figures import plot_timing

    snrs = (0.0, 8.0, 12.0, 25.0) if quick else TIMING_SNRS_DB
    n_links = trials or (500 if quick else 20000)
    tasks = [(p, seed, s, n_links, t) for t in ("waveform", "fast") for p, s in enumerate(snrs)]
    rows = run_parallel(
        _timing_trial, tasks, n_jobs=n_jobs, description="timing", progress=progress,
        scheduler=scheduler,
    )
    csv_path = write_csv(out_dir / "timing.csv", rows)
    png_path = out_dir / "timing.png"
    plot_timing(rows, title=f"coarse timing, {n_links} links per SNR", path=png_path)
    return StudyOutput(csv_path, png_path, rows)


# ---------------------------------------------------------------- Fig. 2 / 3


def clusters_study(
    out_dir: Path,
    *,
    quick: bool = False,
    trials: int | None = None,
    seed: int = 0,
    ranging: str = "gaussian",
    sigma_m: float = 1.0,
    n_jobs: int = -1,
    progress: bool = True,
    scheduler: str | None = None,
) -> StudyOutput:
    """Figs. 2/3: one swarm's cluster memberships, per-cluster maps and the merged map,
    for the paper as printed (``clusters.png``) and errata fixed (``clusters-proposed.png``)."""
    from localization import localize
    from localization.completion import complete_ranges
    from localization.mds import classical_mds
    from localization.metrics import align, gauge_free_rmse
    from localization.options import LocalizeOptions
    from localization.paper import PAPER_RANK, paper_cluster_map
    from localization.ranges import as_range_matrix
    from localization.synthetic import random_swarm
    from viz.figures import plot_cluster_snapshot
    from viz.recording import SwarmRecorder

    del trials, n_jobs, progress, scheduler  # one swarm, one figure each
    opts = LocalizeOptions()
    rng = trial_rng(seed, 0, 0)
    n = 50
    retention = 0.5
    truth = random_swarm(n, side_m=SIDE_M, rng=rng)
    ranges, sigma = _ranges_for(truth, ranging=ranging, sigma_m=sigma_m, retention=retention, rng=rng)
    sym = as_range_matrix(ranges)
    refined = localize(ranges, method="proposed", refine=True, random_state=seed, range_sigma=sigma)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    results = {}
    paths = {PAPER: out_dir / "clusters.png", PROPOSED: out_dir / "clusters-proposed.png"}
    for label, method in ((PAPER, "paper"), (PROPOSED, "proposed")):
        res = localize(ranges, method=method, refine=False, random_state=seed, range_sigma=sigma)
        results[label] = res
        cluster_maps = []
        for k, members in enumerate(res.clusters):
            sub = sym[np.ix_(members, members)]
            if method == "paper":
                local = paper_cluster_map(
                    sub, rank=PAPER_RANK, lam=opts.completion_lam,
                    max_iter=opts.completion_max_iter, rng=trial_rng(seed, 1, k),
                )
            else:
                local = classical_mds(complete_ranges(sub))
            cluster_maps.append(align(local, truth[members]))
        merged = align(res.positions, truth)
        plot_cluster_snapshot(
            truth,
            res.clusters,
            public_nodes=res.public_nodes,
            cluster_maps=cluster_maps,
            merged=merged,
            title=f"{label}: L = {n}, retention {retention}, k = {len(res.clusters)} clusters, "
            f"merged map {gauge_free_rmse(res.positions, truth):.3g} m",
            path=paths[label],
        )
        rows += [
            {
                "pipeline": label,
                "cluster": k,
                "size": len(m),
                "members": " ".join(map(str, m)),
                "local_map_rmse_m": float(
                    np.sqrt(np.nanmean(np.sum((cluster_maps[k] - truth[m]) ** 2, 1)))
                ),
            }
            for k, m in enumerate(res.clusters)
        ]
        rows.append(
            {
                "pipeline": label,
                "cluster": "merged",
                "size": n - len(res.unplaced),
                "members": "",
                "local_map_rmse_m": gauge_free_rmse(res.positions, truth),
            }
        )
    rows.append(
        {
            "pipeline": OURS,
            "cluster": "refined",
            "size": n - len(refined.unplaced),
            "members": "",
            "local_map_rmse_m": gauge_free_rmse(refined.positions, truth),
        }
    )
    rrd_path = out_dir / "clusters.rrd"
    with SwarmRecorder(rrd_path=rrd_path, num_uavs=n) as rec:
        maps = [(results[PAPER], PAPER), (results[PROPOSED], PROPOSED), (refined, OURS)]
        for k, (res, label) in enumerate(maps):
            rec.log_round(
                k, float(k), estimate=align(res.positions, truth), clusters=res.clusters,
                public_nodes=res.public_nodes, truth=truth, ranges=sym,
                metrics={"rmse_gauge_free_m": gauge_free_rmse(res.positions, truth)},
            )
            rec.log_event(k, f"map: {label}", level="info")
    csv_path = write_csv(out_dir / "clusters.csv", rows)
    return StudyOutput(csv_path, paths[PAPER], rows, extra=(paths[PROPOSED], rrd_path))


STUDIES: dict[str, Callable[..., StudyOutput]] = {
    "retention": retention_study,
    "size": size_study,
    "isac": isac_study,
    "clusters": clusters_study,
    "ablation": ablation_study,
    "timing": timing_study,
    "geometry": geometry_study,
    "motion": motion_study,
}


def run_study(
    name: str,
    *,
    out: str | Path = "out",
    quick: bool = False,
    trials: int | None = None,
    seed: int = 0,
    jobs: int = -1,
    ranging: str = "gaussian",
    backend: str | None = None,
    scheduler: str | None = None,
) -> int:
    """``swarmloc experiment NAME``: run one study, print what it wrote."""
    import sys

    study = STUDIES[name]
    kwargs: dict[str, Any] = {
        "quick": quick,
        "trials": trials,
        "seed": seed,
        "n_jobs": jobs,
        "progress": sys.stderr.isatty(),
        "scheduler": scheduler,
    }
    if name not in ("isac", "timing"):
        kwargs["ranging"] = ranging
    if trials is not None and trials < 1:
        raise ConfigError(f"--trials must be an int >= 1; got {trials}")
    t0 = time.perf_counter()
    if backend:
        from joblib import parallel_config

        with parallel_config(backend=backend):
            output = study(Path(out), **kwargs)
    else:
        output = study(Path(out), **kwargs)
    print(f"{name}: {len(output.rows)} rows in {time.perf_counter() - t0:.1f} s")
    for path in (output.csv_path, output.png_path, *output.extra):
        print(f"  wrote {path}")
    return 0
