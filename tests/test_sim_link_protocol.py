"""sim_link against a plain pymavlink client over real UDP on 127.0.0.1 (in-process vehicle).

PX4's behaviour (px4-facts.md, px4-capture): identity and custom modes, the double ACK of
DO_SET_MODE, arming refusal before the health checks pass, STATUSTEXT gating, the offboard-loss
failsafe on sim_link's own clock, NaN params, bad bytes counted and dropped, the parameter
protocol, requests, setpoint frames, faults.
"""

from __future__ import annotations

import asyncio
import math
import struct
import time

import numpy as np
import pytest

from groundstation import wire
from groundstation.wire import PX4Mode, Result
from sim_link.client import MavClient
from sim_link.config import EstimatorConfig, FaultConfig, NoiseConfig, PositionReset, SimConfig
from sim_link.server import SimVehicle

NAN = math.nan
QUIET = NoiseConfig(enabled=False)


def cfg(**kw) -> SimConfig:
    base = dict(port=0, speed=2.0, noise=QUIET)
    base.update(kw)
    return SimConfig(**base)


async def connect(v: SimVehicle, sysid: int = 42, compid: int = 191) -> MavClient:
    c = MavClient(sysid, compid, target=(v.cfg.sysid, v.cfg.compid), clock=v.clock, sim_speed=v.cfg.speed)
    c = await c.open(("127.0.0.1", v.port))
    c.heartbeat()
    return c


async def sim_sleep(v: SimVehicle, seconds: float) -> None:
    """Sleep for a duration of the vehicle's simulated time (which lags wall time on a busy host)."""
    target = v.clock() + seconds
    while v.clock() < target:
        await asyncio.sleep(max(0.002, min(0.02, (target - v.clock()) / v.cfg.speed)))


async def until(pred, timeout: float, step: float = 0.02):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        await asyncio.sleep(step)
    return pred()


def texts(c: MavClient) -> list[tuple[int, str, int]]:
    """(severity, joined text, chunks) of every STATUSTEXT received, chunks joined by id."""
    out, cur = [], {}
    for m in c.of_type("STATUSTEXT"):
        key = m.id
        part = m.text if isinstance(m.text, str) else m.text.decode()
        if m.chunk_seq == 0:
            cur[key] = [m.severity, part, 1]
            out.append(cur[key])
        elif key in cur:
            cur[key][1] += part
            cur[key][2] += 1
    return [(s, t, n) for s, t, n in out]


class Streamer:
    """Setpoints at ~50 Hz of simulated time until stopped."""

    def __init__(self, c: MavClient, v: SimVehicle, ned=(0.0, 0.0, -2.0)):
        self.c, self.v, self.ned = c, v, ned
        self.task = None
        self.last_sent_sim = None

    async def _run(self):
        while True:
            self.c.send(self.c.setpoint_msg(self.ned))
            self.last_sent_sim = self.v.clock()
            await asyncio.sleep(0.02 / self.v.cfg.speed)

    def start(self):
        self.task = asyncio.get_running_loop().create_task(self._run())

    async def stop(self):
        self.task.cancel()
        try:
            await self.task
        except asyncio.CancelledError:
            pass


async def offboard_takeoff(v: SimVehicle, c: MavClient, ned=(0.0, 0.0, -2.0)):
    """The capture's sequence: heartbeats, setpoints streamed, ARM, past COM_SPOOLUP_TIME, OFFBOARD
    (PX4's two ACKs). Returns the running Streamer and the OFFBOARD ACKs."""
    c.start_heartbeats(0.3)
    await sim_sleep(v, 2.6)
    s = Streamer(c, v, ned=ned)
    s.start()
    await sim_sleep(v, 1.2)
    assert [a.result for a in await c.command(400, [1, NAN, NAN, NAN, NAN, NAN, NAN])] == [0]
    await sim_sleep(v, 1.5)  # past COM_SPOOLUP_TIME, as in the capture
    return s, await c.command(176, [1, 6, 0, NAN, NAN, NAN, NAN], n_acks=2)


# ---------------------------------------------------------------------------------------------
async def test_boot_identity_streams_before_heartbeat_and_standby():
    async with SimVehicle(cfg(speed=2.0)) as v:
        c = await MavClient(target=(1, 1)).open()
        # A vehicle with no remote and no peer sends nothing: lock on to us by talking first.
        c.dest = ("127.0.0.1", v.port)
        c.send(c.codec.ping_encode(0, 1, 0, 0))
        hb = await c.wait_type("HEARTBEAT", 5.0)
        assert (hb.type, hb.autopilot, hb.base_mode, hb.custom_mode, hb.system_status) == (
            2,
            12,
            29,
            PX4Mode.AUTO_LOITER.custom_mode,
            wire.SystemStatus.UNINIT,
        )
        assert hb.custom_mode == 0x03040000
        first_t = c.msgs[0][0]
        hb_t = c.timed("HEARTBEAT")[0][0]
        assert first_t < hb_t and c.msgs[0][1].get_type() != "HEARTBEAT"
        await c.wait_type("HEARTBEAT", 6.0, cond=lambda m: m.system_status == wire.SystemStatus.STANDBY)
        assert v.clock() >= v.cfg.ready_time
        assert {
            "ATTITUDE",
            "ATTITUDE_QUATERNION",
            "LOCAL_POSITION_NED",
            "ODOMETRY",
            "GLOBAL_POSITION_INT",
            "SYS_STATUS",
            "EXTENDED_SYS_STATE",
            "TIMESYNC",
            "ATTITUDE_TARGET",
            "POSITION_TARGET_LOCAL_NED",
        } <= {m.get_type() for _, m in c.msgs}
        od = c.of_type("ODOMETRY")[-1]
        assert od.frame_id == od.child_frame_id == wire.MAV_FRAME_LOCAL_NED
        assert abs(od.q[0] ** 2 + od.q[1] ** 2 + od.q[2] ** 2 + od.q[3] ** 2 - 1) < 1e-5
        es = c.of_type("EXTENDED_SYS_STATE")[-1]
        assert es.landed_state == wire.LandedState.ON_GROUND
        c.close()


