"""The companion side of the uplink: only signed, fresh, plausible estimates reach an autopilot."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common

from mavlink_bridge import messages
from mavlink_bridge.autopilot import AutopilotLink
from mavlink_bridge.endpoint import MavlinkEndpoint
from mavlink_bridge.signing import write_key_file
from scenarios.model import load_scenario, packaged_scenarios
from swarmapp.run.processes import start_station, start_swarm
from swarmapp.swarm.companion import Companion, CompanionOptions, Companions

CLI = [sys.executable, "-m", "swarmapp"]
FORGED_X = 4321.0  # a forged estimate's tell-tale north position


def _nav(t: float, x: float, *, ids=(0, 1), epoch: int = 0, round_: int | None = None) -> messages.NavEstimate:
    n = len(ids)
    pos = np.tile([x, 10.0, -100.0], (n, 1))
    return messages.encode_nav(
        int(t * 2) if round_ is None else round_, t, pos, np.zeros((n, 3)), np.tile(np.eye(3) * 0.04, (n, 1, 1)),
        np.full(n, 0.1), np.zeros(n, dtype=int), ids=np.array(ids), epoch=epoch,
    )[0]


class _Autopilot:
    """A UDP socket where an autopilot would listen; ODOMETRY parsed by stock pymavlink (common)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.3)
        self.port = self.sock.getsockname()[1]
        self.parser = common.MAVLink(None)

    def drain(self) -> list:
        out = []
        while True:
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                return out
            out.extend(self.parser.parse_buffer(data) or [])

    def close(self) -> None:
        self.sock.close()


def test_forged_replayed_unsigned_stale_and_repeated_uplink_never_reach_the_autopilot(key):
    scenario = load_scenario("anchored")
    ap = _Autopilot()
    swarm = MavlinkEndpoint("udpin:127.0.0.1:0", key=key, system_id=1, component_id=191)
    port = swarm.local_address[1]
    station = MavlinkEndpoint(f"udpout:127.0.0.1:{port}", key=key, system_id=255, component_id=190)
    forger = MavlinkEndpoint(f"udpout:127.0.0.1:{port}", key=bytes(32), system_id=255, component_id=190)
    unsigned = MavlinkEndpoint(f"udpout:127.0.0.1:{port}", system_id=255, component_id=190)
    comps = Companions.open(
        scenario, autopilots={0: f"udpout:127.0.0.1:{ap.port}"}, tlog_dir=None, options=CompanionOptions(),
    )
    try:
        def deliver(now_s: float) -> None:
            for msg in swarm.recv_many(0.3):
                if isinstance(msg, messages.NavEstimate):
                    comps.handle(msg, now_s)

        genuine = station.encoder.encode([_nav(1.0, 100.0)])[0]
        station._sock.sendto(genuine, ("127.0.0.1", port))
        deliver(1.2)
        forger.send(_nav(1.4, FORGED_X))  # signed with the wrong key
        unsigned.send(_nav(1.45, FORGED_X))
        station._sock.sendto(genuine, ("127.0.0.1", port))  # the same packet again: a replay
        deliver(1.5)
        station.send(_nav(0.5, FORGED_X))  # properly signed, but older than what was forwarded
        station.send(_nav(1.0, FORGED_X, round_=7))  # re-signed, a time already forwarded
        deliver(1.6)
        station.send(_nav(2.0, 101.0))
        deliver(6.0)  # arrives 4 s late: too old to fly on
        station.send(_nav(6.0, 150.0))
        deliver(6.1)
        got = [m for m in ap.drain() if m.get_type() == "ODOMETRY"]
        assert [m.time_usec for m in got] == [1_000_000, 6_000_000]
        assert all(m.x != pytest.approx(FORGED_X) for m in got)
        assert swarm.stats.bad_signature == 1 and swarm.stats.unsigned == 1 and swarm.stats.replayed == 1
        c = comps.counts()
        assert c["forwarded"] == 2 and c["repeated"] == 2 and c["too_old"] == 1
    finally:
        comps.close()
        for e in (swarm, station, forger, unsigned):
            e.close()
        ap.close()


def test_a_jump_is_gated_until_it_is_consistent_then_the_reset_counter_steps():
    scenario = load_scenario("anchored")
    sent: list[bytes] = []
    link = AutopilotLink(None, sink=sent.append)
    comp = Companion(0, link, CompanionOptions(jump_gate_m=15.0, max_speed_mps=12.0))
    parser = common.MAVLink(None)

    def offer(t: float, x: float, epoch: int = 0) -> bool:
        nav = _nav(t, x, ids=(0,), epoch=epoch)
        from mavlink_bridge.autopilot import NavFix

        fix = NavFix(time_s=t, position=nav.positions[0], velocity=nav.velocities[0], position_cov=nav.position_cov[0],
                     velocity_std=0.1, status=0)
        return comp.offer(fix, epoch, t + 0.2)

    assert offer(1.0, 0.0)
    assert not offer(1.5, 300.0)  # 300 m in 0.5 s: implausible
    assert not offer(2.0, 300.5)
    assert offer(2.5, 301.0)  # three that agree: the frame moved
    assert offer(3.0, 301.2)
    assert offer(3.5, 301.4, epoch=1)  # the station re-anchored
    odo = [parser.parse_buffer(p)[0] for p in sent]
    assert [m.reset_counter for m in odo] == [0, 1, 1, 2]
    assert comp.counts["jumped"] == 2 and comp.counts["reset"] == 2
    del scenario


