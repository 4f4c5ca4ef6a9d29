"""sim_link's estimate error (sim_link.estimator.EstimatorErrors, fitted to PX4 v1.16 EKF2 over
SIH by tests/px4_estimate_error.py): the model's statistics alone, the truth log and the stats of a
real sim_link process against its ODOMETRY, and the configuration's validation."""

from __future__ import annotations

import asyncio
import csv
import json
import math
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from px4_estimate_error import autocorr_time

from groundstation import wire
from sim_link.client import MavClient
from sim_link.config import EstimatorConfig, SimConfig, SimConfigError, from_mapping, load_yaml
from sim_link.estimator import DT, EstimatorErrors, gauss_markov_coefficients
from sim_link.server import SimVehicle
from sim_link.stats import TRUTH_HEADER

ROOT = Path(__file__).resolve().parents[1]


def run_model(cfg: EstimatorConfig, seed: int, phases) -> np.ndarray:
    """The model alone through ``phases`` [(seconds, airborne)], one update per 10 ms step: the
    position error (n, 3) ENU m after each step."""
    est = EstimatorErrors(cfg, seed)
    out, k = [], 0
    for seconds, airborne in phases:
        for _ in range(int(round(seconds / DT))):
            k += 1
            est.update(k * DT, False, airborne)
            out.append(est.position.copy())
    return np.array(out)


# ------------------------------------------------------------------------ (i) the model alone
def acf(x: np.ndarray, max_lag: int) -> np.ndarray:
    """The autocorrelation of de-meaned x at lags 0..max_lag-1 (as px4_estimate_error computes it)."""
    x = x - x.mean()
    f = np.fft.rfft(x, 2 * len(x))
    c = np.fft.irfft(f * np.conj(f))[:max_lag]
    return c / c[0]


def one_over_e(ac: np.ndarray) -> float:
    k = int(np.nonzero(ac < 1.0 / math.e)[0][0])
    return (k - 1 + (ac[k - 1] - 1.0 / math.e) / (ac[k - 1] - ac[k])) * DT


@pytest.mark.parametrize("regime", ["ground", "air"])
def test_gauss_markov_std_and_autocorrelation_time_are_the_configured_ones(regime):
    """600 s at 100 Hz, four seeds: per axis group (xy shared, z its own) the de-meaned std, the
    time constant from the one-step autocorrelation (-dt / ln rho(dt): phi itself), and the lag
    at which the seeds' mean autocorrelation falls to 1/e match the configuration. A q off by 2x
    doubles the std (10 % allowed); a phi whose exponent is off by 2x halves or doubles the time
    (20 % and 35 % allowed: the 1/e lag of one 600 s run scatters by a third for tau = 7 s)."""
    cfg = EstimatorConfig()
    air = regime == "air"
    # In the air regime: 1 step on the floor, then airborne for 600 s (the first lift-off).
    phases = [(DT, False), (600.0, True)] if air else [(600.0, False)]
    std_xy, std_z = (cfg.air_xy_std_m, cfg.air_z_std_m) if air else (cfg.ground_xy_std_m, cfg.ground_z_std_m)
    tau_xy, tau_z = (cfg.air_xy_tau_s, cfg.air_z_tau_s) if air else (cfg.ground_xy_tau_s, cfg.ground_z_tau_s)
    series = {"xy": [], "z": []}
    for seed in (1, 2, 3, 4):
        e = run_model(cfg, seed, phases)[1 if air else 0 :]
        series["xy"] += [e[:, 0], e[:, 1]]
        series["z"].append(e[:, 2])
    for g, std, tau in (("xy", std_xy, tau_xy), ("z", std_z, tau_z)):
        xs = series[g]
        # A process with a long tau holds less of its variance in 600 s (the mean takes ~2 tau / T).
        expect = std * math.sqrt(1.0 - 2.0 * tau / 600.0)
        assert np.mean([x.std() for x in xs]) == pytest.approx(expect, rel=0.10), (g, expect)
        rho1 = [acf(x, 2)[1] for x in xs]
        assert np.mean([-DT / math.log(r) for r in rho1]) == pytest.approx(tau, rel=0.20), (g, tau)
        mean_acf = np.mean([acf(x, int(5 * tau / DT)) for x in xs], axis=0)
        assert one_over_e(mean_acf) == pytest.approx(tau, rel=0.35), (g, tau)
    # The same statistic as the PX4 table's (per series), for the record: near tau for xy.
    assert np.mean([autocorr_time(x, DT) for x in series["xy"]]) == pytest.approx(tau_xy, rel=0.25)


