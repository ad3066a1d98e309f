"""Batched link simulation: one full OTFS frame per transmitter→receiver link.

:func:`simulate_frames` runs the DD-level chain for given residual delays and
Dopplers (bins); :func:`simulate_links` adds the geometry: distance → delay, link
budget → SNR, radial speed → Doppler, coarse timing → residual, and assembles the
range ``c·Ts·(n_c + τ̂)``.

Per frame (ideal pulses): random bits → Gray QAM on the data bins, pilot 1 →
ISFFT → ``× H[n, m]`` (fractional delay/Doppler, :mod:`otfs.channel`) → ``+ AWGN``
→ SFFT and the pilot window → off-grid pilot
estimate (:mod:`otfs.estimation`) → TF-domain equalization and SFFT → hard
decisions → bit errors. Nothing is skipped for speed: every data bin of every
frame goes through the channel, the noise and the detector.

Work is cut into chunks of ``chunk_size`` links (memory ~ 60 kB per link in flight)
that run on ``workers`` threads (NumPy and the FFTs release the GIL), kept for the
process so that their FFT plans are reused across calls. Each chunk
draws from its own child of ``rng`` (``rng.spawn``), so the result depends on the
seed and ``chunk_size`` but not on ``workers``.
"""

from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cache

import numpy as np

from otfs.budget import pilot_snr_db
from otfs.channel import (
    complex_awgn,
    frame_shift,
    phasor,
    rect_demodulate,
    rect_modulate,
    tf_response,
)
from otfs.config import SPEED_OF_LIGHT, OtfsConfig
from otfs.detection import data_aided_refine, decide, decisions, equalize_ideal, equalize_rect
from otfs.estimation import PilotEstimate, estimate_paths, window_columns
from otfs.frame import (
    build_frames,
    doppler_row,
    isfft_of_reversed,
    random_symbols,
    sfft_to_reversed,
)
from otfs.timing import acquire
from swarmloc.errors import ConfigError, describe

