"""The link: URLs, identity, a real PX4 capture replayed over UDP, a serial line over a pty, and
commands/parameters against sim_link run as a separate process."""

from __future__ import annotations

import asyncio
import os
import socket
import time

import pytest
from px4capture import tlog_packets

from groundstation import wire
from groundstation.flight.rehearsal import SimLinkProcess
from groundstation.vehicle.commands import Commands, ParamError
from groundstation.vehicle.link import GCSIdentity, Link, LinkError, LinkURL, parse_url


# ---------------------------------------------------------------------------------------------
# URLs and identity
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "url, want",
    [
        ("udp://127.0.0.1:14540", LinkURL("udpin", "127.0.0.1", 14540)),
        ("udpin://:14541", LinkURL("udpin", "0.0.0.0", 14541)),
        ("udpout://10.0.0.2:14550", LinkURL("udpout", "10.0.0.2", 14550)),
        ("serial:///dev/ttyUSB0:921600", LinkURL("serial", device="/dev/ttyUSB0", baud=921600)),
        ("serial:///dev/ttyACM0?baud=115200", LinkURL("serial", device="/dev/ttyACM0", baud=115200)),
        ("serial:///dev/ttyS1", LinkURL("serial", device="/dev/ttyS1", baud=57600)),
    ],
)
def test_parse_url(url, want):
    assert parse_url(url) == want


@pytest.mark.parametrize(
    "url, words",
    [
        ("", "empty"),
        ("tcp://1.2.3.4:5760", "expected"),
        ("udp://127.0.0.1", "expected"),
        ("udp://127.0.0.1:70000", "out of range"),
        ("udpout://:14550", "needs a host"),
        ("serial:///dev/ttyUSB0:12345", "unsupported baud"),
    ],
)
def test_bad_urls_get_one_line_errors(url, words):
    with pytest.raises(LinkError) as e:
        parse_url(url)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_identity_refuses_qgc_and_mavsdk():
    for sysid, compid in ((255, 190), (245, 190)):
        with pytest.raises(ValueError):
            GCSIdentity(sysid, compid)
    assert GCSIdentity().sysid not in (255, 245)


async def test_port_in_use_is_a_link_error():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        with pytest.raises(LinkError, match="cannot open"):
            async with Link(f"udp://127.0.0.1:{s.getsockname()[1]}"):
                pass
    finally:
        s.close()


async def test_receive_times_are_arrival_times_not_read_times():
    """A datagram that waits while the event loop is blocked is timed when it arrived: the clock
    rate, TIMESYNC's round trip and the odometry age must not carry the ground station's own
    lateness (a rehearsal's first second looked 0.06-1.0 s "in transport" when timed at read)."""
    pkts = list(tlog_packets("main/px4_to_gcs.tlog"))[:400]
    async with Link("udp://127.0.0.1:0", GCSIdentity(42, 191), target_system=8, target_component=1) as link:
        times = []
        link.on_receive.append(lambda msg, t: times.append(t))
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        dest = ("127.0.0.1", link.local_port)
        for pkt in pkts[:200]:
            tx.sendto(pkt, dest)
        t_sent = time.monotonic()
        time.sleep(0.4)  # the event loop is blocked: nothing is read for 0.4 s
        t_unblocked = time.monotonic()
        for _ in range(200):
            await asyncio.sleep(0.005)
            if link.stats.rx_datagrams >= 200:
                break
        tx.close()
    assert link.stats.rx_datagrams == 200 and link.stats.rx_time_source == "kernel"
    assert link.stats.rx_unstamped == 0
    assert times and max(times) <= t_sent + 0.05  # arrived before the block ended, and said so
    assert link.stats.rx_read_delay_max_s >= 0.8 * (t_unblocked - t_sent)
    assert t_unblocked <= link.stats.rx_read_delay_max_at <= time.monotonic()  # when it was read