async def test_arming_refused_before_ready_statustext_gated_then_burst():
    async with SimVehicle(cfg(speed=2.0)) as v:
        c = await connect(v)
        await c.wait_type("HEARTBEAT", 5.0)
        acks = await c.command(400, [1, 0, 0, 0, 0, 0, 0])
        assert [a.result for a in acks] == [Result.TEMPORARILY_REJECTED]
        assert (acks[0].target_system, acks[0].target_component) == (42, 191)
        # Force magic does not bypass preflight checks.
        acks = await c.command(400, [1, wire.ARM_FORCE_MAGIC])
        assert [a.result for a in acks] == [Result.TEMPORARILY_REJECTED]
        assert v.clock() < 2.5 and texts(c) == []  # gated: no GCS heartbeat accepted yet
        await sim_sleep(v, 2.6 - v.clock())
        c.heartbeat()  # now a GCS is seen: queued texts burst out
        await until(lambda: len(texts(c)) >= 2, 2.0)
        assert texts(c)[:2] == [(2, "Arming denied: Resolve system health failures first\t", 2)] * 2
        await sim_sleep(v, max(0.0, v.cfg.ready_time - v.clock() + 0.05))
        acks = await c.command(400, [1, NAN, NAN, NAN, NAN, NAN, NAN])
        assert [a.result for a in acks] == [Result.ACCEPTED]
        await c.wait_type("HEARTBEAT", 3.0, cond=lambda m: m.base_mode == 157 and m.system_status == 4)
        acks = await c.command(400, [0])
        assert [a.result for a in acks] == [Result.ACCEPTED]
        await c.wait_type("HEARTBEAT", 3.0, cond=lambda m: m.base_mode == 29 and m.system_status == 3)
        assert [t for _, t, _ in texts(c)][2:] == ["Armed by external command\t", "Disarmed by external command\t"]
        st = v.stats()
        assert [(arm, why) for _, arm, why in st.arm_events] == [
            (True, "external command"),
            (False, "external command"),
        ]
        assert st.state_changing["COMMAND_LONG:400"] == 4
        c.close()


async def test_set_mode_double_ack_offboard_needs_a_stream_posctl_needs_rc():
    async with SimVehicle(cfg(speed=2.0, ready_time=0.5)) as v:
        c = await connect(v)
        await c.wait_type("HEARTBEAT", 5.0)
        await sim_sleep(v, 2.6 - v.clock())
        c.heartbeat()
        acks = await c.command(176, [1, 6, 0, NAN, NAN, NAN, NAN], n_acks=2)
        assert [a.result for a in acks] == [Result.ACCEPTED, Result.TEMPORARILY_REJECTED]
        acks = await c.command(176, [1, 3, 0], n_acks=2)  # POSCTL without RC
        assert [a.result for a in acks] == [Result.ACCEPTED, Result.TEMPORARILY_REJECTED]
        acks = await c.command(176, [1, 4, 6], n_acks=2)  # AUTO.LAND
        assert [a.result for a in acks] == [Result.ACCEPTED, Result.ACCEPTED]
        hb = await c.wait_type("HEARTBEAT", 3.0, cond=lambda m: m.custom_mode == 0x06040000)
        assert hb.base_mode == 29
        acks = await c.command(176, [1, 4, 3], n_acks=2)  # AUTO.LOITER
        assert [a.result for a in acks] == [Result.ACCEPTED, Result.ACCEPTED]
        acks = await c.command(176, [1, 42, 0], n_acks=2)  # no such mode
        assert [a.result for a in acks] == [Result.ACCEPTED, Result.DENIED]
        acks = await c.command(31337, [0])  # unknown command
        assert [a.result for a in acks] == [Result.UNSUPPORTED]
        await sim_sleep(v, 0.3)
        assert texts(c) == []  # no STATUSTEXT for rejections
        # A setpoint stream makes OFFBOARD available (even disarmed: STANDBY then).
        s = Streamer(c, v)
        s.start()
        await sim_sleep(v, 0.5)
        acks = await c.command(176, [1, 6, 0], n_acks=2)
        assert [a.result for a in acks] == [Result.ACCEPTED, Result.ACCEPTED]
        hb = await c.wait_type("HEARTBEAT", 3.0, cond=lambda m: m.custom_mode == 0x00060000)
        assert hb.base_mode == 17 and hb.system_status == wire.SystemStatus.STANDBY
        await s.stop()
        # Without the stream the disarmed vehicle's OFFBOARD cannot run: UNINIT.
        await c.wait_type(
            "HEARTBEAT", 4.0, cond=lambda m: m.custom_mode == 0x00060000 and m.system_status == wire.SystemStatus.UNINIT
        )
        c.close()


