"""End to end: the ground station as a separate process (``python -m groundstation``) flying sim_link
(another process) over loopback UDP on ephemeral ports. The vehicle's own counters (its JSON stats
file) are the witness of what reached it."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from groundstation.flight.rehearsal import SimLinkProcess
from groundstation.postflight.flight_log import load_flight

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO / "flight_configs" / "default.yaml"
pytestmark = pytest.mark.slow


class GS:
    """A ground-station process whose output lines are collected as they come."""

    def __init__(self, *args: str, cwd: Path):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "groundstation", *args],
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        self.lines: list[str] = []
        self._cv = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()

    def wait_line(self, pattern: str, timeout: float) -> str:
        rx = re.compile(pattern)
        t_end = time.monotonic() + timeout
        with self._cv:
            i = 0
            while True:
                while i < len(self.lines):
                    if rx.search(self.lines[i]):
                        return self.lines[i]
                    i += 1
                left = t_end - time.monotonic()
                if left <= 0 or self.proc.poll() is not None and i >= len(self.lines):
                    raise AssertionError(f"no line matching {pattern!r}; output:\n" + "\n".join(self.lines[-40:]))
                self._cv.wait(min(left, 0.2))

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()

    def output(self) -> str:
        time.sleep(0.1)
        return "\n".join(self.lines)

    def log_folder(self) -> Path:
        line = self.wait_line(r"^log folder: ", 5)
        return Path(line.split(": ", 1)[1])


def _mission(tmp_path: Path, **replace: str) -> Path:
    """The default mission logging into tmp_path, with a looser odometry bound (1 s instead of
    0.3 s): sim_link shares two cores with everything else on a test machine and was seen to
    stall 0.3-0.46 s under a load of 10, which the 0.3 s watchdog rightly calls stale odometry
    (abort, exit 6). These tests are about the state machine's other paths; the default mission
    itself is flown unchanged by ``test_rehearse_default_mission_from_ground_to_ground``."""
    text = DEFAULT.read_text().replace("odometry_max_age_s: 0.3", "odometry_max_age_s: 1.0")
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    text = text.replace("root: logs", f"root: {tmp_path / 'logs'}")
    p = tmp_path / "mission.yaml"
    p.write_text(text)
    return p


def _disarmed_on_ground(stats: dict) -> bool:
    """The vehicle's last arming event is a disarm by landing (PX4's auto-disarm on the ground)."""
    ev = stats["arm_events"]
    return bool(ev) and ev[0][1] is True and ev[-1][1] is False and ev[-1][2] == "landing"


# ---------------------------------------------------------------------------------------------
def test_rehearse_default_mission_from_ground_to_ground(tmp_path):
    gs = GS("rehearse", str(DEFAULT), "--log-root", str(tmp_path / "logs"), cwd=REPO)
    rc = gs.wait(180)
    out = gs.output()
    assert rc == 0, out
    for phase in (
        "connect",
        "check",
        "plan",
        "pin_params",
        "prestream",
        "arm",
        "offboard",
        "takeoff",
        "mission",
        "land",
        "landing",
        "done",
    ):
        assert re.search(rf"^\[\s*{phase}\]", out, re.M), f"phase {phase} not shown:\n{out}"
    folder = gs.log_folder()
    for name in ("flight.mcap", "flight.rrd", "mission.yaml", "summary.json", "vehicle_stats.json"):
        assert (folder / name).is_file(), name
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["exit_status"] == 0
    stats = json.loads((folder / "vehicle_stats.json").read_text())
    assert _disarmed_on_ground(stats)
    assert stats["failsafes"] == []
    modes = [m["to_mode"] for m in stats["mode_transitions"]]
    assert modes[:2] == ["OFFBOARD", "AUTO.LAND"]
    # The failsafe the mission pins reached the vehicle (COM_OBL_RC_ACT = 4 Land), and the vehicle's
    # own values (0, 2) were put back after the disarm.
    sets = {}
    for _, n, v in stats["params_set"]:
        sets.setdefault(n, []).append(v)
    assert sets.get("COM_OBL_RC_ACT") == [4, 0] and sets.get("NAV_RCL_ACT") == [3, 2]
    assert summary["params_restored"]["restored"] == ["COM_OBL_RC_ACT=0", "NAV_RCL_ACT=2"]
    # The take-off was planned from PX4's spool-up and climb-rate ramp, which sim_link flies as PX4
    # does: the vehicle stays within 1 m of the reference's height (a climb from the start, the old
    # plan, left it 1.4 m behind here and on PX4 SITL).
    assert re.search(r"take-off: hold \d+\.\d+ s .*modelled lift-off", out), out
    fl = load_flight(folder)
    t_up = next(t for t, _, to in fl.transitions() if to == "takeoff")
    t_mission = next(t for t, _, to in fl.transitions() if to == "mission")
    od, sp = fl.odometry, fl.setpoints
    during = (od.t_rx >= t_up) & (od.t_rx <= t_mission)
    z_ref = np.interp(od.t_rx[during], sp.t, sp.r[:, 2])
    assert during.sum() > 100 and float(np.max(np.abs(z_ref - od.p[during, 2]))) < 1.0


def test_invalid_or_infeasible_mission_changes_nothing_on_the_vehicle(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(DEFAULT.read_text().replace("rate_hz: 100", "rate_hz: fast"))
    # PX4's own horizontal speed limit below the plan's peak (1.23 m/s): refused before flight.
    with SimLinkProcess(tmp_path / "sim", extra_args=["--param", "MPC_XY_VEL_MAX=0.5"]) as sim:
        url = sim.release_gcs_port()
        gs = GS("fly", str(bad), "--url", url, "--yes", cwd=REPO)
        assert gs.wait(60) == 3, gs.output()
        assert "rate_hz" in gs.output()
        feasible = _mission(tmp_path)
        gs = GS("fly", str(feasible), "--url", url, "--yes", cwd=REPO)
        rc = gs.wait(90)
        out = gs.output()
        assert rc == 4, out
        assert "MPC_XY_VEL_MAX" in out or "speed" in out
        time.sleep(1.2)  # one more stats period
        stats = sim.stats()
    assert stats["state_changing_total"] == 0, stats["state_changing"]
    # It did talk to the vehicle: heartbeats, parameter reads, information requests.
    assert stats["read_only"].get("PARAM_REQUEST_READ", 0) >= 10
    assert stats["arm_events"] == [] and stats["params_set"] == []


def test_a_vehicle_of_another_identity_is_not_flown(tmp_path):
    """The mission flies system 1 (link.target_sysid); the only vehicle on the link is system 2.
    The ground station never takes it for its own: exit 5, the other system named, and the
    vehicle's own counters show that nothing reached it that could change its state."""
    with SimLinkProcess(tmp_path / "sim", sysid=2) as sim:
        url = sim.release_gcs_port()
        gs = GS("fly", str(_mission(tmp_path)), "--url", url, "--yes", cwd=REPO)
        rc = gs.wait(90)
        out = gs.output()
        time.sleep(1.2)  # one more stats period
        stats = sim.stats()
    assert rc == 5, out
    assert "heard only system 2" in out and "target_sysid" in out, out
    assert stats["state_changing_total"] == 0 and stats["arm_events"] == [] and stats["params_set"] == []


