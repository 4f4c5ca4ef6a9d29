"""Old (shipped) vs candidate learned penalty: fidelity and planning with the TRUE closed-loop cost.

    .venv/bin/python results/penalty/candidate/evaluate_candidate.py se3|px4 [--sets 20]

Fidelity: Spearman / R^2 of log g at rho = 10 on the old held-out set (data/penalty/, drawn like
the shipped training set) and on the candidate's held-out set (wide null-space + exact-line
families added), per family. Planning: held-out Lissajous sets (evaluate_cmd's seed 20261213, +1
for px4), rho = 10, hard waypoints, 50 L-BFGS iterations: min jerk, exact bound (no trust region),
dynamics-aware with the old penalty (trust 0.5) and the candidate (trust 0.5, 2, 5, inf); the
flown-path objective (exact, old, candidate). Every plan is scored by closed-loop rollouts.
"""
import argparse, dataclasses, json, math, sys, time
from pathlib import Path
import numpy as np
import jax, jax.numpy as jnp

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO))
from groundstation import penalty_io as pio
from groundstation import evaluate_cmd as ev
from planner import dataset as dsm, dynamics_aware as da, lissajous as liss, training as tr
from planner.solvers import SolverConfig

HERE = Path(__file__).resolve().parent
ap = argparse.ArgumentParser()
ap.add_argument("policy", choices=("se3", "px4"))
ap.add_argument("--sets", type=int, default=20)
ap.add_argument("--seed", type=int, default=ev.DEFAULT_SEED)
ap.add_argument("--radii", type=float, nargs="+", default=[0.5, 2.0, 5.0, math.inf])
ap.add_argument("--candidate", default=None, help="candidate checkpoint stem")
ap.add_argument("--tag", default="", help="suffix of the output file eval_POLICY{tag}.json")
ap.add_argument("--skip-fidelity", action="store_true")
args = ap.parse_args()
RHO = 10.0
pname, vname = ev.POLICIES[args.policy]
stem = pio.checkpoint_stem("quadrotor", pname, vname)
system, policy, params = dsm.make_system_policy("quadrotor", pname, vname)
old = pio.load_penalty(pio.shipped_path("quadrotor", pname, vname), system="quadrotor", policy=policy, vehicle=params)
cand_stem = Path(args.candidate) if args.candidate else HERE / stem
cand = pio.load_penalty(cand_stem, system="quadrotor", policy=policy, vehicle=params)
out = {"policy": args.policy, "candidate": str(cand_stem), "rho": RHO}

def fid(p, ds, mask=None):
    lp = tr.predict_log_g(p, ds, [RHO])[RHO]
    lt = np.log(ds.g(RHO))
    m = np.ones_like(lt, bool) if mask is None else mask
    return {"spearman": tr.spearman(lp[m], lt[m]), "r2": tr.r2(lp[m], lt[m]), "n": int(m.sum())}

if not args.skip_fidelity:
    t = time.perf_counter()
    old_test = pio.load_dataset(REPO / "data/penalty" / f"{stem}_seed1001_n2000.npz")
    new_test = [pio.load_dataset(f) for f in sorted((HERE / "data").glob(f"{stem}_seed1001_*wide*.npz"))][0]
    fam = new_test.family["family"]
    F = {}
    for name, p in (("old", old), ("candidate", cand)):
        F[name] = {"old_test": fid(p, old_test), "new_test_all": fid(p, new_test)}
        for code, fname in enumerate(dsm.FAMILIES):
            F[name][f"new_test_{fname}"] = fid(p, new_test, fam == code)
    out["fidelity"] = F
    print(json.dumps(F, indent=1)); print("fidelity s", time.perf_counter() - t, flush=True)

