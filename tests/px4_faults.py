"""The fault matrix against real PX4 v1.16 SITL (SIH quadrotor): ``make test-px4-faults``.

Not part of ``make test`` (CI has no PX4). Each case that PX4 can show (the link faults, the
ground station killed or interrupted, a second GCS, the planning process killed or raising; not the
sim_link-only vehicle faults) is one flight of ``flight_configs/px4_sitl.yaml`` (the planner cases:
``px4_long_figure.yaml``, which replans in flight) against a fresh PX4 process, through the fault relay on
PX4's GCS port 14540. The table is the same as ``groundstation faults`` prints; PX4's console and its
ULog (SIH's ground truth) stay in each case's folder.

    PX4_SITL_BUILD=.../build/px4_sitl_default python tests/px4_faults.py --out DIR [--case NAME ...]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from px4_missions import _px4_binary, _start_px4, _stop_px4, _wait_ready

from groundstation.fault_matrix.cases import select
from groundstation.fault_matrix.run import CaseError, ExternalVehicle, mission_facts, run_case
from groundstation.fault_matrix.table import render, rows

REPO = Path(__file__).resolve().parents[1]


async def _one(case, mission, build, px4, out, seed, facts):
    folder = out / case.name
    rundir = folder / "px4"
    rundir.mkdir(parents=True, exist_ok=True)
    proc = _start_px4(build, px4, rundir, 0, "as-launched")
    try:
        await asyncio.get_running_loop().run_in_executor(None, _wait_ready, rundir, proc, 120.0)
        return await run_case(
            case, mission_path=mission, vehicle=ExternalVehicle(14540), out_dir=folder, seed=seed, facts=facts
        )
    except (CaseError, RuntimeError) as exc:
        return exc
    finally:
        _stop_px4(proc)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", default=str(REPO / "flight_configs" / "px4_sitl.yaml"))
    ap.add_argument("--out", required=True)
    ap.add_argument("--case", action="append", default=[])
    ap.add_argument("--profile", choices=("short", "long"), default="long")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    build, px4 = _px4_binary()
    cases = select(args.profile, "px4", tuple(args.case))
    mission = Path(args.mission)
    facts = {mission: mission_facts(mission)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for i, case in enumerate(cases):
        # a case with a mission of its own (the replanned one) flies its PX4 version
        m = REPO / "flight_configs" / case.px4_mission if case.px4_mission else mission
        if m not in facts:
            facts[m] = mission_facts(m)
        t0 = time.monotonic()
        results.append(asyncio.run(_one(case, m, build, px4, out, args.seed + i, facts[m])))
        print(f"  {case.name}: {time.monotonic() - t0:.0f} s", flush=True)
    table = rows(cases, results)
    text = render(table)
    print(text)
    (out / "matrix.md").write_text(text + "\n")
    (out / "matrix.json").write_text(json.dumps({"vehicle": "px4", "mission": str(mission), "cases": table}, indent=1))
    return 0 if all(r["passed"] for r in table) else 9


if __name__ == "__main__":
    raise SystemExit(main())
