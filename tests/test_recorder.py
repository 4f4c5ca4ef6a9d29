"""Flight recorder: a synthetic 10 s flight at PX4's telemetry rates through the real Recorder, read
back with mcap's own reader (JSON) and mcap-protobuf-support (Foxglove channels).

``px4_flight`` (also used by test_rrd.py, test_mcap_recovery.py's child process and
bench/recorder_micro.py) builds real MAVLink messages with the project's codec, packs them and
parses them back, so the recorder sees exactly what the link hands it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from groundstation import wire
from groundstation.recording.log_folder import read_json
from groundstation.recording.mcap_file import McapFileError, read_messages, read_summary
from groundstation.recording.recorder import Recorder, RecorderConfig

# PX4 v1.16 default rates on the offboard link (px4-facts.md), about 340 messages/s in all.
PX4_RATES = {
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "HIGHRES_IMU": 50.0,
    "GLOBAL_POSITION_INT": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "ODOMETRY": 30.0,
    "TIMESYNC": 10.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "VFR_HUD": 4.0,
    "HEARTBEAT": 1.0,
    "SYSTEM_TIME": 1.0,
    "ESTIMATOR_STATUS": 1.0,
    "BATTERY_STATUS": 0.5,
}
SETPOINT_RATE = 100.0
BOOT_S = 12.5  # vehicle time since boot at the recorder's t0
OFFBOARD = wire.encode_custom_mode(6)
AUTO_LOITER = wire.encode_custom_mode(4, 3)
AUTO_LAND = wire.encode_custom_mode(4, 6)


@dataclass(frozen=True)
class Waypts:
    t: np.ndarray
    p: np.ndarray
    yaw: np.ndarray


def reference(t: float) -> np.ndarray:
    """A 1 m circle at 2 m height, period 8 s, yaw along the path: the 14-value ENU r_t."""
    w = 2 * math.pi / 8
    c, s = math.cos(w * t), math.sin(w * t)
    r = np.zeros(14)
    r[0:3] = (c, s, 2.0)
    r[3:6] = (-w * s, w * c, 0.0)
    r[6:9] = (-w * w * c, -w * w * s, 0.0)
    r[9:12] = (w**3 * s, -(w**3) * c, 0.0)
    r[12] = wire.wrap_pi(w * t + math.pi / 2)
    r[13] = w
    return r


def flown(t: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The vehicle lags the reference by 0.3 s: (p, v, yaw) ENU."""
    r = reference(t - 0.3)
    return r[0:3], r[3:6], float(r[12])


def _build(d, name: str, **values):
    """A dialect message with every field zero (or empty) except ``values``."""
    cls = getattr(d, f"MAVLink_{name.lower()}_message")
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    args = {}
    for field, ftype in zip(cls.fieldnames, cls.fieldtypes):
        n = lengths.get(field, 0)
        if ftype == "char":
            args[field] = b""
        elif n:
            args[field] = [0.0 if "float" in ftype else 0] * n
        else:
            args[field] = 0.0 if ftype in ("float", "double") else 0
    args.update(values)
    return cls(**args)


