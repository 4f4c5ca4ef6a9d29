"""Conformance of sim_link to the real autopilot: the ground-station side of the PX4 v1.16 SITL
capture (../shared/px4-capture) is replayed against sim_link at the recorded times, and what comes
back is compared with what PX4 sent (px4_to_gcs.tlog).

The replay runs in real time (speed factor 1): the vehicle's clock, time_boot_ms and every
deadline are the simulated ones and the replay sends each packet when the vehicle's clock reaches
its recorded time, but the receive times are stamped on the client's side, so a faster replay
divides every tolerance (an ACK's 0.3 s window, a transition's 1.5 s) by the speed factor in wall
time; at speed 3 a busy machine missed an ACK's window.
sim_link runs with PX4's identity of the capture (sysid 8) and sends to the replaying client from
boot, as PX4's onboard link sent to 14547.

Tolerances (stated where used): default stream rates within 40 % of PX4's per phase; ACK result
sequences per command identical; heartbeat mode/status transitions identical in order (a state
shown by a single heartbeat within 0.15 s of a command is a heartbeat-phase race, not a
difference), each within 1.5 s of PX4's (heartbeats come about once a second), landing-related ones within 3.5 s (sim_link's
vehicle is 0.3 m lower when the failsafe descent starts: PX4's EKF read the ground at +0.3 m, so
it touches down earlier); STATUSTEXT texts, severities and chunk counts identical in order; the
offboard loss "Failsafe activated" within 0.2 s of COM_OF_LOSS_T plus PX4's observed margin.
"""

from __future__ import annotations

import asyncio
import functools
import struct

import pytest
from px4capture import load_json, tlog_records

from groundstation import wire
from sim_link.client import MavClient
from sim_link.config import SimConfig
from sim_link.server import SimVehicle

SPEED = 1.0

DEFAULT_STREAMS = (
    "ATTITUDE",
    "ATTITUDE_QUATERNION",
    "HIGHRES_IMU",
    "GLOBAL_POSITION_INT",
    "LOCAL_POSITION_NED",
    "ODOMETRY",
    "TIMESYNC",
    "ATTITUDE_TARGET",
    "POSITION_TARGET_LOCAL_NED",
    "VFR_HUD",
    "ALTITUDE",
    "GPS_RAW_INT",
    "SYS_STATUS",
    "EXTENDED_SYS_STATE",
)
SLOW_STREAMS = (
    "HEARTBEAT",
    "SYSTEM_TIME",
    "ESTIMATOR_STATUS",
    "PING",
    "BATTERY_STATUS",
    "HOME_POSITION",
    "CURRENT_MODE",
)
# What PX4 sends on this link and sim_link does not (no sensor/actuator/remote-ID emulation,
# no global position target; the events interface ids 410/411/8/380 are not in the dialect).
KNOWN_OMITTED = {
    "SERVO_OUTPUT_RAW",
    "DISTANCE_SENSOR",
    "MISSION_CURRENT",
    "OPEN_DRONE_ID_LOCATION",
    "OPEN_DRONE_ID_SYSTEM",
    "SCALED_PRESSURE",
    "GPS_GLOBAL_ORIGIN",
    "VIBRATION",
    "POSITION_TARGET_GLOBAL_INT",
}


@functools.lru_cache(maxsize=2)
def _px4_side(run: str, t0: float) -> list[tuple[float, object]]:
    codec = wire.make_codec(42, 191)
    out = []
    for t, pkt in tlog_records(f"{run}/px4_to_gcs.tlog"):
        for m in wire.parse_datagram(codec, pkt):
            out.append((t - t0, m))
    return out


def _gcs_side(run: str, t0: float) -> list[tuple[float, bytes, object]]:
    codec = wire.make_codec(1, 1)
    out = []
    for t, pkt in tlog_records(f"{run}/gcs_to_px4.tlog"):
        msgs = wire.parse_datagram(codec, pkt)
        out.append((t - t0, pkt, msgs[0] if msgs else None))
    return out


