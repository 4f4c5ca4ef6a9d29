"""Paired PX4 SITL flights: the same seeded waypoints flown with minimum jerk and dynamics-aware.

Not part of ``make test`` (CI has no PX4): ``make test-px4-paired`` runs it. For each seed, the base
mission (default ``flight_configs/px4_long_figure.yaml``: four 3 s Lissajous windows of the shipped
PX4-cascade penalty's domain) is written once per planner with ``lissajous: {draw: uniform, seed:
SEED}`` and ``trajectory.planner`` set, and flown against a fresh PX4 SITL (tests/px4_missions.fly_once:
PX4's defaults, its ULog with SIH's ground truth copied into the flight folder, the report
re-analysed with it). The two planners alternate which flies first from one seed to the next, so
that a drift of the machine over the session does not favour either. Only the planner differs
within a pair: the waypoints, the limits, the checkpoint (for g_hat in both reports) and the frame
are the same. Any mission can be the base (``--base flight_configs/default.yaml``): the flights
are sent to PX4 instance 0's offboard port (``fly --url udp://127.0.0.1:14540``) whatever its
``link.url`` says.

Both arms arm at the same PX4 boot time (``fly --arm-at-boot-s``, default 30 s). SIH seeds its
sensor noise once at start (``srand(1234)``), so every fresh PX4 meets the same GPS and baro noise
at the same boot time, and EKF2's position error is a function of the boot clock: in the first two
campaigns (s26, s27, 2026-12-24) minimum jerk reached the mission at boot 15.3-16.6 s and
dynamics-aware, which plans longer before take-off, at 19-26 s, and the windows' estimate error
followed the arm, not the plan (minimum jerk's third window 0.37-0.41 m RMS in every seed,
dynamics-aware's 0.13-0.16 m). With the common start both arms meet the same noise (common random
numbers), and the pair's difference is the planner's.

    PX4_SITL_BUILD=/path/to/build/px4_sitl_default python tests/px4_paired.py --seeds 101-110
        [--base flight_configs/px4_long_figure.yaml] [--log-root logs/px4_paired]

Writes LOG_ROOT/missions/*.yaml (the missions flown) and LOG_ROOT/paired.json (seed, planner,
folder, exit of every flight); the LAST line printed is that JSON. ``groundstation identify
LOG_ROOT/*/ --paired`` turns the folders into the paired table of the true cost. Exit 0 when every
flight passed, 1 when one failed, 2 when PX4 is not available or an argument is bad.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
import px4_missions as harness

REPO = harness.REPO
PLANNERS = ("min_jerk", "dynamics_aware")
#: PX4 SITL instance 0's offboard MAVLink port (the harness starts instance 0)
PX4_URL = "udp://127.0.0.1:14540"


def parse_seeds(text: str) -> list[int]:
    """'101-105,120' -> [101, 102, 103, 104, 105, 120]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        a, _, b = part.partition("-")
        lo, hi = int(a), int(b or a)
        if hi < lo or lo < 0:
            raise ValueError(f"bad seed range {part!r}")
        out.extend(range(lo, hi + 1))
    if not out:
        raise ValueError("no seeds")
    return out


def paired_mission(base: dict, seed: int, planner: str, preset: str | None = None) -> dict:
    """The base mission with its Lissajous drawn from seed and flown by planner (and, with preset,
    planned for that vehicle preset: its shipped penalty and limits)."""
    m = json.loads(json.dumps(base))  # a deep copy of plain YAML data
    if preset is not None:
        m.setdefault("vehicle", {})["preset"] = preset
    tr = m.setdefault("trajectory", {})
    tr["planner"] = planner
    liss = tr.get("lissajous")
    if not isinstance(liss, dict):
        raise ValueError("the base mission needs a trajectory.lissajous section")
    liss["draw"] = "uniform"
    liss["seed"] = int(seed)
    m["name"] = f"{base.get('name', 'mission')}_s{seed}_{planner}" + (f"_{preset}" if preset else "")
    return m


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="101-110", help="seeds, e.g. 101-110 or 3,5,9 (default 101-110)")
    ap.add_argument("--base", default="flight_configs/px4_long_figure.yaml", help="the mission the pairs vary")
    ap.add_argument("--log-root", default="logs/px4_paired", help="where the flight folders go")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds one flight may take (default 300)")
    ap.add_argument(
        "--planners", default=",".join(PLANNERS), help="comma-separated, flown in turn per seed (default both)"
    )
    ap.add_argument("--preset", default=None, help="vehicle preset the missions plan for (default the base's)")
    ap.add_argument(
        "--arm-at-boot-s",
        type=float,
        default=30.0,
        help="the PX4 boot time both arms hold for before streaming and arming (default 30; 0: no hold)",
    )
    a = ap.parse_args(argv)
    try:
        seeds = parse_seeds(a.seeds)
        base = yaml.safe_load((REPO / a.base).read_text())
        planners = tuple(p.strip() for p in a.planners.split(",") if p.strip())
        if not planners or any(p not in PLANNERS for p in planners):
            raise ValueError(f"--planners: choose from {', '.join(PLANNERS)}")
    except (ValueError, OSError, yaml.YAMLError) as exc:
        print(f"px4_paired: {exc}", file=sys.stderr)
        return 2
    try:
        build, px4 = harness._px4_binary()
    except SystemExit as exc:
        print(exc, file=sys.stderr)
        return 2
    root = Path(a.log_root) if Path(a.log_root).is_absolute() else (REPO / a.log_root)
    root = root.resolve()
    (root / "missions").mkdir(parents=True, exist_ok=True)
    flights = []
    for i, seed in enumerate(seeds):
        order = planners if i % 2 == 0 else planners[::-1]
        for planner in order:
            path = root / "missions" / f"s{seed}_{planner}{'_' + a.preset if a.preset else ''}.yaml"
            path.write_text(yaml.safe_dump(paired_mission(base, seed, planner, a.preset), sort_keys=False))
            hold = ("--arm-at-boot-s", f"{a.arm_at_boot_s:g}") if a.arm_at_boot_s > 0 else ()
            # PX4 instance 0's offboard link, whatever the base mission's link.url says (so that
            # flight_configs/default.yaml, written for sim_link, flies on PX4 as it is)
            args = ("--url", PX4_URL, *hold)
            r = harness.fly_once(str(path), build, px4, root, 0, a.timeout, "as-launched", args)
            rec = {
                "seed": seed,
                "planner": planner,
                "preset": a.preset,
                "mission": str(path),
                "folder": r.get("folder"),
                "exit": r.get("exit"),
                "passed": r["passed"],
                "reason": r.get("reason", ""),
            }
            flights.append(rec)
            print(
                f"seed {seed} {planner}: {'PASS' if r['passed'] else 'FAIL'} exit {r.get('exit')}"
                f" truth-reference RMS {r.get('truth_vs_reference_rms_m')} m ({r.get('folder')})",
                flush=True,
            )
    out = {"base": a.base, "preset": a.preset, "seeds": seeds, "arm_at_boot_s": a.arm_at_boot_s, "flights": flights}
    (root / "paired.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out))
    return 0 if all(f["passed"] for f in flights) else 1


if __name__ == "__main__":
    sys.exit(main())
