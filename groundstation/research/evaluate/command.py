"""``groundstation evaluate``: the paper's evaluation, with the true closed-loop cost (the command line).

Runs the quadrotor planners experiment for each ``--policies`` entry (spelt as the mission YAML and
``train`` spell them: ``se3``, ``px4_cascade``), its long-horizon replanning experiment and the
unicycle experiment, then writes results/quadrotor.json, results/evaluation_full.json, the
figures and results/README.md. Exit codes: 0 ok, 2 usage, 8 missing or bad checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from groundstation.exit_codes import ExitCode
from groundstation.research.evaluate import DEFAULT_RHO, DEFAULT_RHOS, DEFAULT_SEED
from groundstation.research.evaluate.quadrotor import evaluate_policy, summary
from groundstation.research.evaluate.replan import replan_experiment
from groundstation.research.evaluate.report import figures, readme, strip, targets
from groundstation.research.evaluate.unicycle import unicycle_experiment
from groundstation.research.scoring import MISSION_MAXITER, MISSION_PROGRESS_RTOL, MISSION_PROGRESS_WINDOW, POLICIES
from planner.params import PRESET_NAMES

#: the six means per planner and rho that results/quadrotor.json keeps
QUADROTOR_JSON_KEYS = ("J", "g_true", "E", "U", "waypoint_rms_m", "flown_waypoint_rms_m")


def add_evaluate_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``groundstation evaluate``."""
    parser.add_argument("--out", default="results", help="output folder (default results/)")
    parser.add_argument(
        "--quick", action="store_true", help="a few sets, three rhos, short unicycle and replanning runs (minutes)"
    )
    parser.add_argument(
        "--sets", type=int, default=None, help="held-out waypoint sets per policy (default 50; quick 4)"
    )
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the held-out draws")
    parser.add_argument("--rhos", default=None, help="comma-separated rhos (default 1,3,10,30,100; quick 1,10,100)")
    parser.add_argument("--default-rho", type=float, default=DEFAULT_RHO, help="the flight rho")
    parser.add_argument("--policies", default=",".join(POLICIES), help=f"comma-separated: {', '.join(POLICIES)}")
    parser.add_argument(
        "--vehicle",
        choices=PRESET_NAMES,
        default=None,
        help="fly the one policy of --policies on this vehicle preset instead of its own (e.g. px4_sih_identified)",
    )
    parser.add_argument(
        "--checkpoints", default=None, help="folder of the penalty checkpoints (default planner/checkpoints)"
    )
    parser.add_argument(
        "--allow-missing-penalty",
        action="store_true",
        help="evaluate without the learned planners when a checkpoint is missing",
    )
    # the iteration cap a mission plans with, so that the figures are those of the windows that fly
    parser.add_argument(
        "--maxiter",
        type=int,
        default=MISSION_MAXITER,
        help=f"optimiser iterations per window (default {MISSION_MAXITER}, as missions)",
    )
    parser.add_argument(
        "--progress-rtol",
        type=float,
        default=MISSION_PROGRESS_RTOL,
        help=f"the learned planners' progress rule: stop when {MISSION_PROGRESS_WINDOW} iterations gain at most "
        f"this share of the objective (default {MISSION_PROGRESS_RTOL:g}, as missions; 0: gradient rule and cap only)",
    )
    parser.add_argument("--solver", default="lbfgs", choices=("lbfgs", "lbfgsb"))
    parser.add_argument(
        "--replan-windows", type=int, default=None, help="windows of the long-horizon experiment (default 4; quick 2)"
    )
    parser.add_argument(
        "--unicycle-problems", type=int, default=None, help="unicycle problems for the timing (default 200; quick 8)"
    )
    parser.add_argument(
        "--limit-weight",
        type=float,
        default=None,
        help="weight of the vehicle-limit term in the dynamics-aware objective "
        "(default the planner's; 0: the paper's objective without limits)",
    )
    parser.add_argument("--skip-unicycle", action="store_true")
    parser.add_argument("--skip-replan", action="store_true")


@dataclasses.dataclass(frozen=True)
class EvaluateOptions:
    """The checked arguments: ``sets`` held-out sets per policy, the rhos (with the default rho
    among them), the policies (keys of scoring.POLICIES), the replanning windows and the unicycle
    problems."""

    sets: int
    rhos: tuple
    policies: tuple
    default_rho: float
    replan_windows: int
    unicycle_problems: int


