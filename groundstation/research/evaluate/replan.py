"""The long-horizon replanning experiment: a mission of Lissajous windows of N = 300 steps spliced
by planner.replan, flown by one continuous closed loop and scored by g_true = rho E + U.

Three references of the same waypoints: the minimum-jerk chain (anchored windows, which chain
into the minimum-jerk spline through every waypoint), every dynamics-aware window as solved (the
paper's method), and the windows planner.replan's model check lets through (what a mission flies).
"""

from __future__ import annotations

import concurrent.futures as cf
from collections.abc import Callable

import numpy as np

from groundstation.research.scoring import (
    DT,
    MISSION_PROGRESS_RTOL,
    WINDOW_STEPS,
    load_penalty,
    policy_on,
    vehicle_config,
)


def replan_experiment(
    name: str,
    *,
    windows: int,
    seed: int,
    rho: float,
    maxiter: int,
    solver: str,
    checkpoints: str | None,
    allow_missing: bool,
    log: Callable[[str], None],
    limit_weight: float | None = None,
    progress_rtol: float = MISSION_PROGRESS_RTOL,
    vehicle: str | None = None,
) -> dict:
    """A mission of ``windows`` Lissajous windows (the policy's vehicle, or the preset ``vehicle``): minimum jerk (anchored windows, which chain into
    the minimum-jerk spline through every waypoint) vs dynamics-aware replanning (learned penalty
    if available, else the exact bound); the closed loop flies the whole spliced reference with
    one continuous controller state."""
    import jax
    import jax.numpy as jnp

    from planner import dataset as dsm
    from planner import lissajous as liss
    from planner import replan as rp
    from planner.rollout import rollout_jit

    pol = policy_on(name, vehicle)
    pname, vname = pol.name, pol.vehicle
    system, policy, params = dsm.make_system_policy("quadrotor", pname, vname)
    penalty, _ = load_penalty(system, policy, params, pname, vname, checkpoints, allow_missing, lambda s: None)
    key = jax.random.PRNGKey(seed + 100 + pol.seed_offset)
    amps = liss.sample_amplitudes(key, windows)
    wins = liss.lissajous_windows(amps)
    kind = "learned" if penalty is not None else "exact"
    cfg = vehicle_config(pname, params, solver, maxiter, limit_weight, progress_rtol, penalty=kind, rho=rho)
    x0 = system.hover_state()
    out = {
        "seed": seed + 100 + pol.seed_offset,
        "windows": windows,
        "penalty": kind,
        "amplitudes": np.asarray(amps).tolist(),
    }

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
            mjp._futures[k] = _done(mjp.fallback(k))
            sols.append(mjp.result(k))
    n_total = windows * WINDOW_STEPS
    t = np.arange(n_total + 1) * DT
    ref_da = plan_da.evaluate(t)
    ref_mj = np.concatenate([sols[0].ref] + [s.ref[1:] for s in sols[1:]])
    res = {}
    runs = [("min_jerk", ref_mj), ("dynamics_aware", ref_da)]
    if plan_sc is not None:
        runs.append(("dynamics_aware_checked", plan_sc.evaluate(t)))
    for label, ref in runs:
        ro = rollout_jit(system, policy, x0, jnp.asarray(ref, jnp.float32))
        E, U = float(ro.E), float(ro.U)
        res[label] = {
            "E": E,
            "U": U,
            "g_true": rho * E + U,
            "flown": np.asarray(ro.xs.p).tolist(),
            "ref": ref[:, :3].tolist(),
        }
    out["planners"] = res
    out["solve_time_s"] = times
    out["in_domain"] = in_domain
    out["model_check_kept"] = kept
    out["window_starts"] = [float(s.t0) for s in plan_da.segments]
    waypoints = liss.concatenate_windows(wins)
    out["waypoints"] = np.asarray(waypoints.p).tolist()
    return out


def _done(value) -> cf.Future:
    """A future that already holds ``value``."""
    f = cf.Future()
    f.set_result(value)
    return f
