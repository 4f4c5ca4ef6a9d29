"""groundstation.postflight.analysis and groundstation.postflight.review on real flights.

One rehearsal per module (module-scoped fixture): ``python -m groundstation rehearse`` flies a one-
window mission against sim_link (a separate process, loopback UDP, ephemeral ports) with sim_link's
sensor noise off and no added link latency; the window starts after a 4 s hover so that PX4's take-
off ramp is over. Its analysis must reproduce, within 5 %, the tracking cost of a direct
planner.rollout of the same reference with the same vehicle and policy from the x_0 logged at the
window start. The rest runs on the same folder or on synthetic real-file flights
(tests/test_logdata.py's Recorder-written flights).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

import pytest
import yaml
from rehearsing import rehearse as _rehearse
from test_logdata import simulate, synthetic_flight, window_truth

from groundstation.exit_codes import ExitCode
from groundstation.postflight import analysis, flight_log, plots, report, review

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _mission_file(tmp: Path) -> Path:
    raw = yaml.safe_load((REPO / "flight_configs" / "default.yaml").read_text())
    raw["name"] = "analysis_rehearsal"
    raw["trajectory"]["lissajous"]["windows"] = 1
    raw["trajectory"]["planner"] = "min_jerk"  # its counterfactual is itself (model gain 1)
    raw["timing"].update(hover_before_s=4.0, hover_after_s=1.0)
    # The machine is shared: generous watchdogs keep a slow host from aborting the flight (the
    # watchdogs have their own tests); the analysis is what is tested here.
    raw["safety"].update(odometry_max_age_s=5.0, heartbeat_timeout_s=10.0)
    raw["logging"]["root"] = str(tmp / "logs")
    path = tmp / "analysis_rehearsal.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


# The comparison with the model holds for a rehearsal that flew the plan as planned. A starved host
# breaks that by itself when sim_link's clock falls behind the ground station's (which plays the plan
# on its own clock, as with a slow PX4): the vehicle flies another reference (a starved CI run
# measured 24-74 % against 0.3 % here). Late sends do not: each setpoint is the plan at its send
# time, and the vehicle holds the last one until the next. With emulated hypervisor steal (a
# SCHED_FIFO burst of 9 ms every ~16 ms on each core) 262 of 1990 deadlines were skipped, the longest
# gap was 27 ms, and the discrepancy was 1.6 % against 1.2 % on the same host without it. Only the
# comparison needs such a flight: it is flown again, at most ATTEMPTS times, when the first is not.
ATTEMPTS = 3
MIN_CLOCK_RATE = 0.97  # the vehicle's slowest 5 s against the ground station's clock
MAX_GAP_MS = 50.0  # the longest hold of one setpoint in flight (5 periods)


def _clean(folder: Path, a: dict) -> str | None:
    """Why the rehearsal in folder (analysis a) did not fly the plan as planned (None: it did)."""
    s = json.loads((folder / "summary.json").read_text())
    clock = (s.get("vehicle_clock") or {}).get("min_rate")
    if clock is None or clock < MIN_CLOCK_RATE:
        return f"vehicle clock at {clock} x the ground station's (< {MIN_CLOCK_RATE})"
    gap = ((a.get("setpoint_timing") or {}).get("in_flight") or {}).get("longest_gap_ms")
    if gap is None or gap > MAX_GAP_MS:
        return f"a setpoint held for {gap} ms (> {MAX_GAP_MS})"
    return None


def _rehearse_model_flight(mission: Path) -> Path:
    # No sensor noise and a perfect estimate (no EKF2 heading realignment): the vehicle flies the
    # planner's model from the state the log shows, which is what the rollout assumes.
    return _rehearse(mission, "--sim-arg=--no-noise", "--sim-arg=--estimator=perfect")


def _args(fn, *argv):
    p = argparse.ArgumentParser()
    fn(p)
    return p.parse_args(list(argv))


def _analyse(folder: Path) -> dict:
    code = report.run_analyze(_args(report.add_analyze_arguments, str(folder), "--quiet"))
    assert code == 0
    return json.loads((folder / report.JSON_NAME).read_text())


@pytest.fixture(scope="module")
def mission_file(tmp_path_factory) -> Path:
    return _mission_file(tmp_path_factory.mktemp("rehearsal"))


@pytest.fixture(scope="module")
def rehearsal(mission_file) -> Path:
    return _rehearse_model_flight(mission_file)


@pytest.fixture(scope="module")
def analysed(rehearsal):
    return rehearsal, _analyse(rehearsal)


@pytest.fixture(scope="module")
def clean_analysed(analysed, mission_file):
    """The module's rehearsal if it flew the plan as planned, else the first re-flight that did."""
    folder, a = analysed
    why = []
    for attempt in range(ATTEMPTS):
        if attempt:
            folder = _rehearse_model_flight(mission_file)
            a = _analyse(folder)
        reason = _clean(folder, a)
        if reason is None:
            return folder, a
        why.append(reason)
    raise AssertionError(f"no clean rehearsal in {ATTEMPTS} attempts (the host starved them): {why}")


