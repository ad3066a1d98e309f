"""The OTFS frame: embedded pilot, guard, Gray-mapped QAM data, (I)SFFT.

Grid convention (Raviteja, Phan, Hong 2019): ``x[k, l]`` with Doppler index
``k ∈ [0, N)`` (rows) and delay index ``l ∈ [0, M)`` (columns); a batch of frames is
``(n, N, M)``. One pilot of amplitude 1 sits at ``(k_p, l_p) = (N/2, M/2)``; the guard
is every bin of the columns ``l_p ± (span + margin)`` — the whole Doppler axis,
because fractional Doppler leaks along all of it. Every other bin carries a data
symbol of energy ρ (the data/pilot ratio).

ISFFT / SFFT (unitary, ``norm="ortho"``):

    X[n, m] = 1/√(NM) Σ_k Σ_l x[k, l] e^{+j2π(nk/N − ml/M)}
    y[k, l] = 1/√(NM) Σ_n Σ_m Y[n, m] e^{−j2π(nk/N − ml/M)}
"""

from __future__ import annotations

from functools import cache

import numpy as np
import scipy.fft as sfft_lib

from otfs.config import OtfsConfig
from otfs.fft import fft2, ifft2

__all__ = [
    "build_frames",
    "constellation",
    "count_bit_errors",
    "data_columns",
    "data_mask",
    "data_symbols_of",
    "demap",
    "doppler_row",
    "isfft",
    "isfft_of_reversed",
    "sfft",
    "sfft_to_reversed",
]

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


@cache
def _reverse(n: int) -> np.ndarray:
    return (-np.arange(n)) % n


def isfft(x: np.ndarray, *, workers: int = 1) -> np.ndarray:
    """Inverse symplectic FFT over the last two axes: DD ``(..., N, M)`` → TF ``(..., N, M)``."""
    return isfft_of_reversed(np.take(x, _reverse(x.shape[-2]), axis=-2), workers=workers)


def sfft(Y: np.ndarray, *, workers: int = 1) -> np.ndarray:
    """Symplectic FFT over the last two axes: TF ``(..., N, M)`` → DD ``(..., N, M)``."""
    return np.take(sfft_to_reversed(Y, workers=workers), _reverse(Y.shape[-2]), axis=-2)


def isfft_of_reversed(x_rev: np.ndarray, *, workers: int = 1) -> np.ndarray:
    """ISFFT of a frame stored Doppler-reversed (``x_rev[..., (−k) mod N, :] = x[..., k, :]``).

    The ``e^{+j2πnk/N}`` sum over the Doppler index is a forward DFT of the
    index-reversed frame, so one 2-D FFT call does it instead of an inverse and a
    forward 1-D call; the simulator builds its frames reversed.
    FFTW does the transform when pyFFTW is installed (:mod:`otfs.fft`).
    """
    if workers != 1:
        return sfft_lib.fft2(x_rev, norm="ortho", workers=workers)
    return fft2(x_rev)


def sfft_to_reversed(Y: np.ndarray, *, workers: int = 1) -> np.ndarray:
    """SFFT whose result is stored Doppler-reversed (one 2-D inverse FFT call)."""
    if workers != 1:
        return sfft_lib.ifft2(Y, norm="ortho", workers=workers)
    return ifft2(Y)


def doppler_row(k: np.ndarray | int, n_doppler: int, doppler_reversed: bool) -> np.ndarray:
    """Storage row of Doppler index ``k`` in a plain or Doppler-reversed frame."""
    k = np.asarray(k)
    return (-k) % n_doppler if doppler_reversed else k % n_doppler


@cache
def _pam_levels(levels: int) -> tuple[np.ndarray, np.ndarray]:
    """Gray-coded PAM: (amplitude of each code word, code word of each amplitude rank)."""
    gray = np.array([i ^ (i >> 1) for i in range(levels)])
    amp_of_rank = 2.0 * np.arange(levels) - (levels - 1)
    amp_of_code = np.empty(levels)
    amp_of_code[gray] = amp_of_rank
    return amp_of_code, gray


@cache
def constellation(modulation: str) -> np.ndarray:
    """(2^b,) complex64 unit-energy Gray square-QAM points, indexed by the symbol's bits.

    The high half of the bits selects the in-phase level, the low half the quadrature
    level; neighbours differ in one bit.
    """
    bps = {"qpsk": 2, "16qam": 4}[modulation]
    half = bps // 2
    levels = 2**half
    amp, _ = _pam_levels(levels)
    idx = np.arange(2**bps)
    pts = amp[idx >> half] + 1j * amp[idx & (levels - 1)]
    pts /= np.sqrt(np.mean(np.abs(pts) ** 2))
    pts.setflags(write=False)
    return pts.astype(np.complex64)


