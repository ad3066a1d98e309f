"""A ``.rrd`` through the ``rerun rrd`` CLI: its footer written after the fact, and read back.

:func:`write_footer` gives a recording streamed without a footer (the recorder's
default: the SDK would otherwise hold every chunk's manifest in memory until the
file is closed) its footer once the stream is closed.
The rest reads a file back for tests and checks.

Rerun 0.41's Python reader (``rerun.chunk.RrdReader``) needs the ``catalog``
extra; the CLI ships with rerun-sdk, so this module parses its text output.
``rerun rrd print`` prints, per store, a ``StoreInfo { store_id: StoreId(
Recording | Blueprint, ...) ... }`` block and then one line per chunk::

    Chunk(chunk_…) with 3 rows (3.8 KiB) - /world/estimate - data columns: [Points3D:positions …]

Only those two shapes are relied on; any other line is ignored.
"""

from __future__ import annotations

import glob
import os
import re
import subprocess
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from swarmloc.errors import SwarmlocError
from viz.live import rerun_executable

__all__ = [
    "RrdSummary",
    "blueprint_components",
    "entity_timelines",
    "parse_blueprint_tables",
    "parse_rrd_print",
    "summarize_rrd",
    "verify_rrd",
    "write_footer",
]

FOOTER_TIMEOUT_S = 600.0
"""Longest :func:`write_footer` may take before the file is left without its footer."""

_CHUNK = re.compile(
    r"^Chunk\((?P<id>[^)]*)\) with (?P<rows>\d+) rows \([^)]*\) - (?P<path>/\S*) - data columns: \[(?P<cols>[^\]]*)\]"
)
_STORE_KIND = re.compile(r"^\s*(Recording|Blueprint),\s*$")
_INDEX_NAME = re.compile(r"index_name: ([A-Za-z0-9_]+)")
_ANY_CHUNK = re.compile(r"^Chunk\([^)]*\) with \d+ rows \([^)]*\) - (?P<path>/\S*) - ")


@dataclass(frozen=True)
class RrdSummary:
    """What a ``.rrd`` holds, per store kind.

    Attributes
    ----------
    entities : dict of str to frozenset of str
        Recording entity path (no leading ``/``) → component columns,
        e.g. ``"world/estimate" → {"Points3D:positions", ...}``.
    rows : dict of str to int
        Recording entity path → rows over all its chunks (static rows included).
    blueprint_entities : frozenset of str
        Entity paths of the blueprint store (empty if no blueprint was saved).
    """

    entities: Mapping[str, frozenset[str]]
    rows: Mapping[str, int]
    blueprint_entities: frozenset[str]


