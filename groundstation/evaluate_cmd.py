"""``groundstation evaluate``: the paper's evaluation, with the true closed-loop cost.

Quadrotor, for each policy (``se3`` = SE(3) on the hummingbird, ``px4`` = the PX4 cascade on the
PX4 SIH vehicle): held-out Lissajous waypoint sets drawn exactly as in training (planner.lissajous,
symmetric amplitude intervals, 5 waypoints over 3 s) from a recorded seed that is not the
checkpoint's training or test seed; for every rho, the planners

    min_jerk, polynomial (the non-smooth baseline), dynamics_aware (learned penalty, hard
    waypoints), exact_bound (the same problem with the exact rollout cost), and beyond the paper
    flown_path (learned flown-path head) and flown_path_exact

are scored by closed-loop rollouts of the planner's own model (never by the network):
g_true = rho E + U, its parts E and U, J = waypoint error of the reference + g_true, and the RMS
waypoint distance of the reference (at the waypoint times) and of the flown path. Then the
long-horizon replanning experiment (windows of 300 steps spliced by planner.replan), and the
unicycle experiment (relative tracking cost over rho; solve times of learned-penalty PGD vs iLQR).

Writes ``results/quadrotor.json``, ``results/README.md`` (regenerated every run, with the seeds),
``results/unicycle.json`` and the figures in ``results/figures/``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

DEFAULT_RHOS = (1.0, 3.0, 10.0, 30.0, 100.0)
DEFAULT_RHO = 10.0
DEFAULT_SEED = 20261213
POLICIES = {  # name -> (policy, vehicle) as in groundstation.penalty_io's checkpoint stems
    "se3": ("se3", "hummingbird"),
    "px4": ("px4_cascade", "px4_sih"),
}
PLANNERS = ("min_jerk", "polynomial", "dynamics_aware", "exact_bound")
EXTRA_PLANNERS = ("flown_path", "flown_path_exact")
EXIT_OK, EXIT_USAGE, EXIT_FILE = 0, 2, 8
#: planner.solvers.SolverConfig().maxiter, what a mission's windows are solved with (a test checks
#: they agree; the CLI's parsers do not import JAX)
MISSION_MAXITER = 100


def add_evaluate_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``groundstation evaluate``."""
    parser.add_argument("--out", default="results", help="output folder (default results/)")
    parser.add_argument("--quick", action="store_true",
                        help="a few sets, three rhos, short unicycle and replanning runs (minutes)")
    parser.add_argument("--sets", type=int, default=None, help="held-out waypoint sets per policy (default 50; quick 4)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the held-out draws")
    parser.add_argument("--rhos", default=None, help="comma-separated rhos (default 1,3,10,30,100; quick 1,10,100)")
    parser.add_argument("--default-rho", type=float, default=DEFAULT_RHO, help="the flight rho")
    parser.add_argument("--policies", default="se3,px4", help="comma-separated: se3, px4")
    parser.add_argument("--checkpoints", default=None,
                        help="folder of the penalty checkpoints (default planner/checkpoints)")
    parser.add_argument("--allow-missing-penalty", action="store_true",
                        help="evaluate without the learned planners when a checkpoint is missing")
    # the iteration cap a mission plans with, so that the figures are those of the windows that fly
    parser.add_argument("--maxiter", type=int, default=MISSION_MAXITER,
                        help=f"optimiser iterations per window (default {MISSION_MAXITER}, as missions)")
    parser.add_argument("--solver", default="lbfgs", choices=("lbfgs", "lbfgsb"))
    parser.add_argument("--replan-windows", type=int, default=None,
                        help="windows of the long-horizon experiment (default 4; quick 2)")
    parser.add_argument("--unicycle-problems", type=int, default=None,
                        help="unicycle problems for the timing (default 200; quick 8)")
    parser.add_argument("--limit-weight", type=float, default=None,
                        help="weight of the vehicle-limit term in the dynamics-aware objective "
                             "(default the planner's; 0: the paper's objective without limits)")
    parser.add_argument("--skip-unicycle", action="store_true")
    parser.add_argument("--skip-replan", action="store_true")


# --------------------------------------------------------------------------------------------
# Quadrotor
# --------------------------------------------------------------------------------------------

def _load_penalty(system_obj, policy_obj, params, pname, vname, folder, allow_missing, log):
    from groundstation import penalty_io as pio
    stem = (Path(folder) / pio.checkpoint_stem("quadrotor", pname, vname)) if folder else \
        pio.shipped_path("quadrotor", pname, vname)
    try:
        p = pio.load_penalty(stem, system="quadrotor", policy=policy_obj, vehicle=params)
        log(f"  penalty {stem} ({p.meta.mode}, rhos {p.meta.rho_range}, dataset seed {p.meta.dataset_seed})")
        return p, str(stem)
    except pio.CheckpointError as e:
        if allow_missing:
            log(f"  no learned penalty: {e}")
            return None, str(stem)
        raise


def _baseline_refs(waypoints, dt, N):
    """(B, N+1, 14) minimum-jerk and piecewise-linear references of a batch of waypoint sets."""
    import jax
    from planner import polynomials as poly

    mj = jax.jit(jax.vmap(lambda w: poly.sample(poly.min_jerk(w), dt, N).r))(waypoints)
    pl = jax.jit(jax.vmap(lambda w: poly.sample(poly.piecewise_linear(w), dt, N).r))(waypoints)
    return np.asarray(mj), np.asarray(pl)


def _scores(system, policy, x0s, refs, waypoints, widx):
    """Closed-loop E, U, reference and flown waypoint errors for a batch of references."""
    import jax.numpy as jnp
    from planner.rollout import rollout_batch_jit

    ro = rollout_batch_jit(system, policy, x0s, jnp.asarray(refs, jnp.float32))
    p = np.asarray(ro.xs.p)[:, widx]
    wp = np.asarray(waypoints.p)
    wy = np.asarray(waypoints.yaw)
    ref_w = np.asarray(refs)[:, widx]
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi
    wp_err = np.sum((ref_w[..., :3] - wp) ** 2, axis=(1, 2)) + np.sum(wrap(ref_w[..., 12] - wy) ** 2, axis=1)
    return {
        "E": np.asarray(ro.E, float), "U": np.asarray(ro.U, float), "waypoint_error": wp_err,
        "waypoint_rms_m": np.sqrt(np.mean(np.sum((ref_w[..., :3] - wp) ** 2, -1), -1)),
        "flown_waypoint_rms_m": np.sqrt(np.mean(np.sum((p - wp) ** 2, -1), -1)),
        "flown_xs": np.asarray(ro.xs.p),
    }


