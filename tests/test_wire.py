"""The MAVLink wire module: frames, modes, parameter encoding, dialect.

Frames are checked against geometry, not against themselves: a heading in ENU must be the same
physical direction as the converted heading in NED, and the converted rotation matrix must map the
same physical vectors.
"""

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from px4capture import tlog_packets

from groundstation import wire

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite)
angle = st.floats(-10.0, 10.0, allow_nan=False)


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def random_rotation(rng):
    q = rng.normal(size=4)
    return wire.quat_wxyz_to_matrix(q / np.linalg.norm(q))


@given(vec3)
def test_enu_ned_round_trip(v):
    v = np.array(v)
    np.testing.assert_allclose(wire.ned_to_enu(wire.enu_to_ned(v)), v)
    np.testing.assert_allclose(wire.enu_to_ned(wire.ned_to_enu(v)), v)


def test_enu_ned_axes():
    # East is NED's y, north is NED's x, up is NED's -z.
    np.testing.assert_allclose(wire.enu_to_ned([1, 0, 0]), [0, 1, 0])
    np.testing.assert_allclose(wire.enu_to_ned([0, 1, 0]), [1, 0, 0])
    np.testing.assert_allclose(wire.enu_to_ned([0, 0, 1]), [0, 0, -1])


@given(angle)
def test_yaw_round_trip_and_geometry(yaw):
    ned = wire.yaw_enu_to_ned(yaw)
    assert -math.pi <= ned < math.pi
    assert abs(wire.wrap_pi(wire.yaw_ned_to_enu(ned) - yaw)) < 1e-9
    # The body x axis of an ENU heading, expressed in NED, points at the NED heading.
    heading_enu = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    n, e, _ = wire.enu_to_ned(heading_enu)
    assert abs(wire.wrap_pi(math.atan2(e, n) - ned)) < 1e-9


@given(angle)
def test_rotation_conversion_matches_yaw(yaw):
    R_ned = wire.rotation_flu_enu_to_frd_ned(rot_z(yaw))
    assert abs(wire.wrap_pi(math.atan2(R_ned[1, 0], R_ned[0, 0]) - wire.yaw_enu_to_ned(yaw))) < 1e-9


@settings(max_examples=50)
@given(st.integers(0, 2**32 - 1))
def test_rotation_maps_same_physical_vectors(seed):
    rng = np.random.default_rng(seed)
    R_enu = random_rotation(rng)
    R_ned = wire.rotation_flu_enu_to_frd_ned(R_enu)
    assert np.allclose(R_ned @ R_ned.T, np.eye(3), atol=1e-9) and np.linalg.det(R_ned) > 0
    b_flu = rng.normal(size=3)
    b_frd = b_flu * np.array([1, -1, -1])
    # The same body vector lands on the same world vector in both conventions.
    np.testing.assert_allclose(wire.enu_to_ned(R_enu @ b_flu), R_ned @ b_frd, atol=1e-9)
    np.testing.assert_allclose(wire.rotation_frd_ned_to_flu_enu(R_ned), R_enu, atol=1e-9)
    q = wire.matrix_to_quat_wxyz(R_ned)
    np.testing.assert_allclose(wire.quat_wxyz_to_matrix(q), R_ned, atol=1e-9)
    q_enu = wire.quat_frd_ned_to_flu_enu(q)
    np.testing.assert_allclose(wire.quat_wxyz_to_matrix(q_enu), R_enu, atol=1e-9)
    np.testing.assert_allclose(wire.quat_wxyz_to_matrix(wire.quat_flu_enu_to_frd_ned(q_enu)), R_ned, atol=1e-9)


@given(st.lists(finite, min_size=14, max_size=14))
def test_setpoint_round_trip(r):
    r = np.array(r)
    r[12] = wire.wrap_pi(r[12])
    f = wire.setpoint_enu_to_ned(r)
    back = wire.setpoint_ned_to_enu(
        f["x"],
        f["y"],
        f["z"],
        f["vx"],
        f["vy"],
        f["vz"],
        f["afx"],
        f["afy"],
        f["afz"],
        f["yaw"],
        f["yaw_rate"],
        f["jx"],
        f["jy"],
        f["jz"],
    )
    np.testing.assert_allclose(back[:12], r[:12])
    assert abs(wire.wrap_pi(back[12] - r[12])) < 1e-9
    assert back[13] == pytest.approx(r[13])


