"""What the flight recorder costs during a real rehearsal (not a test; speed lives in bench/).

Flies the default mission (Lissajous windows, stretched to about ``--seconds`` of flight: 60 s,
``--quick`` 15 s) against sim_link at its default telemetry rates (PX4 v1.16's onboard-link
streams as measured on SITL: ~340 messages/s), twice in this one run: once with the flight recorder
(groundstation.recording.recorder: flight.mcap + flight.rrd, as ``rehearse`` does) and once without it
(``MissionRunner(recorder=None)``); ``--order`` says which first. Between the ground station and
sim_link sits a UDP relay in its own process that stamps every SET_POSITION_TARGET_LOCAL_NED datagram
on arrival: the setpoint period as the RECEIVER sees it, network and both event loops included.

Figures:
  cpu_s_per_min       recorder writer-thread CPU seconds per flight minute (summary.json writer_cpu_s)
  process_cpu_delta_s_per_min   ground-station process CPU with minus without recording, per minute
                      (includes the record_* enqueues on the hot path; noisy on a shared machine)
  bytes_per_min       flight.mcap + flight.rrd bytes per flight minute
  p99_ms_with / p99_ms_without  p99 of |period - 10 ms| of the setpoints at the receiver [ms]
  p99_ratio           p99_ms_with / p99_ms_without
The LAST line is one JSON object with those keys (and a few more).

    .venv/bin/python bench/recorder.py [--quick] [--seconds 60] [--order off-on] [--repeat K]

``--analysis-check`` instead flies the analysis test's mission twice with ``groundstation rehearse``
(sim_link noise and latency off, then noise on and 20 +- 5 ms one-way latency) and prints, as its
last line, the measured-vs-rollout discrepancy of groundstation.postflight.analysis for each.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

MSG_SETPOINT = 84


# --------------------------------------------------------------------------------------------
# The relay (runs as its own process: python bench/recorder.py --relay A_PORT OUT.json)
# --------------------------------------------------------------------------------------------


def mavlink_ids(data: bytes) -> list[int]:
    """Message ids of the MAVLink frames in one datagram (v1 and v2, signed or not)."""
    ids, i, n = [], 0, len(data)
    while i + 8 <= n:
        magic = data[i]
        if magic == 0xFD:
            plen, incompat = data[i + 1], data[i + 2]
            if i + 10 > n:
                break
            ids.append(data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16)
            i += 10 + plen + 2 + (13 if incompat & 1 else 0)
        elif magic == 0xFE:
            plen = data[i + 1]
            ids.append(data[i + 5])
            i += 6 + plen + 2
        else:
            break
    return ids


def relay_main(gcs_port: int, out: str) -> int:
    """Forward vehicle <-> ground station; stamp each setpoint datagram from the ground station."""
    to_veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # sim_link sends here (its --remote)
    to_veh.bind(("127.0.0.1", 0))
    to_gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the ground station's peer
    to_gcs.bind(("127.0.0.1", 0))
    print(f"RELAY vehicle_side={to_veh.getsockname()[1]} gcs_side={to_gcs.getsockname()[1]}", flush=True)
    stamps: list[int] = []
    stop = [False]

    def on_term(*_):
        stop[0] = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(to_veh, selectors.EVENT_READ)
    sel.register(to_gcs, selectors.EVENT_READ)
    vehicle = None
    gcs = ("127.0.0.1", gcs_port)
    while not stop[0]:
        for key, _ in sel.select(0.2):
            s = key.fileobj
            try:
                data, addr = s.recvfrom(65536)
            except OSError:
                continue
            if s is to_veh:
                vehicle = addr
                to_gcs.sendto(data, gcs)
            else:
                t = time.monotonic_ns()
                if MSG_SETPOINT in mavlink_ids(data):
                    stamps.append(t)
                if vehicle is not None:
                    to_veh.sendto(data, vehicle)
    Path(out).write_text(json.dumps(stamps))
    return 0


# --------------------------------------------------------------------------------------------
# One flight
# --------------------------------------------------------------------------------------------


def bench_mission(seconds: float, root: Path):
    """The default mission with as many 3 s Lissajous windows as make ~``seconds`` of flight."""
    import yaml

    from groundstation.flight.mission_config import flown_minimum_jerk, parse_mission

    raw = yaml.safe_load((REPO / "flight_configs" / "default.yaml").read_text())
    raw["name"] = "bench_recorder"
    # minimum jerk: what is measured is the recording, not in-flight planning
    flown_minimum_jerk(raw)
    overhead = 4.0 + raw["timing"]["hover_before_s"] + raw["timing"]["hover_after_s"] + 4.0
    raw["trajectory"]["lissajous"]["windows"] = max(1, int(round((seconds - overhead) / 3.0)))
    raw["logging"]["root"] = str(root)
    # a shared machine must not abort the measurement (the watchdogs have their own tests)
    raw["safety"].update(odometry_max_age_s=5.0, heartbeat_timeout_s=10.0)
    return parse_mission(raw, source="<bench_recorder>")


def receiver_jitter(stamps_ns: list[int], rate_hz: float) -> dict:
    t = np.asarray(stamps_ns, dtype=np.int64) * 1e-9
    if len(t) < 3:
        return {"n": int(len(t))}
    dev = np.abs(np.diff(t) - 1.0 / rate_hz)
    return {
        "n": int(len(t)),
        "p50_ms": float(np.percentile(dev, 50) * 1e3),
        "p99_ms": float(np.percentile(dev, 99) * 1e3),
        "max_ms": float(dev.max() * 1e3),
        "gaps": int(np.sum(np.diff(t) > 1.5 / rate_hz)),
    }


def fly_once(mission, workdir: Path, recording: bool) -> dict:
    """One flight against sim_link through the relay; the figures of this flight."""
    from groundstation.flight.console import Console
    from groundstation.flight.rehearsal import SimLinkProcess
    from groundstation.flight.runner import FlightOptions, MissionRunner
    from groundstation.flight.streamer import GIL_SWITCH_INTERVAL_S
    from groundstation.recording.recorder import Recorder, RecorderConfig
    from groundstation.vehicle.link import GCSIdentity

    workdir.mkdir(parents=True, exist_ok=True)
    gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs_sock.bind(("127.0.0.1", 0))
    stamps_file = workdir / "relay_stamps.json"
    relay = subprocess.Popen(
        [sys.executable, __file__, "--relay", str(gcs_sock.getsockname()[1]), str(stamps_file)],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    line = relay.stdout.readline()
    veh_side = int(line.split("vehicle_side=")[1].split()[0])
    sim = SimLinkProcess(
        workdir / "sim", extra_args=["--remote", f"127.0.0.1:{veh_side}"], sysid=mission.link.target_sysid
    )
    rec = None
    try:
        sim.start()
        sim.gcs_sock.close()  # sim_link talks to the relay, not to this socket
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)  # as the CLI's _fly
        options = FlightOptions(
            url=f"udp://127.0.0.1:{gcs_sock.getsockname()[1]}",
            identity=GCSIdentity(mission.link.gcs_sysid, mission.link.gcs_compid),
            target_sysid=mission.link.target_sysid,
            private_dialect="on",
            sock=gcs_sock,
        )
        if recording:
            rec = Recorder(
                mission.logging.root,
                mission.name,
                mission_yaml=mission.to_yaml(),
                config=RecorderConfig(rerun=mission.logging.rerun),
            )
            rec.start()
        runner = MissionRunner(mission, options, recorder=rec, console=Console(quiet=True))
        cpu0 = time.process_time()
        t0 = time.monotonic()
        result = asyncio.run(runner.run())
        wall = time.monotonic() - t0
        summary = rec.close(exit_status=int(result.exit_code), reason=result.reason) if rec else None
        cpu = time.process_time() - cpu0
    finally:
        sim.stop()
        sim.cleanup()
        relay.send_signal(signal.SIGTERM)
        relay.wait(10)
    stamps = json.loads(stamps_file.read_text()) if stamps_file.exists() else []
    out = {
        "recording": recording,
        "exit_code": int(result.exit_code),
        "reason": result.reason,
        "wall_s": wall,
        "process_cpu_s": cpu,
        "streamer": result.streamer,
        "receiver": receiver_jitter(stamps, mission.stream.rate_hz),
    }
    if summary is not None:
        out.update(
            duration_s=summary["duration_s"],
            writer_cpu_s=summary["writer_cpu_s"],
            files_bytes=summary["files_bytes"],
            dropped=summary["dropped_records"],
            writer_errors=summary["writer_errors"],
            folder=summary["folder"],
        )
    return out


def analysis_check(tmp: Path) -> dict:
    """The analysis against a direct rollout on real rehearsals: the test's mission (one window
    after a 4 s hover) flown by ``groundstation rehearse`` with sim_link's noise and added latency
    off, then with noise on and 20 +- 5 ms one-way latency; relative discrepancy of the measured g
    from the model rollout's g per window."""
    import re

    import yaml

    from groundstation.flight.mission_config import flown_minimum_jerk
    from groundstation.postflight import analysis, flight_log

    raw = yaml.safe_load((REPO / "flight_configs" / "default.yaml").read_text())
    raw["name"] = "bench_analysis"
    flown_minimum_jerk(raw)
    raw["trajectory"]["lissajous"]["windows"] = 1
    raw["timing"].update(hover_before_s=4.0, hover_after_s=1.0)
    raw["safety"].update(odometry_max_age_s=5.0, heartbeat_timeout_s=10.0)
    raw["logging"]["root"] = str(tmp / "logs")
    mfile = tmp / "bench_analysis.yaml"
    mfile.write_text(yaml.safe_dump(raw, sort_keys=False))
    out = {}
    for label, sim_args in (
        ("noise_latency_off", ["--sim-arg=--no-noise"]),
        ("noise_latency_on", ["--sim-arg=--latency=0.02", "--sim-arg=--jitter=0.005"]),
    ):
        res = subprocess.run(
            [sys.executable, "-m", "groundstation", "rehearse", str(mfile), "--quiet", *sim_args],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=600,
        )
        m = re.search(r"^log folder: (.+)$", res.stdout, re.M)
        if res.returncode != 0 or not m:
            out[label] = {"error": f"rehearse exit {res.returncode}", "tail": res.stdout[-500:]}
            continue
        a = analysis.analyze(flight_log.load_flight(m.group(1)))
        ws = [w for w in a.windows if w.usable]
        out[label] = {
            "windows": [
                {
                    "name": w.name,
                    "g": w.g,
                    "rollout_g": w.rollout_g,
                    "discrepancy": (w.g - w.rollout_g) / w.rollout_g,
                    "lag_s": w.lag_s,
                    "setpoint_gaps": w.setpoint_gaps,
                }
                for w in ws
            ],
            "latency_one_way_ms": a.time_alignment.get("latency_one_way_ms"),
        }
        print(f"{label}: {out[label]}", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="flight length to aim at (default 60)")
    ap.add_argument("--quick", action="store_true", help="15 s flights")
    ap.add_argument("--order", choices=("on-off", "off-on"), default="off-on")
    ap.add_argument("--repeat", type=int, default=1, help="fly this many on/off pairs (median pair reported)")
    ap.add_argument("--keep", action="store_true", help="keep the flight folder (printed)")
    ap.add_argument(
        "--analysis-check",
        action="store_true",
        help="instead: analysis vs direct rollout on two rehearsals (noise/latency off and on)",
    )
    ap.add_argument("--relay", nargs=2, metavar=("GCS_PORT", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.relay:
        return relay_main(int(args.relay[0]), args.relay[1])
    if args.analysis_check:
        tmp = Path(tempfile.mkdtemp(prefix="bench_analysis_"))
        print(json.dumps(analysis_check(tmp)))
        return 0
    seconds = 15.0 if args.quick else args.seconds
    tmp = Path(tempfile.mkdtemp(prefix="bench_recorder_"))
    mission = bench_mission(seconds, tmp / "logs")
    # Warm up what the first flight would otherwise pay for alone: the planner's JAX compilation
    # and the recorder's imports (foxglove, rerun).
    from groundstation.flight.planning import plan_for_vehicle
    from groundstation.recording.recorder import preload

    plan_for_vehicle(mission, {})
    preload(rerun=mission.logging.rerun)
    pairs = []
    for k in range(args.repeat):
        runs = {}
        for mode in args.order.split("-"):
            runs[mode] = fly_once(mission, tmp / f"{mode}{k}", recording=(mode == "on"))
            r = runs[mode]
            print(
                f"recording {mode}: exit {r['exit_code']} {r['reason']!r}, {r['wall_s']:.1f} s wall, process CPU "
                f"{r['process_cpu_s']:.2f} s, receiver {r['receiver']}",
                flush=True,
            )
        pairs.append(runs)
    # With --repeat > 1 the pair with the median ratio is reported (a shared machine is noisy).
    ratios = [
        (p["on"]["receiver"].get("p99_ms") or math.nan) / (p["off"]["receiver"].get("p99_ms") or math.nan)
        for p in pairs
    ]
    runs = pairs[int(np.argsort(ratios)[len(ratios) // 2])]
    on, off = runs["on"], runs["off"]
    minutes = on["duration_s"] / 60.0
    files = sum(v for v in on["files_bytes"].values() if v)
    res = {
        "flight_s_aimed": seconds,
        "flight_min_recorded": minutes,
        "exit_codes": [on["exit_code"], off["exit_code"]],
        "cpu_s_per_min": on["writer_cpu_s"] / minutes,
        "process_cpu_delta_s_per_min": (on["process_cpu_s"] / on["wall_s"] - off["process_cpu_s"] / off["wall_s"])
        * 60.0,
        "bytes_per_min": files / minutes,
        "mcap_bytes_per_min": (on["files_bytes"].get("flight.mcap") or 0) / minutes,
        "rrd_bytes_per_min": (on["files_bytes"].get("flight.rrd") or 0) / minutes,
        "p99_ms_with": on["receiver"].get("p99_ms"),
        "p99_ms_without": off["receiver"].get("p99_ms"),
        "p50_ms_with": on["receiver"].get("p50_ms"),
        "p50_ms_without": off["receiver"].get("p50_ms"),
        "setpoints_with": on["receiver"].get("n"),
        "setpoints_without": off["receiver"].get("n"),
        "skipped_with": (on["streamer"] or {}).get("skipped"),
        "skipped_without": (off["streamer"] or {}).get("skipped"),
        "dropped_records": on["dropped"],
        "writer_errors": on["writer_errors"],
        "load_avg_1min": os.getloadavg()[0],
        "pairs": len(pairs),
        "p99_ratio_all_pairs": ratios,
    }
    w, wo = res["p99_ms_with"], res["p99_ms_without"]
    res["p99_ratio"] = (w / wo) if (w is not None and wo) else None
    if args.keep:
        res["folder"] = on["folder"]
    else:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(res))
    return 0 if all(p[m]["exit_code"] == 0 for p in pairs for m in p) else 1


if __name__ == "__main__":
    sys.exit(main())
