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


C_ECHO = r"""
#include <stdio.h>
#include <inttypes.h>
#include "swarm_ranging/mavlink.h"
/* Decode the messages on stdin the test's part knows, print their fields, and send each
   back re-encoded (unsigned) by the C library: "P" and the packet in hex, one a line. */
static void send(mavlink_message_t *out) {
    uint8_t wire[MAVLINK_MAX_PACKET_LEN];
    uint16_t len = mavlink_msg_to_send_buffer(wire, out);
    printf("P ");
    for (int b = 0; b < len; b++) printf("%02x", wire[b]);
    printf("\n");
}
int main(void) {
    static unsigned char buf[1 << 16];
    size_t n = fread(buf, 1, sizeof buf, stdin);
    mavlink_message_t msg, out;
    mavlink_status_t status;
    int seen = 0;
    for (size_t i = 0; i < n; i++) {
        if (!mavlink_parse_char(MAVLINK_COMM_0, buf[i], &msg, &status)) continue;
@BODY@
        else continue;
        send(&out);
        seen++;
    }
    return seen ? 0 : 1;
}
"""
"""A C test program's skeleton: ``C_ECHO.replace("@BODY@", ...)`` with an ``if (msg.msgid ==
...) { decode; printf the fields; encode into out; } else if ...`` chain."""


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


@pytest.fixture
def c_echo(c_program: Callable[[str, Path], Path]) -> Callable[[str], Callable[[list[bytes]], tuple[list[str], list[bytes]]]]:
    """``build(body)``: :data:`C_ECHO` around ``body``, compiled against our dialect; it
    returns ``echo(packets)``, which feeds the packets to the program and gives back the
    lines it printed (but the packets) and the packets it re-encoded."""

    def build(body: str) -> Callable[[list[bytes]], tuple[list[str], list[bytes]]]:
        prog = c_program(C_ECHO.replace("@BODY@", body))

        def echo(packets: list[bytes]) -> tuple[list[str], list[bytes]]:
            run = subprocess.run([str(prog)], input=b"".join(packets), capture_output=True, timeout=30)
            assert run.returncode == 0, run.stderr
            lines = run.stdout.decode().splitlines()
            return [ln for ln in lines if not ln.startswith("P ")], [bytes.fromhex(ln[2:]) for ln in lines if ln.startswith("P ")]

        return echo

    return build