key = jax.random.PRNGKey(args.seed + (0 if args.policy == "se3" else 1))
S = args.sets
waypoints = liss.sample_waypoints(key, S)
wlist = [liss.lissajous_waypoints(a) for a in np.asarray(liss.sample_amplitudes(key, S))]
x0 = system.hover_state()
x0s = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (S,) + a.shape), x0)
base = da.DynamicsAwareConfig(rho=RHO, solver=SolverConfig(maxiter=50))
widx = da.build_window(wlist[0], base).waypoint_idx
mj, _ = ev._baseline_refs(waypoints, 0.01, 300)
res = {}
def score(label, refs, sol=None, wall=None):
    sc = ev._scores(system, policy, x0s, refs, waypoints, widx)
    g = RHO * sc["E"] + sc["U"]
    res[label] = {"g_true": g.tolist(), "flown_waypoint_rms_m": sc["flown_waypoint_rms_m"].tolist(),
                  "waypoint_rms_m": sc["waypoint_rms_m"].tolist()}
    if sol is not None:
        res[label]["predicted_ratio"] = (np.asarray(sol.after.penalty) / np.asarray(sol.before.penalty)).tolist()
        res[label]["solve_s_per_window"] = wall / S
    print(label, "g/mj", round(float(np.mean(g / np.asarray(res["min_jerk"]["g_true"]))), 3) if "min_jerk" in res else "",
          "flownRMS", round(float(np.sqrt(np.mean(sc["flown_waypoint_rms_m"] ** 2))), 4), flush=True)
score("min_jerk", mj)
runs = [("exact_bound", "tracking", "exact", None, math.inf)]
runs += [("old_r0.5", "tracking", "learned", old, 0.5)]
runs += [(f"cand_r{r:g}", "tracking", "learned", cand, r) for r in args.radii]
runs += [("flown_exact", "flown_path", "exact", None, math.inf), ("flown_old_r0.5", "flown_path", "learned", old, 0.5)]
runs += [(f"flown_cand_r{r:g}", "flown_path", "learned", cand, r) for r in (0.5, 2.0)]
for label, objective, kind, pen, radius in runs:
    t = time.perf_counter()
    cfg = dataclasses.replace(base, objective=objective, penalty=kind, trust_radius=radius)
    fi = da.learned_flown_indices(pen if pen is not None else cand) if objective == "flown_path" else None
    wins = da.stack_windows([da.build_window(w, cfg, flown_idx=fi) for w in wlist])
    refs, sol, wall = ev._solve_batch(wins, x0s, cfg, pen, system, policy)
    score(label, refs, sol, wall)
    print("  ", label, "wall", round(time.perf_counter() - t, 1), flush=True)
g_mj = np.asarray(res["min_jerk"]["g_true"]); g_ex = np.asarray(res["exact_bound"]["g_true"])
summ = {}
for k, v in res.items():
    g = np.asarray(v["g_true"])
    summ[k] = {"g_over_minjerk_mean_ratio": float(np.mean(g / g_mj)), "g_mean_over_minjerk_mean": float(g.mean() / g_mj.mean()),
               "share_of_exact_reduction": float((g_mj.mean() - g.mean()) / (g_mj.mean() - g_ex.mean())),
               "flown_waypoint_rms_m": float(np.sqrt(np.mean(np.square(v["flown_waypoint_rms_m"])))),
               "flown_rms_over_minjerk": float(np.sqrt(np.mean(np.square(v["flown_waypoint_rms_m"]))) /
                                               np.sqrt(np.mean(np.square(res["min_jerk"]["flown_waypoint_rms_m"])))),
               "predicted_ratio_mean": float(np.mean(v["predicted_ratio"])) if "predicted_ratio" in v else None}
out["planning"] = {"sets": S, "seed": args.seed + (0 if args.policy == "se3" else 1), "summary": summ, "per_trajectory": res}
(HERE / f"eval_{args.policy}{args.tag}.json").write_text(json.dumps(out, indent=1))
for k, v in summ.items():
    print(f"{k:18s} g/mj {v['g_over_minjerk_mean_ratio']:.3f}  mean/mean {v['g_mean_over_minjerk_mean']:.3f}  share {v['share_of_exact_reduction']:.2f}  flownRMS {v['flown_waypoint_rms_m']:.4f} ({v['flown_rms_over_minjerk']:.2f}x)  pred {v['predicted_ratio_mean']}")
