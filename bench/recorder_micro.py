"""Micro figures of the flight recorder (not a test; speed lives here).

Feeds a real-time flight at PX4's default telemetry rates (about 340 MAVLink messages/s in, 30 Hz
odometry, 100 Hz setpoints, events, a plan and windows) from an asyncio event loop into a Recorder and
prints:
  * the cost of each record_* call on the caller's thread (median, p99, max; microseconds),
  * recorder CPU seconds per flight-minute (writer thread + the record_* calls),
  * flight.mcap and flight.rrd bytes per flight-minute,
  * how late the event loop wakes for the 100 Hz setpoint deadlines with and without recording,
  * Rerun: one flight-minute of the recorder's entities logged row by row with rr.log vs in columns
    with send_columns (batches of rerun_batch_s = 2 s, as the writer does).
The LAST line is one JSON object with all figures.

    .venv/bin/python bench/recorder_micro.py [--seconds 60] [--baseline-seconds 20]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_recorder import feed, px4_flight

from groundstation.recording import rrd_file
from groundstation.recording.recorder import Recorder, RecorderConfig, preload


class TimedRecorder:
    """Wraps a Recorder's record_* methods to time each call on the caller's thread."""

    def __init__(self, rec: Recorder):
        self.rec = rec
        self.ns: dict[str, list[int]] = {}
        for name in ("record_mavlink_in", "record_odometry", "record_setpoint", "record_plan", "record_event"):
            setattr(self, name, self._timed(name, getattr(rec, name)))

    def _timed(self, name, fn):
        samples = self.ns.setdefault(name, [])
        clock = time.perf_counter_ns

        def call(*a, **k):
            t = clock()
            fn(*a, **k)
            samples.append(clock() - t)

        return call


class NullSink:
    """No recording at all: the baseline for the loop's lateness."""

    def __getattr__(self, name):
        return lambda *a, **k: None


async def run_flight(flight, sink) -> list[float]:
    """Hand the items to ``sink`` at their times from an asyncio loop (the flight starts 50 ms after
    the loop does); returns the lateness [s] of the loop's wake-ups at the setpoint deadlines (the
    streamer's situation)."""
    loop = asyncio.get_running_loop()
    t0 = loop.time() + 0.05
    late = []
    for item in flight.items:
        deadline = t0 + item[0]
        delay = deadline - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        if item[1] == "setpoint":
            late.append(loop.time() - deadline)
        feed(sink, item, t0)
    return late


def stats_us(ns: list[int]) -> dict:
    a = np.asarray(ns, dtype=float) / 1e3
    return {
        "n": int(a.size),
        "median_us": round(float(np.median(a)), 3),
        "p99_us": round(float(np.percentile(a, 99)), 3),
        "max_us": round(float(a.max()), 1),
    }


def lateness_ms(late: list[float]) -> dict:
    a = np.asarray(late) * 1e3
    return {
        "median_ms": round(float(np.median(a)), 3),
        "p99_ms": round(float(np.percentile(a, 99)), 3),
        "max_ms": round(float(a.max()), 3),
    }