async def test_offboard_takeoff_loss_failsafe_timing_then_land_and_disarm():
    """The capture's sequence: stream, arm, OFFBOARD, take off; stop streaming -> POSCTL +
    CRITICAL, descending at MPC_LAND_SPEED; land -> landed -> disarmed by landing -> OFFBOARD UNINIT."""
    async with SimVehicle(cfg(speed=3.0, ready_time=1.0)) as v:
        c = await connect(v)
        s, acks = await offboard_takeoff(v, c)
        assert [a.result for a in acks] == [Result.ACCEPTED, Result.ACCEPTED]
        t_switch = v.stats().mode_transitions[-1].t
        hb = await c.wait_type("HEARTBEAT", 3.0, cond=lambda m: m.custom_mode == 0x00060000)
        assert hb.base_mode == 145 and hb.system_status == wire.SystemStatus.ACTIVE
        await c.wait_type("EXTENDED_SYS_STATE", 5.0, cond=lambda m: m.landed_state == 2)
        st = v.stats()
        t_takeoff = [t for t, sev, txt in st.statustexts if txt == "Takeoff detected"][0]
        assert abs((t_takeoff - t_switch) - 0.85) < 0.1
        # climbs to the setpoint (z down -2 m)
        await c.wait_type("LOCAL_POSITION_NED", 12.0, cond=lambda m: m.z < -1.8)
        # ATTITUDE_TARGET carries the policy's input u: near hover, thrust = c MPC_THR_HOVER / g.
        at = c.of_type("ATTITUDE_TARGET")[-1]
        assert 0.45 < at.thrust < 0.6 and max(map(abs, (at.body_roll_rate, at.body_pitch_rate))) < 0.5
        await s.stop()
        last_sp = s.last_sent_sim
        await c.wait_type("STATUSTEXT", 4.0, cond=lambda m: m.text.startswith("Failsafe activated"))
        hb = await c.wait_type("HEARTBEAT", 3.0, cond=lambda m: m.custom_mode == 0x00030000)
        assert hb.base_mode == 209 and hb.system_status == wire.SystemStatus.CRITICAL
        st = v.stats()
        (fs,) = st.failsafes
        assert fs.kind == "offboard_loss" and fs.mode == "POSCTL"
        # Measured on sim_link's clock: within 0.2 s of COM_OF_LOSS_T (PX4: +0.14..0.24 s).
        assert abs(fs.delay_s - 1.0) <= 0.2 and fs.delay_s > 1.0
        # The vehicle stamps the last setpoint when its loop reads it: not before the test sent it
        # (the one before would be 0.02 s earlier) and after it by the delivery latency, which a
        # busy 2-core CI machine stretched to 0.058 s of simulated time (19 ms of wall time at speed 3).
        assert -0.005 <= fs.last_setpoint_t - last_sp < 0.25
        # Descends at MPC_LAND_SPEED 0.7 m/s without holding x/y (RC absent).
        await sim_sleep(v, 1.0)
        vz = [m.vz for m in c.of_type("LOCAL_POSITION_NED")[-10:]]
        assert 0.55 < float(np.mean(vz)) < 0.85
        pt = c.of_type("POSITION_TARGET_LOCAL_NED")[-1]
        assert pt.type_mask == 31 and abs(pt.vz - 0.7) < 1e-5
        # OFFBOARD again with no setpoints for > 1 s: ACCEPTED then TEMPORARILY_REJECTED.
        acks = await c.command(176, [1, 6, 0], n_acks=2)
        assert [a.result for a in acks] == [Result.ACCEPTED, Result.TEMPORARILY_REJECTED]
        acks = await c.command(21, [NAN] * 7)
        assert [a.result for a in acks] == [Result.ACCEPTED]
        await c.wait_type("HEARTBEAT", 3.0, cond=lambda m: m.custom_mode == 0x06040000 and m.system_status == 4)
        await c.wait_type("STATUSTEXT", 12.0, cond=lambda m: m.text.startswith("Landing detected"))
        await c.wait_type("STATUSTEXT", 5.0, cond=lambda m: m.text.startswith("Disarmed by landing"))
        # PX4 falls back to the last user-selected mode, OFFBOARD, which cannot run: UNINIT.
        hb = await c.wait_type("HEARTBEAT", 3.0, cond=lambda m: not m.base_mode & 128)
        assert (hb.base_mode, hb.custom_mode, hb.system_status) == (17, 0x00060000, 0)
        body = [t for _, t, _ in texts(c)]
        assert body[-4:] == [
            "Failsafe activated\t",
            "Landing at current position\t",
            "Landing detected\t",
            "Disarmed by landing\t",
        ]
        st = v.stats()
        assert [m.to_mode for m in st.mode_transitions] == ["OFFBOARD", "POSCTL", "AUTO.LAND", "OFFBOARD"]
        assert [m.reason for m in st.mode_transitions] == ["command", "failsafe", "command", "disarm"]
        assert st.setpoints_valid > 50 and st.setpoints_invalid == 0
        assert sum(st.setpoints_per_second) == st.setpoints_valid
        c.close()


