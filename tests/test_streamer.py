"""The setpoint streamer over a real UDP socket: absolute deadlines, no burst after a stall, stops
when its producer is unhealthy, message 84 as PX4 wants it (type_mask 0, LOCAL_NED, NED values)."""

from __future__ import annotations

import asyncio
import socket
import time

import numpy as np

from groundstation import wire
from groundstation.flight.streamer import LoopHealth, Streamer, StreamerConfig, encode_setpoint
from groundstation.vehicle.link import GCSIdentity, Link

RATE = 100.0


def _receiver():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.setblocking(False)
    return s


def _drain(sock, codec):
    """Every message received so far, with its receive time."""
    out = []
    while True:
        try:
            data = sock.recv(4096)
        except BlockingIOError:
            return out
        t = time.monotonic()
        for m in wire.parse_datagram(codec, data):
            out.append((t, m))


async def _collect(sock, codec, seconds):
    got = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        got += _drain(sock, codec)
        await asyncio.sleep(0.005)
    return got + _drain(sock, codec)


def _ramp_program(t0):
    """r(t): x east = t_plan, so that the receiver can read the plan time from the position."""

    def program(now):
        t_plan = now - t0
        r = np.zeros(14)
        r[0] = t_plan
        r[3] = 1.0
        return t_plan, r

    return program