@given(st.lists(finite, min_size=14, max_size=14))
def test_setpoint_conversion_is_the_vector_and_yaw_rules(r):
    """setpoint_enu_to_ned (one gather, for the 100 Hz path) field by field against the
    conversions it stands for: enu_to_ned per triple, yaw_enu_to_ned, yaw_rate_enu_to_ned."""
    r = np.array(r)
    f = wire.setpoint_enu_to_ned(r)
    for i, keys in zip((0, 3, 6, 9), (("x", "y", "z"), ("vx", "vy", "vz"), ("afx", "afy", "afz"), ("jx", "jy", "jz"))):
        assert [f[k] for k in keys] == wire.enu_to_ned(r[i : i + 3]).tolist()
    assert f["yaw"] == pytest.approx(float(wire.yaw_enu_to_ned(r[12])), abs=1e-9)
    assert f["yaw_rate"] == float(wire.yaw_rate_enu_to_ned(r[13]))
    assert all(type(v) is float for v in f.values())


def test_setpoint_shape_is_checked():
    with pytest.raises(ValueError, match="14 values"):
        wire.setpoint_enu_to_ned(np.zeros(13))


def test_custom_modes_match_px4():
    # px4-facts.md: OFFBOARD = 0x00060000, AUTO.LOITER = 0x03040000, AUTO.LAND = 0x06040000.
    assert wire.PX4Mode.OFFBOARD.custom_mode == 0x00060000
    assert wire.PX4Mode.AUTO_LOITER.custom_mode == 0x03040000
    assert wire.PX4Mode.AUTO_LAND.custom_mode == 0x06040000
    assert wire.PX4Mode.POSCTL.custom_mode == 0x00030000
    for mode in wire.PX4Mode:
        assert wire.PX4Mode.from_custom_mode(mode.custom_mode) is mode
        assert wire.PX4Mode.from_label(mode.label) is mode
    assert wire.mode_label(0x03040000) == "AUTO.LOITER"
    # Captured base_mode values.
    assert wire.base_mode_for(wire.PX4Mode.AUTO_LOITER.custom_mode, armed=False) == 29
    assert wire.base_mode_for(wire.PX4Mode.AUTO_LOITER.custom_mode, armed=True) == 157
    assert wire.base_mode_for(wire.PX4Mode.OFFBOARD.custom_mode, armed=True) == 145
    assert wire.base_mode_for(wire.PX4Mode.OFFBOARD.custom_mode, armed=False) == 17
    assert wire.base_mode_for(wire.PX4Mode.POSCTL.custom_mode, armed=True) == 209


def test_param_bytewise_encoding_as_px4():
    # NAV_RCL_ACT = 2 arrives as bytes 02 00 00 00 (the float 2.8e-45).
    f = wire.encode_param_value(2, wire.MAV_PARAM_TYPE_INT32)
    assert struct.pack("<f", f) == b"\x02\x00\x00\x00"
    assert wire.decode_param_value(f, wire.MAV_PARAM_TYPE_INT32) == 2
    assert wire.decode_param_value(wire.encode_param_value(-7, 6), 6) == -7
    assert wire.encode_param_value(1.5, wire.MAV_PARAM_TYPE_REAL32) == 1.5
    with pytest.raises(ValueError):
        wire.encode_param_value(1.5, wire.MAV_PARAM_TYPE_INT32)


def test_capture_param_values_decode():
    """PARAM_VALUEs in the real PX4 capture decode to the values the capture README lists."""
    codec = wire.make_codec(42, 191)
    got = {}
    for pkt in tlog_packets("main/px4_to_gcs.tlog"):
        for m in wire.parse_datagram(codec, pkt):
            if m.get_type() == "PARAM_VALUE":
                got[wire.param_id_str(m.param_id)] = wire.decode_param_value(m.param_value, m.param_type)
    assert got["NAV_RCL_ACT"] == 2 and isinstance(got["NAV_RCL_ACT"], int)
    assert got["COM_OBL_RC_ACT"] == 0
    assert got["COM_OF_LOSS_T"] == pytest.approx(1.0)
    assert got["MPC_XY_VEL_MAX"] == pytest.approx(12.0)
    assert got["MAV_SYS_ID"] == 8


