"""The fault matrix: its relay (seeded loss, cuts, muting, latency over real loopback sockets), its
witness, the tracking watchdog it exercises, and the short profile itself, run as an operator runs
it (``python -m groundstation faults --profile short``) against sim_link vehicles."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from groundstation import wire
from groundstation.fault_matrix.cases import CASES, Observed, judge_planner_exception, select
from groundstation.fault_matrix.relay import DOWN, MSG_ODOMETRY, UP, FaultRelay, Impairment, split_packets

REPO = Path(__file__).resolve().parents[1]


def _vehicle_packets(codec, i: int) -> tuple[bytes, bytes]:
    hb = codec.heartbeat_encode(2, 12, 0x81 | 0x10, wire.PX4Mode.OFFBOARD.custom_mode, 4).pack(codec)
    odo = codec.odometry_encode(
        i * 10_000,
        1,
        1,
        0.0,
        0.0,
        -1.5,
        [1.0, 0.0, 0.0, 0.0],
        0,
        0,
        0,
        0,
        0,
        0,
        [float("nan")] * 21,
        [float("nan")] * 21,
        0,
        0,
        100,
    ).pack(codec)
    return hb, odo


def test_split_packets_keeps_every_byte():
    codec = wire.make_codec(1, 1)
    hb, odo = _vehicle_packets(codec, 1)
    parts = split_packets(hb + odo + b"\x00\x01junk")
    assert [m for m, _ in parts] == [0, MSG_ODOMETRY, None]
    assert b"".join(p for _, p in parts) == hb + odo + b"\x00\x01junk"
    # a truncated packet comes back whole as "not a packet", never as a shorter packet
    assert split_packets(odo[:20]) == [(None, odo[:20])]
    with pytest.raises(ValueError):
        Impairment(loss=1.5)
    with pytest.raises(ValueError):
        Impairment(latency_s=0.01, jitter_s=0.02)


class _Ends:
    """A fake vehicle and a fake ground station on loopback around one relay."""

    def __init__(self, seed: int = 3):
        self.vsock_relay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vsock_relay.bind(("127.0.0.1", 0))
        self.vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle.bind(("127.0.0.1", 0))
        self.vehicle.settimeout(0.5)
        self.gs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gs.bind(("127.0.0.1", 0))
        self.gs.settimeout(0.5)
        self.relay = FaultRelay(self.vsock_relay, self.gs.getsockname()[1], seed=seed)
        self.codec = wire.make_codec(1, 1)
        self.gcs_codec = wire.make_codec(217, 190)

    def down(self, data: bytes) -> None:
        self.vehicle.sendto(data, self.vsock_relay.getsockname())

    def drain_gs(self, wait_s: float = 0.15) -> list[bytes]:
        return _drain(self.gs, wait_s)

    def close(self):
        self.relay.close()
        self.vehicle.close()
        self.gs.close()


def _drain(sock, wait_s: float) -> list[bytes]:
    out = []
    sock.settimeout(wait_s)
    try:
        while True:
            out.append(sock.recv(65536))
    except TimeoutError:
        return out


async def test_relay_loss_cut_mute_and_latency_on_loopback():
    e = _Ends()
    await e.relay.start()
    loop = asyncio.get_running_loop()
    try:
        hb, odo = _vehicle_packets(e.codec, 1)
        e.down(hb)
        await asyncio.sleep(0.05)
        got = await loop.run_in_executor(None, e.drain_gs)
        assert got == [hb]  # forwarded unchanged; the relay learned the vehicle's address
        # Up: the ground station answers the relay's address and reaches the vehicle.
        sp = e.gcs_codec.heartbeat_encode(6, 8, 0, 0, 4).pack(e.gcs_codec)
        e.gs.sendto(sp, e.relay._t[UP].get_extra_info("sockname"))
        await asyncio.sleep(0.05)
        assert await loop.run_in_executor(None, _drain, e.vehicle, 0.1) == [sp]
        # Mute ODOMETRY down: a datagram holding a heartbeat and an odometry keeps the heartbeat.
        e.relay.mute(DOWN, MSG_ODOMETRY, 0.3)
        e.down(hb + odo)
        await asyncio.sleep(0.05)
        assert await loop.run_in_executor(None, e.drain_gs) == [hb]
        await asyncio.sleep(0.3)
        e.down(hb + odo)
        await asyncio.sleep(0.05)
        assert await loop.run_in_executor(None, e.drain_gs) == [hb + odo]
        # Cut down: nothing passes for the cut's length, then all does again.
        e.relay.cut(DOWN, 0.3)
        for _ in range(5):
            e.down(hb)
        await asyncio.sleep(0.05)
        assert await loop.run_in_executor(None, e.drain_gs) == []
        await asyncio.sleep(0.3)
        e.down(hb)
        await asyncio.sleep(0.05)
        assert len(await loop.run_in_executor(None, e.drain_gs)) == 1
        # Seeded loss: 30 % of 2000 datagrams, within 4 binomial sigma (20.5).
        e.relay.impair(DOWN, Impairment(loss=0.3))
        before = e.relay.dropped[DOWN]
        for i in range(2000):
            e.down(hb)
            if i % 100 == 0:
                await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        await loop.run_in_executor(None, e.drain_gs)
        dropped = e.relay.dropped[DOWN] - before
        assert abs(dropped - 600) < 4 * (2000 * 0.3 * 0.7) ** 0.5, dropped
        # Latency: 80 ms +- 0 on the way down, measured at the receiver.
        e.relay.impair(DOWN, Impairment(latency_s=0.08))
        t0 = time.monotonic()
        e.down(hb)
        got = await loop.run_in_executor(None, e.drain_gs, 0.3)
        assert got and 0.075 <= time.monotonic() - t0
    finally:
        e.close()


async def test_the_witness_sees_modes_arming_and_the_vehicle_clock():
    e = _Ends()
    await e.relay.start()
    try:
        c = e.codec
        att = c.attitude_encode(12_000, 0, 0, 0, 0, 0, 0).pack(c)
        loiter = c.heartbeat_encode(2, 12, 0x11, wire.PX4Mode.AUTO_LOITER.custom_mode, 3).pack(c)
        armed = c.heartbeat_encode(2, 12, 0x91, wire.PX4Mode.OFFBOARD.custom_mode, 4).pack(c)
        other = wire.make_codec(2, 1)
        e.down(att)
        e.down(loiter)
        e.down(other.heartbeat_encode(2, 12, 0x91, wire.PX4Mode.POSCTL.custom_mode, 4).pack(other))
        e.down(armed)
        await asyncio.sleep(0.1)
        ev = e.relay.witness.events
        assert [(x.armed, x.mode) for x in ev] == [(False, "AUTO.LOITER"), (True, "OFFBOARD")]  # system 2 ignored
        assert ev[0].t_vehicle == pytest.approx(12.0, abs=0.1)
        assert e.relay.witness.vehicle_time(time.monotonic()) == pytest.approx(12.1, abs=0.1)
    finally:
        e.close()


def test_tracking_watchdog_needs_the_error_held():
    from groundstation.flight.safety import SafetyLimits, SafetyMonitor
    from groundstation.vehicle.state import VehicleState

    mon = SafetyMonitor(VehicleState(), SafetyLimits(3.0, 0.3, 0.25, 1.5, 0.5), on_trip=lambda t: None)
    assert mon._judge_tracking(np.array([0.0, 0.0, 1.6]), 10.0) is None  # beyond, not yet held
    assert mon._judge_tracking(np.array([0.0, 0.0, 1.6]), 10.4) is None
    trip = mon._judge_tracking(np.array([0.0, 1.0, 1.6]), 10.55)
    assert trip.kind == "tracking_lost" and "1.89 m" in trip.reason
    assert mon._judge_tracking(np.array([0.0, 0.0, 1.4]), 10.6) is None  # back inside: the clock restarts
    assert mon._judge_tracking(np.array([0.0, 0.0, 1.6]), 10.7) is None


def test_case_selection():
    short = {c.name for c in select("short", "sim_link")}
    assert {
        "clean",
        "telemetry_cut",
        "setpoint_cut",
        "gs_sigkill",
        "loss_30",
        "stale_odometry",
        "process_freeze",
    } <= short
    px4 = {c.name for c in select("long", "px4")}
    assert "thrust_loss" not in px4 and "gs_sigkill" in px4  # PX4 has no thrust-loss hook here
    # the planner's cases fly a replanned mission, on PX4 its PX4 version (tests/px4_faults.py)
    assert {"planner_exception", "planner_killed"} <= ({c.name for c in select("long", "sim_link")} & px4) - short
    for c in CASES:
        assert (c.px4_mission is None) == (c.mission is None), c.name
        if c.px4_mission is not None:
            assert (REPO / "flight_configs" / c.px4_mission).is_file() and "px4" in c.vehicles
    assert len({c.name for c in CASES}) == len(CASES)
    with pytest.raises(ValueError, match="unknown case"):
        select("short", "sim_link", ("nope",))


def test_the_drill_option_is_checked():
    """``fly --drill`` takes only loop_stall=SECONDS (0 < SECONDS <= 5) or planner_raise:
    anything else is usage (2), said in one line."""
    from groundstation.cli import _drill

    assert _drill("loop_stall=0.5") == ("loop_stall", 0.5)
    assert _drill("planner_raise") == ("planner_raise", None)
    for bad in ("loop_stall=0", "loop_stall=9", "stall=0.5", "loop_stall=x", "planner_raise=1", "planner"):
        out = subprocess.run(
            [sys.executable, "-m", "groundstation", "fly", "flight_configs/default.yaml", "--drill", bad],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        err = [ln for ln in out.stderr.splitlines() if "error:" in ln]
        assert out.returncode == 2 and len(err) == 1, (bad, out.stderr)
        assert "loop_stall=SECONDS" in err[0] and "planner_raise" in err[0], (bad, out.stderr)


def _exception_run(events: list, **kw) -> Observed:
    base = dict(
        case="planner_exception",
        vehicle="sim_link",
        exit_code=0,
        triggered=True,
        ended_by="[done]",
        t_safe=None,
        safe_mode=None,
        t_disarmed=None,
        t_last_setpoint=None,
        final="disarmed AUTO.LAND ON_GROUND",
        on_ground=True,
        replan_windows=4,
    )
    base.update(kw)
    return Observed(replan_events=events, **base)


def _outcome(k: int, reason: str) -> dict:
    kept = reason != "spliced"
    msg = f"replan mission[{k}] {reason}: kept the pre-planned window" if kept else f"replan mission[{k}]: spliced"
    return {"message": msg, "k": k, "spliced": not kept, "reason": reason}


def test_the_planner_exception_judge():
    """Passes on one window failed by the drill's exception (said once, kept), every later window
    answered by the surviving process, exit 0 and landed; fails on anything less."""
    drill = "failed (PlannerDrillError: drill planner_raise: the planning process raised in its solve (mission[1]))"
    good = [_outcome(0, "spliced"), _outcome(1, drill), _outcome(2, "spliced"), _outcome(3, "infeasible (x)")]
    ok, text = judge_planner_exception(_exception_run(good))
    assert ok and "PlannerDrillError" in text and "[2] spliced, [3] infeasible (x)" in text, text
    dead = "failed (cannot reach the planning process: [Errno 32] Broken pipe)"
    for events, kw in (
        (good, {"exit_code": 6}),
        (good, {"on_ground": False}),
        (good[:3], {}),  # the last window's outcome missing
        (good[:2], {"replan_windows": 2}),  # no window after the failed one
        (good[:2] + [_outcome(2, dead), good[3]], {}),  # the planning process did not survive
        (good[:2] + [_outcome(1, drill)] + good[2:], {}),  # said twice
        ([_outcome(0, "spliced"), _outcome(1, dead)], {}),  # a kill, not the drill's exception
        (good, {"replanned_windows": [{"name": "mission[1]", "spliced": False, "reason": drill}]}),
    ):
        assert not judge_planner_exception(_exception_run(events, **kw))[0], (events, kw)


@pytest.mark.slow
def test_the_short_fault_matrix_passes(tmp_path):
    """``groundstation faults --profile short``: every case flown against its own sim_link vehicle
    through the relay, and every verdict a pass; the table and its JSON written."""
    out = tmp_path / "faults"
    proc = subprocess.run(
        [sys.executable, "-m", "groundstation", "faults", "--profile", "short", "--jobs", "2", "--out", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    table = json.loads((out / "matrix.json").read_text())["cases"]
    failed = [(r["case"], r["observed"]) for r in table if not r["passed"]]
    assert proc.returncode == 0 and not failed, proc.stdout[-6000:] + proc.stderr[-3000:]
    by = {r["case"]: r for r in table}
    assert set(by) == {c.name for c in select("short", "sim_link")}
    # the figures behind the verdicts, as the issue states them
    sigkill = by["gs_sigkill"]
    assert sigkill["figures"]["failsafes"][0]["kind"] == "offboard_loss"
    assert "before the kill" in sigkill["data_lost"]
    assert by["telemetry_cut"]["figures"]["t_last_setpoint_s"] <= 4.0
    assert by["setpoint_cut"]["figures"]["ours_after"] == {"setpoints": 0, "set_mode": 0}
    assert (out / "matrix.md").read_text().count("| PASS |") == len(table)
