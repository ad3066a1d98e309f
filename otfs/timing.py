"""Coarse timing acquisition: where the receive window opens, and what is left for the pilot.

The DD delay axis wraps at ``T = 1/Δf`` (543 m one-way at the defaults), and a
guard wide enough for the whole span of a swarm (1732 m) would leave no room for
data. The receiver first acquires the frame's coarse arrival to whole samples,
opens its window there, and lets the embedded pilot measure only the small
remainder. The range is then

    d̂ = c · Ts · (n_c + τ̂_res),        Ts = 1/(MΔf),

with the integer window offset ``n_c`` and the pilot's fractional residual
``τ̂_res`` in samples (= delay bins).

Acquisition from the waveform (``OtfsConfig(timing="waveform")``, the default).
Every frame is preceded by a known preamble: a Zadoff–Chu sequence s of
``preamble_length`` samples (constant envelope, near-ideal aperiodic
autocorrelation), at ``preamble_power_db`` relative to the frame's mean sample
power. The receiver knows the transmitter's frame start (synchronized clocks,
DESIGN §6.8) and records ``W + L_p`` samples from it (``W =
acquisition_window_samples``): the preamble delayed by the link's fractional delay
u = τ/Ts (band-limited interpolation), with the link's gain, random phase and
Doppler, then the frame's own samples (Gaussian of the frame's power: interference
to the correlator), plus unit AWGN. It computes the normalized correlation

    ρ²[n] = |Σ_t r[n+t] s*[t]|² / (Σ_t |r[n+t]|² · Σ_t |s[t]|²),   n = 0 … W−1,

takes n̂ = argmax ρ², and declares lock when ρ²[n̂] ≥ x_T. With noise alone
ρ²[n] ~ Beta(1, L_p − 1), so x_T = 1 − (P_fa/W)^{1/(L_p−1)} bounds the chance that
any lag of a search crosses the threshold by ``acquisition_false_alarm`` (union
bound). The window opens at n_c = n̂ − b (``timing_backoff_samples``), so the pilot
sees r = u − n_c, which the guard holds for |n̂ − round(u)| ≤ b.

The pilot's DD axis is circular: a window opened at a wrong lag would show it a
residual modulo M, and data leaking into the guard can pass its threshold
(measured: ~50 % of frames with the window 8–20 samples off). So a link reports a
range only when the receiver's own checks agree: lock, the pilot's detection, and
consistency of the pilot's residual with the correlator's interpolated peak
(|n_c + τ̂ − û| ≤ 1 sample). Everything else is a miss (range ∞), and a far-off
wrong lock needs a noise-only false alarm (≤ P_fa per search) that then also passes
both later checks.

The fast model (``timing="fast"``) skips the waveform: it draws the correlator's
statistic at the two lags around u directly, |A √L_p a(δ_i) + w_i|² with
w_i ~ CN(0, 1), A² the preamble's sample SNR and a(δ) the preamble's own noise-free
correlation at a fractional offset δ (computed once from its spectrum), and applies
the same argmax and threshold. It neglects far-off noise peaks (probability ≤ P_fa)
and the frame's interference; ``tests/otfs/test_timing.py`` checks it against the
waveform model per SNR (lock probability, integer-error rate).

Clocks: ``τ = d/c`` is one-way ranging, which assumes the transmitter's frame start
is known to the receiver on a common time base (synchronized clocks; DESIGN §6.8).
A clock offset δ adds ``c·δ`` to every range of that receiver; two-way ranging
would cancel it at twice the air time.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
import scipy.fft as sfft

from otfs.config import OtfsConfig

__all__ = [
    "CONSISTENCY_SAMPLES",
    "CoarseTiming",
    "acquire",
    "lock_threshold",
    "preamble",
    "preamble_sample_snr_db",
]

CONSISTENCY_SAMPLES = 1.0
"""Largest |n_c + τ̂ − û| (samples) between the pilot's and the correlator's arrival."""

_ZC_ROOT = 1


@dataclass(frozen=True)
class CoarseTiming:
    """Result of coarse acquisition for ``n`` links.

    Attributes
    ----------
    offset_samples : (n,) int64
        Window offset ``n_c`` (samples after the transmitter's frame start).
    residual_bins : (n,) float
        True residual delay ``u − n_c`` the pilot sees (delay bins; the channel wraps
        it modulo M).
    locked : (n,) bool
        The correlator's own lock decision (peak ≥ threshold).
    arrival_samples : (n,) float
        The correlator's interpolated arrival û (samples), NaN where not locked.
    peak : (n,) float
        ρ² at the chosen lag.
    """

    offset_samples: np.ndarray
    residual_bins: np.ndarray
    locked: np.ndarray
    arrival_samples: np.ndarray
    peak: np.ndarray

    def consistent(self, residual_estimate_bins: np.ndarray) -> np.ndarray:
        """(n,) bool: the pilot's residual agrees with the correlator's arrival."""
        est = self.offset_samples + np.asarray(residual_estimate_bins, dtype=float)
        with np.errstate(invalid="ignore"):
            return self.locked & (np.abs(est - self.arrival_samples) <= CONSISTENCY_SAMPLES)


@cache
def preamble(length: int) -> np.ndarray:
    """(L_p,) complex64 unit-modulus Zadoff–Chu sequence, root 1."""
    n = np.arange(length)
    zc = np.exp(-1j * np.pi * _ZC_ROOT * n * (n + 1) / length).astype(np.complex64)
    zc.setflags(write=False)
    return zc


def preamble_sample_snr_db(cfg: OtfsConfig, pilot_snr_db: np.ndarray | float) -> np.ndarray:
    """SNR per preamble sample: the frame's mean sample power (pilot 1 + data ρ·N_d over
    N·M samples, times the pilot SNR) shifted by ``preamble_power_db``."""
    frame = (1.0 + cfg.data_symbols * cfg.data_to_pilot) / (cfg.N * cfg.M)
    return np.asarray(pilot_snr_db, dtype=float) + 10.0 * np.log10(frame) + cfg.preamble_power_db


def lock_threshold(cfg: OtfsConfig) -> float:
    """x_T: P(max over W lags of Beta(1, L_p − 1) ≥ x_T) ≤ ``acquisition_false_alarm``."""
    lp, w = cfg.preamble_length, cfg.acquisition_window_samples
    return float(-np.expm1(np.log(cfg.acquisition_false_alarm / w) / (lp - 1)))


def _fft_size(cfg: OtfsConfig) -> int:
    return int(2 ** np.ceil(np.log2(cfg.acquisition_window_samples + cfg.preamble_length + 8)))


def _cn(shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    from otfs.channel import complex_awgn  # the simulator's unit complex Gaussian

    return complex_awgn(shape, rng)


def _peak(rho2: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Parabolic interpolation of √ρ² around the integer peak (fractional offset, samples)."""
    n, w = rho2.shape
    rows = np.arange(n)
    a = np.sqrt(rho2[rows, np.clip(idx - 1, 0, w - 1)])
    b = np.sqrt(rho2[rows, idx])
    c = np.sqrt(rho2[rows, np.clip(idx + 1, 0, w - 1)])
    den = a - 2.0 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0, 0.5 * (a - c) / den, 0.0)
    return np.clip(off, -0.5, 0.5)


