"""The flight log of a real rehearsal read back with the libraries' own readers.

One rehearsal of flight_configs/default.yaml (watchdog loosened, see ``flight``; module-scoped:
``python -m groundstation rehearse``,
i.e. ``groundstation.cli.main``, against sim_link as another process over loopback UDP on ephemeral
ports, logging into tmp). flight.mcap is read with mcap's reader (``groundstation.recording.mcap_file``),
flight.rrd with Rerun's (``groundstation.recording.rrd_file``), and the counts are compared with three
independent witnesses: the link's per-type receive/send counters and the streamer's counters (both
written into summary.json by the mission), and the vehicle's own counters (sim_link's stats file,
vehicle_stats.json in the flight folder).

The exact relations asserted:
- every message the link counted (``rx_by_type``) is one ``/mavlink/in/TYPE`` record, and every
  message it sent from the event loop (``tx_by_type``) one ``/mavlink/out/TYPE`` record;
- setpoint records = SET_POSITION_TARGET_LOCAL_NED the streamer's socket accepted = what the
  vehicle received (loopback loses nothing from the ground station to the vehicle);
- odometry records = ODOMETRY messages received from the autopilot component. (A previous run had
  807 ODOMETRY in and 775 odometry records: like PX4 SITL, sim_link streams telemetry from 0.5 s
  but sends its first HEARTBEAT at 1.65 s, and the link learned the autopilot's component only from
  that HEARTBEAT, so VehicleState, and the odometry records derived from it, ignored the first
  ~1 s of ODOMETRY (32 messages). The link now pins the mission's ``link.target_compid``.)
- tracking records = the odometry records from the first one after the first setpoint on.

Also here: the mission's ``logging`` switches reach the recorder, the penalty checkpoint's
metadata and path reach checkpoint.json, and a failure inside one of the flight's tasks (the safety
monitor) ends in the safe state (AUTO.LAND commanded, streamer stopped, recorder closed).
"""

from __future__ import annotations

import collections
import gc
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from rehearsing import rehearse

from groundstation import cli, wire
from groundstation.flight import runner
from groundstation.flight.mission_config import load_mission
from groundstation.postflight import flight_log
from groundstation.recording import mcap_file, rrd_file
from groundstation.storage import penalty_io

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO / "flight_configs" / "default.yaml"
SPT = "SET_POSITION_TARGET_LOCAL_NED"
pytestmark = pytest.mark.slow


def _mission_file(tmp: Path, name: str, **changes) -> Path:
    """default.yaml with sections updated (a dict per section), logging into tmp."""
    raw = yaml.safe_load(DEFAULT.read_text())
    raw["name"] = name
    raw["logging"]["root"] = str(tmp / "logs")
    for section, values in changes.items():
        raw[section].update(values)
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


# ---------------------------------------------------------------------------------------------
# One rehearsal of the default mission
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("flight_log")
    # default.yaml as it is, but for the odometry watchdog (0.3 s -> 2 s): sim_link shares two
    # cores with everything else on a test machine and was seen to stall 0.96 s under load, which
    # the 0.3 s watchdog rightly calls stale odometry (exit 6). The log is what is tested here;
    # tests/test_mission_e2e.py flies default.yaml unchanged.
    text = DEFAULT.read_text()
    assert "odometry_max_age_s: 0.3" in text
    mission = tmp / "default.yaml"
    mission.write_text(text.replace("odometry_max_age_s: 0.3", "odometry_max_age_s: 2.0"))
    folder = rehearse(mission, "--log-root", str(tmp / "logs"))
    folders = list((tmp / "logs").iterdir())
    assert len(folders) == 1, folders
    summary = json.loads((folder / "summary.json").read_text())
    vehicle = json.loads((folder / "vehicle_stats.json").read_text())
    by_topic = collections.defaultdict(list)
    for m in mcap_file.read_messages(folder / "flight.mcap"):
        by_topic[m.topic].append(m.data)
    return folder, summary, vehicle, by_topic


def _per_type(counts: dict, prefix: str) -> dict:
    return {k[len(prefix) :]: n for k, n in counts.items() if k.startswith(prefix)}


