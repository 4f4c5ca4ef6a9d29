"""What the ground station costs the laptop in flight: CPU per flight minute, by thread.

    .venv/bin/python bench/flight_cpu.py            # 3 flights of each mission
    .venv/bin/python bench/flight_cpu.py --quick    # 1 flight of each

Flies ``groundstation rehearse`` (its own process, against the sim_link it starts, logging on)
with two missions and reads each flight's ``cpu`` report from summary.json
(groundstation.flight.cpu_meter: Linux per-thread accounting, from OFFBOARD to the plan's end):

- steady flight: flight_configs/default.yaml flown minimum jerk (``trajectory.planner: min_jerk``,
  no penalty: no in-flight planning; the default itself plans dynamics-aware);
- replanning: flight_configs/long_figure.yaml (dynamics-aware, shipped PX4 penalty, each of its
  4 windows re-solved in flight by the planning process).

Baseline, in the same run: a bare 100 Hz sender in a process of its own (message 84 on absolute
deadlines with time.sleep, nothing else: bench/stream.py's), whose CPU is the least any Python
ground station streaming at 100 Hz can cost on this machine. Figures (medians over the flights):
cpu_pct_one_core (the ground station in steady flight: its process and its setpoint sender
process, steady_process_pct + steady_sender_pct; target <= 15), the process's split
steady_by_thread_pct, cpu_pct_replanning (all of it, the planning process too, in the replanning
flight), replanning_gs_pct (without the planning process) and replanning_planner_pct, cpu_s_per_flight_minute,
bare_sender_pct, ratio = cpu_pct_one_core / bare_sender_pct. The LAST line is one JSON object.

Beside PX4 (``--px4 BUILD``, default $PX4_SITL_BUILD when ``--vehicle px4``): the same figures for
``groundstation fly`` against PX4 v1.16 SITL with SIH (tests/px4_missions.py's harness: a fresh PX4
per flight, instance 0, its onboard link 14540): flight_configs/px4_sitl.yaml for steady flight and
px4_long_figure.yaml (4 windows replanned in flight) for replanning, and px4_cpu_pct_one_core, PX4's
own CPU over the ground station's run. ``vehicle`` in the JSON says which was flown.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
MISSIONS = {
    "steady": REPO / "flight_configs" / "default.yaml",
    "replanning": REPO / "flight_configs" / "long_figure.yaml",
}
PX4_MISSIONS = {
    "steady": REPO / "flight_configs" / "px4_sitl.yaml",
    "replanning": REPO / "flight_configs" / "px4_long_figure.yaml",
}
#: The bare sender's process: its CPU is counted over its sending loop only (not its start-up).
BARE = (
    "import json, sys, threading, time, socket; sys.path.insert(0, {bench!r}); from stream import bare_sender; "
    "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(('127.0.0.1', 0)); stop = threading.Event(); "
    "threading.Timer({secs}, stop.set).start(); "
    "print(json.dumps(bare_sender(s.getsockname()[1], 100.0, stop)))"
)


def mission_file(case: str, quick: bool, work: Path, sender: str | None = None) -> Path:
    """The case's mission; --quick shortens it (hovers of 1 s, 2 windows for the replanning
    case) so that both flights fit in about a minute. The steady case flies minimum jerk.
    ``sender``: the mission's stream.sender (None: the mission's own, the sender process)."""
    if not quick and case != "steady" and sender is None:
        return MISSIONS[case]
    from groundstation.flight.mission_config import flown_minimum_jerk

    raw = yaml.safe_load(MISSIONS[case].read_text())
    if sender is not None:
        raw.setdefault("stream", {})["sender"] = sender
    if case == "steady":
        flown_minimum_jerk(raw)
    if quick:
        raw["timing"] = {**raw.get("timing", {}), "hover_before_s": 1.0, "hover_after_s": 1.0}
    if quick and case == "replanning":
        raw["trajectory"]["lissajous"]["windows"] = 2
    path = work / f"{case}.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def fly(mission: Path, root: Path) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "groundstation", "rehearse", str(mission), "--log-root", str(root), "--quiet"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    m = re.search(r"^log folder: (.+)$", out.stdout, re.M)
    if m is None:
        raise SystemExit(f"bench: {mission.name} wrote no log folder (exit {out.returncode}): {out.stdout[-800:]}")
    summary = json.loads((Path(m.group(1)) / "summary.json").read_text())
    cpu = summary.get("cpu") or {}
    if out.returncode != 0 or "process_pct_one_core" not in cpu:
        raise SystemExit(f"bench: {mission.name} exit {out.returncode}, cpu report {cpu!r}")
    skipped = (summary.get("streamer") or {}).get("skipped")
    return {**cpu, "skipped": skipped}


def fly_px4(mission: Path, root: Path, build: str) -> dict:
    """One flight of ``mission`` against a fresh PX4 SITL (tests/px4_missions.fly_once)."""
    sys.path.insert(0, str(REPO / "tests"))
    os.environ["PX4_SITL_BUILD"] = build
    from px4_missions import _px4_binary, fly_once

    b, px4 = _px4_binary()
    root.mkdir(parents=True, exist_ok=True)
    rec = fly_once(str(mission.relative_to(REPO)), b, px4, root, 0, 300.0, "as-launched")
    if not rec.get("passed") or not rec.get("folder"):
        raise SystemExit(f"bench: {mission.name} on PX4 failed: exit {rec.get('exit')}, {rec.get('reason')}")
    summary = json.loads((Path(rec["folder"]) / "summary.json").read_text())
    cpu = summary.get("cpu") or {}
    if "process_pct_one_core" not in cpu:
        raise SystemExit(f"bench: {mission.name} on PX4 wrote no cpu report")
    return {**cpu, "skipped": rec.get("skipped"), "px4_cpu_pct_one_core": rec.get("px4_cpu_pct_one_core")}


def bare_sender_pct(seconds: float) -> float:
    """CPU of a bare 100 Hz sender process over `seconds` s, in % of one core."""
    out = subprocess.run(
        [sys.executable, "-c", BARE.format(bench=str(REPO / "bench"), secs=seconds)],
        check=True,
        capture_output=True,
        text=True,
    )
    cpu, wall = json.loads(out.stdout.strip().splitlines()[-1])
    return 100.0 * cpu / wall


def _gs_pct(rep: dict) -> float:
    """The ground station's CPU without its planning process: its own process and the setpoint
    sender process's (groundstation.flight.sender_process)."""
    return rep["process_pct_one_core"] + rep.get("sender_process_pct", 0.0)