async def test_a_second_vehicle_that_speaks_first_is_not_taken_for_ours():
    """The link sends everything to the address it learns its peer from. A second vehicle (sysid 2)
    sending first must not become the peer: the peer is the first sender of OUR vehicle's messages,
    and the other one is counted, never answered."""
    async with Link("udp://127.0.0.1:0", GCSIdentity(42, 191), target_system=1) as link:
        dest = ("127.0.0.1", link.local_port)
        impostor, ours = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
        for s in (impostor, ours):
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
        c2, c1 = wire.make_codec(2, 1), wire.make_codec(1, 1)
        for _ in range(5):
            impostor.sendto(c2.heartbeat_encode(2, 12, 157, 393216, 4, 3).pack(c2), dest)
        await asyncio.sleep(0.2)
        assert link.peer is None and link.stats.rx_before_peer == 5 and link.stats.rx_other_systems == {2: 5}
        ours.sendto(c1.heartbeat_encode(2, 12, 157, 393216, 4, 3).pack(c1), dest)
        assert await link.wait_heartbeat(3.0)
        assert link.peer == ours.getsockname()
        link.send(link.codec.ping_encode(1, 2, 0, 0))
        await asyncio.sleep(0.2)
        assert len(ours.recv(4096)) > 0
        with pytest.raises(BlockingIOError):
            impostor.recv(4096)  # nothing ever went to the other vehicle
        impostor.sendto(c2.heartbeat_encode(2, 12, 157, 393216, 4, 3).pack(c2), dest)
        await asyncio.sleep(0.2)
        assert link.stats.rx_foreign_peer == 1 and link.state.sysid == 1
        impostor.close()
        ours.close()


async def test_udpout_reads_only_the_address_it_sends_to():
    """udpout knows its peer from the URL: a datagram from any other address, even one holding a
    heartbeat of the vehicle's own sysid, is counted and never read."""
    ours, stray = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    for s in (ours, stray):
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
    c1 = wire.make_codec(1, 1)
    beat = c1.heartbeat_encode(2, 12, 157, 393216, 4, 3).pack(c1)
    try:
        async with Link(f"udpout://127.0.0.1:{ours.getsockname()[1]}", GCSIdentity(42, 191), target_system=1) as link:
            local = ("127.0.0.1", link.local_port)
            for _ in range(3):
                stray.sendto(beat, local)
            await asyncio.sleep(0.3)
            assert link.stats.rx_foreign_peer == 3 and link.stats.rx_datagrams == 0 and link.state.sysid is None
            ours.sendto(beat, local)
            assert await link.wait_heartbeat(3.0)
            assert link.stats.rx_foreign_peer == 3 and link.stats.rx_datagrams == 1 and link.state.sysid == 1
    finally:
        ours.close()
        stray.close()


def test_arrival_time_moves_a_realtime_stamp_to_the_monotonic_clock():
    import struct

    from groundstation.vehicle.link import SO_TIMESTAMPNS, arrival_time

    def anc(t_real):
        return [(socket.SOL_SOCKET, SO_TIMESTAMPNS, struct.pack("@ll", int(t_real), int((t_real % 1) * 1e9)))]

    assert arrival_time(anc(1000.0 - 0.25), 50.0, 1000.0) == pytest.approx(49.75, abs=1e-6)
    assert arrival_time(anc(1000.0 - 3600.0), 50.0, 1000.0) is None  # the wall clock stepped
    assert arrival_time(anc(1000.5), 50.0, 1000.0) is None  # a stamp from the future
    assert arrival_time([], 50.0, 1000.0) is None


# ---------------------------------------------------------------------------------------------
# Real PX4 traffic (the v1.16 SITL capture), replayed datagram by datagram over UDP
# ---------------------------------------------------------------------------------------------
async def _replay_capture(link, before=None) -> int:
    """PX4's captured telemetry into ``link`` over UDP; ``before(i)`` is called before packet i
    is sent. Returns the number sent, once the link has read them all."""
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = ("127.0.0.1", link.local_port)
    n = 0
    for i, pkt in enumerate(tlog_packets("main/px4_to_gcs.tlog")):
        if before is not None:
            before(i)
        tx.sendto(pkt, dest)
        n += 1
        if i % 8 == 0:
            # Flow control: the replay runs ~100x faster than PX4 sends; wait for the link to
            # catch up so that a loaded machine does not drop datagrams in the kernel.
            for _ in range(2000):
                await asyncio.sleep(0.0002)
                if link.stats.rx_datagrams >= n - 64:
                    break
    for _ in range(200):
        if link.stats.rx_datagrams >= n:
            break
        await asyncio.sleep(0.02)
    tx.close()
    return n


