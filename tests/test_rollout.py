"""Closed-loop rollouts and the tracking cost g = rho E + U (planner.rollout, planner.cost)."""

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64

from planner.cost import CostWeights, input_cost
from planner.params import PX4_SIH
from planner.px4_cascade import PX4CascadePolicy
from planner.quadrotor import Quadrotor, hover_state
from planner.rollout import rollout, rollout_batch_jit, rollout_cost, rollout_cost_batch_jit, rollout_jit
from planner.se3 import SE3Policy

N = 300


def min_jerk_rest_to_rest(p0, p1, yaw0, yaw1, T=3.0, dt=0.01):
    """Quintic rest-to-rest reference r_{0:N} with exact derivatives (test helper)."""
    n = int(round(T / dt))
    s = np.arange(n + 1) * dt / T
    c = np.array([0, 0, 0, 10, -15, 6.0])

    def d(k):
        cc = c.copy()
        for _ in range(k):
            cc = np.array([i * cc[i] for i in range(1, len(cc))])
        return np.polyval(cc[::-1], s) / T**k

    dp = np.asarray(p1, float) - np.asarray(p0, float)
    parts = [np.asarray(p0, float) + d(0)[:, None] * dp] + [d(k)[:, None] * dp for k in (1, 2, 3)]
    return np.concatenate(
        parts + [(yaw0 + d(0) * (yaw1 - yaw0))[:, None], (d(1) * (yaw1 - yaw0))[:, None]], axis=1
    ).astype(np.float32)


def lissajous_refs(n, seed=0):
    from planner.lissajous import lissajous_waypoints, sample_amplitudes
    from planner.polynomials import min_jerk, sample

    amps = sample_amplitudes(jax.random.PRNGKey(seed), n)
    make = jax.jit(jax.vmap(lambda a: sample(min_jerk(lissajous_waypoints(a)), 0.01, N).r))
    return make(amps).astype(jnp.float32)


def x0_of(veh, refs):
    return jax.vmap(lambda r: hover_state(veh, r[0, :3], r[0, 12]))(refs)


PAIRS = [(PX4_SIH, SE3Policy(PX4_SIH)), (PX4_SIH, PX4CascadePolicy(PX4_SIH))]


@pytest.mark.parametrize("veh, pol", PAIRS)
def test_rollout_shapes_and_costs_recomputed(veh, pol):
    r = jnp.asarray(min_jerk_rest_to_rest([0, 0, 0], [1.0, 0.5, -0.3], 0.0, 0.8))
    ro = rollout_jit(Quadrotor(veh), pol, hover_state(veh), r)
    assert ro.xs.p.shape == (N + 1, 3) and ro.xs.R.shape == (N + 1, 3, 3) and ro.us.shape == (N, 4)
    assert ro.us.dtype == jnp.float32 and ro.xs.p.dtype == jnp.float32
    np.testing.assert_allclose(ro.xs.p[0], 0.0)
    # Independent recomputation of E and U in numpy.
    p, R, us, rr = (np.asarray(a, np.float64) for a in (ro.xs.p, ro.xs.R, ro.us, r))
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    dyaw = (yaw - rr[:, 12] + np.pi) % (2 * np.pi) - np.pi
    E = np.sum((p - rr[:, :3]) ** 2) + np.sum(dyaw**2)
    U = np.sum(1e-3 * (us - np.array([veh.gravity, 0, 0, 0])) ** 2)
    assert float(ro.E) == pytest.approx(E, rel=1e-4)
    assert float(ro.U) == pytest.approx(U, rel=1e-4)
    assert float(ro.g(10.0)) == pytest.approx(10 * E + U, rel=1e-4)
    # The first input is the policy's action at x_0, and x_1 = step(x_0, u_0).
    u0, _ = pol.act(pol.init(hover_state(veh)), hover_state(veh), r[0])
    np.testing.assert_allclose(ro.us[0], u0, rtol=1e-5, atol=1e-6)
    E2, U2 = jax.jit(lambda r: rollout_cost(Quadrotor(veh), pol, hover_state(veh), r))(r)
    assert float(E2) == pytest.approx(float(ro.E), rel=1e-4)
    assert float(U2) == pytest.approx(float(ro.U), rel=1e-4)


@pytest.mark.parametrize("veh, pol", PAIRS[1:])  # the stateful policy (cstate carried per sample)
def test_batched_paths_agree_with_single_rollouts(veh, pol):
    refs = lissajous_refs(5, seed=1)
    x0s = x0_of(veh, refs)
    sys_ = Quadrotor(veh)
    single = [rollout_jit(sys_, pol, jax.tree_util.tree_map(lambda a: a[i], x0s), refs[i]) for i in range(5)]  # noqa: B023 - called within this iteration
    full = rollout_batch_jit(sys_, pol, x0s, refs, chunk=None)  # structure of arrays, one scan
    chunked = rollout_batch_jit(sys_, pol, x0s, refs, chunk=2)  # 3 chunks, one padded
    E, U = rollout_cost_batch_jit(sys_, pol, x0s, refs, chunk=2)
    for i, s in enumerate(single):
        for b in (full, chunked):
            np.testing.assert_allclose(b.xs.p[i], s.xs.p, atol=1e-4)
            np.testing.assert_allclose(b.us[i], s.us, atol=1e-3)
            assert float(b.E[i]) == pytest.approx(float(s.E), rel=1e-4, abs=1e-6)
        assert float(E[i]) == pytest.approx(float(s.E), rel=1e-4, abs=1e-6)
        assert float(U[i]) == pytest.approx(float(s.U), rel=1e-4, abs=1e-6)


