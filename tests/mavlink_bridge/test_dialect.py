from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pymavlink
import pytest

from mavlink_bridge import codec, dialect, framing, messages
from swarmloc.errors import ProtocolError

PYMAVLINK_V20 = Path(pymavlink.__file__).parent / "dialects" / "v20"


def test_load_returns_registered_mavlink2_module(mavmod):
    import pymavlink.dialects.v20 as v20

    assert dialect.load() is mavmod
    assert sys.modules[dialect.MODULE_NAME] is mavmod
    assert getattr(v20, dialect.DIALECT_NAME) is mavmod
    assert mavmod.WIRE_PROTOCOL_VERSION == "2.0"
    for name, msgid in dialect.CUSTOM_MESSAGES.items():
        assert mavmod.mavlink_map[msgid].msgname == name
    assert mavmod.mavlink_map[0].msgname == "HEARTBEAT"  # common.xml is included
    assert hasattr(mavmod, "MAVLink")


def test_generation_leaves_no_env_change_and_nothing_in_site_packages(tmp_path):
    script = (
        "import json, os\n"
        "before = dict(os.environ)\n"
        "from mavlink_bridge import dialect\n"
        "m = dialect.load()\n"
        "print(json.dumps({'same_env': dict(os.environ) == before, 'file': m.__file__,"
        " 'v': m.WIRE_PROTOCOL_VERSION}))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MAVLINK20", "MAVLINK_DIALECT")}
    env["SWARMLOC_CACHE_DIR"] = str(tmp_path / "cache")
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    info = json.loads(out.stdout)
    assert info["same_env"]
    assert info["v"] == "2.0"  # MAVLink 2 although MAVLINK20 is unset
    assert Path(info["file"]).parent == tmp_path / "cache" / "dialects"
    assert not (PYMAVLINK_V20 / "swarm_ranging.py").exists()
    assert not (PYMAVLINK_V20.parent / "v10" / "swarm_ranging.py").exists()


def test_concurrent_first_import_yields_one_complete_module(tmp_path):
    cache = tmp_path / "cache"
    env = dict(os.environ, SWARMLOC_CACHE_DIR=str(cache))
    script = "from mavlink_bridge import dialect; m = dialect.load(); print(m.__file__, len(m.mavlink_map))"
    procs = [
        subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1] for o in outs]
    assert outs[0][0] == outs[1][0]
    files = sorted(p.name for p in (cache / "dialects").iterdir())
    assert len(files) == 1 and re.fullmatch(r"swarm_ranging_[0-9a-f]{16}\.py", files[0]), files


def test_cache_key_follows_the_xml(tmp_path, monkeypatch):
    original = dialect.generated_path()
    edited = tmp_path / "swarm_ranging.xml"
    edited.write_text(dialect.XML_PATH.read_text().replace("Polling round number.", "Round number.", 1))
    monkeypatch.setattr(dialect, "XML_PATH", edited)
    assert dialect.generated_path() != original
    monkeypatch.setenv("SWARMLOC_CACHE_DIR", str(tmp_path / "elsewhere"))
    assert dialect.generated_path().parent == tmp_path / "elsewhere" / "dialects"


