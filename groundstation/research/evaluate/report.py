"""The figures and results/README.md of the evaluation: the per-trajectory g_true ratios over
rho, an example plan and its flown path per policy, the replanning missions, and the document
with every table, the targets and the command line that reproduces it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from groundstation.research import identify
from groundstation.research.evaluate import EXTRA_PLANNERS, PLANNERS
from groundstation.research.scoring import DT, WINDOW_STEPS, QuadrotorPolicy, policy_by_key


def figures(quad: dict, replans: dict, out_dir: Path, default_rho: float) -> dict:
    """Draw the figures into ``out_dir``/figures: {figure key: file name} for the README."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = {}
    fdir = out_dir / "figures"
    fdir.mkdir(parents=True, exist_ok=True)
    for name, q in quad.items():
        rhos = sorted(q["rho"], key=float)
        pairs = [
            ("dynamics_aware", "min_jerk"),
            ("dynamics_aware", "polynomial"),
            ("exact_bound", "min_jerk"),
            ("exact_bound", "polynomial"),
        ]
        pairs = [p for p in pairs if p[0] in q["rho"][rhos[0]]["per_trajectory"]]
        fig, axes = plt.subplots(1, len(pairs), figsize=(4.2 * len(pairs), 3.6), squeeze=False)
        for ax, (a, b) in zip(axes[0], pairs):
            data = [
                np.asarray(q["rho"][r]["per_trajectory"][a]["g_true"])
                / np.asarray(q["rho"][r]["per_trajectory"][b]["g_true"])
                for r in rhos
            ]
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
            for label, color in (
                ("min_jerk", "C0"),
                ("polynomial", "C1"),
                ("dynamics_aware", "C2"),
                ("exact_bound", "C3"),
                ("flown_path_exact", "C4"),
            ):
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
            seg = da_ref[WINDOW_STEPS * k : WINDOW_STEPS * (k + 1) + 1]
            axes[0].plot(
                seg[:, 0], seg[:, 1], color="C2", lw=1.2, label="replanned windows (dynamics-aware)" if k == 0 else None
            )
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
        t = np.arange(da_ref.shape[0]) * DT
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


def targets(summary: dict, policy: QuadrotorPolicy, default_rho: float) -> list:
    """(target, measured, pass) rows of the evaluation's targets for ``policy``: J below minimum jerk's
    and half the polynomial's at every rho; at the default rho g_true <= 0.7 x minimum jerk's, the
    reference within 5 cm of the waypoints, the learned penalty reaching half the exact bound's
    reduction of g, and for the PX4 cascade the flown waypoint RMS <= 0.6 x minimum jerk's."""
    rows = []
    rk = {float(r): s for r, s in summary.items()}
    learned = all("dynamics_aware" in s for s in rk.values())
    da_key = "dynamics_aware" if learned else "exact_bound"
    for rho, s in sorted(rk.items()):
        rows.append(
            (
                f"rho={rho:g}: J({da_key}) < J(min_jerk)",
                f"{s[da_key]['J']:.4g} vs {s['min_jerk']['J']:.4g}",
                s[da_key]["J"] < s["min_jerk"]["J"],
            )
        )
        rows.append(
            (
                f"rho={rho:g}: J({da_key}) <= 0.5 J(polynomial)",
                f"ratio {s[da_key]['J'] / s['polynomial']['J']:.3f}",
                s[da_key]["J"] <= 0.5 * s["polynomial"]["J"],
            )
        )
    s = rk.get(float(default_rho))
    if s is not None:
        r = s[da_key]["g_true"] / s["min_jerk"]["g_true"]
        rows.append((f"default rho: g_true({da_key}) <= 0.7 g_true(min_jerk)", f"ratio {r:.3f}", r <= 0.7))
        rows.append(
            (
                f"default rho: reference waypoint RMS({da_key}) <= 5 cm",
                f"{100 * s[da_key]['waypoint_rms_m']:.2g} cm",
                s[da_key]["waypoint_rms_m"] <= 0.05,
            )
        )
        if learned:
            red_l = s["min_jerk"]["g_true"] - s["dynamics_aware"]["g_true"]
            red_e = s["min_jerk"]["g_true"] - s["exact_bound"]["g_true"]
            frac = red_l / red_e if red_e > 0 else float("nan")
            rows.append(
                (
                    "default rho: learned reaches >= 1/2 of the exact bound's reduction of g",
                    f"{frac:.2f} of it",
                    frac >= 0.5,
                )
            )
        if policy.name == "px4_cascade":
            r = s[da_key]["flown_waypoint_rms_m"] / s["min_jerk"]["flown_waypoint_rms_m"]
            rows.append((f"PX4: flown waypoint RMS({da_key}) <= 0.6 x min_jerk's", f"ratio {r:.3f}", r <= 0.6))
            for fk in ("flown_path", "flown_path_exact"):
                if fk in s:
                    r = s[fk]["flown_waypoint_rms_m"] / s["min_jerk"]["flown_waypoint_rms_m"]
                    rows.append((f"PX4: flown waypoint RMS({fk}) <= 0.6 x min_jerk's", f"ratio {r:.3f}", r <= 0.6))
    return rows


