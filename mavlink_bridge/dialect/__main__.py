"""Run a pymavlink command-line tool with the swarm_ranging dialect registered.

Usage::

    python -m mavlink_bridge.dialect --path
    python -m mavlink_bridge.dialect mavlogdump.py --dialect swarm_ranging FILE.tlog
    python -m mavlink_bridge.dialect mavloss.py --dialect swarm_ranging FILE.tlog

The tool is looked up in pymavlink's ``tools`` directory (or on ``PATH``) and run as
``__main__`` in this process, after :func:`mavlink_bridge.dialect.load` has put the
generated module in ``sys.modules``, so pymavlink never tries to generate it into
site-packages. This is a process of its own, so setting ``MAVLINK_DIALECT`` here (which
keeps ``mavutil`` from importing the large ``all`` dialect first) touches no one else.
"""

from __future__ import annotations

import os
import runpy
import shutil
import sys
from pathlib import Path

from mavlink_bridge import dialect
from swarmloc.entry import restore_default_sigint


def _find_tool(name: str) -> str | None:
    import pymavlink

    candidate = Path(pymavlink.__file__).parent / "tools" / name
    if candidate.is_file():
        return str(candidate)
    return shutil.which(name)


def main(argv: list[str]) -> int:
    restore_default_sigint()  # an entry point: Ctrl-C works even if started with SIGINT ignored
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    if argv[0] == "--path":
        dialect.load()
        print(dialect.generated_path())
        return 0
    tool = _find_tool(argv[0])
    if tool is None:
        print(f"no pymavlink tool named {argv[0]!r}", file=sys.stderr)
        return 2
    dialect.load()
    os.environ.setdefault("MAVLINK_DIALECT", dialect.DIALECT_NAME)
    os.environ.setdefault("MAVLINK20", "1")
    sys.argv = [tool, *argv[1:]]
    runpy.run_path(tool, run_name="__main__")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
