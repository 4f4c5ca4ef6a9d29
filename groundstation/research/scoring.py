"""Plan-and-score, shared by ``groundstation evaluate`` and ``groundstation trust``: the quadrotor
policies of the research commands, the held-out Lissajous draws, the planning configuration a
mission solves with, and the closed-loop scores of a batch of references.

Every score is from closed-loop rollouts of the planner's own model (planner.rollout), never from
the network: E (summed squared position and yaw error), U (summed input cost), the waypoint error
of the reference sum_tau |r_tau - w_tau|^2 and the RMS waypoint distances of the reference and of
the flown path. Nothing here imports JAX at module level (the CLI builds its parsers from these
constants).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from groundstation.storage.paths import REPO_ROOT

#: planner.solvers.SolverConfig().maxiter, what a mission's windows are solved with (a test checks
#: they agree; the CLI's parsers do not import JAX)
MISSION_MAXITER = 100
#: planner.solvers.PLANNING_SOLVER's progress rule, what a mission's windows also stop on: P
#: iterations that gain at most rtol of the objective (rtol 0: off, the gradient rule and the cap only)
MISSION_PROGRESS_WINDOW = 10
MISSION_PROGRESS_RTOL = 3e-4
#: one planning window: N steps of dt (planner.lissajous: 5 waypoints over 3 s)
WINDOW_STEPS = 300
DT = 0.01


@dataclasses.dataclass(frozen=True)
class QuadrotorPolicy:
    """A quadrotor tracking policy of the research commands.

    ``name`` is how the mission YAML, ``train`` and every research command line spell it; ``vehicle``
    the preset it flies (the checkpoint stem of groundstation.storage.penalty_io is
    ``quadrotor_{name}_{vehicle}``); ``key`` labels its results (results/quadrotor.json,
    results/README.md, the figure names); ``seed_offset`` separates its held-out draws from the
    other policy's.
    """

    name: str
    vehicle: str
    key: str
    seed_offset: int


POLICIES = {
    p.name: p
    for p in (QuadrotorPolicy("se3", "hummingbird", "se3", 0), QuadrotorPolicy("px4_cascade", "px4_sih", "px4", 1))
}


def policy_on(name: str, vehicle: str | None = None) -> QuadrotorPolicy:
    """The policy ``name`` on its own vehicle, or on the preset ``vehicle``."""
    return POLICIES[name] if vehicle is None else dataclasses.replace(POLICIES[name], vehicle=vehicle)


def policy_by_key(key: str) -> QuadrotorPolicy:
    """The policy whose results are labelled ``key``."""
    return next(p for p in POLICIES.values() if p.key == key)


def repo_path(path) -> str:
    """``path`` relative to the repository when it lies inside it, else as given: the results
    files name no machine's folders."""
    try:
        return Path(path).resolve().relative_to(REPO_ROOT).as_posix()
    except ValueError:
        return str(path)


def load_penalty(
    system_obj,
    policy_obj,
    params,
    pname: str,
    vname: str,
    folder: str | None,
    allow_missing: bool,
    log: Callable[[str], None],
):
    """The learned penalty of (``pname``, ``vname``) from ``folder`` (default the shipped one):
    (penalty or None when missing and ``allow_missing``, the checkpoint stem as results name it)."""
    from groundstation.storage import penalty_io as pio

    stem = (
        (Path(folder) / pio.checkpoint_stem("quadrotor", pname, vname))
        if folder
        else pio.shipped_path("quadrotor", pname, vname)
    )
    try:
        p = pio.load_penalty(stem, system="quadrotor", policy=policy_obj, vehicle=params)
        log(f"  penalty {stem} ({p.meta.mode}, rhos {p.meta.rho_range}, dataset seed {p.meta.dataset_seed})")
        return p, repo_path(stem)
    except pio.CheckpointError as e:
        if allow_missing:
            log(f"  no learned penalty: {e}")
            return None, repo_path(stem)
        raise


def solver_config(solver: str = "lbfgs", maxiter: int = MISSION_MAXITER, progress_rtol: float = MISSION_PROGRESS_RTOL):
    """planner.solvers.PLANNING_SOLVER with another solver, cap or progress threshold (0: no
    progress rule)."""
    from planner.solvers import PLANNING_SOLVER

    on = float(progress_rtol) > 0
    return dataclasses.replace(
        PLANNING_SOLVER,
        name=solver,
        maxiter=int(maxiter),
        progress_window=MISSION_PROGRESS_WINDOW if on else 0,
        progress_rtol=float(progress_rtol) if on else 0.0,
    )


