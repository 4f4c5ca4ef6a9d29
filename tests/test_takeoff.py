"""The take-off planned from PX4's take-off handling (planner.takeoff), checked against PX4 itself:
the two recorded PX4 v1.16 SITL flights in ../shared/px4-flights carry SIH's ground truth in their
ULogs, and the model must fly their logged setpoints as the real vehicle did."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from groundstation.flight.mission_config import load_mission
from groundstation.flight.planning import plan_mission
from groundstation.postflight.px4_ulog import UlogError, read_px4_ulog
from planner.plan import PlanError
from planner.takeoff import DISARM_MARGIN_S, TakeoffRamp, plan_climb, simulate_takeoff

REPO = Path(__file__).resolve().parents[1]
FLIGHTS = REPO.parent / "shared" / "px4-flights"
DT = 0.01


def _replay(folder: str, seconds: float = 7.0):
    """The flight's logged setpoints from arming through the model, beside SIH's truth (heights
    above the ground point, m, up), with the estimate's error that PX4's loop saw."""
    log = read_px4_ulog(FLIGHTS / folder / "px4.ulg")
    t_arm = log.first_arming()
    t = t_arm + np.arange(0.0, seconds, DT)
    est0 = log.estimate.at(t_arm)[2]
    z_ref = np.interp(t, log.setpoint.t, log.setpoint.p[:, 2]) - est0
    vz_ref = np.interp(t, log.setpoint.t, np.nan_to_num(log.setpoint.v[:, 2]))
    az_ref = np.interp(t, log.setpoint.t, np.nan_to_num(log.setpoint_acc[:, 2]))
    truth = log.truth.at(t)[:, 2] - log.truth.at(t_arm)[2]
    est = log.estimate.at(t)[:, 2] - est0
    z, _ = simulate_takeoff(TakeoffRamp(), z_ref[:, None], vz_ref[:, None], az_ref[:, None], DT, (est - truth)[:, None])
    return t - t_arm, z[:, 0], truth, z_ref


@pytest.mark.parametrize("folder", ["full_flight", "abort_reset"])
def test_model_takes_off_as_px4_sitl_did(folder):
    t, z, truth, z_ref = _replay(folder)
    lift_model = t[np.argmax(z > 0.05)]
    lift_px4 = t[np.argmax(truth > 0.05)]
    # PX4 left the ground about 3 s after arming although its setpoint climbed from the start.
    assert 2.5 < lift_px4 < 3.8
    assert abs(lift_model - lift_px4) < 0.25, (lift_model, lift_px4)
    assert float(np.sqrt(np.mean((z - truth) ** 2))) < 0.15
    # A vehicle that followed its setpoint (no spool-up, no ramp) would be far from the truth:
    # the test has teeth.
    assert float(np.sqrt(np.mean((z_ref - truth) ** 2))) > 0.5


def test_climb_plan_holds_for_the_ramp_and_halves_the_error():
    ramp = TakeoffRamp()
    cp = plan_climb(ramp, 1.9, 4.75)
    assert cp.hold_s >= ramp.spoolup_s  # nothing climbs before PX4 has spooled up
    assert cp.predicted_max_error_m < 0.5 * cp.no_hold_max_error_m
    assert cp.predicted_liftoff_s <= ramp.disarm_preflight_s - DISARM_MARGIN_S
    assert cp.lifts_off_in_time
    # PX4 set to disarm 4 s after arming: no take-off the model believes in lifts off in time.
    late = plan_climb(TakeoffRamp(disarm_preflight_s=4.0), 1.9, 4.75)
    assert not late.lifts_off_in_time and "COM_DISARM_PRFLT 4 s" in late.late_reason(
        TakeoffRamp(disarm_preflight_s=4.0)
    )
    # A ramp of another length is planned for, not assumed.
    assert plan_climb(TakeoffRamp(ramp_s=1.0), 1.9, 4.75).hold_s < cp.hold_s


def test_plan_takeoff_segment_asks_px4_to_take_off_and_holds():
    m = load_mission(REPO / "flight_configs" / "px4_sitl.yaml")
    plan, report = plan_mission(m)
    assert report.ok
    takeoff = plan.segments[0]
    assert takeoff.name == "takeoff" and takeoff.note.startswith("take-off: hold ")
    h = m.frame.takeoff_height_m
    ramp = TakeoffRamp()
    hold = float(takeoff.note.split("hold ")[1].split(" s")[0])
    # The first setpoint is above the ground point (PX4 starts its ramp only for a setpoint that
    # asks to climb), and the reference holds there until the hold ends.
    r0 = plan.setpoint(0.0)
    assert r0[2] == pytest.approx(-h + ramp.trigger_m)
    assert np.allclose(plan.setpoint(hold - 0.01)[:3], r0[:3]) and np.all(plan.setpoint(hold - 0.01)[3:6] == 0)
    assert plan.setpoint(hold + 0.5)[2] > r0[2] + 1e-3
    assert hold >= ramp.spoolup_s
    with pytest.raises(PlanError, match="take-off: the modelled lift-off .*COM_DISARM_PRFLT 3.5 s"):
        plan_mission(m, takeoff=TakeoffRamp(disarm_preflight_s=3.5))


def test_unreadable_ulog_is_one_clear_error(tmp_path):
    bad = tmp_path / "x.ulg"
    bad.write_bytes(b"not a ulog at all")
    with pytest.raises(UlogError, match="x.ulg"):
        read_px4_ulog(bad)
