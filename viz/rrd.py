"""Reading a ``.rrd`` back through the ``rerun rrd`` CLI (for tests and checks).

Rerun 0.41's Python reader (``rerun.chunk.RrdReader``) needs the ``catalog``
extra; the CLI ships with rerun-sdk, so this module parses its text output.
``rerun rrd print`` prints, per store, a ``StoreInfo { store_id: StoreId(
Recording | Blueprint, ...) ... }`` block and then one line per chunk::

    Chunk(chunk_…) with 3 rows (3.8 KiB) - /world/estimate - data columns: [Points3D:positions …]

Only those two shapes are relied on; any other line is ignored.
"""

from __future__ import annotations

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
]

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
