"""Names in a swarmloc recording: timelines, entity paths, metric keys.

One place owns the entity tree so the recorder, the blueprint and the tests
agree on it::

    world                  ViewCoordinates (static: right-handed, Z up; Z down in NED)
    world/truth            Points3D   true positions (simulation only), small grey
    world/estimate         Points3D   localized UAVs, class id = cluster index, labelled
    world/estimate/public  Points3D   public nodes (shared by merged clusters)
    world/status           Points3D   UAVs not uniquely localized, coloured by status
    world/uncertainty      Ellipsoids3D  3σ ellipsoid per localized UAV (× error scale)
    world/error            Arrows3D   estimate -> truth (× error scale)
    world/tracks           LineStrips3D  trail of the last N tracked positions per UAV
    world/links            LineStrips3D  measured links by range residual (hidden by default)
    world/anchors          Points3D   anchors of the world frame, when there are any
    world/axes             Arrows3D   N, E, D axes, in a NED frame only
    metrics/<group>/<name> Scalars    time series, one plot per group (below)
    events                 TextLog    one line per round; timeouts, silent UAVs, ...
    events/legend          TextLog    (static) what the colours of the swarm view mean

Every kind is one batched entity, never one entity per UAV, so a 1000-UAV
swarm is a handful of entities.

Metric groups, one unit each: a metric key ``"group/name"`` is used as given; a
bare ``"name"`` is put in a group by :func:`metric_group`.
"""

from __future__ import annotations

import re

from swarmloc.errors import SwarmlocError, describe

__all__ = [
    "CLOCKS",
    "CLOCKS_OFFSET",
    "CLOCKS_PAIRS",
    "CLOCKS_SKEW",
    "CLOCKS_UAV_OFFSET",
    "CLOCKS_UAV_SKEW",
    "EVENTS",
    "EVENTS_LEGEND",
    "METRICS",
    "METRIC_GROUPS",
    "METRIC_UNITS",
    "ROUND_TIMELINE",
    "SIM_TIME_TIMELINE",
    "WORLD",
    "WORLD_ANCHORS",
    "WORLD_AXES",
    "WORLD_ERROR",
    "WORLD_ESTIMATE",
    "WORLD_LINKS",
    "WORLD_PUBLIC",
    "WORLD_STATUS",
    "WORLD_TRACKS",
    "WORLD_TRUTH",
    "WORLD_UNCERTAINTY",
    "metric_entity_path",
    "metric_group",
]

ROUND_TIMELINE = "round"
"""Sequence timeline: polling-round index."""
SIM_TIME_TIMELINE = "sim_time"
"""Duration timeline: simulated (or mission) time in seconds."""

WORLD = "world"
WORLD_TRUTH = "world/truth"
WORLD_ESTIMATE = "world/estimate"
WORLD_PUBLIC = "world/estimate/public"
WORLD_TRACKS = "world/tracks"
WORLD_ERROR = "world/error"
WORLD_LINKS = "world/links"
WORLD_STATUS = "world/status"
WORLD_UNCERTAINTY = "world/uncertainty"
WORLD_ANCHORS = "world/anchors"
WORLD_AXES = "world/axes"
METRICS = "metrics"
CLOCKS = "clocks"
CLOCKS_OFFSET = "clocks/offset_ns"
"""Time series: the clock estimate's offset σ (``std``) and, with truth, its error (``error``), ns."""
CLOCKS_SKEW = "clocks/skew_ppm"
"""Time series: the skew σ (``std``) and error (``error``), ppm."""
CLOCKS_PAIRS = "clocks/pairs"
CLOCKS_UAV_OFFSET = "clocks/uavs/offset_ns"
"""Bar chart per round: every UAV's estimated offset, ns (mean-zero gauge), by UAV index."""
CLOCKS_UAV_SKEW = "clocks/uavs/skew_ppm"
EVENTS = "events"
EVENTS_LEGEND = "events/legend"
"""Apart from ``events``: a static row would shadow every temporal row of its entity."""

METRIC_UNITS: dict[str, str] = {
    "accuracy": "m",
    "residuals": "m",
    "latency": "ms",
    "stages": "ms",
    "network": "count",
    "fractions": "fraction",
}
"""Unit of each plotted metric group: a group holds series of one unit only."""

METRIC_GROUPS: tuple[str, ...] = (*METRIC_UNITS, "other")
"""Groups the default blueprint plots separately (``metrics/<group>/...``)."""

# Rules for bare keys, tried in order, the first hit wins: a rule hits when a
# ``_``-separated token of the key starts with one of its prefixes (tokens, not
# substrings, so "context" is not "tx" and "timeouts" is network, not latency).
_GROUP_RULES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("residuals", ("residual",)),
    ("fractions", ("fraction", "ratio", "loss")),
    ("accuracy", ("rmse", "crlb", "error", "bound")),
    (
        "network",
        ("link", "packet", "reject", "drop", "bytes", "msg", "timeout", "rx", "tx"),
    ),
    ("latency", ("latency", "duration", "elapsed", "stage", "time")),
)
_LATENCY_SUFFIXES = ("_s", "_ms", "_us")
_UNSAFE = re.compile(r"[^a-z0-9_.\-]+")


def _sanitize(part: str) -> str:
    return _UNSAFE.sub("_", part.strip().lower()).strip("_")


def metric_group(name: str) -> str:
    """Group of a bare metric name, one of :data:`METRIC_GROUPS`.

    Tried in order on the ``_``-separated tokens of the key: a token starting with
    ``residual`` → residuals; ``fraction``/``ratio``/``loss`` → fractions;
    ``rmse``/``crlb``/``error``/``bound`` → accuracy;
    ``link``/``packet``/``reject``/``drop``/``bytes``/``msg``/``timeout``/``rx``/``tx``
    → network; ``latency``/``duration``/``elapsed``/``stage``/``time`` or a
    ``_s``/``_ms``/``_us`` suffix → latency; anything else → other.
    """
    key = _sanitize(name)
    tokens = re.split(r"[_.\-]+", key)
    for group, prefixes in _GROUP_RULES:
        if any(t.startswith(prefixes) for t in tokens):
            return group
    if key.endswith(_LATENCY_SUFFIXES):
        return "latency"
    return "other"


def metric_entity_path(key: str) -> str:
    """Entity path of a metric key.

    Parameters
    ----------
    key : str
        ``"name"`` (grouped by :func:`metric_group`) or ``"group/name"`` (kept).
        Each path part is lower-cased and every run of characters outside
        ``[a-z0-9_.-]`` becomes ``_``.

    Returns
    -------
    str
        e.g. ``"RMSE raw (m)"`` → ``"metrics/accuracy/rmse_raw_m"``,
        ``"latency/localize"`` → ``"metrics/latency/localize"``.
    """
    if not isinstance(key, str):
        raise SwarmlocError(f"metric key must be a str; got {describe(key)}")
    parts = [_sanitize(p) for p in key.split("/")]
    parts = [p for p in parts if p]
    if not parts:
        raise SwarmlocError(
            f"metric key must hold at least one letter or digit; got {describe(key)}"
        )
    if len(parts) == 1:
        parts = [metric_group(parts[0]), parts[0]]
    return "/".join([METRICS, *parts])
