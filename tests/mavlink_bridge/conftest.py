from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pymavlink
import pytest

from mavlink_bridge import dialect


@pytest.fixture(scope="session")
def mavmod():
    """The generated swarm_ranging pymavlink module."""
    return dialect.load()


PYMAVLINK_V20 = Path(pymavlink.__file__).parent / "dialects" / "v20"


@pytest.fixture
def c_program(tmp_path: Path) -> Callable[[str, Path], Path]:
    """``build(source, xml)``: mavgen's C library for ``xml`` (our dialect: with the
    pymavlink XML it includes), and ``source`` compiled against it; the executable."""

    def build(source: str, xml: Path = dialect.XML_PATH) -> Path:
        xml_dir = tmp_path / "xml"
        xml_dir.mkdir(exist_ok=True)
        shutil.copyfile(xml, xml_dir / xml.name)
        for name in ("common.xml", "standard.xml", "minimal.xml"):
            if not (xml_dir / name).exists():
                shutil.copyfile(PYMAVLINK_V20 / name, xml_dir / name)
        gen = subprocess.run(
            [sys.executable, "-m", "pymavlink.tools.mavgen", "--lang=C", "--wire-protocol=2.0",
             f"--output={tmp_path / 'c'}", str(xml_dir / xml.name)],
            capture_output=True, text=True, timeout=300,
        )
        assert gen.returncode == 0, gen.stderr[-2000:]
        (tmp_path / "prog.c").write_text(source)
        cc = subprocess.run(["cc", "-O0", "-I", str(tmp_path / "c"), "-o", str(tmp_path / "prog"), str(tmp_path / "prog.c")],
                            capture_output=True, text=True, timeout=300)
        assert cc.returncode == 0, cc.stderr[-2000:]
        return tmp_path / "prog"

    return build
