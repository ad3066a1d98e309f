"""Chaos cases of the uplink: forged, replayed, lost uplink and a station killed mid-flight.

Each case runs the campaign's scenario anchored (four ground beacons on the floor's
corners, baro) with ``guidance = "onboard"``: the UAVs fly on what their autopilots make of
the ODOMETRY their companions forward. The swarm writes every UAV's forwarded stream
(``--autopilot-tlog``) and its flight report (``--flight-summary``). What reached an
autopilot is then counted from those ``.tlog`` files, read with the common dialect as an
autopilot would:

- ``forged_reached``: ODOMETRY at the forged estimates' tell-tale position;
- ``replayed_reached``: ODOMETRY whose time is not later than the stream's previous one
  (a genuine estimate delivered twice, or an old one after a newer).

Both must be 0. Every case but the 50 %-loss one (reported; the issue's target is for
30 %) also requires 0 UAVs lost (onboard error > 10 m). Forged estimates are signed with
a wrong key and sent straight to the swarm's port; replayed ones are the station's own signed uplink packets, taken from the
station's ``.tlog`` (both directions are in it) and sent again.
"""

from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np

from swarmapp.proving.chaos.harness import CASE_SLACK_S, Run
from swarmapp.proving.chaos.scoring import CaseResult

__all__ = ["FORGED_X_M", "autopilot_side_counts", "uplink_cases"]

FORGED_X_M = 4321.0
"""North position of every forged estimate: what would give it away at an autopilot."""
LOST_M = 10.0


def _anchored(scenario: Any, changes: dict[str, Any]) -> Any:
    """The campaign's scenario with beacons on its floor's corners, baro, onboard guidance."""
    x, y, _ = scenario.volume.box_m
    world = {
        "anchors.beacons_ned_m": [[0.0, 0.0, 0.0], [x, 0.0, 1.0], [0.0, y, -1.0], [x, y, 0.5]],
        "anchors.above_ground": True,
        "frame.floor_alt_m": 20.0,
        "baro.enabled": True,
        "autopilot.guidance": "onboard",
        "rounds.period_s": max(0.5, scenario.rounds.period_s),
        "rounds.count": max(16, scenario.rounds.count),
        # On a loaded CI machine the station answered a 12-UAV round up to 2.6 s late
        # (measured: 0.3-0.6 s per 0.5-s round, a backlog), and with the default 2 s every
        # estimate aged out; the autopilots fuse delayed estimates up to 5 s back.
        "autopilot.max_age_s": 4.0,
    }
    return scenario.updated(world | changes)


def autopilot_side_counts(tlog_dir: Path) -> dict[str, int]:
    """ODOMETRY that reached the autopilots, and the forged or replayed ones among them."""
    from pymavlink.dialects.v20 import common

    from mavlink_bridge.tlog import iter_tlog

    out = {"odometry": 0, "forged_reached": 0, "replayed_reached": 0, "streams": 0}
    for path in sorted(tlog_dir.glob("uav-*.tlog")):
        out["streams"] += 1
        parser = common.MAVLink(None)
        last = -1
        for _, packet in iter_tlog(path):
            for m in parser.parse_buffer(bytes(packet)) or []:
                if m.get_type() != "ODOMETRY":
                    continue
                out["odometry"] += 1
                if abs(m.x - FORGED_X_M) < 1.0:
                    out["forged_reached"] += 1
                if m.time_usec <= last:
                    out["replayed_reached"] += 1
                last = max(last, m.time_usec)
    return out


def _swarm_port(pid: int, timeout_s: float = 30.0) -> int | None:
    """The UDP port the swarm process sends from (and hears the uplink on)."""
    import psutil

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            conns = psutil.Process(pid).net_connections(kind="udp")
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            return None
        if conns:
            return int(conns[0].laddr.port)
        time.sleep(0.05)
    return None


def _forge(port: int, scenario: Any, n_batches: int = 40) -> int:
    """Estimates at the tell-tale position, signed with a wrong key, sent to the swarm."""
    from mavlink_bridge import messages
    from mavlink_bridge.endpoint import MavlinkEndpoint

    L = scenario.size
    sent = 0
    with MavlinkEndpoint(f"udpout:127.0.0.1:{port}", key=bytes(range(32)), system_id=255, component_id=190) as ep:
        t_end = scenario.rounds.count * scenario.rounds.period_s
        for t in np.linspace(0.0, t_end, n_batches):
            pos = np.tile([FORGED_X_M, 0.0, -100.0], (L, 1))
            msgs = messages.encode_nav(
                10_000 + sent, float(t), pos, np.zeros((L, 3)), np.tile(np.eye(3) * 0.01, (L, 1, 1)),
                np.full(L, 0.1), np.zeros(L, dtype=int),
            )
            sent += ep.send_many(msgs)
            time.sleep(0.01)
    return sent