async def _replay(run: str) -> tuple[list, list, list, SimVehicle, dict]:
    actions = load_json(f"{run}/actions.json")
    t0 = actions["t0_epoch"]
    gcs = _gcs_side(run, t0)
    end = actions["phases"][-1]["start"]
    v_holder = {}
    client = MavClient(42, 191, target=(8, 1), clock=lambda: v_holder["v"].clock())
    await client.open()
    v = SimVehicle(SimConfig(port=0, sysid=8, remote=("127.0.0.1", client.port), speed=SPEED, seed=1))
    v_holder["v"] = v
    await v.start()
    client.dest = ("127.0.0.1", v.port)
    sent = []
    try:
        for t, pkt, msg in gcs:
            wait = (t - v.clock()) / SPEED
            if wait > 0:
                await asyncio.sleep(wait)
            client.send_raw(pkt)
            sent.append((v.clock(), msg))
        # until the vehicle's own clock reaches the capture's end (it lags the wall under load)
        while v.clock() < end:
            await asyncio.sleep(max(0.005, min(0.1, (end - v.clock()) / SPEED)))
    finally:
        await v.stop()
        client.close()
    return gcs, sent, list(client.msgs), v, actions


def _acks_per_command(msgs, cmds, window=0.3):
    """The ACK results of each command, in order; an ACK belongs to the earliest command with its
    id sent before it and not yet answered (DO_SET_MODE: two ACKs)."""
    acks = [(t, m) for t, m in msgs if m.get_type() == "COMMAND_ACK"]
    used = set()
    out = []
    for t, c in cmds:
        want_n = 2 if c.command == wire.CMD_DO_SET_MODE else 1
        res = []
        for i, (ta, a) in enumerate(acks):
            if i not in used and a.command == c.command and t <= ta <= t + window and len(res) < want_n:
                res.append(a.result)
                used.add(i)
        out.append(res)
    return out


def _texts(msgs):
    out, cur = [], {}
    for t, m in msgs:
        if m.get_type() != "STATUSTEXT":
            continue
        part = m.text if isinstance(m.text, str) else m.text.decode()
        if m.chunk_seq == 0:
            cur[m.id] = [t, m.severity, part, 1]
            out.append(cur[m.id])
        elif m.id in cur:
            cur[m.id][2] += part
            cur[m.id][3] += 1
    return [tuple(x) for x in out if not x[2].startswith("[logger]")]


def _hb_transitions(msgs):
    out, last = [], None
    for t, m in msgs:
        if m.get_type() == "HEARTBEAT":
            key = (m.base_mode, m.custom_mode, m.system_status)
            if key != last:
                out.append((t, key))
                last = key
    return out


def _landed(msgs):
    out, last = [], None
    for t, m in msgs:
        if m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state != last:
            out.append((t, m.landed_state))
            last = m.landed_state
    return out


def _rate(msgs, name, a, b):
    return sum(1 for t, m in msgs if a <= t < b and m.get_type() == name) / (b - a)


@pytest.fixture(scope="module")
def main_run():
    return asyncio.run(_replay("main"))


@pytest.fixture(scope="module")
def early_run():
    return asyncio.run(_replay("early"))


def _commands(gcs):
    return [(t, m) for t, _, m in gcs if m is not None and m.get_type() == "COMMAND_LONG"]


@pytest.mark.parametrize("run", ["early", "main"])
def test_ack_sequences_per_command_match_px4(run, request):
    gcs, sent, ours, v, actions = request.getfixturevalue(f"{run}_run")
    px4 = _px4_side(run, actions["t0_epoch"])
    cmds = _commands(gcs)
    sent_cmds = [(t, m) for t, m in sent if m is not None and m.get_type() == "COMMAND_LONG"]
    assert len(cmds) == len(sent_cmds) >= 5
    want = _acks_per_command(px4, cmds)
    got = _acks_per_command(ours, sent_cmds)
    assert got == want, [(m.command, round(t, 2)) for t, m in cmds]
    # No further ACK came: every one was attributed.
    n_acks = sum(1 for _, m in ours if m.get_type() == "COMMAND_ACK")
    assert n_acks == sum(len(r) for r in got)
    assert all(a.target_system == 42 and a.target_component == 191 for _, a in ours if a.get_type() == "COMMAND_ACK")


