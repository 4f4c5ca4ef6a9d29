"""groundstation.flight.mission_config: every ready mission loads; every bad file gets a one-line ConfigError
that names the file, the key and the reason."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import pytest
import yaml

from groundstation.flight.mission_config import (
    ConfigError,
    Mission,
    link_budget,
    load_mission,
    parse_mission,
)

ROOT = Path(__file__).resolve().parents[1]
READY = sorted((ROOT / "flight_configs").glob("*.yaml"))
EXPECTED = {"default", "lissajous_se3", "long_figure", "hover_box", "px4_sitl"}


def test_the_ready_missions_are_there():
    assert EXPECTED <= {p.stem for p in READY}


@pytest.mark.parametrize("path", READY, ids=lambda p: p.stem)
def test_ready_mission_loads_and_round_trips(path, tmp_path):
    m = load_mission(path)
    assert isinstance(m, Mission)
    assert m.name == path.stem
    assert m.trajectory.planner in ("min_jerk", "dynamics_aware")
    assert len(m.trajectory.windows) >= 1
    # windows are contiguous, each window_steps * dt long, and joined end to start
    T = m.trajectory.window_duration_s
    for k, win in enumerate(m.trajectory.windows):
        assert win[0].t == pytest.approx(k * T) and win[-1].t == pytest.approx((k + 1) * T)
        if k:
            prev = m.trajectory.windows[k - 1][-1]
            assert (prev.x, prev.y, prev.z, prev.yaw_deg) == (win[0].x, win[0].y, win[0].z, win[0].yaw_deg)
    # frozen, all the way down: no dicts or lists anywhere in the tree
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.name = "x"  # type: ignore[misc]

    def walk(obj):
        assert not isinstance(obj, (dict, list, set)), type(obj)
        if dataclasses.is_dataclass(obj):
            for f in dataclasses.fields(obj):
                walk(getattr(obj, f.name))
        elif isinstance(obj, tuple):
            for x in obj:
                walk(x)

    walk(m)
    hash(m)  # immutable values only
    # the resolved dump is itself a valid mission file that loads back to the same mission
    out = tmp_path / f"{path.stem}.yaml"
    out.write_text(m.to_yaml())
    again = load_mission(out)
    assert dataclasses.replace(again, source=m.source) == m


def test_px4_sitl_uses_px4_default_offboard_port_and_pins_failsafes():
    m = load_mission(ROOT / "flight_configs" / "px4_sitl.yaml")
    assert (m.link.scheme, m.link.host, m.link.port) == ("udp", "127.0.0.1", 14540)
    assert m.link.target_sysid == 1 and m.link.target_compid == 1
    assert (m.link.gcs_sysid, m.link.gcs_compid) != (255, 190)
    assert dict(m.failsafe.px4_params()) == {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 4, "NAV_RCL_ACT": 3}


def test_default_is_a_short_px4_flight():
    m = load_mission(ROOT / "flight_configs" / "default.yaml")
    assert (m.vehicle.preset, m.vehicle.policy) == ("px4_sih", "px4_cascade")
    assert m.trajectory.lissajous is not None and m.trajectory.window_steps == 300
    assert m.trajectory.dt_s == 0.01
    assert m.timing.prestream_s >= 1.0


def test_uniform_draw_is_seeded(tmp_path):
    base = yaml.safe_load((ROOT / "flight_configs" / "long_figure.yaml").read_text())
    a = parse_mission(base, "a")
    b = parse_mission(copy.deepcopy(base), "b")
    assert a.trajectory.windows == b.trajectory.windows
    base["trajectory"]["lissajous"]["seed"] = 8
    c = parse_mission(base, "c")
    assert c.trajectory.windows != a.trajectory.windows
    # the draws are inside the stated half-widths
    for win in a.trajectory.windows:
        for w in win:
            assert -2 * 0.6 - 1e-9 <= w.x <= 2 * 0.6 + 1e-9 and abs(w.y) <= 0.5 + 1e-9


# --------------------------------------------------------------------------------------------
# The table of bad files
# --------------------------------------------------------------------------------------------
BASE = {
    "name": "t",
    "vehicle": {"preset": "px4_sih", "policy": "px4_cascade"},
    "link": {"url": "udp://127.0.0.1:14999"},
    "trajectory": {
        "planner": "min_jerk",
        "waypoints": [
            {"t": 0.0, "x": 0.0, "y": 0.0, "z": 0.0, "yaw_deg": 0.0},
            {"t": 1.5, "x": 0.5, "y": 0.0, "z": 0.0, "yaw_deg": 0.0},
            {"t": 3.0, "x": 0.0, "y": 0.0, "z": 0.0, "yaw_deg": 0.0},
        ],
    },
    "frame": {"takeoff_height_m": 1.5},
    "geofence": {"shape": "cylinder", "max_radius_m": 2.0, "max_altitude_m": 3.0},
}


def _set(d, path, value):
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d.setdefault(k, {})
    last = keys[-1]
    if value is _DELETE:
        del d[last]
    elif isinstance(d, list):
        d[int(last)] = value
    else:
        d[last] = value


_DELETE = object()

# (id, edits [(path, value)], expected key in the message, expected words of the reason)
BAD = [
    ("unknown_top_key", [("colour", "red")], "colour", "unknown key"),
    ("unknown_nested_key", [("frame.takeoff_height", 1.0)], "frame.takeoff_height", "unknown key"),
    ("missing_required", [("frame.takeoff_height_m", _DELETE)], "frame.takeoff_height_m", "missing required key"),
    ("missing_section", [("geofence", _DELETE)], "geofence", "missing required key"),
    ("wrong_type_number", [("frame.takeoff_height_m", "high")], "frame.takeoff_height_m", "expected a number"),
    ("unit_in_value", [("frame.takeoff_height_m", "1.5 m")], "frame.takeoff_height_m", "unit is in the key name"),
    ("bool_is_not_number", [("stream.rate_hz", True)], "stream.rate_hz", "expected a number"),
    ("yaml_1e2_is_text", [("stream.rate_hz", "1e2")], "stream.rate_hz", "write 1.0e+3"),
    ("unknown_sender", [("stream.sender", "socket")], "stream.sender", "expected one of process, thread"),
    ("wrong_type_int", [("link.target_sysid", 1.5)], "link.target_sysid", "expected an integer"),
    ("wrong_type_bool", [("logging.rerun", "yes")], "logging.rerun", "expected true or false"),
    ("times_not_increasing", [("trajectory.waypoints.2.t", 1.5)], "trajectory.waypoints[2].t", "times must increase"),
    ("time_off_grid", [("trajectory.waypoints.1.t", 1.505)], "trajectory.waypoints[1].t", "multiple of dt_s"),
    ("partial_window", [("trajectory.waypoints.2.t", 2.5)], "trajectory.waypoints[2].t", "whole number of windows"),
    ("waypoint_outside_fence", [("trajectory.waypoints.1.x", 2.5)], "trajectory.waypoints[1]", "outside the geofence"),
    ("waypoint_above_fence", [("trajectory.waypoints.1.z", 2.0)], "trajectory.waypoints[1]", "outside the geofence"),
    (
        "radio_57600_at_100hz",
        [("link.url", "serial:///dev/ttyUSB0?baud=57600")],
        "stream.rate_hz",
        "cannot carry 100 Hz",
    ),
    ("polynomial_planner", [("trajectory.planner", "polynomial")], "trajectory.planner", "not continuous"),
    (
        "unknown_planner",
        [("trajectory.planner", "ilqr")],
        "trajectory.planner",
        "expected one of min_jerk, dynamics_aware",
    ),
    ("negative_takeoff_height", [("frame.takeoff_height_m", -1.0)], "frame.takeoff_height_m", "must be > 0"),
    ("takeoff_above_fence", [("frame.takeoff_height_m", 3.5)], "frame.takeoff_height_m", "above the geofence"),
    ("bad_preset", [("vehicle.preset", "iris")], "vehicle.preset", "expected one of hummingbird, crazyflie, px4_sih"),
    ("bad_policy", [("vehicle.policy", "pid")], "vehicle.policy", "expected one of se3"),
    ("bad_url", [("link.url", "tcp://127.0.0.1:5760")], "link.url", "expected udp://HOST:PORT"),
    ("bad_port", [("link.url", "udp://127.0.0.1:70000")], "link.url", "port must be 1-65535"),
    ("bad_baud", [("link.url", "serial:///dev/ttyUSB0?baud=12345")], "link.url", "not a standard rate"),
    ("qgc_identity", [("link.gcs_sysid", 255)], "link.gcs_sysid", "QGroundControl"),
    ("mavsdk_identity", [("link.gcs_sysid", 245)], "link.gcs_sysid", "MAVSDK"),
    ("prestream_too_short", [("timing.prestream_s", 0.5)], "timing.prestream_s", "must be >= 1"),
    ("negative_yaw_accel", [("limits.max_yaw_accel_deg_s2", -5.0)], "limits.max_yaw_accel_deg_s2", "must be > 0"),
    ("tiny_reset_jump", [("safety.reset_position_jump_m", 0.01)], "safety.reset_position_jump_m", "must be >= 0.05"),
    (
        "heartbeat_timeout_too_short",
        [("safety.heartbeat_timeout_s", 1.0)],
        "safety.heartbeat_timeout_s",
        "must be >= 2",
    ),
    ("failsafe_needs_rc", [("failsafe.offboard_loss_action", "position")], "failsafe.offboard_loss_action", "needs RC"),
    ("failsafe_unknown", [("failsafe.rc_loss_action", "panic")], "failsafe.rc_loss_action", "expected one of"),
    (
        "dynamics_aware_without_checkpoint",
        [("trajectory.planner", "dynamics_aware")],
        "penalty.checkpoint",
        "needs a learned penalty checkpoint",
    ),
    (
        "both_trajectory_kinds",
        [("trajectory.lissajous", {"amplitudes": {"x_m": 0.1, "y_m": 0.1, "z_m": 0.1, "yaw_deg": 0}})],
        "trajectory",
        "exactly one of waypoints, lissajous",
    ),
    ("zero_rho", [("penalty.rho", 0)], "penalty.rho", "must be > 0"),
    (
        "box_without_origin",
        [
            (
                "geofence",
                {"shape": "box", "x_min_m": 0.5, "x_max_m": 2, "y_min_m": -1, "y_max_m": 1, "max_altitude_m": 3},
            )
        ],
        "geofence.x_min_m",
        "must contain the origin",
    ),
    (
        "override_unknown_field",
        [("vehicle.overrides", {"wingspan": 1.0})],
        "vehicle.overrides.wingspan",
        "unknown QuadParams field",
    ),
    (
        "override_invalid_value",
        [("vehicle.overrides", {"c_max": 5.0})],
        "vehicle.overrides.c_max",
        "invalid vehicle parameters",
    ),
    ("bad_name", [("name", "my mission!")], "name", "names the log folder"),
    ("thrust_max_below_g", [("limits.thrust_max_m_s2", 9.0)], "limits.thrust_max_m_s2", "must exceed gravity"),
]


@pytest.mark.parametrize("case", BAD, ids=[c[0] for c in BAD])
def test_bad_config_names_file_key_and_reason(case, tmp_path):
    name, edits, key, reason = case
    data = copy.deepcopy(BASE)
    for path, value in edits:
        _set(data, path, value)
    f = tmp_path / f"{name}.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(ConfigError) as ei:
        load_mission(f)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(f"{f}: {key}: "), msg
    assert reason in msg, msg
    assert ei.value.key == key


def test_base_of_the_table_is_valid(tmp_path):
    # the bad cases fail because of their edit, not because the base is broken
    f = tmp_path / "ok.yaml"
    f.write_text(yaml.safe_dump(BASE))
    m = load_mission(f)
    assert m.stream.rate_hz == 100.0 and m.safety.heartbeat_timeout_s == 3.0
    assert m.stream.sender == "process"  # the default: a sender process of its own
    assert (m.link.gcs_sysid, m.link.gcs_compid) == (217, 190)


def test_yaml_aliases_and_huge_files_are_refused_before_they_cost_anything(tmp_path):
    levels = ['a: &a ["x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    levels += [f"{k}: &{k} [{', '.join(['*' + p] * 9)}]" for p, k in zip("abcdefg", "bcdefgh", strict=True)]
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("\n".join(levels) + "\nname: t\n")  # 9^8 = 43 million items through aliases
    with pytest.raises(
        ConfigError, match=r"bomb\.yaml: line 2, column \d+: invalid YAML: aliases \(\*name\) are not allowed"
    ):
        load_mission(bomb)
    huge = tmp_path / "huge.yaml"
    huge.write_bytes(b"name: t\nk: " + b"a" * (2 << 20))
    with pytest.raises(ConfigError, match=r"huge\.yaml: \d+ bytes: not a mission file"):
        load_mission(huge)


def test_duplicate_key_invalid_yaml_missing_and_empty_file(tmp_path):
    f = tmp_path / "dup.yaml"
    f.write_text("name: a\nname: b\n")
    with pytest.raises(ConfigError, match=r"dup\.yaml: line 2, column 1: invalid YAML: duplicate key"):
        load_mission(f)
    g = tmp_path / "broken.yaml"
    g.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_mission(g)
    with pytest.raises(ConfigError, match="no such file"):
        load_mission(tmp_path / "absent.yaml")
    e = tmp_path / "empty.yaml"
    e.write_text("# nothing\n")
    with pytest.raises(ConfigError, match="the file is empty"):
        load_mission(e)
    lst = tmp_path / "list.yaml"
    lst.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match=r"\(top level\): expected a mapping"):
        load_mission(lst)


def test_link_budget_figures():
    radio = parse_mission(
        {**copy.deepcopy(BASE), "link": {"url": "serial:///dev/ttyUSB0?baud=921600", "sim_link_dialect": "off"}}, "s"
    ).link
    b100 = link_budget(radio, 100.0)
    # 100 Hz x (53 + 12) bytes of setpoints alone
    assert dict(b100.items)["SET_POSITION_TARGET_LOCAL_NED 100 Hz"] == 6500.0
    assert b100.capacity_bytes_s == 921600 / 10 * 0.8 and b100.ok
    slow = dataclasses.replace(radio, baud=57600)
    assert link_budget(slow, 100.0, 30.0).capacity_bytes_s == 4608.0
    assert not link_budget(slow, 100.0, 6.7).ok
    # a 57600 radio does carry a 25 Hz stream with ODOMETRY at 6.7 Hz, not with PX4's 30 Hz
    assert link_budget(slow, 25.0, 6.7).ok and not link_budget(slow, 25.0, 30.0).ok
    ok = parse_mission(
        {
            **copy.deepcopy(BASE),
            "stream": {"rate_hz": 25},
            "link": {"url": "serial:///dev/ttyUSB0?baud=57600", "sim_link_dialect": "off"},
        },
        "s",
    )
    assert ok.link.baud == 57600
    udp = parse_mission(copy.deepcopy(BASE), "u").link
    assert link_budget(udp, 250.0).ok and link_budget(udp, 250.0).capacity_bytes_s is None


def test_yaml_on_off_for_the_dialect_and_explicit_origin(tmp_path):
    f = tmp_path / "m.yaml"
    data = copy.deepcopy(BASE)
    data["frame"] = {"takeoff_height_m": 1.0, "origin": {"x_m": 2.0, "y_m": -1.0, "z_m": 0.0}, "heading_deg": 90.0}
    f.write_text(yaml.safe_dump(data) + "")
    text = f.read_text().replace("url: udp://127.0.0.1:14999", "url: udp://127.0.0.1:14999\n  sim_link_dialect: off")
    f.write_text(text)
    m = load_mission(f)
    assert m.link.sim_link_dialect == "off"
    assert m.frame.origin == "local" and m.frame.origin_enu_m == (2.0, -1.0, 0.0)
    assert m.frame.heading == "explicit" and m.frame.heading_deg == 90.0


def test_penalty_checkpoint_path_is_relative_to_the_file_or_shipped(tmp_path):
    data = copy.deepcopy(BASE)
    data["penalty"] = {"checkpoint": "ck/quad", "rho": 3.0}
    sub = tmp_path / "sub"
    sub.mkdir()
    f = sub / "m.yaml"
    f.write_text(yaml.safe_dump(data))
    m = load_mission(f)
    assert m.penalty.checkpoint == sub / "ck" / "quad" and m.penalty.rho == 3.0
    data["penalty"] = {"checkpoint": "shipped"}
    data["trajectory"]["planner"] = "dynamics_aware"
    f.write_text(yaml.safe_dump(data))
    m = load_mission(f)
    assert m.penalty.shipped and m.penalty.checkpoint is None
    assert m.trajectory.planner == "dynamics_aware"
    assert load_mission(_dump(tmp_path, m)).penalty.shipped


def _dump(tmp_path, m):
    out = tmp_path / "dump.yaml"
    out.write_text(m.to_yaml())
    return out
