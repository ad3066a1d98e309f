"""``swarmloc experiment clocks``: TCXO clocks without GNSS, two-way averaging, and the estimator.

Every node has its own TCXO-class clock (:mod:`scenarios.clocks`: offsets of
``OFFSET_STD_S``, skews of ``SKEW_STD_PPM`` — ±1 ppm at 2σ — and their random walks).
Each trial flies ``ROUNDS`` polling rounds ``PERIOD_S`` apart through
:func:`scenarios.air.poll_round` (Gaussian ranging, σ = 0.37 m per direction, each
link at its transmitter's slot, the one-way ranges carrying c·(θ_rx − θ_tx)); the
station's :class:`localization.clocks.ClockTracker` is fed every round. The UAVs hold
still, so that the clocks are the only thing that differs between the variants (the
motion within a round and its compensation are ``experiment motion``'s). The last
round is localized three ways on the same noise draws:

- ``ideal``: the same ranges without the clocks' term (GNSS-grade common time);
- ``two-way``: the pseudo-ranges averaged both ways: the offsets cancel, the drift
  between the two transmissions, c·(s_i − s_j)·(t_j − t_i)/2, does not;
- ``estimated``: the pseudo-ranges corrected with the tracker's offsets and skews
  (:func:`localization.clocks.correct_ranges`), then averaged.

Scored: gauge-free RMSE of the localized UAVs and their CRLB (ideal σ), and the clock
estimate's gauge-free RMS error, offsets (ns) and skews (ppm), after round 1 and after
the last round, with its claimed σ.

With ``ranging="otfs"`` (``--ranging otfs``) the links are OTFS frames
(:func:`otfs.simulate_links`) and their Doppler is measured from the frame, the clocks'
carrier offset f_c·(s_tx − s_rx) in it (issue 15 part 4). The last round's range-rate
error (the UAVs hold still: the truth is 0 m/s) is scored three ways on the same noise
draws: ``ideal`` (the round polled again without clocks), ``two-way`` (the TCXO Doppler
as reported) and ``estimated`` (corrected with the tracker's skews,
:func:`localization.clocks.correct_doppler`); :func:`range_rate_table`.
"""

from __future__ import annotations

import copy
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from swarmloc.errors import ConfigError

from .trials import StudyOutput, run_parallel, trial_rng, write_csv

__all__ = ["CLOCK_CASES", "clock_study", "clock_table", "range_rate_table"]

SIGMA_M = 0.37
ROUNDS = 10
PERIOD_S = 0.5
OFFSET_STD_S = 1e-6
SKEW_STD_PPM = 0.5
CLOCK_CASES: dict[int, dict[str, Any]] = {
    # L: the swarm box (metres) and radio range (metres; inf = every pair): as experiment motion
    50: {"size": (1000.0, 1000.0, 300.0), "radio": np.inf},
    200: {"size": (2000.0, 2000.0, 300.0), "radio": 450.0},
    1000: {"size": (3000.0, 3000.0, 300.0), "radio": 300.0},
}
VARIANTS = ("ideal", "two-way", "estimated")


def _two_way(d: np.ndarray) -> np.ndarray:
    """Both directions averaged (inf where either is missing), clipped at 0."""
    both = np.isfinite(d) & np.isfinite(d.T)
    out = np.where(both, np.maximum((d + d.T) / 2, 0.0), np.inf)
    np.fill_diagonal(out, 0.0)
    return out


