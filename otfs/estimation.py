"""Embedded-pilot estimation: integer peak, off-grid refinement, threshold detection.

Around the pilot, one path is modelled as

    y[q, d] = h · D_N(ν − q) · D_M(d − τ) + noise + data leakage          (otfs.channel)

for Doppler offsets ``q`` and delay offsets ``d`` (bins) from the pilot bin, with
fractional ``ν``, ``τ``. Writing ``D_L(x) = e^{jπ(L−1)x/L} R_L(x)`` with the real
kernel ``R_L(x) = sin(πx)/(L sin(πx/L)) = sinc(x)/sinc(x/L)``, the phase terms
factor out of the window once (``ỹ[q, d] = e^{jπ(N−1)q/N} e^{−jπ(M−1)d/M} y[q, d]``)
and the ML estimate for unknown ``h`` maximizes the matched-filter cost

    J(τ, ν) = |Σ_q Σ_d R_N(ν − q) R_M(d − τ) ỹ[q, d]|² / (Σ_q R_N(ν − q)² · Σ_d R_M(d − τ)²).

The window truncates the kernels, so the normalization varies with the fractional
part and must stay in the cost, or the estimate is pulled towards integer bins.

Vectorized over links:

1. Integer peak ``(q0, d0)`` of ``|y|²`` among the residuals the guard allows
   (``d ∈ [0, span + 1]``); the delay window is then ``d0 ± estimation_half_width``,
   so it sits centred on the pilot and keeps the full guard distance from the data
   on both sides, whatever the residual.
2. Start values from a grid of ``J`` over ±0.75 bin around the peak (step 1/4
   bin), delay first (Doppler at the peak row), then Doppler. A two-bin
   magnitude-ratio start picks the wrong side of a half-bin delay when noise
   makes both neighbours equal (rare, but it happens at 20 dB), and two
   Newton rounds do not recover from there; the grid start lies in the main lobe.
3. ``newton_iterations`` alternating rounds of one Newton step on ``log J`` in ``τ``
   (Doppler-matched delay profile) and one in ``ν`` (delay-matched Doppler
   profile); derivatives by central differences (h = 1e-3 bin, error ~1e-6 bin);
   steps limited to ±0.5 bin, a non-concave point takes a small ascent step.
4. ``ĥ`` (least squares on the model), and the detection metric ``J/σ²`` (σ² = 1).

With extra paths, strongest-first successive cancellation finds one path at a
time, then each is re-estimated once with the others subtracted.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from otfs.config import OtfsConfig

__all__ = ["PilotEstimate", "estimate_paths", "window_columns"]

_H = 1e-3  # finite-difference step (bins)


@dataclass(frozen=True)
class PilotEstimate:
    """Per-link, per-path pilot estimates (P paths, strongest first).

    Attributes
    ----------
    delay_bins : (n, P) float
        Residual delay relative to the pilot bin, delay bins.
    doppler_bins : (n, P) float
        Doppler, Doppler bins.
    gain : (n, P) complex
        Path gain for a unit pilot.
    metric : (n, P) float
        Matched-filter SNR estimate ``J/σ²`` (linear).
    detected : (n, P) bool
        Above the threshold and inside the span the guard was designed for.
    """

    delay_bins: np.ndarray
    doppler_bins: np.ndarray
    gain: np.ndarray
    metric: np.ndarray
    detected: np.ndarray

    @property
    def first_path(self) -> np.ndarray:
        """(n,) int index of the earliest detected path (0 where none is detected)."""
        tau = np.where(self.detected, self.delay_bins, np.inf)
        return np.argmin(tau, axis=1)


def window_columns(cfg: OtfsConfig) -> np.ndarray:
    """(C,) delay offsets the receiver transforms: ``[−W, span + 1 + W]``."""
    w = cfg.estimation_half_width
    return np.arange(-w, cfg.residual_span_bins + 2 + w)


@cache
def _centering(cfg: OtfsConfig) -> np.ndarray:
    """(R, C) phases that turn the Dirichlet kernels of the window real."""
    q = cfg.window_dopplers
    d = window_columns(cfg)
    return np.exp(
        1j * np.pi * ((cfg.N - 1) / cfg.N * q[:, None] - (cfg.M - 1) / cfg.M * d[None, :])
    )


def _kernel(positions: np.ndarray, theta: np.ndarray, length: int) -> np.ndarray:
    """``R_L(p − θ)`` at integer positions ``p`` (broadcast with ``θ``).

    ``sin(π(p − θ)) = −(−1)^p sin(πθ)`` needs one sine per θ, not per position.
    """
    positions = np.asarray(positions, dtype=float)
    den = np.sin((np.pi / length) * (positions - theta))
    den *= length
    at_peak = np.abs(den) < 1e-9  # R_L(0) = 1
    np.copyto(den, 1.0, where=at_peak)
    out = (2.0 * (positions % 2.0) - 1.0) * np.sin(np.pi * theta) / den
    np.copyto(out, 1.0, where=at_peak)
    return out


def _log_cost(theta: np.ndarray, positions: np.ndarray, profile: np.ndarray, length: int):
    """log J(θ) for real kernels on per-link ``positions`` (n, C) and profiles (n, C)."""
    g = _kernel(positions, theta[:, None], length)
    c = np.einsum("nc,nc->n", g, profile)
    return np.log(np.maximum(np.abs(c) ** 2, 1e-300)) - np.log(np.einsum("nc,nc->n", g, g))


_GRID = np.arange(-3, 4) / 4.0


def _grid_start(centre: np.ndarray, positions: np.ndarray, profile: np.ndarray, length: int):
    """Best of ``J`` on ``centre + _GRID`` for per-link ``positions`` and profiles (n, C)."""
    thetas = centre[:, None] + _GRID  # (n, G)
    g = _kernel(positions[:, None, :], thetas[:, :, None], length)  # (n, G, C)
    c = np.einsum("ngc,nc->ng", g, profile)
    cost = np.abs(c) ** 2 / np.einsum("ngc,ngc->ng", g, g)
    return thetas[np.arange(thetas.shape[0]), np.argmax(cost, axis=1)]


def _newton(theta: np.ndarray, positions: np.ndarray, profile: np.ndarray, length: int):
    f0 = _log_cost(theta, positions, profile, length)
    fp = _log_cost(theta + _H, positions, profile, length)
    fm = _log_cost(theta - _H, positions, profile, length)
    d1 = (fp - fm) / (2.0 * _H)
    d2 = (fp - 2.0 * f0 + fm) / _H**2
    concave = d2 < 0.0
    step = np.where(concave, -d1 / np.where(concave, d2, -1.0), 0.1 * np.sign(d1))
    return theta + np.clip(step, -0.5, 0.5)


def _estimate_one(
    yt: np.ndarray, cfg: OtfsConfig, start: tuple[np.ndarray, np.ndarray] | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One path from the centred window ``yt`` (n, R, C): (τ, ν, h̃, metric), h̃ centred."""
    n, R, _ = yt.shape
    cols = window_columns(cfg)
    q = cfg.window_dopplers.astype(float)
    w = cfg.estimation_half_width
    power = np.abs(yt) ** 2
    if start is None:
        lo = w  # column index of offset 0
        search = power[:, :, lo : lo + cfg.residual_span_bins + 2]
        flat = np.argmax(search.reshape(n, -1), axis=1)
        q0, d0 = np.divmod(flat, search.shape[2])
        d0 = d0 + lo
        tau = cols[d0].astype(float)
        nu = q[q0]
    else:
        tau, nu = start
        d0 = np.clip(np.round(tau).astype(np.intp) + w, w, w + cfg.residual_span_bins + 1)
    sel = d0[:, None] + np.arange(-w, w + 1)  # (n, 2W+1) column indices, centred on the peak
    yw = np.take_along_axis(yt, sel[:, None, :], axis=2)
    pos = cols[sel].astype(float)
    qpos = np.broadcast_to(q, (n, R))
    if start is None:
        rq = _kernel(q, nu[:, None], cfg.N)
        tau = _grid_start(tau, pos, np.einsum("nq,nqd->nd", rq, yw), cfg.M)
        rd = _kernel(pos, tau[:, None], cfg.M)
        nu = _grid_start(nu, qpos, np.einsum("nd,nqd->nq", rd, yw), cfg.N)
    for _ in range(cfg.newton_iterations):
        rq = _kernel(q, nu[:, None], cfg.N)
        tau = _newton(tau, pos, np.einsum("nq,nqd->nd", rq, yw), cfg.M)
        rd = _kernel(pos, tau[:, None], cfg.M)
        nu = _newton(nu, qpos, np.einsum("nd,nqd->nq", rd, yw), cfg.N)
    rq = _kernel(q, nu[:, None], cfg.N)
    rd = _kernel(pos, tau[:, None], cfg.M)
    c = np.einsum("nq,nqd,nd->n", rq, yw, rd)
    energy = np.einsum("nq,nq->n", rq, rq) * np.einsum("nd,nd->n", rd, rd)
    return tau, nu, c / energy, np.abs(c) ** 2 / energy