def _draw_sets(system, seed: int, sets: int, cfg):
    """The Lissajous waypoint sets of ``PRNGKey(seed)``: (amplitudes, batched waypoints, one
    waypoint set per window, the hover x_0 broadcast to the batch, the waypoint steps under ``cfg``)."""
    import jax
    import jax.numpy as jnp
    from planner import dynamics_aware as da
    from planner import lissajous as liss

    key = jax.random.PRNGKey(seed)
    amps = np.asarray(liss.sample_amplitudes(key, sets))
    waypoints = liss.sample_waypoints(key, sets)
    wlist = [liss.lissajous_waypoints(a) for a in amps]
    x0s = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (sets,) + a.shape), system.hover_state())
    return amps, waypoints, wlist, x0s, da.build_window(wlist[0], cfg).waypoint_idx


def _plan_and_score(wlist, cfg, flown_idx, x0s, penalty, system, policy, waypoints, widx):
    """Solve every window under ``cfg`` as one batch and score the references by closed-loop
    rollouts: (references, solver output, wall time, _scores)."""
    from planner import dynamics_aware as da
    wins = da.stack_windows([da.build_window(w, cfg, flown_idx=flown_idx) for w in wlist])
    refs, sol, wall = _solve_batch(wins, x0s, cfg, penalty, system, policy)
    return refs, sol, wall, _scores(system, policy, x0s, refs, waypoints, widx)


def _solve_batch(windows, x0s, cfg, penalty, system, policy):
    from planner import dynamics_aware as da
    t0 = time.perf_counter()
    out = da.solve_batch(windows, x0s, cfg, penalty=penalty, system=system, policy=policy)
    wall = time.perf_counter() - t0
    refs = np.stack([da.host_reference(windows._replace(c_p64=windows.c_p64[i]),
                                       da.host_coefficients(windows._replace(c_p64=windows.c_p64[i]),
                                                            (np.asarray(out.xi[0][i]), np.asarray(out.xi[1][i]))))
                     for i in range(windows.c_p64.shape[0])])
    return refs, out, wall


def planning_config(limits, *, solver: str = "lbfgs", maxiter: int = MISSION_MAXITER,
                    limit_weight: Optional[float] = None, **kw):
    """The DynamicsAwareConfig of the evaluation and of ``trust``: ``limits`` in the objective, as a
    mission plans (``limit_weight`` None: the planner's default weight; 0 drops the term)."""
    from planner import dynamics_aware as da
    from planner.solvers import SolverConfig

    cfg = da.DynamicsAwareConfig(solver=SolverConfig(name=solver, maxiter=maxiter), limits=limits, **kw)
    return cfg if limit_weight is None else dataclasses.replace(cfg, limit_weight=float(limit_weight))


def _config(pname: str, params, solver: str, maxiter: int, limit_weight: Optional[float], **kw):
    """planning_config with the vehicle's limits (groundstation.missionplan.vehicle_limits)."""
    from groundstation.missionplan import vehicle_limits
    return planning_config(vehicle_limits(pname, params), solver=solver, maxiter=maxiter,
                           limit_weight=limit_weight, **kw)


def evaluate_policy(name: str, *, sets: int, seed: int, rhos, default_rho: float, maxiter: int,
                    solver: str, checkpoints: Optional[str], allow_missing: bool, log,
                    limit_weight: Optional[float] = None) -> dict:
    """Every planner at every rho on the held-out sets for one policy; per-trajectory arrays."""
    import jax
    import jax.numpy as jnp
    from planner import dataset as dsm
    from planner import dynamics_aware as da

    pname, vname = POLICIES[name]
    system, policy, params = dsm.make_system_policy("quadrotor", pname, vname)
    penalty, stem = _load_penalty(system, policy, params, pname, vname, checkpoints, allow_missing, log)
    set_seed = seed + (0 if name == "se3" else 1)
    if penalty is not None and seed in (penalty.meta.dataset_seed, penalty.meta.test_seed):
        raise ValueError(f"evaluation seed {seed} is the checkpoint's training/test seed: choose another")
    if penalty is not None and set_seed == dict(penalty.meta.trust_selection).get("seed"):
        raise ValueError(f"evaluation seed {seed} selected the checkpoint's trust radius: choose another")
    base_cfg = _config(pname, params, solver, maxiter, limit_weight)
    amps, waypoints, wlist, x0s, widx = _draw_sets(system, set_seed, sets, base_cfg)
    dt, N = 0.01, 300
    mj, pl = _baseline_refs(waypoints, dt, N)
    per = {"min_jerk": _scores(system, policy, x0s, mj, waypoints, widx),
           "polynomial": _scores(system, policy, x0s, pl, waypoints, widx)}
    within = lambda refs: np.asarray(feasible(refs, base_cfg.limits), float)
    per["min_jerk"]["within_limits"] = within(mj)
    per["polynomial"]["within_limits"] = within(pl)
    out = {"penalty_checkpoint": stem if penalty is not None else None, "sets": sets,
           "seed": set_seed, "rho": {},
           "learned": penalty is not None,
           "penalty_meta": None if penalty is None else {
               "mode": penalty.meta.mode, "dataset_seed": penalty.meta.dataset_seed,
               "dataset_size": penalty.meta.dataset_size, "test_seed": penalty.meta.test_seed},
           "trust_radius": None if penalty is None else {
               obj: da.trust_radius_for(dataclasses.replace(base_cfg, objective=obj), penalty.meta)
               for obj in ("tracking", "flown_path")},
           "trust_selection": None if penalty is None else dict(penalty.meta.trust_selection),
           "limit_term": {"weight": float(base_cfg.limit_weight), "margin": float(base_cfg.limit_margin),
                          "limits": _limits_doc(base_cfg.limits)},
           "amplitudes": amps.tolist(),
           "example": {"min_jerk": mj[0, :, :3].tolist(), "polynomial": pl[0, :, :3].tolist()}}
    flown_idx = da.learned_flown_indices(penalty) if penalty is not None else None
    for rho in rhos:
        log(f"  {name} rho={rho:g}")
        res = {k: dict(v) for k, v in per.items()}
        timing = {}
        variants = [("exact_bound", "tracking", "exact"), ("flown_path_exact", "flown_path", "exact")]
        if penalty is not None:
            variants += [("dynamics_aware", "tracking", "learned"), ("flown_path", "flown_path", "learned")]
        for label, objective, kind in variants:
            # The exact planners solve the planning problem itself (no trust region: that is a
            # guard against the network's errors, not part of the problem): the upper bound.
            cfg = dataclasses.replace(base_cfg, objective=objective, penalty=kind, rho=float(rho),
                                      trust_radius=base_cfg.trust_radius if kind == "learned" else math.inf)
            fi = flown_idx if objective == "flown_path" else None
            refs, sol, wall, sc = _plan_and_score(wlist, cfg, fi, x0s, penalty, system, policy, waypoints, widx)
            sc["within_limits"] = within(refs)
            sc["iterations"] = np.asarray(sol.iterations, float)
            sc["converged"] = np.asarray(sol.converged, float)
            if kind == "learned":
                dom = [bool(penalty.domain_report(jax.tree_util.tree_map(lambda a: a[i], x0s),
                                                  jnp.asarray(refs[i], jnp.float32)).in_domain)
                       for i in range(sets)]
                sc["in_domain"] = np.asarray(dom, float)
                sc["predicted"] = np.asarray(sol.after.penalty, float)
            res[label] = sc
            timing[label] = wall / sets
            if float(rho) == float(default_rho) and label in ("exact_bound", "dynamics_aware", "flown_path_exact", "flown_path"):
                out["example"][label] = refs[0, :, :3].tolist()
                out["example"][label + "_flown"] = sc["flown_xs"][0].tolist()
        for k in res:
            res[k]["g_true"] = float(rho) * res[k]["E"] + res[k]["U"]
            res[k]["J"] = res[k]["waypoint_error"] + res[k]["g_true"]
        if float(rho) == float(default_rho):
            out["example"]["min_jerk_flown"] = per["min_jerk"]["flown_xs"][0].tolist()
            out["example"]["polynomial_flown"] = per["polynomial"]["flown_xs"][0].tolist()
            out["example"]["waypoints"] = np.asarray(wlist[0].p).tolist()
        for k in res:
            res[k].pop("flown_xs", None)
        out["rho"][float(rho)] = {"per_trajectory": {k: {m: np.asarray(v).tolist() for m, v in d.items()}
                                                     for k, d in res.items()},
                                  "solve_time_per_window_s": timing}
    return out


