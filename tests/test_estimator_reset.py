"""Estimator resets judged by what moved, on PX4's own messages.

``../shared/px4-flights/abort_reset`` is a real PX4 v1.16 SITL flight in which EKF2 realigned its
heading after take-off (ODOMETRY.reset_counter 13 -> 14, yaw -8.7 -> -29.7 deg, the position
continuous) and the ground station of the time aborted. Its ODOMETRY messages, re-encoded from the
flight's MCAP exactly as received, go through VehicleState and the SafetyMonitor here.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from groundstation import wire
from groundstation.flight.safety import SafetyLimits, SafetyMonitor
from groundstation.vehicle.estimator_reset import classify_reset
from groundstation.vehicle.state import VehicleState
from tests.px4capture import SHARED

FLIGHT = SHARED / "px4-flights" / "abort_reset" / "flight.mcap"


def _px4_odometry() -> list[tuple[float, dict]]:
    if not FLIGHT.exists():
        raise FileNotFoundError(f"{FLIGHT} not found: the PX4 flights must sit in ../shared/px4-flights")
    out = []
    with open(FLIGHT, "rb") as f:
        for _sch, _ch, m in make_reader(f).iter_messages(topics=["/mavlink/in/ODOMETRY"]):
            d = json.loads(m.data)
            out.append((float(d["t"]), d["msg"]))
    return out


def _encode(codec, msg: dict, p_shift_ned=(0.0, 0.0, 0.0)):
    return codec.odometry_encode(
        msg["time_usec"],
        msg["frame_id"],
        msg["child_frame_id"],
        msg["x"] + p_shift_ned[0],
        msg["y"] + p_shift_ned[1],
        msg["z"] + p_shift_ned[2],
        msg["q"],
        msg["vx"],
        msg["vy"],
        msg["vz"],
        msg["rollspeed"],
        msg["pitchspeed"],
        msg["yawspeed"],
        [math.nan if c is None else c for c in msg["pose_covariance"]],  # NaN is null in the JSON
        [math.nan if c is None else c for c in msg["velocity_covariance"]],
        msg["reset_counter"],
        msg["estimator_type"],
        msg["quality"],
    )


def _fly_through_state(shift_after_reset_ned=(0.0, 0.0, 0.0)):
    """VehicleState fed PX4's odometry; from the reset on, optionally with the position shifted."""
    tx = wire.make_codec(1, 1)
    rx = wire.make_codec(217, 190)
    st = VehicleState()
    trips, notices = [], []
    mon = SafetyMonitor(st, SafetyLimits(3.0, 0.3, 0.25), on_trip=trips.append, on_reset=lambda r, s: notices.append(s))
    mon.watch_link = True
    hb = tx.heartbeat_encode(2, 12, 0x91, wire.PX4Mode.OFFBOARD.custom_mode, 4)
    shifted = False
    for t, msg in _px4_odometry():
        shifted = shifted or msg["reset_counter"] == 14
        buf = _encode(tx, msg, shift_after_reset_ned if shifted else (0.0, 0.0, 0.0)).pack(tx) + hb.pack(tx)
        for back in wire.parse_datagram(rx, buf):
            st.apply(back, t)
        if mon.resets_seen is None and st.odometry is not None:
            mon.resets_seen = st.odometry_resets  # the check, on the first sample
        trip = mon.evaluate(t + 0.001)
        if trip is not None:
            trips.append(trip)
            break
    return st, trips, notices


def test_px4_heading_realignment_is_flown_through_and_reported():
    st, trips, notices = _fly_through_state()
    assert trips == []
    (r,) = st.estimator_resets
    assert (r.counter_before, r.counter_after) == (13, 14) and r.classified
    assert r.moved(0.25) == ("heading",)
    # PX4's yaw went -8.65 -> -29.69 deg NED in 32 ms while turning at about -1.9 deg per sample:
    # the estimate jumped about 19 deg beyond the turn (ENU yaw = 90 deg - NED yaw: +19 deg).
    assert math.degrees(r.heading_jump_rad) == pytest.approx(19.0, abs=2.0)
    assert r.position_jump_m < 0.03  # continuous: what the velocity predicts, to 12 mm
    assert len(notices) == 1 and "heading" in notices[0] and "13 -> 14" in notices[0]


def test_a_real_position_jump_at_the_same_reset_still_aborts():
    st, trips, notices = _fly_through_state(shift_after_reset_ned=(0.0, 0.6, 0.0))
    (trip,) = trips
    assert trip.kind == "estimator_reset" and "position" in trip.reason and "13 -> 14" in trip.reason
    assert st.estimator_resets[-1].position_jump_m == pytest.approx(0.6, abs=0.05)


def test_a_reset_across_a_gap_in_the_odometry_cannot_be_judged_and_aborts():
    z = np.zeros(3)
    r = classify_reset(0.0, 13, 14, 1_000_000, z, z, 0.0, 0.0, 1_800_000, z, z, 0.0)
    assert not r.classified and r.frame_moved(0.25) and "cannot tell" in r.describe(0.25)
    # A velocity reset alone: the velocity changed by more than any acceleration could in 32 ms.
    r = classify_reset(0.0, 13, 14, 0, z, z, 0.0, 0.0, 32_000, z, np.array([1.0, 0.0, 0.0]), 0.0)
    assert r.moved(0.25) == ("velocity",) and not r.frame_moved(0.25)