def test_arm_at_boot_time_holds_until_the_vehicle_clock_and_refuses_a_passed_one(tmp_path):
    """``fly --arm-at-boot-s`` (paired PX4 SITL flights: SIH's noise repeats with its boot clock).
    A boot time the vehicle has passed: exit 2 before anything that changes the vehicle is sent
    (its own counters are the witness). A coming one: the ground station holds, then flies, and
    the vehicle records its arming at or after that boot time."""
    mission = _mission(tmp_path, **{"planner: dynamics_aware": "planner: min_jerk"})
    with SimLinkProcess(tmp_path / "sim_past") as sim:
        url = sim.release_gcs_port()
        time.sleep(1.0)
        gs = GS("fly", str(mission), "--url", url, "--yes", "--arm-at-boot-s", "0.5", cwd=REPO)
        rc = gs.wait(90)
        out = gs.output()
        time.sleep(1.2)  # one more stats period
        stats = sim.stats()
    assert rc == 2, out
    assert "boot clock already reads" in out, out
    assert stats["state_changing_total"] == 0 and stats["arm_events"] == [] and stats["params_set"] == []

    with SimLinkProcess(tmp_path / "sim_hold") as sim:
        url = sim.release_gcs_port()
        gs = GS("fly", str(mission), "--url", url, "--yes", "--arm-at-boot-s", "25", cwd=REPO)
        rc = gs.wait(240)
        out = gs.output()
        time.sleep(1.2)
        stats = sim.stats()
    assert rc == 0, out
    assert "holding until the vehicle's boot clock reads 25 s" in out, out
    armed = [e for e in stats["arm_events"] if e[1] is True]
    assert armed and armed[0][0] >= 25.0, stats["arm_events"]