def test_rehearsal_analysis_matches_a_direct_rollout_within_5_percent(clean_analysed):
    folder, a = clean_analysed
    assert a["time_alignment"]["aligned"] is True
    (w,) = a["windows"]
    assert w["usable"], w["reason"]
    assert w["U_samples"] > 0 and w["U"] is not None and not w["g_is_rho_E_only"]
    assert w["g"] == pytest.approx(a["rho"] * w["E"] + w["U"])
    # the rollout is planner.rollout of the same 100 Hz reference from the logged x_0
    assert w["rollout_g"] is not None
    rel = abs(w["g"] - w["rollout_g"]) / w["rollout_g"]
    print(
        f"\nrehearsal (noise, latency and estimate error off): measured g {w['g']:.4g}, rollout g {w['rollout_g']:.4g}, "
        f"discrepancy {rel * 100:.2f} %"
    )
    assert rel < 0.05
    assert abs(w["E"] - w["rollout_E"]) / w["rollout_E"] < 0.05
    # the counterfactual (minimum jerk through the window's logged waypoints, from the same x_0, in
    # mission coordinates) of a minimum-jerk flight is the flown reference itself: the same cost
    assert w["min_jerk_rollout_g"] == pytest.approx(w["rollout_g"], rel=0.01)
    assert a["overall"]["model_gain"] == pytest.approx(1.0, abs=0.01)
    assert a["rollout"]["min_jerk_counterfactuals"] == 1
    # a lagging vehicle: PX4's cascade on the draggy SIH trails the reference
    assert 0.0 < w["lag_s"] < 0.5


