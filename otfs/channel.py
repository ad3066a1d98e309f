"""Delay–Doppler channel with fractional delay and Doppler, and AWGN.

Each path ``p`` has a complex gain ``h_p``, a delay ``τ_p = l_p/(MΔf)`` and a Doppler
``ν_p = k_p·Δf/N``, with ``l_p`` and ``k_p`` real numbers of bins (fractional).

Ideal pulses (the paper's model). The time–frequency channel is multiplicative,

    H[n, m] = Σ_p h_p e^{j2π ν_p n T} e^{−j2π m Δf τ_p},      T = 1/Δf,

so in the DD domain the received frame is the 2-D circular convolution of the sent
frame with the spreading function

    h_w[k, l] = Σ_p h_p D_N(k_p − k) · D_M(l − l_p),
    D_L(x) = 1/L Σ_{i=0}^{L−1} e^{j2π i x/L} = e^{jπ(L−1)x/L} sin(πx) / (L sin(πx/L)),

a product of Dirichlet kernels with their phase terms (:func:`dd_spreading`). The
simulator applies it in the TF domain (:func:`tf_response`), which is the cheap way;
the tests check it against the closed form and an explicit DFT-matrix route.

Rectangular pulses with one cyclic prefix per frame (Raviteja et al. 2018). The
transmit samples are ``s[nM + l] = 1/√N Σ_k x[k, l] e^{j2πnk/N}``; the prefix makes
the delay circular over the whole frame; the received samples are
``r[t] = Σ_p h_p e^{j2π k_p t/(NM)} s[t − l_p]`` (the path phase ``e^{−j2πν_pτ_p}``
is absorbed into ``h_p``, as in the ideal model). A fractional delay is applied as a
band-limited circular shift over the frame (phase ramp on the frame's NM-point
DFT), which for integer delays is exactly the prefix-circular shift.

Noise is circularly-symmetric complex Gaussian of unit variance per sample; all
transforms are unitary, so it has unit variance per DD bin and per TF bin alike.
"""

from __future__ import annotations

import numpy as np
import scipy.fft as sfft_lib

from otfs.frame import isfft, sfft

__all__ = [
    "apply_channel",
    "complex_awgn",
    "dd_spreading",
    "dirichlet",
    "frame_shift",
    "phasor",
    "rect_demodulate",
    "rect_modulate",
    "tf_response",
]


def dirichlet(x: np.ndarray, length: int) -> np.ndarray:
    """``D_L(x) = 1/L Σ_{i<L} e^{j2πix/L}`` for real ``x`` (any shape), complex128."""
    x = np.asarray(x, dtype=float)
    # reduce to [−L/2, L/2): D_L is L-periodic and there sinc(x/L) has no zero
    xr = x - length * np.round(x / length)
    return (
        np.exp(1j * np.pi * (length - 1) * x / length)
        * (np.sinc(xr) / np.sinc(xr / length))
        * (
            np.cos(np.pi * (x - xr))  # sin(πx)/sin(πx/L) changes sign with each period of x
            / np.cos(np.pi * (x - xr) / length)
        )
    )


def phasor(bins: np.ndarray, length: int, dtype: type = np.complex64) -> np.ndarray:
    """(n, L) ``e^{j2π θ i/L}`` for ``θ = bins (n,)`` and ``i < L``.

    Phases are computed in the precision of ``dtype`` (float32 for complex64: an
    absolute phase error ~1e-6 rad, far below the complex64 data, and much faster).
    """
    real = np.float64 if np.dtype(dtype) == np.complex128 else np.float32
    step = (np.arange(length) * (2.0 * np.pi / length)).astype(real)
    phase = np.outer(np.asarray(bins, dtype=real), step)
    out = np.empty(phase.shape, dtype=dtype)
    out.real = np.cos(phase)
    out.imag = np.sin(phase)
    return out


def _paths(delay_bins: np.ndarray, doppler_bins: np.ndarray, gains: np.ndarray):
    """Path parameters as ``(n, P)`` arrays (a 1-D input is one path per frame)."""
    out = []
    for arr, dtype in ((delay_bins, float), (doppler_bins, float), (gains, complex)):
        a = np.asarray(arr, dtype=dtype)
        out.append(a[:, None] if a.ndim == 1 else a)
    return tuple(out)