def median(xs):
    return round(statistics.median(xs), 2) if xs else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one flight of each mission")
    ap.add_argument("--flights", type=int, default=None, help="flights of each mission (default 3, --quick 1)")
    ap.add_argument(
        "--vehicle", choices=("sim_link", "px4"), default="sim_link", help="what is flown (default sim_link)"
    )
    ap.add_argument("--px4", default=os.environ.get("PX4_SITL_BUILD"), help="PX4 SITL build (default $PX4_SITL_BUILD)")
    ap.add_argument(
        "--sender",
        choices=("process", "thread"),
        default=None,
        help="the missions' stream.sender (sim_link only; default: theirs, the sender process)",
    )
    a = ap.parse_args(argv)
    if a.vehicle == "px4" and not a.px4:
        ap.error("--vehicle px4 needs --px4 BUILD or $PX4_SITL_BUILD")
    n = a.flights or (1 if a.quick else 3)
    root = Path(tempfile.mkdtemp(prefix="bench_flight_cpu_"))
    runs: dict[str, list[dict]] = {"steady": [], "replanning": []}
    bare: list[float] = []
    for i in range(n):
        for case in MISSIONS:
            if a.vehicle == "px4":
                rep = fly_px4(PX4_MISSIONS[case], root / case, a.px4)
            else:
                rep = fly(mission_file(case, a.quick, root, a.sender), root / case)
            runs[case].append(rep)
            print(f"{case} flight {i + 1}: " + json.dumps(rep), flush=True)
        bare.append(bare_sender_pct(10.0 if a.quick else 20.0))
        print(f"bare sender: {bare[-1]:.2f} % of one core", flush=True)
    steady, repl = runs["steady"], runs["replanning"]
    groups = sorted({g for r in steady for g in (r.get("by_thread_pct") or {})})
    result = {
        "vehicle": a.vehicle,
        "missions": {k: v.name for k, v in (PX4_MISSIONS if a.vehicle == "px4" else MISSIONS).items()},
        "flights_per_mission": n,
        "sender": a.sender or "process",
        # the ground station: its process and its setpoint sender process
        "cpu_pct_one_core": median([_gs_pct(r) for r in steady]),
        "steady_process_pct": median([r["process_pct_one_core"] for r in steady]),
        "steady_sender_pct": median([r.get("sender_process_pct", 0.0) for r in steady]),
        "steady_by_thread_pct": {
            g: median([(r.get("by_thread_pct") or {}).get(g, 0.0) for r in steady]) for g in groups
        },
        "steady_cpu_s_per_flight_minute": median([r["cpu_s_per_flight_minute"] for r in steady]),
        "cpu_pct_replanning": median([r["total_pct_one_core"] for r in repl]),
        "replanning_gs_pct": median([_gs_pct(r) for r in repl]),
        "replanning_planner_pct": median([r.get("planner_process_pct", 0.0) for r in repl]),
        "replanning_cpu_s_per_flight_minute": median([r["cpu_s_per_flight_minute"] for r in repl]),
        "steady_skipped": [r["skipped"] for r in steady],
        "replanning_skipped": [r["skipped"] for r in repl],
        "bare_sender_pct": median(bare),
        **(
            {
                "px4_cpu_pct_steady": median([r["px4_cpu_pct_one_core"] for r in steady]),
                "px4_cpu_pct_replanning": median([r["px4_cpu_pct_one_core"] for r in repl]),
            }
            if a.vehicle == "px4"
            else {}
        ),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    b = result["bare_sender_pct"]
    result["ratio"] = round(result["cpu_pct_one_core"] / b, 2) if b else None
    result["replanning_ratio"] = round(result["replanning_gs_pct"] / b, 2) if b else None
    result["target_met"] = bool(result["cpu_pct_one_core"] <= 15.0)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
