"""Dynamics-aware missions end to end: every window planned offline with the shipped learned
penalty (groundstation.flight.planning), refusals of a checkpoint that does not fit or a plan outside
the penalty's training domain, and one rehearsal (ground station and sim_link as separate
processes over loopback UDP) whose windows are re-solved in flight from the measured odometry
and spliced into the streamed plan (groundstation.flight.live_plan), or kept with a logged reason."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from groundstation.flight import live_plan as rpl
from groundstation.flight import planning as mp
from groundstation.flight.mission_config import load_mission
from planner.plan import Plan, PlanSegment, plan_min_jerk
from planner.polynomials import PiecewisePoly

REPO = Path(__file__).resolve().parents[1]
LONG = REPO / "flight_configs" / "long_figure.yaml"
PX4_CHECKPOINT = REPO / "planner" / "checkpoints" / "quadrotor_px4_cascade_px4_sih"


def _mission_file(tmp_path: Path, name: str = "m", **edits) -> Path:
    """long_figure.yaml (dynamics-aware, shipped PX4 penalty) with a few keys changed;
    ``edits`` maps a dotted key path to its new value."""
    raw = yaml.safe_load(LONG.read_text())
    raw["name"] = name
    for key, value in edits.items():
        node = raw
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    raw.setdefault("logging", {})["root"] = str(tmp_path / "logs")
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def _two_windows(tmp_path: Path, name: str = "two_windows", **edits) -> Path:
    return _mission_file(tmp_path, name, **{"trajectory.lissajous.windows": 2, **edits})


# ---------------------------------------------------------------------------------------------
# Offline
# ---------------------------------------------------------------------------------------------
def test_every_window_is_planned_offline_and_the_plan_is_c2_at_every_join(tmp_path):
    m = load_mission(_two_windows(tmp_path))
    assert m.trajectory.planner == "dynamics_aware" and m.penalty.shipped
    said: list[str] = []
    plan, report = mp.plan_mission(m, progress=said.append)
    assert plan.names == ("takeoff", "mission[0]", "mission[1]", "land")
    # a line per window as it is solved (what fly, rehearse and plan print), with its own figures
    assert len(said) == 3 and said[0].startswith("planning 2 window(s)")
    for k, line in enumerate(said[1:]):
        d = plan.segment(f"mission[{k}]").diagnostics
        assert line.startswith(f"planning mission[{k}] ({k + 1}/2): {d.iterations} iterations"), line
    # the windows were shaped with the mission's limits in the objective (the check still decides)
    assert mp.dynamics_aware_setup(m).config.limits == mp.mission_limits(m)
    # each window was optimised with the learned penalty, inside its training domain, and then
    # checked by the planner's model: the learned window flies only if it is no worse than
    # minimum jerk (objective and limits), as the diagnostics line says
    kept = []
    for seg in plan.mission_segments:
        d = seg.diagnostics
        assert d.iterations > 0 and d.penalty_in_domain is True and d.solve_time_s > 0
        assert seg.method == d.method and "model check" in d.note
        learned, mj = (
            float(x) for x in re.search(r"objective (\S+) \(learned\) vs (\S+) \(minimum jerk\)", d.note).groups()
        )
        if seg.method == "dynamics_aware":
            assert d.note.endswith(": kept") and learned <= mj
            assert math.isfinite(d.objective.penalty)
            kept.append(seg.name)
        else:
            assert seg.method == "min_jerk" and d.note.endswith("replaced by minimum jerk")
            assert d.objective.penalty is None
    lines = mp.plan_diagnostics_lines(plan)
    assert len(lines) == 2 and all("iterations" in s and "in domain yes" in s and "model check" in s for s in lines)
    # feasible, and continuous in p, v, a at every join (the feasibility report's joins) ...
    assert report.ok, report.first_violation()
    assert report.joins == ()
    for name in plan.names:
        jumps = rpl.join_jumps(plan, name)
        assert max(jumps.values()) < 1e-9, (name, jumps)
    # ... including the window splice, which is NOT at rest (the windows meet in motion), so the
    # continuity there is the boundary conditions' doing, not a stop
    t_splice = plan.segment("mission[1]").t0
    assert np.linalg.norm(plan.setpoint(t_splice)[3:6]) > 0.05
    # the reference passes every waypoint and is not simply minimum jerk
    windows = mp.mission_windows(m)
    shift = plan.segment("mission[0]").t0
    mj = plan_min_jerk(windows)
    for k, w in enumerate(windows):
        r = plan.evaluate(np.asarray(w.t) + shift)
        np.testing.assert_allclose(r[:, 0:3], np.asarray(w.p), atol=1e-6)
        if f"mission[{k}]" in kept:
            t = np.linspace(w.t[0], w.t[-1], 61)
            assert np.max(np.abs(plan.evaluate(t + shift)[:, 0:3] - mj.evaluate(t)[:, 0:3])) > 1e-3


def test_a_checkpoint_for_another_policy_is_refused_in_one_line(tmp_path, capsys):
    from groundstation.cli import main

    # the PX4-cascade checkpoint named by path for a mission flown by the SE(3) controller
    path = _two_windows(tmp_path, "se3", **{"vehicle.policy": "se3", "penalty.checkpoint": str(PX4_CHECKPOINT)})
    m = load_mission(path)
    with pytest.raises(mp.PenaltyMismatchRefused) as ei:
        mp.plan_mission(m)
    msg = str(ei.value)
    assert "\n" not in msg and "policy" in msg and "px4_cascade" in msg and "se3" in msg
    assert ei.value.exit_code == 3
    # a rho the checkpoint was not trained for
    with pytest.raises(mp.PenaltyMismatchRefused, match="rho"):
        mp.plan_mission(load_mission(_two_windows(tmp_path, "rho7", **{"penalty.rho": 7.0})))
    # a missing file is a bad file (exit 8), not a mismatch
    with pytest.raises(mp.PenaltyFileError, match="not found"):
        mp.plan_mission(
            load_mission(_two_windows(tmp_path, "missing", **{"penalty.checkpoint": str(tmp_path / "nope")}))
        )
    # the CLI: exit 3 (the mission file names the wrong checkpoint), one line, no traceback
    capsys.readouterr()
    assert main(["plan", str(path)]) == 3
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err and "policy" in err


def test_a_plan_outside_the_penalty_training_domain_is_refused_with_the_reason(tmp_path):
    # a figure with a 100 deg yaw swing: the vehicle enters window 2 yawing faster than any
    # training start (the shipped PX4 penalty's starts reach |w0| ~ 1.5 rad/s)
    path = _mission_file(
        tmp_path,
        "brisk",
        **{"trajectory.lissajous.amplitudes": {"x_m": 0.35, "y_m": 0.3, "z_m": 0.2, "yaw_deg": 100.0}},
    )
    with pytest.raises(mp.PenaltyOutOfDomain) as ei:
        mp.plan_mission(load_mission(path))
    msg = str(ei.value)
    assert ei.value.exit_code == 4 and "\n" not in msg
    assert "mission[2]" in msg and "outside the training domain" in msg and "rate_offset" in msg
    assert "mission[0]" not in msg  # window 0 starts from hover: inside


# ---------------------------------------------------------------------------------------------
# In flight
# ---------------------------------------------------------------------------------------------
def _to_mission(r_local: np.ndarray, origin, heading: float) -> np.ndarray:
    """Local ENU references (n, 14) -> mission frame (the inverse of MissionFrame)."""
    c, s = math.cos(heading), math.sin(heading)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = r_local.copy()
    vec = r_local[:, :12].reshape(-1, 4, 3).copy()
    vec[:, 0] -= np.asarray(origin)
    out[:, :12] = (vec @ R).reshape(-1, 12)
    out[:, 12] = r_local[:, 12] - heading
    return out


@pytest.mark.slow
def test_rehearsal_replans_windows_in_flight_and_splices_them_or_says_why(tmp_path):
    # odometry bound loosened as in test_mission_e2e (a shared 2-core machine stalls sim_link);
    # shorter hovers keep the flight short
    path = _two_windows(
        tmp_path, **{"safety.odometry_max_age_s": 1.0, "timing.hover_before_s": 1.0, "timing.hover_after_s": 1.0}
    )
    out = subprocess.run(
        [sys.executable, "-m", "groundstation", "rehearse", str(path), "--log-root", str(tmp_path / "logs")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=240,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    text = out.stdout + out.stderr
    assert out.returncode == 0, text[-4000:]
    folder = Path(re.search(r"^log folder: (.+)$", out.stdout, re.M).group(1))
    # ground to ground: the vehicle armed, flew, and disarmed by landing
    stats = json.loads((folder / "vehicle_stats.json").read_text())
    ev = stats["arm_events"]
    assert ev and ev[0][1] is True and ev[-1][1] is False and ev[-1][2] == "landing"
    assert stats["failsafes"] == []
    check_replanning_log(folder, out.stdout)
    # the re-solves ran in the planning process, not in the ground station's (whose CPU the
    # summary splits by thread: the streamer's share is the streamer's)
    summary = json.loads((folder / "summary.json").read_text())
    cpu = summary["cpu"]
    assert cpu["planner_pid"] != cpu["pid"] and cpu["planner_process_pct"] > 0
    assert cpu["by_thread_pct"]["streamer"] > 0 and cpu["by_thread_pct"]["event_loop_and_link"] > 0
    assert re.search(r"in-flight replanning: planning process (\d+) \(nice 10\)", out.stdout).group(1) == str(
        cpu["planner_pid"]
    )


def check_replanning_log(folder: Path, stdout: str) -> None:
    """Each window has exactly one in-flight outcome (spliced, or kept with the reason), and a
    spliced window's recorded polynomial is what was streamed."""
    from groundstation.postflight import flight_log
    from groundstation.recording import mcap_file

    log = flight_log.load_flight(folder)
    outcomes = [e for e in log.events if e.message.startswith("replan mission[")]
    by_window = {}
    for e in outcomes:
        k = int(re.match(r"replan mission\[(\d+)\]", e.message).group(1))
        assert k not in by_window, f"two outcomes for window {k}"
        by_window[k] = e
    assert sorted(by_window) == [0, 1], [e.message for e in outcomes]
    for k, e in by_window.items():
        if e.data.get("spliced"):
            assert e.message.startswith(f"replan mission[{k}]: spliced")
            assert e.data["prediction_steps"] > 0 and e.data["in_domain"] is True
            assert max(e.data["jumps"].values()) < 1e-6
        else:  # never silent: the reason, and what happened instead
            assert e.message.endswith("kept the pre-planned window") and e.data["reason"], e.message
    assert "replan mission[0]" in stdout and "replan mission[1]" in stdout

    # every re-solved window is in the log as a window record; a spliced one is what was streamed
    recs = [m.data for m in mcap_file.read_messages(log.mcap_path, topics=[mcap_file.TOPIC_PLAN])]
    replanned = {
        r["name"]: r for r in recs if r.get("kind") == "window" and (r.get("diagnostics") or {}).get("replanned")
    }
    sp = log.setpoints
    r_mission = _to_mission(sp.r, log.frame.origin, log.frame.heading)
    n_checked = 0
    for k, e in by_window.items():
        if not e.data.get("spliced"):
            continue
        rec = replanned[f"mission[{k}]"]
        d = rec["diagnostics"]
        # the learned window, or minimum jerk where the model check turned it down (and said so)
        assert d["spliced"] is True and d["iterations"] > 0
        assert d["method"] == "dynamics_aware" or (d["method"] == "min_jerk" and "minimum jerk" in e.message)
        poly = PiecewisePoly(breaks=np.asarray(d["poly"]["breaks"]), coefficients=np.asarray(d["poly"]["coefficients"]))
        seg = PlanSegment(f"mission[{k}]", float(poly.breaks[0]), float(poly.breaks[-1]), poly, "dynamics_aware")
        window = Plan.from_segments([seg], rpl._DIAG)
        inside = (sp.t_plan > seg.t0 + 0.02) & (sp.t_plan < seg.t1 - 0.02)
        assert inside.sum() > 250  # ~300 setpoints at 100 Hz
        ref = window.evaluate(sp.t_plan[inside])
        np.testing.assert_allclose(r_mission[inside][:, 0:9], ref[:, 0:9], atol=1e-6)
        n_checked += 1
    # the setpoints streamed across each splice are continuous (no step at t_k)
    for k in (0, 1):
        t_k = float(min(r["t0"] for r in recs if r.get("name") == f"mission[{k}]"))
        near = np.abs(sp.t_plan - t_k) < 0.05
        steps = np.abs(np.diff(r_mission[near][:, 0:3], axis=0))
        assert steps.max() < 0.02
    assert n_checked == sum(bool(e.data.get("spliced")) for e in by_window.values())