def test_every_mavlink_message_received_or_sent_is_one_record(flight):
    folder, summary, vehicle, by_topic = flight
    counts, metadata = mcap_file.read_summary(folder / "flight.mcap")
    link = summary["link"]
    assert summary["exit_status"] == 0 and summary["dropped_records"] == 0 and summary["writer_errors"] == 0
    # The summary section's statistics and the messages actually decoded agree...
    assert {t: len(v) for t, v in by_topic.items()} == {t: n for t, n in counts.items() if n}
    # ...and equal, type by type, what the link counted.
    rx = link["rx_by_type"]
    assert len(rx) >= 20 and rx["ODOMETRY"] > 500 and rx["HEARTBEAT"] >= 10
    assert _per_type(counts, mcap_file.TOPIC_MAVLINK_IN) == rx
    assert sum(rx.values()) == link["rx_messages"] == summary["records"]["mavlink_in"]
    tx = link["tx_by_type"]
    assert _per_type(counts, mcap_file.TOPIC_MAVLINK_OUT) == tx
    # the event loop's longest read wait says in which phase it ended
    from groundstation.flight.phases import Phase

    assert link["rx_read_delay_max_ms"] > 0 and link["rx_read_delay_max_phase"] in {p.value for p in Phase}
    assert sum(tx.values()) == summary["records"]["mavlink_out"]
    # What the ground station sent from its event loop is what the vehicle received.
    for kind, n in tx.items():
        assert vehicle["rx_by_type"][kind] == n, kind
    # The vehicle sent at least every message that arrived (its stream starts before the ground
    # station reads its socket and goes on after the link has closed).
    for kind, n in rx.items():
        assert vehicle["tx_by_type"][kind] >= n, kind
    assert metadata[mcap_file.METADATA_NAME]["mission"] == "default"


def test_setpoint_records_equal_setpoints_sent_and_received(flight):
    folder, summary, vehicle, by_topic = flight
    st = summary["streamer"]
    n = len(by_topic[mcap_file.TOPIC_SETPOINT])
    assert n > 1000
    assert st["send_failed"] == 0
    assert n == st["sent"] == st["sent_by_type"][SPT] == summary["records"]["setpoint"]
    assert n == vehicle["rx_by_type"][SPT] == vehicle["setpoints_valid"]
    # sim_link understands the private dialect: the jerk and sequence messages followed each one.
    assert st["sent_by_type"]["GS_SETPOINT_JERK"] == st["sent_by_type"]["GS_SETPOINT_SEQ"] == n
    assert vehicle["rx_by_type"]["GS_SETPOINT_JERK"] == vehicle["rx_by_type"]["GS_SETPOINT_SEQ"] == n
    # Sequence numbers count up; a gap only where the sender process woke so late that the next
    # tick took the late one's slot (each such drop counted in the summary).
    seq = np.array([r["seq"] for r in by_topic[mcap_file.TOPIC_SETPOINT]])
    assert seq[0] == 0 and np.all(np.diff(seq) >= 1)
    assert seq[-1] + 1 - n == st["sender_dropped"]


def test_odometry_records_equal_odometry_received(flight):
    folder, summary, vehicle, by_topic = flight
    raw = by_topic[mcap_file.TOPIC_MAVLINK_IN + "ODOMETRY"]
    compid = summary["link"]["target_component"]
    assert compid == 1
    from_autopilot = [r for r in raw if r["compid"] == compid]
    odo = by_topic[mcap_file.TOPIC_ODOMETRY]
    assert len(odo) == len(from_autopilot) == len(raw) == summary["link"]["rx_by_type"]["ODOMETRY"]
    assert len(odo) == summary["records"]["odometry"]
    assert len(by_topic[mcap_file.TOPIC_POSE]) == len(by_topic[mcap_file.TOPIC_TF]) == len(odo)
    # One for one, in order: the same receive times and vehicle times.
    assert [r["t"] for r in odo] == [r["t"] for r in from_autopilot]
    assert [r["t_vehicle"] for r in odo] == [r["msg"]["time_usec"] * 1e-6 for r in from_autopilot]
    # The first ODOMETRY came before the first HEARTBEAT (PX4's order): it is recorded all the same.
    first_hb = by_topic[mcap_file.TOPIC_MAVLINK_IN + "HEARTBEAT"][0]["t"]
    assert odo[0]["t"] < first_hb
    # Tracking errors: at every odometry sample from the first setpoint on.
    track = by_topic[mcap_file.TOPIC_TRACKING]
    assert 0 < len(track) < len(odo)
    assert [r["t"] for r in track] == [r["t"] for r in odo[len(odo) - len(track) :]]
    assert track[0]["setpoint_seq"] == 0 or track[0]["t"] - by_topic[mcap_file.TOPIC_SETPOINT][0]["t"] < 0.1