def test_ctrl_c_mid_flight_holds_then_lands(tmp_path):
    """One Ctrl-C holds, then lands. The operator keeps pressing it (every 0.1 s) until the flight's
    summary is printed: the landing, the logs' close and the rehearsal's tear-down all finish, and
    the exit code is still 130 (ten presses in a row used to end it with -2 and no vehicle files)."""
    gs = GS("rehearse", str(_mission(tmp_path)), "--log-root", str(tmp_path / "logs"), cwd=REPO)
    gs.wait_line(r"^\[\s*takeoff\]", 120)
    gs.wait_line(r"^\s+takeoff\s+t=\s*2\.", 20)  # climbing
    presses = 0
    while gs.proc.poll() is None and not any(line.startswith("log folder: ") for line in list(gs.lines)):
        gs.proc.send_signal(signal.SIGINT)
        presses += 1
        time.sleep(0.1)
    rc = gs.wait(90)
    out = gs.output()
    assert rc == 130 and presses > 20, (presses, out)
    summary = json.loads((gs.log_folder() / "summary.json").read_text())
    assert summary["exit_status"] == 130 and summary["reason"] == "Ctrl-C #1"
    assert re.search(r"^\[\s*abort_hold\]", out, re.M) and re.search(r"^\[\s*abort_land\]", out, re.M)
    assert re.search(r"^\[\s*done\] landed and disarmed", out, re.M), out
    stats = json.loads((gs.log_folder() / "vehicle_stats.json").read_text())
    assert _disarmed_on_ground(stats)
    modes = [m["to_mode"] for m in stats["mode_transitions"]]
    assert modes[:3] == ["OFFBOARD", "AUTO.LOITER", "AUTO.LAND"]
    assert stats["failsafes"] == []


def test_takeoff_point_is_read_again_at_arming(tmp_path):
    """The estimate jumps 0.3 m east on the ground after the plan was made (PX4's estimate wanders
    there): the frame is read again at arming, the reset is reported and does not abort, and the
    vehicle takes off from where it now is."""
    # The reset is classified from two odometry samples, each with sim_link's telemetry noise
    # (0.01 m per axis): at the default limit (0.25 m, 0.262 m with the allowance for
    # acceleration over the samples' 0.04 s) a 0.3 m jump cleared it by 2.7 sigma, and a
    # fresh-clone run once measured 0.258 m. At 0.17 m it clears by 8 sigma, and the in-flight
    # heading realignment (position jumps of 0.02-0.05 m measured) stays as far below.
    mission = _mission(
        tmp_path, **{"  odometry_max_age_s: 1.0": "  odometry_max_age_s: 1.0\n  reset_position_jump_m: 0.17"}
    )
    # EKF2's counters and bias as PX4's, without its ground wander (0.04 m in x and y, 0.09 m in z,
    # over seconds): it would move the frame between planning and arming by as much as the
    # tolerance below (a fresh-clone run measured 0.363 m). The jump is what is measured here.
    still = tmp_path / "still.yaml"
    still.write_text("estimator: {ground_xy_std_m: 0.0, ground_z_std_m: 0.0}\n")
    with SimLinkProcess(tmp_path / "sim", vehicle_config=str(still)) as sim:
        url = sim.release_gcs_port()
        gs = GS("fly", str(mission), "--url", url, "--yes", cwd=REPO)
        gs.wait_line(r"^\[\s*prestream\]", 120)  # planned; arming comes after 1.5 s of setpoints
        assert sim.position_reset(0.3, 0.0, 0.0) == "ok"
        rc = gs.wait(150)
        out = gs.output()
    assert rc == 0, out
    # 0.3 m, give or take the telemetry's noise: sigma 0.01 m per axis in each of the two samples,
    # so sigma 0.014 m per axis of their difference; 4 sigma is 0.057 m (CI once measured 0.333)
    assert re.search(r"take-off point read again at arming: moved 0\.(2[4-9]|3[0-6]) m since planning", out), out
    assert "(on the ground, before the frame was read)" in out
    folder = Path(re.search(r"^log folder: (.+)$", out, re.M).group(1))
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["anchor"]["moved_m"] == pytest.approx(0.3, abs=0.06)
    east = summary["anchor"]["origin_at_arming"][0] - summary["anchor"]["origin_at_plan"][0]
    assert east == pytest.approx(0.3, abs=0.06)
    assert [r["moved"] for r in summary["estimator_resets"]][0] == ["position"]