def _parse_rhos(text: str) -> tuple:
    try:
        rhos = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"--rhos must be comma-separated numbers, got {text!r}") from None
    if not rhos or any(not r > 0 for r in rhos):
        raise ValueError(f"--rhos must be positive, got {text!r}")
    return rhos


def _options(args) -> EvaluateOptions:
    """EvaluateOptions of the parsed ``args`` (ValueError names the bad argument)."""
    quick = bool(args.quick)
    sets = args.sets if args.sets is not None else (4 if quick else 50)
    rhos = _parse_rhos(args.rhos) if args.rhos else ((1.0, 10.0, 100.0) if quick else DEFAULT_RHOS)
    policies = tuple(p.strip() for p in args.policies.split(",") if p.strip())
    bad = [p for p in policies if p not in POLICIES]
    if bad or not policies:
        raise ValueError(f"--policies: unknown {bad}; choose from {', '.join(POLICIES)}")
    if sets < 1 or args.maxiter < 1:
        raise ValueError("--sets and --maxiter must be >= 1")
    if args.vehicle is not None and len(policies) != 1:
        raise ValueError("--vehicle needs exactly one policy in --policies")
    if not args.progress_rtol >= 0:
        raise ValueError(f"--progress-rtol must be >= 0, got {args.progress_rtol}")
    if args.limit_weight is not None and not args.limit_weight >= 0:
        raise ValueError(f"--limit-weight must be >= 0, got {args.limit_weight}")
    default_rho = float(args.default_rho)
    if default_rho not in rhos:
        rhos = tuple(sorted(rhos + (default_rho,)))
    return EvaluateOptions(
        sets=sets,
        rhos=rhos,
        policies=policies,
        default_rho=default_rho,
        replan_windows=args.replan_windows if args.replan_windows is not None else (2 if quick else 4),
        unicycle_problems=args.unicycle_problems if args.unicycle_problems is not None else (8 if quick else 200),
    )


def _ratios(q: dict) -> tuple[dict, list]:
    """Median per-trajectory g_true ratios {rho: {"a/b": ratio}} of dynamics_aware and exact_bound
    over min_jerk and polynomial, and the column names."""
    cols, ratios = [], {}
    for r, v in q["rho"].items():
        pt = v["per_trajectory"]
        row = {}
        for a in ("dynamics_aware", "exact_bound"):
            for b in ("min_jerk", "polynomial"):
                if a in pt:
                    row[f"{a}/{b}"] = float(np.median(np.asarray(pt[a]["g_true"]) / np.asarray(pt[b]["g_true"])))
        ratios[r] = row
        cols = list(row)
    return ratios, cols


def _quadrotor_json(quad: dict, default_rho: float, seeds: dict) -> dict:
    """results/quadrotor.json: {policy key: {rho: {planner: the QUADROTOR_JSON_KEYS means}}}."""
    qjson = {
        name: {
            f"{float(r):g}": {p: {k: v[p][k] for k in QUADROTOR_JSON_KEYS} for p in v} for r, v in q["summary"].items()
        }
        for name, q in quad.items()
    }
    qjson["default_rho"] = default_rho
    qjson["seeds"] = seeds
    return qjson


def _command_line(args) -> str:
    """The command line that reproduces the run, as the README quotes it."""
    argv = " ".join(getattr(args, "argv", None) or sys.argv[1:])
    argv = argv[len("evaluate") :].strip() if argv.split(" ")[0] == "evaluate" else argv  # via the CLI
    return f"groundstation evaluate {argv}".strip() if argv else "groundstation evaluate"


def _real_px4(out_dir: Path) -> dict | None:
    """OUT/px4_sitl/real_px4.json (``make px4-results``, from PX4 SITL flights), if there is one."""
    p = out_dir / "px4_sitl" / "real_px4.json"
    try:
        return json.loads(p.read_text()) if p.is_file() else None
    except (OSError, ValueError) as exc:
        print(f"groundstation evaluate: {p} unreadable ({exc}): no Real PX4 section", file=sys.stderr)
        return None


