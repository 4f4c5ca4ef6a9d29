"""The unicycle experiment: the paper's unicycle reference problem (eq. uni-ref) by projected
gradient, its relative tracking cost over rho against the polynomial reference (true closed-loop
cost), and its solve times against iLQR on the constrained problem (eq. uni-ocp).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from groundstation.research.scoring import repo_path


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
    res = minimise(
        lambda r: raw(r) / f0,
        r0,
        SolverConfig(name="pgd", maxiter=maxiter, tol=1e-4),
        projection=lambda x, hp: jnp.clip(x, hp[0], hp[1]),
        hyperparams_proj=(lo, hi),
    )
    return _uni_ref(res.x, dt), res.iterations


def unicycle_experiment(
    *,
    problems: int,
    seed: int,
    out_dir: Path,
    log: Callable[[str], None],
    checkpoints,
    maxiter: int,
    allow_missing: bool,
    rhos=(0.1, 1.0, 10.0, 100.0),
) -> dict:
    """Relative tracking cost (dynamics-aware / polynomial, true closed-loop cost) over rho on
    held-out tasks with one or two waypoints, and solve times of the learned-penalty PGD vs iLQR
    (planner.unicycle.easy_reference) on the same problems."""
    import jax
    import matplotlib

    from groundstation.storage import penalty_io as pio
    from planner import unicycle as uni
    from planner.rollout import rollout_jit

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    system, policy = uni.Unicycle(), uni.UnicyclePolicy()
    penalty = None
    from planner.penalty import describe_policy, describe_vehicle

    pname, vname = describe_policy(policy)[0], describe_vehicle(system)[0]
    stem = (
        (Path(checkpoints) / pio.checkpoint_stem("unicycle", pname, vname))
        if checkpoints
        else pio.shipped_path("unicycle", pname, vname)
    )
    try:
        penalty = pio.load_penalty(stem, system="unicycle", policy=policy, vehicle=system)
        rhos = (
            tuple(r for r in rhos if penalty.meta.rho_range[0] <= r <= penalty.meta.rho_range[1])
            if penalty.meta.mode == "rho_free"
            else tuple(penalty.meta.rhos)
        )
    except pio.CheckpointError as e:
        if not allow_missing:
            raise
        log(f"  no learned unicycle penalty ({e}); PGD uses the exact closed-loop cost")
    # The exact closed-loop cost always (the attainable result of the method); the learned penalty
    # beside it when a checkpoint is there (what the paper times against iLQR).
    kinds = ["exact"] + (["learned"] if penalty is not None else [])
    n_box = min(problems, 50)
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    tasks = [
        uni.sample_tasks(k, (n_box + 1) // 2 if i == 0 else n_box // 2, n_waypoints=i + 1)
        for i, k in enumerate((k1, k2))
    ]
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
                solve = jax.jit(
                    jax.vmap(
                        lambda t, rho=rho, pen_k=pen_k: unicycle_problem(
                            t, rho=rho, penalty=pen_k, system=system, policy=policy, maxiter=maxiter
                        )[0]
                    )
                )
                E, U = costs(tk, solve(tk))
                rs.append((rho * E + U) / (rho * E0 + U0))
            r = np.concatenate(rs)
            ratios[kind][rho] = r
            table.append(
                {
                    "penalty": kind,
                    "rho": float(rho),
                    "mean": float(np.mean(r)),
                    "median": float(np.median(r)),
                    "n": int(r.size),
                }
            )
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
    pgd = {
        kind: jax.jit(
            lambda t, p_=(penalty if kind == "learned" else None): unicycle_problem(
                t, rho=rho_t, penalty=p_, system=system, policy=policy, maxiter=maxiter
            )[0]
        )
        for kind in kinds
    }
    for f in list(pgd.values()) + [ilqr]:
        jax.block_until_ready(f(one(0)))
    times = {k: [] for k in kinds + ["ilqr"]}
    for i in range(problems):
        for k in kinds + ["ilqr"]:
            f = ilqr if k == "ilqr" else pgd[k]
            t0 = time.perf_counter()
            jax.block_until_ready(f(one(i)))
            times[k].append(time.perf_counter() - t0)
    timing = {
        "n": problems,
        "rho": rho_t,
        "ilqr_mean_s": float(np.mean(times["ilqr"])),
        "ilqr_std_s": float(np.std(times["ilqr"])),
    }
    for k in kinds:
        timing[f"pgd_{k}_mean_s"] = float(np.mean(times[k]))
        timing[f"pgd_{k}_std_s"] = float(np.std(times[k]))
    log(
        "  unicycle timing: "
        + ", ".join(f"{k} PGD {timing[f'pgd_{k}_mean_s']:.3f} s" for k in kinds)
        + f", iLQR {timing['ilqr_mean_s']:.3f} s"
    )
    desc = (
        f"{n_box} held-out tasks (half with one waypoint, half with two; planner.unicycle.sample_tasks, "
        f"seed {seed}); dynamics-aware = projected gradient (jaxopt, <= {maxiter} iterations) over the "
        f"reference states with the start and goal held, with the exact closed-loop cost"
        + (" and with the learned penalty" if penalty is not None else " (no learned unicycle checkpoint)")
        + "; polynomial = the minimum-jerk polynomial reference through start, waypoints and goal. Ratios "
        f"of the true closed-loop cost. Timing: {problems} one-waypoint tasks (seed {seed + 1}), each "
        "solved alone after one compilation, PGD vs iLQR on the constrained problem eq. uni-ocp "
        "(planner.unicycle.easy_reference)."
    )
    return {
        "penalties": kinds,
        "penalty_checkpoint": repo_path(stem) if penalty is not None else None,
        "seed": seed,
        "table": table,
        "timing": timing,
        "figure": "unicycle_ratios.png",
        "description": desc,
        "ratios": {kind: {f"{r:g}": v.tolist() for r, v in ratios[kind].items()} for kind in kinds},
    }