def feasible(refs, limits) -> np.ndarray:
    """(B,) bool: every sample of each reference (B, N+1, 14) within ``limits`` (no geofence;
    all True without limits)."""
    from planner.feasibility import within_limits
    refs = np.asarray(refs, np.float64)
    if limits is None:
        return np.ones(refs.shape[0], bool)
    return np.asarray([within_limits(r, limits) for r in refs])


def _limits_doc(limits) -> dict:
    """The limits for reading (deg for angles), finite ones only."""
    if limits is None:
        return {}
    deg = {"max_tilt", "max_body_rate", "max_yaw_rate"}
    out = {}
    for f in dataclasses.fields(limits):
        v = getattr(limits, f.name)
        if isinstance(v, float) and math.isfinite(v) and not (f.name == "thrust_min" and v <= 0):
            out[f.name + ("_deg" if f.name in deg else "")] = round(math.degrees(v) if f.name in deg else v, 4)
    return out


def _summary(per_traj: dict) -> dict:
    """Means over the sets (RMS figures: root of the mean square)."""
    s = {}
    for planner, d in per_traj.items():
        row = {m: float(np.mean(d[m])) for m in ("J", "g_true", "E", "U")}
        for m in ("waypoint_rms_m", "flown_waypoint_rms_m"):
            row[m] = float(np.sqrt(np.mean(np.square(d[m]))))
        if "in_domain" in d:
            row["in_domain_fraction"] = float(np.mean(d["in_domain"]))
        if "within_limits" in d:
            row["within_limits_fraction"] = float(np.mean(d["within_limits"]))
        if "iterations" in d:
            row["iterations_mean"] = float(np.mean(d["iterations"]))
            row["converged_fraction"] = float(np.mean(d["converged"]))
        s[planner] = row
    return s


# --------------------------------------------------------------------------------------------
# Long-horizon replanning
# --------------------------------------------------------------------------------------------

def replan_experiment(name: str, *, windows: int, seed: int, rho: float, maxiter: int, solver: str,
                      checkpoints: Optional[str], allow_missing: bool, log,
                      limit_weight: Optional[float] = None) -> dict:
    """A mission of ``windows`` Lissajous windows: minimum jerk (anchored windows, which chain into
    the minimum-jerk spline through every waypoint) vs dynamics-aware replanning (learned penalty
    if available, else the exact bound); the closed loop flies the whole spliced reference with
    one continuous controller state."""
    import jax
    import jax.numpy as jnp
    from planner import dataset as dsm
    from planner import lissajous as liss
    from planner import replan as rp
    from planner.rollout import rollout_jit

    pname, vname = POLICIES[name]
    system, policy, params = dsm.make_system_policy("quadrotor", pname, vname)
    penalty, _ = _load_penalty(system, policy, params, pname, vname, checkpoints, allow_missing, lambda s: None)
    key = jax.random.PRNGKey(seed + 100 + (0 if name == "se3" else 1))
    amps = liss.sample_amplitudes(key, windows)
    wins = liss.lissajous_windows(amps)
    kind = "learned" if penalty is not None else "exact"
    cfg = _config(pname, params, solver, maxiter, limit_weight, penalty=kind, rho=rho)
    x0 = system.hover_state()
    out = {"seed": seed + 100 + (0 if name == "se3" else 1), "windows": windows, "penalty": kind,
           "amplitudes": np.asarray(amps).tolist()}
    # the paper's method (every learned window flown), then the product's (planner.replan's
    # model check: minimum jerk wherever the model finds the learned window worse)
    def replanned(screen):
        with rp.Replanner(wins, cfg, penalty=penalty, system=system, policy=policy, screen=screen) as planner:
            xk, times, in_domain, kept = x0, [], [], []
            for k in range(planner.n_windows):
                planner.submit(k, xk)
                sol = planner.result(k)
                times.append(sol.solve_time_s)
                if penalty is not None:  # a mission would refuse a window whose x_0 / reference is outside
                    in_domain.append(bool(penalty.domain_report(xk, jnp.asarray(sol.ref, jnp.float32)).in_domain))
                if sol.screen is not None:
                    kept.append(bool(sol.screen.accepted))
                if k + 1 < planner.n_windows:
                    xk = rp.predict_state(system, policy, xk, sol.ref)
            return planner.plan(), times, in_domain, kept

    plan_da, times, in_domain, _ = replanned(False)
    plan_sc, _, _, kept = replanned(True) if penalty is not None else (None, None, None, [])
    # the minimum-jerk chain: anchored windows, each starting where the previous ends
    with rp.Replanner(wins, cfg, penalty=penalty, system=system, policy=policy) as mjp:
        sols = []
        for k in range(mjp.n_windows):
            mjp._futures[k] = _done(mjp.fallback(k))  # noqa: SLF001 - minimum-jerk windows, no solve
            sols.append(mjp.result(k))
    n_total = windows * 300
    t = np.arange(n_total + 1) * 0.01
    ref_da = plan_da.evaluate(t)
    ref_mj = np.concatenate([sols[0].ref] + [s.ref[1:] for s in sols[1:]])
    res = {}
    runs = [("min_jerk", ref_mj), ("dynamics_aware", ref_da)]
    if plan_sc is not None:
        runs.append(("dynamics_aware_checked", plan_sc.evaluate(t)))
    for label, ref in runs:
        ro = rollout_jit(system, policy, x0, jnp.asarray(ref, jnp.float32))
        E, U = float(ro.E), float(ro.U)
        res[label] = {"E": E, "U": U, "g_true": rho * E + U, "flown": np.asarray(ro.xs.p).tolist(),
                      "ref": ref[:, :3].tolist()}
    out["planners"] = res
    out["solve_time_s"] = times
    out["in_domain"] = in_domain
    out["model_check_kept"] = kept
    out["window_starts"] = [float(s.t0) for s in plan_da.segments]
    waypoints = liss.concatenate_windows(wins)
    out["waypoints"] = np.asarray(waypoints.p).tolist()
    return out