async def test_absolute_deadlines_and_no_burst_after_a_stall():
    rx = _receiver()
    codec = wire.make_codec(1, 1)
    port = rx.getsockname()[1]
    stall_at = 40
    stalled = []

    def stall(k):
        # A blocking sleep inside the streaming loop: the thread misses ~30 deadlines.
        if k == stall_at and not stalled:
            stalled.append(k)
            time.sleep(0.3)

    async with Link(f"udpout://127.0.0.1:{port}", GCSIdentity(217, 190)) as link:
        t0 = time.monotonic()
        slots = []  # the time of the deadline each send was given (on_sent's ``late`` is from it)
        s = Streamer(
            link,
            StreamerConfig(RATE, send_private=True),
            _ramp_program(t0),
            stall_hook=stall,
            on_sent=lambda now, t_plan, seq, r, ned, late: slots.append(now - late),
        )
        s.start()
        got = await _collect(rx, codec, 1.2)
        s.stop("test over")
        reason = await s.wait()
        got += await _collect(rx, codec, 0.05)
    rx.close()
    assert reason == "test over"
    seqs = [(t, m.seq, m.plan_time) for t, m in got if m.get_type() == "GS_SETPOINT_SEQ"]
    n84 = sum(1 for _, m in got if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
    st = s.stats
    # Every setpoint sent arrived (loopback) and sequence numbers count without gaps.
    assert n84 == st.sent == len(seqs)
    assert [q for _, q, _ in seqs] == list(range(st.sent))
    # The stall was seen and its deadlines skipped, not made up.
    assert st.stalls >= 1 and st.skipped >= 20
    plan_times = np.array([p for _, _, p in seqs])
    gaps = np.diff(plan_times)
    i_stall = int(np.argmax(gaps))
    assert gaps[i_stall] > 0.25  # the jump in plan time: the setpoint for NOW
    # Absolute deadlines: each send belongs to its own deadline index k (the slot the streamer gave
    # it: its deadline's time is the send time minus its lateness), the indices strictly increase,
    # and sent + skipped covers every deadline from 0 to the last one exactly once. Each setpoint
    # is for its slot's time, or for the send time when it woke late: within one period of it.
    # (The slot is not read off the plan time: a send due at 23.49 periods whose setpoint is
    # evaluated at 23.51 rounds to 24, beside the next send's 24, on a loaded machine.)
    k = np.round((np.array(slots) - slots[0]) * RATE).astype(int)
    assert len(k) == st.sent and k[0] == 0
    assert np.all(np.diff(k) >= 1) and k[-1] + 1 == st.sent + st.skipped
    assert np.all(np.abs(plan_times - plan_times[0] - k / RATE) <= 1.0 / RATE)
    # No burst: after the stall the sends keep one per deadline; a burst of the ~30 missed
    # setpoints would put many sends on the same few deadline indices.
    after = k[i_stall + 1 : i_stall + 11]
    assert len(set(after.tolist())) == len(after)
    recv_after = np.array([t for t, _, _ in seqs[i_stall + 1 :]])
    within_50ms = int(np.sum(recv_after < recv_after[0] + 0.05))
    assert within_50ms <= 8, f"{within_50ms} setpoints within 50 ms after the stall: a burst"


async def test_stops_when_the_producer_is_unhealthy_and_never_sends_after():
    rx = _receiver()
    codec = wire.make_codec(1, 1)
    port = rx.getsockname()[1]
    loop_health = LoopHealth(period=0.05, max_silence=0.2)
    async with Link(f"udpout://127.0.0.1:{port}", GCSIdentity(217, 190)) as link:
        beat = asyncio.create_task(loop_health.run())
        s = Streamer(link, StreamerConfig(RATE), _ramp_program(time.monotonic()), health=[loop_health.check])
        s.start()
        await asyncio.sleep(0.3)
        assert s.running
        beat.cancel()
        # The event loop "hangs" (a blocking call on it): the loop beat stops.
        time.sleep(0.4)
        reason = await asyncio.wait_for(s.wait(), 2.0)
        sent = s.stats.sent
        got = await _collect(rx, codec, 0.3)
    rx.close()
    assert reason.startswith("unhealthy: event loop silent")
    assert not s.running
    n84 = sum(1 for _, m in got if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
    assert n84 == sent and sent > 10
    # The last setpoint is older than the stop: nothing stale was sent after the loop hung.
    t_last_sent = s.stats.t_last
    assert t_last_sent < s.stats.t_first + 0.3 + 0.2 + 0.05


async def test_stops_on_a_failing_or_non_finite_producer():
    rx = _receiver()
    port = rx.getsockname()[1]
    calls = {"n": 0}

    def bad(now):
        calls["n"] += 1
        if calls["n"] > 5:
            raise RuntimeError("planner died")
        return 0.0, np.zeros(14)

    def nan(now):
        r = np.zeros(14)
        r[2] = np.nan
        return 0.0, r

    async with Link(f"udpout://127.0.0.1:{port}", GCSIdentity(217, 190)) as link:
        s1 = Streamer(link, StreamerConfig(RATE), bad)
        s1.start()
        r1 = await asyncio.wait_for(s1.wait(), 2.0)
        s2 = Streamer(link, StreamerConfig(RATE), nan)
        s2.start()
        r2 = await asyncio.wait_for(s2.wait(), 2.0)
    rx.close()
    assert "planner died" in r1 and 1 <= s1.stats.sent <= 5
    assert "non-finite" in r2 and s2.stats.sent == 0


def test_message_84_is_type_mask_0_local_ned_in_ned():
    codec = wire.make_codec(217, 190)
    r = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 0.01, 0.02, 0.03, 4.0, 5.0, 6.0, 0.0, 0.5])
    msgs, ned = encode_setpoint(codec, wire.dialect(), (1, 1), 1234, 7, 2.5, r, True)
    rx = wire.make_codec(1, 1)
    back = [wire.parse_datagram(rx, m.pack(codec))[0] for m in msgs]
    sp, jerk, seq = back
    assert sp.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert sp.type_mask == 0 and sp.coordinate_frame == wire.MAV_FRAME_LOCAL_NED
    assert (sp.x, sp.y, sp.z) == (2.0, 1.0, -3.0)  # north = ENU y, down = -z
    np.testing.assert_allclose([sp.vx, sp.vy, sp.vz], [0.2, 0.1, -0.3], rtol=1e-6)
    np.testing.assert_allclose([sp.afx, sp.afy, sp.afz], [0.02, 0.01, -0.03], rtol=1e-6)
    np.testing.assert_allclose(sp.yaw, np.pi / 2, rtol=1e-6)  # ENU heading 0 (east) = NED +90 deg
    np.testing.assert_allclose(sp.yaw_rate, -0.5, rtol=1e-6)
    assert jerk.get_type() == "GS_SETPOINT_JERK" and (jerk.jx, jerk.jy, jerk.jz) == (5.0, 4.0, -6.0)
    assert seq.seq == 7 and abs(seq.plan_time - 2.5) < 1e-6
    assert ned["x"] == 2.0
