"""planner.unicycle: the vehicle, the policy pi_uni (stable sign), the closed loop f_{pi,uni},
and the paper's task recipe."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from planner import unicycle as uni
from planner.rollout import rollout

SYSTEM = uni.Unicycle()
POLICY = uni.UnicyclePolicy()
_rollout = jax.jit(uni.closed_loop_rollout, static_argnums=(0, 1))


def _constant_ref(r, n=uni.N):
    return jnp.tile(jnp.concatenate([jnp.asarray(r, jnp.float32), jnp.zeros(3)]), (n + 1, 1))


def test_rk4_step_follows_the_exact_arc():
    # Constant (v, omega) drives a circle of radius v / omega: x(t) known in closed form.
    v, w, dt = 1.3, 0.7, 0.1
    x = jnp.array([0.2, -0.1, 0.4])
    step = jax.jit(lambda x: SYSTEM.step(x, jnp.array([v, w]), dt))
    for _ in range(20):
        x = step(x)
    T = 20 * dt
    th = 0.4 + w * T
    expect = [0.2 + v / w * (np.sin(th) - np.sin(0.4)), -0.1 - v / w * (np.cos(th) - np.cos(0.4)), th]
    np.testing.assert_allclose(x, expect, atol=1e-5)


def test_pseudo_inverse_is_the_transpose():
    x = jnp.array([0.0, 0.0, 1.1])
    np.testing.assert_allclose(np.linalg.pinv(np.asarray(uni.g_matrix(x))), uni.g_matrix(x).T, atol=1e-6)


@pytest.mark.parametrize(
    "x0, r",
    [
        ((0.0, 0.0, np.pi / 4), (1.0, 1.0, np.pi / 4)),  # offset along the heading
        ((1.0, 2.0, 0.5), (1.0, 2.0, -0.7)),  # heading offset only
        ((0.0, 0.0, 3.0), (0.0, 0.0, -3.0)),  # heading offset across +-pi: wrapping turns 0.28 rad
    ],
)
def test_stable_sign_converges_to_a_constant_reference(x0, r):
    ro = _rollout(SYSTEM, POLICY, jnp.asarray(x0, jnp.float32), _constant_ref(r))
    err = np.asarray(jax.vmap(uni.state_error)(ro.xs, _constant_ref(r)))
    assert np.linalg.norm(err[-1]) < 1e-3 * max(1.0, np.linalg.norm(err[0]))
    assert np.all(np.diff(np.linalg.norm(err, axis=1)) <= 1e-6)  # monotone decrease
    if x0[2] == 3.0:  # the short way round: the heading never goes near 0
        assert np.all(np.abs(ro.xs[:, 2]) > 2.5)


def test_heading_offset_with_lateral_error_stays_bounded():
    # The unicycle cannot move sideways: the along-track and heading errors vanish, a lateral
    # error stays (bounded, not growing).
    r = (1.0, 0.5, 0.0)
    ro = _rollout(SYSTEM, POLICY, jnp.array([0.0, 0.0, 0.3]), _constant_ref(r))
    err = np.asarray(jax.vmap(uni.state_error)(ro.xs, _constant_ref(r)))
    assert abs(err[-1, 0]) < 1e-3 and abs(err[-1, 2]) < 1e-3
    assert np.linalg.norm(err[-1]) < np.linalg.norm(err[0])


@dataclasses.dataclass(frozen=True)
class PrintedSignPolicy:
    """The sign the paper prints: g^dagger (r_dot + K_p (x - r))."""

    dt: float = uni.DT

    def init(self, x0):
        return ()

    def act(self, cstate, x, r_t):
        return uni.g_matrix(x).T @ (r_t[3:] - 2.0 * uni.state_error(x, r_t)), cstate


def test_printed_sign_diverges():
    r = (1.0, 1.0, np.pi / 4)
    ro = _rollout(SYSTEM, PrintedSignPolicy(), jnp.array([0.5, 0.5, np.pi / 4 + 0.1]), _constant_ref(r))
    err = np.asarray(jax.vmap(uni.state_error)(ro.xs, _constant_ref(r)))
    assert np.linalg.norm(err[-1]) > 20 * np.linalg.norm(err[0])


def test_feasible_reference_is_tracked_exactly_and_cost_reads_out():
    # A reference that is the vehicle's own motion under (v, omega) from x0: zero error, and U is
    # the input cost of the feed-forward.
    v, w = 0.8, 0.5
    xs = [jnp.array([0.3, 0.2, 0.1])]
    for _ in range(uni.N):
        xs.append(SYSTEM.step(xs[-1], jnp.array([v, w])))
    xs = jnp.stack(xs)
    rdot = jnp.stack([v * jnp.cos(xs[:, 2]), v * jnp.sin(xs[:, 2]), jnp.full(xs.shape[0], w)], 1)
    ref = jnp.concatenate([xs, rdot], axis=1)
    ro = _rollout(SYSTEM, POLICY, xs[0], ref)
    assert float(ro.E) < 1e-6
    np.testing.assert_allclose(ro.us, jnp.tile(jnp.array([v, w]), (uni.N, 1)), atol=1e-2)
    assert float(ro.U) == pytest.approx(uni.N * (0.01 * v * v + 0.01 * w * w), rel=2e-2)
    assert float(uni.tracking_cost(ro.E, ro.U, 10.0)) == pytest.approx(10 * float(ro.E) + float(ro.U))
    # The same through planner.rollout directly with R.
    ro2 = rollout(SYSTEM, POLICY, xs[0], ref, SYSTEM.cost_weights)
    np.testing.assert_allclose(ro2.E, ro.E, atol=1e-7)


def test_closed_loop_step_integrates_the_reference():
    xbar = jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    dr = jnp.array([0.5, 0.0, 0.2])
    step = jax.jit(lambda xb: uni.closed_loop_step(POLICY, xb, dr))
    for _ in range(10):
        xbar = step(xbar)
    np.testing.assert_allclose(xbar[3:], 10 * uni.DT * np.asarray(dr), atol=1e-5)  # dr/dt = Delta r
    # The heading feed-forward is exact (theta_0 = r_theta,0); the vehicle turns as it drives,
    # so it drifts north of the pure-east reference and falls slightly behind it.
    assert float(xbar[2]) == pytest.approx(0.2, abs=1e-5)
    assert 0.45 < float(xbar[0]) < 0.5 and 0.02 < float(xbar[1]) < 0.08
    rest = uni.closed_loop_step(POLICY, jnp.array([1.0, 2.0, 0.3, 1.0, 2.0, 0.3]), jnp.zeros(3))
    np.testing.assert_allclose(rest, [1.0, 2.0, 0.3, 1.0, 2.0, 0.3], atol=1e-6)


def test_sample_tasks_follow_the_recipe():
    tasks = uni.sample_tasks(jax.random.PRNGKey(0), 200, n_waypoints=2)
    x0, w = np.asarray(tasks.x0), np.asarray(tasks.w)
    assert tasks.steps == (17, 33, 50)
    assert np.all((x0[:, :2] >= 0) & (x0[:, :2] <= 2))
    assert np.all((x0[:, 2] >= 0) & (x0[:, 2] <= np.pi))
    goal = w[:, -1]
    assert np.all((goal[:, :2] >= 1) & (goal[:, :2] <= 3)) and np.all(goal[:, 2] == 0)
    # intermediate waypoints on the segment start -> goal, in order
    d = goal[:, None, :2] - x0[:, None, :2]
    lam = np.sum((w[:, :2, :2] - x0[:, None, :2]) * d, -1) / np.sum(d * d, -1)
    np.testing.assert_allclose(x0[:, None, :2] + lam[..., None] * d, w[:, :2, :2], atol=1e-5)
    assert np.all((lam >= 0) & (lam <= 1)) and np.all(lam[:, 0] <= lam[:, 1])


def test_polynomial_reference_passes_the_task_points():
    task = jax.tree.map(lambda x: x[0], uni.sample_tasks(jax.random.PRNGKey(1), 1))
    ref = jax.jit(uni.polynomial_reference)(task)
    assert ref.shape == (uni.N + 1, 6)
    np.testing.assert_allclose(ref[0, :3], task.x0, atol=1e-5)
    np.testing.assert_allclose(ref[np.array(task.steps), :3], task.w, atol=1e-4)
    np.testing.assert_allclose(ref[0, 3:], 0.0, atol=1e-5)  # at rest at both ends
    np.testing.assert_allclose(ref[-1, 3:], 0.0, atol=1e-4)


def test_bad_parameters_are_rejected():
    with pytest.raises(ValueError, match="positive gains"):
        uni.UnicyclePolicy(kp=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="dt"):
        uni.Unicycle(dt=0.0)