@pytest.mark.parametrize("action, mode", [(4, "AUTO.LAND"), (5, "AUTO.LOITER")])
async def test_offboard_loss_action_is_taken_from_com_obl_rc_act(action, mode):
    params = (("COM_OBL_RC_ACT", action), ("COM_OF_LOSS_T", 0.5))
    async with SimVehicle(cfg(speed=3.0, ready_time=0.5, params=params)) as v:
        c = await connect(v)
        s = Streamer(c, v, ned=(0.0, 0.0, -1.5))
        s.start()
        await sim_sleep(v, 1.0)
        assert [a.result for a in await c.command(400, [1])] == [0]
        assert [a.result for a in await c.command(176, [1, 6, 0], n_acks=2)] == [0, 0]
        await c.wait_type("LOCAL_POSITION_NED", 12.0, cond=lambda m: m.z < -1.3)
        await sim_sleep(v, 0.5)
        await s.stop()
        hb = await c.wait_type("HEARTBEAT", 4.0, cond=lambda m: m.custom_mode == PX4Mode.from_label(mode).custom_mode)
        assert hb.system_status == wire.SystemStatus.CRITICAL
        (fs,) = v.stats().failsafes
        assert fs.mode == mode and abs(fs.delay_s - 0.5) <= 0.2
        z0 = c.of_type("LOCAL_POSITION_NED")[-1].z
        await sim_sleep(v, 1.5)
        z1 = c.of_type("LOCAL_POSITION_NED")[-1].z
        if mode == "AUTO.LOITER":
            assert abs(z1 - z0) < 0.15  # holds position
        else:
            assert z1 - z0 > 0.5  # descends (NED z grows)
        c.close()


async def test_bad_bytes_are_counted_and_dropped_and_nan_params_accepted():
    async with SimVehicle(cfg(speed=2.0, ready_time=0.5)) as v:
        c = await connect(v)
        await c.wait_type("HEARTBEAT", 5.0)
        c.send_raw(b"\x00\x13garbage that is not mavlink at all" * 3)
        good = c.command_long_msg(512, [148, NAN, NAN, NAN, NAN, NAN, NAN]).pack(c.codec)
        c.send_raw(good[:-5])  # truncated
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        bad_crc[-2] ^= 0xFF
        c.send_raw(bytes(bad_crc))  # bad CRC
        c.codec.seq += 1
        c.send(c.codec.command_long_encode(99, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))  # other system
        c.send(c.codec.command_long_encode(1, 77, 400, 0, 1, 0, 0, 0, 0, 0, 0))  # other component
        c.send(c.codec.set_position_target_local_ned_encode(0, 99, 1, 1, 0, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0))
        await sim_sleep(v, 0.2)
        # Still alive and answering: REQUEST_MESSAGE(AUTOPILOT_VERSION) with NaN params 2-7.
        n0 = len(c.msgs)
        acks = await c.command(512, [148, NAN, NAN, NAN, NAN, NAN, NAN])
        assert [a.result for a in acks] == [Result.ACCEPTED]
        later = [m.get_type() for _, m in c.msgs[n0:]]
        assert later.index("AUTOPILOT_VERSION") < later.index("COMMAND_ACK")
        av = c.of_type("AUTOPILOT_VERSION")[-1]
        assert av.capabilities == 0xE8FF and av.flight_sw_version == 0x011000FF
        acks = await c.command(512, [242, NAN, NAN, NAN, NAN, NAN, NAN])
        assert [a.result for a in acks] == [Result.ACCEPTED]
        hp = c.of_type("HOME_POSITION")[-1]
        assert abs(hp.latitude * 1e-7 - v.cfg.home_lat) < 1e-6
        acks = await c.command(520, [1])
        assert [a.result for a in acks] == [Result.ACCEPTED] and len(c.of_type("AUTOPILOT_VERSION")) == 2
        st = v.stats()
        assert st.bad["garbage"] >= 1 and st.bad["truncated"] == 1 and st.bad["bad_crc"] == 1
        assert st.bad["wrong_target"] == 3
        assert "COMMAND_LONG:400" not in st.state_changing  # wrongly addressed: never acted on
        assert st.setpoints_valid == 0 and not st.arm_events
        assert st.read_only["COMMAND_LONG:512"] == 2 and st.read_only["COMMAND_LONG:520"] == 1
        c.close()