def planning_config(
    limits,
    *,
    solver: str = "lbfgs",
    maxiter: int = MISSION_MAXITER,
    progress_rtol: float = MISSION_PROGRESS_RTOL,
    limit_weight: float | None = None,
    **kw,
):
    """The DynamicsAwareConfig of the evaluation and of ``trust``: ``limits`` in the objective, as a
    mission plans (``limit_weight`` None: the planner's default weight; 0 drops the term), solved
    as :func:`solver_config` says."""
    from planner import dynamics_aware as da

    cfg = da.DynamicsAwareConfig(solver=solver_config(solver, maxiter, progress_rtol), limits=limits, **kw)
    return cfg if limit_weight is None else dataclasses.replace(cfg, limit_weight=float(limit_weight))


def vehicle_config(
    pname: str,
    params,
    solver: str,
    maxiter: int,
    limit_weight: float | None,
    progress_rtol: float = MISSION_PROGRESS_RTOL,
    **kw,
):
    """planning_config with the vehicle's limits (groundstation.flight.planning.vehicle_limits)."""
    from groundstation.flight.planning import vehicle_limits

    return planning_config(
        vehicle_limits(pname, params),
        solver=solver,
        maxiter=maxiter,
        progress_rtol=progress_rtol,
        limit_weight=limit_weight,
        **kw,
    )


def draw_sets(system, seed: int, sets: int, cfg):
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


def baseline_refs(waypoints, dt: float, N: int):
    """(B, N+1, 14) minimum-jerk and piecewise-linear references of a batch of waypoint sets."""
    import jax

    from planner import polynomials as poly

    mj = jax.jit(jax.vmap(lambda w: poly.sample(poly.min_jerk(w), dt, N).r))(waypoints)
    pl = jax.jit(jax.vmap(lambda w: poly.sample(poly.piecewise_linear(w), dt, N).r))(waypoints)
    return np.asarray(mj), np.asarray(pl)


def scores(system, policy, x0s, refs, waypoints, widx) -> dict:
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
        "E": np.asarray(ro.E, float),
        "U": np.asarray(ro.U, float),
        "waypoint_error": wp_err,
        "waypoint_rms_m": np.sqrt(np.mean(np.sum((ref_w[..., :3] - wp) ** 2, -1), -1)),
        "flown_waypoint_rms_m": np.sqrt(np.mean(np.sum((p - wp) ** 2, -1), -1)),
        "flown_xs": np.asarray(ro.xs.p),
    }


def plan_and_score(wlist, cfg, flown_idx, x0s, penalty, system, policy, waypoints, widx):
    """Solve every window under ``cfg`` as one batch and score the references by closed-loop
    rollouts: (references, solver output, wall time, scores)."""
    from planner import dynamics_aware as da

    wins = da.stack_windows([da.build_window(w, cfg, flown_idx=flown_idx) for w in wlist])
    refs, sol, wall = _solve_batch(wins, x0s, cfg, penalty, system, policy)
    return refs, sol, wall, scores(system, policy, x0s, refs, waypoints, widx)


def _solve_batch(windows, x0s, cfg, penalty, system, policy):
    """One batched solve: (host references (B, N+1, 14), solver output, wall time)."""
    from planner import dynamics_aware as da

    t0 = time.perf_counter()
    out = da.solve_batch(windows, x0s, cfg, penalty=penalty, system=system, policy=policy)
    wall = time.perf_counter() - t0
    refs = np.stack(
        [
            da.host_reference(
                windows._replace(c_p64=windows.c_p64[i]),
                da.host_coefficients(
                    windows._replace(c_p64=windows.c_p64[i]), (np.asarray(out.xi[0][i]), np.asarray(out.xi[1][i]))
                ),
            )
            for i in range(windows.c_p64.shape[0])
        ]
    )
    return refs, out, wall


def feasible(refs, limits) -> np.ndarray:
    """(B,) bool: every sample of each reference (B, N+1, 14) within ``limits`` (no geofence;
    all True without limits)."""
    from planner.feasibility import within_limits

    refs = np.asarray(refs, np.float64)
    if limits is None:
        return np.ones(refs.shape[0], bool)
    return np.asarray([within_limits(r, limits) for r in refs])