def test_exact_discretisation_and_the_bias_drawn_at_boot():
    phi, q = gauss_markov_coefficients(np.array([0.5]), np.array([2.0]), 0.01)
    assert phi[0] == pytest.approx(math.exp(-0.005)) and q[0] == pytest.approx(0.5 * math.sqrt(1 - math.exp(-0.01)))
    cfg = EstimatorConfig()
    b = np.array([EstimatorErrors(cfg, s).bias for s in range(3000)])
    assert b[:, :2].std() == pytest.approx(cfg.bias_xy_m, rel=0.08)
    assert b[:, 2].std() == pytest.approx(cfg.bias_z_m, rel=0.08)
    # The process starts from its stationary distribution (the vehicle wanders from boot on).
    x0 = np.array([EstimatorErrors(cfg, s).position - EstimatorErrors(cfg, s).bias for s in range(3000)])
    assert x0[:, :2].std() == pytest.approx(cfg.ground_xy_std_m, rel=0.08)
    assert x0[:, 2].std() == pytest.approx(cfg.ground_z_std_m, rel=0.08)


def test_same_seed_same_error_other_seed_other_error_perfect_is_zero():
    cfg = EstimatorConfig()
    phases = [(2.0, False), (3.0, True), (3.0, False)]
    a, b, c = run_model(cfg, 7, phases), run_model(cfg, 7, phases), run_model(cfg, 8, phases)
    assert np.array_equal(a, b) and not np.allclose(a, c)
    assert np.all(np.abs(np.diff(a, axis=0)) > 0)  # it moves every step, on the floor too
    perfect = EstimatorConfig(model="perfect")
    est = EstimatorErrors(perfect, 7)
    for k in range(1, 1500):
        est.update(k * DT, 3.0 < k * DT < 12.0, 2.0 < k * DT < 10.0)
        assert not est.position.any() and est.yaw_error(k * DT) == 0.0
    assert est.reset_counter == 0 and est.touchdowns == [] and not est.realignments


def test_touchdown_excursion_ramps_to_a_drawn_step_and_back_after_lift_off():
    """EKF2's height after touchdown (range finder not fused on the floor): a seeded step of std
    touchdown_z_std_m, reached at touchdown_z_rate_mps, z only; the GM and bias switched off here."""
    quiet = {k: 0.0 for k in ("bias_xy_m", "bias_z_m", "ground_xy_std_m", "ground_z_std_m")}
    quiet.update(air_xy_std_m=0.0, air_z_std_m=0.0)
    cfg = EstimatorConfig(touchdown_z_std_m=0.8, touchdown_z_rate_mps=1.0, **quiet)
    steps = []
    for seed in range(300):
        e = run_model(cfg, seed, [(0.5, False), (1.5, True), (4.0, False)])
        z = e[:, 2]
        assert not e[:, :2].any() and not z[:200].any()  # nothing before the touchdown
        assert np.max(np.abs(np.diff(z))) <= 1.0 * DT + 1e-12  # the ramp's rate
        steps.append(z[-1])
        est = EstimatorErrors(cfg, seed)
        if seed < 3:  # airborne again: back to 0 at the same rate
            for k, airborne in enumerate([False] * 50 + [True] * 150 + [False] * 400 + [True] * 400):
                est.update((k + 1) * DT, False, airborne)
            assert est.excursion == 0.0 and len(est.touchdowns) == 1
            assert est.touchdowns[0][1] == pytest.approx(steps[-1])
    assert np.std(steps) == pytest.approx(0.8, rel=0.12)
    # A hop shorter than a second is no new touchdown: the step drawn before stays.
    est = EstimatorErrors(cfg, 5)
    for k, airborne in enumerate([False] * 50 + [True] * 150 + [False] * 100 + [True] * 30 + [False] * 100):
        est.update((k + 1) * DT, False, airborne)
    assert len(est.touchdowns) == 1