def _clock_trial(point: int, trial: int, seed: int, n_uavs: int, ranging: str = "gaussian") -> list[dict[str, Any]]:
    from localization import localize
    from localization.clocks import (
        ClockTracker,
        correct_doppler,
        correct_ranges,
        doppler_range_rate,
        gauge_free_rms,
    )
    from localization.crlb import localized_bound
    from localization.metrics import localized_errors
    from localization.synthetic import box_swarm
    from scenarios.air import frame_seconds, poll_round, slot_times
    from scenarios.clocks import ClockModel
    from scenarios.model import scenario_from_dict

    rng = trial_rng(seed, point, trial)
    case = CLOCK_CASES[n_uavs]
    truth = box_swarm(n_uavs, size_m=case["size"], rng=rng)
    sc = scenario_from_dict({
        "seed": int(rng.integers(2**31)),
        "swarm": {"size": n_uavs},
        "ranging": {"model": ranging, "sigma_m": SIGMA_M, "retention": 1.0, "max_range_m": case["radio"]},
        "clocks": {"model": "tcxo", "offset_std_s": OFFSET_STD_S, "skew_std_ppm": SKEW_STD_PPM},
    })
    c = sc.clocks
    clocks = ClockModel.from_scenario(sc)
    assert clocks is not None
    tracker = ClockTracker(
        offset_walk_s_per_sqrt_s=c.offset_walk_s_per_sqrt_s, skew_walk_ppm_per_sqrt_s=c.skew_walk_ppm_per_sqrt_s
    )
    air, frame = sc.rng("air"), frame_seconds(sc)
    vel = np.zeros_like(truth)
    first: tuple[float, float] = (np.nan, np.nan)
    t_clock = 0.0
    ideal_meas = None  # OTFS: the last round without the clocks (its Doppler)
    for r in range(ROUNDS):
        clocks.advance(r * PERIOD_S)
        slot = slot_times(r, n_uavs, frame)
        if r == ROUNDS - 1 and ranging != "gaussian":  # the last round again, same draws, common time
            ideal_meas = poll_round(sc, truth, vel, copy.deepcopy(air), slot_s=slot)
        meas = poll_round(sc, truth, vel, air, slot_s=slot, clock_offsets_s=clocks.offsets_s, clock_skews=clocks.skews)
        t0 = time.perf_counter()
        est = tracker.update(r * PERIOD_S, meas.ranges, slot, SIGMA_M)
        t_clock = time.perf_counter() - t0
        if r == 0:
            first = (gauge_free_rms(est.offsets_s, clocks.offsets_s), gauge_free_rms(est.skews, clocks.skews))
    clock_row = {
        "offset_rms_ns_round1": first[0] * 1e9,
        "skew_rms_ppm_round1": first[1] * 1e6,
        "offset_rms_ns": gauge_free_rms(est.offsets_s, clocks.offsets_s) * 1e9,
        "skew_rms_ppm": gauge_free_rms(est.skews, clocks.skews) * 1e6,
        "offset_std_ns": float(np.sqrt(np.mean(est.offset_std_s**2))) * 1e9,
        "skew_std_ppm": float(np.sqrt(np.mean(est.skew_std**2))) * 1e6,
        "clock_update_s": t_clock,
    }
    ideal = meas.ranges - np.where(np.isfinite(meas.ranges), meas.clock_range_m, 0.0)
    fc = sc.otfs.carrier_hz
    doppler = {} if ranging == "gaussian" else {
        "ideal": ideal_meas.doppler_hz,
        "two-way": meas.doppler_hz,
        "estimated": correct_doppler(meas.doppler_hz, est.skews, fc),
    }
    inputs = {
        "ideal": _two_way(ideal),
        "two-way": _two_way(meas.ranges),
        "estimated": _two_way(correct_ranges(meas.ranges, slot, est.offsets_s, est.skews)),
    }
    sigma = SIGMA_M / np.sqrt(2)  # a two-way average of two σ ranges
    rows = []
    for variant in VARIANTS:
        d = inputs[variant]
        mask = np.isfinite(d) & ~np.eye(n_uavs, dtype=bool)
        t0 = time.perf_counter()
        res = localize(d, range_sigma=sigma, random_state=trial)
        wall = time.perf_counter() - t0
        loc = res.localized
        err = localized_errors(res.positions, truth, loc)
        rmse = float(np.sqrt(np.nanmean(err[loc] ** 2))) if loc.sum() >= 4 else float("nan")
        bound = localized_bound(truth, mask, res.positions, loc, sigma)
        both = mask & np.isfinite(inputs["ideal"])
        rows.append({
            "L": n_uavs,
            "round_ms": n_uavs * frame * 1e3,
            "trial": trial,
            "variant": variant,
            "links_per_uav": float(mask.sum() / n_uavs),
            "range_err_rms_m": float(np.sqrt(np.mean((d - meas.true_distances_m)[both] ** 2))),
            "coverage": float(loc.mean()),
            "rmse_m": rmse,
            "crlb_m": bound,
            "latency_s": wall,
            "range_rate_rms_mps": _rms(doppler_range_rate(doppler[variant], fc)) if doppler else float("nan"),
            "ranging": ranging,
            **clock_row,
        })
    return rows


def _rms(rate: np.ndarray) -> float:
    """RMS of the finite off-diagonal range-rates against a still swarm's 0 m/s."""
    ok = np.isfinite(rate) & ~np.eye(rate.shape[0], dtype=bool)
    return float(np.sqrt(np.mean(rate[ok] ** 2))) if ok.any() else float("nan")


