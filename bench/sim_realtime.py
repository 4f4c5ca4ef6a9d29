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

The LAST line printed is one JSON object with those keys (and a few more).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim_link.client import MavClient  # noqa: E402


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

        async def stream():
            k, t0 = 0, time.monotonic()
            while True:
                c.send(c.setpoint_msg((0.0, 0.0, -2.0)))
                k += 1
                await asyncio.sleep(max(0.0, t0 + k * 0.02 - time.monotonic()))

        task = asyncio.get_running_loop().create_task(stream())
        await asyncio.sleep(2.0 / speed)
        await c.command(400, [1])
        await c.command(176, [1, 6, 0], n_acks=2)
        await asyncio.sleep(1.0)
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
        n = len(samples)
        mw = sum(w for w, _ in samples) / n
        ms = sum(x for _, x in samples) / n
        slope = sum((w - mw) * (x - ms) for w, x in samples) / sum((w - mw) ** 2 for w, _ in samples)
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
        }
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="10 s window instead of 60 s")
    p.add_argument("--duration", type=float, help="window length, s")
    p.add_argument("--speed", type=float, default=1.0)
    a = p.parse_args(argv)
    duration = a.duration or (10.0 if a.quick else 60.0)
    res = asyncio.run(bench(duration, a.speed))
    ok = abs(res["clock_drift_pct"]) < 1.0 and res["cpu_pct_one_core"] < 30.0 and res["armed_offboard"]
    res["pass"] = bool(ok)
    print(
        f"sim_link real-time bench: drift {res['clock_drift_pct']} %, CPU {res['cpu_pct_one_core']} % "
        f"of one core over {res['window_wall_s']} s, {res['tx_msgs_per_s']} msgs/s"
    )
    print(json.dumps(res))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