def test_rrd_rows_equal_the_records(flight):
    folder, summary, vehicle, by_topic = flight
    rows = rrd_file.rrd_timeline_rows(folder / "flight.rrd")
    n_sp = len(by_topic[mcap_file.TOPIC_SETPOINT])
    n_odo = len(by_topic[mcap_file.TOPIC_ODOMETRY])
    n_track = len(by_topic[mcap_file.TOPIC_TRACKING])
    for axis in rrd_file.AXES:
        assert rows[rrd_file.ENT_SERIES_REF[axis]] == n_sp, axis
        assert rows[rrd_file.ENT_SERIES_ODOM[axis]] == n_odo, axis
    assert rows[rrd_file.ENT_TIMING] == n_sp
    assert rows[rrd_file.ENT_VEHICLE] == n_odo
    assert rows[rrd_file.ENT_TRACK_POS] == rows[rrd_file.ENT_TRACK_YAW] == n_track
    assert rows[rrd_file.ENT_EVENTS] == len(by_topic[mcap_file.TOPIC_EVENTS])
    # the plan is drawn again, windows and all, when the take-off point moved at arming; each
    # window re-solved in flight (the default plans dynamics-aware and replans) is one more row
    again = int(summary["anchor"]["moved_m"] >= runner.REDRAW_PLAN_M)
    plans = by_topic[mcap_file.TOPIC_PLAN]
    resolved = [p for p in plans if p["kind"] == "window" and p["diagnostics"].get("replanned")]
    assert len(resolved) == len(summary["replanning"]["spliced"]) + len(summary["replanning"]["kept"])
    assert rows[rrd_file.ENT_PLAN] == 1 + again
    assert rows[rrd_file.ENT_WINDOWS] == 2 * (1 + again) + len(resolved)
    # What the writer says it sent is what Rerun's reader finds.
    assert {k: v for k, v in rows.items() if k in summary["rrd_rows"]} == summary["rrd_rows"]
    # Same samples on both files: the reference x series against the MCAP setpoints.
    t, x = rrd_file.rrd_column(folder / "flight.rrd", rrd_file.ENT_SERIES_REF["x"])
    sp = by_topic[mcap_file.TOPIC_SETPOINT]
    assert np.allclose(t, [r["t"] for r in sp], atol=1e-6)
    assert np.allclose(np.ravel(x), [r["p"]["x"] for r in sp])