def test_pilot_mode_switch_ends_the_mission(tmp_path):
    mission = _mission(tmp_path)
    with SimLinkProcess(tmp_path / "sim") as sim:
        url = sim.release_gcs_port()
        gs = GS("fly", str(mission), "--url", url, "--yes", cwd=REPO)
        gs.wait_line(r"^\[\s*takeoff\]", 120)
        gs.wait_line(r"^\s+takeoff\s+t=\s*2\.", 20)
        assert sim.rc_mode("POSCTL") == "ok"
        rc = gs.wait(30)
        out = gs.output()
        time.sleep(2.5)  # the vehicle keeps flying; let the stats catch up
        stats = sim.stats()
    assert rc == 7, out
    assert re.search(r"^\[\s*ended_by_pilot\]", out, re.M), out
    rc_switch = [m for m in stats["mode_transitions"] if m["reason"] == "rc"]
    assert rc_switch and rc_switch[0]["to_mode"] == "POSCTL"
    t_rc = rc_switch[0]["t"]
    # Never asked for OFFBOARD (or any mode) again, and stopped streaming.
    assert [c for c in stats["commands"] if c["command"] == 176 and c["t"] > t_rc] == []
    per_s = stats["setpoints_per_second"]
    assert sum(per_s[int(t_rc) + 2 :]) == 0, per_s
    assert [m["to_mode"] for m in stats["mode_transitions"]][-1] == "POSCTL"


def test_estimator_reset_aborts_holds_and_lands(tmp_path):
    """The heading realignment after take-off is flown through; a real position jump aborts. Also
    ``fly`` without --url: the mission's link.url; the report written; the pinned failsafe
    parameters put back on the disarmed vehicle."""
    # The vehicle's estimate jumps 1 m east at sim time 25 s, mid-flight (the flight spans about
    # 10-33 s of sim time; EKF2's heading realignment comes 5.75 s after take-off, before it).
    # Minimum jerk: the reset is timed on sim_link's clock, and the dynamics-aware default's
    # pre-flight (its planning process compiles: 13 s with a cold cache on a busy machine) moved
    # the take-off past it.
    with SimLinkProcess(tmp_path / "sim", extra_args=["--position-reset", "25:1.0,0,0"]) as sim:
        url = sim.release_gcs_port()
        mission = _mission(
            tmp_path,
            **{
                "url: udp://127.0.0.1:14640": f"url: {url}",
                "planner: dynamics_aware": "planner: min_jerk",
                "checkpoint: shipped": "checkpoint: null",
            },
        )
        gs = GS("fly", str(mission), "--yes", cwd=REPO)
        rc = gs.wait(150)
        out = gs.output()
        time.sleep(1.2)
        stats = sim.stats()
    assert rc == 6, out
    assert f"link: {url} (the mission's link.url)" in out
    assert re.search(r"^\s+estimator reset \(ODOMETRY reset_counter 13 -> 14\): heading;", out, re.M), out
    assert len(stats["heading_resets"]) == 1
    assert re.search(r"^\[\s*abort_hold\] estimator reset \(ODOMETRY reset_counter 14 -> 15\): position", out, re.M), (
        out
    )
    assert re.search(r"^\[\s*done\] landed and disarmed", out, re.M), out
    assert stats["position_resets"] == 1
    folder = Path(re.search(r"^log folder: (.+)$", out, re.M).group(1))
    assert (folder / "report.md").exists() and "13 -> 14" in (folder / "report.md").read_text()
    summary = json.loads((folder / "summary.json").read_text())
    assert [r["moved"] for r in summary["estimator_resets"]] == [["heading"], ["position"]]
    # Every parameter PIN set was set back to the vehicle's own value, after the disarm.
    sets = stats["params_set"]
    pinned = summary["params_restored"]["restored"]
    assert pinned and summary["params_restored"]["failed"] == []
    assert "failsafe parameters restored" in out
    disarm_t = stats["arm_events"][-1][0]
    for item in pinned:
        name, value = item.split("=")
        first = next(v for t, n, v in sets if n == name)
        last_t, last_v = [(t, v) for t, n, v in sets if n == name][-1]
        assert last_t >= disarm_t and last_v == pytest.approx(float(value)) and first != last_v
    assert _disarmed_on_ground(stats)
    modes = [m["to_mode"] for m in stats["mode_transitions"]]
    assert modes[:3] == ["OFFBOARD", "AUTO.LOITER", "AUTO.LAND"]


# ---------------------------------------------------------------------------------------------
# The watchdogs on real MAVLink messages (VehicleState fed by the vehicle's own encodings)
# ---------------------------------------------------------------------------------------------
def _state_with(msgs_at):
    from groundstation import wire
    from groundstation.vehicle.state import VehicleState

    st = VehicleState()
    codec = wire.make_codec(1, 1)
    rx = wire.make_codec(217, 190)
    for t, m in msgs_at:
        for back in wire.parse_datagram(rx, m.pack(codec)):
            st.apply(back, t)
    return st, codec