def test_dialect_round_trip_and_capture_parses_cleanly():
    a, b = wire.make_codec(42, 191), wire.make_codec(1, 1)
    msg = a.gs_setpoint_jerk_encode(1234, 7, 0.5, 1.0, -2.0, 3.0, 1, 1)
    (back,) = wire.parse_datagram(b, msg.pack(a))
    assert (back.seq, back.jx, back.jy, back.jz) == (7, 1.0, -2.0, 3.0)
    assert back.get_srcSystem() == 42
    # Every packet of the real capture parses; PX4's development-dialect ids are skipped quietly.
    codec = wire.make_codec(42, 191)
    n = 0
    for pkt in tlog_packets("main/px4_to_gcs.tlog"):
        n += len(wire.parse_datagram(codec, pkt))
    assert n == 16201 - (13 + 31 + 37 + 18)  # minus ids 411, 410, 8, 380 (README's table)
    assert codec.total_receive_errors == 0


def test_garbage_is_dropped_not_raised():
    codec = wire.make_codec(1, 1)
    rng = np.random.default_rng(0)
    for _ in range(200):
        data = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        wire.parse_datagram(codec, data)
    good = wire.make_codec(2, 1).heartbeat_encode(6, 8, 0, 0, 0).pack(wire.make_codec(2, 1))
    assert [m.get_type() for m in wire.parse_datagram(wire.make_codec(1, 1), good)] == ["HEARTBEAT"]
    # A truncated packet yields nothing.
    assert wire.parse_datagram(wire.make_codec(1, 1), good[:-3]) == []


def test_statustext_chunks_like_px4():
    chunks = wire.statustext_chunks("Arming denied: Resolve system health failures first")
    assert len(chunks) == 2 and all(len(c) <= 50 for c in chunks)
    assert wire.join_statustext(chunks) == "Arming denied: Resolve system health failures first"
    assert wire.statustext_chunks("Takeoff detected") == [b"Takeoff detected\t"]


@given(
    st.integers(0, 255),
    st.integers(0, 255),
    st.booleans(),
    st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=11, max_size=11),
)
def test_a_packet_renumbered_at_its_send_is_the_packet_packed_with_that_number(a, b, signed, fields):
    """groundstation.wire.sequence.set_seq (the sender process numbers packets packed ahead):
    the same bytes, CRC and signature included, as pymavlink packing with that number."""
    from groundstation.wire import sequence, signing

    codec = wire.make_codec(217, 190)
    key = bytes(range(32))
    if signed:
        signing.enable(codec, key, 3)
    msg = codec.set_position_target_local_ned_encode(123, 1, 1, 1, 0, *fields)
    codec.seq = a
    ts = codec.signing.timestamp
    first = bytearray(msg.pack(codec))
    codec.seq = b
    codec.signing.timestamp = ts
    want = msg.pack(codec)
    sequence.set_seq(first, b, key if signed else None)
    assert bytes(first) == want


def test_peek_packet_agrees_with_pymavlink_and_leaves_the_rest_to_it():
    """``peek_packet`` reads (type, sysid, compid, seq) of a datagram of one unsigned MAVLink 2
    packet of a known id with a good checksum, exactly as pymavlink decodes it; anything else
    is None (the full parser's)."""
    codec = wire.make_codec(1, 1)
    seen = 0
    for pkt in tlog_packets("main/px4_to_gcs.tlog"):
        head = wire.peek_packet(pkt)
        (m,) = codec.parse_buffer(pkt)
        if m.get_type().startswith("UNKNOWN"):
            assert head is None
            continue
        assert head == (m.get_type(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq())
        seen += 1
    assert seen > 16000
    good = wire.make_codec(8, 1).heartbeat_encode(2, 12, 29, 0, 3).pack(wire.make_codec(8, 1))
    assert wire.peek_packet(good) == ("HEARTBEAT", 8, 1, 0)
    for i in range(1, len(good)):  # any byte changed: the checksum (or the framing) says no
        bad = bytearray(good)
        bad[i] ^= 0x40
        assert wire.peek_packet(bytes(bad)) is None, i
    assert wire.peek_packet(good + good) is None  # two packets
    assert wire.peek_packet(good[:-1]) is None  # truncated
    signed = bytearray(good)
    signed[2] |= 0x01
    assert wire.peek_packet(bytes(signed) + bytes(13)) is None
    assert wire.peek_packet(b"\xfe" + good[1:]) is None  # not MAVLink 2