def test_the_plan_is_drawn_where_the_setpoints_were_flown(flight):
    """The planned path (Rerun's 3D strips, the MCAP's PosesInFrame) is in PX4's local frame, as the
    flown path and the setpoints are: every setpoint sent in the mission windows lies on the
    plan's strip. (It was drawn in mission coordinates: 1.5 m below and rotated by the heading.)"""
    folder, summary, vehicle, by_topic = flight
    rrd = folder / "flight.rrd"
    _, strips = rrd_file.rrd_column(rrd, rrd_file.ENT_PLAN, "LineStrips3D:strips")
    plan_pts = np.asarray(strips[-1][0], dtype=float).reshape(-1, 3)
    _, wstrips = rrd_file.rrd_column(rrd, rrd_file.ENT_WINDOWS, "LineStrips3D:strips")
    sent = by_topic[mcap_file.TOPIC_SETPOINT]
    sp = np.array([[r["p"]["x"], r["p"]["y"], r["p"]["z"]] for r in sent])
    t_plan = np.array([r["t_plan"] for r in sent])

    def farthest(points, path):
        return np.min(np.linalg.norm(points[:, None, :] - path[None, :, :], axis=2), axis=1).max()

    # Each window as flown: its latest drawing (the plan is drawn again when the take-off point
    # moved at arming) or, when it was re-solved in flight and spliced, the re-solved window; a
    # re-solved window that was kept out flew as pre-planned.
    records = [r for r in by_topic[mcap_file.TOPIC_PLAN] if r["kind"] == "window"]
    assert len(records) == len(wstrips)
    flown: dict = {}
    for rec, strip in zip(records, wstrips, strict=True):
        d = rec["diagnostics"]
        if not (d.get("replanned") and not d.get("spliced")):
            flown[rec["name"]] = (rec, np.asarray(strip[0], dtype=float).reshape(-1, 3))
    assert sorted(flown) == ["mission[0]", "mission[1]"]
    for rec, strip in flown.values():
        flown_in = sp[(t_plan >= rec["t0"]) & (t_plan <= rec["t1"])]
        assert len(flown_in) > 200, rec["name"]
        # the strips sample the plan every 0.05 s (a few cm apart at the windows' speed), and
        # the drawing may be up to REDRAW_PLAN_M from the frame the setpoints were sent in
        for path in (strip,) if rec["diagnostics"].get("spliced") else (plan_pts, strip):
            assert farthest(flown_in, path) < 0.1, rec["name"]
    # and the MCAP's plan path (Foxglove's 3D panel) is the same polyline, in the frame "world"
    path = by_topic[mcap_file.TOPIC_PLAN_PATH][-1]
    assert path.frame_id == "world"
    poses = np.array([[q.position.x, q.position.y, q.position.z] for q in path.poses])
    assert np.allclose(poses, plan_pts, atol=1e-6)


def _layout_parts(node, topics: set, paths: set) -> None:
    """Every 3D topic and plot/log message path a Foxglove layout names."""
    if isinstance(node, dict):
        if node.get("panelType") == "ThreeDee":
            topics.update(node["config"]["topics"])
        for series in node.get("config", {}).get("paths", []) if node.get("panelType") == "Plot" else []:
            paths.add(series["value"])
        if node.get("panelType") == "Log":
            topics.add(node["config"]["topicToRender"])
        for v in node.values():
            _layout_parts(v, topics, paths)
    elif isinstance(node, list):
        for v in node:
            _layout_parts(v, topics, paths)


def test_the_foxglove_layout_names_what_the_mcap_holds(flight):
    """flight_configs/foxglove_layout.json is what foxglove_layout builds (regenerated by a
    command), every flight folder has a copy, and each topic and field it shows is in the MCAP."""
    from groundstation.recording import foxglove_layout

    folder, summary, vehicle, by_topic = flight
    committed = (REPO / "flight_configs" / foxglove_layout.FILE_NAME).read_text()
    assert committed == foxglove_layout.layout_json(), "regenerate it: make foxglove-layout"
    assert (folder / foxglove_layout.FILE_NAME).read_text() == committed
    topics, paths = set(), set()
    _layout_parts(json.loads(committed), topics, paths)
    assert topics == {"/plan/path", "/plan/window", "/vehicle/trail", "/vehicle/pose", "/log"}
    assert len(paths) == 13
    for topic in topics:
        assert by_topic[topic], topic
    for path in paths:
        topic, _, field = path.partition(".")
        record = by_topic[topic][-1]
        for part in field.split("."):
            record = record[part]
        assert isinstance(record, float), path
    # the trail: the flown path of the last 30 s, a pose every 0.2 s, where the odometry was
    trail = by_topic[mcap_file.TOPIC_TRAIL][-1]
    pts = np.array([[q.position.x, q.position.y, q.position.z] for q in trail.poses])
    odo = by_topic[mcap_file.TOPIC_ODOMETRY]
    odo_p = np.array([[r["p"]["x"], r["p"]["y"], r["p"]["z"]] for r in odo])
    assert 100 <= len(pts) <= 151
    assert np.min(np.linalg.norm(pts[:, None, :] - odo_p[None, :, :], axis=2), axis=1).max() < 1e-6
    # it reaches the end of the flight: its last pose is one of the last 0.2 s of odometry
    t_odo = np.array([r["t"] for r in odo])
    last = int(np.argmin(np.linalg.norm(odo_p - pts[-1], axis=1)))
    assert t_odo[-1] - t_odo[last] <= 0.2 + 1e-6


