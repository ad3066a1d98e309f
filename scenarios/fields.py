"""The scenario model's declarative field checks.

Each section field declares its check in its metadata (``real``, ``integer``,
``one_of``, ...); :class:`Section` applies them in order in ``__post_init__``
(normalizing, e.g. int → float) and then the section's own cross-field rules in
``_validate()``. Every error is a :class:`~swarmloc.errors.ScenarioError` naming
``[section].key``, what is allowed and what came (:func:`swarmloc.validate.invalid`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

from swarmloc.errors import ScenarioError
from swarmloc.validate import invalid


def key_path(section: str, key: str) -> str:
    return f"[{section}].{key}" if section else key


def bad(section: str, key: str, requirement: str, got: object) -> ScenarioError:
    return invalid(key_path(section, key), requirement, got, error=ScenarioError)


def is_number(value: object) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_
    )


def requirement_text(
    kind: str,
    lo: float | None,
    hi: float | None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> str:
    """E.g. "a finite number >= 0 and < 1"."""
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi is not None:
        parts.append(f"{'<' if hi_open else '<='} {hi:g}")
    return kind + (" " + " and ".join(parts) if parts else "")


def number(
    section: str,
    key: str,
    value: object,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    allow_inf: bool = False,
) -> float:
    """Check a real number in a range and return it as a float."""
    kind = "a number" if allow_inf else "a finite number"
    requirement = requirement_text(kind, lo, hi, lo_open=lo_open, hi_open=hi_open)
    if not is_number(value):
        raise bad(section, key, requirement, value)
    x = float(value)  # type: ignore[arg-type]
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise bad(section, key, requirement, value)
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise bad(section, key, requirement, value)
    if hi is not None and (x > hi or (hi_open and x == hi)):
        raise bad(section, key, requirement, value)
    return x


def integer(
    section: str, key: str, value: object, *, lo: int | None = None, hi: int | None = None
) -> int:
    requirement = requirement_text("an int", lo, hi)
    if not isinstance(value, int | np.integer) or isinstance(value, bool):
        raise bad(section, key, requirement, value)
    n = int(value)
    if (lo is not None and n < lo) or (hi is not None and n > hi):
        raise bad(section, key, requirement, value)
    return n


def choice(section: str, key: str, value: object, allowed: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise bad(section, key, "one of " + ", ".join(repr(a) for a in allowed), value)
    return value


def boolean(section: str, key: str, value: object) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise bad(section, key, "true or false", value)
    return bool(value)


def text(section: str, key: str, value: object) -> str:
    if not isinstance(value, str):
        raise bad(section, key, "a string", value)
    return value


def set_field(obj: object, name: str, value: object) -> None:
    # Normalizes a field of a frozen dataclass inside __post_init__ (int → float etc.).
    object.__setattr__(obj, name, value)


Check = Callable[[str, str, object], object]


def checked(default: object, check: Check) -> Any:
    return field(default=default, metadata={"check": check})


def real(default: float, **bounds: Any) -> Any:
    return checked(default, lambda s, k, v: number(s, k, v, **bounds))


def int_field(default: int, *, lo: int | None = None, hi: int | None = None) -> Any:
    return checked(default, lambda s, k, v: integer(s, k, v, lo=lo, hi=hi))


def one_of(default: str, allowed: tuple[str, ...]) -> Any:
    return checked(default, lambda s, k, v: choice(s, k, v, allowed))


def flag(default: bool) -> Any:
    return checked(default, boolean)


def reals(default: tuple[float, ...], requirement: str, ok: Callable[[list[float]], bool]) -> Any:
    """A fixed-length list of finite numbers, stored as a tuple of floats."""

    def check(section: str, key: str, value: object) -> tuple[float, ...]:
        if not isinstance(value, list | tuple | np.ndarray) or len(value) != len(default):
            raise bad(section, key, requirement, value)
        if not all(is_number(v) and math.isfinite(float(v)) for v in value):
            raise bad(section, key, requirement, value)
        out = [float(v) for v in value]
        if not ok(out):
            raise bad(section, key, requirement, value)
        return tuple(out)

    return checked(default, check)


@dataclass(frozen=True)
class Section:
    SECTION: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in fields(self):
            check = f.metadata.get("check")
            if check is not None:
                set_field(self, f.name, check(self.SECTION, f.name, getattr(self, f.name)))
        self._validate()

    def _validate(self) -> None:
        """Rules that involve several fields of the section."""