def _done(value):
    import concurrent.futures as cf
    f = cf.Future()
    f.set_result(value)
    return f


# --------------------------------------------------------------------------------------------
# Unicycle
# --------------------------------------------------------------------------------------------

def _uni_ref(r, dt):
    """Unicycle reference (N+1, 6) = (r, r_dot) from reference states r (N+1, 3): forward
    differences as the feed-forward (zero on the last row, the vehicle stops at the goal)."""
    import jax.numpy as jnp
    rdot = jnp.concatenate([(r[1:] - r[:-1]) / dt, jnp.zeros((1, 3), r.dtype)], axis=0)
    return jnp.concatenate([r, rdot], axis=1)


def unicycle_problem(task, *, rho, penalty, system, policy, maxiter: int):
    """The paper's eq. uni-ref by projected gradient (jaxopt ProjectedGradient, <= maxiter
    iterations) over the reference states r_{0:N}: minimise sum_tau |r_tau - w_tau|^2 + g(x_0, r)
    with r_0 = x_0 and r_N = goal held by the projection (a box with equal bounds on those rows),
    warm-started from the minimum-jerk polynomial reference. g is the learned penalty (if given)
    or the exact closed-loop cost. Returns (r (N+1, 6), iterations)."""
    import jax
    import jax.numpy as jnp
    from planner import unicycle as uni
    from planner.rollout import rollout
    from planner.solvers import SolverConfig, minimise

    dt = policy.dt
    poly_ref = uni.polynomial_reference(task, dt)
    r0 = poly_ref[:, :3]
    steps = jnp.asarray(task.steps)
    n = r0.shape[0] - 1
    lo = jnp.full_like(r0, -jnp.inf).at[0].set(task.x0).at[n].set(task.w[-1])
    hi = jnp.full_like(r0, jnp.inf).at[0].set(task.x0).at[n].set(task.w[-1])

    def g(r):
        ref = _uni_ref(r, dt)
        if penalty is not None:
            return penalty.g_hat(task.x0, ref, rho)
        ro = rollout(system, policy, task.x0, ref, system.cost_weights)
        return rho * ro.E + ro.U

    def raw(r):
        return jnp.sum((r[steps] - task.w) ** 2) + g(r)

    f0 = jax.lax.stop_gradient(raw(r0))
    res = minimise(lambda r: raw(r) / f0, r0, SolverConfig(name="pgd", maxiter=maxiter, tol=1e-4),
                   projection=lambda x, hp: jnp.clip(x, hp[0], hp[1]), hyperparams_proj=(lo, hi))
    return _uni_ref(res.x, dt), res.iterations