def _progress_words(doc: dict) -> str:
    """The learned planners' progress rule as the planners paragraph says it (older results files
    carry none: they were solved without it)."""
    r = float(doc.get("progress_rtol", 0.0))
    if r <= 0:
        return ""
    return f" or until {doc.get('progress_window', 10)} iterations gain at most {r:g} of the objective (the exact planners: the cap only)"


def readme(doc: dict, figs: dict, args_line: str) -> str:
    """results/README.md of the evaluation record ``doc``, its figures ``figs`` and the command line."""
    L = [
        "# Results: dynamics-aware planning, evaluated with the true closed-loop cost",
        "",
        f"Regenerated by `{args_line}` on {doc['generated_utc']} ({doc['machine']}). Do not edit by hand.",
        "",
        "Every number is from closed-loop rollouts of the planner's own model (planner.rollout), "
        "never from the network. g_true = rho E + U (planner.cost: E = summed squared position and "
        "yaw error over the 301 steps, U = summed (u - u_hover)^T D (u - u_hover), D = 1e-3 I); "
        "J = waypoint error of the reference (sum over the waypoint times of |r_tau - w_tau|^2, "
        "position and yaw) + g_true; waypoint RMS of the reference at the waypoint times and of the "
        "flown path (m). Means over the held-out sets; RMS columns are root-mean-square over sets.",
        "",
        "Planners: `min_jerk` (minimum-jerk quintic spline, C^4, at rest at both ends); "
        "`polynomial` (the paper's non-smooth baseline: piecewise linear with its own derivatives "
        "as feed-forward; not flyable); `dynamics_aware` (learned penalty g_hat, waypoints held "
        "as hard constraints by the null-space parametrisation, C^2, rest ends, optax L-BFGS "
        f"from minimum jerk, at most {doc['maxiter']} iterations{_progress_words(doc)}, trust region |xi_j| <= R "
        "around minimum jerk, R selected per checkpoint on validation sets by `groundstation trust` "
        "and listed per policy below); `exact_bound` (the same problem with the exact "
        "rollout cost differentiated through the rollout and no trust region: the upper bound); "
        "`flown_path` / `flown_path_exact` (beyond the paper: the flown path scored against the "
        "minimum-jerk path through the waypoints at the steps 0, 15, ..., 300, reference waypoints "
        "free to lead, start and final position held; learned flown-path head / exact rollout).",
        "",
        f"Default flight rho: **{doc['default_rho']:g}**. Seeds: held-out Lissajous sets "
        f"`PRNGKey(seed)` with seed {doc['seeds']} (per policy), replanning missions "
        f"{doc.get('replan_seeds', {})}; the checkpoints' own dataset/test seeds are listed per "
        "policy below and differ from these.",
        "",
    ]
    L.append("## Quadrotor")
    for name, q in doc["quadrotor"].items():
        p = policy_by_key(name)
        pol, veh = p.name, q.get("vehicle", p.vehicle)
        L += ["", f"### {name}: {pol} on {veh} ({q['sets']} held-out sets, seed {q['seed']})", ""]
        if q.get("penalty_meta"):
            m = q["penalty_meta"]
            L.append(
                f"Learned penalty `{q['penalty_checkpoint']}`: {m['mode']}, trained on "
                f"{m['dataset_size']} rollouts (dataset seed {m['dataset_seed']}, test seed {m['test_seed']})."
            )
            tr_ = q.get("trust_radius") or {}
            sel = q.get("trust_selection") or {}
            how = (
                f"selected by `groundstation trust` on {sel.get('sets')} validation sets, seed "
                f"{sel.get('seed')}, rho {sel.get('rho')}"
                if sel
                else "none selected for this checkpoint: planner.dynamics_aware.DEFAULT_TRUST_RADIUS"
            )
            L.append(
                f"Trust radius R: tracking {tr_.get('tracking', float('nan')):g}, flown path "
                f"{tr_.get('flown_path', float('nan')):g} ({how})."
            )
        else:
            L.append(
                "No learned penalty checkpoint was available: the learned planners are missing "
                "from this run and the targets are checked on the exact bound."
            )
        lt = q.get("limit_term") or {}
        if lt:
            L.append(
                f"Vehicle limits in the objective (dynamics-aware, exact bound and flown-path planners "
                f"alike): weight {lt['weight']:g}, margin {lt['margin']:g}, limits {lt['limits']}. "
                "'within limits' is the share of plans whose every sample respects every limit "
                "(planner.feasibility.within_limits, the full limits, no margin)."
            )
        L += [
            "",
            "| rho | planner | J | g_true | E | U | ref. waypoint RMS [cm] | flown waypoint RMS [cm] | within limits | iters | in domain |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for rho, s in sorted(q["summary"].items(), key=lambda kv: float(kv[0])):
            for planner in PLANNERS + EXTRA_PLANNERS:
                if planner not in s:
                    continue
                r = s[planner]
                it = f"{r['iterations_mean']:.0f}" if "iterations_mean" in r else "-"
                dom = f"{100 * r['in_domain_fraction']:.0f} %" if "in_domain_fraction" in r else "-"
                wl = f"{100 * r['within_limits_fraction']:.0f} %" if "within_limits_fraction" in r else "-"
                L.append(
                    f"| {float(rho):g} | {planner} | {r['J']:.4g} | {r['g_true']:.4g} | {r['E']:.4g} | "
                    f"{r['U']:.4g} | {100 * r['waypoint_rms_m']:.2f} | {100 * r['flown_waypoint_rms_m']:.2f} | {wl} | {it} | {dom} |"
                )
        L += [
            "",
            "Median per-trajectory ratio of g_true (dynamics-aware or exact bound / baseline):",
            "",
            "| rho | " + " | ".join(q["ratio_columns"]) + " |",
            "|---" * (len(q["ratio_columns"]) + 1) + "|",
        ]
        for rho, row in sorted(q["ratios"].items(), key=lambda kv: float(kv[0])):
            L.append(f"| {float(rho):g} | " + " | ".join(f"{row[c]:.3f}" for c in q["ratio_columns"]) + " |")
        L += [
            "",
            "Solve time per window in the batched evaluation (s, the batch's wall time / sets; "
            "bench/plan.py has single-window timings): "
            + ", ".join(f"{k} {v:.3f}" for k, v in q["solve_time_default_rho"].items()),
            "",
        ]
        L += ["Targets (issue 4):", "", "| target | measured | met |", "|---|---|---|"]
        for t, m, ok in q["targets"]:
            L.append(f"| {t} | {m} | {'yes' if ok else '**no**'} |")
        for key in (f"ratios_{name}", f"example_{name}"):
            if key in figs:
                L += ["", f"![{key}](figures/{figs[key]})"]
    if doc.get("replan"):
        L += [
            "",
            "## Long-horizon replanning",
            "",
            "Windows of N = 300 steps spliced by planner.replan: each window starts exactly where "
            "the previous reference ends (p, v, a), its end velocity and acceleration anchored to "
            "the minimum-jerk spline through all waypoints; the predicted vehicle state (a rollout "
            "of the planner's model along the previous window) enters only as the penalty's x_0. "
            "The closed loop then flies the whole spliced reference with one continuous controller.",
            "",
            "`dynamics_aware` flies every learned window (the paper's method); `checked` is what a "
            "mission flies: planner.replan's model check replaces a learned window by minimum jerk "
            "(same boundary conditions) when the planner's own closed loop from the predicted x_0 "
            "finds it worse (objective or limit excess).",
            "",
            "| policy | windows | penalty | windows in the penalty's domain | g_true min_jerk | g_true dynamics_aware | ratio | learned windows kept by the check | g_true checked | ratio | solve time per window [s] |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, r in doc["replan"].items():
            a, b = r["planners"]["min_jerk"]["g_true"], r["planners"]["dynamics_aware"]["g_true"]
            dom = r.get("in_domain") or []
            dom_s = f"{sum(dom)} of {len(dom)}" if dom else "-"
            kept = r.get("model_check_kept") or []
            chk = r["planners"].get("dynamics_aware_checked")
            chk_s = (
                f"{sum(kept)} of {len(kept)} | {chk['g_true']:.4g} | {chk['g_true'] / a:.3f}" if chk else "- | - | -"
            )
            L.append(
                f"| {name} | {r['windows']} | {r['penalty']} | {dom_s} | {a:.4g} | {b:.4g} | {b / a:.3f} | "
                f"{chk_s} | {np.median(r['solve_time_s']):.3f} (first, with compilation, {r['solve_time_s'][0]:.2f}) |"
            )
        for name in doc["replan"]:
            if f"replan_{name}" in figs:
                L += ["", f"![replan_{name}](figures/{figs[f'replan_{name}']})"]
    if doc.get("unicycle"):
        u = doc["unicycle"]
        L += ["", "## Unicycle", "", u.get("description", ""), ""]
        if "table" in u:
            L += [
                "| penalty | rho | mean g_true ratio (dynamics-aware / polynomial) | median | n |",
                "|---|---|---|---|---|",
            ]
            for row in u["table"]:
                L.append(
                    f"| {row.get('penalty', 'exact')} | {row['rho']:g} | {row['mean']:.3f} | "
                    f"{row['median']:.3f} | {row['n']} |"
                )
        if "timing" in u:
            t = u["timing"]
            parts = [
                f"{k}-penalty PGD {t[f'pgd_{k}_mean_s']:.3f} +/- {t[f'pgd_{k}_std_s']:.3f} s"
                for k in u.get("penalties", ())
                if f"pgd_{k}_mean_s" in t
            ]
            L += [
                "",
                f"Solve times on the same {t['n']} problems (rho {t['rho']:g}): "
                + ", ".join(parts)
                + f", iLQR {t['ilqr_mean_s']:.3f} +/- {t['ilqr_std_s']:.3f} s (paper: 6.9 +/- 0.7 s vs "
                "11.4 +/- 0.5 s).",
            ]
        if "figure" in u:
            L += ["", f"![unicycle](figures/{u['figure']})"]
    L += real_px4_section(doc.get("real_px4"))
    L += ["", "## Reproduce", "", "```", args_line, "```", ""]
    return "\n".join(L)


def real_px4_section(rp: dict | None) -> list[str]:
    """The "Real PX4" section: the headline figures of results/px4_sitl/real_px4.json (written by
    ``make px4-results`` from PX4 SITL flights, which CI cannot fly), or a line saying there are none."""
    L = ["", "## Real PX4", ""]
    if not rp:
        return L + [
            "No real-PX4 figures beside this evaluation (OUT/px4_sitl/real_px4.json: `make px4-results` writes "
            "them into results/px4_sitl/)."
        ]
    L += [
        f"From PX4 v1.16 SITL (SIH) flights, `make px4-results` of {rp['generated_utc']} "
        f"({rp['fit_flights']} flights fitted on, {rp['held_out_flights']} held out); every table in "
        "[results/px4_sitl/real_px4.md](px4_sitl/real_px4.md). The true cost is of SIH's true path (its ULog).",
        "",
        "Emulation against SIH's truth on held-out flights (medians over windows; seen: the controller sees the "
        "logged estimate's error, blind: the truth):",
        "",
    ]
    L += identify.held_out_table(rp["held_out"])
    if rp.get("paired"):
        L += [
            "",
            "Paired flights (the same seeded waypoints; ratio per seed to minimum jerk, mean ± 95 % t interval):",
            "",
            "| campaign: arm | pairs | true g ratio | ratio of mean true g | flown waypoint RMS ratio | "
            "plan's own g ratio (perfect estimate) | plan's share of min jerk's true g | floor |",
            "|---|---:|---:|---:|---:|---:|---:|---:|",
        ]

        def ci(r, k):
            return f"{r[k]['mean']:.3f} ± {r[k]['ci95']:.3f}" if k in r else "-"

        for arm, r in rp["paired"].items():
            share = f"{100 * r['g_ideal_share_min_jerk']:.1f} %" if "g_ideal_share_min_jerk" in r else "-"
            L.append(
                f"| {arm} | {r['pairs']} | {ci(r, 'g_ratio')} | {r['g_ratio_of_means']:.3f} | {ci(r, 'waypoint_rms_ratio')} | "
                f"{ci(r, 'g_ideal_ratio')} | {share} | {ci(r, 'floor_ratio')} |"
            )
        L += [
            "",
            "The plan's own g: the flight's setpoints flown by PX4's closed loop (the identified emulation) "
            "with a perfect estimate from a perfect start; the rest of the true g is EKF2's error. Floor: the "
            "ratio had the plan been tracked perfectly (real_px4.md).",
        ]
    c = rp.get("correction")
    if c:
        L += [
            "",
            "The shipped penalty's prediction of the true g on held-out flights, before and after the correction by flights:",
            "",
            "| prediction | median abs log(pred / true) | median pred / true | Spearman |",
            "|---|---:|---:|---:|",
        ]
        for k, name in (("g_hat", "network alone"), ("level_only", "level only"), ("corrected", "corrected")):
            e = c[k]
            L.append(f"| {name} | {e['median_abs_log_ratio']:.3f} | {e['median_ratio']:.3f} | {e['spearman']:.3f} |")
    return L


def strip(doc: dict) -> dict:
    """The full record without the bulky example paths."""
    d = dict(doc)
    d["quadrotor"] = {k: {kk: vv for kk, vv in q.items() if kk != "example"} for k, q in doc["quadrotor"].items()}
    d["replan"] = {
        k: {kk: vv for kk, vv in r.items() if kk != "planners"}
        | {"g_true": {p: r["planners"][p]["g_true"] for p in r["planners"]}}
        for k, r in doc["replan"].items()
    }
    return d
