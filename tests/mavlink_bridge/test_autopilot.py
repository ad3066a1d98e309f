"""What goes to an autopilot: ODOMETRY, GPS_INPUT, VISION_POSITION_ESTIMATE of the common dialect."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pymap3d
import pymavlink
import pytest
from pymavlink.dialects.v20 import common

from mavlink_bridge import dialect
from mavlink_bridge.autopilot import (
    AutopilotDecoder,
    NavFix,
    encode_fix,
    from_upper_triangle,
    upper_triangle,
)

COMMON_XML = Path(pymavlink.__file__).parent / "dialects" / "v20" / "common.xml"
DATUM = (47.3977, 8.5456, 488.0)
COV = np.array([[0.04, 0.01, -0.005], [0.01, 0.09, 0.002], [-0.005, 0.002, 0.25]])


def _fix(**kw) -> NavFix:
    base = dict(time_s=12.345678, position=np.array([120.5, -40.25, -300.75]), velocity=np.array([3.0, -4.0, 0.5]),
                position_cov=COV, velocity_std=0.12, status=0, reset_counter=3)
    base.update(kw)
    return NavFix(**base)


def _packet(fix: NavFix, mode: str = "odometry") -> bytes:
    mav = common.MAVLink(None, srcSystem=7, srcComponent=197)
    return bytes(encode_fix(fix, mav, mode=mode, datum=DATUM).pack(mav))


def _parse(packet: bytes):
    msgs = common.MAVLink(None).parse_buffer(packet)
    assert msgs is not None and len(msgs) == 1
    return msgs[0]


def _definition(message: str) -> str:
    xml = COMMON_XML.read_text()
    return xml[xml.index(f'name="{message}"') : xml.index("</message>", xml.index(f'name="{message}"'))]


def test_odometry_fields_follow_the_common_xml_definition():
    d = _definition("ODOMETRY")
    # the layout the definition prescribes: 21 floats, upper-right triangle, row-major, NaN if unknown
    assert re.search(r'float\[21\]" name="pose_covariance" invalid="\[NaN:\]"', d)
    assert "Row-major representation of a 6x6 pose cross-covariance matrix upper right triangle" in d
    m = _parse(_packet(_fix()))
    assert m.get_type() == "ODOMETRY"
    assert m.frame_id == common.MAV_FRAME_LOCAL_NED and m.child_frame_id == common.MAV_FRAME_BODY_FRD
    assert m.time_usec == 12_345_678  # the estimate's time on the swarm clock, in us
    np.testing.assert_allclose([m.x, m.y, m.z], [120.5, -40.25, -300.75], atol=1e-4)
    pc = np.asarray(m.pose_covariance)
    assert len(pc) == 21
    # row-major upper triangle of (x y z roll pitch yaw): index of (i, j) = 6i - i(i-1)/2 + (j - i)
    idx = {(i, j): 6 * i - i * (i - 1) // 2 + (j - i) for i in range(6) for j in range(i, 6)}
    for i in range(3):
        for j in range(i, 3):
            assert pc[idx[(i, j)]] == pytest.approx(COV[i, j], rel=1e-6)
    for (i, j), k in idx.items():
        if j >= 3:
            assert np.isnan(pc[k]), (i, j)  # attitude not estimated: NaN where unknown
    vc = np.asarray(m.velocity_covariance)
    assert vc[idx[(0, 0)]] == pytest.approx(0.12**2, rel=1e-6) and vc[idx[(0, 1)]] == 0.0
    assert np.isnan(vc[idx[(3, 3)]])
    assert m.reset_counter == 3 and m.estimator_type == common.MAV_ESTIMATOR_TYPE_MOCAP and m.quality == 100
    np.testing.assert_allclose(from_upper_triangle(pc)[:3, :3], COV, rtol=1e-6)


def test_odometry_velocity_is_in_the_body_frame_of_the_attitude():
    yaw90 = (np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4))  # body x points east
    m = _parse(_packet(_fix(velocity=np.array([0.0, 5.0, 0.0]), attitude_q=yaw90)))
    np.testing.assert_allclose([m.vx, m.vy, m.vz], [5.0, 0.0, 0.0], atol=1e-5)  # forward
    back = AutopilotDecoder().feed(_packet(_fix(velocity=np.array([0.0, 5.0, 0.0]), attitude_q=yaw90)))[0]
    np.testing.assert_allclose(back.velocity_ned, [0.0, 5.0, 0.0], atol=1e-5)


def test_upper_triangle_round_trip():
    a = np.arange(36.0).reshape(6, 6)
    sym = a + a.T
    tri = upper_triangle(sym)
    assert tri[:6] == list(sym[0]) and tri[6:11] == list(sym[1, 1:])
    np.testing.assert_array_equal(from_upper_triangle(tri), sym)


def test_our_dialect_and_the_common_dialect_make_the_same_bytes():
    ours = dialect.load().MAVLink(None, srcSystem=7, srcComponent=197)
    msg = encode_fix(_fix(), ours)
    assert bytes(msg.pack(ours)) == _packet(_fix())


def test_gps_input_matches_pymap3d_and_the_covariance():
    fix = _fix()
    m = _parse(_packet(fix, "gps-input"))
    assert m.get_type() == "GPS_INPUT"
    lat, lon, alt = pymap3d.ned2geodetic(*fix.position, *DATUM)
    assert m.lat == round(lat * 1e7) and m.lon == round(lon * 1e7)
    assert m.alt == pytest.approx(alt, abs=1e-3)
    # and back, independently: the geodetic fix lands on the NED position to within 1 cm
    n, e, d = pymap3d.geodetic2ned(m.lat / 1e7, m.lon / 1e7, m.alt, *DATUM)
    np.testing.assert_allclose([n, e, d], fix.position, atol=0.01)
    assert m.horiz_accuracy == pytest.approx(np.sqrt(COV[0, 0] + COV[1, 1]), rel=1e-6)
    assert m.vert_accuracy == pytest.approx(np.sqrt(COV[2, 2]), rel=1e-6)
    assert m.fix_type == common.GPS_FIX_TYPE_3D_FIX
    np.testing.assert_allclose([m.vn, m.ve, m.vd], fix.velocity, atol=1e-6)
    assert m.ignore_flags & common.GPS_INPUT_IGNORE_FLAG_HDOP and m.ignore_flags & common.GPS_INPUT_IGNORE_FLAG_VDOP
    assert _parse(_packet(_fix(status=2), "gps-input")).fix_type == common.GPS_FIX_TYPE_2D_FIX  # coasting
    assert _parse(_packet(_fix(status=1), "gps-input")).fix_type == common.GPS_FIX_TYPE_NO_FIX  # ambiguous


def test_vision_position_estimate_carries_position_and_covariance():
    m = _parse(_packet(_fix(), "vision"))
    assert m.get_type() == "VISION_POSITION_ESTIMATE" and m.usec == 12_345_678
    np.testing.assert_allclose([m.x, m.y, m.z], [120.5, -40.25, -300.75], atol=1e-4)
    assert m.covariance[1] == pytest.approx(COV[0, 1], rel=1e-6) and np.isnan(m.covariance[3])
    assert m.reset_counter == 3


C_DECODER = r"""
#include <stdio.h>
#include "common/mavlink.h"
int main(void) {
    unsigned char buf[1024];
    size_t n = fread(buf, 1, sizeof buf, stdin);
    mavlink_message_t msg;
    mavlink_status_t status;
    for (size_t i = 0; i < n; i++) {
        if (mavlink_parse_char(MAVLINK_COMM_0, buf[i], &msg, &status) && msg.msgid == MAVLINK_MSG_ID_ODOMETRY) {
            mavlink_odometry_t o;
            mavlink_msg_odometry_decode(&msg, &o);
            printf("%llu %u %u %.4f %.4f %.4f %.6f %.6f %d %u\n", (unsigned long long)o.time_usec, o.frame_id,
                   o.child_frame_id, o.x, o.y, o.z, o.pose_covariance[0], o.pose_covariance[1],
                   o.pose_covariance[3] != o.pose_covariance[3], o.reset_counter);
            return 0;
        }
    }
    return 1;
}
"""


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_the_c_library_mavgen_makes_from_common_xml_decodes_our_odometry(c_program):
    dec = c_program(C_DECODER, COMMON_XML)
    run = subprocess.run([str(dec)], input=_packet(_fix()), capture_output=True, timeout=30)
    assert run.returncode == 0, run.stderr
    f = run.stdout.decode().split()
    assert f[:3] == ["12345678", str(common.MAV_FRAME_LOCAL_NED), str(common.MAV_FRAME_BODY_FRD)]
    np.testing.assert_allclose([float(x) for x in f[3:6]], [120.5, -40.25, -300.75], atol=1e-3)
    np.testing.assert_allclose([float(f[6]), float(f[7])], [COV[0, 0], COV[0, 1]], rtol=1e-5)
    assert f[8] == "1" and f[9] == "3"  # NaN where unknown survives; reset counter