def clock_study(
    out_dir: Path,
    *,
    quick: bool = False,
    trials: int | None = None,
    seed: int = 0,
    n_jobs: int = -1,
    progress: bool = False,
    ranging: str = "gaussian",
    scheduler: str | None = None,
    sizes: tuple[int, ...] | None = None,
) -> StudyOutput:
    """Ideal vs two-way vs estimated clocks at L = 50, 200 (1000 unless quick); CSV + figure.

    ``ranging``: ``"gaussian"`` (σ = ``SIGMA_M``, no Doppler) or ``"otfs"`` (OTFS frames,
    their Doppler scored as range-rate too; L = 50 only unless ``sizes`` says otherwise:
    the frames of L = 1000 would take hours). Also writes ``clocks.md``, the tables.
    """
    if ranging not in ("gaussian", "otfs"):
        raise ConfigError(f"clock study ranging must be one of 'gaussian', 'otfs'; got {ranging!r}")
    sizes = sizes or ((50,) if quick or ranging == "otfs" else tuple(CLOCK_CASES))
    reps = trials if trials is not None else (1 if quick else 4)
    tasks = [(point, t, seed, n, ranging) for point, n in enumerate(sizes) for t in range(reps)]
    rows = run_parallel(_clock_trial, tasks, n_jobs=n_jobs, description="clocks", progress=progress, scheduler=scheduler)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = write_csv(out_dir / "clocks.csv", rows)
    png_path = out_dir / "clocks.png"
    _plot(rows, png_path)
    md_path = out_dir / "clocks.md"
    tables = [clock_table(rows)]
    if ranging != "gaussian":
        tables.append(range_rate_table(rows))
    md_path.write_text("\n\n".join(tables) + "\n")
    return StudyOutput(csv_path=csv_path, png_path=png_path, rows=rows, extra=(md_path,))


def _median(rows: list[dict[str, Any]], key: str) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(np.nanmedian([r[key] for r in rows]))


def _plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted({r["L"] for r in rows})
    fig, ax = plt.subplots(figsize=(6, 3.5))
    width = 0.25
    for k, v in enumerate(VARIANTS):
        med = [_median([r for r in rows if r["L"] == n and r["variant"] == v], "rmse_m") for n in sizes]
        x = np.arange(len(sizes)) + (k - 1) * width
        ax.bar(x, med, width, label=v, color=f"C{k}")
        for xi, m in zip(x, med, strict=True):
            if not np.isfinite(m):  # the fit failed its consistency test: no map
                ax.text(xi, 0.01, "no map", rotation=90, ha="center", va="bottom", color=f"C{k}")
    ax.set_xticks(np.arange(len(sizes)), [f"L = {n:g}" for n in sizes])
    ax.set_ylabel("gauge-free RMSE (m)")
    ax.set_title("TCXO clocks (±1 ppm): ideal, two-way averaged, estimated")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if np.isfinite(a / b) else "— (not localized)"


def clock_table(rows: list[dict[str, Any]]) -> str:
    """Median RMSE per (L, variant) over the ideal's, and the clock estimate's errors."""
    lines = [
        "| L | round | ideal RMSE / CRLB (coverage) | two-way | estimated | two-way / ideal | estimated / ideal "
        "| two-way range error RMS: ideal / two-way / estimated "
        "| offset RMS, round 1 → 10 (claimed σ) | skew RMS, round 1 → 10 (claimed σ) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n in sorted({r["L"] for r in rows}):
        sel = {v: [r for r in rows if r["L"] == n and r["variant"] == v] for v in VARIANTS}
        med = {v: (_median(s, "rmse_m"), _median(s, "crlb_m"), float(np.mean([r["coverage"] for r in s])))
               for v, s in sel.items()}
        ideal = sel["ideal"]
        cells = " | ".join(f"{med[v][0]:.3f} / {med[v][1]:.3f} m ({med[v][2]:.2f})" for v in VARIANTS)
        lines.append(
            f"| {n:g} | {ideal[0]['round_ms']:.1f} ms | {cells} | {_ratio(med['two-way'][0], med['ideal'][0])} | "
            f"{_ratio(med['estimated'][0], med['ideal'][0])} | "
            + " / ".join(f"{_median(sel[v], 'range_err_rms_m'):.3f}" for v in VARIANTS) + " m | "
            f"{_median(ideal, 'offset_rms_ns_round1'):.2f} → {_median(ideal, 'offset_rms_ns'):.3f} ns "
            f"({_median(ideal, 'offset_std_ns'):.3f}) | "
            f"{_median(ideal, 'skew_rms_ppm_round1'):.3f} → {_median(ideal, 'skew_rms_ppm'):.5f} ppm "
            f"({_median(ideal, 'skew_std_ppm'):.5f}) |"
        )
    return "\n".join(lines)


def range_rate_table(rows: list[dict[str, Any]]) -> str:
    """Median range-rate error RMS per L (m/s): ideal clocks, TCXO as reported, TCXO corrected."""
    lines = [
        "| L | ranging | ideal clocks | TCXO, Doppler as reported | TCXO, corrected with the estimated skews "
        "| skew RMS after the last round |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for n in sorted({r["L"] for r in rows}):
        sel = {v: [r for r in rows if r["L"] == n and r["variant"] == v] for v in VARIANTS}
        cells = " | ".join(f"{_median(sel[v], 'range_rate_rms_mps'):.1f} m/s" for v in VARIANTS)
        lines.append(
            f"| {n:g} | {sel['ideal'][0]['ranging']} | {cells} | {_median(sel['ideal'], 'skew_rms_ppm'):.5f} ppm |"
        )
    return "\n".join(lines)
