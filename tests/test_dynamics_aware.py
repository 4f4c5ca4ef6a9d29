"""Dynamics-aware planning (planner.dynamics_aware, planner.objectives, planner.solvers): the true
closed-loop cost of its plans, exact waypoints, continuity, the Plan interface."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from planner import dataset as dsm
from planner import dynamics_aware as da
from planner import feasibility as fz
from planner import lissajous as liss
from planner import mission as pm
from planner import plan as planmod
from planner import polynomials as poly
from planner import training as tr
from planner.params import HUMMINGBIRD
from planner.quadrotor import Quadrotor, hover_state
from planner.rollout import rollout_jit
from planner.se3 import SE3Policy
from planner.solvers import SolverConfig, minimise

RHO = 10.0
SYSTEM, POLICY = Quadrotor(HUMMINGBIRD), SE3Policy()
X0 = hover_state(HUMMINGBIRD)
# A hard case: the largest amplitudes of the paper's training intervals on every axis.
HARD = liss.lissajous_waypoints(jnp.array([0.65, -0.55, 0.55, 0.6 * np.pi]))
EXACT = da.DynamicsAwareConfig(penalty="exact", rho=RHO, solver=SolverConfig(maxiter=25))


def true_g(ref) -> float:
    ro = rollout_jit(SYSTEM, POLICY, X0, jnp.asarray(ref, jnp.float32))
    return float(RHO * ro.E + ro.U)


@pytest.fixture(scope="module")
def exact_plan():
    return pm.plan_with("dynamics_aware", HARD, x0=X0, config=EXACT, system=SYSTEM, policy=POLICY)


@pytest.fixture(scope="module")
def tiny_penalty():
    """A tiny rho-free penalty fitted in the test (16 rollouts, 20 steps): the learned path's
    plumbing, not its quality."""
    cfg = dsm.DatasetConfig(n_sets=4, refs_per_set=4, chunk=16)
    out = tr.fit_penalty(
        dsm.generate(cfg, seed=21),
        dsm.generate(cfg, seed=22),
        tr.PenaltySpec(hidden=(16,), flown_hidden=(8,)),
        tr.TrainConfig(batch=8, max_steps=20, eval_every=10, warmup=2),
        code_version="test",
    )
    return out.penalty


def test_dynamics_aware_beats_the_non_smooth_polynomial_in_true_cost(exact_plan):
    _, ref_da = exact_plan.sample(0.01)
    _, ref_poly = planmod.plan_polynomial(HARD).sample(0.01)
    _, ref_mj = planmod.plan_min_jerk(HARD).sample(0.01)
    g_da, g_poly, g_mj = true_g(ref_da), true_g(ref_poly), true_g(ref_mj)
    assert g_da < 0.5 * g_poly
    assert g_da < g_mj
    # The solver's own figure is the true cost of what it returns (exact penalty, no network).
    assert exact_plan.segments[0].diagnostics.objective.penalty == pytest.approx(g_da, rel=1e-3)


def test_hard_waypoints_hold_to_a_micrometre(exact_plan):
    r = exact_plan.evaluate(np.asarray(HARD.t))
    np.testing.assert_allclose(r[:, :3], np.asarray(HARD.p), atol=1e-6)
    np.testing.assert_allclose(r[:, 12], np.asarray(HARD.yaw), atol=1e-6)
    assert exact_plan.diagnostics.objective.waypoint_error < 1e-10


def test_plan_is_c2_at_rest_at_both_ends_and_feasible(exact_plan):
    report = fz.check(exact_plan, fz.VehicleLimits())
    assert report.ok, report.first_violation()
    for t in (exact_plan.t_start, exact_plan.t_end):
        np.testing.assert_allclose(exact_plan.setpoint(t)[3:9], 0.0, atol=1e-9)
    # knots: left and right limits of p, v, a agree
    seg = exact_plan.segments[0]
    for tk in np.asarray(HARD.t)[1:-1]:
        left, right = exact_plan.evaluate(np.array([tk - 1e-7, tk + 1e-7]))
        np.testing.assert_allclose(left[:9], right[:9], atol=1e-4)
    assert seg.method == "dynamics_aware"


def test_solver_interface_returns_a_plan_with_diagnostics(exact_plan):
    assert isinstance(exact_plan, planmod.Plan)
    assert exact_plan.names == ("mission[0]",)
    d = exact_plan.diagnostics
    assert d.method == "dynamics_aware"
    assert 1 <= d.iterations <= 25
    assert d.solve_time_s > 0
    assert isinstance(d.converged, bool)
    assert d.penalty_in_domain is None  # exact penalty: no training domain
    assert d.objective.penalty > 0 and d.objective.jerk_integral > 0
    for method in ("min_jerk", "polynomial"):
        p = pm.plan_with(method, HARD)
        assert isinstance(p, planmod.Plan) and p.diagnostics.method == method
    with pytest.raises(da.DynamicsAwareError, match="unknown planning method"):
        pm.plan_with("bogus", HARD)
    with pytest.raises(da.DynamicsAwareError, match="x0"):
        pm.plan_with("dynamics_aware", HARD)


def test_learned_penalty_plan_holds_waypoints_and_reports_its_domain(tiny_penalty):
    cfg = da.DynamicsAwareConfig(penalty="learned", rho=RHO, solver=SolverConfig(maxiter=15))
    w = liss.lissajous_waypoints(jnp.array([0.4, 0.3, -0.2, 0.8]))
    plan = pm.plan_dynamics_aware(w, X0, cfg, penalty=tiny_penalty)
    d = plan.diagnostics
    assert isinstance(d.penalty_in_domain, bool)
    window = da.build_window(w, cfg)
    pen0 = float(tiny_penalty.g_hat(X0, jnp.asarray(da.host_reference(window, window.c_p64), jnp.float32), RHO))
    assert d.objective.penalty <= pen0 * (1 + 1e-4)  # the optimiser does not make its objective worse
    r = plan.evaluate(np.asarray(w.t))
    np.testing.assert_allclose(r[:, :3], np.asarray(w.p), atol=1e-6)
    # the trust region: no dimension strays further than R from minimum jerk (|Z xi_j| = |xi_j|)
    dev = np.asarray(plan.segments[0].poly.coefficients).reshape(4, -1) - window.c_p64
    assert np.all(np.linalg.norm(dev, axis=1) <= da.trust_radius_for(cfg, tiny_penalty.meta) * (1 + 1e-6))
    # the flown-path objective with the learned head: reference waypoints free, start held
    fcfg = da.DynamicsAwareConfig(objective="flown_path", penalty="learned", rho=RHO, solver=SolverConfig(maxiter=10))
    fplan = pm.plan_dynamics_aware(w, X0, fcfg, penalty=tiny_penalty)
    np.testing.assert_allclose(fplan.setpoint(0.0)[:3], np.asarray(w.p)[0], atol=1e-6)
    assert fz.check(fplan, fz.VehicleLimits()).ok


def test_flown_path_exact_cancels_the_lag():
    """Exact flown-path objective: the flown path gets closer to the intended (minimum-jerk) path
    than when flying the minimum-jerk reference itself."""
    w = liss.lissajous_waypoints(jnp.array([0.5, 0.4, 0.3, 0.5]))
    cfg = da.DynamicsAwareConfig(objective="flown_path", penalty="exact", rho=RHO, solver=SolverConfig(maxiter=20))
    window = da.build_window(w, cfg)
    sol = da.solve_window(window, X0, cfg, system=SYSTEM, policy=POLICY)
    ref_mj = da.host_reference(window, window.c_p64)
    p_int = ref_mj[:, :3]
    err = lambda ref: float(
        np.sqrt(
            np.mean(
                np.sum(
                    (np.asarray(rollout_jit(SYSTEM, POLICY, X0, jnp.asarray(ref, jnp.float32)).xs.p) - p_int) ** 2, -1
                )
            )
        )
    )
    assert err(sol.ref) < 0.7 * err(ref_mj)
    assert sol.after.penalty < sol.before.penalty


def test_soft_form_frees_the_waypoints_but_keeps_start_and_continuity():
    """waypoints='soft' (the paper's form): the parametrisation moves the reference off the interior
    waypoints, while the start, C^2 and rest ends still hold exactly; 'hard' never moves them."""
    soft = da.DynamicsAwareConfig(waypoints="soft", penalty="exact")
    hard = da.DynamicsAwareConfig(penalty="exact")
    ws, wh = da.build_window(HARD, soft), da.build_window(HARD, hard)
    assert ws.Zp64.shape[1] > wh.Zp64.shape[1]
    rng = np.random.default_rng(0)
    for win in (ws, wh):
        xi = (0.3 * rng.standard_normal((3, win.Zp64.shape[1])), 0.3 * rng.standard_normal(win.Zy64.shape[1]))
        c = da.host_coefficients(win, xi)
        p = poly.PiecewisePoly(breaks=win.breaks, coefficients=c.reshape(4, 4, 6))
        seg = planmod.PlanSegment("mission[0]", 0.0, 3.0, p, "dynamics_aware")
        plan = planmod.Plan.from_segments(
            [seg], planmod.PlanDiagnostics("dynamics_aware", 0, planmod.ObjectiveTerms(0, 0), 0, True)
        )
        assert fz.check(plan, fz.VehicleLimits()).ok
        r = plan.evaluate(np.asarray(HARD.t))
        np.testing.assert_allclose(r[0, :3], np.asarray(HARD.p)[0], atol=1e-9)
        off = np.max(np.abs(r[1:, :3] - np.asarray(HARD.p)[1:]))
        assert (off > 1e-2) if win is ws else (off < 1e-9)
    assert da.static_for(soft, None, 300).soft_weight == 1.0  # the paper's unweighted term
    assert da.static_for(hard, None, 300).soft_weight == 0.0


def test_solvers_reach_the_same_minimum():
    target = jnp.array([1.0, -2.0, 0.5])
    f = lambda x: jnp.sum((x - target) ** 2) + 0.1 * jnp.sum(x**4)
    xs = {}
    for name in ("lbfgs", "lbfgsb"):
        res = jax.jit(lambda x0: minimise(f, x0, SolverConfig(name=name, maxiter=100, tol=1e-6)))(jnp.zeros(3))  # noqa: B023 - called within this iteration
        assert bool(res.converged)
        xs[name] = np.asarray(res.x)
    np.testing.assert_allclose(xs["lbfgs"], xs["lbfgsb"], atol=1e-4)
    # projected gradient onto x_0 = 0 (a box with equal bounds on one entry)
    lo = jnp.array([0.0, -jnp.inf, -jnp.inf])
    hi = jnp.array([0.0, jnp.inf, jnp.inf])
    proj = lambda x, hp: jnp.clip(x, hp[0], hp[1])
    res = minimise(f, jnp.zeros(3), SolverConfig(name="pgd", maxiter=50), projection=proj, hyperparams_proj=(lo, hi))
    assert float(res.x[0]) == 0.0
    np.testing.assert_allclose(np.asarray(res.x)[1:], xs["lbfgs"][1:], atol=1e-2)
    with pytest.raises(ValueError, match="projection"):
        minimise(f, jnp.zeros(3), SolverConfig(name="pgd"))


def test_bad_configuration_is_a_clear_error():
    with pytest.raises(da.DynamicsAwareError, match="objective"):
        da.DynamicsAwareConfig(objective="fastest")
    with pytest.raises(da.DynamicsAwareError, match="C\\^2"):
        da.DynamicsAwareConfig(continuity=1)
    with pytest.raises(ValueError, match="solver"):
        SolverConfig(name="newton")
    with pytest.raises(da.DynamicsAwareError, match="system and policy"):
        pm.plan_dynamics_aware(HARD, X0, da.DynamicsAwareConfig(penalty="exact"))
    with pytest.raises(da.DynamicsAwareError, match="LearnedPenalty"):
        pm.plan_dynamics_aware(HARD, X0, da.DynamicsAwareConfig(penalty="learned"))
