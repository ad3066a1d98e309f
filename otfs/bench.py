"""``swarmloc bench otfs``: link throughput, and ranging/BER next to theory.

Throughput is wall-clock links per second of :func:`otfs.simulate_links` with the
full frame simulated, after a warm-up call that builds the FFT plans, (random distances up to 1800 m, speeds ±30 m/s), for the
pilot-only receiver and the data-aided one, on 1 and 2 worker threads; then the
link abstraction :func:`otfs.abstract.sample_links` (one thread, the same links, with
and without a link budget) next to the full simulation's pilot-receiver rate, and the
abstraction's statistics next to the full simulation's at :data:`VALIDATION_POINTS`. Then the
Fig. 6 sweep (:func:`otfs.sweep_data_to_pilot`) at a few data/pilot ratios.
"""

from __future__ import annotations

import time
from typing import TextIO

import numpy as np

from otfs.abstract import sample_links
from otfs.config import SPEED_OF_LIGHT, LinkBudget, OtfsConfig
from otfs.link import LinkResults, simulate_links
from otfs.sweep import sweep_data_to_pilot

__all__ = ["run"]


def _throughput(n: int, cfg: OtfsConfig, workers: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    d = rng.uniform(10.0, 1800.0, n)
    v = rng.uniform(-30.0, 30.0, n)
    warm = min(n, 4 * 512 + n % 512)  # same chunk shapes as the timed run: FFT plans are built
    simulate_links(d[:warm], v[:warm], cfg, rng=rng, workers=workers)
    t0 = time.perf_counter()
    simulate_links(d, v, cfg, rng=rng, workers=workers)
    return n / (time.perf_counter() - t0)


def _abstract_rate(n: int, cfg: OtfsConfig, seed: int) -> float:
    """Links per second of :func:`otfs.abstract.sample_links` (best of 3, after a warm-up)."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(10.0, 1800.0, n)
    v = rng.uniform(-30.0, 30.0, n)
    sample_links(d[:1000], v[:1000], cfg, rng=rng)  # loads the tables, slices them for cfg
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        sample_links(d, v, cfg, rng=rng)
        best = min(best, time.perf_counter() - t0)
    return n / best


def _abstract_table(
    base: OtfsConfig, sizes: tuple[int, ...], full: dict[int, float], out: TextIO
) -> None:
    budget = base.replace(link_budget=LinkBudget())
    out.write(
        "\n## otfs: link abstraction (otfs.abstract.sample_links) vs full simulation "
        "(links/s, wall clock)\n\n"
        "| links | abstract, fixed SNR | abstract, link budget | full (pilot, best workers) "
        "| speed-up |\n|---:|---:|---:|---:|---:|\n"
    )
    for n in (*sizes, 1_000_000):
        fixed = _abstract_rate(n, base, n)
        with_budget = _abstract_rate(n, budget, n + 1)
        f = full.get(n)
        shown = f"{f:,.0f}" if f else "—"
        ratio = f"{fixed / f:,.0f}×" if f else "—"
        out.write(f"| {n} | {fixed:,.0f} | {with_budget:,.0f} | {shown} | {ratio} |\n")
        out.flush()


def _link_stats(links: LinkResults, d: np.ndarray, nu: np.ndarray) -> dict[str, float]:
    det = links.detected
    err = links.range_m[det] - d[det]
    return {
        "p_det": float(det.mean()),
        "rmse": float(np.sqrt(np.mean(err**2))) if det.any() else np.nan,
        "p99": float(np.quantile(np.abs(err), 0.99)) if det.any() else np.nan,
        "doppler": float(np.sqrt(np.mean((links.doppler_hz[det] - nu[det]) ** 2))) if det.any() else np.nan,
        "ber": float(links.bit_errors[det].sum() / max(links.bits[det].sum(), 1)),
        "ok": float(np.mean(links.bit_errors[det] == 0)) if det.any() else np.nan,
    }


VALIDATION_POINTS = (
    (-10.0, 11.0), (-10.0, 12.5), (-10.0, 14.0), (-10.0, 18.0), (-10.0, 25.0), (-10.0, 40.0),
    (-20.0, 17.0), (-20.0, 40.0), (-7.0, 16.0), (0.0, 13.0), (0.0, 40.0),
)
"""(data/pilot dB, pilot SNR dB) where the abstraction is compared with the full simulation."""


def validation_table(n_full: int, out: TextIO, *, seed: int = 11) -> None:
    """Full simulation vs abstraction on the same kind of links (20–2100 m, ±30 m/s)."""
    out.write(
        f"\n## otfs: abstraction vs full simulation ({n_full} full / {20 * n_full} abstract "
        "links per point, 20–2100 m, ±30 m/s)\n\n"
        "| data/pilot dB | SNR dB | model | detected | RMSE m | p99 |err| m | Doppler RMSE Hz "
        "| BER | payload OK |\n|---:|---:|---|---:|---:|---:|---:|---:|---:|\n"
    )
    rng = np.random.default_rng(seed)
    for ratio, snr in VALIDATION_POINTS:
        cfg = OtfsConfig(pilot_snr_db=snr, data_to_pilot_db=ratio)
        for name, n, fn in (("full", n_full, simulate_links), ("abstract", 20 * n_full, sample_links)):
            d = rng.uniform(20.0, 2100.0, n)
            v = rng.uniform(-30.0, 30.0, n)
            st = _link_stats(fn(d, v, cfg, rng=rng), d, -v * cfg.carrier_hz / SPEED_OF_LIGHT)
            out.write(
                f"| {ratio:g} | {snr:g} | {name} | {st['p_det']:.4f} | {st['rmse']:.3f} | "
                f"{st['p99']:.2f} | {st['doppler']:.0f} | {st['ber']:.3g} | {st['ok']:.3f} |\n"
            )
            out.flush()


def run(*, quick: bool, out: TextIO) -> None:
    """Print the benchmark tables (markdown) to ``out``."""
    base = OtfsConfig()
    sizes = (1_000, 10_000) if quick else (1_000, 10_000, 100_000)
    out.write("## otfs: simulate_links throughput (links/s, wall clock)\n\n")
    out.write("| links | receiver | workers=1 | workers=2 |\n|---:|---|---:|---:|\n")
    rates: dict[int, float] = {}
    for n in sizes:
        for name, cfg in (("pilot", base), ("data-aided", base.replace(data_aided=True))):
            w1 = _throughput(n, cfg, 1, n)
            w2 = _throughput(n, cfg, 2, n)
            if name == "pilot":
                rates[n] = max(w1, w2)
            out.write(f"| {n} | {name} | {w1:,.0f} | {w2:,.0f} |\n")
            out.flush()
    _abstract_table(base, sizes, rates, out)
    validation_table(2_000 if quick else 20_000, out)
    ratios = (
        (-20.0, -15.0, -10.0, -7.0, -5.0, 0.0) if quick else tuple(float(r) for r in range(-20, 1))
    )
    n_links = 3_000 if quick else 40_000
    out.write(
        f"\n## otfs: ranging and BER vs data/pilot (pilot SNR {base.pilot_snr_db:g} dB, "
        f"{n_links} links per point, one LoS path)\n\n"
        "| data/pilot dB | receiver | range RMSE m | CRLB m | RMSE/CRLB | bias m | BER | "
        "Q(√SNR_d) | BER/theory | bit errors |\n|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    for name, cfg in (("pilot", base), ("data-aided", base.replace(data_aided=True))):
        rows = sweep_data_to_pilot(ratios, n_links, cfg, np.random.default_rng(1))
        for r in rows:
            ratio = r["ber"] / r["ber_theory"] if r["ber_theory"] > 0 else float("inf")
            out.write(
                f"| {r['data_to_pilot_db']:g} | {name} | {r['range_rmse_m']:.3f} | "
                f"{r['range_crlb_m']:.3f} | {r['range_rmse_m'] / r['range_crlb_m']:.2f} | "
                f"{r['range_bias_m']:+.3f} | {r['ber']:.3g} | {r['ber_theory']:.3g} | "
                f"{ratio:.3g} | {r['bit_errors']} |\n"
            )
            out.flush()
