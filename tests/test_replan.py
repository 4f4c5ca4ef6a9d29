"""Receding-horizon replanning (planner.replan): exact splices, solving ahead in a worker, the
Plan of a long mission."""

from __future__ import annotations

import concurrent.futures as cf

import jax.numpy as jnp
import numpy as np
import pytest

from planner import dataset as dsm
from planner import dynamics_aware as da
from planner import feasibility as fz
from planner import lissajous as liss
from planner import replan as rp
from planner import training as tr
from planner.params import HUMMINGBIRD
from planner.quadrotor import Quadrotor, hover_state
from planner.se3 import SE3Policy
from planner.solvers import SolverConfig

SYSTEM, POLICY = Quadrotor(HUMMINGBIRD), SE3Policy()
X0 = hover_state(HUMMINGBIRD)
AMPS = jnp.array([[0.5, 0.4, 0.3, 1.0], [-0.4, 0.5, -0.2, -1.0], [0.3, -0.3, 0.4, 0.5]])
WINDOWS = liss.lissajous_windows(AMPS)


@pytest.fixture(scope="module")
def tiny_penalty():
    cfg = dsm.DatasetConfig(n_sets=4, refs_per_set=4, chunk=16)
    out = tr.fit_penalty(
        dsm.generate(cfg, seed=31),
        dsm.generate(cfg, seed=32),
        tr.PenaltySpec(hidden=(16,), flown_hidden=(8,)),
        tr.TrainConfig(batch=8, max_steps=20, eval_every=10, warmup=2),
        code_version="test",
    )
    return out.penalty


def _jumps(plan, t):
    """Largest |left - right| of p, v, a at a splice time t, from the two segments' own polynomials."""
    a, b = plan.segment_at(t - 1e-3), plan.segment_at(t + 1e-3)
    from planner.plan import Plan

    ra = Plan.from_segments([a], plan.diagnostics).setpoint(t)
    rb = Plan.from_segments([b], plan.diagnostics).setpoint(t)
    return np.abs(ra[:9] - rb[:9])


@pytest.mark.parametrize("end", ["anchored", "free"])
def test_spliced_windows_are_continuous_in_p_v_a(tiny_penalty, end):
    cfg = da.DynamicsAwareConfig(penalty="learned", solver=SolverConfig(maxiter=10))
    with rp.Replanner(WINDOWS, cfg, penalty=tiny_penalty, end=end) as planner:
        x = X0
        for k in range(planner.n_windows):
            planner.submit(k, x)
            sol = planner.result(k, timeout=300)
            if k + 1 < planner.n_windows:
                x = rp.predict_state(SYSTEM, POLICY, x, sol.ref)
        plan = planner.plan()
    assert plan.names == ("mission[0]", "mission[1]", "mission[2]")
    for t in (3.0, 6.0):
        assert np.max(_jumps(plan, t)) < 1e-9
    # the whole plan is C^2, at rest at both ends, through every waypoint
    report = fz.check(plan, fz.VehicleLimits())
    assert report.ok, report.first_violation()
    np.testing.assert_allclose(plan.setpoint(9.0)[3:9], 0.0, atol=1e-9)
    for k in range(3):
        r = plan.evaluate(np.asarray(WINDOWS.t[k]))
        np.testing.assert_allclose(r[:, :3], np.asarray(WINDOWS.p[k]), atol=1e-6)
    if end == "free":  # the optimiser used the freedom: the splice is not at rest
        assert np.max(np.abs(plan.setpoint(3.0)[3:6])) > 1e-3


def test_solves_run_ahead_in_the_worker_and_fallback_splices(tiny_penalty):
    cfg = da.DynamicsAwareConfig(penalty="learned", solver=SolverConfig(maxiter=10))
    planner = rp.Replanner(WINDOWS, cfg, penalty=tiny_penalty)
    try:
        with pytest.raises(rp.WindowPlanError, match="needs window 0"):
            planner.submit(1, X0)
        fut = planner.submit(0, X0)
        assert isinstance(fut, cf.Future)  # returned at once; the solve runs in the worker
        planner.submit(1, X0)  # queued behind window 0 (its start is window 0's end)
        with pytest.raises(rp.WindowPlanError, match="already"):
            planner.submit(1, X0)
        s0, s1 = planner.result(0, timeout=300), planner.result(1, timeout=300)
        # the minimum-jerk substitute for window 1 starts exactly where window 0 ends
        fb = planner.fallback(1)
        v0, b0 = rp.end_values(s0.poly)
        br = np.asarray(fb.poly.breaks)
        c = np.asarray(fb.poly.coefficients)[:, 0, :]
        h = br[1] - br[0]
        np.testing.assert_allclose(c @ da._row(0.0, h, 0, 6), v0, atol=1e-9)
        np.testing.assert_allclose(c @ da._row(0.0, h, 1, 6), b0.v, atol=1e-9)
        np.testing.assert_allclose(c @ da._row(0.0, h, 2, 6), b0.a, atol=1e-9)
        assert s1.window.breaks[0] == pytest.approx(3.0)
    finally:
        planner.close()
    with pytest.raises(rp.WindowPlanError, match="not submitted"):
        rp.Replanner(WINDOWS, cfg, penalty=tiny_penalty).result(2)