async def test_parameters_bytewise_hash_first_unknown_silent_set_takes_effect():
    async with SimVehicle(cfg(speed=2.0, ready_time=0.5)) as v:
        c = await connect(v)
        await c.wait_type("HEARTBEAT", 5.0)

        async def read(name):
            c.send(c.codec.param_request_read_encode(1, 1, name.encode(), -1))
            return await c.wait_type("PARAM_VALUE", 1.5, cond=lambda m: wire.param_id_str(m.param_id) == name)

        p = await read("COM_OBL_RC_ACT")
        assert p.param_type == 6 and struct.pack("<f", p.param_value) == b"\x00\x00\x00\x00"
        p = await read("NAV_RCL_ACT")
        assert p.param_type == 6 and struct.pack("<f", p.param_value) == b"\x02\x00\x00\x00"
        p = await read("MPC_XY_VEL_MAX")
        assert p.param_type == 9 and p.param_value == 12.0
        p = await read("COM_OF_LOSS_T")
        assert p.param_type == 9 and p.param_value == 1.0
        with pytest.raises(asyncio.TimeoutError):
            await read("NO_SUCH_PARAM")
        n0 = len(c.msgs)
        c.send(c.codec.param_request_list_encode(1, 1))
        assert await until(lambda: len(c.of_type("PARAM_VALUE")) >= 4 + 1 + v.params.count, 3.0)
        lst = [m for _, m in c.msgs[n0:] if m.get_type() == "PARAM_VALUE"]
        assert wire.param_id_str(lst[0].param_id) == "_HASH_CHECK"
        assert lst[0].param_type == 5 and lst[0].param_index == 65535
        rest = lst[1:]
        assert [m.param_index for m in rest] == list(range(v.params.count))
        assert all(m.param_count == v.params.count for m in lst)
        names = {wire.param_id_str(m.param_id) for m in rest}
        from planner.params import PX4CascadeParams

        assert set(PX4CascadeParams.names()) <= names
        assert {
            "COM_OF_LOSS_T",
            "COM_OBL_RC_ACT",
            "NAV_RCL_ACT",
            "MIS_TAKEOFF_ALT",
            "COM_DISARM_LAND",
            "COM_DISARM_PRFLT",
            "MPC_LAND_SPEED",
            "MPC_TKO_RAMP_T",
            "COM_SPOOLUP_TIME",
        } <= names
        # PARAM_SET: an integer bytewise, a controller float that rebuilds the onboard controller.
        c.send(c.codec.param_set_encode(1, 1, b"COM_OBL_RC_ACT", wire.encode_param_value(4, 6), 6))
        pv = await c.wait_type("PARAM_VALUE", 3.0, cond=lambda m: wire.param_id_str(m.param_id) == "COM_OBL_RC_ACT")
        assert wire.decode_param_value(pv.param_value, 6) == 4 and v.params["COM_OBL_RC_ACT"] == 4
        c.send(c.codec.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 2.0, 9))
        pv = await c.wait_type("PARAM_VALUE", 3.0, cond=lambda m: wire.param_id_str(m.param_id) == "MPC_XY_VEL_MAX")
        assert pv.param_value == 2.0
        assert await until(lambda: v._physics.spec.policy.px4.MPC_XY_VEL_MAX == 2.0, 20.0, 0.1)
        # An out-of-range value is refused: the answer carries the unchanged value.
        c.send(c.codec.param_set_encode(1, 1, b"MPC_THR_HOVER", 1.5, 9))
        pv = await c.wait_type("PARAM_VALUE", 3.0, cond=lambda m: wire.param_id_str(m.param_id) == "MPC_THR_HOVER")
        assert pv.param_value == 0.5
        st = v.stats()
        assert st.state_changing["PARAM_SET"] == 3 and st.read_only["PARAM_REQUEST_LIST"] == 1
        assert [(n, val) for _, n, val in st.params_set] == [("COM_OBL_RC_ACT", 4), ("MPC_XY_VEL_MAX", 2.0)]
        c.close()


async def test_controller_parameter_changes_the_flight():
    """MPC_XY_VEL_MAX (a boot parameter here; set over MAVLink in the test above) limits the horizontal speed of the onboard controller."""
    async with SimVehicle(cfg(speed=3.0, ready_time=0.5, params=(("MPC_XY_VEL_MAX", 2.0),))) as v:
        c = await connect(v)
        s = Streamer(c, v, ned=(0.0, 0.0, -1.5))
        s.start()
        await sim_sleep(v, 1.0)
        await c.command(400, [1])
        await c.command(176, [1, 6, 0], n_acks=2)
        await c.wait_type("LOCAL_POSITION_NED", 12.0, cond=lambda m: m.z < -1.3)
        s.ned = (30.0, 0.0, -1.5)
        await sim_sleep(v, 6.0)
        speeds = [math.hypot(m.vx, m.vy) for m in c.of_type("LOCAL_POSITION_NED")[-40:]]
        assert 1.5 < max(speeds) < 2.5  # capped at ~2 m/s (it would reach ~8 m/s at 12)
        await s.stop()
        c.close()


