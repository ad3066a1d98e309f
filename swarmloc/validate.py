"""The validators every layer uses: one message style, "NAME must be ALLOWED; got VALUE".

Each check returns the value (converted where it says so) or raises ``error`` (a
:class:`~swarmloc.errors.SwarmlocError` subclass, :class:`ConfigError` by default).
"""

from __future__ import annotations

import math
from collections.abc import Collection
from numbers import Integral, Real
from typing import Any

import numpy as np

from swarmloc.errors import ConfigError, SwarmlocError, describe

__all__ = ["check_bool", "check_choice", "check_int", "check_real", "invalid", "is_int"]


def invalid(name: str, allowed: str, value: Any, *, error: type[SwarmlocError] = ConfigError) -> SwarmlocError:
    """The error for ``name`` holding ``value`` where ``allowed`` was expected."""
    return error(f"{name} must be {allowed}; got {describe(value)}")


def is_int(value: Any) -> bool:
    """An integer that is not a bool (numpy integers included)."""
    return isinstance(value, Integral) and not isinstance(value, bool)


def _bounds(lo: Any, hi: Any, lo_open: bool, hi_open: bool) -> str:
    if lo is not None and hi is not None:
        return f" in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    if lo is not None:
        return f" {'>' if lo_open else '>='} {lo}"
    if hi is not None:
        return f" {'<' if hi_open else '<='} {hi}"
    return ""


def check_int(
    name: str, value: Any, *, lo: int | None = None, hi: int | None = None,
    error: type[SwarmlocError] = ConfigError,
) -> int:
    """``value`` as an ``int`` if it is one within ``[lo, hi]``."""
    if not is_int(value) or (lo is not None and value < lo) or (hi is not None and value > hi):
        shown = int(value) if is_int(value) else value  # 5, not np.int64(5)
        raise invalid(name, "an int" + _bounds(lo, hi, False, False), shown, error=error)
    return int(value)


def check_real(
    name: str, value: Any, *, lo: float | None = None, hi: float | None = None,
    lo_open: bool = False, hi_open: bool = False, what: str = "a finite number",
    error: type[SwarmlocError] = ConfigError,
) -> float:
    """``value`` as a ``float`` if it is a finite real number within the bounds."""
    ok = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        v = float(value)
        ok = not (
            (lo is not None and (v <= lo if lo_open else v < lo))
            or (hi is not None and (v >= hi if hi_open else v > hi))
        )
    if not ok:
        raise invalid(name, what + _bounds(lo, hi, lo_open, hi_open), value, error=error)
    return float(value)


def check_choice(
    name: str, value: Any, choices: Collection[Any], *, error: type[SwarmlocError] = ConfigError
) -> Any:
    """``value`` if it is one of ``choices``."""
    if value not in choices:
        raise invalid(name, f"one of {choices}", value, error=error)
    return value


def check_bool(name: str, value: Any, *, error: type[SwarmlocError] = ConfigError) -> bool:
    """``value`` as a ``bool`` if it is one (numpy booleans included)."""
    if not isinstance(value, bool | np.bool_):
        raise invalid(name, "True or False", value, error=error)
    return bool(value)
