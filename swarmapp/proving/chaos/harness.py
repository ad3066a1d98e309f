"""The process harness of a case: its scenario file, key, station and swarm processes."""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import tomli_w

from swarmapp.proving.chaos.proxy import FaultProxy
from swarmapp.run.processes import cli_command, start_station, start_swarm

log = logging.getLogger(__name__)


CASE_SLACK_S = 90.0
"""A case that has not finished this long after its last round is due has hung."""


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def udp_drops(port: int) -> int | None:
    """Datagrams the kernel dropped at the socket bound to ``port`` (``/proc/net/udp``)."""
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    for line in lines:
        cols = line.split()
        if len(cols) > 12 and int(cols[1].split(":")[1], 16) == port:
            return int(cols[-1])
    return None


class Station:
    """One ground-station process of a case, with its own outputs."""

    def __init__(self, run: Run, tag: str, *, port: int = 0) -> None:
        self.tag = tag
        self.summary_path = run.dir / f"{tag}.json"
        self.tlog = run.dir / f"{tag}.tlog"
        self.stderr_path = run.dir / f"{tag}.err"
        self._err = open(self.stderr_path, "w")
        self.proc, self.port, self.lines = start_station(
            str(run.scenario_path), tlog=self.tlog, summary=self.summary_path,
            key=None if run.store else run.key_path, key_store=run.key_store_path,
            listen=f"udpin:127.0.0.1:{port}", exit_on_silence_s=run.silence_s,
            stderr=self._err,
        )

    def rounds_printed(self) -> list[int]:
        return [int(s.split()[1]) for s in list(self.lines) if s.startswith("round ")]

    def wait_round(self, k: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.proc.poll() is None:
            if any(r >= k for r in self.rounds_printed()):
                return True
            time.sleep(0.02)
        return any(r >= k for r in self.rounds_printed())

    def wait(self, timeout_s: float) -> bool:
        """Wait for exit; kill on timeout. Returns False if it hung."""
        try:
            self.proc.wait(timeout=max(0.1, timeout_s))
            hung = False
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            hung = True
        self._err.close()
        return not hung

    @property
    def stderr(self) -> str:
        return self.stderr_path.read_text() if self.stderr_path.is_file() else ""

    def summary(self) -> dict[str, Any] | None:
        if not self.summary_path.is_file():
            return None
        return json.loads(self.summary_path.read_text())


class Run:
    """The scenario file, key and processes of one case.

    With ``per_uav`` the run uses a key store (a key per UAV, as ``swarmloc run``
    does) instead of the one shared ``run.key``; ``store`` then holds its keys.
    """

    def __init__(self, root: Path, name: str, scenario: Any, *, silence_s: float, per_uav: bool = False) -> None:
        from mavlink_bridge.keystore import KeyStore
        from mavlink_bridge.signing import write_key_file

        self.dir = root / name
        shutil.rmtree(self.dir, ignore_errors=True)
        self.dir.mkdir(parents=True)
        self.scenario = scenario
        self.scenario_path = self.dir / "scenario.toml"
        self.scenario_path.write_text(tomli_w.dumps(scenario.to_dict()))
        self.key_path = self.dir / "run.key"
        self.key = write_key_file(self.key_path)
        self.store = KeyStore.generate(range(scenario.size)) if per_uav else None
        self.key_store_path = self.store.write(self.dir / "keys") if self.store else None
        self.silence_s = silence_s
        self.stations: list[Station] = []
        self.swarms: list[subprocess.Popen[str]] = []
        self._swarm_err: dict[int, Any] = {}
        self.proxy: FaultProxy | None = None

    def station(self, *, port: int = 0) -> Station:
        st = Station(self, f"station{len(self.stations)}", port=port)
        self.stations.append(st)
        return st

    def swarm(self, port: int, *args: str, peer_timeout_s: float | None = None) -> subprocess.Popen[str]:
        err = open(self.dir / f"swarm{len(self.swarms)}.err", "w")  # closed in wait_swarm
        proc = start_swarm(
            str(self.scenario_path), port, key=None if self.store else self.key_path,
            key_store=self.key_store_path, rounds=None,
            peer_timeout_s=peer_timeout_s or self.silence_s + 2.0, extra_args=args, stderr=err,
        )
        self._swarm_err[proc.pid] = err
        self.swarms.append(proc)
        return proc

    def decoder_keys(self) -> dict[str, Any]:
        """What a station's decoder of this run is given: ``key=`` or ``keys=``."""
        return {"keys": self.store.station_rings()[1]} if self.store else {"key": self.key}

    def wait_swarm(self, proc: subprocess.Popen[str], timeout_s: float) -> tuple[bool, str]:
        try:
            out, _ = proc.communicate(timeout=max(0.1, timeout_s))
            ok = True
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
            ok = False
        self._swarm_err.pop(proc.pid).close()
        return ok, out or ""

    def swarm_stderr(self, i: int) -> str:
        p = self.dir / f"swarm{i}.err"
        return p.read_text() if p.is_file() else ""

    def kill_all(self) -> None:
        for p in [*(s.proc for s in self.stations), *self.swarms]:
            if p.poll() is None:
                p.kill()
                p.wait()
        if self.proxy is not None:
            self.proxy.stop()


def cli_once(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*cli_command(), *args], capture_output=True, text=True, timeout=timeout_s,
    )