async def test_real_px4_traffic_updates_state_and_is_filtered():
    seen = {"COMMAND_LONG": 0, "acks": 0, "types": set()}
    async with Link("udp://127.0.0.1:0", GCSIdentity(42, 191)) as link:  # the capture's GCS identity

        def sub(msg, t):
            seen["types"].add(msg.get_type())
            if msg.get_type() == "COMMAND_LONG":
                seen["COMMAND_LONG"] += 1

        link.subscribe(sub)
        modes = set()

        def mode(i):
            if link.state.heartbeat is not None:
                modes.add(link.state.heartbeat.mode_label)

        n_sent = await _replay_capture(link, mode)
        st = link.state
        assert link.target_system == 8 and link.target_component == 1
        # Unknown development-dialect ids (410, 411, 8, 380) were skipped without a trace.
        assert not any(t.startswith("UNKNOWN") for t in seen["types"])
        # PX4's own gimbal commands (to 8/0) never reach the application.
        assert seen["COMMAND_LONG"] == 0
        assert {"AUTO.LOITER", "OFFBOARD", "POSCTL", "AUTO.LAND"} <= modes
        texts = [s.text for s in st.statustexts]
        # Chunks joined, PX4's TAB removed.
        assert "SET_POSITION_TARGET_LOCAL_NED coordinate frame 4 unsupported" in texts
        assert "Disarmed by landing" in texts
        assert [a.command for a in st.acks].count(wire.CMD_DO_SET_MODE) == 4  # two ACKs per mode command
        assert st.odometry is not None and st.home is not None
        assert st.landed_state == wire.LandedState.ON_GROUND
        # Every datagram arrived; what came before PX4's first HEARTBEAT (streams start ~1 s
        # earlier) is not attributed to the vehicle yet.
        assert link.stats.rx_datagrams == n_sent == 16201
        assert 0 < link.stats.rx_other_source < 400 and link.stats.seq_lost < 10


# ---------------------------------------------------------------------------------------------
# Serial: a real tty (pseudo-terminal pair)
# ---------------------------------------------------------------------------------------------
async def test_serial_link_over_a_pty():
    master, slave = os.openpty()
    os.set_blocking(master, False)
    vehicle = wire.make_codec(3, 1)
    try:
        async with Link(f"serial://{os.ttyname(slave)}:115200", GCSIdentity(217, 190)) as link:
            hb = vehicle.heartbeat_encode(
                wire.MAV_TYPE_QUADROTOR, wire.MAV_AUTOPILOT_PX4, 29, wire.PX4Mode.AUTO_LOITER.custom_mode, 3
            )
            buf = hb.pack(vehicle)
            # A byte stream: split the packet across two writes.
            os.write(master, buf[:7])
            await asyncio.sleep(0.05)
            os.write(master, buf[7:])
            assert await link.wait_heartbeat(2.0)
            assert link.target_system == 3 and link.state.mode == wire.PX4Mode.AUTO_LOITER
            link.send(link.codec.command_long_encode(3, 1, wire.CMD_NAV_LAND, 0, *([float("nan")] * 7)))
            data = b""
            t_end = time.monotonic() + 2.0
            got = []
            while time.monotonic() < t_end and not any(m.get_type() == "COMMAND_LONG" for m in got):
                await asyncio.sleep(0.05)
                try:
                    data = os.read(master, 4096)
                except BlockingIOError:
                    continue
                got += wire.parse_datagram(vehicle, data)
            kinds = {m.get_type() for m in got}
            assert "COMMAND_LONG" in kinds
    finally:
        os.close(master)
        os.close(slave)


# ---------------------------------------------------------------------------------------------
# Against sim_link (one separate process for these tests, in this order: the first one needs a
# vehicle fresh from boot). Each test binds the port sim_link sends to, as `fly --url` would.
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    # Health checks pass 8 s after boot: the first test certainly arms "too early".
    with SimLinkProcess(tmp_path_factory.mktemp("sim"), extra_args=["--ready-time", "8"]) as s:
        s.url_released = s.release_gcs_port()
        yield s


async def test_arming_retries_temporarily_rejected_then_disarms(sim):
    if True:
        async with Link(sim.url_released, GCSIdentity(217, 190)) as link:
            assert await link.wait_heartbeat(10.0)
            cmd = Commands(link)
            # sim_link, like PX4, refuses arming until its health checks pass (~4 s after boot).
            out = await cmd.arm(deadline_s=15.0)
            assert out.accepted
            results = [r for _, r in out.acks]
            assert results[0] == wire.Result.TEMPORARILY_REJECTED and out.attempts >= 2
            t_end = time.monotonic() + 3
            while not link.state.armed and time.monotonic() < t_end:
                await asyncio.sleep(0.05)
            assert link.state.armed
            assert (await cmd.disarm()).accepted