@pytest.mark.parametrize("run", ["early", "main"])
def test_statustexts_match_px4(run, request):
    gcs, sent, ours, v, actions = request.getfixturevalue(f"{run}_run")
    px4 = _texts(_px4_side(run, actions["t0_epoch"]))
    got = _texts(ours)
    assert [(s, txt, n) for _, s, txt, n in got] == [(s, txt, n) for _, s, txt, n in px4]
    if run == "early":
        # Denials queued until a GCS heartbeat is accepted (after 2.5 s), then burst; later ones
        # at once. PX4's burst came 0.6 s after the first accepted heartbeat: 0.8 s tolerance.
        for (tp, *_), (to, *_) in zip(px4, got):
            assert abs(tp - to) < 0.8


@pytest.mark.parametrize("run", ["early", "main"])
def test_heartbeat_mode_and_status_transitions_match_px4(run, request):
    gcs, sent, ours, v, actions = request.getfixturevalue(f"{run}_run")
    px4 = _hb_transitions(_px4_side(run, actions["t0_epoch"]))
    got = _hb_transitions(ours)
    # A heartbeat-phase race: a state shown by exactly one of our heartbeats, sent within 0.15 s of
    # a command that ended it (PX4's heartbeat happened to fall on the other side of the command),
    # is not a difference in behaviour.
    cmd_t = [t for t, m in sent if m is not None and m.get_type() == "COMMAND_LONG"]
    hb_t = [t for t, m in ours if m.get_type() == "HEARTBEAT"]
    races = set()
    for i, (t, _key) in enumerate(got[:-1]):
        n_beats = sum(1 for h in hb_t if t <= h < got[i + 1][0])
        if n_beats == 1 and any(0.0 <= c - t <= 0.15 or 0.0 <= t - c <= 0.15 for c in cmd_t):
            races.add(i)
    if [k for _, k in got] != [k for _, k in px4]:
        got = [g for i, g in enumerate(got) if i not in races]
    assert [k for _, k in got] == [k for _, k in px4]
    for (tp, k), (to, _) in zip(px4, got):
        tol = 3.5 if k[1] == wire.PX4Mode.OFFBOARD.custom_mode and not k[0] & 128 and tp > 30 else 1.5
        assert abs(tp - to) <= tol, f"transition to {k} at {to:.2f} s, PX4 at {tp:.2f} s"
    types = {m.get_type() for _, m in ours if m.get_type() == "HEARTBEAT"}
    assert all((m.type, m.autopilot) == (2, 12) for _, m in ours if m.get_type() == "HEARTBEAT") and types


def test_landed_state_transitions_match_px4(main_run):
    gcs, sent, ours, v, actions = main_run
    px4 = _landed(_px4_side("main", actions["t0_epoch"]))
    got = _landed(ours)
    assert [s for _, s in got] == [s for _, s in px4] == [1, 2, 4, 1]
    tols = [1.0, 0.5, 0.5, 3.5]  # first: streams start; landing detection: see module docstring
    for (tp, s), (to, _), tol in zip(px4, got, tols):
        assert abs(tp - to) <= tol, f"landed_state {s} at {to:.2f} s, PX4 at {tp:.2f} s"