# ------------------------------------------------------------------ (iii) the configuration
def test_estimator_keys_are_read_from_yaml_and_bad_values_name_the_key(tmp_path):
    f = tmp_path / "v.yaml"
    f.write_text("estimator: {air_z_std_m: 0.3, ground_xy_tau_s: 2, touchdown_z_rate_mps: 0.2}\ntruth_log: t.csv\n")
    c = load_yaml(f)
    assert (c.estimator.air_z_std_m, c.estimator.ground_xy_tau_s, c.estimator.touchdown_z_rate_mps) == (0.3, 2.0, 0.2)
    assert c.truth_log == "t.csv" and c.estimator.bias_xy_m == EstimatorConfig().bias_xy_m
    for text, key in (
        ("estimator: {air_z_std_m: -0.1}", "air_z_std_m"),
        ("estimator: {ground_z_tau_s: 0}", "ground_z_tau_s"),
        ("estimator: {air_xy_tau_s: .nan}", "air_xy_tau_s"),
        ("estimator: {bias_xy_m: lots}", "bias_xy_m"),
        ("estimator: {touchdown_z_rate_mps: 0}", "touchdown_z_rate_mps"),
        ("estimator: {air_z_sigma: 0.2}", "air_z_sigma: unknown key"),
    ):
        f.write_text(text)
        with pytest.raises(SimConfigError, match=key) as e:
            load_yaml(f)
        assert str(f) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(SimConfigError, match="estimator.touchdown_z_std_m"):
        EstimatorConfig(touchdown_z_std_m=math.inf)
    with pytest.raises(SimConfigError, match="estimator.ground_xy_std_m"):
        from_mapping({"estimator": {"ground_xy_std_m": 1e9}})
    assert SimConfig(truth_log="x.csv").truth_log == "x.csv"


# --------------------------------------------------- (ii) a real sim_link process, its truth log
def _rows(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, newline="") as f:
        r = csv.reader(f)
        header = next(r)
        return header, np.array([[float(x) for x in row] for row in r])


