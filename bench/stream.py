"""Setpoint timing measured at the RECEIVER, during a rehearsal flight with logging on.

    .venv/bin/python bench/stream.py                      # every case, long flights, 3 of each
    .venv/bin/python bench/stream.py --quick              # the plain case, one 20 s flight
    .venv/bin/python bench/stream.py --quick --case all   # every case, one short flight each
    .venv/bin/python bench/stream.py --quick --case plain,replanning --repeats 4   # 4 of each, interleaved

Cases (``--case``): ``plain`` (flight_configs/default.yaml flown minimum jerk: nothing is planned in
flight), ``thread`` (the plain flight with ``stream.sender: thread``: the streamer thread sends
instead of the sender process, as before it existed), ``replanning`` (flight_configs/long_figure.yaml: every window re-solved in flight by the
planning process while the stream runs), ``hog`` (the plain flight with one busy process
beside it) and ``live`` (the plain flight with ``--live``: the Rerun recording also streamed to a
viewer process on loopback, ``rerun --save``, which receives it as a viewer does without drawing
it; the case also checks that the viewer got every row of flight.rrd: ``entities_short``). Each case has its own bare
sender in the same run, under the same load.

Set-up (all on 127.0.0.1, ephemeral ports):

    groundstation fly (own process)  <->  tap (this process)  <->  sim_link (own process)
    bare sender (own process)          ->  tap

The tap forwards every datagram both ways and timestamps each SET_POSITION_TARGET_LOCAL_NED (84)
with the KERNEL's receive time (SO_TIMESTAMPNS), so that the receiver's own scheduling does not
enter the figures. In the same run, a bare sender (a minimal loop sending message 84 on absolute
deadlines with time.sleep, nothing else, in a process of its own scheduled as the ground station's
sender is: SCHED_FIFO at SENDER_RT_PRIORITY beside the sender process, nice STREAMER_NICE beside
the streamer thread, so that neither is favoured by the kernel) streams to a second tap socket,
for the baseline.

Repeats (``--repeats N``, default 3, ``--quick`` 1): the cases are flown N times each, interleaved
(a slow spell of the machine meets every case), and a case's p50 / p99 are those of all its
flights' deviations pooled, each sender's over the same spans: one 20 s flight's p99 rests on its
~20 worst periods, and on this 2-core machine one flight's ratio moved 0.6-3.6 x between flights
minutes apart. Every flight's own ratio is listed beside it (``p99_ratio_runs``). The sender's own
side is given too: how late each woke behind its deadline (wake_late_p50/p99_ms from the flight's
MCAP, bare_wake_late_p50/p99_ms from the bare sender), which for the streamer thread (case
``thread``) includes taking the GIL back.

Figures (ms; the period's deviation from nominal 1/rate): p50_ms, p99_ms, max_ms, max_gap_ms (the
longest interval), skipped (deadlines the streamer itself counted as skipped), bursts (intervals
shorter than a quarter period: a burst after a stall), and bare_p50_ms, bare_p99_ms, bare_max_ms,
bare_max_gap_ms, p99_ratio = p99_ms / bare_p99_ms; with the plain case in the run,
CASE_p99_ratio_to_plain for every other case. Targets: p99 within 1.25 x bare, no gap over
250 ms, no burst. The LAST line is one JSON object: the first case's figures at its top level
(the keys above), each further case's under its name, and ``cases``: p99, bare p99, ratio and
skipped of every case.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from groundstation import wire  # noqa: E402
from groundstation.flight.mission_config import flown_minimum_jerk  # noqa: E402
from groundstation.flight.rehearsal import SimLinkProcess  # noqa: E402
from groundstation.flight.streamer import SENDER_RT_PRIORITY, STREAMER_NICE  # noqa: E402
from groundstation.postflight import flight_log  # noqa: E402

MSG_84 = 84
# Linux: SO_TIMESTAMPNS (= SCM_TIMESTAMPNS) is 35; Python does not export the name.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


def _timestamped_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
    s.bind(("127.0.0.1", 0))
    return s


def _recv(sock: socket.socket):
    data, anc, _flags, addr = sock.recvmsg(65535, 64)
    t = None
    for level, kind, raw in anc:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
            sec, nsec = struct.unpack("qq", raw[:16])
            t = sec + nsec * 1e-9
    return data, t if t is not None else time.time(), addr


def _msgid(data: bytes) -> int | None:
    if len(data) >= 10 and data[0] == 0xFD:
        return data[7] | data[8] << 8 | data[9] << 16
    if len(data) >= 6 and data[0] == 0xFE:
        return data[5]
    return None


class Tap(threading.Thread):
    """GS <-> tap <-> vehicle, plus a sink for the bare sender; kernel timestamps of message 84."""

    def __init__(self):
        super().__init__(daemon=True, name="tap")
        self.gs_side = _timestamped_socket()  # the ground station sends here (udpout)
        self.vehicle_side = _timestamped_socket()  # sim_link sends here (--remote)
        self.bare_side = _timestamped_socket()  # the bare sender sends here
        self.gs_addr = None
        self.vehicle_addr = None
        self.t84: list[float] = []
        self.t_bare: list[float] = []
        self.stop = threading.Event()

    def run(self):
        socks = [self.gs_side, self.vehicle_side, self.bare_side]
        while not self.stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.1)
            for s in ready:
                data, t, addr = _recv(s)
                if s is self.gs_side:
                    self.gs_addr = addr
                    if _msgid(data) == MSG_84:
                        self.t84.append(t)
                    if self.vehicle_addr is not None:
                        self.vehicle_side.sendto(data, self.vehicle_addr)
                elif s is self.vehicle_side:
                    self.vehicle_addr = addr
                    if self.gs_addr is not None:
                        self.gs_side.sendto(data, self.gs_addr)
                else:
                    if _msgid(data) == MSG_84:
                        self.t_bare.append(t)


def bare_sender(
    port: int,
    rate: float,
    stop: threading.Event,
    nice: int | None = None,
    lateness_out: str | None = None,
    rt_priority: int | None = None,
    wait_go: bool = False,
) -> tuple[float, float]:
    """The baseline: message 84 on absolute deadlines, time.sleep, nothing else; scheduled as
    the ground station's sender is (the sender process SCHED_FIFO at SENDER_RT_PRIORITY where
    permitted, else at STREAMER_NICE; the streamer thread at STREAMER_NICE): a baseline scheduled
    below it would lose the cores to it and flatter the ratio. Returns its CPU and wall time
    over the sending loop alone (s), for bench/flight_cpu.py's baseline.

    Everything it needs is made BEFORE its priority is raised, and it sends only once told to
    (``wait_go``: a line on stdin, when the flight's stream starts): pymavlink's dialect takes 0.4 s of CPU to
    build, and built at SCHED_FIFO it held one of the two cores from the ground station's
    process 0.3 s into every stream (beside the hog, the only other core was the hog's: the
    30-80 ms "start-of-stream stall" of the earlier runs, which was this baseline's, not the
    ground station's)."""
    from groundstation.flight.streamer import raise_process_priority

    codec = wire.make_codec(250, 1)
    codec.set_position_target_local_ned_encode(0, 1, 1, 1, 0, *([0.0] * 11)).pack(codec)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    period = 1.0 / rate
    late = []  # wake-up lateness behind the deadline [s], as the streamer logs its own
    if wait_go and not sys.stdin.readline():  # the go: the flight's first setpoint reached the tap
        return 0.0, 0.0  # no go (the flight ended before it streamed): nothing to measure
    raise_process_priority(os.getpid(), nice, rt_priority)
    c0 = time.process_time()
    t0 = time.monotonic()
    k = 0
    while not stop.is_set():
        deadline = t0 + k * period
        now = time.monotonic()
        if now < deadline:
            time.sleep(deadline - now)
            now = time.monotonic()
        due = int((now - t0) * rate)
        k = max(k, due)
        msg = codec.set_position_target_local_ned_encode(int(now * 1000) & 0xFFFFFFFF, 1, 1, 1, 0, *([0.0] * 11))
        s.sendto(msg.pack(codec), ("127.0.0.1", port))
        late.append(now - (t0 + k * period))
        k += 1
    used = time.process_time() - c0, time.monotonic() - t0
    s.close()
    if lateness_out:
        np.save(lateness_out, np.asarray(late))
    return used


def figures(t: list[float], rate: float) -> dict:
    t = np.asarray(t)
    if len(t) < 10:
        raise SystemExit(f"bench: only {len(t)} setpoints received")
    d = np.diff(t)
    dev = np.abs(d - 1.0 / rate) * 1e3
    return {
        "n": int(len(t)),
        "p50_ms": float(np.percentile(dev, 50)),
        "p99_ms": float(np.percentile(dev, 99)),
        "max_ms": float(dev.max()),
        "max_gap_ms": float(d.max() * 1e3),
        "bursts": int(np.sum(d < 0.25 / rate)),
        "receiver_missing": int(np.sum(np.maximum(np.round(d * rate) - 1, 0))),
    }


#: The cases: the mission flown, whether a CPU hog runs beside the flight, whether it is live, and
#: who sends the setpoints (stream.sender: the sender process, or the streamer thread itself).
CASES = {
    # minimum jerk, nothing planned in flight
    "plain": ("default.yaml", False, False, "process"),
    # dynamics-aware with the shipped PX4 penalty: every window re-solved in flight by the
    # planning process (groundstation.flight.replan_worker) while the stream runs
    "replanning": ("long_figure.yaml", False, False, "process"),
    # the plain flight with one busy process beside it (a browser tab, a video decoder)
    "hog": ("default.yaml", True, False, "process"),
    # the plain flight streamed live to a viewer process (--live)
    "live": ("default.yaml", False, True, "process"),
    # the plain flight with the streamer thread sending (stream.sender: thread, the design before
    # the sender process): what the sender process buys, in the same run
    "thread": ("default.yaml", False, False, "thread"),
}
HOG = "import time\nwhile True:\n    pass\n"


def mission_yaml(base: str, windows: int, log_root: Path, sender: str = "process") -> str:
    raw = yaml.safe_load((REPO / "flight_configs" / base).read_text())
    raw.setdefault("stream", {})["sender"] = sender
    raw["name"] = "bench_stream"
    raw["trajectory"]["lissajous"]["windows"] = windows
    if base == "default.yaml":  # the cases without in-flight planning fly the default minimum jerk
        flown_minimum_jerk(raw)
    raw.setdefault("link", {})["sim_link_dialect"] = "on"
    logging = raw.setdefault("logging", {})
    logging["root"] = str(log_root)
    # A looser odometry watchdog (1 s): on a loaded 2-core machine sim_link's own control loop
    # was seen to stall 0.3-0.6 s, which aborts the flight (rightly) and cuts the measurement short.
    raw.setdefault("safety", {})["odometry_max_age_s"] = 1.0
    assert logging.get("rerun", True) and logging.get("mcap", True)  # logging on
    return yaml.safe_dump(raw, sort_keys=False)


def run_case(case: str, quick: bool) -> dict:
    """One flight of the case, measured at the receiver beside the bare sender."""
    base, hog, live, sender = CASES[case]
    # Flight length = take-off 5.75 s + windows x 3 s + landing 7.6 s (+ AUTO.LAND).
    windows = (2 if case == "replanning" else 1) if quick else (8 if case == "replanning" else 16)
    rate = 100.0
    work = Path(tempfile.mkdtemp(prefix=f"bench_stream_{case}_"))
    mission = work / "bench_stream.yaml"
    mission.write_text(mission_yaml(base, windows, work / "logs", sender))
    hog_proc = subprocess.Popen([sys.executable, "-c", HOG]) if hog else None
    tap = Tap()
    tap.start()
    # sim_link sends to the tap's vehicle side instead of a ground-station socket.
    sim = SimLinkProcess(work / "sim", remote_port=tap.vehicle_side.getsockname()[1])
    sim.start()
    gs_url = f"udpout://127.0.0.1:{tap.gs_side.getsockname()[1]}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    viewer = None
    live_args: list[str] = []
    if live:
        viewer, live_url = _viewer(work)
        live_args = ["--live", live_url]
    # The bare sender is a process of its own (it used to be a thread of this process and
    # shared the GIL with the tap, which made the baseline depend on the traffic), started now
    # and made ready while the flight is planned; it sends from the flight's first setpoint on.
    bare = subprocess.Popen(
        [
            sys.executable,
            __file__,
            "--bare-sender",
            str(tap.bare_side.getsockname()[1]),
            "--bare-nice",
            str(STREAMER_NICE),
            "--bare-lateness",
            str(work / "bare_lateness.npy"),
            # the sender process's own scheduling (SCHED_FIFO where permitted), the thread's nice
            *(["--bare-rt", str(SENDER_RT_PRIORITY)] if sender == "process" else []),
        ],
        stdin=subprocess.PIPE,
    )
    gs = subprocess.Popen(
        [sys.executable, "-m", "groundstation", "fly", str(mission), "--url", gs_url, "--yes", "--quiet", *live_args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    out_lines: list[str] = []
    reader = threading.Thread(target=lambda: out_lines.extend(gs.stdout), daemon=True)
    reader.start()
    try:
        t_limit = time.monotonic() + 300
        while not tap.t84 and gs.poll() is None and time.monotonic() < t_limit:
            time.sleep(0.05)
        bare.stdin.write(b"go\n")  # it was made ready (and kept quiet) while the flight was planned
        bare.stdin.flush()
        rc = gs.wait(timeout=300)
    finally:
        bare.stdin.close()  # a sender still waiting for its go ends (SIGTERM would not wake it)
        bare.terminate()
        bare.wait(10)
        if gs.poll() is None:
            gs.send_signal(signal.SIGINT)
            gs.wait(60)
        if hog_proc is not None:
            hog_proc.kill()
            hog_proc.wait()
        if viewer is not None:
            viewer.terminate()
            viewer.wait(10)
        sim.stop()
        tap.stop.set()
        reader.join(5)
    out = "".join(out_lines)
    m = re.search(r"setpoints: (\d+) sent at ([\d.]+) Hz, (\d+) deadlines skipped", out)
    if m is None:
        print(out)
        raise SystemExit(f"bench: the ground station printed no streaming summary (exit {rc})")
    if rc != 0:
        # The figures of the streaming that happened still stand; say why the flight ended.
        why = re.search(r"^mission \S+: exit .*$", out, re.M)
        print(f"bench: the flight ended early (exit {rc}): {why.group(0) if why else '?'}")
    try:
        vstats = json.loads(sim.stats_file.read_text())
        vehicle_late = {
            "vehicle_max_tick_lateness_ms": round(vstats["max_lateness_s"] * 1e3, 1),
            "vehicle_late_ticks": vstats["late_ticks"],
        }
    except (OSError, ValueError, KeyError):
        vehicle_late = {}
    # The bare sender ran while the ground station streamed; compare over the same span.
    t84 = tap.t84
    tb = [t for t in tap.t_bare if t84[0] <= t <= t84[-1]]
    f = figures(t84, rate)
    b = figures(tb, rate)
    result = {
        "case": case,
        "mission": base,
        "windows": windows,
        "cpu_hog": hog,
        "sender": sender,
        "flight_s": round(t84[-1] - t84[0], 2),
        "rate_hz": rate,
        "n": f["n"],
        "p50_ms": round(f["p50_ms"], 4),
        "p99_ms": round(f["p99_ms"], 4),
        "max_ms": round(f["max_ms"], 3),
        "max_gap_ms": round(f["max_gap_ms"], 3),
        "skipped": int(m.group(3)),
        "bursts": f["bursts"],
        "receiver_missing": f["receiver_missing"],
        "bare_p50_ms": round(b["p50_ms"], 4),
        "bare_p99_ms": round(b["p99_ms"], 4),
        "bare_max_ms": round(b["max_ms"], 3),
        "bare_max_gap_ms": round(b["max_gap_ms"], 3),
        "p99_ratio": round(f["p99_ms"] / b["p99_ms"], 3) if b["p99_ms"] > 0 else None,
        "exit_code": rc,
        "load_avg_1min": round(os.getloadavg()[0], 2),
        **vehicle_late,
    }
    g = re.search(r"longest GC pause ([\d.]+) ms \((\d+) collections\)", out)
    if g:
        result["gs_gc_max_pause_ms"] = float(g.group(1))
    try:
        folder = Path(re.search(r"^log folder: (.+)$", out, re.M).group(1))
        summary = json.loads((folder / "summary.json").read_text())
        result["gs_cpu"] = summary.get("cpu")
        log = flight_log.load_flight(folder)  # read once: the outcomes and the lateness both come from it
        result["replanning_outcomes"] = _replanning_outcomes(log)
        result["recorder_dropped"] = summary.get("dropped_records")
        result["recorder_writer_errors"] = summary.get("writer_errors")
        if live:
            result["live_view"] = _live_check(folder, work / "live.rrd", summary)
        result.update(_wake_lateness(log, work / "bare_lateness.npy"))
    except (AttributeError, OSError, ValueError):
        pass
    # the raw period deviations, for the figures pooled over repeats (not printed)
    result["_dev"] = _deviations(t84, rate)
    result["_bare_dev"] = _deviations(tb, rate)
    result["targets_met"] = bool(
        result["p99_ratio"] is not None
        and result["p99_ratio"] <= 1.25
        and result["max_gap_ms"] <= 250
        and result["bursts"] == 0
    )
    print(
        f"[{case}] streamer (receiver, kernel timestamps): n={f['n']} p50 {f['p50_ms']:.3f} ms, "
        f"p99 {f['p99_ms']:.3f} ms, max {f['max_ms']:.2f} ms, max gap {f['max_gap_ms']:.2f} ms, "
        f"skipped {result['skipped']}, bursts {f['bursts']}"
    )
    print(
        f"[{case}] bare sender (same run):                 n={b['n']} p50 {b['p50_ms']:.3f} ms, "
        f"p99 {b['p99_ms']:.3f} ms, max {b['max_ms']:.2f} ms, max gap {b['max_gap_ms']:.2f} ms"
    )
    if "wake_late_p99_ms" in result:
        print(
            f"[{case}] wake-up behind the deadline, p99: the {sender} sending {result['wake_late_p99_ms']:.3f} ms, "
            f"bare sender {result.get('bare_wake_late_p99_ms', float('nan')):.3f} ms"
        )
    return result


def _deviations(t: list[float], rate: float) -> np.ndarray:
    return np.abs(np.diff(np.asarray(t)) - 1.0 / rate) * 1e3


def _wake_lateness(log, bare_file: Path) -> dict:
    """The SENDER's side of the same figures: how late each sender woke behind its deadline
    (the send times the flight logged: the sender process's, or the streamer thread's after
    time.sleep, which includes taking the GIL back; the bare sender's from its own clock), p50 / p99 in ms over the same flight (``log``:
    the flight's groundstation.postflight.flight_log.FlightLog)."""
    late = log.setpoints.lateness * 1e3
    late = late[np.isfinite(late)]
    out = {
        "wake_late_p50_ms": round(float(np.percentile(late, 50)), 4),
        "wake_late_p99_ms": round(float(np.percentile(late, 99)), 4),
    }
    if bare_file.exists():
        bare = np.load(bare_file) * 1e3
        out["bare_wake_late_p50_ms"] = round(float(np.percentile(bare, 50)), 4)
        out["bare_wake_late_p99_ms"] = round(float(np.percentile(bare, 99)), 4)
    return out


def summarise(runs: list[dict]) -> dict:
    """One case's figures over its repeated flights. p50_ms / p99_ms / bare_p50_ms / bare_p99_ms
    are percentiles of ALL the case's period deviations pooled (each sender's over the same spans),
    and p99_ratio is their ratio: one run's p99 rests on its ~20 worst periods and moved 0.6-3.6 x
    between runs minutes apart here, the pooled one on every flight's. Beside them: every run's
    own ratio (and their median), the worst max and gap, the total skipped, bursts and replanning
    outcomes; the case's other keys (its CPU, the vehicle's lateness, the live check) are its last
    flight's."""
    if len(runs) == 1:
        return {k: v for k, v in runs[0].items() if not k.startswith("_")}

    def med(key: str) -> float:
        return round(float(np.median([r[key] for r in runs])), 4)

    out = {k: v for k, v in runs[-1].items() if not k.startswith("_")}
    dev = np.concatenate([r["_dev"] for r in runs])
    bare = np.concatenate([r["_bare_dev"] for r in runs])
    for key, x, q in (("p50_ms", dev, 50), ("p99_ms", dev, 99), ("bare_p50_ms", bare, 50), ("bare_p99_ms", bare, 99)):
        out[key] = round(float(np.percentile(x, q)), 4)
    out["p99_ratio"] = round(out["p99_ms"] / out["bare_p99_ms"], 3)
    out["p99_ratio_runs"] = [r["p99_ratio"] for r in runs]
    out["p99_ratio_median_of_runs"] = med("p99_ratio")
    out["load_avg_1min"] = med("load_avg_1min")
    for key in ("wake_late_p50_ms", "wake_late_p99_ms", "bare_wake_late_p50_ms", "bare_wake_late_p99_ms"):
        if all(key in r for r in runs):
            out[key] = med(key)  # medians over runs (the lateness arrays are not kept)
    for key in ("max_ms", "max_gap_ms", "bare_max_ms", "bare_max_gap_ms"):
        out[key] = max(r[key] for r in runs)
    for key in ("n", "skipped", "bursts", "receiver_missing"):
        out[key] = sum(r[key] for r in runs)
    outcomes = [r["replanning_outcomes"] for r in runs if r.get("replanning_outcomes")]
    if outcomes:
        out["replanning_outcomes"] = {k: sum(o[k] for o in outcomes) for k in ("spliced", "kept")}
    out["exit_code"] = max(r["exit_code"] for r in runs)
    out["repeats"] = len(runs)
    out["targets_met"] = bool(out["p99_ratio"] <= 1.25 and out["max_gap_ms"] <= 250 and out["bursts"] == 0)
    return out


def _viewer(work: Path) -> tuple[subprocess.Popen, str]:
    """A viewer process on loopback that receives the live recording (and saves it, for the check)."""
    from groundstation.recording import live_view
    from groundstation.recording.rrd_file import rerun_cli

    port = live_view.free_port()
    log = open(work / "viewer.log", "wb")  # the viewer process keeps it
    proc = subprocess.Popen(
        [rerun_cli(), "--port", str(port), "--bind", "127.0.0.1", "--save", str(work / "live.rrd")],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    if not live_view.wait_listening("127.0.0.1", port, 30.0, proc):
        raise SystemExit(f"bench: the viewer process did not listen on {port} (see {work / 'viewer.log'})")
    return proc, f"rerun+http://127.0.0.1:{port}/proxy"


def _live_check(folder: Path, live_rrd: Path, summary: dict) -> dict:
    """Did the viewer get the whole recording? Rows per entity, viewer against flight.rrd: none
    may have fewer (the flown path has more: one strip per batch, and the viewer's batches are
    0.5 s against the file's 2 s)."""
    from groundstation.recording import rrd_file

    try:
        got = rrd_file.rrd_rows(live_rrd)
    except rrd_file.RrdFileError as exc:
        return {"error": str(exc)}
    want = rrd_file.rrd_rows(folder / "flight.rrd")
    missing = {k: want[k] - got.get(k, 0) for k in want if got.get(k, 0) < want[k]}
    return {
        "rows_file": sum(want.values()),
        "rows_viewer": sum(got.values()),
        "entities_short": missing,
        "live_summary": summary.get("live"),
    }


def _replanning_outcomes(log) -> dict | None:
    """{"spliced": n, "kept": n} of the flight's in-flight re-solves, from its MCAP events."""
    outs = [e for e in log.events if e.message.startswith("replan mission[")]
    if not outs:
        return None
    return {
        "spliced": sum(bool(e.data.get("spliced")) for e in outs),
        "kept": sum(not e.data.get("spliced") for e in outs),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short flights (the plain case only, unless --case)")
    ap.add_argument(
        "--case",
        default=None,
        help="which flight(s), comma-separated: plain, replanning, hog, live, or all (default: all; --quick: plain)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="flights per case, interleaved (default 3; --quick 1): each case's figures pool their deviations",
    )
    ap.add_argument("--bare-sender", type=int, metavar="PORT", help=argparse.SUPPRESS)
    ap.add_argument("--bare-nice", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--bare-rt", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--bare-lateness", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.bare_sender:  # the baseline's own process (run_case starts it)
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        bare_sender(a.bare_sender, 100.0, stop, a.bare_nice, a.bare_lateness, a.bare_rt, wait_go=True)
        return 0
    # SIGTERM: unwind (the finally in run_case stops the vehicle and the ground station).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    which = a.case or ("plain" if a.quick else "all")
    cases = list(CASES) if which == "all" else which.split(",")
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        ap.error(f"--case: unknown {', '.join(unknown)} (known: {', '.join(CASES)}, all)")
    repeats = a.repeats if a.repeats is not None else (1 if a.quick else 3)
    if repeats < 1:
        ap.error("--repeats: at least 1")
    runs: dict[str, list[dict]] = {case: [] for case in cases}
    for i in range(repeats):  # interleaved, so that a slow spell of the machine meets every case
        for case in cases:
            if repeats > 1:
                print(f"[{case}] flight {i + 1} of {repeats}")
            runs[case].append(run_case(case, a.quick))
    results = {case: summarise(runs[case]) for case in cases}
    # The stream's own keys are the first case's (plain, when it ran); every case in full below.
    first = results[cases[0]]
    out = {k: v for k, v in first.items() if k not in ("gs_cpu", "replanning_outcomes")}
    for case in cases[1:]:
        out[case] = results[case]
    if len(cases) > 1 or cases[0] != "plain":
        out["cases"] = {c: {k: results[c][k] for k in ("p99_ms", "bare_p99_ms", "p99_ratio", "skipped")} for c in cases}
    if "plain" in results:
        # each case against the plain flight of the same run: what planning in flight, a busy
        # neighbour or the live view add to the ground station's own 100 Hz path (the bare
        # sender's sub-millisecond p99 varies 3-4 x between runs minutes apart on one machine)
        for case in cases:
            if case != "plain":
                out[f"{case}_p99_ratio_to_plain"] = round(results[case]["p99_ms"] / results["plain"]["p99_ms"], 3)
    out["targets_met"] = all(r["targets_met"] for r in results.values())
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