def _replay(port: int, station_tlog: Path) -> int:
    """The station's own signed uplink packets, from its ``.tlog``, sent to the swarm again."""
    import socket

    from mavlink_bridge.tlog import iter_tlog

    packets = [bytes(p) for _, p in iter_tlog(station_tlog) if len(p) > 9 and int.from_bytes(p[7:10], "little") == 61005]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for p in packets:
            s.sendto(p, ("127.0.0.1", port))
            time.sleep(0.001)
    return len(packets)


def _run_uplink(case: Any, family: Any, root: Path) -> CaseResult:
    t0 = time.monotonic()
    scenario = _anchored(family.scenario, case.changes)
    res = CaseResult(case.name, case.injected)
    run = Run(root, case.name, scenario, silence_s=family.silence_s)
    tlogs = run.dir / "autopilots"
    tlogs.mkdir()
    flight_path = run.dir / "flight.json"
    run_time = scenario.rounds.count * scenario.rounds.period_s
    swarm_ok = station_ok = False
    injected = 0
    try:
        st = run.station()
        swarm = run.swarm(st.port, "--autopilot-tlog", str(tlogs), "--flight-summary", str(flight_path))
        port = _swarm_port(swarm.pid)
        res.check(port is not None, "found the swarm's port")
        mid = scenario.rounds.count // 2
        if case.kind in ("forged", "replayed", "station-killed") and port is not None:
            st.wait_round(mid if case.kind != "forged" else 2, 60 + run_time)
            if case.kind == "forged":
                injected = _forge(port, scenario)
            elif case.kind == "replayed":
                injected = _replay(port, st.tlog)
            else:
                st.proc.send_signal(signal.SIGKILL)
                injected = 1
        swarm_ok, _ = run.wait_swarm(swarm, run_time + CASE_SLACK_S)
        station_ok = case.kind == "station-killed" or st.wait(family.silence_s + 60)
    finally:
        run.kill_all()
    res.check(swarm_ok, "swarm finished (no hang)")
    res.check(station_ok, "station finished (no hang)")
    counts = autopilot_side_counts(tlogs)
    rep = json.loads(flight_path.read_text()) if flight_path.is_file() else {}
    res.measured.update({k: float(v) for k, v in counts.items()})
    res.measured["injected"] = float(injected)
    for key in ("onboard_error_median_m", "flight_error_median_m", "onboard_error_max_m", "uavs_lost"):
        res.measured[key] = float(rep.get(key, math.nan))
    comp = rep.get("companions", {})
    res.check(bool(rep), "swarm wrote its flight report")
    res.check(counts["forged_reached"] == 0, "0 forged estimates reached an autopilot")
    res.check(counts["replayed_reached"] == 0, "0 replayed estimates reached an autopilot")
    res.check(counts["odometry"] > 0, "estimates reached the autopilots")
    if case.name != "uplink-loss-50":  # the target covers 30 %; at 50 % it is reported
        res.check(rep.get("uavs_lost", 1) == 0, f"0 UAVs lost (onboard error > {LOST_M:g} m)")
    link = rep.get("link", {})
    res.notes = (
        f"injected {injected}; swarm rejected: bad signature {link.get('bad_signature', '?')}, replayed "
        f"{link.get('replayed', '?')}; companions {comp}; uplink {rep.get('uplink', {})}"
    )
    if case.kind == "station-killed":
        res.notes += f"; {rep.get('coasting', '')}"
    res.seconds = time.monotonic() - t0
    return res


def uplink_cases(case_type: Any, *, quick: bool = False) -> list[Any]:
    """The uplink cases, as :class:`~swarmapp.proving.chaos.cases.Case` rows (quick: the
    two whose target is a hard 0, forged and replayed; the full campaign: all five)."""
    cases = [
        case_type("uplink-forged", "uplink estimates signed with a wrong key, sent to the swarm", _run_uplink,
                  kind="forged"),
        case_type("uplink-replayed", "the station's signed uplink packets sent to the swarm again", _run_uplink,
                  kind="replayed"),
        case_type("uplink-loss-30", "30 % of uplink packets lost", _run_uplink, changes={"autopilot.uplink_loss": 0.3}),
        case_type("uplink-loss-50", "50 % of uplink packets lost", _run_uplink, changes={"autopilot.uplink_loss": 0.5}),
        case_type("station-killed", "station SIGKILLed mid-flight: autopilots coast on the IMU", _run_uplink,
                  kind="station-killed"),
    ]
    return cases[:2] if quick else cases