def _model(cfg: OtfsConfig, tau: np.ndarray, nu: np.ndarray, gain_c: np.ndarray) -> np.ndarray:
    """(n, R, C) centred-window model of one path with centred gain ``gain_c``."""
    rq = _kernel(cfg.window_dopplers, nu[:, None], cfg.N)
    rd = _kernel(window_columns(cfg), tau[:, None], cfg.M)
    return gain_c[:, None, None] * rq[:, :, None] * rd[:, None, :]


def estimate_paths(window: np.ndarray, cfg: OtfsConfig, *, n_paths: int = 1) -> PilotEstimate:
    """Estimate up to ``n_paths`` paths from the pilot window.

    Parameters
    ----------
    window : (n, R, C) complex
        Received DD bins at Doppler offsets ``cfg.window_dopplers`` (rows) and delay
        offsets :func:`window_columns` (columns) from the pilot bin; noise variance 1.
    cfg : OtfsConfig
    n_paths : int
        Paths to look for (strongest first).

    Returns
    -------
    PilotEstimate
    """
    yt = np.asarray(window, dtype=np.complex128) * _centering(cfg)
    n = yt.shape[0]
    est = np.zeros((4, n, n_paths), dtype=np.complex128)
    for p in range(n_paths):
        tau, nu, hc, metric = _estimate_one(yt, cfg, None)
        est[:, :, p] = tau, nu, hc, metric
        if n_paths > 1:
            yt = yt - _model(cfg, tau, nu, hc)
    if n_paths > 1:
        for p in range(n_paths):
            tau, nu, hc = est[0, :, p].real, est[1, :, p].real, est[2, :, p]
            yt = yt + _model(cfg, tau, nu, hc)
            tau, nu, hc, metric = _estimate_one(yt, cfg, (tau, nu))
            est[:, :, p] = tau, nu, hc, metric
            yt = yt - _model(cfg, tau, nu, hc)
    tau, nu, metric = est[0].real, est[1].real, est[3].real
    # undo the centring: c = e^{−jπ(N−1)ν/N} e^{+jπ(M−1)τ/M} c̃
    gain = est[2] * np.exp(1j * np.pi * ((cfg.M - 1) / cfg.M * tau - (cfg.N - 1) / cfg.N * nu))
    threshold = 10.0 ** (cfg.detection_threshold_db / 10.0)
    detected = (
        (metric >= threshold)
        & (tau >= -0.5)
        & (tau <= cfg.residual_span_bins + 0.5)
        & (np.abs(nu) <= cfg.doppler_window_bins - 0.5)
        & np.isfinite(tau)
        & np.isfinite(nu)
    )
    return PilotEstimate(tau, nu, gain, metric, detected)
