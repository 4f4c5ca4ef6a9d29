"""The quadrotor planners experiment: every planner at every rho on held-out Lissajous sets, scored
by closed-loop rollouts of the planner's own model (groundstation.research.scoring).

For each rho: min_jerk and polynomial (the baselines, planned once), exact_bound and
flown_path_exact (the exact rollout cost, no trust region: the upper bound), and with a learned
penalty dynamics_aware and flown_path (g_hat inside the checkpoint's trust radius R). Per
trajectory: E, U, g_true = rho E + U, J = waypoint error + g_true, the reference and flown
waypoint RMS, the share within the vehicle's limits, and for the learned planners the iterations,
whether x_0 and the reference lie in the penalty's domain and the predicted g_hat.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from groundstation.research.scoring import (
    DT,
    MISSION_PROGRESS_RTOL,
    WINDOW_STEPS,
    baseline_refs,
    draw_sets,
    feasible,
    load_penalty,
    plan_and_score,
    policy_on,
    scores,
    solver_config,
    vehicle_config,
)


def evaluate_policy(
    name: str,
    *,
    sets: int,
    seed: int,
    rhos,
    default_rho: float,
    maxiter: int,
    solver: str,
    checkpoints: str | None,
    allow_missing: bool,
    log: Callable[[str], None],
    limit_weight: float | None = None,
    progress_rtol: float = MISSION_PROGRESS_RTOL,
    vehicle: str | None = None,
) -> dict:
    """Every planner at every rho on the held-out sets for the policy ``name`` (a key of
    scoring.POLICIES) on its vehicle or ``vehicle`` (a preset); per-trajectory arrays."""
    import jax
    import jax.numpy as jnp

    from planner import dataset as dsm
    from planner import dynamics_aware as da

    pol = policy_on(name, vehicle)
    pname, vname = pol.name, pol.vehicle
    system, policy, params = dsm.make_system_policy("quadrotor", pname, vname)
    penalty, stem = load_penalty(system, policy, params, pname, vname, checkpoints, allow_missing, log)
    set_seed = seed + pol.seed_offset
    if penalty is not None and seed in (penalty.meta.dataset_seed, penalty.meta.test_seed):
        raise ValueError(f"evaluation seed {seed} is the checkpoint's training/test seed: choose another")
    if penalty is not None and set_seed == dict(penalty.meta.trust_selection).get("seed"):
        raise ValueError(f"evaluation seed {seed} selected the checkpoint's trust radius: choose another")
    base_cfg = vehicle_config(pname, params, solver, maxiter, limit_weight, progress_rtol)
    amps, waypoints, wlist, x0s, widx = draw_sets(system, set_seed, sets, base_cfg)
    mj, pl = baseline_refs(waypoints, DT, WINDOW_STEPS)
    per = {
        "min_jerk": scores(system, policy, x0s, mj, waypoints, widx),
        "polynomial": scores(system, policy, x0s, pl, waypoints, widx),
    }
    within = lambda refs: np.asarray(feasible(refs, base_cfg.limits), float)
    per["min_jerk"]["within_limits"] = within(mj)
    per["polynomial"]["within_limits"] = within(pl)
    out = {
        "vehicle": vname,
        "penalty_checkpoint": stem if penalty is not None else None,
        "sets": sets,
        "seed": set_seed,
        "rho": {},
        "learned": penalty is not None,
        "penalty_meta": None
        if penalty is None
        else {
            "mode": penalty.meta.mode,
            "dataset_seed": penalty.meta.dataset_seed,
            "dataset_size": penalty.meta.dataset_size,
            "test_seed": penalty.meta.test_seed,
        },
        "trust_radius": None
        if penalty is None
        else {
            obj: da.trust_radius_for(dataclasses.replace(base_cfg, objective=obj), penalty.meta)
            for obj in ("tracking", "flown_path")
        },
        "trust_selection": None if penalty is None else dict(penalty.meta.trust_selection),
        "limit_term": {
            "weight": float(base_cfg.limit_weight),
            "margin": float(base_cfg.limit_margin),
            "limits": _limits_doc(base_cfg.limits),
        },
        "amplitudes": amps.tolist(),
        "example": {"min_jerk": mj[0, :, :3].tolist(), "polynomial": pl[0, :, :3].tolist()},
    }
    flown_idx = da.learned_flown_indices(penalty) if penalty is not None else None
    for rho in rhos:
        log(f"  {pol.key} rho={rho:g}")
        res = {k: dict(v) for k, v in per.items()}
        timing = {}
        variants = [("exact_bound", "tracking", "exact"), ("flown_path_exact", "flown_path", "exact")]
        if penalty is not None:
            variants += [("dynamics_aware", "tracking", "learned"), ("flown_path", "flown_path", "learned")]
        for label, objective, kind in variants:
            # The exact planners solve the planning problem itself (no trust region: that is a
            # guard against the network's errors, not part of the problem; no progress rule: that
            # stops where a network's estimate stops gaining): the upper bound.
            cfg = dataclasses.replace(
                base_cfg,
                objective=objective,
                penalty=kind,
                rho=float(rho),
                trust_radius=base_cfg.trust_radius if kind == "learned" else math.inf,
                solver=base_cfg.solver if kind == "learned" else solver_config(solver, maxiter, 0.0),
            )
            fi = flown_idx if objective == "flown_path" else None
            refs, sol, wall, sc = plan_and_score(wlist, cfg, fi, x0s, penalty, system, policy, waypoints, widx)
            sc["within_limits"] = within(refs)
            sc["iterations"] = np.asarray(sol.iterations, float)
            sc["converged"] = np.asarray(sol.converged, float)
            if kind == "learned":
                dom = [
                    bool(
                        penalty.domain_report(
                            jax.tree_util.tree_map(lambda a, i=i: a[i], x0s),
                            jnp.asarray(refs[i], jnp.float32),
                        ).in_domain
                    )
                    for i in range(sets)
                ]
                sc["in_domain"] = np.asarray(dom, float)
                sc["predicted"] = np.asarray(sol.after.penalty, float)
            res[label] = sc
            timing[label] = wall / sets
            if float(rho) == float(default_rho) and label in (
                "exact_bound",
                "dynamics_aware",
                "flown_path_exact",
                "flown_path",
            ):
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
        out["rho"][float(rho)] = {
            "per_trajectory": {k: {m: np.asarray(v).tolist() for m, v in d.items()} for k, d in res.items()},
            "solve_time_per_window_s": timing,
        }
    return out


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


def summary(per_traj: dict) -> dict:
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