def run_evaluate(args) -> int:
    """Run the evaluation; returns the exit code (0 ok, 2 usage, 8 missing/bad checkpoint)."""
    from groundstation.storage import penalty_io as pio
    from planner import compile_cache
    from planner.penalty import PenaltyMismatch

    log = lambda s: print(s, flush=True)
    try:
        opt = _options(args)
    except ValueError as e:
        print(f"groundstation evaluate: {e}", file=sys.stderr)
        return ExitCode.USAGE
    rhos, default_rho = opt.rhos, opt.default_rho
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    compile_cache.enable()
    t_start = time.time()
    quad, replans, seeds, replan_seeds = {}, {}, {}, {}
    try:
        for name in opt.policies:
            key = POLICIES[name].key
            log(f"quadrotor {key}: {opt.sets} sets, rhos {', '.join(f'{r:g}' for r in rhos)}")
            q = evaluate_policy(
                name,
                sets=opt.sets,
                seed=args.seed,
                rhos=rhos,
                default_rho=default_rho,
                maxiter=args.maxiter,
                solver=args.solver,
                checkpoints=args.checkpoints,
                allow_missing=args.allow_missing_penalty,
                log=log,
                limit_weight=args.limit_weight,
                progress_rtol=args.progress_rtol,
                vehicle=args.vehicle,
            )
            q["summary"] = {r: summary(v["per_trajectory"]) for r, v in q["rho"].items()}
            q["ratios"], q["ratio_columns"] = _ratios(q)
            q["solve_time_default_rho"] = q["rho"][default_rho]["solve_time_per_window_s"]
            q["targets"] = targets(q["summary"], POLICIES[name], default_rho)
            seeds[key] = q["seed"]
            quad[key] = q
            # crash-safe: what is done so far (the final files are written at the end)
            (out_dir / "evaluation_partial.json").write_text(
                json.dumps(
                    {k: {"summary": v["summary"], "targets": v["targets"], "seed": v["seed"]} for k, v in quad.items()}
                )
                + "\n"
            )
            if not args.skip_replan:
                log(f"replanning {key}: {opt.replan_windows} windows")
                replans[key] = replan_experiment(
                    name,
                    windows=opt.replan_windows,
                    seed=args.seed,
                    rho=default_rho,
                    maxiter=args.maxiter,
                    solver=args.solver,
                    checkpoints=args.checkpoints,
                    allow_missing=args.allow_missing_penalty,
                    log=log,
                    limit_weight=args.limit_weight,
                    progress_rtol=args.progress_rtol,
                    vehicle=args.vehicle,
                )
                replan_seeds[key] = replans[key]["seed"]
        uni: dict | None = None
        if not args.skip_unicycle:
            log(f"unicycle: {opt.unicycle_problems} problems")
            uni = unicycle_experiment(
                problems=opt.unicycle_problems,
                seed=args.seed + 7,
                out_dir=out_dir,
                log=log,
                checkpoints=args.checkpoints,
                maxiter=50,
                allow_missing=args.allow_missing_penalty,
            )
    except (pio.CheckpointError, PenaltyMismatch) as e:
        print(f"groundstation evaluate: {e}", file=sys.stderr)
        return ExitCode.BAD_FILE
    except ValueError as e:
        print(f"groundstation evaluate: {e}", file=sys.stderr)
        return ExitCode.USAGE
    doc = {
        "generated_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{platform.machine()}, {platform.python_version()}",
        "default_rho": default_rho,
        "seeds": seeds,
        "replan_seeds": replan_seeds,
        "maxiter": args.maxiter,
        "progress_rtol": args.progress_rtol,
        "progress_window": MISSION_PROGRESS_WINDOW,
        "quadrotor": quad,
        "replan": replans,
        "unicycle": uni,
        "wall_time_s": time.time() - t_start,
        "real_px4": _real_px4(out_dir),
    }
    figs = figures(quad, replans, out_dir, default_rho)
    (out_dir / "quadrotor.json").write_text(json.dumps(_quadrotor_json(quad, default_rho, seeds), indent=1) + "\n")
    (out_dir / "evaluation_full.json").write_text(json.dumps(strip(doc)) + "\n")
    (out_dir / "README.md").write_text(readme(doc, figs, _command_line(args)))
    (out_dir / "evaluation_partial.json").unlink(missing_ok=True)  # superseded by the final files
    log(
        f"wrote {out_dir / 'quadrotor.json'}, {out_dir / 'README.md'} and {len(figs)} figures "
        f"in {time.time() - t_start:.0f} s"
    )
    return ExitCode.OK


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="groundstation evaluate", description=__doc__.splitlines()[0])
    add_evaluate_arguments(parser)
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    return run_evaluate(args)


if __name__ == "__main__":
    sys.exit(main())