async def test_timesync_ping_message_interval_and_requests():
    async with SimVehicle(cfg(speed=1.0, ready_time=0.5)) as v:
        c = await connect(v)
        await c.wait_type("HEARTBEAT", 5.0)
        c.send(c.codec.timesync_encode(0, 123456789))
        ts = await c.wait_type("TIMESYNC", 3.0, cond=lambda m: m.ts1 == 123456789)
        assert ts.tc1 > 0 and abs(ts.tc1 * 1e-9 - v.clock()) < 0.1
        own = [m for m in c.of_type("TIMESYNC") if m.tc1 == 0]
        assert own and all(m.ts1 > 0 for m in own)  # PX4-initiated requests
        c.send(c.codec.ping_encode(777, 5, 0, 0))
        pg = await c.wait_type("PING", 3.0, cond=lambda m: m.target_system == 42)
        assert (pg.time_usec, pg.seq, pg.target_component) == (777, 5, 191)
        # SET_MESSAGE_INTERVAL: ATTITUDE to 10 Hz, ODOMETRY off
        acks = await c.command(511, [30, 100000])
        assert [a.result for a in acks] == [Result.ACCEPTED]
        acks = await c.command(511, [331, -1])
        assert [a.result for a in acks] == [Result.ACCEPTED]
        t0 = v.clock()
        await asyncio.sleep(1.5)
        n_att = len(c.of_type("ATTITUDE", since=t0 + 0.2))
        n_odo = len(c.of_type("ODOMETRY", since=t0 + 0.2))
        assert 10 <= n_att <= 16 and n_odo == 0
        acks = await c.command(511, [31337, 1000])
        assert [a.result for a in acks] == [Result.UNSUPPORTED]
        c.close()


async def test_setpoint_frames_force_bit_nan_fields_and_private_jerk():
    async with SimVehicle(cfg(speed=2.0, ready_time=0.5)) as v:
        c = await connect(v)
        await c.wait_type("HEARTBEAT", 5.0)
        await sim_sleep(v, 2.6 - v.clock())
        c.heartbeat()
        await sim_sleep(v, 0.1)
        c.send(c.setpoint_msg(frame=wire.MAV_FRAME_LOCAL_ENU))
        c.send(c.setpoint_msg(type_mask=wire.TM_FORCE))
        c.send(c.setpoint_msg(type_mask=wire.TM_POS | wire.TM_VEL | wire.TM_ACC))  # nothing to fly
        await until(lambda: len(texts(c)) >= 2, 2.0)
        assert texts(c) == [
            (2, "SET_POSITION_TARGET_LOCAL_NED coordinate frame 4 unsupported\t", 2),
            (2, "SET_POSITION_TARGET_LOCAL_NED force not supported\t", 1),
        ]
        st = v.stats()
        assert st.setpoints_invalid == 3 and st.setpoints_valid == 0
        # Invalid setpoints are no stream: OFFBOARD is refused.
        acks = await c.command(176, [1, 6, 0], n_acks=2)
        assert [a.result for a in acks] == [Result.ACCEPTED, Result.TEMPORARILY_REJECTED]
        # Valid ones: velocity only (position ignored), NaN yaw; with the private jerk + seq.
        for k in (0, 1, 2, 5):  # seq 3, 4 skipped
            c.send(
                c.setpoint_msg(
                    ned_pos=(NAN, NAN, NAN),
                    type_mask=wire.TM_POS | wire.TM_YAW,
                    vel=(0.5, 0.0, 0.0),
                    time_boot_ms=1000 + k,
                )
            )
            c.send(c.codec.gs_setpoint_jerk_encode(1000 + k, k, 0.01 * k, 0.1, 0.2, 0.3, 1, 1))
            c.send(c.codec.gs_setpoint_seq_encode(1000 + k, k, 0.01 * k, 1, 1))
            await sim_sleep(v, 0.02)
        await sim_sleep(v, 0.1)
        st = v.stats()
        assert st.setpoints_valid == 4 and st.setpoints_jerk_matched == 4 and st.setpoints_skipped == 2
        sp = v.vehicle.last_sp
        assert np.allclose(sp.r[9:12], wire.ned_to_enu([0.1, 0.2, 0.3]), atol=1e-6)
        assert np.isnan(sp.r[0:3]).all() and np.isnan(sp.r[12])
        assert np.allclose(sp.r[3:6], [0.0, 0.5, 0.0])  # 0.5 m/s north = +y in ENU
        acks = await c.command(176, [1, 6, 0], n_acks=2)
        assert [a.result for a in acks] == [Result.ACCEPTED, Result.ACCEPTED]
        c.close()


async def test_rc_mode_switch_takes_the_mode_and_preflight_auto_disarm():
    params = (("COM_DISARM_PRFLT", 2.0),)
    async with SimVehicle(cfg(speed=2.0, ready_time=0.5, params=params)) as v:
        c = await connect(v)
        c.start_heartbeats(0.5)
        await c.wait_type("HEARTBEAT", 5.0)
        await sim_sleep(v, 2.6 - v.clock())
        assert [a.result for a in await c.command(400, [1])] == [0]
        await c.wait_type("STATUSTEXT", 5.0, cond=lambda m: m.text.startswith("Disarmed by auto preflight"))
        (arm, disarm) = v.stats().arm_events
        assert 2.0 <= disarm[0] - arm[0] <= 2.1
        assert v.trigger_rc_mode_switch("POSCTL")
        hb = await c.wait_type("HEARTBEAT", 3.0, cond=lambda m: m.custom_mode == 0x00030000)
        assert hb.system_status == wire.SystemStatus.STANDBY  # RC present now: POSCTL can run
        st = v.stats()
        assert st.mode_transitions[-1].reason == "rc" and st.mode_transitions[-1].to_mode == "POSCTL"
        c.close()