def test_tracking_part_dominates_g_at_rho_10_on_lissajous():
    """D = 1e-3 I keeps rho E >= g / 2 at rho = 10 on the paper's minimum-jerk Lissajous
    references (amplitudes from the paper's intervals, fixed seed), for both policies on the PX4 SIH
    vehicle (lag, saturation and drag on)."""
    refs = lissajous_refs(6, seed=0)
    x0s = x0_of(PX4_SIH, refs)
    for pol in (SE3Policy(PX4_SIH), PX4CascadePolicy(PX4_SIH)):
        E, U = rollout_cost_batch_jit(Quadrotor(PX4_SIH), pol, x0s, refs)
        frac = np.asarray(10 * E / (10 * E + U))
        print(type(pol).__name__, "rho E / g:", np.round(frac, 3))
        assert np.all(frac >= 0.5)


def test_gradient_through_px4_cascade_rollout_is_finite():
    veh, pol = PX4_SIH, PX4CascadePolicy(PX4_SIH)
    r = jnp.asarray(min_jerk_rest_to_rest([0, 0, 0], [0.8, -0.4, 0.3], 0.0, 0.5, T=1.0))
    g = jax.jit(jax.grad(lambda r: rollout(Quadrotor(veh), pol, hover_state(veh), r).g(10.0)))(r)
    assert g.shape == r.shape and bool(jnp.all(jnp.isfinite(g)))
    assert float(jnp.max(jnp.abs(g))) > 0


def test_se3_gradient_matches_finite_differences():
    """jax.grad of g through the SE(3) closed loop (lag, saturation, drag on) against a central
    difference along a random direction, in float64."""
    with enable_x64():
        veh, pol = PX4_SIH, SE3Policy(PX4_SIH)
        r = jnp.asarray(min_jerk_rest_to_rest([0, 0, 0], [0.8, -0.4, 0.3], 0.0, 0.5, T=1.0), jnp.float64)
        x0 = hover_state(veh, dtype=jnp.float64)
        f = jax.jit(jax.value_and_grad(lambda r: rollout(Quadrotor(veh), pol, x0, r).g(10.0)))
        _, g = f(r)
        assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.max(jnp.abs(g))) > 0
        d = jnp.asarray(np.random.default_rng(0).normal(size=r.shape))
        eps = 1e-5
        fd = (f(r + eps * d)[0] - f(r - eps * d)[0]) / (2 * eps)
        assert float(jnp.sum(g * d)) == pytest.approx(float(fd), rel=1e-5)


@dataclass(frozen=True)
class PointMass:
    """A 2-D double integrator with a heading, to show rollout() is generic (vmap path)."""

    def step(self, x, u, dt):
        p, v, psi = x
        return (p + dt * v, v + dt * u[:2], psi + dt * u[2])

    def position(self, x):
        return x[0]

    def yaw(self, x):
        return x[2]

    def ref_position(self, r):
        return r[:2]

    def ref_yaw(self, r):
        return r[2]

    def u_hover(self, dtype=jnp.float32):
        return jnp.zeros(3, dtype)


@dataclass(frozen=True)
class PD:
    dt: float = 0.05

    def init(self, x0):
        return jnp.zeros(())

    def act(self, cs, x, r):
        p, v, psi = x
        return jnp.concatenate([4.0 * (r[:2] - p) - 3.0 * v, (2.0 * (r[2] - psi))[None]]), cs + 1


def test_rollout_is_generic_over_system_and_policy():
    refs = jnp.tile(jnp.array([1.0, -1.0, 0.5], jnp.float32), (3, 101, 1)) * jnp.arange(1, 4)[:, None, None]
    x0s = (jnp.zeros((3, 2)), jnp.zeros((3, 2)), jnp.zeros(3))
    ro = rollout_batch_jit(PointMass(), PD(), x0s, refs, CostWeights(D=(1e-3,) * 3))
    assert ro.us.shape == (3, 100, 3)
    np.testing.assert_allclose(ro.xs[0][:, -1], refs[:, -1, :2], atol=1e-2)
    one = rollout_jit(
        PointMass(), PD(), (jnp.zeros(2), jnp.zeros(2), jnp.zeros(())), refs[1], CostWeights(D=(1e-3,) * 3)
    )
    assert float(one.E) == pytest.approx(float(ro.E[1]), rel=1e-5)
    assert float(one.U) == pytest.approx(float(input_cost(one.us, jnp.zeros(3), CostWeights((1e-3,) * 3))), rel=1e-6)


def test_bad_inputs_raise_clear_errors():
    veh, pol = PX4_SIH, SE3Policy(PX4_SIH)
    with pytest.raises(ValueError, match="ref must have shape"):
        rollout(Quadrotor(veh), pol, hover_state(veh), jnp.zeros((14,)))
    with pytest.raises(TypeError, match="policy.dt"):
        rollout(Quadrotor(veh), SE3Policy(veh, dt=None), hover_state(veh), jnp.zeros((3, 14)))
    with pytest.raises(TypeError, match="no method"):
        rollout(object(), pol, hover_state(veh), jnp.zeros((3, 14)))
    with pytest.raises(ValueError, match="D has"):
        input_cost(jnp.zeros((3, 4)), jnp.zeros(4), CostWeights(D=(1.0, 1.0)))
    with pytest.raises(ValueError, match="non-negative"):
        CostWeights(D=(-1.0, 0.0, 0.0, 0.0))