def _start_values(sol):
    """(p|yaw, v, a) of a solution's polynomial at its first time, from its own coefficients."""
    br = np.asarray(sol.poly.breaks)
    c = np.asarray(sol.poly.coefficients)[:, 0, :]
    h = br[1] - br[0]
    return [c @ da._row(0.0, h, d, c.shape[-1]) for d in range(3)]


@pytest.mark.parametrize("end", ["anchored", "free"])
def test_a_window_whose_solve_raised_does_not_take_the_later_windows_with_it(tiny_penalty, monkeypatch, end):
    cfg = da.DynamicsAwareConfig(penalty="learned", solver=SolverConfig(maxiter=10))
    real, calls = da.solve_window, []

    def raises_once(window, *args, **kwargs):
        calls.append(window)
        if len(calls) == 2:  # window 1
            raise FloatingPointError("injected: the solve of window 1 raised")
        return real(window, *args, **kwargs)

    monkeypatch.setattr(da, "solve_window", raises_once)
    with rp.Replanner(WINDOWS, cfg, penalty=tiny_penalty, end=end) as planner:
        for k in range(planner.n_windows):
            planner.submit(k, X0)
        s0 = planner.result(0, timeout=300)
        with pytest.raises(FloatingPointError, match="injected"):
            planner.result(1, timeout=300)
        if end == "free":  # window 2 would start at window 1's free end: no start, and it says so
            with pytest.raises(rp.WindowPlanError, match="window 1 failed .FloatingPointError: injected"):
                planner.result(2, timeout=300)
            return
        s2 = planner.result(2, timeout=300)  # solved, from window 1's anchored boundary
        fb1 = planner.fallback(1)  # what flies in window 1 instead
    # window 0, the substitute, window 2: continuous in p, v, a at both splices
    for before, after in ((s0, fb1), (fb1, s2)):
        val, b = rp.end_values(before.poly)
        p, v, a = _start_values(after)
        np.testing.assert_allclose(p, val, atol=1e-9)
        np.testing.assert_allclose(v, b.v, atol=1e-9)
        np.testing.assert_allclose(a, b.a, atol=1e-9)
    assert len(calls) == 3


def test_split_windows_requires_waypoints_on_the_window_boundaries():
    long = liss.concatenate_windows(WINDOWS)
    ws = rp.split_windows(long, 300, 0.01)
    assert len(ws) == 3 and [float(w.t[0]) for w in ws] == pytest.approx([0.0, 3.0, 6.0])
    with pytest.raises(rp.WindowPlanError, match="window"):
        rp.split_windows(long, 250, 0.01)


@pytest.mark.parametrize("end", ["anchored", "free"])
def test_the_model_check_flies_minimum_jerk_where_the_learned_window_is_worse(tiny_penalty, end):
    """A barely trained penalty (20 steps on 16 rollouts) proposes windows; the planner's own
    closed loop decides. Every kept window is no worse than minimum jerk by an independent
    rollout cost, every replaced one IS minimum jerk under the same boundary conditions, and the
    spliced plan stays continuous."""
    from planner import objectives as obj

    cfg = da.DynamicsAwareConfig(penalty="learned", rho=10.0, solver=SolverConfig(maxiter=10), trust_radius=2.0)
    with rp.Replanner(WINDOWS, cfg, penalty=tiny_penalty, system=SYSTEM, policy=POLICY, end=end) as planner:
        assert planner.screen
        x, sols, x0s = X0, [], []
        for k in range(planner.n_windows):
            planner.submit(k, x)
            sols.append(planner.result(k, timeout=300))
            x0s.append(x)
            if k + 1 < planner.n_windows:
                x = rp.predict_state(SYSTEM, POLICY, x, sols[-1].ref)
        plan = planner.plan()
    g = lambda x0, ref: float(obj.true_costs(SYSTEM, POLICY, x0, jnp.asarray(ref, jnp.float32), 10.0)["g_true"])
    for k, (sol, x0) in enumerate(zip(sols, x0s)):
        scr = sol.screen
        assert scr is not None
        mj_ref = da.host_reference(sol.window, sol.window.c_p64)
        assert scr.min_jerk == pytest.approx(g(x0, mj_ref), rel=1e-4)
        seg = plan.segment(f"mission[{k}]")
        assert "model check" in seg.diagnostics.note
        if scr.accepted:
            assert g(x0, sol.ref) <= g(x0, mj_ref) * (1 + 1e-5)
            assert seg.method == "dynamics_aware"
        else:
            np.testing.assert_allclose(sol.ref, mj_ref, atol=1e-12)
            assert seg.method == "min_jerk" and "replaced by minimum jerk" in seg.diagnostics.note
    for t in (3.0, 6.0):
        assert np.max(_jumps(plan, t)) < 1e-9
    # without the check the learned proposal is flown as it is
    with rp.Replanner(WINDOWS, cfg, penalty=tiny_penalty, system=SYSTEM, policy=POLICY, screen=False) as planner:
        planner.submit(0, X0)
        assert planner.result(0, timeout=300).screen is None
    with pytest.raises(rp.WindowPlanError):
        rp.Replanner(WINDOWS, cfg, penalty=tiny_penalty, screen=True)
