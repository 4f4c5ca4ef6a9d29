"""``groundstation faults``: run the fault matrix against sim_link vehicles and print its table.

Each case is one seeded flight of the mission against its own sim_link process, through the fault
relay. The default mission is flight_configs/default.yaml flown minimum jerk, written to
``OUT/mission.yaml``: the link and process faults are drilled without a planning process beside
each flight (the planner's faults are cases of their own, on a replanned mission); two
dynamics-aware flights at once and their planning processes starved a 2-core machine's sim_links
past the 300 ms odometry watchdog. The verdicts, the observed outcomes and the figures go
to ``OUT/matrix.json`` and ``OUT/matrix.md``, each case's logs to ``OUT/<case>/``. Exit 0 when every
case passed, 9 (``ExitCode.CHECK_FAILED``) when one did not, 2 for bad arguments.
The PX4 SITL run of the same cases is ``tests/px4_faults.py`` (``make test-px4-faults``).
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

from groundstation.exit_codes import ExitCode

REPO = Path(__file__).resolve().parents[2]


def add_faults_arguments(sp) -> None:
    sp.add_argument("--profile", choices=("short", "long"), default="short", help="short (CI) or long (all cases)")
    sp.add_argument("--case", action="append", default=[], metavar="NAME", help="run only this case (repeatable)")
    sp.add_argument(
        "--mission",
        default=None,
        help="mission YAML (default: flight_configs/default.yaml flown minimum jerk, written to OUT/mission.yaml)",
    )
    sp.add_argument("--out", default=None, help="folder for the results (default: logs/faults-<UTC time>)")
    sp.add_argument("--jobs", type=int, default=2, help="cases flown at once (default 2)")
    sp.add_argument("--seed", type=int, default=1, help="seed of the relay's and the vehicles' draws")
    sp.add_argument("--list", action="store_true", help="list the cases and exit")


def run_faults(args) -> int:
    from groundstation.fault_matrix.cases import CASES, select

    if args.list:
        for c in CASES:
            print(f"{c.name:16s} [{'/'.join(sorted(c.profiles))}; {'/'.join(sorted(c.vehicles))}] {c.fault}")
        return ExitCode.OK
    if args.jobs < 1:
        print("faults: --jobs must be >= 1", flush=True)
        return ExitCode.USAGE
    try:
        cases = select(args.profile, "sim_link", tuple(args.case))
    except ValueError as exc:
        print(f"faults: {exc}")
        return ExitCode.USAGE
    from groundstation.fault_matrix.run import mission_facts
    from groundstation.flight.mission_config import ConfigError

    out = Path(args.out) if args.out else Path("logs") / time.strftime("faults-%Y%m%dT%H%M%SZ", time.gmtime())
    out.mkdir(parents=True, exist_ok=True)
    mission = Path(args.mission) if args.mission is not None else _default_min_jerk(out)
    try:
        facts = mission_facts(mission)
    except ConfigError as exc:
        print(f"config invalid: {exc}")
        return ExitCode.CONFIG
    results = asyncio.run(_run_all(cases, mission, facts, out, args.seed, args.jobs))
    from groundstation.fault_matrix.table import render, rows

    table = rows(cases, results)
    text = render(table)
    print(text)
    (out / "matrix.md").write_text(text + "\n")
    (out / "matrix.json").write_text(json.dumps({"mission": str(mission), "seed": args.seed, "cases": table}, indent=1))
    print(f"results: {out / 'matrix.md'}")
    return ExitCode.OK if all(r["passed"] for r in table) else ExitCode.CHECK_FAILED


def _default_min_jerk(out: Path) -> Path:
    """flight_configs/default.yaml with ``trajectory.planner: min_jerk`` and no penalty, as
    OUT/mission.yaml (the matrix's default mission; see the module docstring)."""
    import yaml

    from groundstation.flight.mission_config import flown_minimum_jerk

    raw = flown_minimum_jerk(yaml.safe_load((REPO / "flight_configs" / "default.yaml").read_text()))
    path = out / "mission.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def _case_mission(case):
    """A case that needs a mission of its own (a replanned one): flight_configs/<case.mission>."""
    from groundstation.fault_matrix.run import mission_facts

    path = REPO / "flight_configs" / case.mission
    return path, mission_facts(path)


async def _run_all(cases, mission, facts, out, seed, jobs):
    from groundstation.fault_matrix.run import CaseError, SimLinkVehicle, run_case

    gate = asyncio.Semaphore(jobs)

    async def one(i, case):
        async with gate:
            folder = out / case.name
            path, f = (mission, facts) if case.mission is None else _case_mission(case)
            veh = SimLinkVehicle(folder / "vehicle", seed + i, preset=f.preset, policy=f.policy, sysid=f.target_sysid)
            t0 = time.monotonic()
            try:
                obs = await run_case(case, mission_path=path, vehicle=veh, out_dir=folder, seed=seed + i, facts=f)
            except CaseError as exc:
                return exc
            print(f"  {case.name}: flown in {time.monotonic() - t0:.0f} s", flush=True)
            return obs

    return await asyncio.gather(*(one(i, c) for i, c in enumerate(cases)))
