"""Secure by default (issue 16): no unsigned station off loopback, garbage is an error.

Real processes and real files throughout: the CLI as a user runs it.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from mavlink_bridge import messages
from mavlink_bridge.framing import PacketEncoder
from mavlink_bridge.signing import write_key_file
from mavlink_bridge.tlog import TlogWriter
from scenarios.model import packaged_scenarios
from swarmapp.run.processes import start_station

CLI = [sys.executable, "-m", "swarmapp"]
TINY = str(packaged_scenarios()["tiny"])


def _cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


def _one_line_error(proc: subprocess.CompletedProcess[str], *needles: str) -> str:
    assert proc.returncode == 1, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# --------------------------------------------------------------------------- failing honestly


def test_replay_of_a_file_that_is_no_tlog_is_one_line_and_exit_1(tmp_path: Path) -> None:
    passwd = tmp_path / "passwd"
    passwd.write_text("root:x:0:0:root:/root:/bin/bash\ndaemon:x:1:1:daemon:/usr/sbin:/usr/sbin/nologin\n")
    _one_line_error(_cli("replay", str(passwd), "--scenario", TINY), "is not a .tlog", str(passwd))
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    _one_line_error(_cli("replay", str(empty), "--scenario", TINY), "is not a .tlog")


def test_replay_under_the_wrong_key_says_so_and_writes_nothing(tmp_path: Path) -> None:
    right, wrong = tmp_path / "right.key", tmp_path / "wrong.key"
    key = write_key_file(right)
    write_key_file(wrong)
    enc = PacketEncoder(system_id=1, component_id=191, key=key)
    tlog = tmp_path / "run.tlog"
    with TlogWriter(tlog) as w:
        w.write_many(enc.encode([messages.RoundEnd(round=0, num_uavs=12, reports_sent=0, links_sent=0,
                                                   truth_sent=0, sim_time_s=0.0)] * 3))
    rrd = tmp_path / "out.rrd"
    line = _one_line_error(
        _cli("replay", str(tlog), "--key-file", str(wrong), "--scenario", TINY, "--rrd", str(rrd)),
        "none of its 3 MAVLink packets is accepted", "bad signature 3",
    )
    assert "key" in line
    assert not rrd.exists()
    # The right key replays it (0 rounds is then the truth, not a cover for garbage).
    assert _cli("replay", str(tlog), "--key-file", str(right), "--scenario", TINY).returncode == 0


def test_an_unusable_key_file_is_one_line_and_exit_1(tmp_path: Path) -> None:
    bad = tmp_path / "bad.key"
    bad.write_text("not a key\n")
    _one_line_error(_cli("ground-station", "--key-file", str(bad), "--scenario", TINY,
                         "--listen", "udpin:127.0.0.1:0"), str(bad), "64 hex characters")
    _one_line_error(_cli("replay", "/etc/hostname", "--key-file", str(tmp_path / "missing.key"),
                         "--scenario", TINY), "does not exist", "keygen")


# --------------------------------------------------------------------------- no unsigned off loopback


def test_an_unsigned_station_off_loopback_is_refused_with_how_to_make_a_key() -> None:
    line = _one_line_error(_cli("ground-station", "--listen", "udpin:0.0.0.0:0", "--scenario", TINY),
                           "not a loopback address", "swarmloc keygen", "--insecure")
    assert "0.0.0.0" in line


def test_insecure_is_repeated_in_the_output_and_recorded_in_the_summary(tmp_path: Path) -> None:
    from viz.rrd import summarize_rrd

    # An --insecure station off loopback and, for the recording's baseline, a plain one on loopback.
    stations = {}
    for tag, listen, extra in (("insecure", "udpin:0.0.0.0:0", ["--insecure"]), ("plain", "udpin:127.0.0.1:0", [])):
        stations[tag] = start_station(
            TINY, tlog=tmp_path / f"{tag}.tlog", summary=tmp_path / f"{tag}.json", key=None,
            rrd=tmp_path / f"{tag}.rrd", listen=listen, exit_on_silence_s=30.0, extra_args=extra,
            ready_timeout_s=60.0,
        )
    try:
        for gs, _, _ in stations.values():
            gs.send_signal(signal.SIGTERM)
        for gs, _, _ in stations.values():
            assert gs.wait(timeout=30) == 0
    finally:
        for gs, _, _ in stations.values():
            if gs.poll() is None:
                gs.kill()
                gs.wait()
    time.sleep(0.2)  # the pump threads copy the last lines
    lines = stations["insecure"][2]
    insecure = [s for s in lines if s.startswith("INSECURE")]
    assert len(insecure) == 2, lines  # at the start and in the last words
    assert not [s for s in stations["plain"][2] if "INSECURE" in s]
    data = json.loads((tmp_path / "insecure.json").read_text())
    assert data["security"]["insecure"] is True
    assert data["events"] == [e for e in data["events"] if "INSECURE" in e] != []
    assert json.loads((tmp_path / "plain.json").read_text())["security"]["insecure"] is False
    rows = {tag: summarize_rrd(tmp_path / f"{tag}.rrd").rows.get("events", 0) for tag in stations}
    assert rows["insecure"] == rows["plain"] + 1, rows  # the one event, in the recording's event log


def test_loopback_needs_no_key_and_insecure_with_a_key_is_refused(tmp_path: Path) -> None:
    from mavlink_bridge.endpoint import is_loopback

    assert is_loopback("udpin:127.0.0.1:0") and is_loopback("udpin:localhost:14550")
    assert not is_loopback("udpin:0.0.0.0:14550") and not is_loopback("udpout:192.0.2.1:14550")
    key = tmp_path / "gs.key"
    write_key_file(key)
    _one_line_error(_cli("ground-station", "--listen", "udpin:0.0.0.0:0", "--key-file", str(key),
                         "--insecure", "--scenario", TINY), "--insecure")


# --------------------------------------------------------------------------- a key per UAV


def _long_tiny(tmp_path: Path, rounds: int) -> str:
    path = tmp_path / "long.toml"
    path.write_text(Path(TINY).read_text().replace("count = 3", f"count = {rounds}"))
    return str(path)


def _wait(lines: list[str], predicate, timeout_s: float) -> str | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for s in list(lines):
            if predicate(s):
                return s
        time.sleep(0.05)
    return None


def test_keys_rotate_at_a_round_boundary_without_a_restart(tmp_path: Path) -> None:
    """Station and swarm on a key store; the store is rotated mid-run by `keygen --rotate`.

    Every round is still localized, nothing genuine is rejected, and afterwards a
    report under an old UAV key is rejected.
    """
    from mavlink_bridge import codec
    from mavlink_bridge.keystore import KeyStore
    from swarmapp.proving.chaos.hostile import Hostile, send_all
    from swarmapp.run.processes import start_swarm

    scenario = _long_tiny(tmp_path, 80)
    keys = tmp_path / "keys"
    assert _cli("keygen", "--swarm", scenario, str(keys)).returncode == 0
    old = KeyStore.load(keys / "keys.json")
    summary = tmp_path / "gs.json"
    gs, port, lines = start_station(
        scenario, tlog=tmp_path / "gs.tlog", summary=summary, key=None, key_store=keys / "keys.json",
        exit_on_silence_s=5.0, ready_timeout_s=60.0,
    )
    swarm_err = open(tmp_path / "swarm.err", "w")
    swarm = start_swarm(scenario, port, key=None, key_store=keys / "keys.json", rounds=None,
                        peer_timeout_s=10.0, stderr=swarm_err)
    try:
        assert _wait(lines, lambda s: s.startswith("round    5"), 60), lines
        assert _cli("keygen", "--swarm", scenario, str(keys), "--rotate").returncode == 0
        assert _wait(lines, lambda s: s.startswith("keys rotated to generation 2"), 20), lines
        err = tmp_path / "swarm.err"
        deadline = time.monotonic() + 30
        while "keys of generation 2" not in err.read_text() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "keys of generation 2" in err.read_text()  # the swarm switched at a round boundary
        switched = max(int(s.split()[1]) for s in lines if s.startswith("round "))
        assert _wait(lines, lambda s: s.startswith(f"round {switched + 3:4d}"), 30), lines
        rotated_at = switched
        # UAV 3's old key, for UAV 3, after the swarm switched: rejected.
        h = Hostile(old.uav_key(3), 12, rng=__import__("numpy").random.default_rng(0))
        send_all([h.signed.frame(codec.ID_RANGE_REPORT, h.report(rotated_at + 6, 3, [1, 2], [100_000] * 2))], port)
        swarm.wait(timeout=60)
        gs.wait(timeout=60)
    finally:
        for p in (swarm, gs):
            if p.poll() is None:
                p.kill()
                p.wait()
        swarm_err.close()
    assert swarm.returncode == 0 and gs.returncode == 0
    data = json.loads(summary.read_text())
    rounds = data["rounds"]
    assert [r["round"] for r in rounds] == list(range(80))
    assert all(r["status"] == "ok" and r["links_received"] == r["links_expected"] for r in rounds)
    link = data["link"]
    assert link["bad_signature"] == 1 and link["wrong_uav_key"] == 0, link
    assert link["rejected"] == 1, link
    assert data["security"] == {"signing": "per-UAV keys", "key_generation": 2, "insecure": False}
    assert any("keys rotated to generation 2" in e for e in data["events"])


def test_a_key_store_without_every_uav_is_refused_by_the_swarm(tmp_path: Path) -> None:
    from mavlink_bridge.keystore import KeyStore

    KeyStore.generate(range(5)).write(tmp_path)
    _one_line_error(_cli("swarm", TINY, "--key-store", str(tmp_path / "keys.json"),
                         "--connect", "udpout:127.0.0.1:9"), "must hold a key for every node (UAVs, then beacons) 0..11")
    (tmp_path / "keys.json").write_text("{broken")
    _one_line_error(_cli("ground-station", "--key-store", str(tmp_path / "keys.json"), "--scenario", TINY,
                         "--listen", "udpin:0.0.0.0:0"), "must be JSON")


def test_swarmloc_run_uses_a_fresh_key_per_uav_and_keeps_the_store_for_replay(tmp_path: Path) -> None:
    import stat

    from mavlink_bridge.keystore import KeyStore

    summary = tmp_path / "run.json"
    proc = subprocess.run([*CLI, "run", "tiny", "--summary", str(summary), "--tlog", str(tmp_path / "t.tlog"),
                           "--rrd", str(tmp_path / "t.rrd")], capture_output=True, text=True, timeout=240,
                          cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = json.loads(summary.read_text())
    assert data["security"]["signing"] == "per-UAV keys" and data["security"]["insecure"] is False
    assert data["link"]["accepted"] > 0 and data["link"]["rejected"] == 0
    store_path = tmp_path / "t.keys.json"
    assert stat.S_IMODE(store_path.stat().st_mode) == 0o600
    store = KeyStore.load(store_path)
    assert sorted(store.uavs) == list(range(12))
    assert not list(tmp_path.glob("**/uav-0000.key"))  # the per-UAV files went with the run
    again = subprocess.run([*CLI, "run", "tiny", "--tlog", str(tmp_path / "u.tlog"), "--rrd", str(tmp_path / "u.rrd")],
                           capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert again.returncode == 0
    assert KeyStore.load(tmp_path / "u.keys.json").uav_key(0) != store.uav_key(0)  # fresh per run
