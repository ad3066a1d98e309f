"""What the station writes and shows: output paths checked up front, the Rerun recorder."""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarmloc.errors import ConfigError
from swarmloc.validate import check_int

__all__ = ["DEFAULT_PORTS", "ViewerOptions", "check_writable", "error_scale", "load_key", "open_recorder"]

DEFAULT_PORTS = {"web": 9090, "serve_grpc": 9877, "spawn_grpc": 9876}
"""Rerun's usual ports: the web viewer, the served gRPC stream, a native viewer's."""


@dataclass(frozen=True)
class ViewerOptions:
    """Where a round goes besides the summary: a ``.rrd`` file, a native or a web viewer.

    ``web_port`` / ``grpc_port`` (``None`` = :data:`DEFAULT_PORTS`, 0 = a free port,
    printed) are the web viewer's HTTP port and the gRPC port: the served stream's with
    ``serve``, the native viewer's with ``spawn``.
    """

    rrd: str | None = None
    spawn: bool = False
    serve: bool = False
    web_port: int | None = None
    grpc_port: int | None = None

    def __post_init__(self) -> None:
        for flag, port in (("--web-port", self.web_port), ("--grpc-port", self.grpc_port)):
            if port is not None:
                check_int(flag, port, lo=0, hi=65535)

    @property
    def wanted(self) -> bool:
        return bool(self.rrd or self.spawn or self.serve)


def error_scale(scenario: Any) -> float:
    """Magnification of error arrows and 3σ shells for a scenario: 1, 2 or 5 × 10^k.

    A UAV's position error is of the order of the ranging σ (``range_sigma_m``), a
    few thousandths of a kilometre-wide swarm: drawn true to scale it hides under the
    UAV's dot. Magnified so that σ spans ~4 % of the volume's diagonal, a shell and
    an arrow are a few dots wide; rounded down to 1-2-5 so the title reads plainly.
    A dense swarm caps it: a 3σ shell at most as wide as the UAVs' typical spacing
    ((volume / L)^(1/3)), so that 1000 UAVs 95 m apart are not drawn under 300 m rings.
    """
    try:
        box = tuple(float(x) for x in scenario.volume.box_m)
        sigma = float(scenario.localization.range_sigma_m)
        raw = 0.04 * math.dist((0.0, 0.0, 0.0), box) / sigma
        spacing = (math.prod(box) / max(int(scenario.size), 1)) ** (1.0 / 3.0)
        raw = min(raw, spacing / (3.0 * sigma))
    except (AttributeError, TypeError, ValueError, ZeroDivisionError):
        return 1.0
    if not math.isfinite(raw) or raw <= 1.0:
        return 1.0
    decade = 10.0 ** math.floor(math.log10(raw))
    if decade > raw:  # log10 rounded up across a power of ten
        decade /= 10.0
    return max(m * decade for m in (1.0, 2.0, 5.0) if m * decade <= raw)


def open_recorder(viewer: ViewerOptions, scenario: Any) -> Any:
    """A :class:`viz.recording.SwarmRecorder` for ``viewer`` and ``scenario``, or ``None``."""
    if not viewer.wanted:
        return None
    from viz.recording import SwarmRecorder

    if viewer.spawn:
        grpc = DEFAULT_PORTS["spawn_grpc"] if viewer.grpc_port is None else viewer.grpc_port
    else:
        grpc = DEFAULT_PORTS["serve_grpc"] if viewer.grpc_port is None else viewer.grpc_port
    rec = SwarmRecorder(
        rrd_path=viewer.rrd,
        spawn=viewer.spawn,
        serve=viewer.serve,
        num_uavs=int(scenario.size),
        error_scale=error_scale(scenario),
        frame="ned" if scenario.anchors_model() is not None else "relative",
        clocks=scenario.clocks.model != "ideal",  # the clock estimate's row (issue 15)
        viewer_port=grpc,
        grpc_port=grpc,
        web_port=DEFAULT_PORTS["web"] if viewer.web_port is None else viewer.web_port,
    )
    live = rec.live
    if live.web_url:
        print(f"web viewer: {live.web_url}", flush=True)
    if live.grpc_url:
        print(f"grpc stream: {live.grpc_url}", flush=True)
    if live.viewer_url:
        print(f"native viewer: {live.viewer_url}", flush=True)
    for problem in live.problems:
        print(f"viewer: {problem}", file=sys.stderr, flush=True)
    return rec


def check_writable(path: str | Path, *, what: str) -> Path:
    """Fail early, with one clear line, if an output file cannot be written.

    Creates the parent directories (as the writers would) and opens the file for
    appending; a file that did not exist is removed again. Raises :class:`ConfigError`
    naming the option ``what`` (e.g. ``"--rrd"``), the path and the reason.
    """
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{what} must name a file, not a directory; got {str(p)!r}")
    existed = p.exists()
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with open(p, "ab"):
            pass
    except (FileExistsError, NotADirectoryError):
        raise ConfigError(f"{what} {str(p)!r} cannot be written: a parent is not a directory") from None
    except OSError as exc:
        raise ConfigError(f"{what} {str(p)!r} cannot be written: {exc.strerror or exc}") from None
    if not existed:
        p.unlink()
    return p


def load_key(path: str | None) -> bytes | None:
    """The signing key in ``path``, or ``None`` without one."""
    if not path:
        return None
    from mavlink_bridge.signing import read_key_file

    return read_key_file(path)