async def test_takeoff_command_climbs_to_mis_takeoff_alt_then_loiter():
    async with SimVehicle(cfg(speed=3.0, ready_time=0.5, params=(("MIS_TAKEOFF_ALT", 1.5),))) as v:
        c = await connect(v)
        await c.wait_type("HEARTBEAT", 5.0)
        assert [a.result for a in await c.command(400, [1])] == [0]
        assert [a.result for a in await c.command(22, [NAN] * 7)] == [0]
        await c.wait_type("HEARTBEAT", 3.0, cond=lambda m: m.custom_mode == 0x02040000)
        await c.wait_type("EXTENDED_SYS_STATE", 5.0, cond=lambda m: m.landed_state == wire.LandedState.TAKEOFF)
        await c.wait_type("HEARTBEAT", 15.0, cond=lambda m: m.custom_mode == 0x03040000)
        z = c.of_type("LOCAL_POSITION_NED")[-1].z
        assert -1.7 < z < -1.3
        gp = c.of_type("GLOBAL_POSITION_INT")[-1]
        assert 1300 < gp.relative_alt < 1700
        c.close()


async def test_heading_realignment_after_takeoff_like_ekf2():
    """PX4's EKF2 realigns its heading 5.7-5.8 s after "Takeoff detected" (px4-flights): ODOMETRY's
    reset_counter goes 13 -> 14, the estimated yaw jumps, the position stays continuous. The ground
    station's classifier (an independent reading of the same messages) calls it a heading reset."""
    from groundstation.vehicle.estimator_reset import classify_reset

    async with SimVehicle(cfg(speed=3.0, ready_time=1.0, seed=3)) as v:
        c = await connect(v)
        s, _ = await offboard_takeoff(v, c)
        await c.wait_type("EXTENDED_SYS_STATE", 5.0, cond=lambda m: m.landed_state == 2)
        t_takeoff = [t for t, sev, txt in v.stats().statustexts if txt == "Takeoff detected"][0]
        await c.wait_type("ODOMETRY", 20.0, cond=lambda m: m.reset_counter == 14)
        await sim_sleep(v, 0.3)
        await s.stop()
        ((t_r, jump_deg),) = v.stats().heading_resets
        assert abs((t_r - t_takeoff) - 5.75) < 0.05
        assert 2.0 <= abs(jump_deg) <= 20.0
        od = c.of_type("ODOMETRY")
        k = next(i for i, m in enumerate(od) if m.reset_counter == 14)
        assert all(m.reset_counter == 13 for m in od[:k])
        m0, m1 = od[k - 1], od[k]

        def yaw(m):  # NED yaw of the FRD body; the ENU yaw is its mirror (the jump flips sign)
            w, x, y, z = m.q
            return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))

        r = classify_reset(
            0.0, 13, 14, m0.time_usec, [m0.x, m0.y, m0.z], [m0.vx, m0.vy, m0.vz], yaw(m0), m0.yawspeed,
            m1.time_usec, [m1.x, m1.y, m1.z], [m1.vx, m1.vy, m1.vz], yaw(m1),
        )  # fmt: skip
        assert r.classified and r.moved(0.25) == ("heading",)
        assert math.degrees(-r.heading_jump_rad) == pytest.approx(jump_deg, abs=1.0)  # NED yaw = -ENU yaw
        c.close()


async def test_faults_link_loss_position_reset_estimator_loss_are_seeded_and_visible():
    faults = FaultConfig(
        loss_tx=0.3, position_reset=(PositionReset(1.0, (2.0, 0.0, 0.0)),), estimator_loss=((2.0, 2.5),)
    )
    # EKF2's counters as PX4's, without its position wander: the 2 m jump is measured to 1 cm.
    still = EstimatorConfig(**{k: 0.0 for k in ("bias_xy_m", "bias_z_m", "ground_xy_std_m", "ground_z_std_m")})
    async with SimVehicle(cfg(speed=2.0, faults=faults, seed=7, estimator=still)) as v:
        c = await connect(v)
        await sim_sleep(v, 3.0)
        st = v.stats()
        sent, dropped = st.tx_messages, st.tx_dropped_by_fault
        assert 0.2 < dropped / (sent + dropped) < 0.4
        od = c.of_type("ODOMETRY")
        # PX4's EKF2 counters sum to 13 once it has initialised after boot (px4-flights).
        before = [m for m in od if m.reset_counter == 13]
        after = [m for m in od if m.reset_counter == 14]
        assert before and after and st.position_resets == 1
        assert abs(after[-1].y - before[-1].y - 2.0) < 0.01  # +2 m east = NED y
        # estimator loss: no position messages for 0.5 s of sim time
        tl = [m.time_boot_ms / 1000 for m in c.of_type("LOCAL_POSITION_NED")]
        assert not any(2.05 < t < 2.45 for t in tl) and any(t > 2.6 for t in tl)
        c.close()
    from sim_link.faults import LinkFaults

    a, b = LinkFaults(faults, 7), LinkFaults(faults, 7)
    assert [a.drop("tx", 0.0) for _ in range(200)] == [b.drop("tx", 0.0) for _ in range(200)]


