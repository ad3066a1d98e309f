"""The ISAC trade-off of the paper's Fig. 6: BER and ranging error versus data/pilot power.

:func:`sweep_data_to_pilot` runs :func:`otfs.simulate_links` once per ratio on links
with uniformly random distances (so the fractional delay is uniform) and radial
speeds, and returns one row per ratio with the measured values next to theory.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from otfs import theory
from otfs.config import SPEED_OF_LIGHT, OtfsConfig
from otfs.link import simulate_links
from swarmloc.errors import ConfigError

__all__ = ["achieved_range_sigma_m", "sweep_data_to_pilot"]

SIGMA_LINKS = 20_000
"""Links behind :func:`achieved_range_sigma_m` (its own σ has a relative std ≈ 1/√(2n) = 0.5 %)."""


def sweep_data_to_pilot(
    ratios_db: Sequence[float],
    n_links: int,
    cfg: OtfsConfig,
    rng: np.random.Generator,
    *,
    distance_range_m: tuple[float, float] = (10.0, 1800.0),
    max_speed_mps: float = 30.0,
    workers: int | None = None,
) -> list[dict[str, float]]:
    """BER and ranging error per data/pilot ratio.

    Parameters
    ----------
    ratios_db : sequence of float
        Data/pilot energy ratios (dB), e.g. ``range(-20, 1)``.
    n_links : int
        Links (frames) per ratio.
    cfg : OtfsConfig
        Everything but ``data_to_pilot_db``.
    rng : numpy.random.Generator
    distance_range_m : (float, float)
        Distances are uniform in this interval.
    max_speed_mps : float
        Radial speeds are uniform in ``±max_speed_mps``.
    workers : int, optional
        Threads for :func:`otfs.simulate_links`.

    Returns
    -------
    list of dict
        One row per ratio with keys ``data_to_pilot_db, links, detected_fraction,
        range_rmse_m, range_bias_m, range_crlb_m, doppler_rmse_hz, doppler_crlb_hz,
        bit_errors, bits, ber, ber_theory, data_snr_db`` (RMSE and bias over detected
        links at the configured pilot SNR; BER over all links, lost frames counted
        in full).
    """
    if isinstance(n_links, bool) or not isinstance(n_links, int) or n_links < 1:
        raise ConfigError(f"sweep_data_to_pilot: n_links must be an int >= 1; got {n_links!r}")
    lo, hi = distance_range_m
    if not (0.0 <= lo < hi):
        raise ConfigError(
            f"sweep_data_to_pilot: distance_range_m must satisfy 0 <= lo < hi; got {distance_range_m!r}"
        )
    rows = []
    for ratio in ratios_db:
        c = cfg.replace(data_to_pilot_db=float(ratio))
        d = rng.uniform(lo, hi, n_links)
        v = rng.uniform(-max_speed_mps, max_speed_mps, n_links)
        links = simulate_links(d, v, c, rng=rng, workers=workers)
        det = links.detected
        err = links.range_m[det] - d[det]
        nu_true = -v[det] * c.carrier_hz / SPEED_OF_LIGHT
        snr = float(np.mean(links.snr_db))
        bits = int(links.bits.sum())
        errors = int(links.bit_errors.sum())
        rows.append(
            {
                "data_to_pilot_db": float(ratio),
                "links": n_links,
                "detected_fraction": float(det.mean()),
                "range_rmse_m": float(np.sqrt(np.mean(err**2))) if det.any() else float("nan"),
                "range_bias_m": float(np.mean(err)) if det.any() else float("nan"),
                "range_crlb_m": float(theory.range_crlb_m(c, snr)),
                "doppler_rmse_hz": float(np.sqrt(np.mean((links.doppler_hz[det] - nu_true) ** 2)))
                if det.any()
                else float("nan"),
                "doppler_crlb_hz": float(theory.doppler_crlb_hz(c, snr)),
                "bit_errors": errors,
                "bits": bits,
                "ber": errors / bits,
                "ber_theory": float(theory.ber(snr + c.data_to_pilot_db, c.modulation)),
                "data_snr_db": snr + c.data_to_pilot_db,
            }
        )
    return rows


@functools.cache
def achieved_range_sigma_m(
    cfg: OtfsConfig,
    snr_db: float | None = None,
    *,
    n_links: int = SIGMA_LINKS,
    distance_range_m: tuple[float, float] = (10.0, 1800.0),
    seed: int = 0,
) -> float:
    """The ranging σ the link model achieves at this SNR and data/pilot ratio (m).

    RMS error of :func:`otfs.simulate_links` over ``n_links`` detected static links
    with uniform distances (so uniform fractional delays) at pilot SNR ``snr_db``
    (default ``cfg.pilot_snr_db``), from a fixed seed: what a localization study with
    OTFS ranging should put beside its CRLB, rather than the delay CRLB, which the
    receiver does not reach (1.40× at 25 dB and −10 dB data/pilot, docs/results.md).
    Cached per process.
    """
    c = cfg if snr_db is None else cfg.replace(pilot_snr_db=float(snr_db), link_budget=None)
    rng = np.random.default_rng(seed)
    d = rng.uniform(*distance_range_m, n_links)
    links = simulate_links(d, np.zeros(n_links), c, rng=rng)
    det = links.detected
    if not det.any():
        raise ConfigError(
            f"achieved_range_sigma_m: no link of {n_links} was detected at {c.pilot_snr_db} dB"
        )
    return float(np.sqrt(np.mean((links.range_m[det] - d[det]) ** 2)))