def test_cache_dir_defaults(monkeypatch, tmp_path):
    monkeypatch.delenv("SWARMLOC_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert dialect.cache_dir() == tmp_path / "swarmloc"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert dialect.cache_dir() == Path.home() / ".cache" / "swarmloc"


def test_invalid_xml_is_a_protocol_error(tmp_path, monkeypatch):
    bad = tmp_path / "swarm_ranging.xml"
    bad.write_text(
        dialect.XML_PATH.read_text().replace('<field type="uint32_t" name="round">', '<field type="uint33_t" name="round">', 1)
    )
    monkeypatch.setattr(dialect, "XML_PATH", bad)
    with pytest.raises(ProtocolError, match="mavgen"):
        dialect._generate(tmp_path / "out" / "x.py")
    assert not (tmp_path / "out" / "x.py").exists()


def test_message_ids_are_unused_by_every_public_dialect():
    used: dict[int, str] = {}
    for xml in PYMAVLINK_V20.glob("*.xml"):
        for msgid in re.findall(r'<message id="(\d+)"', xml.read_text(encoding="utf-8", errors="replace")):
            used[int(msgid)] = xml.name
    assert len(used) > 300  # the scan found the public dialects
    for name, msgid in dialect.CUSTOM_MESSAGES.items():
        assert 61000 <= msgid <= 61999
        assert msgid not in used, f"{name} id {msgid} collides with {used.get(msgid)}"


def test_oversized_payload_is_rejected():
    cls = types.SimpleNamespace(msgname="SWARM_POLL", unpacker=types.SimpleNamespace(size=256))
    fake = types.SimpleNamespace(mavlink_map={msgid: cls for msgid in dialect.CUSTOM_MESSAGES.values()})
    with pytest.raises(ProtocolError, match="SWARM_POLL has a 256-byte payload"):
        dialect._check_sizes(fake)


def _largest_messages() -> list[messages.Message]:
    """The biggest instance of each custom message, with no trailing zero bytes to trim."""
    n, m = messages.LINKS_PER_REPORT, messages.UAVS_PER_TRUTH
    report = messages.RangeReport(  # negative pseudo-ranges: the range_base extension is sent
        round=2**32 - 1, rx=65534, tx=np.arange(n), range_m=np.full(n, -1e6), doppler_hz=np.full(n, -1e5),
        snr_db=np.full(n, 99.0), quality=np.full(n, 255), chunk=65535,
    )
    truth = messages.Truth(
        round=2**32 - 1, ids=np.arange(65534 - m, 65534), positions=np.full((m, 3), -1e30),
        velocities=np.full((m, 3), 1e30), sim_time_s=1.8e13, chunk=65535,
    )
    poll = messages.Poll(
        round=2**32 - 1, num_uavs=65535, schedule_seed=2**32 - 1, M=65535, N=65535, delta_f_hz=3e38,
        carrier_hz=1e300, pilot_snr_db=-3e38, data_to_pilot_db=3e38,
    )
    end = messages.RoundEnd(
        round=2**32 - 1, num_uavs=65535, reports_sent=2**32 - 1, links_sent=2**32 - 1, truth_sent=65535,
        sim_time_s=1.8e13,
    )
    b = messages.UAVS_PER_BARO
    baro = messages.Baro(round=2**32 - 1, ids=np.arange(65534 - b, 65534), altitude_m=np.full(b, -1e30), chunk=65535)
    c = messages.LINKS_PER_COMPACT
    compact = messages.CompactReport(
        round=2**32 - 1, rx=65534, tx=np.arange(c), range_m=np.full(c, 1e3), snr_db=np.full(c, 9.0), chunk=65535,
    )
    k = messages.UAVS_PER_CLOCK_TRUTH
    clock_truth = messages.ClockTruth(round=2**32 - 1, ids=np.arange(65534 - k, 65534), offsets_s=np.full(k, -1.0),
                                      skews=np.full(k, 2e-6), chunk=65535)
    e = messages.UAVS_PER_CLOCK_ESTIMATE
    clock_est = messages.ClockEstimate(
        round=2**32 - 1, time_s=1.8e13, ids=np.arange(65534 - e, 65534), offsets_s=np.full(e, 1.0),
        offset_std_s=np.full(e, 1e-9), skews=np.full(e, -2e-6), skew_std=np.full(e, 1e-10), chunk=65535,
    )
    cb = messages.LINKS_PER_COMPACT_BASED
    based = messages.CompactReport(  # pseudo-ranges: SWARM_RANGE_COMPACT_BASED
        round=2**32 - 1, rx=65534, tx=np.arange(cb), range_m=np.full(cb, -1e3), snr_db=np.full(cb, 9.0), chunk=65535,
    )
    return [report, truth, poll, end, baro, compact, clock_truth, clock_est, based]


def test_every_custom_message_fits_mavlink_limits(mavmod, key):
    for msgid in dialect.CUSTOM_MESSAGES.values():
        assert mavmod.mavlink_map[msgid].unpacker.size <= 255
    msgs = _largest_messages()
    ours = framing.PacketEncoder(system_id=255, component_id=255, key=key).encode(msgs)
    mav = mavmod.MAVLink(None, srcSystem=255, srcComponent=255)
    mav.signing.secret_key, mav.signing.sign_outgoing = key, True
    theirs = [bytes(codec.to_mavlink(m, mav).pack(mav)) for m in msgs]
    for ours_p, theirs_p, msg in zip(ours, theirs, msgs, strict=True):
        payload = codec.wire_dtype(codec.pack_payloads([msg])[0][0]).itemsize
        assert len(ours_p) == len(theirs_p) == 10 + payload + 2 + 13 <= 280


def test_links_per_report_is_the_most_that_fits():
    dt = codec.wire_dtype(codec.ID_RANGE_REPORT)
    per_link = sum(dt.fields[f][0].itemsize for f in ("tx", "range", "doppler", "snr", "quality")) // messages.LINKS_PER_REPORT
    fixed = dt.itemsize - per_link * messages.LINKS_PER_REPORT
    assert dt.fields["tx"][0].shape == (messages.LINKS_PER_REPORT,)
    assert fixed + messages.LINKS_PER_REPORT * per_link <= 255 < fixed + (messages.LINKS_PER_REPORT + 1) * per_link
    tdt = codec.wire_dtype(codec.ID_TRUTH)
    per_uav = 2 + 12 + 12
    tfixed = tdt.itemsize - per_uav * messages.UAVS_PER_TRUTH
    assert tfixed + messages.UAVS_PER_TRUTH * per_uav <= 255 < tfixed + (messages.UAVS_PER_TRUTH + 1) * per_uav
    bdt = codec.wire_dtype(codec.ID_BARO)
    per_uav = 2 + 4
    bfixed = bdt.itemsize - per_uav * messages.UAVS_PER_BARO
    assert bdt.itemsize <= 249  # a signed packet stays <= 274 bytes, as the XML promises
    assert bfixed + messages.UAVS_PER_BARO * per_uav <= 249 < bfixed + (messages.UAVS_PER_BARO + 1) * per_uav


def test_unwritable_cache_falls_back_to_tmp(tmp_path):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")  # a file where the cache directory should be: even root cannot mkdir
    (tmp_path / "tmp").mkdir()
    env = dict(os.environ, SWARMLOC_CACHE_DIR=str(blocker), TMPDIR=str(tmp_path / "tmp"))
    script = "from mavlink_bridge import dialect; print(dialect.load().__file__)"
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    assert Path(out.stdout.strip()).parent == tmp_path / "tmp" / f"swarmloc-{os.getuid()}" / "dialects"
    assert "cannot write the dialect cache" in out.stderr