async def test_truth_log_holds_the_truth_and_the_estimate_that_odometry_sends(tmp_path):
    """A real vehicle on the floor for ~8 s of simulated time (speed 3): the CSV's header, 50 rows
    per simulated second on ODOMETRY's clock, est - truth equal to the model's error replayed
    from the same seed, ODOMETRY = the est columns + the telemetry's 0.01 m noise, and the stats'
    error summary agreeing with the CSV."""
    seed = 11
    truth, stats = tmp_path / "truth.csv", tmp_path / "stats.json"
    c = await MavClient(217, 190).open()
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_link", "--port", "0", "--remote", f"127.0.0.1:{c.port}", "--speed", "3"]
        + ["--seed", str(seed), "--truth-log", str(truth), "--stats-file", str(stats)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = await asyncio.get_running_loop().run_in_executor(None, proc.stdout.readline)
        assert line.startswith("SIM_LINK_READY "), (line, proc.stderr.read() if proc.poll() is not None else "")
        await c.wait_type("ODOMETRY", 10.0, cond=lambda m: m.time_usec >= 8_000_000)
        proc.send_signal(signal.SIGTERM)
        assert await asyncio.get_running_loop().run_in_executor(None, proc.wait, 10) == 0
    finally:
        c.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    header, rows = _rows(truth)
    assert ",".join(header) == TRUTH_HEADER
    t_us = rows[:, 0].astype(np.int64)
    assert t_us[0] == 20_000 and np.all(np.abs(np.diff(t_us) - 20_000) <= 1)
    assert len(rows) / (t_us[-1] - t_us[0] + 20_000) * 1e6 == pytest.approx(50.0, abs=0.01)
    p, yaw, est, est_yaw = rows[:, 1:4], rows[:, 4], rows[:, 5:8], rows[:, 8]
    assert np.abs(p).max() < 1e-3 and np.abs(yaw).max() < 1e-5  # at rest on the floor, facing north
    assert np.abs(est_yaw - yaw).max() < 1e-5  # no heading error before a take-off

    # The model, replayed from the same seed (on the floor, never in the air): the same error.
    model = EstimatorErrors(EstimatorConfig(), seed)
    e_model = []
    for k in range(1, 2 * len(rows) + 1):
        model.update(k * DT, False, False)
        if k % 2 == 0:
            e_model.append(wire.enu_to_ned(model.position))
    err = est - p
    assert np.abs(err - np.array(e_model)).max() < 2e-6  # the CSV's 6 decimals
    cfg = EstimatorConfig()
    rms = np.sqrt(np.mean(err**2, axis=0))
    scale = np.array(
        [math.hypot(cfg.bias_xy_m, cfg.ground_xy_std_m)] * 2 + [math.hypot(cfg.bias_z_m, cfg.ground_z_std_m)]
    )
    assert np.all(rms > 0.05 * scale) and np.all(rms < 4.0 * scale), (rms, scale)

    # ODOMETRY (NED, sent at 25 Hz) at the same time_usec: the est columns plus the sensor noise.
    by_t = {int(t): i for i, t in enumerate(t_us)}
    od = [m for m in c.of_type("ODOMETRY") if m.time_usec in by_t]
    assert len(od) > 150
    i = np.array([by_t[m.time_usec] for m in od])
    xyz = np.array([[m.x, m.y, m.z] for m in od])
    d_est, d_truth = xyz - est[i], xyz - p[i]
    assert np.abs(d_est).max() < 0.06 and 0.006 < d_est.std() < 0.014  # pos_std 0.01 m
    assert np.sqrt(np.mean(d_truth**2)) > 2 * np.sqrt(np.mean(d_est**2))  # the estimate, not the truth

    s = json.loads(stats.read_text())["estimate_error"]
    assert s["air"]["samples"] == 0 and s["ground"]["samples"] >= 2 * len(rows) - 2
    got = np.array([s["ground"]["rms"][a] for a in ("x_m", "y_m", "z_m")])
    assert got == pytest.approx(rms, rel=0.05)
    assert np.array([s["ground"]["max"][a] for a in ("x_m", "y_m", "z_m")]) == pytest.approx(
        np.abs(err).max(axis=0), rel=0.05
    )


def test_truth_log_that_cannot_be_written_is_a_one_line_error(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "sim_link", "--port", "0", "--truth-log", str(tmp_path / "no" / "such" / "t.csv")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "truth log" in r.stderr and r.stderr.count("\n") == 1


async def test_the_controller_flies_the_estimate_so_the_truth_is_off_by_minus_the_error(tmp_path):
    """A flight (in-process vehicle, speed 3): hover at 2 m in OFFBOARD, then AUTO.LAND. In the
    hover the estimate holds the setpoint and the truth is the setpoint minus the error, as on PX4;
    the truth log's yaw columns carry EKF2's realignment; the stats split the error at the true
    lift-off and touchdown; the touchdown draws the height excursion."""
    from test_sim_link_protocol import NAN, cfg, connect, offboard_takeoff, sim_sleep

    truth = tmp_path / "truth.csv"
    async with SimVehicle(cfg(speed=3.0, ready_time=1.0, seed=4, truth_log=str(truth))) as v:
        c = await connect(v)
        s, _ = await offboard_takeoff(v, c)
        await c.wait_type("STATUSTEXT", 5.0, cond=lambda m: m.text.startswith("Takeoff detected"))
        await sim_sleep(v, 10.0)
        t_hover = (v.clock() - 3.0, v.clock())
        await c.command(21, [NAN] * 7)
        await c.wait_type("STATUSTEXT", 15.0, cond=lambda m: m.text.startswith("Landing detected"))
        await sim_sleep(v, 1.0)
        await s.stop()
        st = v.stats()
        touchdowns = list(v.estimator.touchdowns)
        c.close()
    _, rows = _rows(truth)
    t = rows[:, 0] * 1e-6
    p, yaw, est, est_yaw = rows[:, 1:4], rows[:, 4], rows[:, 5:8], rows[:, 8]
    err = est - p
    h = (t >= t_hover[0]) & (t < t_hover[1])
    sp = np.array([0.0, 0.0, -2.0])
    track = (est[h] - sp).mean(axis=0)  # the estimate holds the setpoint (the realignment, 4 s
    assert np.all(np.abs(track) < 0.15), track  # before, still shakes it a little) ...
    off, e_mean = (p[h] - sp).mean(axis=0), err[h].mean(axis=0)
    # ... so the truth is off it by minus the error: with this seed the height error is -0.33 m
    # (NED) in the hover, and the vehicle hovers 0.3-0.4 m lower than asked (a vehicle flying
    # its truth would hover at the setpoint, |off| ~ 0).
    assert abs(e_mean[2]) > 0.2 and abs(off[2]) > 0.2, (off, e_mean)
    assert np.all(np.abs(off + e_mean) < 0.15), (off, e_mean)
    ((t_r, jump_deg),) = st.heading_resets
    after = (t > t_r + 0.005) & (t < t_r + 3.0)
    dyaw = np.degrees(wire.wrap_pi(est_yaw - yaw))
    assert np.abs(dyaw[t < t_r - 0.005]).max() < 1e-3
    decay = jump_deg * np.exp(-(t[after] - t_r) / EstimatorConfig().realign_decay_s)
    assert np.abs(dyaw[after] + decay).max() < 0.05  # NED yaw error = -(ENU heading error)
    e = st.estimate_error
    n_air = int(np.sum(p[:, 2] < -1e-6))  # off the floor in the truth log (50 Hz)
    assert abs(e["air"]["samples"] - 2 * n_air) <= 4
    air = p[:, 2] < -1e-6
    rms_air = np.sqrt(np.mean(err[air] ** 2, axis=0))
    assert np.array([e["air"]["rms"][a] for a in ("x_m", "y_m", "z_m")]) == pytest.approx(rms_air, rel=0.05)
    assert len(touchdowns) == 1 and touchdowns[0][0] > t_hover[1]
