"""Planner speed: one dynamics-aware window (N = 300 steps, 5 waypoints, learned penalty, SE(3) on
the hummingbird, rho = 10), warm and cold, and the other solvers in the same run.

    .venv/bin/python bench/plan.py [--quick]

Measures (the last line of output is one JSON object with these keys):
- warm_median_ms, warm_p95_ms: the default solver (optax L-BFGS, hard waypoints, the default
  iteration cap, the vehicle's limits in the objective: a window as a mission solves it) on
  held-out Lissajous windows, compiled once beforehand;
- cold_s: the first solve in a fresh process with an empty persistent compilation cache
  (compilation included; imports_s reported separately); cached_cold_s: the same in a second
  fresh process that finds the program in the persistent cache (planner.compile_cache);
- min_jerk_median_ms: planner.plan.plan_min_jerk of one window (host float64, warm);
- ilqr_median_ms: the unicycle iLQR of planner.unicycle.easy_reference (warm);
- lbfgs_* and lbfgsb_* (median_ms, p95_ms, objective): optax L-BFGS and the paper's jaxopt
  L-BFGS-B on the same windows (same iteration cap), and the mean objective each reaches
  (normalised to 1 at the minimum-jerk warm start); default_solver names the default;
- exact_warm_median_ms: the exact-bound solve (rollout gradient) for comparison;
- px4_warm_median_ms, px4_warm_p95_ms, px4_iterations_mean: the same window with the shipped
  PX4-cascade checkpoint (per-rho network, its trust radius, PX4's limits in the objective), if
  shipped: what a PX4 mission's window costs; px4_lbfgs_* / px4_lbfgsb_* (median_ms, objective)
  for both solvers. (Measured: L-BFGS-B is ~15 % faster on the SE(3) window at the same
  objective, but on the PX4 window it stops at a higher one (0.334 vs 0.328 of the warm start),
  at the same time: optax L-BFGS stays the default.)
- the progress rule (planner.solvers.PLANNING_SOLVER) against its baseline in the same run, the
  same solver with the gradient rule and the cap only (what missions solved with before it):
  {se3,px4}_no_progress_{median_ms,p95_ms,objective,iterations_mean}, px4_iterations_mean, and
  px4_progress_speedup = px4_no_progress_median_ms / px4_warm_median_ms.
The penalty is the shipped checkpoint if present; otherwise a network of the shipped
architecture fitted for a few steps in this run (timing only: "penalty" says which).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _penalty(log):
    from groundstation.storage import penalty_io as pio
    from planner.params import HUMMINGBIRD
    from planner.se3 import SE3Policy

    try:
        p = pio.load_shipped("quadrotor", SE3Policy(), HUMMINGBIRD)
        return p, "shipped"
    except pio.CheckpointError as e:
        log(f"no shipped checkpoint ({e}); fitting the shipped architecture for a few steps")
    from planner import dataset as dsm
    from planner import training as tr

    cfg = dsm.DatasetConfig(n_sets=4, refs_per_set=4, chunk=16)
    out = tr.fit_penalty(
        dsm.generate(cfg, seed=41),
        dsm.generate(cfg, seed=42),
        tr.PenaltySpec(),
        tr.TrainConfig(batch=8, max_steps=2, eval_every=1, warmup=1),
        code_version="bench",
    )
    return out.penalty, "fitted-in-bench (untrained quality, shipped architecture)"


def _config(solver=None, policy="se3", vehicle=None, progress=True):
    """The window's configuration as a mission plans it (groundstation.flight.planning): default
    solver, stopping rules and iteration cap, the vehicle's limits in the objective (the
    hummingbird's unless ``vehicle`` is given); ``solver`` another solver, ``progress`` False
    without the progress rule."""
    from groundstation.flight.planning import vehicle_limits
    from planner import dynamics_aware as da
    from planner.params import HUMMINGBIRD

    cfg = da.DynamicsAwareConfig(limits=vehicle_limits(policy, vehicle or HUMMINGBIRD))
    solver_cfg = cfg.solver if solver is None else dataclasses.replace(cfg.solver, name=solver)
    if not progress:
        solver_cfg = dataclasses.replace(solver_cfg, progress_window=0, progress_rtol=0.0)
    return dataclasses.replace(cfg, solver=solver_cfg)


def _windows(n, seed=123):
    import jax
    import numpy as np

    from planner import lissajous as liss

    amps = np.asarray(liss.sample_amplitudes(jax.random.PRNGKey(seed), n))
    return [liss.lissajous_waypoints(a) for a in amps]


def child(mode: str, penalty_stem: str) -> None:
    """One fresh process: imports, cache, first solve. Prints one JSON line."""
    t0 = time.perf_counter()
    import jax  # noqa: F401

    from groundstation.storage import penalty_io as pio
    from planner import compile_cache
    from planner import dynamics_aware as da
    from planner.params import HUMMINGBIRD
    from planner.quadrotor import hover_state

    t_imp = time.perf_counter() - t0
    compile_cache.enable()
    penalty = pio.load_penalty(penalty_stem)
    w = _windows(1)[0]
    cfg = _config()
    t1 = time.perf_counter()
    win = da.build_window(w, cfg)
    sol = da.solve_window(win, hover_state(HUMMINGBIRD), cfg, penalty=penalty)
    t_first = time.perf_counter() - t1
    print(json.dumps({"mode": mode, "imports_s": t_imp, "first_solve_s": t_first, "iterations": sol.iterations}))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (under a minute when warm)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--penalty-stem", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args.child, args.penalty_stem)
        return 0
    log = lambda s: print(s, file=sys.stderr, flush=True)
    import jax
    import numpy as np

    from groundstation.storage import penalty_io as pio
    from planner import compile_cache
    from planner import dynamics_aware as da
    from planner import plan as planmod
    from planner import unicycle as uni
    from planner.params import HUMMINGBIRD
    from planner.quadrotor import Quadrotor, hover_state
    from planner.se3 import SE3Policy

    reps = 8 if args.quick else 30
    penalty, source = _penalty(log)
    result = {
        "penalty": source,
        "N": 300,
        "waypoints": 5,
        "rho": 10.0,
        "maxiter": _config().solver.maxiter,
        "default_solver": _config().solver.name,
    }
    # cold and cached-cold in fresh processes sharing a fresh cache folder
    with tempfile.TemporaryDirectory() as tmp:
        stem = Path(tmp) / "penalty"
        pio.save_penalty(penalty, stem)
        env = dict(os.environ, DYNAWARE_JAX_CACHE=str(Path(tmp) / "jax-cache"))
        runs = []
        for mode in ("cold", "cached"):
            out = subprocess.run(
                [sys.executable, __file__, "--child", mode, "--penalty-stem", str(stem)],
                env=env,
                capture_output=True,
                text=True,
                check=True,
            )
            runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
        result["cold_s"] = runs[0]["first_solve_s"]
        result["cached_cold_s"] = runs[1]["first_solve_s"]
        result["imports_s"] = runs[1]["imports_s"]
    compile_cache.enable()
    x0 = hover_state(HUMMINGBIRD)
    windows = _windows(reps)
    wins = [da.build_window(w, _config()) for w in windows]

    def timed(cfg, x0=x0, **kw):
        """(solve times ms, mean objective relative to the warm start, mean iterations)."""
        da.solve_window(wins[0], x0, cfg, **kw)  # compile
        sols = [da.solve_window(win, x0, cfg, **kw) for win in wins]
        return (
            np.asarray([s.solve_time_s * 1e3 for s in sols]),
            float(np.mean([s.after.total / max(s.before.total, 1e-12) for s in sols])),
            float(np.mean([s.iterations for s in sols])),
        )

    by_solver = {}
    for name in ("lbfgs", "lbfgsb"):  # optax L-BFGS and the paper's jaxopt L-BFGS-B, same windows
        ts_s, obj_s, _ = timed(_config(name), penalty=penalty)
        by_solver[name] = ts_s
        result[f"{name}_median_ms"] = float(np.median(ts_s))
        result[f"{name}_p95_ms"] = float(np.percentile(ts_s, 95))
        result[f"{name}_objective"] = obj_s
    ts = by_solver[_config().solver.name]
    tn, obj_n, it_n = timed(_config(progress=False), penalty=penalty)
    result.update(
        se3_no_progress_median_ms=float(np.median(tn)),
        se3_no_progress_p95_ms=float(np.percentile(tn, 95)),
        se3_no_progress_objective=obj_n,
        se3_no_progress_iterations_mean=it_n,
    )
    result["warm_median_ms"] = float(np.median(ts))
    result["warm_p95_ms"] = float(np.percentile(ts, 95))
    result["default_objective"] = result[f"{_config().solver.name}_objective"]
    # minimum jerk (host float64 plan of one window)
    planmod.plan_min_jerk(windows[0])
    tm = []
    for w in windows:
        t0 = time.perf_counter()
        planmod.plan_min_jerk(w)
        tm.append((time.perf_counter() - t0) * 1e3)
    result["min_jerk_median_ms"] = float(np.median(tm))
    # unicycle iLQR
    tasks = uni.sample_tasks(jax.random.PRNGKey(5), reps, n_waypoints=1)
    ilqr = jax.jit(lambda t: uni.easy_reference(t, uni.UnicyclePolicy()).ref)
    one = lambda i: jax.tree_util.tree_map(lambda a: a[i], tasks)
    jax.block_until_ready(ilqr(one(0)))
    ti = []
    for i in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(ilqr(one(i)))
        ti.append((time.perf_counter() - t0) * 1e3)
    result["ilqr_median_ms"] = float(np.median(ti))
    # the exact bound (a few windows: each solve rolls the model out ~100 times)
    cfg_e = da.DynamicsAwareConfig(penalty="exact")
    sysm, pol = Quadrotor(HUMMINGBIRD), SE3Policy()
    da.solve_window(wins[0], x0, cfg_e, system=sysm, policy=pol)
    te = [da.solve_window(w, x0, cfg_e, system=sysm, policy=pol).solve_time_s * 1e3 for w in wins[:3]]
    result["exact_warm_median_ms"] = float(np.median(te))
    try:
        from planner import dataset as dsm

        _, pol_px4, PX4_SIH = dsm.make_system_policy("quadrotor", "px4_cascade", "px4_sih")
        pen_px4 = pio.load_shipped("quadrotor", pol_px4, PX4_SIH)
    except pio.CheckpointError as e:
        log(f"no shipped PX4 checkpoint ({e}): px4_* not measured")
    else:
        for name in ("lbfgs", "lbfgsb"):
            tp, obj_p, it_p = timed(_config(name, "px4_cascade", PX4_SIH), x0=hover_state(PX4_SIH), penalty=pen_px4)
            result[f"px4_{name}_median_ms"] = float(np.median(tp))
            result[f"px4_{name}_objective"] = obj_p
            if name == _config().solver.name:
                result["px4_warm_median_ms"] = float(np.median(tp))
                result["px4_warm_p95_ms"] = float(np.percentile(tp, 95))
                result["px4_iterations_mean"] = it_p
        cfg_n = _config(None, "px4_cascade", PX4_SIH, progress=False)
        tn, obj_n, it_n = timed(cfg_n, x0=hover_state(PX4_SIH), penalty=pen_px4)
        result.update(
            px4_no_progress_median_ms=float(np.median(tn)),
            px4_no_progress_p95_ms=float(np.percentile(tn, 95)),
            px4_no_progress_objective=obj_n,
            px4_no_progress_iterations_mean=it_n,
            px4_progress_speedup=float(np.median(tn)) / result["px4_warm_median_ms"],
        )
    targets = {"warm_median_ms": 50.0, "warm_p95_ms": 100.0, "cold_s": 15.0, "cached_cold_s": 3.0}
    if "px4_warm_median_ms" in result:  # issue 16: the PX4 window, median <= 50 ms, p95 <= 100 ms
        targets.update(px4_warm_median_ms=50.0, px4_warm_p95_ms=100.0)
    result["targets_met"] = {k: result[k] <= v for k, v in targets.items()}
    for k in (
        "warm_median_ms",
        "warm_p95_ms",
        "cold_s",
        "cached_cold_s",
        "imports_s",
        "min_jerk_median_ms",
        "ilqr_median_ms",
        "lbfgs_median_ms",
        "lbfgsb_median_ms",
        "exact_warm_median_ms",
        "px4_warm_median_ms",
        "px4_warm_p95_ms",
        "px4_iterations_mean",
        "px4_no_progress_median_ms",
        "px4_no_progress_p95_ms",
        "px4_progress_speedup",
        "px4_lbfgsb_median_ms",
    ):
        if k in result:
            log(f"{k:>22}: {result[k]:.4g}")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