async def test_link_cut_silences_both_directions():
    faults = FaultConfig(link_cut=((1.0, 2.0),))
    async with SimVehicle(cfg(speed=2.0, faults=faults)) as v:
        c = await connect(v)
        await sim_sleep(v, 1.1)
        c.send(c.codec.ping_encode(1, 1, 0, 0))
        await sim_sleep(v, 0.8)
        ts = [m.time_boot_ms / 1000 for m in c.of_type("ATTITUDE")]
        assert not any(1.0 <= t < 2.0 for t in ts) and any(t < 1.0 for t in ts)
        assert v.stats().rx_dropped_by_fault == 1
        await sim_sleep(v, 0.4)
        assert c.of_type("ATTITUDE")[-1].time_boot_ms > 2000
        c.close()


async def test_fuzzed_input_never_crashes_the_vehicle():
    """Random bytes, bit-flipped packets and valid messages with extreme field values."""
    rng = np.random.default_rng(3)
    async with SimVehicle(cfg(speed=2.0, ready_time=0.5)) as v:
        c = await connect(v)
        await c.wait_type("HEARTBEAT", 5.0)
        templates = [
            c.setpoint_msg((1e30, -1e30, float("inf")), vel=(NAN, 1e38, 0.0), yaw=1e30, yaw_rate=-1e30),
            c.command_long_msg(22, [NAN] * 6 + [1e30]),
            c.command_long_msg(176, [1, 1e9, -5]),
            c.command_long_msg(511, [30, 1e-9]),
            c.command_long_msg(512, [1e12]),
            c.codec.param_set_encode(1, 1, b"MPC_XY_P", float("nan"), 9),
            c.codec.param_set_encode(1, 1, b"COM_OBL_RC_ACT", 1e30, 6),
            c.codec.param_request_read_encode(1, 1, b"", 30000),
            c.codec.gs_setpoint_jerk_encode(0, 0, 0.0, 1e30, NAN, 0.0, 1, 1),
            c.codec.timesync_encode(0, -1),
        ]
        for i in range(400):
            kind = i % 3
            if kind == 0:
                c.send_raw(rng.integers(0, 256, rng.integers(1, 300), dtype=np.uint8).tobytes())
            else:
                buf = bytearray(templates[i % len(templates)].pack(c.codec))
                if kind == 2:
                    for _ in range(3):
                        buf[rng.integers(0, len(buf))] ^= 1 << int(rng.integers(0, 8))
                c.send_raw(bytes(buf))
            if i % 50 == 0:
                await asyncio.sleep(0.01)
        await sim_sleep(v, 0.5)
        assert v.error is None and not v._task.done()
        c.send(c.codec.ping_encode(99, 9, 0, 0))
        await c.wait_type("PING", 3.0, cond=lambda m: m.seq == 9)
        st = v.stats()
        assert st.bad.get("handler_error", 0) == 0 and st.bad.get("telemetry_error", 0) == 0
        assert st.bad_total > 100
        od = c.of_type("LOCAL_POSITION_NED")[-1]
        assert all(math.isfinite(x) for x in (od.x, od.y, od.z, od.vx, od.vy, od.vz))
        c.close()


async def test_a_stalled_vehicle_loses_the_time_instead_of_making_it_up():
    """PX4 SITL on a starved host: its clock falls behind real time (0.44-0.99 x seen) and stays
    behind. sim_link did the opposite: it made the missed control steps up on its absolute
    deadlines, flying the backlog's physics at once (under setpoints that could not change
    meanwhile) and sending its telemetry in one burst stamped in the past. A 0.5 s stall of the
    vehicle's own loop must now cost 0.5 s of simulated time, said in its stats."""
    async with SimVehicle(cfg(speed=1.0, ready_time=0.5)) as v:
        c = await connect(v)
        await c.wait_type("HEARTBEAT", 5.0)
        await asyncio.sleep(0.5)
        lag0, lost0, late0 = v.wall_elapsed() - v.clock(), v.stats().clock_lost_s, v.stats().late_ticks
        time.sleep(0.5)  # the vehicle's event loop (this one) is blocked: no control step runs
        await asyncio.sleep(1.0)
        lag1, st = v.wall_elapsed() - v.clock(), v.stats()
        assert st.clock_lost_s - lost0 == pytest.approx(0.5, abs=0.1)
        assert lag1 - lag0 == pytest.approx(0.5, abs=0.1)
        assert st.late_ticks - late0 >= 1
        c.close()


def test_sequence_losses_are_counted_as_px4_counts_them():
    """sim_link's rx_seq_lost is PX4 v1.16's update_rx_stats, quirks included: a wrap is no loss,
    a gap of n is n, a repeat reads as 254, each source on its own."""
    from sim_link.stats import RxSequence

    rx = RxSequence()
    for seq in (250, 251, 252, 253, 254, 255, 0, 1):  # wraps: nothing lost
        rx.add(1, 1, seq)
    rx.add(1, 1, 5)  # 2, 3, 4 lost
    rx.add(1, 1, 5)  # a repeat: PX4 reads seq < expected as (5 + 255) - 6
    for seq in (0, 0, 0):  # a sender that never advances: 254 per message after the first
        rx.add(2, 190, seq)
    assert rx.lost_by_source() == {"1/1": 3 + 254, "2/190": 2 * 254}
    assert rx.received_by_source() == {"1/1": 10, "2/190": 3}
