"""`groundstation trust`: select a learned penalty's trust radius R on validation sets, by the TRUE
closed-loop cost, and store it in the checkpoint.

    groundstation trust --policy px4_cascade --checkpoint planner/checkpoints/quadrotor_px4_cascade_px4_sih

The dynamics-aware planner searches c = c_p + Z xi with |xi_j| < R (planner.dynamics_aware); the
learned penalty is only right near its training data, and how far that is depends on the data the
checkpoint was trained on, so R belongs to the checkpoint. For every R in ``--radii`` and each
objective the planner solves ``--sets`` Lissajous waypoint sets drawn like the evaluation's but
from their own seed (``--seed``, which ``groundstation evaluate`` refuses to reuse), and every plan
is scored by closed-loop rollouts of the planner's model (groundstation.research.scoring):
  * tracking: mean true g = rho E + U (rho ``--rho``);
  * flown path: RMS over sets of the flown path's waypoint error.
Only radii whose plans are flyable count: a radius is eligible when at least ``--min-feasible``
of its validation plans pass the limits of the vehicle (groundstation.flight.planning.vehicle_limits:
the model's own limits and, for the PX4 cascade, PX4's v1.16 defaults: speeds, acceleration,
thrust, tilt, body and yaw rates, sampled every 10 ms). The plans are solved as a mission solves
them, with those limits as a smooth term of the objective (``--limit-weight``), but that term
only aims under the limits; a larger radius can still buy cost with references that break them. Among the eligible radii the one with the lowest
figure is written to the checkpoint's metadata (``trust_radius``,
``flown_trust_radius``, ``trust_selection`` with the seed, sets, rho and every figure measured;
the weights are not touched) unless ``--dry-run``; the table goes to ``--report`` (JSON) and
stdout. A radius whose figure is worse than minimum jerk's is still reported, and when no radius
beats minimum jerk the command says so and exits 4 without writing.

Exit codes: 0 written (or dry run), 2 bad arguments, 4 no radius beats minimum jerk, 8 file error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from groundstation.exit_codes import ExitCode
from groundstation.research import scoring
from groundstation.research.scoring import MISSION_MAXITER, POLICIES, repo_path
from groundstation.storage.paths import REPO_ROOT
from planner.params import PRESET_NAMES

DEFAULT_SEED = 20261113  # differs from the evaluation's (20261213) and the datasets' seeds
DEFAULT_RADII = (0.5, 1.0, 2.0, 5.0, 10.0)


def add_trust_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--policy", choices=tuple(POLICIES), required=True)
    parser.add_argument(
        "--vehicle", choices=PRESET_NAMES, default=None, help="vehicle preset (default: the policy's own)"
    )
    parser.add_argument(
        "--checkpoint", type=Path, default=None, help="checkpoint stem (default: the shipped one of the policy)"
    )
    parser.add_argument("--sets", type=int, default=24, help="validation waypoint sets (default 24)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the validation draws")
    parser.add_argument("--rho", type=float, default=10.0, help="rho of the tracking objective")
    parser.add_argument("--radii", type=float, nargs="+", default=list(DEFAULT_RADII))
    # the iteration cap a mission plans with, so that the figures are those of the windows that fly
    parser.add_argument(
        "--maxiter",
        type=int,
        default=MISSION_MAXITER,
        help=f"optimiser iterations per window (default {MISSION_MAXITER}, as missions)",
    )
    parser.add_argument(
        "--min-feasible",
        type=float,
        default=1.0,
        help="fraction of validation plans that must pass the vehicle's limits (default all)",
    )
    parser.add_argument(
        "--report", type=Path, default=None, help="JSON report (default results/penalty/trust_{checkpoint name}.json)"
    )
    parser.add_argument(
        "--limit-weight",
        type=float,
        default=None,
        help="weight of the vehicle-limit term in the objective (default the planner's; 0: none)",
    )
    parser.add_argument("--dry-run", action="store_true", help="measure and report, do not write")
    return parser


def select(
    penalty,
    system,
    policy,
    *,
    sets: int,
    seed: int,
    rho: float,
    radii,
    maxiter: int,
    limits=None,
    min_feasible: float = 1.0,
    limit_weight: float | None = None,
    log=print,
) -> dict:
    """Measure every radius for both objectives; returns the figures and the selection."""
    import numpy as np

    from planner import dynamics_aware as da

    # the plans are solved with the vehicle's limits in the objective, as a mission solves them
    base = scoring.planning_config(limits, maxiter=int(maxiter), limit_weight=limit_weight, rho=float(rho))
    _, waypoints, wlist, x0s, widx = scoring.draw_sets(system, seed, sets, base)
    mj, _ = scoring.baseline_refs(waypoints, base.dt, scoring.WINDOW_STEPS)
    sc = scoring.scores(system, policy, x0s, mj, waypoints, widx)
    rms = lambda a: float(np.sqrt(np.mean(np.square(a))))
    figures = {
        "tracking": {"min_jerk": float(np.mean(rho * sc["E"] + sc["U"]))},
        "flown_path": {"min_jerk": rms(sc["flown_waypoint_rms_m"])},
    }
    ok_mj = float(np.mean(scoring.feasible(mj, limits)))
    feas = {"tracking": {"min_jerk": ok_mj}, "flown_path": {"min_jerk": ok_mj}}
    fi = da.learned_flown_indices(penalty)
    for objective in ("tracking", "flown_path"):
        for r in radii:
            cfg = dataclasses.replace(base, objective=objective, trust_radius=float(r))
            t0 = time.perf_counter()
            refs, _, _, s = scoring.plan_and_score(
                wlist, cfg, fi if objective == "flown_path" else None, x0s, penalty, system, policy, waypoints, widx
            )
            v = float(np.mean(rho * s["E"] + s["U"])) if objective == "tracking" else rms(s["flown_waypoint_rms_m"])
            figures[objective][f"{float(r):g}"] = v
            fr = float(np.mean(scoring.feasible(refs, limits)))
            feas[objective][f"{float(r):g}"] = fr
            log(
                f"  {objective:10s} R={float(r):<5g} {v:.5g} ({v / figures[objective]['min_jerk']:.3f} x minimum "
                f"jerk), {100 * fr:.0f} % of plans within the limits ({time.perf_counter() - t0:.1f} s)"
            )
    log(f"  minimum jerk: {100 * ok_mj:.0f} % of plans within the limits")
    chosen = {}
    for objective, f in figures.items():
        eligible = [k for k in f if k != "min_jerk" and feas[objective][k] >= min(min_feasible, ok_mj) - 1e-12]
        best = min(eligible, key=lambda k: f[k]) if eligible else None
        chosen[objective] = float(best) if best is not None and f[best] < f["min_jerk"] else None
    return {
        "figures": figures,
        "feasible_fraction": feas,
        "chosen": chosen,
        "sets": int(sets),
        "seed": int(seed),
        "rho": float(rho),
        "maxiter": int(maxiter),
        "radii": [float(r) for r in radii],
        "min_feasible": float(min_feasible),
        "limit_weight": float(base.limit_weight) if limits else 0.0,
        "limit_margin": float(base.limit_margin),
    }


def run_trust(args) -> int:
    """Run `groundstation trust` for parsed ``args``; returns the exit code."""
    from groundstation.flight.planning import vehicle_limits
    from groundstation.storage import penalty_io as pio
    from planner import dataset as dsm

    if (
        args.sets < 2
        or not args.radii
        or any(not r > 0 for r in args.radii)
        or not args.rho > 0
        or not 0.0 <= args.min_feasible <= 1.0
        or (args.limit_weight is not None and not args.limit_weight >= 0)
    ):
        print(
            "groundstation trust: need --sets >= 2, radii > 0, rho > 0, min-feasible in [0, 1] and limit-weight >= 0",
            file=sys.stderr,
        )
        return ExitCode.USAGE
    pol = scoring.policy_on(args.policy, args.vehicle)
    pname, vname = pol.name, pol.vehicle
    stem = args.checkpoint or pio.shipped_path("quadrotor", pname, vname)
    system, policy, params = dsm.make_system_policy("quadrotor", pname, vname)
    try:
        penalty = pio.load_penalty(stem, system="quadrotor", policy=policy, vehicle=params, rho=args.rho)
    except pio.CheckpointError as e:
        print(f"groundstation trust: {e}", file=sys.stderr)
        return ExitCode.BAD_FILE
    except ValueError as e:
        print(f"groundstation trust: {e}", file=sys.stderr)
        return ExitCode.USAGE
    if args.seed in (penalty.meta.dataset_seed, penalty.meta.test_seed):
        print(f"groundstation trust: seed {args.seed} is the checkpoint's training/test seed", file=sys.stderr)
        return ExitCode.USAGE
    print(f"trust radius of {stem} ({args.sets} sets, seed {args.seed}, rho {args.rho:g})")
    res = select(
        penalty,
        system,
        policy,
        sets=args.sets,
        seed=args.seed,
        rho=args.rho,
        radii=args.radii,
        maxiter=args.maxiter,
        limits=vehicle_limits(pname, params),
        min_feasible=args.min_feasible,
        limit_weight=args.limit_weight,
    )
    report = args.report or REPO_ROOT / "results" / "penalty" / f"trust_{Path(stem).name}.json"
    try:
        report.parent.mkdir(parents=True, exist_ok=True)
        report.write_text(json.dumps({"checkpoint": repo_path(stem), **res}, indent=1))
    except OSError as e:
        print(f"groundstation trust: cannot write {report}: {e}", file=sys.stderr)
        return ExitCode.BAD_FILE
    for objective, r in res["chosen"].items():
        print(f"{objective}: " + (f"R = {r:g}" if r is not None else "no flyable radius beats minimum jerk"))
    if any(r is None for r in res["chosen"].values()):
        return ExitCode.INFEASIBLE
    if args.dry_run:
        return ExitCode.OK
    # Flat scalar pairs: the metadata is hashed (it is static in the compiled solves).
    sel = tuple((f"{o}_{k}", v) for o, f in res["figures"].items() for k, v in f.items())
    sel += tuple((f"{o}_feasible_{k}", v) for o, f in res["feasible_fraction"].items() for k, v in f.items())
    sel += (
        ("maxiter", res["maxiter"]),
        ("min_feasible", res["min_feasible"]),
        ("rho", res["rho"]),
        ("limit_weight", res["limit_weight"]),
        ("limit_margin", res["limit_margin"]),
        ("seed", res["seed"]),
        ("sets", res["sets"]),
    )
    meta = dataclasses.replace(
        penalty.meta,
        trust_radius=res["chosen"]["tracking"],
        flown_trust_radius=res["chosen"]["flown_path"],
        trust_selection=sel,
    )
    try:
        pio.save_penalty(dataclasses.replace(penalty, meta=meta), stem)
        back = pio.load_penalty(stem)
    except (pio.CheckpointError, OSError) as e:
        print(f"groundstation trust: cannot write {stem}: {e}", file=sys.stderr)
        return ExitCode.BAD_FILE
    print(
        f"wrote trust_radius {back.meta.trust_radius:g}, flown_trust_radius {back.meta.flown_trust_radius:g} "
        f"to {stem}.json; report {report}"
    )
    return ExitCode.OK


def main(argv=None) -> int:
    p = add_trust_arguments(argparse.ArgumentParser(prog="groundstation trust", description=__doc__.split("\n")[0]))
    return run_trust(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