def test_offboard_loss_timing_matches_px4(main_run):
    gcs, sent, ours, v, actions = main_run
    px4_loss = load_json("main/summary.json")["offboard_loss"]["failsafe_statustext_after_last_sp_s"]
    last_sp = max(t for t, m in sent if m is not None and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
    t_fs = [t for t, s, txt, n in _texts(ours) if txt.startswith("Failsafe activated")][0]
    # PX4 observed 1.14-1.24 s (COM_OF_LOSS_T 1.0 plus its detection margin): centre 1.19 s.
    assert abs((t_fs - last_sp) - 1.19) <= 0.2 and abs(px4_loss - 1.19) <= 0.2
    (fs,) = v.stats().failsafes
    # The vehicle stamps the last setpoint when its loop reads it: after the send by the delivery
    # latency (0.058 s on a busy CI machine), and never as early as the one before (0.02 s).
    assert abs(fs.delay_s - 1.19) <= 0.2 and -0.005 <= fs.last_setpoint_t - last_sp < 0.25
    # then OFFBOARD -> POSCTL, CRITICAL: part of the heartbeat transitions test; here the echo
    pts = [m for t, m in ours if m.get_type() == "POSITION_TARGET_LOCAL_NED" and t_fs + 0.1 < t < t_fs + 2]
    assert pts and all(m.type_mask == 31 and abs(m.vz - 0.7) < 1e-5 for m in pts)


def test_message_set_and_default_rates_per_phase_match_px4(main_run):
    gcs, sent, ours, v, actions = main_run
    px4 = _px4_side("main", actions["t0_epoch"])
    ours_set = {m.get_type() for _, m in ours}
    px4_set = {m.get_type() for _, m in px4}
    assert ours_set <= px4_set, f"sim_link sends what PX4 does not: {ours_set - px4_set}"
    assert px4_set - ours_set == KNOWN_OMITTED
    phases = {p["name"]: (p["start"], p["end"]) for p in actions["phases"]}
    bad = []
    for ph in ("P2_gcs_connect_info_params", "P4c_climb_hover", "P4d_circle", "P5_offboard_loss", "P6_land"):
        a, b = phases[ph]
        for name in DEFAULT_STREAMS:
            want, got = _rate(px4, name, a, b), _rate(ours, name, a, b)
            if not abs(got / want - 1.0) <= 0.4:
                bad.append(f"{ph} {name}: PX4 {want:.2f} Hz, sim_link {got:.2f} Hz")
    a, b = phases["P2_gcs_connect_info_params"][0], phases["P6_land"][1]
    for name in SLOW_STREAMS:
        want, got = _rate(px4, name, a, b), _rate(ours, name, a, b)
        if not abs(got / want - 1.0) <= 0.4:
            bad.append(f"whole run {name}: PX4 {want:.2f} Hz, sim_link {got:.2f} Hz")
    assert not bad, "; ".join(bad)


def test_replies_to_requests_and_parameters_match_px4(main_run):
    gcs, sent, ours, v, actions = main_run
    av = [m for _, m in ours if m.get_type() == "AUTOPILOT_VERSION"]
    assert len(av) == 2 and all(m.capabilities == 0xE8FF and m.flight_sw_version == 0x011000FF for m in av)
    assert [m.get_type() for _, m in ours if m.get_type() in ("AUTOPILOT_VERSION", "COMMAND_ACK")][:2] == [
        "AUTOPILOT_VERSION",
        "COMMAND_ACK",
    ]
    pv = {}
    for _, m in ours:
        if m.get_type() == "PARAM_VALUE":
            pv.setdefault(wire.param_id_str(m.param_id), m)
    summary = load_json("main/summary.json")
    for name in (
        "COM_OF_LOSS_T",
        "COM_OBL_RC_ACT",
        "NAV_RCL_ACT",
        "MIS_TAKEOFF_ALT",
        "MPC_XY_VEL_MAX",
        "MC_YAWRATE_MAX",
    ):
        want = summary["param_request_read"][name]
        m = pv[name]
        assert m.param_type == want["param_type"], name
        assert struct.pack("<f", m.param_value).hex() == want["value_bytes_le"], name
    assert "NO_SUCH_PARAM" not in pv
    first = [m for _, m in ours if m.get_type() == "PARAM_VALUE" and wire.param_id_str(m.param_id) == "_HASH_CHECK"]
    assert first and first[0].param_type == 5 and first[0].param_index == 65535


def test_vehicle_own_gimbal_commands_on_land_and_boot_params_like_px4(main_run):
    gcs, sent, ours, v, actions = main_run
    px4 = _px4_side("main", actions["t0_epoch"])

    def cmds(msgs):
        return [
            (m.command, m.confirmation, m.target_system, m.target_component)
            for _, m in msgs
            if m.get_type() == "COMMAND_LONG"
        ]

    assert cmds(ours) == cmds(px4) and all(c[2:] == (8, 0) for c in cmds(ours))
    t_land_px4 = [t for t, m in px4 if m.get_type() == "COMMAND_LONG"][0]
    t_land = [t for t, m in ours if m.get_type() == "COMMAND_LONG"][0]
    assert abs(t_land - t_land_px4) < 0.2
    boot = [wire.param_id_str(m.param_id) for t, m in ours if m.get_type() == "PARAM_VALUE" and t < 2.0]
    px4_boot = {wire.param_id_str(m.param_id) for t, m in px4 if m.get_type() == "PARAM_VALUE" and t < 2.0}
    assert boot and set(boot) <= px4_boot