def _cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--autopilot", "77=udpout:127.0.0.1:14600"], "--autopilot ID must be a UAV id in [0, 49]"),
        (["--autopilot", "3=udpin:127.0.0.1:14600"], "--autopilot address must be udpout:HOST:PORT"),
        (["--autopilot-tlog", "/nonexistent/dir"], "--autopilot-tlog must be an existing writable directory"),
    ],
)
def test_bad_autopilot_options_are_one_line_errors_before_anything_starts(tmp_path, extra, message):
    key = tmp_path / "k.key"
    write_key_file(key)
    t0 = time.monotonic()
    proc = _cli("swarm", "anchored", "--connect", "udpout:127.0.0.1:9", "--key-file", str(key), *extra)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert time.monotonic() - t0 < 60  # it did not wait for a station


def test_autopilot_links_need_a_key():
    proc = _cli("swarm", "anchored", "--connect", "udpout:127.0.0.1:9", "--autopilot", "0=udpout:127.0.0.1:14600")
    assert proc.returncode == 1 and "need --key-file" in proc.stderr


WORLD = """
[frame]
floor_alt_m = 20.0
[anchors]
beacons_ned_m = [[0.0, 0.0, 0.0], [300.0, 0.0, 1.0], [0.0, 300.0, -1.0], [300.0, 300.0, 0.5]]
[baro]
enabled = true
noise_m = 0.7
[autopilot]
guidance = "onboard"
"""


def test_a_tiny_swarm_flies_on_its_uplink_and_the_streams_read_with_stock_mavlogdump(tmp_path):
    scenario = tmp_path / "tiny-loop.toml"
    # rounds every 0.5 s, as in the anchored scenario: the station answers each before the next
    text = Path(packaged_scenarios()["tiny"]).read_text().replace("count = 3", "count = 16").replace(
        "period_s = 0.2", "period_s = 0.5"
    )
    scenario.write_text(text + WORLD)
    key = tmp_path / "k.key"
    write_key_file(key)
    tlogs = tmp_path / "ap"
    tlogs.mkdir()
    flight = tmp_path / "flight.json"
    gs, port, _ = start_station(str(scenario), tlog=tmp_path / "gs.tlog", summary=tmp_path / "gs.json", key=key,
                                exit_on_silence_s=5.0)
    swarm = None
    try:
        swarm = start_swarm(str(scenario), port, key=key, rounds=None, peer_timeout_s=5.0,
                            extra_args=["--autopilot-tlog", str(tlogs), "--flight-summary", str(flight)])
        out, _ = swarm.communicate(timeout=180)
        gs.wait(timeout=60)
    finally:
        for p in (swarm, gs):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert swarm.returncode == 0, out
    rep = json.loads(flight.read_text())
    assert rep["guidance"] == "onboard" and rep["rounds"] == 16
    assert rep["uavs_lost"] == 0
    assert rep["companions"]["forwarded"] > 12 * 8  # most UAVs, most rounds
    assert rep["onboard_error_median_m"] < 1.5 and rep["flight_error_median_m"] < 2.0
    assert rep["companions"].get("jumped", 0) == 0
    # every forwarded stream is a .tlog that stock mavlogdump.py reads with the common dialect
    files = sorted(tlogs.glob("uav-*.tlog"))
    assert len(files) == 12
    dump = subprocess.run(["mavlogdump.py", "--dialect", "common", "--types", "ODOMETRY", str(files[0])],
                          capture_output=True, text=True, timeout=120)
    assert dump.returncode == 0, dump.stderr
    rows = [ln for ln in dump.stdout.splitlines() if "ODOMETRY" in ln]
    assert len(rows) >= 8 and "frame_id : 1" in rows[0] and "child_frame_id : 12" in rows[0]
    # both directions in the station's .tlog: the swarm's rounds and the station's uplink
    from mavlink_bridge.tlog import TlogReplay

    kinds = {type(m).__name__ for _, m in TlogReplay(tmp_path / "gs.tlog", key=key.read_text().strip() and
                                                      bytes.fromhex(key.read_text().strip()))}
    assert {"RangeReport", "NavEstimate"} <= kinds