def tf_response(
    delay_bins: np.ndarray,
    doppler_bins: np.ndarray,
    gains: np.ndarray,
    M: int,
    N: int,
    *,
    dtype: type = np.complex64,
) -> np.ndarray:
    """Time–frequency channel of ideal pulses.

    Parameters
    ----------
    delay_bins, doppler_bins : (n,) or (n, P) float
        Path delays (delay bins) and Dopplers (Doppler bins).
    gains : (n,) or (n, P) complex
        Path gains.
    M, N : int

    Returns
    -------
    (n, N, M) complex
        ``H[n, m] = Σ_p h_p e^{j2π k_p n/N} e^{−j2π l_p m/M}``.
    """
    tau, nu, h = _paths(delay_bins, doppler_bins, gains)
    H = None
    for p in range(tau.shape[1]):
        a = (phasor(nu[:, p], N, np.complex128) * h[:, p, None]).astype(dtype)
        term = a[:, :, None] * phasor(-tau[:, p], M, dtype)[:, None, :]
        H = term if H is None else H + term
    return H


def dd_spreading(
    delay_bins: np.ndarray, doppler_bins: np.ndarray, gains: np.ndarray, M: int, N: int
) -> np.ndarray:
    """Closed-form DD spreading function ``h_w[k, l]`` (product of Dirichlet kernels).

    Same parameters as :func:`tf_response`; returns ``(n, N, M)`` complex128 with
    ``y = x ⊛ h_w`` (2-D circular convolution) for ideal pulses.
    """
    tau, nu, h = _paths(delay_bins, doppler_bins, gains)
    dk = dirichlet(nu[:, :, None] - np.arange(N), N)  # (n, P, N)
    dl = dirichlet(np.arange(M) - tau[:, :, None], M)  # (n, P, M)
    return np.einsum("np,npk,npm->nkm", h, dk, dl)


def rect_modulate(x: np.ndarray) -> np.ndarray:
    """DD frames ``(n, N, M)`` → rect-pulse time samples ``(n, N·M)``, index ``t = nM + l``."""
    n, N, M = x.shape
    return sfft_lib.ifft(x, axis=1, norm="ortho").reshape(n, N * M)


def rect_demodulate(r: np.ndarray, N: int, M: int) -> np.ndarray:
    """Rect-pulse time samples ``(n, N·M)`` (prefix removed) → DD frames ``(n, N, M)``."""
    return sfft_lib.fft(r.reshape(r.shape[0], N, M), axis=1, norm="ortho")


def frame_shift(s: np.ndarray, delay_samples: np.ndarray) -> np.ndarray:
    """Band-limited circular delay of each frame ``(n, L)`` by ``delay_samples (n,)``."""
    length = s.shape[-1]
    q = sfft_lib.fftfreq(length) * length  # symmetric bins: band-limited interpolation
    ramp = np.exp(-2j * np.pi * np.outer(delay_samples, q) / length).astype(s.dtype)
    return sfft_lib.ifft(sfft_lib.fft(s, axis=-1) * ramp, axis=-1)


def apply_channel(
    x: np.ndarray,
    delay_bins: np.ndarray,
    doppler_bins: np.ndarray,
    gains: np.ndarray,
    *,
    pulse: str = "ideal",
) -> np.ndarray:
    """Noise-free received DD frames.

    Parameters
    ----------
    x : (n, N, M) complex
        Sent DD frames.
    delay_bins, doppler_bins : (n,) or (n, P) float
    gains : (n,) or (n, P) complex
    pulse : {"ideal", "rect"}

    Returns
    -------
    (n, N, M) complex
    """
    _, N, M = x.shape
    if pulse == "ideal":
        return sfft(tf_response(delay_bins, doppler_bins, gains, M, N, dtype=x.dtype) * isfft(x))
    tau, nu, h = _paths(delay_bins, doppler_bins, gains)
    s = rect_modulate(x)
    t = np.arange(N * M) / (N * M)
    r = np.zeros_like(s)
    for p in range(tau.shape[1]):
        phasor = np.exp(2j * np.pi * np.outer(nu[:, p], t)) * h[:, p : p + 1]
        r += phasor.astype(s.dtype) * frame_shift(s, tau[:, p])
    return rect_demodulate(r, N, M)


def complex_awgn(shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Unit-variance circular complex Gaussian noise, complex64.

    Drawn as ``√E · e^{jθ}`` with ``E ~ Exp(1)`` (ziggurat, untruncated tail) and
    ``θ ~ U[0, 2π)``: exactly complex Gaussian, and cheaper than two
    ``standard_normal`` draws, which dominate the simulator's cost otherwise.
    """
    size = int(np.prod(shape))
    radius = rng.standard_exponential(size, dtype=np.float32)
    np.sqrt(radius, out=radius)
    theta = rng.random(size, dtype=np.float32)
    theta *= np.float32(2.0 * np.pi)
    out = np.empty(size, dtype=np.complex64)
    out.real = np.cos(theta) * radius
    out.imag = np.sin(theta) * radius
    return out.reshape(shape)
