"""Small helpers of the tables the application prints (run summary, fault campaign)."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

__all__ = ["fmt", "median"]


def fmt(x: Any, digits: int = 3, *, scale: float = 1.0) -> str:
    """``x * scale`` with ``digits`` decimals; a dash for a missing or non-finite value."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x * scale:.{digits}f}"


def median(values: Iterable[Any]) -> float:
    """Median of the finite values (``None`` and NaN left out); NaN if there are none."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    return float(np.median(v)) if v.size else math.nan
