"""Does sim_link keep real time, and what does it cost?

Starts ``python -m sim_link`` as a separate process at its default stream rates, plays a GCS that
sends heartbeats, streams offboard setpoints at 50 Hz, arms and flies a hover (so that the
controller, the physics and every stream are busy), and over the measurement window (60 s;
``--quick``: 10 s) reads the vehicle's own stats file:

- clock_drift_pct: 100 * (rate of the simulated clock / speed - 1), the least-squares slope of
  simulated against wall time over the window's stats snapshots (the simulated clock is the
  control steps done; target: |drift| < 1 %); endpoint_drift_pct is the same from the two ends only;
- cpu_pct_one_core: 100 * process CPU time (user + system, the process's own time.process_time())
  / wall time (target: < 30 % of one core).

Baseline in the same run (issue 16: sim_link <= the CPU of PX4 SITL's SIH): with a PX4 v1.16 SITL
build named by $PX4_SITL_BUILD (or ``--px4 BUILD``), PX4 with its SIH quadrotor is started afterwards
and flown the same way (the same GCS, 50 Hz setpoints, OFFBOARD, armed, hovering at 2 m) over a
window of the same length on its onboard link (udp 14540 + instance, what flight_configs/px4_*.yaml
fly): px4_sih_cpu_pct_one_core (user + system of the whole px4 process, every thread, from
/proc/PID/stat), px4_clock_drift_pct (time_boot_ms of its ATTITUDE against the receive time),
px4_tx_msgs_per_s, and ratio = cpu_pct_one_core / px4_sih_cpu_pct_one_core (target <= 1). Both do
the same job: an autopilot's estimator, controllers and MAVLink streams around a rigid-body model.
Without PX4 the px4_* keys are null and ``px4_sih`` says why (CI has no PX4).

The LAST line printed is one JSON object with those keys (and a few more).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(ROOT / "tests"))

from sim_link.client import MavClient  # noqa: E402

#: PX4 SITL instance of the bench's PX4 run: its onboard link sends to 14540 + instance (not the
#: default instance 0 of a developer's own PX4)
PX4_INSTANCE = 6


def _read(path: Path) -> dict:
    for _ in range(50):
        try:
            return json.loads(path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            time.sleep(0.05)
    raise RuntimeError(f"cannot read {path}")


async def _fresh_stats(path: Path, after_wall: float) -> dict:
    """The next stats snapshot written after the given vehicle wall time."""
    while True:
        d = _read(path)
        if d["wall_time"] > after_wall:
            return d
        await asyncio.sleep(0.05)


async def _hover_setpoints(c: MavClient) -> None:
    """The GCS's OFFBOARD stream: a position setpoint 2 m up (NED), 50 Hz on absolute deadlines."""
    k, t0 = 0, time.monotonic()
    while True:
        c.send(c.setpoint_msg((0.0, 0.0, -2.0)))
        k += 1
        await asyncio.sleep(max(0.0, t0 + k * 0.02 - time.monotonic()))


