"""The import layering of docs/architecture.md, read from the source with ``ast``.

Every ``import`` counts, the lazy ones inside functions too: a package imports only
the packages below it, the application's parts only those below them, the station
and the swarm never each other (they talk MAVLink only), and no module takes part
in an import cycle.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Package -> the packages of ours it may import (besides itself).
ALLOWED = {
    "swarmloc": set(),
    "otfs": {"swarmloc"},
    "localization": {"swarmloc"},
    "viz": {"swarmloc", "localization"},
    "scenarios": {"swarmloc", "otfs", "localization", "viz"},
    "mavlink_bridge": {"swarmloc"},
    "swarmapp": {"swarmloc", "otfs", "localization", "viz", "scenarios", "mavlink_bridge"},
}

#: The application's parts, bottom to top; a part imports only parts at its level or below.
APP_LEVELS = [
    ("swarmapp.report", "swarmapp.lifecycle"),
    ("swarmapp.station", "swarmapp.swarm"),
    ("swarmapp.run",),
    ("swarmapp.proving",),
    ("swarmapp.cli", "swarmapp.__main__"),
]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in ALLOWED:
        for path in (ROOT / pkg).rglob("*.py"):
            if "_generated" not in path.parts:
                out[_module_name(path)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """Our modules that ``name`` imports (resolved to the longest known module)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod, *(f"{mod}.{a.name}" for a in node.names)]
        for t in targets:
            while t and t not in MODULES:
                t = t.rpartition(".")[0]
            if t and t != name and not name.startswith(t + "."):  # a package's own __init__ is no edge
                found.add(t)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _level(module: str) -> int | None:
    for k, parts in enumerate(APP_LEVELS):
        if any(module == p or module.startswith(p + ".") for p in parts):
            return k
    return None


def test_the_modules_were_found():
    assert {"swarmapp.cli", "mavlink_bridge.framing", "localization.pipeline", "otfs.link"} <= set(MODULES)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_each_package_imports_only_those_below_it(package):
    bad = sorted(
        f"{a} imports {b}"
        for a, targets in GRAPH.items() if a.split(".")[0] == package
        for b in targets if b.split(".")[0] not in ALLOWED[package] | {package}
    )
    assert not bad, bad


def test_the_application_parts_import_downwards_only():
    bad = []
    for a, targets in GRAPH.items():
        la = _level(a)
        if la is None:
            continue
        for b in targets:
            lb = _level(b)
            if lb is not None and lb > la:
                bad.append(f"{a} imports {b}")
    assert not bad, bad
    unplaced = [m for m in MODULES if m.startswith("swarmapp.") and _level(m) is None]
    assert not unplaced, f"place these in APP_LEVELS: {unplaced}"


def test_station_and_swarm_share_no_code_they_talk_mavlink_only():
    bad = [
        f"{a} imports {b}"
        for a, targets in GRAPH.items()
        for b in targets
        for x, y in (("swarmapp.station", "swarmapp.swarm"), ("swarmapp.swarm", "swarmapp.station"))
        if a.startswith(x) and b.startswith(y)
    ]
    assert not bad, bad


def test_no_import_cycle_between_modules():
    # Tarjan's strongly connected components; any component of 2+ modules is a cycle.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in GRAPH.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert not cycles, cycles


def test_argparse_stops_at_the_cli():
    users = defaultdict(list)
    for name, path in MODULES.items():
        text = path.read_text()
        if "argparse" in text or "getattr(args" in text:
            users[name].append(path.name)
    assert set(users) <= {"swarmapp.cli"}, dict(users)


def test_the_protocol_holds_no_application():
    # mavlink_bridge/ is the wire protocol only (no processes, no station, no campaign)
    for name, path in MODULES.items():
        if name.startswith("mavlink_bridge") and name != "mavlink_bridge.dialect.__main__":
            assert "subprocess" not in path.read_text(), name