def _message(d, name: str, t: float, mode: int, armed: bool):
    tb = BOOT_S + t
    p, v, yaw = flown(t)
    pn, vn = wire.enu_to_ned(p), wire.enu_to_ned(v)
    yaw_ned = float(wire.yaw_enu_to_ned(yaw))
    q_ned = wire.quat_flu_enu_to_frd_ned([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    ms, us = int(round(tb * 1e3)), int(round(tb * 1e6))
    nan = float("nan")
    if name == "ATTITUDE":
        return _build(d, name, time_boot_ms=ms, roll=0.01, pitch=-0.02, yaw=yaw_ned, yawspeed=0.1)
    if name == "ATTITUDE_QUATERNION":
        return _build(
            d, name, time_boot_ms=ms, q1=q_ned[0], q2=q_ned[1], q3=q_ned[2], q4=q_ned[3], repr_offset_q=[0.0] * 4
        )
    if name == "HIGHRES_IMU":
        return _build(d, name, time_usec=us, zacc=-9.81, temperature=25.0)
    if name == "GLOBAL_POSITION_INT":
        return _build(
            d,
            name,
            time_boot_ms=ms,
            lat=473977420,
            lon=85455940,
            alt=int(500e3 + 1e3 * p[2]),
            relative_alt=int(1e3 * p[2]),
            hdg=65535,
        )
    if name == "LOCAL_POSITION_NED":
        return _build(d, name, time_boot_ms=ms, x=pn[0], y=pn[1], z=pn[2], vx=vn[0], vy=vn[1], vz=vn[2])
    if name == "ODOMETRY":
        return _build(
            d,
            name,
            time_usec=us,
            frame_id=1,
            child_frame_id=1,
            x=pn[0],
            y=pn[1],
            z=pn[2],
            q=list(q_ned),
            vx=vn[0],
            vy=vn[1],
            vz=vn[2],
            pose_covariance=[nan] * 21,
            velocity_covariance=[nan] * 21,
            quality=-1,
        )
    if name == "TIMESYNC":
        return _build(d, name, tc1=0, ts1=us * 1000)
    if name == "SYS_STATUS":
        return _build(d, name, voltage_battery=16200, current_battery=-1, battery_remaining=90)
    if name == "EXTENDED_SYS_STATE":
        return _build(d, name, landed_state=2 if armed else 1)
    if name == "VFR_HUD":
        return _build(d, name, alt=float(p[2]), groundspeed=float(np.linalg.norm(v[:2])), throttle=50)
    if name == "HEARTBEAT":
        base = wire.base_mode_for(mode, armed)
        return _build(
            d,
            name,
            type=2,
            autopilot=12,
            base_mode=base,
            custom_mode=mode,
            system_status=4 if armed else 3,
            mavlink_version=3,
        )
    if name == "SYSTEM_TIME":
        return _build(d, name, time_unix_usec=1_797_124_279_000_000 + us, time_boot_ms=ms)
    if name == "ESTIMATOR_STATUS":
        return _build(d, name, time_usec=us, flags=831)
    if name == "BATTERY_STATUS":
        return _build(d, name, voltages=[4050] * 10, current_battery=-1, battery_remaining=90, voltages_ext=[0] * 4)
    raise KeyError(name)


@dataclass
class Flight:
    """A schedule of what the link, streamer and mission would hand the recorder, by time."""

    items: list  # (t, kind, payload) sorted by t; t from the flight start [s]
    counts: dict  # expected MCAP messages per topic


def px4_flight(duration: float, rates: dict = PX4_RATES, setpoint_rate: float = SETPOINT_RATE) -> Flight:
    """``duration`` seconds of a flight: telemetry at ``rates`` (decoded by the real codec), setpoints,
    a plan and two replanned windows, STATUSTEXT/COMMAND_ACK, mode changes and mission events."""
    d = wire.dialect()
    vehicle = wire.make_codec(1, 1)
    gcs = wire.make_codec(42, 191)
    items = []

    def mode_at(t):
        if t < 0.25 * duration:
            return AUTO_LOITER, False
        if t < 0.8 * duration:
            return OFFBOARD, True
        return AUTO_LAND, True

    for name, rate in rates.items():
        n = int(math.floor(duration * rate))
        for k in range(n):
            t = (k + 0.37) / rate  # off the setpoint grid, as real telemetry is
            msg = _message(d, name, t, *mode_at(t))
            items.append((t, "in", msg))
    # STATUSTEXT (with PX4's trailing tab) and COMMAND_ACKs, as PX4 answers a mode switch.
    for t, sev, text in (
        (0.2 * duration, 6, "Armed by external command\t"),
        (0.5 * duration, 4, "Preflight Fail: high accelerometer bias\t"),
    ):
        items.append((t, "in", _build(d, "STATUSTEXT", severity=sev, text=text.encode())))
    for t, result in ((0.24 * duration, 0), (0.241 * duration, 0), (0.79 * duration, 1)):
        items.append(
            (t, "in", _build(d, "COMMAND_ACK", command=176, result=result, target_system=42, target_component=191))
        )
    # Mission side.
    times = np.arange(0.0, duration + 1e-9, 0.05)
    refs = np.stack([reference(t) for t in times])
    wp_t = np.linspace(0.0, duration, 5)
    wps = Waypts(wp_t, np.stack([reference(t)[0:3] for t in wp_t]), np.array([reference(t)[12] for t in wp_t]))
    items.append(
        (
            0.0,
            "plan",
            dict(
                kind="plan",
                name="plan",
                method="min_jerk",
                times=times,
                refs=refs,
                waypoints=wps,
                diagnostics={"iterations": 0, "converged": True, "objective": float("nan")},
            ),
        )
    )
    for k, t in enumerate((0.3 * duration, 0.6 * duration)):
        sel = (times >= t) & (times <= t + 3.0)
        items.append(
            (
                t,
                "plan",
                dict(
                    kind="window",
                    name=f"mission[{k}]",
                    method="dynamics_aware",
                    times=times[sel],
                    refs=refs[sel],
                    waypoints=None,
                    diagnostics={"iterations": 17 + k, "solve_time_s": 0.8},
                ),
            )
        )
    for t, kind, level, message in (
        (0.1 * duration, "transition", "info", "IDLE -> PREFLIGHT"),
        (0.3 * duration, "operator", "info", "operator: start mission"),
        (0.7 * duration, "fault", "error", "odometry gap 0.3 s"),
    ):
        items.append((t, "event", dict(kind=kind, level=level, message=message, source="mission")))
    n_sp = int(math.floor(duration * setpoint_rate))
    for k in range(n_sp):
        t = k / setpoint_rate
        r = reference(t)
        items.append(
            (
                t,
                "setpoint",
                dict(t_plan=t, r=r, ned=wire.setpoint_enu_to_ned(r), seq=k, lateness=2e-4 * (k % 7), type_mask=0),
            )
        )
    items.sort(key=lambda it: it[0])
    # Decode every MAVLink message through the real parser (gives header, sysid, compid).
    decoded = []
    for t, kind, payload in items:
        if kind == "in":
            (msg,) = wire.parse_datagram(gcs, payload.pack(vehicle))
            payload = msg
        decoded.append((t, kind, payload))
    return Flight(decoded, expected_counts(decoded))


def expected_counts(items) -> dict:
    """MCAP messages per topic that feeding ``items`` must produce (the recorder's contract)."""
    counts: dict[str, int] = {}

    def add(topic, n=1):
        counts[topic] = counts.get(topic, 0) + n

    seen_sp = False
    last_mode = None
    for _, kind, payload in items:
        if kind == "in":
            mtype = payload.get_type()
            add(f"/mavlink/in/{mtype}")
            if mtype in ("STATUSTEXT", "COMMAND_ACK"):
                add("/events"), add("/log")
            if mtype == "ODOMETRY":
                add("/vehicle/odometry"), add("/vehicle/pose"), add("/tf")
                if seen_sp:
                    add("/tracking/error")
            if mtype == "HEARTBEAT":
                state = (payload.custom_mode, bool(payload.base_mode & 128))
                if state != last_mode:
                    last_mode = state
                    add("/events"), add("/log")
        elif kind == "setpoint":
            seen_sp = True
            add("/setpoint")
        elif kind == "plan":
            add("/plan")
            add("/plan/path" if payload["kind"] == "plan" else "/plan/window")
        elif kind == "event":
            add("/events"), add("/log")
    add("/events", 2), add("/log", 2)  # "recording started", "recording closed"
    return counts


def feed(rec: Recorder, item, t0: float) -> None:
    """Hand one scheduled item to the recorder as the link / streamer / mission would."""
    t, kind, p = item
    ts = t0 + t
    if kind == "in":
        rec.record_mavlink_in(p, ts)
        if p.get_type() == "ODOMETRY":
            # what groundstation.vehicle.state does with it: convert to ENU once, hand it over
            pe = wire.ned_to_enu([p.x, p.y, p.z])
            ve = wire.ned_to_enu([p.vx, p.vy, p.vz])
            q = wire.quat_frd_ned_to_flu_enu(p.q)
            yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
            rec.record_odometry(ts, p.time_usec * 1e-6, pe, ve, yaw, q_wxyz=q)
    elif kind == "setpoint":
        rec.record_setpoint(
            ts, p["t_plan"], p["r"], p["ned"], seq=p["seq"], lateness=p["lateness"], type_mask=p["type_mask"]
        )
    elif kind == "plan":
        rec.record_plan(
            ts,
            p["times"],
            p["refs"],
            kind=p["kind"],
            name=p["name"],
            method=p["method"],
            waypoints=p["waypoints"],
            diagnostics=p["diagnostics"],
        )
    elif kind == "event":
        rec.record_event(p["kind"], p["message"], level=p["level"], source=p["source"], t=ts)


class StepClock:
    """The caller's monotonic clock, advanced by the test (the recorder takes t from its caller)."""

    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def record_flight(root: Path, duration: float = 10.0, **kw):
    """Run ``px4_flight(duration)`` through a Recorder as fast as possible; returns (flight, rec, summary)."""
    flight = px4_flight(duration)
    clock = StepClock()
    rec = Recorder(
        root,
        "circle test",
        clock=clock,
        mission_yaml="name: circle test\nrate: 100\n",
        checkpoint={"path": "penalty.msgpack", "sha256": "ab" * 32, "rho": 10.0},
        **kw,
    )
    rec.start()
    t0 = rec.t0
    for item in flight.items:
        clock.t = t0 + item[0]
        feed(rec, item, t0)
    clock.t = t0 + duration
    summary = rec.close(exit_status=0, reason="landed", tracking={"E": 1.25, "rms_m": 0.3})
    return flight, rec, summary


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return record_flight(tmp_path_factory.mktemp("logs"))


def _strict_json(data: bytes):
    def no_constant(name):
        raise AssertionError(f"non-standard JSON constant {name} written")

    return json.loads(data, parse_constant=no_constant)


def _but_trail(counts: dict) -> dict:
    """The counts without /vehicle/trail, which the writer sends once per batch (as many as the
    writer's batches, not the records: at least one once there was odometry)."""
    assert counts.get("/vehicle/trail", 0) >= 1
    return {k: v for k, v in counts.items() if k != "/vehicle/trail"}


def test_folder_layout_and_side_files(recorded):
    flight, rec, summary = recorded
    folder = rec.folder.path
    assert folder.parent.name.startswith("logs")
    assert folder.name.endswith("_circle-test") and len(folder.name.split("_")[0]) == 16
    for name in ("flight.mcap", "flight.rrd", "mission.yaml", "checkpoint.json", "version.json", "summary.json"):
        assert (folder / name).is_file(), name
    assert (folder / "mission.yaml").read_text() == "name: circle test\nrate: 100\n"
    assert read_json(folder / "checkpoint.json")["rho"] == 10.0
    version = read_json(folder / "version.json")
    assert version["package"] == "dynaware-groundstation" and "git_commit" in version
    on_disk = read_json(folder / "summary.json")
    assert on_disk == json.loads(json.dumps(summary))
    assert on_disk["exit_status"] == 0 and on_disk["reason"] == "landed"
    assert on_disk["tracking"] == {"E": 1.25, "rms_m": 0.3}
    assert on_disk["dropped_records"] == 0 and on_disk["writer_errors"] == 0
    assert _but_trail(on_disk["mcap_counts"]) == flight.counts
    # the recorder's own tracking figures: the vehicle lags the circle by 0.3 s -> |e| = 2 sin(w*0.3/2)
    lag_err = 2 * math.sin(2 * math.pi / 8 * 0.3 / 2)
    assert on_disk["tracking_recorded"]["rms_position_error_m"] == pytest.approx(lag_err, rel=0.05)


def test_mcap_counts_per_channel(recorded):
    flight, rec, _ = recorded
    counts, metadata = read_summary(rec.folder.mcap)
    assert _but_trail(counts) == flight.counts
    assert counts["/mavlink/in/ATTITUDE"] == 1000 and counts["/mavlink/in/ODOMETRY"] == 300
    assert counts["/setpoint"] == 1000
    meta = metadata["flight"]
    assert float(meta["epoch_start"]) == rec.epoch_start and float(meta["t0_monotonic"]) == rec.t0
    assert meta["mission"] == "circle test"


def test_mcap_messages_decode_with_both_times(recorded):
    flight, rec, _ = recorded
    epoch_ns = int(rec.epoch_start * 1e9)
    last: dict[str, int] = {}
    n = {}
    for m in read_messages(rec.folder.mcap):
        assert m.log_time_ns >= last.get(m.topic, 0), f"{m.topic}: log time went backwards"
        last[m.topic] = m.log_time_ns
        n[m.topic] = n.get(m.topic, 0) + 1
        if isinstance(m.data, dict):
            assert "t" in m.data and "t_vehicle" in m.data, m.topic
            # the body's ground-station time and the MCAP log time are one clock
            assert m.log_time_ns == pytest.approx(epoch_ns + m.data["t"] * 1e9, abs=2000)
    assert _but_trail(n) == flight.counts
    att = list(read_messages(rec.folder.mcap, topics=["/mavlink/in/ATTITUDE"]))
    first = att[0].data
    assert first["t"] == pytest.approx(0.37 / 100)
    assert first["t_vehicle"] == pytest.approx(BOOT_S + 0.37 / 100, abs=1e-3)
    assert first["t_vehicle"] == first["msg"]["time_boot_ms"] / 1e3 and first["sysid"] == 1
    sp = [m.data for m in read_messages(rec.folder.mcap, topics=["/setpoint"])]
    assert [s["seq"] for s in sp] == list(range(1000)) and all(s["t_vehicle"] is None for s in sp)
    r = reference(sp[250]["t_plan"])
    assert sp[250]["p"] == pytest.approx({"x": r[0], "y": r[1], "z": r[2]})
    assert sp[250]["ned"]["z"] == pytest.approx(-2.0) and sp[250]["ned"]["x"] == pytest.approx(r[1])
    odo = [m.data for m in read_messages(rec.folder.mcap, topics=["/vehicle/odometry"])]
    assert odo[0]["t_vehicle"] == pytest.approx(BOOT_S + 0.37 / 30, abs=1e-5)
    p, _, yaw = flown(odo[40]["t"])
    assert odo[40]["p"] == pytest.approx({"x": p[0], "y": p[1], "z": p[2]}, abs=1e-4)
    assert odo[40]["yaw"] == pytest.approx(yaw, abs=1e-4)


def test_no_nan_in_json_and_raw_nan_is_null(recorded):
    _, rec, _ = recorded
    from mcap.reader import make_reader

    with open(rec.folder.mcap, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                _strict_json(message.data)
    odom = next(iter(read_messages(rec.folder.mcap, topics=["/mavlink/in/ODOMETRY"]))).data
    assert odom["msg"]["pose_covariance"] == [None] * 21
    plan = next(iter(read_messages(rec.folder.mcap, topics=["/plan"]))).data
    assert plan["diagnostics"]["objective"] is None and len(plan["waypoints"]) == 5


def _check_foxglove_schema(node, where):
    assert isinstance(node.get("type"), str), f"{where}: type must be one string"
    if node["type"] == "object":
        assert isinstance(node.get("properties"), dict), f"{where}: object without properties"
        for k, v in node["properties"].items():
            _check_foxglove_schema(v, f"{where}.{k}")
    if node["type"] == "array":
        _check_foxglove_schema(node["items"], f"{where}[]")


def test_json_schemas_follow_foxglove_rules(recorded):
    _, rec, _ = recorded
    from mcap.reader import make_reader

    with open(rec.folder.mcap, "rb") as f:
        summary = make_reader(f).get_summary()
    titles = set()
    for schema in summary.schemas.values():
        if schema.encoding == "jsonschema":
            doc = json.loads(schema.data)
            assert doc["title"] == schema.name
            titles.add(doc["title"])
            _check_foxglove_schema(doc, schema.name)
    assert {"Setpoint", "Odometry", "TrackingError", "Plan", "Event", "MAVLink.ATTITUDE"} <= titles
    enc = {c.topic: (c.message_encoding, summary.schemas[c.schema_id].name) for c in summary.channels.values()}
    assert enc["/vehicle/pose"] == ("protobuf", "foxglove.PoseInFrame")
    assert enc["/tf"] == ("protobuf", "foxglove.FrameTransform")
    assert enc["/plan/window"] == ("protobuf", "foxglove.PosesInFrame")
    assert enc["/log"] == ("protobuf", "foxglove.Log")


def test_foxglove_channels_decode_with_protobuf(recorded):
    flight, rec, _ = recorded
    poses = list(read_messages(rec.folder.mcap, topics=["/vehicle/pose"]))
    odo = [m.data for m in read_messages(rec.folder.mcap, topics=["/vehicle/odometry"])]
    assert len(poses) == len(odo) == 300
    pose = poses[40].data
    assert pose.frame_id == "world"
    assert pose.pose.position.x == pytest.approx(odo[40]["p"]["x"])
    assert pose.pose.orientation.w == pytest.approx(odo[40]["q"]["w"])
    assert pose.timestamp.ToNanoseconds() == poses[40].log_time_ns
    tf = next(iter(read_messages(rec.folder.mcap, topics=["/tf"]))).data
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "base_link")
    windows = [m.data for m in read_messages(rec.folder.mcap, topics=["/plan/window"])]
    assert len(windows) == 2 and len(windows[0].poses) == 61
    logs = [m.data for m in read_messages(rec.folder.mcap, topics=["/log"])]
    texts = [lg.message for lg in logs]
    assert any("Preflight Fail" in t for t in texts) and any("odometry gap" in t for t in texts)
    fault = next(lg for lg in logs if "odometry gap" in lg.message)
    assert fault.level == 4  # ERROR


def test_events_derived_from_telemetry(recorded):
    _, rec, _ = recorded
    events = [m.data for m in read_messages(rec.folder.mcap, topics=["/events"])]
    kinds = [e["kind"] for e in events]
    assert kinds.count("statustext") == 2 and kinds.count("command_ack") == 3
    modes = [e["message"] for e in events if e["kind"] == "mode"]
    assert modes == ["vehicle 1: AUTO.LOITER, disarmed", "vehicle 1: OFFBOARD, armed", "vehicle 1: AUTO.LAND, armed"]
    st = next(e for e in events if e["kind"] == "statustext")
    assert st["message"] == "Armed by external command"  # PX4's trailing tab stripped
    rejected = [e for e in events if e["kind"] == "command_ack" and e["level"] == "warning"]
    assert len(rejected) == 1 and "TEMPORARILY_REJECTED" in rejected[0]["message"]
    tracking = [m.data for m in read_messages(rec.folder.mcap, topics=["/tracking/error"])]
    e = tracking[100]
    assert e["norm"] == pytest.approx(math.sqrt(e["e"]["x"] ** 2 + e["e"]["y"] ** 2 + e["e"]["z"] ** 2))
    assert 0.0 <= e["setpoint_age"] < 0.011


def test_close_is_idempotent_and_late_records_are_ignored(tmp_path):
    rec = Recorder(tmp_path, "idem")
    with rec:
        rec.record_event("operator", "arm", source="cli")
    first = rec.close(exit_status=3)
    assert first["exit_status"] == 0  # the with-block closed it first
    rec.record_event("operator", "too late")
    assert rec.close() is first
    counts, _ = read_summary(rec.folder.mcap)
    assert counts["/events"] == 3  # started, arm, closed


def test_context_manager_records_exception_status(tmp_path):
    rec = Recorder(tmp_path, "boom")
    with pytest.raises(ZeroDivisionError):
        with rec:
            raise ZeroDivisionError("division by zero")
    summary = read_json(rec.folder.summary_json)
    assert summary["exit_status"] == 1 and "ZeroDivisionError" in summary["reason"]


def test_bad_input_gets_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="level"):
        Recorder(tmp_path, "x").record_event("fault", "m", level="loud")
    with pytest.raises(ValueError, match="kind"):
        Recorder(tmp_path, "x").record_plan(0.0, [0.0], np.zeros((1, 14)), kind="draft")
    with pytest.raises(ValueError, match="drain_period_s"):
        RecorderConfig(drain_period_s=1.0, flush_period_s=0.5)
    with pytest.raises(ValueError, match="on/off switches"):
        RecorderConfig(mcap="no")
    from groundstation.recording.log_folder import FlightFolderError

    with pytest.raises(FlightFolderError, match="no usable characters"):
        Recorder(tmp_path, "///")
    # a malformed setpoint is counted as a writer error, the flight (and the file) go on
    rec = Recorder(tmp_path, "bad-setpoint")
    with rec:
        rec.record_setpoint(rec.clock(), 0.0, np.zeros(3))
        rec.record_setpoint(rec.clock(), 0.0, np.zeros(14))
    summary = read_json(rec.folder.summary_json)
    assert summary["writer_errors"] == 1 and "14 values" in summary["first_writer_error"]
    assert summary["mcap_counts"]["/setpoint"] == 1


def test_missing_mcap_is_one_line_error(tmp_path):
    with pytest.raises(McapFileError) as info:
        list(read_messages(tmp_path / "nope.mcap"))
    assert "no such file" in str(info.value) and "\n" not in str(info.value)


def test_full_queue_drops_and_counts(tmp_path):
    """Beyond max_queue records are dropped, never silently: summary.json counts them."""
    rec = Recorder(
        tmp_path,
        "full",
        config=RecorderConfig(max_queue=10, drain_period_s=30.0, flush_period_s=30.0, rerun_batch_s=30.0),
    )
    rec.start()  # enqueues "recording started": 9 places left until the writer's first drain (30 s)
    for k in range(100):
        rec.record_event("info", f"event {k}")
    summary = rec.close()
    # the closing event is dropped too: the queue is still full when close() starts
    assert summary["dropped_records"] == 92 and summary["mcap_counts"]["/events"] == 10


def test_mavlink_out_and_unknown_fields(tmp_path):
    d = wire.dialect()
    gcs, vehicle = wire.make_codec(42, 191), wire.make_codec(1, 1)
    cmd = _build(d, "COMMAND_LONG", target_system=1, target_component=1, command=400, param1=1.0, param7=float("nan"))
    (sent,) = wire.parse_datagram(vehicle, cmd.pack(gcs))
    with Recorder(tmp_path, "out") as rec:
        rec.record_mavlink_out(sent, rec.clock())
        # PX4 development-dialect ids a codec does not know arrive as MAVLink_unknown: raw bytes kept
        rec.record_mavlink_in(d.MAVLink_unknown(410, bytes([1, 2, 250])), rec.clock())
    (m,) = read_messages(rec.folder.mcap, topics=["/mavlink/out/COMMAND_LONG"])
    (u,) = read_messages(rec.folder.mcap, topics=["/mavlink/in/UNKNOWN_410"])
    assert u.data["msg"] == {"data": [1, 2, 250]}
    assert m.data["sysid"] == 42 and m.data["msg"]["command"] == 400 and m.data["t_vehicle"] is None
    assert m.data["msg"]["param7"] is None and m.data["msg"]["param1"] == 1.0


def test_folder_names_and_version_outside_git(tmp_path):
    import datetime as dt

    from groundstation.recording import log_folder

    start = dt.datetime(2026, 12, 13, 2, 3, 4, tzinfo=dt.UTC)
    a = log_folder.create_flight_folder(tmp_path / "logs", "lissajous/fig 8", start)
    b = log_folder.create_flight_folder(tmp_path / "logs", "lissajous/fig 8", start)
    assert a.path.name == "20261213T020304Z_lissajous-fig-8"
    assert b.path.name == "20261213T020304Z_lissajous-fig-8_2"
    version = log_folder.code_version(tmp_path)  # not a git work tree: null git fields, no failure
    assert version["git_commit"] is None and version["git_describe"] is None
    log_folder.write_json_atomic(a.summary_json, {"x": float("nan"), "y": np.float32(1.5)})
    assert read_json(a.summary_json) == {"x": None, "y": 1.5}
    (a.path / "broken.json").write_text("{")
    with pytest.raises(log_folder.FlightFolderError, match="not a readable JSON"):
        read_json(a.path / "broken.json")


def test_summary_keeps_the_callers_link_and_streamer_counters(tmp_path):
    """close(link=..., streamer=...) stores the witnesses beside the recorder's own counts."""
    rec = Recorder(tmp_path, "witness")
    rec.start()
    summary = rec.close(link={"rx_by_type": {"HEARTBEAT": 3}}, streamer={"sent": 7, "sent_by_type": {}})
    on_disk = read_json(rec.folder.summary_json)
    assert summary["link"] == on_disk["link"] == {"rx_by_type": {"HEARTBEAT": 3}}
    assert on_disk["streamer"]["sent"] == 7


_F32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


def _f32(v: float) -> float:
    """The shortest decimal that reads back as the float32 ``v`` (finite)."""
    return float(str(np.float32(v)))


@settings(max_examples=300, deadline=None)
@given(roll=_F32, rates=st.lists(_F32, min_size=3, max_size=3), q=st.lists(_F32, min_size=4, max_size=4))
def test_mavlink_float_fields_are_written_as_their_shortest_float32(roll, rates, q):
    """A MAVLink float reaches the JSON as the shortest decimal that reads back as the same float32
    (``_f32``: one str per value, as the recorder wrote them before), NaN and infinities as null;
    arrays stay arrays."""
    from groundstation.recording import handlers, mcap_file

    codec = wire.make_codec(1, 1)
    raw = [
        codec.attitude_encode(1234, roll, 0.5, -0.25, *rates).pack(codec),
        codec.attitude_quaternion_encode(1234, *q, *rates, [float("nan"), 0.1, 0.0, -0.0]).pack(codec),
    ]
    for buf in raw:
        (msg,) = codec.parse_buffer(buf)
        decoded = msg.to_dict()
        written = dict(decoded)
        handlers._compact_float32(msg, written)
        back = json.loads(mcap_file.json_payload(written))
        for name, ty in zip(msg.fieldnames, msg.fieldtypes):
            want = decoded[name]
            if ty != "float":
                assert back[name] == want
            elif isinstance(want, list):
                assert back[name] == [_f32(v) if math.isfinite(v) else None for v in want]
            else:
                assert back[name] == (_f32(want) if math.isfinite(want) else None)
