"""The report says which error it shows: the estimate's against the reference, and, where the flight
folder has the ground truth, the truth's. Checked on a real PX4 v1.16 SITL flight
(../shared/px4-flights/full_flight: the ground station's MCAP and PX4's ULog with SIH's truth),
against the estimate-minus-truth computed straight from the ULog, which needs neither the
ground station's log nor its clock alignment."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from groundstation.postflight import analysis, flight_log, ground_truth, report
from groundstation.postflight.px4_ulog import read_px4_ulog

REPO = Path(__file__).resolve().parents[1]
FULL_FLIGHT = REPO.parent / "shared" / "px4-flights" / "full_flight"


@pytest.fixture(scope="module")
def analysed(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ff") / "full_flight"
    shutil.copytree(FULL_FLIGHT, folder)
    log = flight_log.load_flight(folder)
    return folder, analysis.analyze(log, analysis.AnalysisOptions(rollout=False, penalty=False))


def test_truth_from_the_px4_ulog_agrees_with_the_ulog_itself(analysed):
    folder, a = analysed
    tr = a.truth
    assert tr["available"] and tr["source"].startswith("PX4 ULog")
    fl = tr["in_flight"]
    # Straight from the ULog: EKF2's estimate minus SIH's truth over the same span of the flight.
    u = read_px4_ulog(folder / "px4.ulg")
    t0, t1 = a.flight["t0"], a.flight["t1"]
    # The flight under the plan on the vehicle's clock: the vehicle's own stamps on the ODOMETRY
    # received then (no TIMESYNC fit involved).
    log = flight_log.load_flight(folder)
    od = log.odometry
    t1 = min(t1, float(log.setpoints.t[-1]))  # compared while setpoints were sent (not in AUTO.LAND)
    tv0, tv1 = (float(od.t_vehicle[np.argmin(np.abs(od.t_rx - x))]) for x in (t0, t1))
    t = np.arange(tv0, tv1, 0.02)
    e = u.estimate.at(t) - u.truth.at(t)
    rms_ulog = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
    assert 0.1 < fl["estimate_error"]["rms_m"] < 1.5
    assert fl["estimate_error"]["rms_m"] == pytest.approx(rms_ulog, abs=0.03)
    # SIH's local frame has another origin than EKF2's: taken raw, the truth would sit 0.6 m off
    # the estimate on the ground; in EKF2's frame the estimate is within tenths of a metre.
    from pyulog import ULog

    raw = ULog(str(folder / "px4.ulg"), ["vehicle_local_position", "vehicle_local_position_groundtruth"])
    lp = raw.get_dataset("vehicle_local_position").data
    gt = raw.get_dataset("vehicle_local_position_groundtruth").data
    ta = u.first_arming() * 1e6
    raw_gap = np.linalg.norm(
        [np.interp(ta, lp["timestamp"], lp[k]) - np.interp(ta, gt["timestamp"], gt[k]) for k in ("x", "y", "z")]
    )
    assert raw_gap > 0.4
    assert tr["on_ground_before"]["estimate_error"]["rms_m"] < 0.25
    # The vehicle as flown is not where its estimate said: the two tracking errors differ.
    te, tt = fl["tracking_estimate_vs_reference"], fl["tracking_truth_vs_reference"]
    assert abs(tt["rms_m"] - te["rms_m"]) > 0.1
    assert te["rms_m"] == pytest.approx(a.flight["rms_position_m"], rel=0.05)


def test_report_names_the_error_it_shows(analysed, tmp_path):
    folder, a = analysed
    md = report.report_markdown(a, [])
    assert "## Estimate and ground truth" in md and "truth - reference (flown)" in md
    # the cost of the true path beside the estimate's, overall and per window
    assert f"| g of the true path (ground truth: {a.truth['source']}; 2 windows) |" in md
    assert "| g true path |" in md
    # Without a truth file the report says so, and why.
    bare = tmp_path / "bare"
    bare.mkdir()
    truth, why = ground_truth.load_truth(bare)
    assert truth is None and "no px4.ulg or vehicle_truth.csv" in why
    (bare / "vehicle_truth.csv").write_text("time,x\n1,2\n")
    truth, why = ground_truth.load_truth(bare)
    assert truth is None and "not a truth log" in why


def test_each_window_has_the_cost_of_its_true_path(analysed):
    """g of the true path per window (the report's 'g true path'), against the same cost computed
    on PX4's own clock by groundstation.research.identify (the setpoints held step by step, SIH's
    truth and attitude straight from the ULog): two routes through the logs, one figure."""
    from groundstation.research import identify

    folder, a = analysed
    ws, _ = identify.load_windows(folder)
    by_name = {w.name: w for w in ws}
    used = [w for w in a.windows if w.usable]
    assert used and all(w.g_truth is not None for w in used)
    for w in used:
        iw = by_name[w.name]
        E_id = identify._E(iw.p_true, iw.yaw_true, iw.r)
        assert w.E_truth == pytest.approx(E_id, rel=0.08), w.name
        # the true path is further from the reference than the estimate says (EKF2's error)
        assert w.E_truth > w.E
        assert w.g_truth == pytest.approx(a.rho * w.E_truth + (w.U or 0.0))
    o = a.overall
    assert o["g_truth"] == pytest.approx(sum(w.g_truth for w in used)) and o["truth_windows"] == len(used)


def test_flight_dataset_is_labelled_with_the_truth(tmp_path, analysed):
    import json

    from groundstation.research import flight_data

    folder, a = analysed
    meta = flight_data.build_dataset([folder], tmp_path / "t.npz")
    z = np.load(tmp_path / "t.npz")
    used = [w for w in a.windows if w.usable]
    np.testing.assert_allclose(z["E"], [w.E_truth for w in used], rtol=1e-5)
    assert meta["sources"][0]["labels"] == ["truth"] * len(used)
    flight_data.build_dataset([folder], tmp_path / "e.npz", label="estimate")
    z = np.load(tmp_path / "e.npz")
    np.testing.assert_allclose(z["E"], [w.E for w in used], rtol=1e-5)
    assert json.loads(str(z["meta_json"]))["sources"][0]["labels"] == ["estimate"] * len(used)