def _odometry(codec, p_ned=(0.0, 0.0, -1.5), reset=0, time_usec=1000):
    return codec.odometry_encode(
        time_usec,
        1,
        1,
        *p_ned,
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        [float("nan")] * 21,
        [float("nan")] * 21,
        reset,
        0,
        100,
    )


def test_watchdogs_trip_on_loss_staleness_reset_fence_and_mode():
    from groundstation import wire
    from groundstation.flight.mission_config import load_mission
    from groundstation.flight.planning import mission_frame
    from groundstation.flight.safety import SafetyLimits, SafetyMonitor

    codec = wire.make_codec(1, 1)
    hb = codec.heartbeat_encode(2, 12, 0x91, wire.PX4Mode.OFFBOARD.custom_mode, 4)
    st, _ = _state_with([(100.0, hb), (100.0, _odometry(codec, reset=3))])
    m = load_mission(DEFAULT)
    frame = mission_frame(m, [0.0, 0.0, 0.0], 0.0)
    trips = []

    def to_mission(p):
        q = frame.position_to_mission(p)
        return q, float(q[2]) + m.frame.takeoff_height_m

    mon = SafetyMonitor(st, SafetyLimits(3.0, 0.3), fence=m.geofence, to_mission=to_mission, on_trip=trips.append)
    mon.watch_link = mon.watch_fence = True
    mon.resets_seen = 0  # the state's count of resets at the check
    mon.expected_modes = frozenset({wire.PX4Mode.OFFBOARD.custom_mode})
    assert mon.evaluate(100.1) is None
    # PX4's heartbeat comes every 1.02-1.35 s: one late beat is no loss...
    st.odometry = None
    st2, _ = _state_with([(100.0, hb), (101.2, _odometry(codec, reset=3))])
    mon.state = st2
    assert mon.evaluate(101.35) is None
    # ...3 s without one is.
    assert mon.evaluate(103.1).kind == "heartbeat_lost"
    # Stale odometry (older than 0.3 s) while the heartbeat is fresh.
    st3, _ = _state_with([(104.0, hb), (103.5, _odometry(codec, reset=3))])
    mon.state = st3
    assert mon.evaluate(104.0).kind == "odometry_stale"
    # An estimator reset that moved the position 1 m north between two samples 32 ms apart.
    st4, _ = _state_with(
        [
            (105.0, hb),
            (104.97, _odometry(codec, reset=3, time_usec=1_000_000)),
            (105.0, _odometry(codec, p_ned=(1.0, 0.0, -1.5), reset=4, time_usec=1_032_000)),
        ]
    )
    mon.state = st4
    mon.resets_seen = 0
    trip = mon.evaluate(105.0)
    assert trip.kind == "estimator_reset" and "position jump 1.000 m" in trip.reason
    # The vehicle 3.5 m north of the origin: outside the 3 m cylinder.
    st5, _ = _state_with([(106.0, hb), (106.0, _odometry(codec, p_ned=(3.5, 0.0, -1.5), reset=3))])
    mon.state = st5
    assert mon.evaluate(106.0).kind == "fence_vehicle"
    # A setpoint below the fence's minimum height inside a mission window (not during take-off).
    st6, _ = _state_with([(107.0, hb), (107.0, _odometry(codec, reset=3))])
    mon.state = st6
    mon.setpoint_probe = lambda: (np.array([0.0, 0.0, 0.3]), True)
    assert mon.evaluate(107.0).kind == "fence_setpoint"
    mon.setpoint_probe = lambda: (np.array([0.0, 0.0, 0.3]), False)
    assert mon.evaluate(107.0) is None
    # Someone else switches the armed vehicle to POSCTL; a disarmed vehicle's fallback mode is not that.
    pos = codec.heartbeat_encode(2, 12, 0xD1, wire.PX4Mode.POSCTL.custom_mode, 4)
    st7, _ = _state_with([(108.0, pos), (108.0, _odometry(codec, reset=3))])
    mon.state = st7
    assert mon.evaluate(108.0).kind == "mode_taken"
    off = codec.heartbeat_encode(2, 12, 0x11, wire.PX4Mode.POSCTL.custom_mode, 3)
    st8, _ = _state_with([(109.0, off), (109.0, _odometry(codec, reset=3))])
    mon.state = st8
    assert mon.evaluate(109.0) is None