async def test_set_mode_waits_for_the_real_second_ack(sim):
    if True:
        async with Link(sim.url_released, GCSIdentity(217, 190)) as link:
            assert await link.wait_heartbeat(10.0)
            cmd = Commands(link)
            # OFFBOARD without a setpoint stream: ACCEPTED (receiver) then TEMPORARILY_REJECTED.
            out = await cmd.set_mode(wire.PX4Mode.OFFBOARD)
            assert [r for _, r in out.acks] == [wire.Result.ACCEPTED, wire.Result.TEMPORARILY_REJECTED]
            assert out.result == wire.Result.TEMPORARILY_REJECTED


async def test_param_bytewise_round_trip(sim):
    raw_values = []
    if True:
        async with Link(sim.url_released, GCSIdentity(217, 190)) as link:
            assert await link.wait_heartbeat(10.0)
            link.subscribe(
                lambda m, t: (
                    raw_values.append((wire.param_id_str(m.param_id), m.param_value, m.param_type))
                    if m.get_type() == "PARAM_VALUE"
                    else None
                )
            )
            cmd = Commands(link)
            p = await cmd.read_param("NAV_RCL_ACT")
            assert p.param_type == wire.MAV_PARAM_TYPE_INT32 and isinstance(p.value, int)
            new = 3 if p.value != 3 else 1
            q = await cmd.set_param("NAV_RCL_ACT", new)
            assert q.value == new and (await cmd.read_param("NAV_RCL_ACT")).value == new
            f = await cmd.set_param("COM_OF_LOSS_T", 0.7)
            assert f.param_type == wire.MAV_PARAM_TYPE_REAL32 and abs(f.value - 0.7) < 1e-6
            with pytest.raises(ParamError, match="no answer"):
                await cmd.read_param("NO_SUCH_PARAM", timeout=0.3, retries=1)
    # On the wire the integer travels bytewise: 3 is the float with bit pattern 03 00 00 00.
    ints = [v for n, v, t in raw_values if n == "NAV_RCL_ACT" and t == wire.MAV_PARAM_TYPE_INT32]
    assert wire.encode_param_value(new, wire.MAV_PARAM_TYPE_INT32) in ints
    assert all(v < 1e-30 for v in ints)  # denormal floats, never 3.0


@pytest.mark.parametrize("sender, sysid", [("thread", 218), ("process", 219)])
async def test_every_packet_of_ours_advances_the_mavlink_sequence(sim, sender, sysid):
    """PX4 counts a gap in a source's MAVLink sequence as messages lost (update_rx_stats; once
    every packet of ours carried 0 and PX4 SITL logged 254 lost per message received). The event
    loop's messages and the setpoints, sent by the streamer thread or by the sender process
    (packed ahead, numbered at their send from the counter it shares with the link), form one
    sequence in wire order: the vehicle, counting like PX4, sees none lost. (A source of its own
    per case: the other tests' links restart their sequence at 0 on this same vehicle.)"""
    import numpy as np

    from groundstation.flight.streamer import Streamer, StreamerConfig

    async with Link(sim.url_released, GCSIdentity(sysid, 190)) as link:
        assert await link.wait_heartbeat(10.0)
        s = Streamer(link, StreamerConfig(100.0, sender=sender), lambda now: (0.0, np.zeros(14)))
        s.start()
        cmd = Commands(link)
        for name in ("COM_OF_LOSS_T", "NAV_RCL_ACT", "COM_OBL_RC_ACT"):
            await cmd.read_param(name)  # requests from the event loop between the setpoints
        await asyncio.sleep(1.0)
        s.stop()
        await s.wait()
        sent = link.stats.tx_messages
        assert s.stats.sent >= 50 and sent > s.stats.sent
        assert s.stats.sender.startswith(sender), s.stats.sender
    t_end = time.monotonic() + 5.0
    while time.monotonic() < t_end:  # the stats file is rewritten every second
        st = sim.stats()
        if st["rx_seq_received"].get(f"{sysid}/190", 0) >= sent:
            break
        await asyncio.sleep(0.2)
    assert st["rx_seq_received"][f"{sysid}/190"] == sent  # more than 256: the counter wrapped
    assert st["rx_seq_lost"][f"{sysid}/190"] == 0