def _acquire_waveform(
    u: np.ndarray, snr_db: np.ndarray, doppler_hz: np.ndarray, cfg: OtfsConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    n = u.shape[0]
    lp, w = cfg.preamble_length, cfg.acquisition_window_samples
    length = w + lp
    size = _fft_size(cfg)
    s = preamble(lp)
    spec = sfft.fft(s, size)
    k = (sfft.fftfreq(size) * size).astype(np.float32)
    # band-limited fractional delay of the preamble: e^{−j2πku/F} on its spectrum
    phase = np.outer(u.astype(np.float32), k * np.float32(-2.0 * np.pi / size))
    ramp = np.empty(phase.shape, dtype=np.complex64)
    ramp.real, ramp.imag = np.cos(phase), np.sin(phase)
    y = sfft.ifft(spec * ramp, axis=1)[:, :length]
    amp = np.sqrt(10.0 ** (preamble_sample_snr_db(cfg, snr_db) / 10.0)).astype(np.float32)
    t = np.arange(length)
    rot = np.outer(doppler_hz * cfg.sample_period_s, t) + rng.random(n)[:, None]
    gain = np.exp(2j * np.pi * rot).astype(np.complex64) * amp[:, None]
    r = gain * y
    # the frame follows the preamble: Gaussian samples of the frame's mean power
    frame_db = snr_db + 10.0 * np.log10((1.0 + cfg.data_symbols * cfg.data_to_pilot) / (cfg.N * cfg.M))
    frame_amp = np.sqrt(10.0 ** (frame_db / 10.0)).astype(np.float32)
    after = t[None, :] >= (u[:, None] + lp)
    r += np.where(after, _cn((n, length), rng) * frame_amp[:, None], np.complex64(0))
    r += _cn((n, length), rng)
    corr = sfft.ifft(sfft.fft(r, size, axis=1) * np.conj(spec), axis=1)[:, :w]
    energy = np.concatenate(
        [np.zeros((n, 1), dtype=np.float64), np.cumsum(np.abs(r) ** 2, axis=1, dtype=np.float64)],
        axis=1,
    )
    window = energy[:, lp : lp + w] - energy[:, :w]
    rho2 = np.abs(corr) ** 2 / (np.maximum(window, 1e-30) * lp)
    idx = np.argmax(rho2, axis=1)
    return idx + _peak(rho2, idx), rho2[np.arange(n), idx]


@cache
def _straddle(cfg: OtfsConfig) -> tuple[np.ndarray, np.ndarray]:
    """a(δ) on a grid: |noise-free normalized correlation| of the preamble at offset δ."""
    size = _fft_size(cfg)
    spec = sfft.fft(preamble(cfg.preamble_length).astype(np.complex128), size)
    k = sfft.fftfreq(size) * size
    grid = np.linspace(-1.5, 1.5, 301)
    shifted = sfft.ifft(spec[None, :] * np.exp(-2j * np.pi * np.outer(grid, k) / size), axis=1)
    s = preamble(cfg.preamble_length)
    lp = cfg.preamble_length
    c = shifted[:, :lp] @ np.conj(s)
    e = np.sum(np.abs(shifted[:, :lp]) ** 2, axis=1)
    return grid, np.abs(c) / np.sqrt(e * lp)


def _acquire_fast(
    u: np.ndarray, snr_db: np.ndarray, cfg: OtfsConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    n = u.shape[0]
    lp = cfg.preamble_length
    gamma = 10.0 ** (preamble_sample_snr_db(cfg, snr_db) / 10.0)
    lags = np.floor(u)[:, None] + np.array([0.0, 1.0])  # the two lags around u
    grid, a = _straddle(cfg)
    amp = np.sqrt(gamma * lp)[:, None] * np.interp(lags - u[:, None], grid, a)
    z = np.abs(amp + _cn((n, 2), rng)) ** 2  # |c|²/L_p at each lag
    best = np.argmax(z, axis=1)
    rho2 = z[np.arange(n), best] / (lp * (gamma + 1.0))
    # arrival between the two lags, weighted by their correlation amplitudes
    root = np.sqrt(z)
    arrival = lags[:, 0] + root[:, 1] / np.maximum(root.sum(axis=1), 1e-30)
    return arrival, rho2


def acquire(
    delays_s: np.ndarray,
    cfg: OtfsConfig,
    rng: np.random.Generator,
    *,
    snr_db: np.ndarray | float | None = None,
    doppler_hz: np.ndarray | float = 0.0,
) -> CoarseTiming:
    """Coarse timing acquisition of ``n`` frames.

    Parameters
    ----------
    delays_s : (n,) float
        True one-way propagation delays.
    cfg : OtfsConfig
        ``timing`` picks the waveform correlator or its fast model.
    rng : numpy.random.Generator
    snr_db : (n,) float or float, optional
        Pilot SNR of each link (default ``cfg.pilot_snr_db``).
    doppler_hz : (n,) float or float
        Doppler of each link (rotates the preamble; waveform model only).

    Returns
    -------
    CoarseTiming
    """
    u = np.asarray(delays_s, dtype=float) / cfg.sample_period_s
    snr = np.broadcast_to(
        np.asarray(cfg.pilot_snr_db if snr_db is None else snr_db, dtype=float), u.shape
    )
    if cfg.timing == "waveform":
        nu = np.broadcast_to(np.asarray(doppler_hz, dtype=float), u.shape)
        arrival, peak = _acquire_waveform(u, snr, nu, cfg, rng)
    else:
        arrival, peak = _acquire_fast(u, snr, cfg, rng)
    locked = peak >= lock_threshold(cfg)
    offset = np.round(arrival).astype(np.int64) - cfg.timing_backoff_samples
    return CoarseTiming(
        offset_samples=offset,
        residual_bins=u - offset,
        locked=locked,
        arrival_samples=np.where(locked, arrival, np.nan),
        peak=peak,
    )