__all__ = ["FrameResults", "LinkResults", "simulate_frames", "simulate_links"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrameResults:
    """DD-level results for ``n`` frames (first detected path).

    Attributes
    ----------
    delay_bins : (n,) float
        Estimated residual delay (delay bins), NaN where not detected.
    doppler_bins : (n,) float
        Estimated Doppler (Doppler bins), NaN where not detected.
    gain : (n,) complex
        Estimated gain of that path (unit pilot), NaN where not detected.
    metric_db : (n,) float
        Matched-filter pilot SNR estimate of the strongest path (dB).
    detected : (n,) bool
    bit_errors : (n,) int64
        Bit errors of the decoded data; an undetected frame counts all its bits.
    bits : int
        Data bits carried per frame.
    """

    delay_bins: np.ndarray
    doppler_bins: np.ndarray
    gain: np.ndarray
    metric_db: np.ndarray
    detected: np.ndarray
    bit_errors: np.ndarray
    bits: int


@dataclass(frozen=True)
class LinkResults:
    """Per-link results of :func:`simulate_links` (all arrays ``(n,)``).

    Attributes
    ----------
    range_m : float
        ``c·(n_c·Ts + τ̂)``; ``np.inf`` where not detected (never an aliased range).
    doppler_hz : float
        Estimated Doppler ``ν̂`` (ν = −v·f_c/c, negative when receding); NaN where not detected.
    detected : bool
    snr_db : float
        Pilot SNR of the link (link budget if configured, else ``cfg.pilot_snr_db``).
    bit_errors : int
        Bit errors of the frame's data; an undetected frame counts all its bits lost.
    bits : int
        Data bits carried per frame.
    metric_db : float
        The receiver's matched-filter pilot SNR estimate (dB).
    """

    range_m: np.ndarray
    doppler_hz: np.ndarray
    detected: np.ndarray
    snr_db: np.ndarray
    bit_errors: np.ndarray
    bits: np.ndarray
    metric_db: np.ndarray

    def __len__(self) -> int:
        return int(self.range_m.shape[0])


def _window(y: np.ndarray, cfg: OtfsConfig, *, doppler_reversed: bool = False) -> np.ndarray:
    """(n, R, C) pilot window of DD frames ``y (n, N, M)`` (see :func:`window_columns`)."""
    kp, lp = cfg.pilot_bin
    rows = doppler_row(kp + cfg.window_dopplers, cfg.N, doppler_reversed)
    return y[:, rows][:, :, (lp + window_columns(cfg)) % cfg.M]


def _paths(
    residual_bins: np.ndarray,
    doppler_bins: np.ndarray,
    snr_db: np.ndarray,
    cfg: OtfsConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n, P) delays, Dopplers and gains: LoS first, then ``cfg.nlos_paths``."""
    n = residual_bins.shape[0]
    n_paths = 1 + len(cfg.nlos_paths)
    phase = np.exp(2j * np.pi * rng.random((n, n_paths)))
    amp = np.sqrt(10.0 ** (snr_db / 10.0))
    tau = np.empty((n, n_paths))
    nu = np.empty((n, n_paths))
    h = np.empty((n, n_paths), dtype=complex)
    tau[:, 0], nu[:, 0], h[:, 0] = residual_bins, doppler_bins, amp * phase[:, 0]
    for p, path in enumerate(cfg.nlos_paths, start=1):
        tau[:, p] = residual_bins + path.excess_delay_m / cfg.delay_bin_m
        nu[:, p] = doppler_bins + path.doppler_offset_hz / cfg.doppler_bin_hz
        h[:, p] = amp * 10.0 ** (path.relative_power_db / 20.0) * phase[:, p]
    return tau, nu, h


def _frames_chunk(
    residual_bins: np.ndarray,
    doppler_bins: np.ndarray,
    snr_db: np.ndarray,
    cfg: OtfsConfig,
    rng: np.random.Generator,
    noiseless: bool,
) -> tuple[PilotEstimate, np.ndarray]:
    n = residual_bins.shape[0]
    N, M = cfg.N, cfg.M
    symbols = random_symbols(n, cfg, rng)
    tau, nu, h = _paths(residual_bins, doppler_bins, snr_db, cfg, rng)
    n_paths = tau.shape[1]
    if cfg.pulse == "ideal":
        # frames stored Doppler-reversed: each (I)SFFT is then a single 2-D FFT call
        Y = isfft_of_reversed(build_frames(symbols, cfg, doppler_reversed=True))
        if n_paths == 1:
            Y *= (phasor(nu[:, 0], N) * h[:, :1].astype(np.complex64))[:, :, None]
            Y *= phasor(-tau[:, 0], M)[:, None, :]
        else:
            Y *= tf_response(tau, nu, h, M, N)
        if not noiseless:
            Y += complex_awgn((n, N, M), rng)
        window = _window(sfft_to_reversed(Y), cfg, doppler_reversed=True)
        est = estimate_paths(window, cfg, n_paths=n_paths)
        x_hat = equalize_ideal(Y, est, cfg, doppler_reversed=True)
        if cfg.data_aided:
            first = decisions(x_hat, cfg, doppler_reversed=True)
            est = data_aided_refine(Y, first, est, cfg)
            x_hat = equalize_ideal(Y, est, cfg, doppler_reversed=True)
        return est, decide(x_hat, symbols, cfg, doppler_reversed=True)
    t = np.arange(N * M) / (N * M)
    doppler = (h[:, :1] * np.exp(2j * np.pi * np.outer(nu[:, 0], t))).astype(np.complex64)
    r = doppler * frame_shift(rect_modulate(build_frames(symbols, cfg)), tau[:, 0])
    if not noiseless:
        r += complex_awgn((n, N * M), rng)
    est = estimate_paths(_window(rect_demodulate(r, N, M), cfg), cfg, n_paths=1)
    return est, decide(equalize_rect(r, est, cfg), symbols, cfg)


@cache
def _pool(workers: int) -> ThreadPoolExecutor:
    """Worker threads kept for the process: their FFTW plans (:mod:`otfs.fft`) survive calls."""
    return ThreadPoolExecutor(max_workers=workers, thread_name_prefix="otfs")


def _check_1d(name: str, arr: np.ndarray, n: int | None = None) -> np.ndarray:
    a = np.asarray(arr, dtype=float)
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        want = "a 1-D array" if n is None else f"a 1-D array of length {n}"
        raise ConfigError(f"{name} must be {want}; got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{name} must be finite; got {describe(a)}")
    return a


def check_link_inputs(
    caller: str, distances_m: object, radial_speeds_mps: object, cfg: object, rng: object
) -> tuple[np.ndarray, np.ndarray]:
    """The checks every link model makes of its inputs (``simulate_links`` and the
    abstraction, ``otfs.abstract.sample_links``); returns the distances and speeds."""
    if not isinstance(cfg, OtfsConfig):
        raise ConfigError(f"{caller}: cfg must be an OtfsConfig; got {describe(cfg)}")
    if not isinstance(rng, np.random.Generator):
        raise ConfigError(f"{caller}: rng must be a numpy.random.Generator; got {describe(rng)}")
    d = _check_1d(f"{caller}: distances_m", distances_m)
    v = _check_1d(f"{caller}: radial_speeds_mps", radial_speeds_mps, d.shape[0])
    if np.any(d < 0):
        raise ConfigError(f"{caller}: distances_m must be >= 0; got min {d.min()!r}")
    vmax = cfg.max_speed_mps
    if np.any(np.abs(v) > vmax):
        raise ConfigError(
            f"{caller}: |radial_speeds_mps| must be <= {vmax:.0f} m/s (Doppler window "
            f"of ±{cfg.doppler_window_bins} bins); got max {np.abs(v).max():.1f}"
        )
    return d, v


def simulate_frames(
    residual_bins: np.ndarray,
    doppler_bins: np.ndarray,
    snr_db: np.ndarray | float,
    cfg: OtfsConfig,
    *,
    rng: np.random.Generator,
    noiseless: bool = False,
    chunk_size: int = 512,
) -> FrameResults:
    """Simulate ``n`` frames at given residual delays and Dopplers (one thread).

    Parameters
    ----------
    residual_bins : (n,) float
        LoS delay inside the frame, delay bins (the residual after coarse timing).
    doppler_bins : (n,) float
        LoS Doppler, Doppler bins.
    snr_db : (n,) float or float
        Pilot SNR ``|h|²/σ²`` (dB).
    cfg : OtfsConfig
    rng : numpy.random.Generator
        Drawn from chunk after chunk.
    noiseless : bool
        Leave out the AWGN (the receiver still assumes σ² = 1 for its threshold).
    chunk_size : int
        Frames per batch (bounds memory).

    Returns
    -------
    FrameResults
    """
    tau = _check_1d("simulate_frames: residual_bins", residual_bins)
    nu = _check_1d("simulate_frames: doppler_bins", doppler_bins, tau.shape[0])
    snr = np.broadcast_to(np.asarray(snr_db, dtype=float), tau.shape)
    _check_chunk(chunk_size)
    parts = [
        _frame_results(*_frames_chunk(tau[sl], nu[sl], snr[sl], cfg, rng, noiseless), cfg)
        for sl in (slice(i, i + chunk_size) for i in range(0, tau.shape[0], chunk_size))
    ]
    if not parts:
        empty = np.zeros(0)
        return FrameResults(
            empty,
            empty,
            empty.astype(complex),
            empty,
            empty.astype(bool),
            empty.astype(np.int64),
            cfg.bits_per_frame,
        )
    return FrameResults(
        *(np.concatenate([getattr(p, f) for p in parts]) for f in _FRAME_ARRAYS),
        bits=cfg.bits_per_frame,
    )


_FRAME_ARRAYS = ("delay_bins", "doppler_bins", "gain", "metric_db", "detected", "bit_errors")


def _check_chunk(chunk_size: object) -> None:
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ConfigError(f"chunk_size must be an int >= 1; got {chunk_size!r}")


def _frame_results(est: PilotEstimate, errors: np.ndarray, cfg: OtfsConfig) -> FrameResults:
    rows = np.arange(est.delay_bins.shape[0])
    first = est.first_path
    det = est.detected[rows, first]
    nan = np.nan
    return FrameResults(
        delay_bins=np.where(det, est.delay_bins[rows, first], nan),
        doppler_bins=np.where(det, est.doppler_bins[rows, first], nan),
        gain=np.where(det, est.gain[rows, first], nan),
        metric_db=10.0 * np.log10(np.maximum(est.metric[:, 0], 1e-30)),
        detected=det,
        bit_errors=np.where(det, errors, cfg.bits_per_frame),
        bits=cfg.bits_per_frame,
    )


def simulate_links(
    distances_m: np.ndarray,
    radial_speeds_mps: np.ndarray,
    cfg: OtfsConfig | None = None,
    *,
    rng: np.random.Generator,
    chunk_size: int = 512,
    workers: int | None = None,
) -> LinkResults:
    """Simulate one OTFS frame on each of ``n`` links.

    Parameters
    ----------
    distances_m : (n,) float
        True one-way distances, >= 0. The delay is ``d/c``: one-way ranging with
        synchronized clocks (DESIGN §6.8; see :mod:`otfs.timing`).
    radial_speeds_mps : (n,) float
        ``d/dt`` of the distance: positive = receding. Doppler ``ν = −v·f_c/c``.
        ``|v|`` must not exceed ``cfg.max_speed_mps`` (1522 m/s at the defaults).
    cfg : OtfsConfig, optional
        Defaults to ``OtfsConfig()``.
    rng : numpy.random.Generator
    chunk_size : int
        Links per batch (bounds memory: ~60 kB per link in flight, plus up to four
        cached FFT plans of two chunk-sized arrays per thread).
    workers : int, optional
        Threads; default ``min(2, os.cpu_count())``. Results do not depend on it.

    Returns
    -------
    LinkResults
    """
    cfg = OtfsConfig() if cfg is None else cfg
    d, v = check_link_inputs("simulate_links", distances_m, radial_speeds_mps, cfg, rng)
    _check_chunk(chunk_size)
    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"simulate_links: workers must be an int >= 1; got {workers!r}")

    n = d.shape[0]
    snr = pilot_snr_db(d, cfg)
    doppler_bins = -v * cfg.carrier_hz / SPEED_OF_LIGHT / cfg.doppler_bin_hz
    delays = d / SPEED_OF_LIGHT  # one-way: synchronized clocks assumed (DESIGN §6.8)
    starts = list(range(0, n, chunk_size))
    children = rng.spawn(len(starts)) if starts else []

    range_m = np.full(n, np.inf)
    doppler_hz = np.full(n, np.nan)
    detected = np.zeros(n, dtype=bool)
    bit_errors = np.zeros(n, dtype=np.int64)
    metric_db = np.full(n, -np.inf)

    def run(i: int) -> None:
        sl = slice(starts[i], min(starts[i] + chunk_size, n))
        child = children[i]
        timing = acquire(
            delays[sl], cfg, child, snr_db=snr[sl], doppler_hz=doppler_bins[sl] * cfg.doppler_bin_hz
        )
        est, errors = _frames_chunk(
            timing.residual_bins, doppler_bins[sl], snr[sl], cfg, child, noiseless=False
        )
        fr = _frame_results(est, errors, cfg)
        # the receiver's own checks only: lock, the pilot's detection, and agreement of the
        # two arrival estimates (a window opened at a wrong lag shows the pilot a wrapped
        # residual, or data, never to be reported as a range)
        det = fr.detected & timing.consistent(fr.delay_bins)
        range_m[sl] = np.where(
            det, (timing.offset_samples + fr.delay_bins) * cfg.delay_bin_m, np.inf
        )
        doppler_hz[sl] = np.where(det, fr.doppler_bins * cfg.doppler_bin_hz, np.nan)
        detected[sl] = det
        bit_errors[sl] = np.where(det, fr.bit_errors, cfg.bits_per_frame)
        metric_db[sl] = fr.metric_db

    if workers == 1 or len(starts) <= 1:
        for i in range(len(starts)):
            run(i)
    else:
        # The chunks are the parallelism; the entry point limits BLAS to one thread.
        list(_pool(workers).map(run, range(len(starts))))
    log.debug("simulated %d links, %d detected", n, int(detected.sum()))
    return LinkResults(
        range_m=range_m,
        doppler_hz=doppler_hz,
        detected=detected,
        snr_db=snr,
        bit_errors=bit_errors,
        bits=np.full(n, cfg.bits_per_frame, dtype=np.int64),
        metric_db=metric_db,
    )