def _run(args: list[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    exe = rerun_executable()
    if exe is None:
        raise SwarmlocError("the `rerun` CLI was not found (it ships with rerun-sdk)")
    # tables are cut to the terminal's width: make it wide enough for any cell
    env = {**os.environ, "COLUMNS": "10000"}
    return subprocess.run(
        [exe, *args], capture_output=True, text=True, timeout=timeout_s, check=False, env=env
    )


def write_footer(path: str | Path, *, timeout_s: float = FOOTER_TIMEOUT_S) -> None:
    """Rewrite the closed ``.rrd`` at ``path`` in place with its footer (chunk manifests).

    ``rerun rrd optimize --profile live`` reads the file, compacts its chunks (a round's
    many small chunks into a few large ones: the file shrinks and loads faster; every row
    is kept) and writes it with a footer to a hidden file beside it, which then replaces
    ``path`` (``os.replace``: a reader never sees half a file). The work and its memory
    are the child process's, not the caller's. The blueprint becomes the active one when
    the file is opened (the SDK's stream only made it the default). Hidden files of
    earlier footer steps whose process is gone (killed mid-step) are deleted first.

    Raises
    ------
    SwarmlocError
        No ``rerun`` CLI, the CLI failed or took longer than ``timeout_s``; ``path`` is
        then left as it was (valid without a footer: ``rerun rrd verify --check-footers
        false`` reads it, and the viewer opens it).
    """
    src = Path(path)
    _remove_stale_footer_files(src)
    tmp = src.with_name(f".{src.name}.footer-{os.getpid()}.rrd")
    args = ["rrd", "optimize", "--profile", "live", str(src), "-o", str(tmp)]
    try:
        proc = _run(args, timeout_s)
        if proc.returncode != 0:
            detail = _last_lines(proc.stderr or proc.stdout)
            raise SwarmlocError(f"rerun rrd optimize could not add the footer to {src}: {detail}")
        os.replace(tmp, src)
    except subprocess.TimeoutExpired:
        raise SwarmlocError(
            f"rerun rrd optimize took over {timeout_s:g} s on {src}; it is left without its footer"
        ) from None
    finally:
        tmp.unlink(missing_ok=True)


def _remove_stale_footer_files(src: Path) -> None:
    """Delete the hidden ``.NAME.footer-PID.rrd`` files beside ``src`` whose process is
    gone: a station killed during its footer step leaves one (a live one's is its own)."""
    for leftover in src.parent.glob(f".{glob.escape(src.name)}.footer-*.rrd"):
        pid = leftover.name[len(src.name) + len(".footer-") + 1 : -len(".rrd")]
        if pid.isdigit() and not _alive(int(pid)):
            leftover.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _last_lines(text: str, n: int = 3) -> str:
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    return " | ".join(lines[-n:]) or "no output"


def verify_rrd(path: str | Path, *, check_footers: bool = True, timeout_s: float = 60.0) -> None:
    """Run ``rerun rrd verify``; raise if the file does not load.

    Raises
    ------
    SwarmlocError
        With the CLI's message, e.g. ``Missing RRD footer`` for a file whose
        writer was killed before closing.
    """
    proc = _run(
        ["rrd", "verify", f"--check-footers={str(check_footers).lower()}", str(path)], timeout_s
    )
    if proc.returncode != 0:
        detail = (proc.stderr or proc.stdout).strip().replace("\n", " | ")
        raise SwarmlocError(f"rerun rrd verify rejected {path}: {detail}")


def summarize_rrd(path: str | Path, *, timeout_s: float = 60.0) -> RrdSummary:
    """Entity paths, component columns and row counts of a ``.rrd`` (``rerun rrd print``)."""
    proc = _run(["rrd", "print", str(path)], timeout_s)
    if proc.returncode != 0:
        raise SwarmlocError(f"rerun rrd print failed on {path}: {proc.stderr.strip()}")
    return parse_rrd_print(proc.stdout)


def parse_rrd_print(text: str) -> RrdSummary:
    """Parse the default (summary) output of ``rerun rrd print``."""
    entities: dict[str, set[str]] = {}
    rows: dict[str, int] = {}
    blueprint: set[str] = set()
    kind = "Recording"
    for line in text.splitlines():
        store = _STORE_KIND.match(line)
        if store:
            kind = store.group(1)
            continue
        chunk = _CHUNK.match(line)
        if not chunk:
            continue
        entity = chunk.group("path").lstrip("/")
        if kind == "Blueprint":
            blueprint.add(entity)
            continue
        entities.setdefault(entity, set()).update(chunk.group("cols").split())
        rows[entity] = rows.get(entity, 0) + int(chunk.group("rows"))
    return RrdSummary(
        entities={k: frozenset(v) for k, v in entities.items()},
        rows=rows,
        blueprint_entities=frozenset(blueprint),
    )


def entity_timelines(path: str | Path, entity: str, *, timeout_s: float = 60.0) -> frozenset[str]:
    """Timelines (index columns) the chunks of one recording entity carry.

    Parsed from the column headers of ``rerun rrd print -vv --entity``;
    always includes ``log_time`` for temporal data.
    """
    proc = _run(["rrd", "print", "-vv", "--entity", "/" + entity.lstrip("/"), str(path)], timeout_s)
    if proc.returncode != 0:
        raise SwarmlocError(f"rerun rrd print failed on {path}: {proc.stderr.strip()}")
    return frozenset(_INDEX_NAME.findall(proc.stdout))


def blueprint_components(path: str | Path, *, timeout_s: float = 60.0) -> dict[str, dict[str, str]]:
    """The saved blueprint's values: entity path → component → the last row's cell.

    Parsed from ``rerun rrd print -vvv`` (tables with their data). A cell is the
    printed Arrow list, brackets removed: ``"Swarm"``, ``"false"``, ``"world"``.
    E.g. ``{"view/<uuid>": {"ViewBlueprint:space_origin": "world", ...},
    "view/<uuid>/ViewContents/overrides/world/links/visualizers":
    {"EntityBehavior:visible": "false"}}``.
    """
    proc = _run(["rrd", "print", "-vvv", str(path)], timeout_s)
    if proc.returncode != 0:
        raise SwarmlocError(f"rerun rrd print failed on {path}: {proc.stderr.strip()}")
    return parse_blueprint_tables(proc.stdout)


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("│").strip().strip("│").split("┆")]


def parse_blueprint_tables(text: str) -> dict[str, dict[str, str]]:
    """Parse ``rerun rrd print -vvv`` output into the blueprint store's last values."""
    out: dict[str, dict[str, str]] = {}
    kind, entity, header = "Recording", None, None
    for line in text.splitlines():
        store = _STORE_KIND.match(line)
        if store:
            kind = store.group(1)
            continue
        chunk = _ANY_CHUNK.match(line)
        if chunk:
            entity, header = chunk.group("path").lstrip("/"), None
            continue
        if kind != "Blueprint" or entity is None:
            continue
        body = line.strip().lstrip("│").strip()
        if body.startswith("│ RowId") or body.startswith("RowId"):
            header = _cells(line)
        elif header and (body.startswith("│ row_") or body.startswith("row_")):
            for name, cell in zip(header, _cells(line), strict=False):
                if ":" in name:
                    value = cell[1:-1] if cell.startswith("[") and cell.endswith("]") else cell
                    out.setdefault(entity, {})[name] = value
    return out
