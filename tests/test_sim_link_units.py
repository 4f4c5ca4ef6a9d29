"""sim_link's pieces without the network: configuration, parameter store, setpoint validation,
the physics (ground contact, model mismatch, thrust loss, latency) and the take-off ramp."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation import wire
from sim_link.config import SimConfig, SimConfigError, load_yaml
from sim_link.params import ParamStore, ParamStoreError
from sim_link.vehicle import validate_setpoint


def test_yaml_config_parses_every_section_and_names_bad_keys(tmp_path):
    f = tmp_path / "v.yaml"
    f.write_text("""
sysid: 8
speed: 2
home: {lat: 1.5, lon: 2.5, alt: 10}
params: {COM_OF_LOSS_T: 0.5}
noise: {enabled: false}
mismatch: {mass_scale: 1.2, latency_steps: 2}
rates: {ATTITUDE: 50}
faults:
  loss_rx: 0.1
  latency: 0.02
  jitter: 0.01
  link_cut: [[5, 6]]
  position_reset: [{t: 3, offset: [1, 0, 0]}]
  thrust_loss: [{t: 9, scale: 0.5}]
""")
    c = load_yaml(f)
    assert (c.sysid, c.speed, c.home_lat, c.home_alt) == (8, 2.0, 1.5, 10.0)
    assert c.params == (("COM_OF_LOSS_T", 0.5),) and not c.noise.enabled
    assert c.mismatch.mass_scale == 1.2 and c.mismatch.latency_steps == 2
    assert c.stream_rates()["ATTITUDE"] == 50 and c.stream_rates()["ODOMETRY"] == 25
    assert c.faults.link_cut == ((5.0, 6.0),) and c.faults.position_reset[0].offset == (1.0, 0.0, 0.0)
    for text, words in (
        ("speeed: 2", "speeed: unknown key"),
        ("faults: {loss_tx: 2}", "loss_tx"),
        ("faults: {latency: 0.01, jitter: 0.02}", "jitter"),
        ("rates: {NOPE: 3}", "NOPE"),
        ("policy: pid", "policy"),
        ("home: {lat: north}", "home.lat"),
    ):
        f.write_text(text)
        with pytest.raises(SimConfigError, match=words) as e:
            load_yaml(f)
        assert str(f) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(SimConfigError, match="physics_rate"):
        SimConfig(physics_rate=250)


def test_param_store_types_wire_encoding_and_validation():
    ps = ParamStore({"NAV_RCL_ACT": 3}, sysid=8)
    val, ptype, idx = ps.wire_value("NAV_RCL_ACT")
    assert ptype == wire.MAV_PARAM_TYPE_INT32 and wire.decode_param_value(val, ptype) == 3
    assert ps["MAV_SYS_ID"] == 8 and ps.name_at(idx) == "NAV_RCL_ACT"
    assert ps.wire_value("MPC_XY_VEL_MAX")[:2] == (12.0, wire.MAV_PARAM_TYPE_REAL32)
    h0 = ps.hash_check()
    assert ps.set_from_wire("COM_OBL_RC_ACT", wire.encode_param_value(4, 6)) == 4
    assert ps.hash_check() != h0
    with pytest.raises(ParamStoreError, match="integer"):
        ps.set("COM_OBL_RC_ACT", 1.5)
    with pytest.raises(ParamStoreError, match="MPC_THR_HOVER"):
        ps.set("MPC_THR_HOVER", 1.5)  # the controller's own range check
    with pytest.raises(ParamStoreError, match="unknown"):
        ps.set("NO_SUCH", 1)
    ps.set("MPC_XY_VEL_MAX", 3.0)
    assert ps.cascade().MPC_XY_VEL_MAX == 3.0


@pytest.mark.parametrize(
    "frame, mask, valid, text",
    [
        (1, 0, True, None),
        (8, wire.TM_POS, True, None),
        (4, 0, False, "coordinate frame 4 unsupported"),
        (1, wire.TM_FORCE, False, "force not supported"),
        (1, wire.TM_FORCE | wire.TM_ACC, True, None),
        (1, wire.TM_POS | wire.TM_VEL | wire.TM_ACC, False, None),
    ],
)
def test_setpoint_validation_follows_px4(frame, mask, valid, text):
    ok, msg = validate_setpoint(frame, mask)
    assert ok == valid and (msg is None if text is None else text in msg)


def test_physics_ground_contact_mismatch_thrust_loss_and_latency():
    from planner.params import PX4_SIH, PX4CascadeParams
    from sim_link import physics
    from sim_link import physics_out as po

    nominal = physics.build_spec("px4_cascade", PX4_SIH, PX4CascadeParams())
    assert nominal.substeps == 5 and nominal.dt / nominal.substeps == pytest.approx(0.002)  # 500 Hz
    hover = np.zeros(14)
    hover[2] = 1.0
    zero = np.zeros(4)  # the estimate's error (dp ENU, dpsi): none

    def fly(spec, n, scale=1.0, idle=False, p0=(0.0, 0.0, 1.0)):
        ph = physics.Physics(spec, p0=p0)
        zs = []
        for _ in range(n):
            out = ph.step(hover, zero, scale, idle)
            zs.append(out[po.P][2])
        return np.array(zs), ph

    # Idle (motors off) from 1 m: falls, never below the floor, rests level and still.
    zs, ph = fly(nominal, 150, idle=True)
    assert zs.min() >= 0.0 and zs[-1] == 0.0 and np.allclose(ph.out[po.V], 0.0)
    assert ph.out[po.CONTACT] == 1.0
    # Hover at 1 m holds.
    zs, _ = fly(nominal, 200)
    assert abs(zs[-1] - 1.0) < 0.02
    # A 30 % heavier vehicle sags more before the integrator catches up.
    heavy = physics.build_spec("px4_cascade", PX4_SIH, PX4CascadeParams(), physics.Mismatch(mass_scale=1.3))
    zh, _ = fly(heavy, 200)
    assert zh.min() < zs.min() - 0.02
    # Thrust authority at 30 %: cannot hold, ends on the floor.
    zl, _ = fly(nominal, 300, scale=0.3)
    assert zl[-1] == 0.0
    # Actuation latency of 3 control periods: the command reaches the vehicle 3 steps late.
    late = physics.build_spec("px4_cascade", PX4_SIH, PX4CascadeParams(), physics.Mismatch(latency_steps=3))
    ph = physics.Physics(late, p0=(0.0, 0.0, 1.0))
    for _ in range(3):
        ph.step(hover, zero, 1.0, False)
    buf = np.asarray(ph.carry.ubuf)
    assert buf.shape == (4, 4) and buf[0, 0] == 0.0 and buf[1, 0] > 5.0  # u_1 not applied yet
    ph.step(hover, zero, 1.0, False)
    assert np.asarray(ph.carry.ubuf)[0, 0] > 5.0  # now it is
    # The controller flies the estimate: with the estimated heading 15 deg ahead of the truth, it
    # holds the estimate at the setpoint's yaw (0), so the true heading settles 15 deg behind it.
    ph = physics.Physics(nominal, p0=(0.0, 0.0, 1.0))
    off = np.array([0.0, 0.0, 0.0, np.radians(15.0)])
    for _ in range(300):
        out = ph.step(hover, off, 1.0, False)
    R = out[po.R].reshape(3, 3)
    assert np.degrees(np.arctan2(R[1, 0], R[0, 0])) == pytest.approx(-15.0, abs=0.5)
    assert abs(out[po.P][2] - 1.0) < 0.02


def test_takeoff_ramp_limits_the_climb_rate_like_px4():
    from sim_link.vehicle import Vehicle

    veh = Vehicle(ParamStore(), ready_time=0.0)
    veh.ramp_start = 0.0
    r = np.zeros(14)
    r[2] = 5.0  # 5 m above: the P loop alone would ask 3 m/s up
    out = veh._ramp(0.0, r)
    assert out[5] == pytest.approx(-9.81 / 4.0) and out[2] == veh.p[2]
    mid = veh._ramp(1.5, r)
    assert mid[5] == pytest.approx(-9.81 / 4 + (3 + 9.81 / 4) * 0.5)
    assert veh._ramp(3.0, r)[2] == 5.0  # ramp over: the setpoint passes unchanged


def _flying_vehicle(rc: bool, **params):
    from groundstation.wire import PX4Mode
    from sim_link.vehicle import Setpoint, Vehicle

    veh = Vehicle(ParamStore(params), ready_time=0.0, rc_present=rc)
    veh.armed, veh.landed, veh.took_off_since_arm, veh.contact = True, False, True, False
    veh.p = np.array([0.0, 0.0, 2.0])
    r = np.full(14, np.nan)
    r[0:3] = veh.p
    veh.on_setpoint(Setpoint(t=0.0, r=r, usable=True))
    veh.mode = veh.user_mode = PX4Mode.OFFBOARD
    return veh


@pytest.mark.parametrize(
    "rc, act, mode, kind",
    [
        (False, 0, "POSCTL", "descend"),  # PX4 SITL without RC: Descend task
        (True, 0, "POSCTL", "hold"),  # with RC (sticks centred): position hold
        (False, 3, "AUTO.RTL", "rtl"),
        (False, 4, "AUTO.LAND", "land"),
        (False, 5, "AUTO.LOITER", "hold"),
    ],
)
def test_offboard_loss_actions_with_and_without_rc(rc, act, mode, kind):
    veh = _flying_vehicle(rc, COM_OBL_RC_ACT=act)
    t = 0.0
    while veh.failsafe is None and t < 3.0:
        t = round(t + 0.01, 2)
        veh.tick(t, 0.01)
    assert veh.mode.label == mode and veh.target_kind == kind
    assert 1.1 < t <= 1.17 and veh.texts[-1] == (2, "Failsafe activated")
    assert veh.system_status(t) == 5


@pytest.mark.parametrize("act, mode", [(1, "AUTO.LOITER"), (2, "AUTO.RTL"), (3, "AUTO.LAND")])
def test_rc_loss_takes_nav_rcl_act(act, mode):
    from groundstation.wire import PX4Mode

    veh = _flying_vehicle(True, NAV_RCL_ACT=act)
    assert veh.rc_mode_switch(0.5, PX4Mode.POSCTL)
    veh.rc_lost(1.0)
    assert veh.mode.label == mode and veh.failsafe == "rc_loss"
    veh2 = _flying_vehicle(True, NAV_RCL_ACT=6)
    veh2.rc_mode_switch(0.5, PX4Mode.POSCTL)
    veh2.rc_lost(1.0)
    assert not veh2.armed and veh2.arm_events[-1][2] == "failsafe"


def test_faults_injected_now_through_the_control_hook():
    """``estimator_loss SECONDS`` and ``thrust_loss SCALE`` (sim_link's control hook) act from the
    moment they are given, on top of the scheduled faults of the config."""
    from sim_link.config import FaultConfig, ThrustLoss
    from sim_link.faults import VehicleFaults

    f = VehicleFaults(FaultConfig(estimator_loss=((1.0, 2.0),), thrust_loss=(ThrustLoss(t=10.0, scale=0.9),)))
    assert f.estimator_lost(1.5) and not f.estimator_lost(5.0)
    f.lose_estimator(5.0, 3.0)
    assert f.estimator_lost(5.0) and f.estimator_lost(7.9) and not f.estimator_lost(8.0)
    assert f.thrust_scale(4.0) == 1.0
    f.lose_thrust(4.0, 0.4)
    assert f.thrust_scale(3.9) == 1.0 and f.thrust_scale(4.0) == 0.4 and f.thrust_scale(10.0) == 0.9