def rerun_row_vs_columns(flight, tmp: Path) -> dict:
    """One flight-minute of the recorder's Rerun entities, row by row vs in columns (0.5 s batches)."""
    import rerun as rr

    sp = [(t, p["r"]) for t, k, p in flight.items if k == "setpoint"]
    od = [(t, p) for t, k, p in flight.items if k == "in" and p.get_type() == "ODOMETRY"]
    t_sp = np.array([t for t, _ in sp])
    r = np.stack([x for _, x in sp])
    t_od = np.array([t for t, _ in od])
    p_od = np.array([[m.x, m.y, m.z] for _, m in od])
    q_od = np.tile([0.0, 0.0, 0.0, 1.0], (len(od), 1))
    scale = 60.0 / (flight.items[-1][0] if flight.items else 60.0)

    def new(name):
        rec = rr.RecordingStream("bench", batcher_config=rr.ChunkBatcherConfig.LOW_LATENCY())
        rec.save(str(tmp / f"{name}.rrd"))
        return rec

    # cold start in a fresh process: import, first RecordingStream + save, first rr.log
    import subprocess

    probe_rrd = str(tmp / "probe.rrd")
    probe = (
        "import time, json; t0 = time.perf_counter(); import rerun as rr; t1 = time.perf_counter(); "
        f"rec = rr.RecordingStream('probe'); rec.save({probe_rrd!r}); t2 = time.perf_counter(); "
        "rec.log('/warm', rr.Scalars(0.0)); t3 = time.perf_counter(); rec.disconnect(); "
        "print(json.dumps([t1 - t0, t2 - t1, t3 - t2]))"
    )
    cold = json.loads(
        subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
        .stdout.strip()
        .splitlines()[-1]
    )

    rec = new("rows")
    per_sp, per_od = [], []
    t_all = time.perf_counter()
    j = 0
    for i, ti in enumerate(t_sp):
        t = time.perf_counter()
        rec.set_time(rrd_file.FLIGHT_TIME, duration=ti)
        for k, a in enumerate(rrd_file.AXES):
            rec.log(rrd_file.ENT_SERIES_REF[a], rr.Scalars(r[i, (0, 1, 2, 12)[k]]))
        rec.log(rrd_file.ENT_TIMING, rr.Scalars([10.0, 0.1]))
        per_sp.append(time.perf_counter() - t)
        while j < len(t_od) and t_od[j] <= ti:
            t = time.perf_counter()
            rec.set_time(rrd_file.FLIGHT_TIME, duration=t_od[j])
            for k, a in enumerate(rrd_file.AXES):
                rec.log(rrd_file.ENT_SERIES_ODOM[a], rr.Scalars(p_od[j, k % 3]))
            rec.log(rrd_file.ENT_VEHICLE, rr.Transform3D(translation=p_od[j], quaternion=rr.Quaternion(xyzw=q_od[j])))
            rec.log(rrd_file.ENT_TRACK_POS, rr.Scalars([0.1, 0.1, 0.0, 0.14]))
            rec.log(rrd_file.ENT_TRACK_YAW, rr.Scalars(0.01))
            per_od.append(time.perf_counter() - t)
            j += 1
    rec.flush()
    rows_s = time.perf_counter() - t_all
    rec.disconnect()

    rec = new("columns")
    t_all = time.perf_counter()
    batch_s = []
    period = RecorderConfig().rerun_batch_s  # the writer sends its Rerun columns once per batch
    edges = np.arange(0.0, t_sp[-1] + period, period)
    for lo, hi in zip(edges[:-1], edges[1:]):
        t = time.perf_counter()
        s = (t_sp >= lo) & (t_sp < hi)
        o = (t_od >= lo) & (t_od < hi)
        if s.any():
            idx = [rr.TimeColumn(rrd_file.FLIGHT_TIME, duration=t_sp[s])]
            for k, a in enumerate(rrd_file.AXES):
                rec.send_columns(
                    rrd_file.ENT_SERIES_REF[a], indexes=idx, columns=rr.Scalars.columns(scalars=r[s, (0, 1, 2, 12)[k]])
                )
            rec.send_columns(
                rrd_file.ENT_TIMING, indexes=idx, columns=rr.Scalars.columns(scalars=np.tile([10.0, 0.1], (s.sum(), 1)))
            )
        if o.any():
            idx = [rr.TimeColumn(rrd_file.FLIGHT_TIME, duration=t_od[o])]
            for k, a in enumerate(rrd_file.AXES):
                rec.send_columns(
                    rrd_file.ENT_SERIES_ODOM[a], indexes=idx, columns=rr.Scalars.columns(scalars=p_od[o, k % 3])
                )
            rec.send_columns(
                rrd_file.ENT_VEHICLE,
                indexes=idx,
                columns=rr.Transform3D.columns(translation=p_od[o], quaternion=q_od[o]),
            )
            rec.send_columns(
                rrd_file.ENT_TRACK_POS,
                indexes=idx,
                columns=rr.Scalars.columns(scalars=np.tile([0.1, 0.1, 0.0, 0.14], (o.sum(), 1))),
            )
            rec.send_columns(
                rrd_file.ENT_TRACK_YAW, indexes=idx, columns=rr.Scalars.columns(scalars=np.full(o.sum(), 0.01))
            )
        batch_s.append(time.perf_counter() - t)
    rec.flush()
    cols_s = time.perf_counter() - t_all
    rec.disconnect()
    return {
        "cold_import_rerun_s": round(cold[0], 3),
        "cold_stream_and_save_ms": round(cold[1] * 1e3, 2),
        "cold_first_rr_log_ms": round(cold[2] * 1e3, 2),
        "row_by_row_s_per_flight_minute": round(rows_s * scale, 3),
        "row_by_row_per_setpoint_us_median": round(float(np.median(per_sp)) * 1e6, 1),
        "row_by_row_per_setpoint_us_p99": round(float(np.percentile(per_sp, 99)) * 1e6, 1),
        "row_by_row_per_odometry_us_median": round(float(np.median(per_od)) * 1e6, 1),
        "send_columns_s_per_flight_minute": round(cols_s * scale, 3),
        "send_columns_batch_period_s": period,
        "send_columns_per_batch_ms_median": round(float(np.median(batch_s)) * 1e3, 3),
        "send_columns_per_batch_ms_max": round(float(np.max(batch_s)) * 1e3, 3),
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="recorded flight length [s]")
    ap.add_argument("--baseline-seconds", type=float, default=20.0, help="flight length without recording [s]")
    ap.add_argument("--no-rerun", action="store_true", help="record flight.mcap only")
    ap.add_argument(
        "--flush-period", type=float, default=RecorderConfig().flush_period_s, help="RecorderConfig.flush_period_s [s]"
    )
    ap.add_argument("--skip-rerun-compare", action="store_true", help="skip rr.log vs send_columns")
    ap.add_argument("--quick", action="store_true", help="a 15 s flight and a 5 s baseline")
    args = ap.parse_args(argv)
    if args.quick:
        args.seconds, args.baseline_seconds = 15.0, 5.0

    print(f"building a {args.seconds:.0f} s PX4-rate flight ...", flush=True)
    flight = px4_flight(args.seconds)
    n_in = sum(1 for _, k, _ in flight.items if k == "in")
    n_sp = sum(1 for _, k, _ in flight.items if k == "setpoint")
    print(f"  {n_in / args.seconds:.0f} MAVLink msgs/s in, {n_sp / args.seconds:.0f} setpoints/s", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="recorder_micro_"))

    base = px4_flight(args.baseline_seconds) if args.baseline_seconds > 0 else None
    late_base = None
    if base is not None:
        print(f"baseline: {args.baseline_seconds:.0f} s on the loop without recording ...", flush=True)
        late_base = lateness_ms(asyncio.run(_run_null(base)))
        print(f"  loop lateness at setpoint deadlines: {late_base}", flush=True)

    preload()
    rec = Recorder(
        tmp / "logs", "bench", config=RecorderConfig(rerun=not args.no_rerun, flush_period_s=args.flush_period)
    )
    timed = TimedRecorder(rec)
    print(f"recording {args.seconds:.0f} s in real time ...", flush=True)
    cpu0 = time.process_time()
    rec.start()
    late_rec = asyncio.run(run_flight(flight, timed))
    summary = rec.close()
    cpu_process = time.process_time() - cpu0
    per_min = 60.0 / args.seconds
    calls_s = sum(sum(v) for v in timed.ns.values()) * 1e-9
    out = {
        "seconds": args.seconds,
        "flush_period_s": args.flush_period,
        "mavlink_in_per_s": round(n_in / args.seconds, 1),
        "setpoints_per_s": round(n_sp / args.seconds, 1),
        "record_call_cost": {k: stats_us(v) for k, v in timed.ns.items() if v},
        "recorder_cpu_s_per_flight_minute": round((summary["writer_cpu_s"] + calls_s) * per_min, 3),
        "writer_thread_cpu_s_per_flight_minute": round(summary["writer_cpu_s"] * per_min, 3),
        "process_cpu_s_per_flight_minute": round(cpu_process * per_min, 3),
        "mcap_bytes_per_flight_minute": int(summary["files_bytes"]["flight.mcap"] * per_min),
        "rrd_bytes_per_flight_minute": (
            int(summary["files_bytes"]["flight.rrd"] * per_min)
            if summary["files_bytes"]["flight.rrd"] is not None
            else None
        ),
        "dropped_records": summary["dropped_records"],
        "writer_errors": summary["writer_errors"],
        "loop_lateness_without_recorder": late_base,
        "loop_lateness_with_recorder": lateness_ms(late_rec),
    }
    for k, v in out.items():
        if k != "record_call_cost":
            print(f"  {k}: {v}")
    for k, v in out["record_call_cost"].items():
        print(f"  {k}: {v}")
    if not args.skip_rerun_compare:
        print("Rerun row-by-row vs send_columns on the same flight ...", flush=True)
        out["rerun"] = rerun_row_vs_columns(flight, tmp)
        for k, v in out["rerun"].items():
            print(f"  {k}: {v}")
    print(json.dumps(out))
    return out


async def _run_null(flight):
    return await run_flight(flight, NullSink())


if __name__ == "__main__":
    main()
