"""`groundstation evaluate` end to end on a tiny problem: the real planners, the shipped penalty,
true closed-loop scoring, and the files the issue names (results JSON, README with the targets,
figures)."""

from __future__ import annotations

import json

from groundstation import cli
from groundstation.exit_codes import ExitCode
from groundstation.research import evaluate as ev
from groundstation.research import scoring
from groundstation.research.evaluate import command

KEYS = {"J", "g_true", "E", "U", "waypoint_rms_m", "flown_waypoint_rms_m"}


def test_evaluate_writes_results_json_readme_and_figures(tmp_path):
    out = tmp_path / "res"
    rc = cli.main(
        [
            "evaluate",
            "--out",
            str(out),
            "--sets",
            "2",
            "--rhos",
            "10",
            "--policies",
            "se3",
            "--replan-windows",
            "2",
            "--skip-unicycle",
            "--maxiter",
            "10",
        ]
    )
    assert rc == ExitCode.OK
    q = json.loads((out / "quadrotor.json").read_text())
    assert q["default_rho"] == 10.0
    row = q["se3"]["10"]
    assert set(row) >= set(ev.PLANNERS)
    for planner in ev.PLANNERS:
        assert set(row[planner]) >= KEYS
        assert row[planner]["J"] >= row[planner]["g_true"] - 1e-9  # J = waypoint error + g_true
    # g_true = rho E + U, from rollouts; the exact bound improves on its own warm start
    for planner in ev.PLANNERS:
        r = row[planner]
        assert abs(r["g_true"] - (10.0 * r["E"] + r["U"])) <= 1e-6 * max(1.0, r["g_true"])
    assert row["exact_bound"]["g_true"] < row["min_jerk"]["g_true"]
    # hard waypoints: the dynamics-aware reference passes through them
    assert row["dynamics_aware"]["waypoint_rms_m"] < 1e-4
    text = (out / "README.md").read_text()
    assert "Targets (issue 4)" in text and "Trust radius R" in text and "## Reproduce" in text
    assert any(p.suffix == ".png" for p in (out / "figures").iterdir())
    # every plan's limits are reported; the replanning experiment flies the learned windows as
    # they are and as the model check lets them through
    assert "within limits" in text and "learned windows kept by the check" in text
    full = json.loads((out / "evaluation_full.json").read_text())
    rp = full["replan"]["se3"]
    assert len(rp["model_check_kept"]) == 2 and len(rp["in_domain"]) == 2
    assert set(rp["g_true"]) == {"min_jerk", "dynamics_aware", "dynamics_aware_checked"}
    summary = full["quadrotor"]["se3"]["summary"]["10.0"]
    assert all(0.0 <= summary[p]["within_limits_fraction"] <= 1.0 for p in ev.PLANNERS)
    assert "replan_se3.png" in {p.name for p in (out / "figures").iterdir()}


def test_evaluate_refuses_the_checkpoints_own_seed(tmp_path, capsys):
    from groundstation.storage import penalty_io as pio

    meta = pio.load_shipped("quadrotor", "se3", "hummingbird").meta
    rc = cli.main(
        [
            "evaluate",
            "--out",
            str(tmp_path),
            "--sets",
            "2",
            "--rhos",
            "10",
            "--policies",
            "se3",
            "--skip-replan",
            "--skip-unicycle",
            "--seed",
            str(meta.dataset_seed),
        ]
    )
    assert rc == ExitCode.USAGE
    assert "seed" in capsys.readouterr().err


def test_trust_measures_each_radius_by_true_cost_and_writes_the_choice(tmp_path):
    """`groundstation trust` on a copy of the shipped SE(3) checkpoint: the chosen radius is the
    measured best among the flyable ones, and it is what the planner then uses."""
    import math

    from groundstation.research import trust as tc
    from groundstation.storage import penalty_io as pio
    from planner import dynamics_aware as da

    stem = tmp_path / "ck"
    pio.save_penalty(pio.load_shipped("quadrotor", "se3", "hummingbird"), stem)
    report = tmp_path / "trust.json"
    rc = cli.main(
        [
            "trust",
            "--policy",
            "se3",
            "--checkpoint",
            str(stem),
            "--sets",
            "2",
            "--radii",
            "0.25",
            "1",
            "--maxiter",
            "8",
            "--report",
            str(report),
        ]
    )
    res = json.loads(report.read_text())
    if rc == ExitCode.INFEASIBLE:  # a legitimate outcome, and then nothing is written
        assert pio.load_penalty(stem).meta.trust_radius == 0.0
        return
    assert rc == ExitCode.OK
    for objective in ("tracking", "flown_path"):
        f, feas = res["figures"][objective], res["feasible_fraction"][objective]
        eligible = [k for k in ("0.25", "1") if feas[k] >= min(res["min_feasible"], feas["min_jerk"])]
        best = min(eligible, key=lambda k: f[k])
        assert res["chosen"][objective] == float(best) and f[best] < f["min_jerk"]
    meta = pio.load_penalty(stem).meta
    assert meta.trust_radius == res["chosen"]["tracking"]
    assert meta.flown_trust_radius == res["chosen"]["flown_path"]
    assert dict(meta.trust_selection)["seed"] == tc.DEFAULT_SEED
    assert da.trust_radius_for(da.DynamicsAwareConfig(), meta) == meta.trust_radius
    assert not math.isnan(meta.trust_radius)