async def bench(duration: float, speed: float) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="sim_bench_"))
    stats = tmp / "stats.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_link",
            "--port",
            "0",
            "--stats-file",
            str(stats),
            "--speed",
            str(speed),
            "--ready-time",
            "1.0",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        if not line.startswith("SIM_LINK_READY"):
            raise RuntimeError(f"sim_link did not start: {line!r}")
        port = int(dict(kv.split("=") for kv in line.split()[1:])["port"])
        c = await MavClient(217, 190).open(("127.0.0.1", port))
        c.start_heartbeats(1.0)

        task = asyncio.get_running_loop().create_task(_hover_setpoints(c))
        await asyncio.sleep(2.0 / speed)
        await c.command(400, [1])
        await c.command(176, [1, 6, 0], n_acks=2)
        await asyncio.sleep(1.0)
        start_time = time.time()
        a = await _fresh_stats(stats, 0.0)
        samples = [(a["wall_time"], a["sim_time"])]
        while samples[-1][0] < a["wall_time"] + duration - 0.5:
            await asyncio.sleep(0.25)
            d = _read(stats)
            if d["wall_time"] > samples[-1][0]:
                samples.append((d["wall_time"], d["sim_time"]))
        b = await _fresh_stats(stats, a["wall_time"] + duration - 0.5)
        samples.append((b["wall_time"], b["sim_time"]))
        task.cancel()
        c.close()
        d_sim, d_wall = b["sim_time"] - a["sim_time"], b["wall_time"] - a["wall_time"]
        d_cpu = b["process_cpu_s"] - a["process_cpu_s"]
        n_tx = b["tx_messages"] - a["tx_messages"]
        ticks = b["control_ticks"] - a["control_ticks"]
        hb = [m for m in c.of_type("HEARTBEAT")]
        # Drift = rate error of the simulated clock: least-squares slope of sim time against wall
        # time over every snapshot. sim_link does not make up a step that starts more than a
        # period late (PX4 SITL does not either): the time lost is drift, and clock_lost_ms says
        # how much of it came from such steps.
        slope = _slope(samples)
        lag = max(w * speed - x for w, x in samples)
        return {
            "clock_drift_pct": round(100.0 * (slope / speed - 1.0), 3),
            "endpoint_drift_pct": round(100.0 * (d_sim / speed - d_wall) / d_wall, 3),
            "max_lag_ms": round(1000 * lag / speed, 1),
            "clock_lost_ms": round(1000 * (b["clock_lost_s"] - a["clock_lost_s"]), 1),
            "cpu_pct_one_core": round(100.0 * d_cpu / d_wall, 2),
            "window_wall_s": round(d_wall, 3),
            "speed": speed,
            "control_rate_hz": round(ticks / d_wall, 2),
            "tx_msgs_per_s": round(n_tx / d_wall, 1),
            "late_ticks": b["late_ticks"],
            "max_lateness_ms": round(1000 * b["max_lateness_s"], 2),
            "max_tick_ms": round(1000 * b["max_tick_s"], 2),
            "max_rx_ms": round(1000 * b["max_rx_s"], 2),
            "armed_offboard": bool(hb and hb[-1].custom_mode == 0x00060000 and hb[-1].base_mode & 128),
            "started_utc": time.strftime("%H:%M:%S", time.gmtime(start_time)),
        }
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        shutil.rmtree(tmp, ignore_errors=True)


def _slope(samples) -> float:
    """Least-squares slope of y against x."""
    n = len(samples)
    mx = sum(x for x, _ in samples) / n
    my = sum(y for _, y in samples) / n
    return sum((x - mx) * (y - my) for x, y in samples) / sum((x - mx) ** 2 for x, _ in samples)