# ---------------------------------------------------------------------------------------------
# logging.mcap / logging.rerun reach the recorder
# ---------------------------------------------------------------------------------------------
def _feed(rec) -> None:
    """A few real records: a parsed HEARTBEAT, odometry, setpoints, an event."""
    veh, rx = wire.make_codec(1, 1), wire.make_codec(217, 190)
    hb = veh.heartbeat_encode(2, 12, 0x81, wire.PX4Mode.OFFBOARD.custom_mode, 4)
    t = rec.t0
    for k in range(20):
        rec.record_mavlink_in(wire.parse_datagram(rx, hb.pack(veh))[0], t + 0.01 * k)
        rec.record_setpoint(t + 0.01 * k, 0.01 * k, np.arange(14, dtype=float), seq=k, lateness=0.0)
        rec.record_odometry(t + 0.01 * k + 0.005, 0.01 * k, np.zeros(3), np.zeros(3), 0.1)
    rec.record_event("info", "fed", source="test")


@pytest.mark.parametrize("mcap,rerun", [(False, True), (True, False), (False, False)])
def test_logging_switches_of_the_mission_reach_the_recorder(tmp_path, mcap, rerun):
    path = _mission_file(tmp_path, "switches", logging={"mcap": mcap, "rerun": rerun})
    mission = load_mission(path)
    assert (mission.logging.mcap, mission.logging.rerun) == (mcap, rerun)
    rec = cli._recorder_for(mission, str(tmp_path / "logs"))
    assert (rec.config.mcap, rec.config.rerun) == (mcap, rerun)
    folder = rec.start().path
    _feed(rec)
    summary = rec.close()
    assert (folder / "flight.mcap").exists() == mcap
    assert (folder / "flight.rrd").exists() == rerun
    assert summary["records"]["setpoint"] == 20 and summary["records"]["odometry"] == 20
    assert summary["writer_errors"] == 0, summary["first_writer_error"]
    if mcap:
        counts, _ = mcap_file.read_summary(folder / "flight.mcap")
        assert counts[mcap_file.TOPIC_SETPOINT] == 20
    else:
        assert summary["mcap_counts"] is None and summary["files_bytes"]["flight.mcap"] is None
    if rerun:
        assert rrd_file.rrd_timeline_rows(folder / "flight.rrd")[rrd_file.ENT_SERIES_REF["x"]] == 20
    else:
        assert summary["rrd_rows"] is None and summary["files_bytes"]["flight.rrd"] is None
    assert json.loads((folder / "summary.json").read_text())["records"] == summary["records"]


# ---------------------------------------------------------------------------------------------
# checkpoint.json names the penalty checkpoint
# ---------------------------------------------------------------------------------------------
def test_checkpoint_json_holds_the_shipped_checkpoints_metadata_and_path(tmp_path):
    from groundstation.postflight import analysis

    path = _mission_file(tmp_path, "with_penalty", penalty={"checkpoint": "shipped"})
    mission = load_mission(path)
    stem = penalty_io.shipped_path("quadrotor", mission.vehicle.policy, mission.vehicle.preset)
    jp, mp = penalty_io.checkpoint_paths(stem)
    assert jp.is_file() and mp.is_file(), "the shipped checkpoint for px4_cascade / px4_sih"
    rec = cli._recorder_for(mission, str(tmp_path / "logs"))
    folder = rec.start().path
    _feed(rec)
    rec.close()
    ck = json.loads((folder / "checkpoint.json").read_text())
    meta = json.loads(jp.read_text())
    assert {k: ck[k] for k in meta} == meta
    assert Path(ck["path"]) == jp.resolve() and Path(ck["weights_path"]) == mp.resolve()
    assert ck["source"] == "shipped" and ck["penalty"] == stem.name
    import hashlib

    assert ck["weights_sha256"] == hashlib.sha256(mp.read_bytes()).hexdigest()
    # The analysis loads it from the folder (its own loader, its own compatibility check).
    log = flight_log.load_flight(folder)
    assert log.checkpoint == ck
    system, policy, qp = analysis.system_and_policy(mission, {"MPC_THR_HOVER": 0.5})
    pen, info = analysis.load_checkpoint(
        log, system, policy, qp, mission.penalty.rho, mission.trajectory.window_steps, mission.trajectory.dt_s
    )
    assert info["available"] is True, info
    assert pen.meta.policy == "px4_cascade" and pen.meta.vehicle == "px4_sih"


