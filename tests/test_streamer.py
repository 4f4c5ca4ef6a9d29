"""The setpoint streamer over a real UDP socket: absolute deadlines, no burst after a stall, stops
when its producer is unhealthy, message 84 as PX4 wants it (type_mask 0, LOCAL_NED, NED values)."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time

import numpy as np
import pytest

from groundstation import wire
from groundstation.flight import sender_process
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


@pytest.mark.parametrize("sender", ["process", "thread"])
async def test_absolute_deadlines_and_no_burst_after_a_stall(sender):
    rx = _receiver()
    codec = wire.make_codec(1, 1)
    port = rx.getsockname()[1]
    stall_at = 40
    stalled = []

    def stall(k):
        # A blocking sleep inside the streaming loop: the thread misses ~30 deadlines. (At or
        # after: on a busy machine slot 40 itself may be among the skipped.)
        if k >= stall_at and not stalled:
            t_stall = time.monotonic()
            time.sleep(0.3)
            stalled.append((t_stall, time.monotonic()))

    async with Link(f"udpout://127.0.0.1:{port}", GCSIdentity(217, 190)) as link:
        t0 = time.monotonic()
        slots = []  # the time of the deadline each send was given (on_sent's ``late`` is from it)
        lates = []
        s = Streamer(
            link,
            StreamerConfig(RATE, send_private=True, sender=sender),
            _ramp_program(t0),
            stall_hook=stall,
            on_sent=lambda now, t_plan, seq, r, ned, late: (slots.append(now - late), lates.append(late)),
        )
        s.start()
        got = await _collect(rx, codec, 1.2)
        s.stop("test over")
        reason = await s.wait()
        got += await _collect(rx, codec, 0.05)
    rx.close()
    assert reason == "test over"
    st = s.stats
    # The sender process sent them (a UDP link), and what it holds ran dry during the stall: it
    # sends only what the streamer handed over, up to HORIZON_PERIODS ahead, never a setpoint of its own.
    assert st.sender.startswith("process (pid ") if sender == "process" else st.sender == "thread"
    ((t_stall, t_resume),) = stalled
    sends = np.array(slots) + np.array(lates)  # the send times the sender process reported
    dry = (sends > t_stall + sender_process.HORIZON_PERIODS / RATE + 0.005) & (sends < t_resume)
    assert not dry.any(), f"{int(dry.sum())} setpoints sent while the streamer stalled"
    seqs = [(t, m.seq, m.plan_time) for t, m in got if m.get_type() == "GS_SETPOINT_SEQ"]
    n84 = sum(1 for _, m in got if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
    # Every setpoint sent arrived (loopback) and sequence numbers count up; a gap only where the
    # sender process woke so late that it dropped a tick for the next one (counted).
    assert n84 == st.sent == len(seqs)
    q = np.array([q for _, q, _ in seqs])
    assert np.all(np.diff(q) >= 1) and q[-1] + 1 - len(q) == st.sender_dropped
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


_STREAMING_GROUND_STATION = """
import asyncio, sys
import numpy as np
from groundstation.flight.streamer import Streamer, StreamerConfig
from groundstation.vehicle.link import GCSIdentity, Link

def program(base):
    # east = the deadline's monotonic time less `base`: the receiver reads each tick's deadline
    return lambda now: (0.0, np.r_[now - base, np.zeros(13)])

async def main(port, base):
    async with Link(f"udpout://127.0.0.1:{port}", GCSIdentity(217, 190)) as link:
        s = Streamer(link, StreamerConfig(100.0), program(base))
        s.start()
        while s.stats.sent < 20:
            await asyncio.sleep(0.01)
        print(s.stats.sender, flush=True)
        await asyncio.sleep(60)