async def bench_px4(build: str, duration: float) -> dict:
    """PX4 SITL with SIH flown like sim_link above, over a window of ``duration`` s."""
    from px4_missions import _start_px4, _stop_px4, _wait_ready

    from groundstation.flight.cpu_meter import process_cpu_s

    b = Path(build).expanduser().resolve()
    px4 = b / "bin" / "px4"
    if not px4.is_file() or not (b / "etc").is_dir():
        raise SystemExit(f"sim_realtime: no PX4 SITL build at {b} (need bin/px4 and etc/)")
    rundir = Path(tempfile.mkdtemp(prefix="sim_bench_px4_"))
    proc = _start_px4(b, px4, rundir, PX4_INSTANCE, "as-launched")
    c = None
    try:
        ready_s = _wait_ready(rundir, proc, 90.0)
        # PX4 SITL instance i is system i + 1
        c = await MavClient(217, 190, target=(1 + PX4_INSTANCE, 1)).open(port=14540 + PX4_INSTANCE)
        await c.wait_type("HEARTBEAT", timeout=10.0)
        c.start_heartbeats(1.0)

        task = asyncio.get_running_loop().create_task(_hover_setpoints(c))
        await asyncio.sleep(2.0)
        # PX4 takes OFFBOARD from a vehicle on the ground with setpoints flowing, then arms in it
        mode = await c.command(176, [1, 6, 0], timeout=3.0)
        arm = await c.command(400, [1], timeout=3.0)
        if not (mode and mode[0].result == 0 and arm and arm[0].result == 0):
            raise RuntimeError(f"PX4 refused OFFBOARD or arming: {mode} {arm}")
        await asyncio.sleep(6.0)  # climbed to 2 m and settled (sim_link's window starts at 1 s: it hovers sooner)
        t_a, cpu_a, n_a = time.monotonic(), process_cpu_s(proc.pid), len(c.msgs)
        await asyncio.sleep(duration)
        t_b, cpu_b, n_b = time.monotonic(), process_cpu_s(proc.pid), len(c.msgs)
        task.cancel()
        att = [(t, m.time_boot_ms / 1000.0) for t, m in c.timed("ATTITUDE", since=t_a) if t <= t_b]
        hb = [m for t, m in c.timed("HEARTBEAT", since=t_a) if t <= t_b and m.get_srcComponent() == 1]
        return {
            "px4_sih_cpu_pct_one_core": round(100.0 * (cpu_b - cpu_a) / (t_b - t_a), 2),
            "px4_clock_drift_pct": round(100.0 * (_slope(att) - 1.0), 3) if len(att) > 10 else None,
            "px4_tx_msgs_per_s": round((n_b - n_a) / (t_b - t_a), 1),
            "px4_window_wall_s": round(t_b - t_a, 3),
            "px4_ready_s": round(ready_s, 1),
            "px4_armed_offboard": bool(hb and hb[-1].custom_mode == 0x00060000 and hb[-1].base_mode & 128),
            "px4_thread_count": len(os.listdir(f"/proc/{proc.pid}/task")),
        }
    finally:
        if c is not None:
            c.close()
        _stop_px4(proc)
        shutil.rmtree(rundir, ignore_errors=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="10 s window instead of 60 s")
    p.add_argument("--duration", type=float, help="window length, s")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument(
        "--px4",
        default=os.environ.get("PX4_SITL_BUILD"),
        help="PX4 v1.16 SITL build folder for the same-run baseline (default $PX4_SITL_BUILD; none: not measured)",
    )
    a = p.parse_args(argv)
    duration = a.duration or (10.0 if a.quick else 60.0)
    res = asyncio.run(bench(duration, a.speed))
    ok = abs(res["clock_drift_pct"]) < 1.0 and res["cpu_pct_one_core"] < 30.0 and res["armed_offboard"]
    print(
        f"sim_link real-time bench: drift {res['clock_drift_pct']} %, CPU {res['cpu_pct_one_core']} % "
        f"of one core over {res['window_wall_s']} s, {res['tx_msgs_per_s']} msgs/s"
    )
    keys = ("px4_sih_cpu_pct_one_core", "px4_clock_drift_pct", "px4_tx_msgs_per_s", "ratio")
    if a.px4 and a.speed == 1.0:
        res.update(asyncio.run(bench_px4(a.px4, duration)))
        res["px4_sih"] = f"PX4 SITL at {a.px4}, instance {PX4_INSTANCE}, after sim_link in this run"
        res["ratio"] = round(res["cpu_pct_one_core"] / res["px4_sih_cpu_pct_one_core"], 3)
        ok = ok and res["px4_armed_offboard"]
        print(
            f"PX4 SITL SIH: CPU {res['px4_sih_cpu_pct_one_core']} % of one core over {res['px4_window_wall_s']} s, "
            f"{res['px4_tx_msgs_per_s']} msgs/s; sim_link / PX4 = {res['ratio']}"
        )
    else:
        res.update(dict.fromkeys(keys))
        res["px4_sih"] = "not measured: " + (
            "--speed is not 1" if a.px4 else "no PX4 SITL build ($PX4_SITL_BUILD unset)"
        )
    res["pass"] = bool(ok)
    print(json.dumps(res))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