def test_a_missing_checkpoint_is_written_as_no_penalty_with_the_reason(tmp_path):
    from groundstation.postflight import analysis

    path = _mission_file(tmp_path, "missing_penalty", penalty={"checkpoint": str(tmp_path / "nowhere" / "ck")})
    mission = load_mission(path)
    rec = cli._recorder_for(mission, str(tmp_path / "logs"))
    folder = rec.start().path
    _feed(rec)
    rec.close()
    ck = json.loads((folder / "checkpoint.json").read_text())
    assert ck["penalty"] is None and "path" not in ck
    assert "not found" in ck["reason"] and "nowhere" in ck["reason"]
    log = flight_log.load_flight(folder)
    system, policy, qp = analysis.system_and_policy(mission, {})
    pen, info = analysis.load_checkpoint(log, system, policy, qp, 10.0, 300, 0.01)
    assert pen is None and info["available"] is False
    # A mission without a learned penalty writes no checkpoint.json at all; the default names one.
    assert cli.penalty_checkpoint_record(load_mission(DEFAULT))["path"].endswith("quadrotor_px4_cascade_px4_sih.json")
    minimum_jerk = _mission_file(
        tmp_path, "minimum_jerk", trajectory={"planner": "min_jerk"}, penalty={"checkpoint": None}
    )
    assert cli.penalty_checkpoint_record(load_mission(minimum_jerk)) is None


# ---------------------------------------------------------------------------------------------
# A failure inside one of the flight's tasks ends in the safe state
# ---------------------------------------------------------------------------------------------
def test_a_failing_safety_monitor_ends_the_flight_landing_with_the_logs_closed(tmp_path):
    """The safety monitor raises mid-mission (a bug): the flight's TaskGroup cancels everything
    and the safe-state path runs at once: AUTO.LAND commanded (no hold, no offboard-loss
    failsafe), streamer stopped, recorder closed; the bug itself is not swallowed."""
    from groundstation.flight.phases import Phase
    from groundstation.flight.rehearsal import rehearse

    path = _mission_file(tmp_path, "monitor_fault", logging={"rerun": False}, safety={"odometry_max_age_s": 1.0})
    mission = load_mission(path)
    stats_file = tmp_path / "vehicle_stats.json"
    box = {}

    async def on_started(runner):
        box["runner"] = runner
        real = runner._to_mission

        def to_mission(p):  # called by the monitor's fence check, 20 times a second
            if runner.phase == Phase.MISSION:
                raise RuntimeError("injected fault in the safety monitor")
            return real(p)

        runner._to_mission = to_mission

    switch = sys.getswitchinterval()
    try:
        with pytest.raises(BaseExceptionGroup) as info:
            rehearse(
                mission,
                log_root=str(tmp_path / "logs"),
                stats_file=str(stats_file),
                quiet=True,
                fly=cli._fly,
                on_started=on_started,
            )
    finally:
        sys.setswitchinterval(switch)
        gc.unfreeze()
    assert info.value.subgroup(RuntimeError) is not None
    runner = box["runner"]
    assert runner.phase == Phase.MISSION
    assert not runner.streamer.running and runner.streamer.stats.stop_reason == "mission ended"
    assert all(t.done() for t in runner._children) and runner._children == []
    folder = next((tmp_path / "logs").iterdir())
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["exit_status"] == 1 and summary["writer_errors"] == 0
    assert not (folder / "flight.rrd").exists()
    counts, _ = mcap_file.read_summary(folder / "flight.mcap")  # finished: has its summary
    assert counts[mcap_file.TOPIC_SETPOINT] == summary["streamer"]["sent"]
    stats = json.loads(stats_file.read_text())
    modes = [m["to_mode"] for m in stats["mode_transitions"]]
    assert modes[:2] == ["OFFBOARD", "AUTO.LAND"], modes
    assert stats["mode_transitions"][1]["reason"] == "command"
    assert stats["failsafes"] == []
    assert any(c["command"] == wire.CMD_NAV_LAND for c in stats["commands"])
