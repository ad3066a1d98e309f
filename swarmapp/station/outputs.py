"""What the station writes and shows: output paths checked up front, the Rerun recorder."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarmloc.errors import ConfigError

__all__ = ["ViewerOptions", "check_writable", "load_key", "open_recorder"]


@dataclass(frozen=True)
class ViewerOptions:
    """Where a round goes besides the summary: a ``.rrd`` file, a native or a web viewer."""

    rrd: str | None = None
    spawn: bool = False
    serve: bool = False

    @property
    def wanted(self) -> bool:
        return bool(self.rrd or self.spawn or self.serve)


def open_recorder(viewer: ViewerOptions, num_uavs: int | None) -> Any:
    """A :class:`viz.recording.SwarmRecorder` for ``viewer``, or ``None`` if none is wanted."""
    if not viewer.wanted:
        return None
    from viz.recording import SwarmRecorder

    rec = SwarmRecorder(rrd_path=viewer.rrd, spawn=viewer.spawn, serve=viewer.serve, num_uavs=num_uavs)
    live = rec.live
    if live.web_url:
        print(f"web viewer: {live.web_url}", flush=True)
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
