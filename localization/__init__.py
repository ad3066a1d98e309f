"""Relative localization of a swarm from its range matrix (DESIGN.md §2–§6).

``localize(ranges, ...)`` returns a :class:`LocalizationResult`; metrics live in
:mod:`localization.metrics`, the Cramér–Rao bound in :mod:`localization.crlb`,
synthetic swarms in :mod:`localization.synthetic`.
"""

from __future__ import annotations

from .options import LocalizeOptions
from .pipeline import LocalizationResult, localize
from .warm import WarmCache, WarmFallback, warm_localize

__all__ = ["LocalizationResult", "LocalizeOptions", "WarmCache", "WarmFallback", "localize", "warm_localize"]