def test_trust_refuses_bad_arguments(capsys):
    assert cli.main(["trust", "--policy", "se3", "--sets", "1"]) == ExitCode.USAGE
    assert cli.main(["trust", "--policy", "se3", "--limit-weight", "-1"]) == ExitCode.USAGE
    assert cli.main(["trust", "--policy", "se3", "--checkpoint", "/nonexistent/ck"]) == ExitCode.BAD_FILE
    err = capsys.readouterr().err
    assert "groundstation trust:" in err
    assert cli.main(["evaluate", "--limit-weight", "-1", "--skip-unicycle", "--skip-replan"]) == ExitCode.USAGE
    assert "--limit-weight" in capsys.readouterr().err


def test_evaluation_and_trust_solve_with_the_missions_iteration_cap():
    import argparse

    from groundstation.research import trust as tc
    from planner import dynamics_aware as da

    assert scoring.MISSION_MAXITER == da.DynamicsAwareConfig().solver.maxiter
    solver = da.DynamicsAwareConfig().solver
    assert (scoring.MISSION_PROGRESS_WINDOW, scoring.MISSION_PROGRESS_RTOL) == (
        solver.progress_window,
        solver.progress_rtol,
    )
    assert scoring.solver_config() == solver
    assert not scoring.solver_config(progress_rtol=0.0).progress
    p = argparse.ArgumentParser()
    command.add_evaluate_arguments(p)
    assert p.parse_args([]).maxiter == scoring.MISSION_MAXITER
    assert p.parse_args([]).progress_rtol == scoring.MISSION_PROGRESS_RTOL
    assert (
        tc.add_trust_arguments(argparse.ArgumentParser()).parse_args(["--policy", "se3"]).maxiter
        == scoring.MISSION_MAXITER
    )


def test_results_readme_has_a_real_px4_section():
    from groundstation.research.evaluate.report import real_px4_section

    assert "make px4-results" in "\n".join(real_px4_section(None))
    t = {
        "position_rms_m_median": 0.053,
        "position_rms_m_max": 0.105,
        "yaw_rms_deg_median": 1.0,
        "yaw_rms_deg_max": 2.9,
        "lag_s_median": -0.02,
        "g_ratio_median": 0.92,
        "position_within_5cm": 0.45,
        "yaw_within_3deg": 1.0,
        "g_within_20pct": 0.97,
    }
    e = {"median_abs_log_ratio": 2.0, "median_ratio": 0.13, "spearman": 0.25}
    rp = {
        "generated_utc": "2026-12-24 09:00 UTC",
        "fit_flights": 12,
        "held_out_flights": 16,
        "held_out": {"identified": {"seen": t, "blind": t}},
        "paired": {
            "dynamics_aware": {
                "pairs": 12,
                "g_ratio": {"mean": 0.81, "ci95": 0.15},
                "g_ratio_of_means": 0.76,
                "waypoint_rms_ratio": {"mean": 0.89, "ci95": 0.09},
            },
            "s28: dynamics_aware": {
                "pairs": 12,
                "g_ratio": {"mean": 1.005, "ci95": 0.1},
                "g_ratio_of_means": 0.99,
                "waypoint_rms_ratio": {"mean": 1.0, "ci95": 0.055},
                "g_ideal_ratio": {"mean": 0.852, "ci95": 0.056},
                "g_ideal_share_min_jerk": 0.0264,
                "floor_ratio": {"mean": 0.981, "ci95": 0.1},
            },
        },
        "correction": {"g_hat": e, "level_only": e, "corrected": e},
    }
    md = "\n".join(real_px4_section(rp))
    assert "## Real PX4" in md and "| identified | seen | 0.053 (0.105) |" in md
    assert "| dynamics_aware | 12 | 0.810 ± 0.150 | 0.760 |" in md and "| corrected | 2.000 |" in md
    # the split of the true g into the plan's own part and EKF2's, where the campaign has it
    assert (
        "| s28: dynamics_aware | 12 | 1.005 ± 0.100 | 0.990 | 1.000 ± 0.055 | 0.852 ± 0.056 | 2.6 % | 0.981 ± 0.100 |"
        in md
    )