# ---------------------------------------------------------------------------------------------
# Telemetry nothing reads, recorded undecoded (Link.record_raw)
# ---------------------------------------------------------------------------------------------
async def test_telemetry_nothing_reads_is_recorded_undecoded_and_the_same(tmp_path):
    """With ``record_raw`` the vehicle's messages that nothing on the event loop reads reach the
    recorder as bytes and are decoded there: the flight.mcap holds the same records, message for
    message, as when the link decodes everything, and the link's counts and state are the same."""
    from groundstation.recording.mcap_file import read_messages
    from groundstation.recording.recorder import Recorder, RecorderConfig

    runs = {}
    for raw in (False, True):
        rec = Recorder(tmp_path / str(raw), "replay", config=RecorderConfig(rerun=False))
        rec.start()
        raw_calls = []
        async with Link("udp://127.0.0.1:0", GCSIdentity(42, 191)) as link:
            link.on_receive.append(rec.record_mavlink_in)
            if raw:
                link.record_raw = lambda d, t, calls=raw_calls, r=rec: (calls.append(1), r.record_mavlink_raw(d, t))
            acks = []
            link.subscribe(lambda m, t, a=acks: a.append(m.command), ("COMMAND_ACK",))
            assert await _replay_capture(link) == link.stats.rx_datagrams == 16201
            st = link.stats
            runs[raw] = {
                "by_type": dict(st.rx_by_type),
                "messages": st.rx_messages,
                "seq_lost": st.seq_lost,
                "acks": acks,
                "odometry": link.state.odometry.time_usec,
                "mode": link.state.heartbeat.custom_mode,
                "raw_calls": len(raw_calls),
            }
        rec.close()
        topics: dict[str, list] = {}
        for m in read_messages(rec.folder.mcap):
            if m.topic.startswith("/mavlink/in/"):
                body = dict(m.data)
                body.pop("t")  # the receive time: another replay
                topics.setdefault(m.topic, []).append(body)
        runs[raw]["mcap"] = topics
    plain, raw = runs[False], runs[True]
    # Most of PX4's telemetry took the undecoded path (ATTITUDE, HIGHRES_IMU, GLOBAL_POSITION_INT...)
    assert raw["raw_calls"] > 0.5 * raw["messages"]
    assert plain["raw_calls"] == 0
    for key in ("by_type", "messages", "seq_lost", "acks", "odometry", "mode"):
        assert raw[key] == plain[key], key
    assert raw["mcap"].keys() == plain["mcap"].keys()
    for topic, bodies in plain["mcap"].items():
        # as multisets: the replay sends ~100 x faster than PX4, and datagrams microseconds apart
        # can swap places in log time (kernel stamps mapped onto the monotonic clock)
        assert sorted(map(repr, raw["mcap"][topic])) == sorted(map(repr, bodies)), topic
        assert len(bodies) == plain["by_type"][topic.removeprefix("/mavlink/in/")]


async def test_a_subscriber_sees_the_types_it_asked_for_and_all_disables_the_raw_path():
    async with Link("udp://127.0.0.1:0", GCSIdentity(42, 191)) as link:
        raw, att = [], []
        link.record_raw = lambda d, t: raw.append(wire.peek_packet(d)[0])
        link.subscribe(lambda m, t: att.append(m.get_type()), ("ATTITUDE",))
        everything = []
        state = {}

        def from_8000(i):
            if i == 8000:  # from here a subscriber wants every message
                state["unsub"] = link.subscribe(lambda m, t: everything.append(m.get_type()))
                state["raw_before"] = len(raw)

        await _replay_capture(link, from_8000)
        state["unsub"]()
    assert "ATTITUDE" not in raw and att.count("ATTITUDE") == link.stats.rx_by_type["ATTITUDE"]
    assert "HIGHRES_IMU" in raw and not {"HEARTBEAT", "ODOMETRY", "STATUSTEXT", "COMMAND_ACK"} & set(raw)
    # once everything was wanted, nothing more went undecoded, and the subscriber saw it all
    assert len(raw) == state["raw_before"] and "HIGHRES_IMU" in everything
