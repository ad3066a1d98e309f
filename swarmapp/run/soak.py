"""What a run's summary says about its link and about a long run (issue 18).

:func:`link_totals` sums the station's per-round link accounting (bytes received,
airtime at the scenario's rate, utilisation of the period). :func:`soak_windows` cuts
the run into windows of ``SOAK_WINDOW`` of its rounds and gives each the station's RSS,
its latency p50/p99 (station time per round, and how far behind the schedule it
finished) and the rounds lost; :func:`soak_verdict` compares the last window with the
first. ``swarmloc run`` prints them (:mod:`swarmapp.run.runner`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["SOAK_MIN_ROUNDS", "SOAK_WINDOW", "link_totals", "soak_verdict", "soak_windows"]

SOAK_WINDOW = 0.1
"""A soak window is this fraction of the run's rounds."""

SOAK_MIN_ROUNDS = 100
"""``swarmloc run`` prints the soak table from this many rounds on (10 rounds a window)."""


def _finite(values: list[Any]) -> np.ndarray:
    a = np.asarray([v for v in values if v is not None], dtype=float)
    return a[np.isfinite(a)]


def _pct(values: list[Any], q: float) -> float:
    a = _finite(values)
    return float(np.percentile(a, q)) if a.size else math.nan


def link_totals(rounds: list[dict[str, Any]], network: dict[str, Any]) -> dict[str, float]:
    """The run's link: total bytes and airtime received, per-round median/max, utilisation.

    ``rounds`` are the summary's per-round dicts (``bytes_received``, ``airtime_s``,
    ``link_utilisation``); ``network`` its ``network`` entry (``link_rate_bps``, ``period_s``).
    """
    nbytes = _finite([r.get("bytes_received") for r in rounds])
    airtime = _finite([r.get("airtime_s") for r in rounds])
    util = _finite([r.get("link_utilisation") for r in rounds])
    return {
        "link_rate_bps": float(network.get("link_rate_bps", math.nan)),
        "bytes_received": float(nbytes.sum()),
        "bytes_per_round_median": float(np.median(nbytes)) if nbytes.size else math.nan,
        "airtime_total_s": float(airtime.sum()),
        "airtime_median_s": float(np.median(airtime)) if airtime.size else math.nan,
        "airtime_max_s": float(airtime.max()) if airtime.size else math.nan,
        "utilisation_median": float(np.median(util)) if util.size else math.nan,
        "utilisation_max": float(util.max()) if util.size else math.nan,
        "rounds_over_period": float((util > 1.0).sum()),
    }


def soak_windows(rounds: list[dict[str, Any]], expected: int | None = None) -> list[dict[str, float]]:
    """The run in windows of ``SOAK_WINDOW`` of its rounds, by round index.

    Each window: ``first``/``last`` round index, ``rss_mb`` (the station's RSS at the
    window's last processed round), ``p50_ms``/``p99_ms`` (station time per round,
    ``latency_s["total"]``), ``lag_p99_ms`` (how far behind the schedule rounds finished)
    and ``lost`` (rounds of the window that never arrived, failed, or arrived incomplete).
    ``expected`` is how many rounds the swarm was to send (default: the last index + 1).
    """
    if not rounds:
        return []
    by_index = {int(r["round"]): r for r in rounds}
    n = expected if expected is not None else max(by_index) + 1
    size = max(1, math.ceil(SOAK_WINDOW * n))
    out = []
    for a in range(0, n, size):
        b = min(n, a + size)
        got = [by_index[k] for k in range(a, b) if k in by_index]
        rss = [r.get("rss_mb") for r in got]
        out.append({
            "first": float(a),
            "last": float(b - 1),
            "rss_mb": float(_finite(rss)[-1]) if _finite(rss).size else math.nan,
            "p50_ms": 1e3 * _pct([r.get("latency_s", {}).get("total") for r in got], 50),
            "p99_ms": 1e3 * _pct([r.get("latency_s", {}).get("total") for r in got], 99),
            "lag_p99_ms": 1e3 * _pct([r.get("lag_s") for r in got], 99),
            "lost": float((b - a) - len(got)),
            "failed": float(sum(r["status"] != "ok" for r in got)),
            "incomplete": float(sum(not r["complete"] for r in got)),
        })
    return out


def soak_verdict(windows: list[dict[str, float]], rounds: list[dict[str, Any]]) -> dict[str, float]:
    """Growth over the run: RSS last − first window (and since the first round), p99 last / first window."""
    if not windows:
        return {}
    rss = _finite([r.get("rss_mb") for r in rounds])
    first, last = windows[0], windows[-1]
    return {
        "rss_first_round_mb": float(rss[0]) if rss.size else math.nan,
        "rss_growth_mb": last["rss_mb"] - first["rss_mb"],
        "rss_growth_since_first_round_mb": float(rss[-1] - rss[0]) if rss.size else math.nan,
        "p99_last_over_first": last["p99_ms"] / first["p99_ms"] if first["p99_ms"] > 0 else math.nan,
        "rounds_lost": float(sum(w["lost"] for w in windows)),
        "rounds_failed": float(sum(w["failed"] for w in windows)),
        "rounds_incomplete": float(sum(w["incomplete"] for w in windows)),
    }
