"""Identification of the PX4 emulation against SIH's ground truth (groundstation.research.identify).

On a real PX4 v1.16 SITL flight (../shared/px4-flights/full_flight: the ground station's MCAP and
PX4's ULog): the replay that sees what PX4's controller saw (the truth plus EKF2's logged error)
flies where SIH's vehicle flew far more closely than the one that sees the truth; and on the same
windows with a known vehicle put in place of the truth, the fit recovers that vehicle's yaw lag.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from groundstation import cli
from groundstation.research import identify
from planner.params import PX4_SIH, QuadParams

REPO = Path(__file__).resolve().parents[1]
FULL_FLIGHT = REPO.parent / "shared" / "px4-flights" / "full_flight"


@pytest.fixture(scope="module")
def windows():
    ws, notes = identify.load_windows(FULL_FLIGHT, warmup_s=0.5)
    return ws, notes


def test_the_windows_of_a_real_flight_are_on_px4s_clock(windows):
    ws, notes = windows
    assert [w.name for w in ws] == ["mission[0]", "mission[1]"], notes
    for w in ws:
        n = w.warmup + w.N + 1
        assert w.r.shape == (n, 14) and w.p_true.shape == (n, 3) and w.e_p.shape == (n, 3)
        assert np.isfinite(w.r).all() and np.isfinite(w.e_yaw).all()
        # the window starts 3 s apart on the ground's clock; PX4 SITL's clock runs slow (0.98-0.99)
        assert abs(np.linalg.det(w.R0) - 1) < 1e-6
        # the estimate's attitude error: a rotation whose heading is the heading error, and a
        # tilt error besides (PX4 levels the attitude it estimates: the seen replay needs it)
        E = w.e_R
        assert np.allclose(np.einsum("nji,njk->nik", E, E), np.eye(3), atol=1e-5)
        assert np.allclose(np.linalg.det(E), 1.0, atol=1e-5)
        yaw_E = np.arctan2(E[:, 1, 0] - E[:, 0, 1], E[:, 0, 0] + E[:, 1, 1])  # small tilts
        assert np.degrees(np.abs(identify.frames.wrap_pi(yaw_E - w.e_yaw))).max() < 1.0
        tilt = np.degrees(np.arccos(np.clip(E[:, 2, 2], -1, 1)))
        assert 0.01 < np.median(tilt) < 5.0
    dt_v = ws[1].t0_vehicle - ws[0].t0_vehicle
    assert 2.9 < dt_v < 3.0, dt_v
    # EKF2 is off SIH's truth by tenths of a metre in flight (the reason the blind replay misses)
    assert 0.05 < max(float(np.sqrt(np.mean(np.sum(w.e_p**2, 1)))) for w in ws) < 1.0


def test_seeing_the_estimates_error_explains_most_of_the_flight(windows):
    ws, _ = windows
    figs = identify.window_figures(ws, PX4_SIH)
    for f in figs:
        assert f["seen"]["position_rms_m"] < 0.5 * f["blind"]["position_rms_m"], f
        # the estimate's E (what the ground station logs) differs from the truth's
        assert f["E_truth"] != pytest.approx(f["E_estimate"], rel=0.05)
        assert f["g_truth"] == pytest.approx(f["seen"]["g"] / f["seen"]["g_ratio"])


def _synthetic(ws, qp_true):
    """The same windows with a known vehicle's seen replay in place of SIH's truth."""
    P, Y, _ = identify.replay(ws, qp_true, seen=True)
    return [dataclasses.replace(w, p_true=P[i], yaw_true=Y[i]) for i, w in enumerate(ws)]


def test_the_replay_of_the_true_vehicle_is_the_truth(windows):
    ws, _ = windows
    qp = dataclasses.replace(PX4_SIH, tau_rate=(0.05, 0.05, 0.3))
    syn = _synthetic(ws, qp)
    assert identify.objective(syn, qp) < 1e-6
    assert identify.objective(syn, PX4_SIH) > 1.0  # the yaw lag is visible


def test_the_fit_recovers_a_known_vehicle(windows):
    """A vehicle with a slow yaw and less drag in place of SIH's truth: the fit of the yaw lag and
    the drag finds them (the thrust and roll/pitch lags are held; on two windows they trade off
    against the drag, so the four-parameter fit is asked only for the flown path)."""
    ws, _ = windows
    qp_true = dataclasses.replace(PX4_SIH, tau_rate=(0.05, 0.05, 0.3), drag=0.6)
    syn = _synthetic(ws, qp_true)
    qp_fit, rec = identify.fit(syn, PX4_SIH, maxfev=40, names=("tau_rate_z", "drag"))
    assert rec["objective_fitted"] < 0.01 * rec["objective_start"], rec
    assert qp_fit.tau_rates == pytest.approx((0.05, 0.05, 0.3), rel=0.05), rec
    assert qp_fit.drag == pytest.approx(0.6, rel=0.05), rec
    assert qp_fit.name == "px4_sih_identified"
    qp4, rec4 = identify.fit(syn, PX4_SIH, maxfev=40)
    assert rec4["objective_fitted"] < 0.05 * rec4["objective_start"], rec4
    assert qp4.tau_rates[2] == pytest.approx(0.3, rel=0.15), rec4
    with pytest.raises(identify.IdentifyError, match="cannot fit"):
        identify.fit(syn, PX4_SIH, names=("mass",))


def test_paired_table_pairs_seeds_and_gives_ratios(windows):
    ws, _ = windows
    w = ws[0]
    a = dataclasses.replace(w, planner="min_jerk", seed=5, folder="/x/a")
    # dynamics-aware flown exactly on the reference: g 0
    b = dataclasses.replace(
        w, planner="dynamics_aware", seed=5, folder="/x/b", p_true=w.r[:, 0:3].copy(), yaw_true=w.r[:, 12].copy()
    )
    c = dataclasses.replace(w, planner="min_jerk", seed=6, folder="/x/c")  # no partner: left out
    # a third arm: dynamics-aware planned for another vehicle preset, flown as min jerk was
    d = dataclasses.replace(w, planner="dynamics_aware", preset="px4_sih_identified", seed=5, folder="/x/d")
    pr = identify.paired([a, b, c, d])
    assert set(pr["arms"]) == {"x: dynamics_aware", "x: dynamics_aware (px4_sih_identified)"}
    res = pr["arms"]["x: dynamics_aware"]
    assert res["pairs"] == 1 and res["seeds"] == [5]
    row = res["rows"][0]
    assert row["g_true"] == pytest.approx(0.0, abs=1e-9)
    assert row["g_ratio"] == pytest.approx(0.0, abs=1e-9)
    assert row["g_true_min_jerk"] > 0 and row["waypoint_rms_min_jerk_m"] > 0
    assert pr["arms"]["x: dynamics_aware (px4_sih_identified)"]["rows"][0]["g_ratio"] == pytest.approx(1.0)
    assert identify.paired([c]) is None
    # pairs are made within one campaign (the folder a paired run writes): a second campaign's
    # flights of the same seed pair among themselves, in a table of their own, never pooled
    e = dataclasses.replace(w, planner="min_jerk", seed=5, folder="/y/e")
    f = dataclasses.replace(b, folder="/y/f")
    pr2 = identify.paired([a, b, e, f])["arms"]
    assert set(pr2) == {"x: dynamics_aware", "y: dynamics_aware"}
    assert [r["campaign"] for r in pr2["y: dynamics_aware"]["rows"]] == ["y"] and pr2["y: dynamics_aware"]["pairs"] == 1
    assert pr2["x: dynamics_aware"]["rows"][0]["g_true_min_jerk"] == pytest.approx(
        pr2["y: dynamics_aware"]["rows"][0]["g_true_min_jerk"]
    )
    with pytest.raises(identify.IdentifyError, match="flown twice"):
        identify.paired([a, b, dataclasses.replace(a, folder="/x/again")])


def test_per_axis_rate_lag(tmp_path):
    q = QuadParams(tau_rate=(0.05, 0.05, 0.05))
    assert q.tau_rate == 0.05 and q.tau_rates == (0.05, 0.05, 0.05)  # one number when the axes agree
    q = QuadParams(tau_rate=[0.05, 0.05, 0.3])
    assert q.tau_rate == (0.05, 0.05, 0.3)
    with pytest.raises(ValueError, match="lag"):
        QuadParams(tau_rate=(0.05, -0.1, 0.3))
    with pytest.raises(ValueError, match="tau_rate"):
        QuadParams(tau_rate=(0.05, 0.3))
    # stored and read back as the checkpoints store a vehicle
    back = QuadParams(**json.loads(json.dumps(dataclasses.asdict(q))))
    assert back == q

    import jax.numpy as jnp

    from planner.quadrotor import QuadState, step

    p = dataclasses.replace(PX4_SIH, tau_rate=(0.05, 0.1, 0.4))
    x = QuadState(p=jnp.zeros(3), v=jnp.zeros(3), R=jnp.eye(3), c=jnp.asarray(9.81), w=jnp.zeros(3))
    dt = 0.01
    x1 = step(p, x, jnp.array([9.81, 1.0, 1.0, 1.0]), dt)
    want = [1 - math.exp(-dt / t) for t in (0.05, 0.1, 0.4)]
    np.testing.assert_allclose(np.asarray(x1.w), want, rtol=1e-5)


def _run(argv):
    return cli.main(argv)


def test_command_errors_are_one_line(tmp_path, capsys):
    no_ulog = tmp_path / "no_ulog"
    shutil.copytree(FULL_FLIGHT, no_ulog, ignore=shutil.ignore_patterns("px4.ulg"))
    rc = _run(["identify", "--fit", str(no_ulog), "--held-out", str(FULL_FLIGHT), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "px4.ulg" in err
    rc = _run(
        ["identify", "--fit", str(tmp_path / "missing"), "--held-out", str(FULL_FLIGHT), "--out", str(tmp_path / "o")]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 8 and len(err.splitlines()) == 1
    rc = _run(["identify", "--fit", str(FULL_FLIGHT), "--held-out", str(FULL_FLIGHT), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "both fitted on and held out" in err
    assert not (tmp_path / "o").exists()


def test_paired_split_into_the_plans_part_and_the_estimators(windows):
    """ideal_E: the flight's setpoints flown by the emulation with a perfect estimate from a perfect
    start (hover on the first setpoint). It depends on the plan alone, not on the truth or the
    estimate of the flight; the true g splits into it and the rest (EKF2's doing). A flight whose
    truth is that ideal path has no rest, and the floor is what the rest leaves of minimum jerk."""
    from planner.geometry import rot_z

    ws, _ = windows
    w0 = dataclasses.replace(ws[0], warmup=0, r=ws[0].r[ws[0].warmup :])
    cut = {
        k: getattr(ws[0], k)[ws[0].warmup :]
        for k in ("p_true", "v_true", "yaw_true", "e_p", "e_v", "e_yaw", "e_R", "p_est", "yaw_est")
    }
    w0 = dataclasses.replace(w0, **cut)
    start = dataclasses.replace(
        w0,
        p_true=np.repeat(w0.r[:1, 0:3], w0.r.shape[0], 0),
        v_true=np.zeros_like(w0.v_true),
        R0=np.asarray(rot_z(float(w0.r[0, 12]))),
        w0=np.zeros(3),
    )
    P, Y, _ = identify.replay([start], PX4_SIH, seen=False)
    real = dataclasses.replace(w0, planner="min_jerk", seed=5, folder="/x/a")
    exact = dataclasses.replace(
        w0,
        planner="dynamics_aware",
        seed=5,
        folder="/x/b",
        p_true=P[0],
        yaw_true=Y[0],
        e_p=np.zeros_like(w0.e_p),
        e_yaw=np.zeros_like(w0.e_yaw),
    )
    ideal = identify.ideal_E([real, exact], PX4_SIH)
    e_direct = identify._E(P[0], Y[0], w0.r)
    assert ideal[("/x/a", w0.name)] == pytest.approx(e_direct, rel=1e-5)
    assert ideal[("/x/b", w0.name)] == pytest.approx(e_direct, rel=1e-5)  # the truth does not enter
    res = identify.paired([real, exact], ideal)["arms"]["x: dynamics_aware"]
    row = res["rows"][0]
    assert row["g_rest"] == pytest.approx(0.0, abs=1e-4 * row["g_ideal"])
    assert row["g_ideal_ratio"] == pytest.approx(1.0, rel=1e-6)
    assert row["g_estimate_error"] == 0.0 and row["g_estimate_error_min_jerk"] > 0
    # the real flight's truth is far from the ideal path: EKF2's error is most of its g
    assert row["g_rest_min_jerk"] > row["g_ideal_min_jerk"]
    assert row["floor_ratio"] == pytest.approx(0.0, abs=1e-4)
    assert row["mission_start_boot_s"] == pytest.approx(w0.t0_vehicle)
    assert any("| x | 5 |" in line for line in identify._split_table(res))
    # a flight's windows must be consecutive on PX4's clock
    late = dataclasses.replace(ws[1], t0_vehicle=ws[1].t0_vehicle + 1.0, warmup=0)
    with pytest.raises(identify.IdentifyError, match="not consecutive"):
        identify.ideal_E([w0, late], PX4_SIH)


def test_command_writes_its_tables(tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(FULL_FLIGHT, copy)
    rc = _run(
        ["identify", "--fit", str(FULL_FLIGHT), "--held-out", str(copy), "--out", str(tmp_path / "o"), "--maxfev", "6"]
    )
    assert rc == 0, capsys.readouterr().err
    rec = json.loads((tmp_path / "o" / "identification.json").read_text())
    assert rec["fit"]["evaluations"] >= 6 and rec["held_out"]["identified"]["windows"] == 2
    assert QuadParams(**rec["identified_params"]).name == "px4_sih_identified"
    md = (tmp_path / "o" / "identification.md").read_text()
    assert "## Held-out flights" in md and "| identified | seen |" in md


def test_the_identified_vehicle_is_a_preset_everywhere():
    from groundstation.flight import mission_config
    from planner import params
    from sim_link.config import SimConfig

    assert mission_config.PRESETS == params.PRESET_NAMES
    q = params.PRESETS["px4_sih_identified"]
    assert q.tau_rates[2] > 5 * q.tau_rates[0]  # the yaw is the slow axis
    SimConfig(preset="px4_sih_identified")  # sim_link flies it
    with pytest.raises(Exception, match="preset"):
        SimConfig(preset="px4_sih_typo")


def test_a_constant_feature_stays_constant_after_normalisation():
    """A column only float32 rounding moves (a reference's initial acceleration when every training
    window starts at rest) must map to 0, not to 1e5 standard deviations for a real flight."""
    from planner.training import fit_normalisation

    rng = np.random.default_rng(0)
    x = np.column_stack([rng.normal(0, 2, 1000), rng.normal(0, 1.1e-6, 1000)]).astype(np.float32)
    m, s = fit_normalisation(x)
    assert s[1] == 1.0 and 1.8 < s[0] < 2.2
    assert abs((0.5 - m[1]) / s[1]) < 1.0
