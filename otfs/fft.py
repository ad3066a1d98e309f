"""Batched 2-D FFTs over the last two axes: FFTW plans when pyFFTW is installed, else scipy.fft.

For the simulator's batches of 32 × 32 complex64 frames FFTW is faster than scipy's
pocketfft (docs/results.md), and the 2-D transforms are a large part of a frame's
cost. pyFFTW is optional: without it the
same unitary transforms come from ``scipy.fft`` (results agree to float32
rounding, ~1e-6).

Plans are built with ``FFTW_ESTIMATE`` (deterministic, no timing-dependent
choices) and kept per thread (no shared state between worker threads), at most
``_MAX_PLANS`` per thread so that odd batch sizes do not pile up memory.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import scipy.fft as sfft_lib

try:  # optional accelerator
    import pyfftw
    import pyfftw.builders
except ImportError:  # pragma: no cover - exercised where pyFFTW is absent
    pyfftw = None

__all__ = ["HAVE_FFTW", "fft2", "ifft2"]

HAVE_FFTW = pyfftw is not None
_MAX_PLANS = 4
_local = threading.local()


def _plan(kind: str, shape: tuple[int, ...]) -> Any:
    plans: dict = getattr(_local, "plans", None) or {}
    _local.plans = plans
    key = (kind, shape)
    plan = plans.pop(key, None)
    if plan is None:
        template = pyfftw.empty_aligned(shape, dtype="complex64")
        plan = getattr(pyfftw.builders, kind)(
            template, axes=(-2, -1), planner_effort="FFTW_ESTIMATE", threads=1, avoid_copy=False
        )
        while len(plans) >= _MAX_PLANS:
            plans.pop(next(iter(plans)))  # least recently used first
    plans[key] = plan
    return plan


def _run(kind: str, x: np.ndarray) -> np.ndarray:
    if not HAVE_FFTW or x.dtype != np.complex64 or x.ndim < 2 or x.size == 0:
        return getattr(sfft_lib, kind)(x, norm="ortho")
    out = pyfftw.empty_aligned(x.shape, dtype="complex64")
    return _plan(kind, x.shape)(x, output_array=out, normalise_idft=False, ortho=True)


def fft2(x: np.ndarray) -> np.ndarray:
    """Unitary forward 2-D DFT over the last two axes (``norm="ortho"``)."""
    return _run("fft2", x)


def ifft2(x: np.ndarray) -> np.ndarray:
    """Unitary inverse 2-D DFT over the last two axes (``norm="ortho"``)."""
    return _run("ifft2", x)
