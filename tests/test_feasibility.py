"""planner.feasibility and groundstation.flight.planning: limits from PX4 / the vehicle model, the
flatness check, continuity, and every ready mission planned and checked."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import jax
import numpy as np
import pytest
import yaml

from groundstation.flight.mission_config import flown_minimum_jerk, load_mission, parse_mission
from groundstation.flight.planning import (
    InfeasiblePlan,
    MissionFrame,
    mission_frame,
    mission_limits,
    plan_mission,
    require_feasible,
)
from planner.feasibility import (
    GRAVITY,
    Geofence,
    VehicleLimits,
    check,
    flatness_quantities,
    within_limits,
)
from planner.lissajous import lissajous_windows
from planner.params import PX4_SIH
from planner.plan import (
    ObjectiveTerms,
    Plan,
    PlanDiagnostics,
    plan_min_jerk,
    plan_polynomial,
    rest_to_rest_segment,
)
from planner.takeoff import TakeoffRamp

ROOT = Path(__file__).resolve().parents[1]
READY = sorted((ROOT / "flight_configs").glob("*.yaml"))
DIAG = PlanDiagnostics("test", 0, ObjectiveTerms(0.0, 0.0), 0.0, True)
ROOMY = VehicleLimits(
    max_speed_xy=5,
    max_speed_up=3,
    max_speed_down=3,
    max_accel=10,
    max_tilt=math.radians(45),
    max_body_rate=math.radians(400),
    max_yaw_rate=math.radians(400),
    thrust_min=1.0,
    thrust_max=20.0,
)


def _windows(amps):
    with jax.enable_x64(True):
        return lissajous_windows(np.asarray(amps, float))


@pytest.fixture(scope="module")
def gentle():
    return plan_min_jerk(_windows([[0.2, 0.2, 0.1, 0.2]]))


# --------------------------------------------------------------------------------------------
def test_limits_from_px4_params_defaults_and_values():
    d = VehicleLimits.from_px4_params({})
    assert (d.max_speed_xy, d.max_speed_up, d.max_speed_down) == (12.0, 3.0, 1.5)
    assert d.max_tilt == pytest.approx(math.radians(45))
    assert d.max_body_rate == pytest.approx(math.radians(220))
    assert d.max_yaw_rate == pytest.approx(math.radians(200))
    assert d.thrust_max == pytest.approx(GRAVITY * 1.0 / 0.5)
    assert d.thrust_min == pytest.approx(GRAVITY * 0.12 / 0.5)
    assert d.max_accel == pytest.approx(min(GRAVITY, GRAVITY * math.tan(math.radians(45))))
    v = VehicleLimits.from_px4_params(
        {
            "MPC_XY_VEL_MAX": 5.0,
            "MPC_Z_VEL_MAX_UP": 2.0,
            "MPC_Z_VEL_MAX_DN": 1.0,
            "MPC_TILTMAX_AIR": 30.0,
            "MC_YAWRATE_MAX": 90.0,
            "MC_ROLLRATE_MAX": 150.0,
            "MPC_THR_HOVER": 0.4,
            "MPC_THR_MAX": 0.9,
            "OTHER": 1,
        }
    )
    assert (v.max_speed_xy, v.max_speed_up, v.max_speed_down) == (5.0, 2.0, 1.0)
    assert v.max_tilt == pytest.approx(math.radians(30))
    assert v.max_yaw_rate == pytest.approx(math.radians(90))
    assert v.max_body_rate == pytest.approx(math.radians(150))
    assert v.thrust_max == pytest.approx(GRAVITY * 0.9 / 0.4)
    with pytest.raises(ValueError, match="MPC_TILTMAX_AIR"):
        VehicleLimits.from_px4_params({"MPC_TILTMAX_AIR": 120.0})


def test_limits_from_quad_params_and_intersection():
    q = VehicleLimits.from_quad_params(PX4_SIH)
    assert q.thrust_max == 20.0 and q.thrust_min == 0.0
    assert q.max_body_rate == pytest.approx(6 * math.pi)
    assert q.max_tilt == pytest.approx(math.acos(GRAVITY / 20.0))
    both = q.intersect(VehicleLimits.from_px4_params({}))
    assert both.thrust_max == pytest.approx(19.62) and both.max_body_rate == pytest.approx(math.radians(220))
    assert both.max_speed_xy == 12.0


def test_flatness_quantities_of_known_states():
    theta = math.radians(20)
    r = np.zeros((3, 14))
    r[1, 6] = GRAVITY * math.tan(theta)  # level acceleration at tilt theta
    r[2, 8] = 2.0  # climbing acceleration
    r[2, 9] = 3.0  # with a horizontal jerk: body rate 3 / c
    r[2, 13] = -0.5
    q = flatness_quantities(r)
    np.testing.assert_allclose(q.thrust, [GRAVITY, GRAVITY / math.cos(theta), GRAVITY + 2])
    np.testing.assert_allclose(q.tilt, [0.0, theta, 0.0], atol=1e-12)
    np.testing.assert_allclose(q.body_rate, [0.0, 0.0, 3.0 / (GRAVITY + 2)])
    np.testing.assert_allclose(q.yaw_rate, [0, 0, 0.5])


def test_a_gentle_plan_passes(gentle):
    rep = check(gentle, ROOMY)
    assert rep.ok and rep.first_violation() is None and not rep.joins
    s = rep.segments[0]
    assert s.name == "mission[0]" and 0 < s.peak_speed_xy < 1.0 and 0 < s.peak_tilt_deg < 15


@pytest.mark.parametrize(
    "field,value,quantity",
    [
        ("max_speed_xy", 0.2, "horizontal speed"),
        ("max_speed_up", 0.05, "climb speed"),
        ("max_speed_down", 0.05, "descent speed"),
        ("max_accel", 0.3, "acceleration"),
        ("max_tilt", math.radians(1.0), "tilt"),
        ("max_body_rate", math.radians(5.0), "body rate"),
        ("max_yaw_rate", 0.1, "yaw rate"),
        ("max_yaw_accel", 0.05, "yaw acceleration"),
        ("thrust_max", 9.9, "thrust"),
    ],
)
def test_a_plan_over_a_limit_is_refused_and_the_limit_named(gentle, field, value, quantity):
    lim = VehicleLimits(
        **{
            **{
                f: getattr(ROOMY, f)
                for f in (
                    "max_speed_xy",
                    "max_speed_up",
                    "max_speed_down",
                    "max_accel",
                    "max_tilt",
                    "max_body_rate",
                    "max_yaw_rate",
                    "max_yaw_accel",
                    "thrust_min",
                    "thrust_max",
                )
            },
            field: value,
        }
    )
    rep = check(gentle, lim)
    assert not rep.ok
    v = [x for x in rep.violations if x.quantity == quantity]
    assert len(v) == 1, rep.violations
    v = v[0]
    assert v.segment == "mission[0]" and 0.0 <= v.t <= 3.0 and v.value > v.limit
    shown = math.degrees(value) if field in ("max_tilt", "max_body_rate", "max_yaw_rate", "max_yaw_accel") else value
    assert v.limit == pytest.approx(shown)
    line = v.reason()
    assert "\n" not in line and line.startswith("mission[0] at t=") and quantity in line
    assert f"{shown:.3g}" in line
    # the sampled-reference test (groundstation trust) reads the same limits
    seg = gentle.segments[0]
    r = gentle.evaluate(np.arange(seg.t0, seg.t1, 0.01))
    assert within_limits(r, ROOMY) and not within_limits(r, lim)


def test_thrust_below_minimum_is_refused(gentle):
    lim = VehicleLimits(**{**ROOMY.__dict__, "thrust_min": 9.8})
    rep = check(gentle, lim)
    assert any(v.quantity == "thrust min" and v.value < 9.8 for v in rep.violations)
    assert "below the limit" in [v for v in rep.violations if v.quantity == "thrust min"][0].reason()


def test_geofence_is_checked_per_segment(gentle):
    # the gentle figure reaches x = 0.4 m: a 0.3 m cylinder is too small, a 1 m one is fine
    small = Geofence(shape="cylinder", max_radius=0.3, z_min=-1.0, z_max=1.0, z_ground=-1.5)
    big = Geofence(shape="cylinder", max_radius=1.0, z_min=-1.0, z_max=1.0, z_ground=-1.5)
    assert check(gentle, ROOMY.with_geofence(big)).ok
    rep = check(gentle, ROOMY.with_geofence(small))
    assert not rep.ok and "geofence horizontal excess" in rep.first_violation()
    low = Geofence(shape="box", x_min=-1, x_max=1, y_min=-1, y_max=1, z_min=-1.0, z_max=0.05, z_ground=-1.5)
    assert "above z_max" in check(gentle, ROOMY.with_geofence(low)).first_violation()


def test_the_polynomial_baseline_fails_continuity():
    w = _windows([[0.2, 0.2, 0.1, 0.2]])
    rep = check(plan_polynomial(w), ROOMY)
    assert not rep.ok
    jumps = [v for v in rep.violations if v.quantity == "velocity jump"]
    assert len(jumps) >= 3  # at the interior waypoints 0.75, 1.5, 2.25 s
    assert {round(v.t, 2) for v in jumps} >= {0.75, 1.5, 2.25}
    assert "plan must be continuous" in jumps[0].reason()
    # while the minimum-jerk plan through the same waypoints has none
    assert not [v for v in check(plan_min_jerk(w), ROOMY).violations if "jump" in v.quantity]


def test_a_jump_between_segments_is_found():
    a = rest_to_rest_segment("a", 0.0, [0, 0, 0], 0.0, [0, 0, 1], 0.0, 2.0)
    b = rest_to_rest_segment("b", 2.0, [0, 0, 1.2], 0.0, [0, 0, 0], 0.0, 2.0)  # 0.2 m gap
    rep = check(Plan.from_segments([a, b], DIAG), ROOMY)
    assert [v.quantity for v in rep.joins] == ["position jump"]
    assert rep.joins[0].segment == "a->b" and rep.joins[0].value == pytest.approx(0.2)
    assert rep.first_violation().startswith("a->b at t=2.00 s: position jump 0.2 m")


# --------------------------------------------------------------------------------------------
# Missions
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", READY, ids=lambda p: p.stem)
def test_every_ready_mission_plans_and_passes(path):
    m = load_mission(path)
    plan, rep = plan_mission(m)
    assert rep.ok, rep.first_violation()
    require_feasible(m, rep)  # no exception
    n = len(m.trajectory.windows)
    assert plan.names == ("takeoff",) + tuple(f"mission[{k}]" for k in range(n)) + ("land",)
    h = m.frame.takeoff_height_m
    # The take-off starts TakeoffRamp.trigger_m above the ground point (PX4's take-off trigger).
    np.testing.assert_allclose(plan.setpoint(0.0)[0:3], [0, 0, -h + TakeoffRamp().trigger_m], atol=1e-12)
    np.testing.assert_allclose(plan.setpoint(plan.t_end)[2], -h, atol=1e-12)
    # the mission windows start after the take-off and its hover, and last N dt each
    m0 = plan.segment("mission[0]")
    assert m0.t0 >= m.timing.hover_before_s + 2.0
    for k in range(n):
        s = plan.segment(f"mission[{k}]")
        assert s.t1 - s.t0 == pytest.approx(m.trajectory.window_duration_s)
    # the waypoints are met on the plan's clock
    w = m.trajectory.windows[-1][1]
    r = plan.setpoint(m0.t0 + w.t)
    np.testing.assert_allclose(r[0:3], [w.x, w.y, w.z], atol=1e-9)
    assert math.degrees(r[12]) == pytest.approx(w.yaw_deg, abs=1e-6)
    assert plan.duration < 40.0
    assert not rep.joins


def test_an_aggressive_mission_is_refused_with_the_reason(tmp_path):
    data = yaml.safe_load((ROOT / "flight_configs" / "default.yaml").read_text())
    data["trajectory"]["lissajous"]["amplitudes"] = {"x_m": 1.2, "y_m": 1.0, "z_m": 0.3, "yaw_deg": 30.0}
    # Minimum jerk: the dynamics-aware default refuses this figure earlier, as outside its
    # penalty's training domain (tests/test_trust.py), and this test is about the limits.
    flown_minimum_jerk(data)
    f = tmp_path / "aggressive.yaml"
    f.write_text(yaml.safe_dump(data))
    m = load_mission(f)
    plan, rep = plan_mission(m)
    assert not rep.ok
    with pytest.raises(InfeasiblePlan) as ei:
        require_feasible(m, rep)
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith(f"{f}: plan infeasible: mission[0] at t=")
    assert "exceeds the limit" in msg


def test_mission_limits_are_the_tightest_of_mission_vehicle_and_px4():
    m = load_mission(ROOT / "flight_configs" / "default.yaml")
    lim = mission_limits(m)
    assert lim.max_speed_xy == 3.0  # the mission's
    assert lim.thrust_max == pytest.approx(19.62)  # PX4's THR_MAX / THR_HOVER
    assert lim.max_body_rate == pytest.approx(math.radians(180))  # the mission's (PX4: 220)
    g = lim.geofence
    assert (g.z_ground, g.z_min, g.z_max) == (-1.5, -1.0, 1.5) and g.max_radius == 3.0


def test_start_off_the_origin_and_the_frame(tmp_path):
    m = load_mission(ROOT / "flight_configs" / "hover_box.yaml")
    plan, rep = plan_mission(m, start=[0.3, -0.2, -1.2], start_yaw=0.5)
    assert rep.ok
    np.testing.assert_allclose(plan.setpoint(0.0)[0:3], [0.3, -0.2, -1.2 + TakeoffRamp().trigger_m])
    assert plan.setpoint(0.0)[12] == pytest.approx(0.5)
    # mission frame: keep the heading at the start; origin lifted by the take-off height
    fr = mission_frame(m, takeoff_position_enu=[10.0, 5.0, 0.1], takeoff_yaw=math.pi / 2)
    assert fr == MissionFrame(origin=(10.0, 5.0, 1.3), heading=math.pi / 2)
    r = np.zeros(14)
    r[0:3] = [1.0, 0.0, 0.0]
    r[3:6] = [0.5, 0.0, 0.0]
    r[12] = 0.25
    loc = fr.reference_to_local(r)
    np.testing.assert_allclose(loc[0:3], [10.0, 6.0, 1.3], atol=1e-12)  # mission x is north
    np.testing.assert_allclose(loc[3:6], [0.0, 0.5, 0.0], atol=1e-12)
    assert loc[12] == pytest.approx(0.25 + math.pi / 2)
    np.testing.assert_allclose(fr.position_to_mission(loc[0:3]), [1.0, 0.0, 0.0], atol=1e-12)
    # an explicit origin and heading ignore where the vehicle stands
    data = yaml.safe_load((ROOT / "flight_configs" / "hover_box.yaml").read_text())
    data["frame"] = {"origin": {"x_m": 1.0, "y_m": 2.0, "z_m": 0.0}, "takeoff_height_m": 1.0, "heading_deg": 180.0}
    m2 = parse_mission(copy.deepcopy(data), "x")
    fr2 = mission_frame(m2, takeoff_position_enu=[9.0, 9.0, 0.0], takeoff_yaw=0.3)
    assert fr2.origin == (1.0, 2.0, 1.0) and fr2.heading == pytest.approx(math.pi)


def test_a_window_planner_plugs_in_and_the_polynomial_one_is_refused():
    m = load_mission(ROOT / "flight_configs" / "default.yaml")
    calls = []

    def polynomial_windows(mission, windows):
        calls.append(len(windows))
        return plan_polynomial(windows)

    plan, rep = plan_mission(m, window_planner=polynomial_windows)
    assert calls == [2]
    assert plan.segment("mission[0]").method == "polynomial"
    assert not rep.ok
    assert "jump" in rep.first_violation()
    # the take-off ends at rest but the polynomial window starts moving: a velocity jump there
    assert any(v.segment == "takeoff->mission[0]" and v.quantity == "velocity jump" for v in rep.joins)
    with pytest.raises(Exception, match="not a Plan"):
        plan_mission(m, window_planner=lambda mission, w: 42)


def test_ground_under_the_vehicle_is_known_to_a_few_centimetres():
    m = load_mission(ROOT / "flight_configs" / "hover_box.yaml")
    h = m.frame.takeoff_height_m
    _, rep = plan_mission(m, start=[0.0, 0.0, -h - 0.05])  # estimator says 5 cm below ground
    assert rep.ok, rep.first_violation()
    _, rep = plan_mission(m, start=[0.0, 0.0, -h - 0.3])  # 30 cm below: not the ground
    assert not rep.ok and "below z" in rep.first_violation()
    _, rep = plan_mission(m, start=[5.0, 0.0, -h])  # outside the fence
    assert not rep.ok and rep.first_violation().startswith("takeoff at t=0.00 s: geofence")