def demap(symbols: np.ndarray, modulation: str) -> np.ndarray:
    """Hard Gray-QAM decisions.

    Parameters
    ----------
    symbols : (...,) complex
        Equalized symbols on the unit-energy constellation scale.
    modulation : str

    Returns
    -------
    (...,) uint8
        Symbol indices (the bits), as used by :func:`constellation`.
    """
    if modulation == "qpsk":  # bit 1 ↔ +1 on each axis (see constellation)
        hi = (symbols.real > 0).view(np.uint8)
        return (hi << 1) | (symbols.imag > 0).view(np.uint8)
    bps = {"qpsk": 2, "16qam": 4}[modulation]
    half = bps // 2
    levels = 2**half
    _, gray = _pam_levels(levels)
    scale = np.sqrt(2.0 * (levels**2 - 1) / 3.0)  # amplitude of the unit-energy grid step 1

    def rank(v: np.ndarray) -> np.ndarray:
        r = np.floor((v * scale + levels) / 2.0)
        return np.clip(r, 0, levels - 1).astype(np.intp)

    hi = gray[rank(symbols.real)]
    lo = gray[rank(symbols.imag)]
    return ((hi << half) | lo).astype(np.uint8)


def count_bit_errors(sent: np.ndarray, decided: np.ndarray) -> np.ndarray:
    """Bit errors per frame between symbol indices ``(n, n_data)`` uint8 → ``(n,)`` int64."""
    return _POPCOUNT[np.bitwise_xor(sent, decided)].sum(axis=-1, dtype=np.int64)


@cache
def data_columns(cfg: OtfsConfig) -> tuple[slice, slice]:
    """The two blocks of data columns, left and right of the guard."""
    _, lp = cfg.pilot_bin
    g = cfg.guard_half_bins
    return slice(0, lp - g), slice(lp + g + 1, cfg.M)


@cache
def data_mask(cfg: OtfsConfig) -> np.ndarray:
    """(N, M) bool: True on data bins (outside the guard columns)."""
    mask = np.zeros((cfg.N, cfg.M), dtype=bool)
    for block in data_columns(cfg):
        mask[:, block] = True
    mask.setflags(write=False)
    return mask


def data_symbols_of(
    frames: np.ndarray, cfg: OtfsConfig, *, doppler_reversed: bool = False
) -> np.ndarray:
    """(n, cfg.data_symbols) data bins of DD frames ``(n, N, M)``, row-major order."""
    left, right = data_columns(cfg)
    n = frames.shape[0]
    blocks = np.concatenate((frames[:, :, left], frames[:, :, right]), axis=2)
    if doppler_reversed:
        blocks = np.take(blocks, _reverse(cfg.N), axis=1)
    return blocks.reshape(n, -1)


def build_frames(
    symbol_idx: np.ndarray, cfg: OtfsConfig, *, doppler_reversed: bool = False
) -> np.ndarray:
    """DD frames with pilot, guard and data.

    Parameters
    ----------
    symbol_idx : (n, cfg.data_symbols) uint8
        Data symbol indices (bits) in row-major order of the data bins.
    cfg : OtfsConfig
    doppler_reversed : bool
        Store Doppler index ``k`` in row ``(−k) mod N`` (for :func:`isfft_of_reversed`).

    Returns
    -------
    (n, N, M) complex64
        Pilot 1 at ``cfg.pilot_bin``, zeros on the rest of the guard, data symbols of
        energy ``cfg.data_to_pilot`` elsewhere.
    """
    n = symbol_idx.shape[0]
    pts = constellation(cfg.modulation) * np.float32(np.sqrt(cfg.data_to_pilot))
    left, right = data_columns(cfg)
    width = left.stop - left.start
    data = np.take(pts, symbol_idx).reshape(n, cfg.N, -1)
    x = np.zeros((n, cfg.N, cfg.M), dtype=np.complex64)
    if doppler_reversed:  # row 0 stays, rows 1.. N−1 take k = N−1 .. 1
        x[:, 0, left] = data[:, 0, :width]
        x[:, 0, right] = data[:, 0, width:]
        x[:, 1:, left] = data[:, :0:-1, :width]
        x[:, 1:, right] = data[:, :0:-1, width:]
    else:
        x[:, :, left] = data[:, :, :width]
        x[:, :, right] = data[:, :, width:]
    kp, lp = cfg.pilot_bin
    x[:, doppler_row(kp, cfg.N, doppler_reversed), lp] = 1.0
    return x


def random_symbols(n: int, cfg: OtfsConfig, rng: np.random.Generator) -> np.ndarray:
    """(n, cfg.data_symbols) uint8 uniformly random symbol indices (i.i.d. bits).

    Drawn as raw bytes and unpacked, which is cheaper than ``rng.integers``.
    """
    bps = cfg.bits_per_symbol
    n_bits = n * cfg.data_symbols * bps
    bits = np.unpackbits(np.frombuffer(rng.bytes((n_bits + 7) // 8), dtype=np.uint8))[:n_bits]
    bits = bits.reshape(n, cfg.data_symbols, bps)
    idx = bits[:, :, 0].copy()
    for b in range(1, bps):
        idx <<= 1
        idx |= bits[:, :, b]
    return idx