def unicycle_experiment(*, problems: int, seed: int, out_dir: Path, log, checkpoints, maxiter: int,
                        allow_missing: bool, rhos=(0.1, 1.0, 10.0, 100.0)) -> dict:
    """Relative tracking cost (dynamics-aware / polynomial, true closed-loop cost) over rho on
    held-out tasks with one or two waypoints, and solve times of the learned-penalty PGD vs iLQR
    (planner.unicycle.easy_reference) on the same problems."""
    import jax
    from groundstation import penalty_io as pio
    from planner import unicycle as uni
    from planner.rollout import rollout_jit
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    system, policy = uni.Unicycle(), uni.UnicyclePolicy()
    penalty = None
    from planner.penalty import describe_policy, describe_vehicle
    pname, vname = describe_policy(policy)[0], describe_vehicle(system)[0]
    stem = (Path(checkpoints) / pio.checkpoint_stem("unicycle", pname, vname)) if checkpoints else \
        pio.shipped_path("unicycle", pname, vname)
    try:
        penalty = pio.load_penalty(stem, system="unicycle", policy=policy, vehicle=system)
        rhos = tuple(r for r in rhos if penalty.meta.rho_range[0] <= r <= penalty.meta.rho_range[1]) \
            if penalty.meta.mode == "rho_free" else tuple(penalty.meta.rhos)
    except pio.CheckpointError as e:
        if not allow_missing:
            raise
        log(f"  no learned unicycle penalty ({e}); PGD uses the exact closed-loop cost")
    # The exact closed-loop cost always (the attainable result of the method); the learned penalty
    # beside it when a checkpoint is there (what the paper times against iLQR).
    kinds = ["exact"] + (["learned"] if penalty is not None else [])
    n_box = min(problems, 50)
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    tasks = [uni.sample_tasks(k, (n_box + 1) // 2 if i == 0 else n_box // 2, n_waypoints=i + 1)
             for i, k in enumerate((k1, k2))]
    tasks = [tk for tk in tasks if tk.x0.shape[0] > 0]

    def costs(tk, refs):
        """(E, U) per task of the closed loop along refs (E and U do not depend on rho)."""
        ros = [rollout_jit(system, policy, tk.x0[i], refs[i], system.cost_weights) for i in range(refs.shape[0])]
        return np.asarray([float(ro.E) for ro in ros]), np.asarray([float(ro.U) for ro in ros])

    # the polynomial baseline: one reference and one rollout per task, for every kind and rho
    base = [costs(tk, jax.vmap(lambda t: uni.polynomial_reference(t, policy.dt))(tk)) for tk in tasks]
    table, ratios = [], {kind: {} for kind in kinds}
    for kind in kinds:
        pen_k = penalty if kind == "learned" else None
        for rho in rhos:
            rs = []
            for tk, (E0, U0) in zip(tasks, base):
                solve = jax.jit(jax.vmap(lambda t: unicycle_problem(t, rho=rho, penalty=pen_k, system=system,
                                                                     policy=policy, maxiter=maxiter)[0]))
                E, U = costs(tk, solve(tk))
                rs.append((rho * E + U) / (rho * E0 + U0))
            r = np.concatenate(rs)
            ratios[kind][rho] = r
            table.append({"penalty": kind, "rho": float(rho), "mean": float(np.mean(r)),
                          "median": float(np.median(r)), "n": int(r.size)})
            log(f"  unicycle {kind} rho={rho:g}: mean ratio {np.mean(r):.3f}")
    fdir = out_dir / "figures"
    fdir.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(kinds), figsize=(5 * len(kinds), 3.6), squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        data = [ratios[kind][r] for r in rhos]
        ax.boxplot(data, whis=(0, 100))
        ax.plot(range(1, len(rhos) + 1), [np.mean(d) for d in data], "k*", label="mean")
        ax.set_xticks(range(1, len(rhos) + 1), [f"{r:g}" for r in rhos])
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_xlabel("rho")
        ax.set_ylabel("g_true dynamics-aware / polynomial")
        ax.set_title(f"unicycle, {kind} penalty (PGD <= {maxiter} iterations)", fontsize=9)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(fdir / "unicycle_ratios.png", dpi=110)
    plt.close(fig)
    # timing on the same problems, one at a time (warm: compiled once beforehand)
    rho_t = 1.0 if 1.0 in rhos else rhos[0]
    tt = uni.sample_tasks(jax.random.PRNGKey(seed + 1), problems, n_waypoints=1)
    one = lambda i: jax.tree_util.tree_map(lambda a: a[i], tt)
    ilqr = jax.jit(lambda t: uni.easy_reference(t, policy).ref)
    pgd = {kind: jax.jit(lambda t, p_=(penalty if kind == "learned" else None):
                         unicycle_problem(t, rho=rho_t, penalty=p_, system=system, policy=policy,
                                          maxiter=maxiter)[0]) for kind in kinds}
    for f in list(pgd.values()) + [ilqr]:
        jax.block_until_ready(f(one(0)))
    times = {k: [] for k in kinds + ["ilqr"]}
    for i in range(problems):
        for k in kinds + ["ilqr"]:
            f = ilqr if k == "ilqr" else pgd[k]
            t0 = time.perf_counter()
            jax.block_until_ready(f(one(i)))
            times[k].append(time.perf_counter() - t0)
    timing = {"n": problems, "rho": rho_t,
              "ilqr_mean_s": float(np.mean(times["ilqr"])), "ilqr_std_s": float(np.std(times["ilqr"]))}
    for k in kinds:
        timing[f"pgd_{k}_mean_s"] = float(np.mean(times[k]))
        timing[f"pgd_{k}_std_s"] = float(np.std(times[k]))
    log("  unicycle timing: " + ", ".join(f"{k} PGD {timing[f'pgd_{k}_mean_s']:.3f} s" for k in kinds) +
        f", iLQR {timing['ilqr_mean_s']:.3f} s")
    desc = (f"{n_box} held-out tasks (half with one waypoint, half with two; planner.unicycle.sample_tasks, "
            f"seed {seed}); dynamics-aware = projected gradient (jaxopt, <= {maxiter} iterations) over the "
            f"reference states with the start and goal held, with the exact closed-loop cost"
            + (" and with the learned penalty" if penalty is not None else " (no learned unicycle checkpoint)")
            + "; polynomial = the minimum-jerk polynomial reference through start, waypoints and goal. Ratios "
            f"of the true closed-loop cost. Timing: {problems} one-waypoint tasks (seed {seed + 1}), each "
            "solved alone after one compilation, PGD vs iLQR on the constrained problem eq. uni-ocp "
            "(planner.unicycle.easy_reference).")
    return {"penalties": kinds, "penalty_checkpoint": str(stem) if penalty is not None else None,
            "seed": seed, "table": table, "timing": timing, "figure": "unicycle_ratios.png",
            "description": desc,
            "ratios": {kind: {f"{r:g}": v.tolist() for r, v in ratios[kind].items()} for kind in kinds}}


# --------------------------------------------------------------------------------------------
# Figures and the results document
# --------------------------------------------------------------------------------------------

def _figures(quad: dict, replans: dict, out_dir: Path, default_rho: float) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = {}
    fdir = out_dir / "figures"
    fdir.mkdir(parents=True, exist_ok=True)
    for name, q in quad.items():
        rhos = sorted(q["rho"], key=float)
        pairs = [("dynamics_aware", "min_jerk"), ("dynamics_aware", "polynomial"),
                 ("exact_bound", "min_jerk"), ("exact_bound", "polynomial")]
        pairs = [p for p in pairs if p[0] in q["rho"][rhos[0]]["per_trajectory"]]
        fig, axes = plt.subplots(1, len(pairs), figsize=(4.2 * len(pairs), 3.6), squeeze=False)
        for ax, (a, b) in zip(axes[0], pairs):
            data = [np.asarray(q["rho"][r]["per_trajectory"][a]["g_true"]) /
                    np.asarray(q["rho"][r]["per_trajectory"][b]["g_true"]) for r in rhos]
            ax.boxplot(data, whis=(0, 100))
            ax.plot(range(1, len(rhos) + 1), [np.mean(d) for d in data], "k*", label="mean")
            ax.set_xticks(range(1, len(rhos) + 1), [f"{float(r):g}" for r in rhos])
            ax.axhline(1.0, color="grey", lw=0.8, ls="--")
            ax.set_xlabel("rho")
            ax.set_ylabel(f"g_true {a} / {b}")
            ax.set_yscale("log")
            ax.set_title(f"{name}: {a} / {b}", fontsize=9)
        axes[0][0].legend(fontsize=8)
        fig.tight_layout()
        p = fdir / f"ratios_{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        figs[f"ratios_{name}"] = p.name
        ex = q.get("example", {})
        if "waypoints" in ex:
            fig, axes = plt.subplots(1, 2, figsize=(10, 4))
            wp = np.asarray(ex["waypoints"])
            for label, color in (("min_jerk", "C0"), ("polynomial", "C1"), ("dynamics_aware", "C2"),
                                 ("exact_bound", "C3"), ("flown_path_exact", "C4")):
                if label in ex:
                    r = np.asarray(ex[label])
                    axes[0].plot(r[:, 0], r[:, 1], color=color, label=f"{label} reference")
                    fl = np.asarray(ex[label + "_flown"])
                    axes[1].plot(fl[:, 0], fl[:, 1], color=color, label=f"{label} flown")
            for ax in axes:
                ax.plot(wp[:, 0], wp[:, 1], "ko", label="waypoints")
                ax.set_aspect("equal")
                ax.set_xlabel("x [m]")
                ax.set_ylabel("y [m]")
                ax.legend(fontsize=7)
            axes[0].set_title(f"{name}: references (rho = {default_rho:g})", fontsize=9)
            axes[1].set_title(f"{name}: closed-loop positions", fontsize=9)
            fig.tight_layout()
            p = fdir / f"example_{name}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            figs[f"example_{name}"] = p.name
    for name, rpl in replans.items():
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
        pl = rpl["planners"]
        mj = np.asarray(pl["min_jerk"]["ref"])
        axes[0].plot(mj[:, 0], mj[:, 1], "C0", lw=1.5, label="minimum-jerk path (all waypoints)")
        da_ref = np.asarray(pl["dynamics_aware"]["ref"])
        for k in range(rpl["windows"]):
            seg = da_ref[300 * k:300 * (k + 1) + 1]
            axes[0].plot(seg[:, 0], seg[:, 1], color="C2", lw=1.2,
                         label="replanned windows (dynamics-aware)" if k == 0 else None)
            axes[0].plot(seg[0, 0], seg[0, 1], "g|", ms=10)
        fl = np.asarray(pl["dynamics_aware"]["flown"])
        axes[0].plot(fl[::10, 0], fl[::10, 1], "r.", ms=3, label="closed loop (dynamics-aware)")
        wp = np.asarray(rpl["waypoints"])
        axes[0].plot(wp[:, 0], wp[:, 1], "bo", ms=4, label="waypoints")
        axes[0].set_aspect("equal")
        axes[0].set_xlabel("x [m]")
        axes[0].set_ylabel("y [m]")
        axes[0].legend(fontsize=7)
        axes[0].set_title(f"{name}: {rpl['windows']} windows of 300 steps", fontsize=9)
        t = np.arange(da_ref.shape[0]) * 0.01
        for j, c in enumerate("xyz"):
            axes[1].plot(t, da_ref[:, j], color=f"C{j}", lw=1, label=f"{c} reference")
            axes[1].plot(t, fl[:, j], color=f"C{j}", lw=1, ls=":", label=f"{c} flown")
        for s in rpl["window_starts"]:
            axes[1].axvline(s, color="grey", lw=0.5)
        axes[1].set_xlabel("t [s]")
        axes[1].set_ylabel("position [m]")
        axes[1].legend(fontsize=7, ncol=2)
        fig.tight_layout()
        p = fdir / f"replan_{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        figs[f"replan_{name}"] = p.name
    return figs


def _targets(summary: dict, name: str, default_rho: float) -> list:
    """(target, measured, pass) rows of issue 4's targets."""
    rows = []
    rk = {float(r): s for r, s in summary.items()}
    learned = all("dynamics_aware" in s for s in rk.values())
    da_key = "dynamics_aware" if learned else "exact_bound"
    for rho, s in sorted(rk.items()):
        rows.append((f"rho={rho:g}: J({da_key}) < J(min_jerk)",
                     f"{s[da_key]['J']:.4g} vs {s['min_jerk']['J']:.4g}", s[da_key]["J"] < s["min_jerk"]["J"]))
        rows.append((f"rho={rho:g}: J({da_key}) <= 0.5 J(polynomial)",
                     f"ratio {s[da_key]['J'] / s['polynomial']['J']:.3f}",
                     s[da_key]["J"] <= 0.5 * s["polynomial"]["J"]))
    s = rk.get(float(default_rho))
    if s is not None:
        r = s[da_key]["g_true"] / s["min_jerk"]["g_true"]
        rows.append((f"default rho: g_true({da_key}) <= 0.7 g_true(min_jerk)", f"ratio {r:.3f}", r <= 0.7))
        rows.append((f"default rho: reference waypoint RMS({da_key}) <= 5 cm",
                     f"{100 * s[da_key]['waypoint_rms_m']:.2g} cm", s[da_key]["waypoint_rms_m"] <= 0.05))
        if learned:
            red_l = s["min_jerk"]["g_true"] - s["dynamics_aware"]["g_true"]
            red_e = s["min_jerk"]["g_true"] - s["exact_bound"]["g_true"]
            frac = red_l / red_e if red_e > 0 else float("nan")
            rows.append(("default rho: learned reaches >= 1/2 of the exact bound's reduction of g",
                         f"{frac:.2f} of it", frac >= 0.5))
        if name == "px4":
            r = s[da_key]["flown_waypoint_rms_m"] / s["min_jerk"]["flown_waypoint_rms_m"]
            rows.append((f"PX4: flown waypoint RMS({da_key}) <= 0.6 x min_jerk's", f"ratio {r:.3f}", r <= 0.6))
            for fk in ("flown_path", "flown_path_exact"):
                if fk in s:
                    r = s[fk]["flown_waypoint_rms_m"] / s["min_jerk"]["flown_waypoint_rms_m"]
                    rows.append((f"PX4: flown waypoint RMS({fk}) <= 0.6 x min_jerk's", f"ratio {r:.3f}", r <= 0.6))
    return rows


def _readme(doc: dict, figs: dict, args_line: str) -> str:
    L = ["# Results: dynamics-aware planning, evaluated with the true closed-loop cost", "",
         f"Regenerated by `{args_line}` on {doc['generated_utc']} ({doc['machine']}). "
         "Do not edit by hand.", "",
         "Every number is from closed-loop rollouts of the planner's own model (planner.rollout), "
         "never from the network. g_true = rho E + U (planner.cost: E = summed squared position and "
         "yaw error over the 301 steps, U = summed (u - u_hover)^T D (u - u_hover), D = 1e-3 I); "
         "J = waypoint error of the reference (sum over the waypoint times of |r_tau - w_tau|^2, "
         "position and yaw) + g_true; waypoint RMS of the reference at the waypoint times and of the "
         "flown path (m). Means over the held-out sets; RMS columns are root-mean-square over sets.", "",
         "Planners: `min_jerk` (minimum-jerk quintic spline, C^4, at rest at both ends); "
         "`polynomial` (the paper's non-smooth baseline: piecewise linear with its own derivatives "
         "as feed-forward; not flyable); `dynamics_aware` (learned penalty g_hat, waypoints held "
         "as hard constraints by the null-space parametrisation, C^2, rest ends, optax L-BFGS "
         f"from minimum jerk, at most {doc['maxiter']} iterations, trust region |xi_j| <= R "
         "around minimum jerk, R selected per checkpoint on validation sets by `groundstation trust` "
         "and listed per policy below); `exact_bound` (the same problem with the exact "
         "rollout cost differentiated through the rollout and no trust region: the upper bound); "
         "`flown_path` / `flown_path_exact` (beyond the paper: the flown path scored against the "
         "minimum-jerk path through the waypoints at the steps 0, 15, ..., 300, reference waypoints "
         "free to lead, start and final position held; learned flown-path head / exact rollout).", "",
         f"Default flight rho: **{doc['default_rho']:g}**. Seeds: held-out Lissajous sets "
         f"`PRNGKey(seed)` with seed {doc['seeds']} (per policy), replanning missions "
         f"{doc.get('replan_seeds', {})}; the checkpoints' own dataset/test seeds are listed per "
         "policy below and differ from these.", ""]
    L.append("## Quadrotor")
    for name, q in doc["quadrotor"].items():
        pol, veh = POLICIES[name]
        L += ["", f"### {name}: {pol} on {veh} ({q['sets']} held-out sets, seed {q['seed']})", ""]
        if q.get("penalty_meta"):
            m = q["penalty_meta"]
            L.append(f"Learned penalty `{q['penalty_checkpoint']}`: {m['mode']}, trained on "
                     f"{m['dataset_size']} rollouts (dataset seed {m['dataset_seed']}, test seed {m['test_seed']}).")
            tr_ = q.get("trust_radius") or {}
            sel = q.get("trust_selection") or {}
            how = (f"selected by `groundstation trust` on {sel.get('sets')} validation sets, seed "
                   f"{sel.get('seed')}, rho {sel.get('rho')}" if sel else
                   "none selected for this checkpoint: planner.dynamics_aware.DEFAULT_TRUST_RADIUS")
            L.append(f"Trust radius R: tracking {tr_.get('tracking', float('nan')):g}, flown path "
                     f"{tr_.get('flown_path', float('nan')):g} ({how}).")
        else:
            L.append("No learned penalty checkpoint was available: the learned planners are missing "
                     "from this run and the targets are checked on the exact bound.")
        lt = q.get("limit_term") or {}
        if lt:
            L.append(f"Vehicle limits in the objective (dynamics-aware, exact bound and flown-path planners "
                     f"alike): weight {lt['weight']:g}, margin {lt['margin']:g}, limits {lt['limits']}. "
                     "'within limits' is the share of plans whose every sample respects every limit "
                     "(planner.feasibility.within_limits, the full limits, no margin).")
        L += ["", "| rho | planner | J | g_true | E | U | ref. waypoint RMS [cm] | flown waypoint RMS [cm] | within limits | iters | in domain |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
        for rho, s in sorted(q["summary"].items(), key=lambda kv: float(kv[0])):
            for planner in PLANNERS + EXTRA_PLANNERS:
                if planner not in s:
                    continue
                r = s[planner]
                it = f"{r['iterations_mean']:.0f}" if "iterations_mean" in r else "-"
                dom = f"{100 * r['in_domain_fraction']:.0f} %" if "in_domain_fraction" in r else "-"
                wl = f"{100 * r['within_limits_fraction']:.0f} %" if "within_limits_fraction" in r else "-"
                L.append(f"| {float(rho):g} | {planner} | {r['J']:.4g} | {r['g_true']:.4g} | {r['E']:.4g} | "
                         f"{r['U']:.4g} | {100 * r['waypoint_rms_m']:.2f} | {100 * r['flown_waypoint_rms_m']:.2f} | {wl} | {it} | {dom} |")
        L += ["", "Median per-trajectory ratio of g_true (dynamics-aware or exact bound / baseline):", "",
              "| rho | " + " | ".join(q["ratio_columns"]) + " |", "|---" * (len(q["ratio_columns"]) + 1) + "|"]
        for rho, row in sorted(q["ratios"].items(), key=lambda kv: float(kv[0])):
            L.append(f"| {float(rho):g} | " + " | ".join(f"{row[c]:.3f}" for c in q["ratio_columns"]) + " |")
        L += ["", "Solve time per window in the batched evaluation (s, the batch's wall time / sets; "
              "bench/plan.py has single-window timings): " + ", ".join(
                  f"{k} {v:.3f}" for k, v in q["solve_time_default_rho"].items()), ""]
        L += ["Targets (issue 4):", "", "| target | measured | met |", "|---|---|---|"]
        for t, m, ok in q["targets"]:
            L.append(f"| {t} | {m} | {'yes' if ok else '**no**'} |")
        for key in (f"ratios_{name}", f"example_{name}"):
            if key in figs:
                L += ["", f"![{key}](figures/{figs[key]})"]
    if doc.get("replan"):
        L += ["", "## Long-horizon replanning", "",
              "Windows of N = 300 steps spliced by planner.replan: each window starts exactly where "
              "the previous reference ends (p, v, a), its end velocity and acceleration anchored to "
              "the minimum-jerk spline through all waypoints; the predicted vehicle state (a rollout "
              "of the planner's model along the previous window) enters only as the penalty's x_0. "
              "The closed loop then flies the whole spliced reference with one continuous controller.", "",
              "`dynamics_aware` flies every learned window (the paper's method); `checked` is what a "
              "mission flies: planner.replan's model check replaces a learned window by minimum jerk "
              "(same boundary conditions) when the planner's own closed loop from the predicted x_0 "
              "finds it worse (objective or limit excess).", "",
              "| policy | windows | penalty | windows in the penalty's domain | g_true min_jerk | g_true dynamics_aware | ratio | learned windows kept by the check | g_true checked | ratio | solve time per window [s] |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
        for name, r in doc["replan"].items():
            a, b = r["planners"]["min_jerk"]["g_true"], r["planners"]["dynamics_aware"]["g_true"]
            dom = r.get("in_domain") or []
            dom_s = f"{sum(dom)} of {len(dom)}" if dom else "-"
            kept = r.get("model_check_kept") or []
            chk = r["planners"].get("dynamics_aware_checked")
            chk_s = (f"{sum(kept)} of {len(kept)} | {chk['g_true']:.4g} | {chk['g_true'] / a:.3f}" if chk
                     else "- | - | -")
            L.append(f"| {name} | {r['windows']} | {r['penalty']} | {dom_s} | {a:.4g} | {b:.4g} | {b / a:.3f} | "
                     f"{chk_s} | {np.median(r['solve_time_s']):.3f} (first, with compilation, {r['solve_time_s'][0]:.2f}) |")
        for name in doc["replan"]:
            if f"replan_{name}" in figs:
                L += ["", f"![replan_{name}](figures/{figs[f'replan_{name}']})"]
    if doc.get("unicycle"):
        u = doc["unicycle"]
        L += ["", "## Unicycle", "", u.get("description", ""), ""]
        if "table" in u:
            L += ["| penalty | rho | mean g_true ratio (dynamics-aware / polynomial) | median | n |",
                  "|---|---|---|---|---|"]
            for row in u["table"]:
                L.append(f"| {row.get('penalty', 'exact')} | {row['rho']:g} | {row['mean']:.3f} | "
                         f"{row['median']:.3f} | {row['n']} |")
        if "timing" in u:
            t = u["timing"]
            parts = [f"{k}-penalty PGD {t[f'pgd_{k}_mean_s']:.3f} +/- {t[f'pgd_{k}_std_s']:.3f} s"
                     for k in u.get("penalties", ()) if f"pgd_{k}_mean_s" in t]
            L += ["", f"Solve times on the same {t['n']} problems (rho {t['rho']:g}): " + ", ".join(parts) +
                  f", iLQR {t['ilqr_mean_s']:.3f} +/- {t['ilqr_std_s']:.3f} s (paper: 6.9 +/- 0.7 s vs "
                  "11.4 +/- 0.5 s)."]
        if "figure" in u:
            L += ["", f"![unicycle](figures/{u['figure']})"]
    L += ["", "## Reproduce", "", "```", args_line, "```", ""]
    return "\n".join(L)


# --------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------

def _parse_rhos(text):
    try:
        rhos = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"--rhos must be comma-separated numbers, got {text!r}") from None
    if not rhos or any(not r > 0 for r in rhos):
        raise ValueError(f"--rhos must be positive, got {text!r}")
    return rhos


def run_evaluate(args) -> int:
    """Run the evaluation; returns the exit code (0 ok, 2 usage, 8 missing/bad checkpoint)."""
    from planner import compile_cache
    from groundstation import penalty_io as pio
    from planner.penalty import PenaltyMismatch

    log = lambda s: print(s, flush=True)
    try:
        quick = bool(args.quick)
        sets = args.sets if args.sets is not None else (4 if quick else 50)
        rhos = _parse_rhos(args.rhos) if args.rhos else ((1.0, 10.0, 100.0) if quick else DEFAULT_RHOS)
        policies = [p.strip() for p in args.policies.split(",") if p.strip()]
        bad = [p for p in policies if p not in POLICIES]
        if bad or not policies:
            raise ValueError(f"--policies: unknown {bad}; choose from {', '.join(POLICIES)}")
        if sets < 1 or args.maxiter < 1:
            raise ValueError("--sets and --maxiter must be >= 1")
        if args.limit_weight is not None and not args.limit_weight >= 0:
            raise ValueError(f"--limit-weight must be >= 0, got {args.limit_weight}")
        default_rho = float(args.default_rho)
        if default_rho not in rhos:
            rhos = tuple(sorted(rhos + (default_rho,)))
        n_replan = args.replan_windows if args.replan_windows is not None else (2 if quick else 4)
        n_uni = args.unicycle_problems if args.unicycle_problems is not None else (8 if quick else 200)
    except ValueError as e:
        print(f"groundstation evaluate: {e}", file=sys.stderr)
        return EXIT_USAGE
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    compile_cache.enable()
    t_start = time.time()
    quad, replans, seeds, replan_seeds = {}, {}, {}, {}
    try:
        for name in policies:
            log(f"quadrotor {name}: {sets} sets, rhos {', '.join(f'{r:g}' for r in rhos)}")
            q = evaluate_policy(name, sets=sets, seed=args.seed, rhos=rhos, default_rho=default_rho,
                                maxiter=args.maxiter, solver=args.solver, checkpoints=args.checkpoints,
                                allow_missing=args.allow_missing_penalty, log=log,
                                limit_weight=args.limit_weight)
            q["summary"] = {r: _summary(v["per_trajectory"]) for r, v in q["rho"].items()}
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
            q["ratios"], q["ratio_columns"] = ratios, cols
            q["solve_time_default_rho"] = q["rho"][default_rho]["solve_time_per_window_s"]
            q["targets"] = _targets(q["summary"], name, default_rho)
            seeds[name] = q["seed"]
            quad[name] = q
            # crash-safe: what is done so far (the final files are written at the end)
            (out_dir / "evaluation_partial.json").write_text(json.dumps(
                {k: {"summary": v["summary"], "targets": v["targets"], "seed": v["seed"]} for k, v in quad.items()}) + "\n")
            if not args.skip_replan:
                log(f"replanning {name}: {n_replan} windows")
                replans[name] = replan_experiment(name, windows=n_replan, seed=args.seed, rho=default_rho,
                                                  maxiter=args.maxiter, solver=args.solver,
                                                  checkpoints=args.checkpoints,
                                                  allow_missing=args.allow_missing_penalty, log=log,
                                                  limit_weight=args.limit_weight)
                replan_seeds[name] = replans[name]["seed"]
        uni = None
        if not args.skip_unicycle:
            log(f"unicycle: {n_uni} problems")
            uni = unicycle_experiment(problems=n_uni, seed=args.seed + 7, out_dir=out_dir, log=log,
                                      checkpoints=args.checkpoints, maxiter=50,
                                      allow_missing=args.allow_missing_penalty)
    except (pio.CheckpointError, PenaltyMismatch) as e:
        print(f"groundstation evaluate: {e}", file=sys.stderr)
        return EXIT_FILE
    except ValueError as e:
        print(f"groundstation evaluate: {e}", file=sys.stderr)
        return EXIT_USAGE
    doc = {"generated_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": f"{platform.machine()}, {platform.python_version()}", "default_rho": default_rho,
           "seeds": seeds, "replan_seeds": replan_seeds, "maxiter": args.maxiter, "quadrotor": quad,
           "replan": replans, "unicycle": uni, "wall_time_s": time.time() - t_start}
    figs = _figures(quad, replans, out_dir, default_rho)
    qjson = {name: {f"{float(r):g}": {p: {k: v[p][k] for k in ("J", "g_true", "E", "U", "waypoint_rms_m",
                                                                "flown_waypoint_rms_m")}
                                      for p in v} for r, v in q["summary"].items()}
             for name, q in quad.items()}
    qjson["default_rho"] = default_rho
    qjson["seeds"] = seeds
    (out_dir / "quadrotor.json").write_text(json.dumps(qjson, indent=1) + "\n")
    (out_dir / "evaluation_full.json").write_text(json.dumps(_strip(doc)) + "\n")
    argv = " ".join(getattr(args, "argv", None) or sys.argv[1:])
    argv = argv[len("evaluate"):].strip() if argv.split(" ")[0] == "evaluate" else argv  # via the CLI
    line = f"groundstation evaluate {argv}".strip() if argv else "groundstation evaluate"
    (out_dir / "README.md").write_text(_readme(doc, figs, line))
    (out_dir / "evaluation_partial.json").unlink(missing_ok=True)  # superseded by the final files
    log(f"wrote {out_dir / 'quadrotor.json'}, {out_dir / 'README.md'} and {len(figs)} figures "
        f"in {time.time() - t_start:.0f} s")
    return EXIT_OK


def _strip(doc):
    """The full record without the bulky example paths."""
    d = dict(doc)
    d["quadrotor"] = {k: {kk: vv for kk, vv in q.items() if kk != "example"} for k, q in doc["quadrotor"].items()}
    d["replan"] = {k: {kk: vv for kk, vv in r.items() if kk != "planners"} |
                   {"g_true": {p: r["planners"][p]["g_true"] for p in r["planners"]}}
                   for k, r in doc["replan"].items()}
    return d


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="groundstation evaluate", description=__doc__.splitlines()[0])
    add_evaluate_arguments(parser)
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    return run_evaluate(args)


if __name__ == "__main__":
    sys.exit(main())