def test_report_plots_and_json_are_written(analysed):
    folder, a = analysed
    md = (folder / report.REPORT_NAME).read_text()
    assert "| mission[0] | yes |" in md and "## Time alignment" in md and "## Setpoint timing" in md
    for name in (plots.PLOT_XYZ, plots.PLOT_ERROR, plots.PLOT_COST, plots.PLOT_TIMING):
        assert (folder / name).stat().st_size > 10_000, name
        assert f"]({name})" in md
        assert (folder / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    st = a["setpoint_timing"]
    assert st["count"] > 500 and st["rate_hz_nominal"] == 100
    assert st["period_deviation"]["p99_ms"] is not None
    assert [p["phase"] for p in a["phases"]] == ["takeoff", "mission", "land"]
    assert a["thrust_model"]["MPC_THR_HOVER_source"].startswith("PARAM_VALUE")
    assert a["flight"]["rms_position_m"] > 0
    assert a["saturation"]["tilt_at_limit_s"] == 0.0


def test_a_checkpoint_that_cannot_be_loaded_is_reported_not_fatal(rehearsal, tmp_path):
    folder = tmp_path / rehearsal.name
    shutil.copytree(rehearsal, folder)
    (folder / "checkpoint.json").write_text(json.dumps({"path": str(tmp_path / "nowhere" / "ck")}))
    a = analysis.analyze(flight_log.load_flight(folder), analysis.AnalysisOptions(rollout=False))
    assert a.penalty["available"] is False and "not found" in a.penalty["reason"]
    assert any("learned penalty not evaluated" in n for n in a.notes)
    assert all(w.g_hat is None for w in a.windows)


def test_missing_or_corrupt_flight_files_exit_8(rehearsal, tmp_path, capsys):
    assert report.run_analyze(_args(report.add_analyze_arguments, str(tmp_path / "none"))) == 8
    assert "no such flight folder" in capsys.readouterr().err
    bad = tmp_path / "bad"
    shutil.copytree(rehearsal, bad)
    (bad / "flight.mcap").write_bytes(b"\x00" * 4096)
    assert report.run_analyze(_args(report.add_analyze_arguments, str(bad))) == 8
    assert "not an MCAP file" in capsys.readouterr().err
    (bad / "flight.mcap").unlink()
    assert report.run_analyze(_args(report.add_analyze_arguments, str(bad))) == 8
    assert "no flight.mcap" in capsys.readouterr().err


def test_review_without_a_display_says_what_to_run(analysed, capsys):
    folder, _ = analysed
    args = _args(review.add_review_arguments, str(folder))
    assert review.run_review(args, env={}) == ExitCode.USAGE
    out = capsys.readouterr()
    assert "analysis: g =" in out.out
    assert "no display" in out.err and f"rerun {folder.name}/flight.rrd" in out.err
    assert review.run_review(_args(review.add_review_arguments, str(folder), "--print-command"), env={}) == 0
    assert capsys.readouterr().out.strip().endswith(f"{folder / 'flight.rrd'}")


def test_review_refuses_a_missing_or_damaged_recording(rehearsal, tmp_path, capsys):
    folder = tmp_path / "f"
    shutil.copytree(rehearsal, folder)
    rrd = folder / "flight.rrd"
    rrd.write_bytes(b"RRF2" + os.urandom(2048))
    assert review.run_review(_args(review.add_review_arguments, str(folder)), env={}) == 8
    assert "damaged" in capsys.readouterr().err
    rrd.unlink()
    assert review.run_review(_args(review.add_review_arguments, str(folder)), env={}) == 8
    assert "no flight.rrd" in capsys.readouterr().err


def test_model_rollout_of_a_synthetic_se3_flight_matches_its_truth(tmp_path):
    """The stateless SE(3) loop re-rolled from the logged x_0 is the flight itself (up to the
    thrust state, which the log only shows as the command)."""
    truth = simulate("se3")
    folder = synthetic_flight(tmp_path, truth)
    a = analysis.analyze(flight_log.load_flight(folder))
    assert a.rollout["windows"] == 2
    for w in a.windows:
        E, U, _ = window_truth(truth, w.name)
        assert w.rollout_E == pytest.approx(E, rel=0.02)
        assert w.E == pytest.approx(E, rel=0.01)


# --------------------------------------------------------------------------------------------
# Flights side by side (groundstation compare)
# --------------------------------------------------------------------------------------------


def test_compare_two_rehearsals_shows_each_flights_own_analysis(analysed, tmp_path, capsys):
    from groundstation.cli import main
    from groundstation.postflight import compare

    first, first_json = analysed
    # a second flight of the same mission, with sim_link's sensor noise on (another flight)
    second = _rehearse(_mission_file(tmp_path))
    second_json = json.loads((second / report.JSON_NAME).read_text())
    dest = tmp_path / "cmp"
    capsys.readouterr()
    assert main(["compare", str(first), str(second), "--out", str(dest)]) == 0
    result = json.loads((dest / "compare.json").read_text())
    for f, own in zip(result["flights"], (first_json, second_json)):
        for w in own["windows"]:
            got = f["windows"][w["name"]]
            for key in ("g", "E", "U", "rms_position_m"):
                assert got[key] == pytest.approx(w[key], rel=1e-9), (w["name"], key)
        assert f["overall"]["g"] == pytest.approx(own["overall"]["g"], rel=1e-9)
    g0, g1 = first_json["overall"]["g"], second_json["overall"]["g"]
    assert result["flights"][1]["overall"]["g_ratio"] == pytest.approx(g1 / g0)
    assert result["flights"][0]["overall"]["g_ratio"] == pytest.approx(1.0)
    table = (dest / "compare.md").read_text()
    assert f"{g0:.2f}" in table and f"{g1:.2f}" in table
    assert (dest / "compare.png").stat().st_size > 10_000
    from groundstation.recording import rrd_file

    rows = rrd_file.rrd_rows(dest / "compare.rrd")
    assert any(e.startswith("/flights/0_") for e in rows) and any(e.startswith("/error/1_") for e in rows)

    # a flight of another mission is refused, with the first difference named
    other = synthetic_flight(tmp_path / "other", simulate("px4_cascade"))
    assert main(["compare", str(first), str(other), "--out", str(tmp_path / "no")]) == ExitCode.USAGE
    err = capsys.readouterr().err
    assert "is not a flight of" in err and "--allow-different-missions" in err
    assert not (tmp_path / "no").exists()
    assert compare.mission_difference(flight_log.load_flight(first), flight_log.load_flight(second)) is None


def test_the_min_jerk_counterfactual_goes_through_the_windows_waypoints_at_rest_at_its_ends():
    import numpy as np

    wps = tuple(
        {"t": 2.0 + t, "x": x, "y": y, "z": z, "yaw": yaw}
        for t, x, y, z, yaw in [
            (0.0, 0, 0, 0, 0),
            (0.75, 0.3, 0.2, 0.1, 0.2),
            (1.5, 0.6, 0.0, -0.1, 0.0),
            (3.0, 0, 0, 0, 0),
        ]
    )
    r = analysis.min_jerk_reference(wps, 300, 0.01)
    assert r.shape == (301, 14)
    for w in wps:
        n = round((w["t"] - 2.0) / 0.01)
        np.testing.assert_allclose(r[n, [0, 1, 2, 12]], [w["x"], w["y"], w["z"], w["yaw"]], atol=1e-9)
    np.testing.assert_allclose(r[[0, -1], 3:9], 0.0, atol=1e-9)  # at rest: v and a (the jerk is free)
    np.testing.assert_allclose(r[[0, -1], 13], 0.0, atol=1e-9)
