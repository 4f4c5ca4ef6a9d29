"""planner.ilqr (generic iLQR) and the unicycle's constrained problem for easy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from planner import unicycle as uni
from planner.ilqr import ILQRConfig, ilqr, rollout, total_cost

DT = 0.1
A_DI = np.array([[1.0, DT], [0.0, 1.0]])
B_DI = np.array([[0.5 * DT * DT], [DT]])
Q_DI, R_DI, QF_DI = np.diag([1.0, 0.1]), np.array([[0.05]]), np.diag([50.0, 5.0])


def _lqr_problem():
    f = lambda x, u, t: jnp.asarray(A_DI, jnp.float32) @ x + jnp.asarray(B_DI, jnp.float32) @ u
    target = jnp.array([1.0, 0.0])
    l = lambda x, u, t: (
        (x - target) @ jnp.asarray(Q_DI, jnp.float32) @ (x - target) + u @ jnp.asarray(R_DI, jnp.float32) @ u
    )
    lf = lambda x: (x - target) @ jnp.asarray(QF_DI, jnp.float32) @ (x - target)
    return f, l, lf, target


def _lqr_exact(x0, target, n):
    """The same problem as one least-squares solve in float64: x = Phi x0 + Gamma u."""
    Phi = np.stack([np.linalg.matrix_power(A_DI, t) for t in range(n + 1)])  # (n+1, 2, 2)
    Gam = np.zeros((n + 1, 2, n))
    for t in range(1, n + 1):
        for s in range(t):
            Gam[t, :, s] = (np.linalg.matrix_power(A_DI, t - 1 - s) @ B_DI)[:, 0]
    W = [np.linalg.cholesky(Q_DI).T] * n + [np.linalg.cholesky(QF_DI).T]
    rows, rhs = [], []
    for t in range(n + 1):
        rows.append(W[t] @ Gam[t])
        rhs.append(W[t] @ (target - Phi[t] @ x0))
    rows.append(np.sqrt(R_DI[0, 0]) * np.eye(n))
    rhs.append(np.zeros(n))
    return np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]


def test_ilqr_solves_an_lqr_problem_exactly():
    f, l, lf, target = _lqr_problem()
    n, x0 = 30, jnp.array([0.0, 0.5])
    res = jax.jit(lambda x0: ilqr(f, l, lf, x0, jnp.zeros((n, 1))))(x0)
    assert bool(res.converged) and int(res.iterations) <= 3  # one Newton step, then a check
    np.testing.assert_allclose(res.us[:, 0], _lqr_exact(np.asarray(x0, float), np.asarray(target), n), atol=2e-3)
    np.testing.assert_allclose(res.xs, rollout(f, x0, res.us), atol=1e-6)
    assert float(res.cost) == pytest.approx(float(total_cost(l, lf, res.xs, res.us)), rel=1e-6)


def _parking_problem():
    goal = jnp.array([1.0, 1.0, 0.0])
    system = uni.Unicycle()
    f = lambda x, u, t: system.step(x, u)
    l = lambda x, u, t: 0.01 * (u @ u)
    lf = lambda x: 100.0 * jnp.sum((x - goal) ** 2)
    return f, l, lf, goal


def test_ilqr_reduces_the_cost_and_converges_on_a_nonlinear_problem():
    f, l, lf, goal = _parking_problem()
    x0, us0 = jnp.array([0.0, 0.0, np.pi / 2]), jnp.zeros((30, 2))
    j0 = float(total_cost(l, lf, rollout(f, x0, us0), us0))
    res = jax.jit(lambda x0: ilqr(f, l, lf, x0, us0))(x0)
    assert bool(res.converged)
    assert float(res.cost) < 0.02 * j0
    assert float(jnp.linalg.norm(res.xs[-1] - goal)) < 0.05
    # Too few iterations: not converged, and said so.
    short = jax.jit(lambda x0: ilqr(f, l, lf, x0, us0, ILQRConfig(max_iter=2)))(x0)
    assert not bool(short.converged) and int(short.iterations) == 2
    assert float(res.cost) <= float(short.cost) < j0


def test_ilqr_config_rejects_bad_values():
    with pytest.raises(ValueError):
        ILQRConfig(max_iter=0)
    with pytest.raises(ValueError):
        ILQRConfig(reg_init=0.0)


def test_easy_references_are_easier_to_track_than_polynomials():
    tasks = uni.sample_tasks(jax.random.PRNGKey(42), 4, n_waypoints=1)
    system, policy = uni.Unicycle(), uni.UnicyclePolicy()
    easy = jax.jit(jax.vmap(uni.easy_reference))(tasks)
    assert np.all(np.asarray(easy.converged))
    assert np.all(np.asarray(easy.violation) <= uni.EasyReferenceConfig().constraint_tol)
    np.testing.assert_allclose(easy.ref[:, 0, :3], tasks.x0, atol=1e-6)  # x_0 = r_0
    np.testing.assert_allclose(easy.xbar[:, -1, :3], easy.xbar[:, -1, 3:], atol=2e-3)  # x_N = r_N
    # The goal (a waypoint in the objective) is reached closely by the vehicle.
    assert float(jnp.max(jnp.abs(easy.xbar[:, -1, :2] - tasks.w[:, -1, :2]))) < 0.15
    poly = jax.vmap(uni.polynomial_reference)(tasks)
    roll = jax.jit(jax.vmap(lambda x0, r: uni.closed_loop_rollout(system, policy, x0, r)))
    ro_easy, ro_poly = roll(tasks.x0, easy.ref), roll(tasks.x0, poly)
    g_easy = np.asarray(uni.tracking_cost(ro_easy.E, ro_easy.U, 1.0))
    g_poly = np.asarray(uni.tracking_cost(ro_poly.E, ro_poly.U, 1.0))
    assert np.all(g_easy < g_poly), (g_easy, g_poly)