asyncio.run(main(int(sys.argv[1]), float(sys.argv[2])))
"""


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie (a container's init may never reap an orphan)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_killed_ground_station_leaves_no_sender_streaming():
    """SIGKILL the ground station mid-stream: its sender process sees the pipe close, discards
    what it holds and exits; nothing reaches the vehicle after the kill (PX4's offboard-loss
    failsafe takes over, as when the thread stopped)."""
    import re
    import signal
    import subprocess
    import sys

    rx = _receiver()
    codec = wire.make_codec(1, 1)
    base = time.monotonic()
    gs = subprocess.Popen(
        [sys.executable, "-c", _STREAMING_GROUND_STATION, str(rx.getsockname()[1]), repr(base)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = gs.stdout.readline()
        m = re.match(r"process \(pid (\d+),", line)
        assert m, f"the ground station's sender: {line!r}"
        pid = int(m.group(1))
        assert _alive(pid)
        time.sleep(0.2)
        _drain(rx, codec)
        t_kill = time.monotonic()
        gs.send_signal(signal.SIGKILL)
        gs.wait(5)
        t_end = time.monotonic() + 0.5
        got = []
        while time.monotonic() < t_end:
            got += _drain(rx, codec)
            time.sleep(0.002)
        t_gone = time.monotonic() + 5.0
        while _alive(pid) and time.monotonic() < t_gone:
            time.sleep(0.01)
        assert not _alive(pid), "the sender process outlived its ground station"
    finally:
        if gs.poll() is None:
            gs.kill()
        rx.close()
    deadlines = [base + m.y for _, m in got if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]  # NED y = east
    # What arrived after the kill had been handed over before it: at most HORIZON_PERIODS ahead (float32 on
    # the wire: 1e-4 s). The sender streamed nothing of its own once its ground station was gone.
    late = [d - t_kill for d in deadlines if d > t_kill + sender_process.HORIZON_PERIODS / 100.0 + 1e-3]
    assert not late, f"{len(late)} setpoints handed over after the kill (deadlines {late[:3]} s after it)"
    assert len(set(deadlines)) == len(deadlines), "a setpoint was sent twice"
    held = [d for d in deadlines if d > t_kill]
    assert len(held) <= int(sender_process.HORIZON_PERIODS) + 1, held


@contextlib.contextmanager
def _sender_rig(period: float, first_seq: int):
    """A sender process on a socket of its own, sending to a receiver, numbering from a shared
    MAVLink sequence that starts at ``first_seq``: yields (sender, rx, seq, reports); the sender's
    last reports are added to ``reports`` at the end."""
    from groundstation.wire.sequence import SharedSequence

    rx = _receiver()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    seq = SharedSequence.create(first_seq)
    sender = sender_process.SenderProcess(tx, rx.getsockname(), period, seq.fd)
    reports: list = []
    try:
        assert sender.wait_ready(10.0)
        yield sender, rx, seq, reports
    finally:
        reports += sender.close()
        tx.close()
        rx.close()
        seq.close()


def _received(rx) -> list[bytes]:
    got = []
    while True:
        try:
            got.append(rx.recv(64))
        except BlockingIOError:
            return got


def test_the_sender_never_sends_a_stale_tick():
    """A tick handed over after its deadline (a ground station stalled between preparing and
    handing it over) is dropped and reported, never sent; a tick in time is sent at its deadline."""
    codec = wire.make_codec(217, 190)
    stale_pkt, fresh_pkt = (codec.heartbeat_encode(6, 8, 0, mode, 4).pack(codec) for mode in (1, 2))
    # A 0.2 s period: "stale" is 0.1 s past the deadline, so that the fresh tick is sent even by
    # a sender that, at nice 0 on a busy machine (the suite beside it), wakes several ms late.
    with _sender_rig(0.2, 7) as (sender, rx, seq, reports):
        now = time.monotonic()
        stale, fresh = now - 0.5, now + 0.3
        assert sender.hand_over(sender_process.pack_tick(stale, 1, [stale_pkt])) is None
        assert sender.hand_over(sender_process.pack_tick(fresh, 2, [fresh_pkt])) is None
        t_end = time.monotonic() + 3.0
        while len(reports) < 2 and time.monotonic() < t_end:
            time.sleep(0.01)
            reports += sender.reports()
        got = _received(rx)
        next_seq = seq.next
    by_k = {k: (t, status) for k, t, status, _ in reports}
    assert by_k[1][1] == sender_process.DROPPED
    assert by_k[2][1] == sender_process.SENT and by_k[2][0] >= fresh
    # only the fresh one, numbered from the shared counter at its send (the stale one took none)
    assert [(m.custom_mode, m.get_seq()) for m in wire.parse_datagram(wire.make_codec(1, 1), b"".join(got))] == [(2, 7)]
    assert next_seq == 8


def test_a_held_slot_is_replaced_and_each_slot_goes_out_once():
    """The sender process: a record for a slot it holds replaces the held tick (reported
    SUPERSEDED; the new one is sent at the slot's deadline); one for a slot already sent is
    reported TOO_LATE and never sent."""
    codec = wire.make_codec(217, 190)
    pkt = {mode: codec.heartbeat_encode(6, 8, 0, mode, 4).pack(codec) for mode in range(1, 6)}
    with _sender_rig(0.2, 0) as (sender, rx, _seq, reports):

        def wait_reports(n):
            t_end = time.monotonic() + 5.0
            while len(reports) < n and time.monotonic() < t_end:
                time.sleep(0.01)
                reports.extend(sender.reports())

        now = time.monotonic()
        d = [now + 0.3 + 0.2 * i for i in range(3)]  # slots 0, 1, 2; a 0.2 s period
        records = [sender_process.pack_tick(d[i], i, [pkt[i + 1]], h=10 + i) for i in range(3)]
        assert sender.hand_over(b"".join(records)) is None
        # slot 1 again (h 20), before its deadline: it replaces h 11
        assert sender.hand_over(sender_process.pack_tick(d[1], 1, [pkt[4]], h=20)) is None
        wait_reports(2)  # h 11 superseded, h 10 sent
        # slot 0 again once it has gone out: too late, never sent
        assert sender.hand_over(sender_process.pack_tick(d[0], 0, [pkt[5]], h=21)) is None
        wait_reports(6)
        got = _received(rx)
    status = {h: st for h, _, st, _ in reports}
    assert status == {
        10: sender_process.SENT,
        11: sender_process.SUPERSEDED,
        12: sender_process.SENT,
        20: sender_process.SENT,
        21: sender_process.TOO_LATE,
    }, reports
    sent_at = {h: t for h, t, st, _ in reports if st == sender_process.SENT}
    assert sent_at[20] >= d[1] and sent_at[12] >= d[2]
    modes = [m.custom_mode for m in wire.parse_datagram(wire.make_codec(1, 1), b"".join(got))]
    assert modes == [1, 4, 3]  # slot 0 as first given, slot 1 as replaced, slot 2


async def test_a_new_program_reaches_the_wire_before_the_ticks_held_ahead():
    """Process mode prepares ticks a batch ahead (up to HORIZON_PERIODS): a new program (a hold)
    must not wait behind them. At 20 Hz the sender holds up to 325 ms of the old program and the
    first tick after a switch would come 125-325 ms later without the replacement; with it, the
    next deadline the sender can still reach carries the new program. Every slot goes out once,
    and what on_sent reports is the version that went out."""
    rate = 20.0
    rx = _receiver()
    codec = wire.make_codec(1, 1)

    def program(value):
        def f(now):
            r = np.zeros(14)
            r[1] = value  # ENU north: NED x on the wire
            return now, r

        return f

    async with Link(f"udpout://127.0.0.1:{rx.getsockname()[1]}", GCSIdentity(217, 190)) as link:
        sent = {}
        s = Streamer(
            link,
            StreamerConfig(rate, send_private=True, sender="process"),
            program(1.0),
            on_sent=lambda now, t_plan, seq, r, ned, late: sent.setdefault(seq, []).append(r[1]),
        )
        s.start()
        got = await _collect(rx, codec, 1.0)
        t_switch = time.monotonic()
        s.set_program(program(2.0))
        got += await _collect(rx, codec, 1.0)
        s.stop("test over")
        await s.wait()
        got += await _collect(rx, codec, 0.05)
    rx.close()
    assert s.stats.sender.startswith("process (pid ")
    pairs = []  # (receive time, NED x, GS_SETPOINT_SEQ seq) per tick
    for t, m in got:
        if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            pairs.append([t, m.x, None])
        elif m.get_type() == "GS_SETPOINT_SEQ" and pairs and pairs[-1][2] is None:
            pairs[-1][2] = m.seq
    values = [x for _, x, _ in pairs]
    first_new = next(i for i, x in enumerate(values) if x == 2.0)
    assert set(values[:first_new]) == {1.0} and set(values[first_new:]) == {2.0}, values
    assert pairs[first_new][0] - t_switch < 0.1, "the new program waited behind the held ticks"
    assert s.stats.replaced >= 1
    seqs = [q for _, _, q in pairs]
    assert len(set(seqs)) == len(seqs), "a slot went out twice"
    # on_sent saw each seq once, with the value that went out
    assert all(len(v) == 1 for v in sent.values())
    assert {q: x for _, x, q in pairs} == {q: v[0] for q, v in sent.items()}
