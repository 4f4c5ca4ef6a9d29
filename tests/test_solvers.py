"""planner.solvers' progress rule: it stops exactly where its definition says, changes no iterate
before that, and behaves the same alone and in a batch."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from planner.solvers import PLANNING_SOLVER, SolverConfig, minimise

# Ill-conditioned (curvatures 1e-4 .. 1) with a quartic: L-BFGS gains quickly, then crawls along the
# flat directions, which is where a progress rule is meant to stop it. The constant keeps |f| away
# from 0 so that the relative threshold means something.
_C = jnp.logspace(-4, 0, 30)
_F = lambda x: jnp.sum(_C * (x - 1.0) ** 2) + 0.01 * jnp.sum(x**4) + 1.0
_X0 = -jnp.ones(30)
P, RTOL = 10, 1e-3


def _solve(config: SolverConfig):
    return jax.jit(lambda x: minimise(_F, x, config))(_X0)


@pytest.mark.parametrize("name", ["lbfgs", "lbfgsb"])
def test_the_progress_rule_stops_at_the_first_iteration_that_meets_it(name):
    plain = SolverConfig(name=name, tol=1e-9, maxiter=100)
    ruled = dataclasses.replace(plain, progress_window=P, progress_rtol=RTOL)
    res = _solve(ruled)
    k = int(res.iterations)
    assert P <= k < 100 and bool(res.stalled) and bool(res.converged)
    # the rule changes when the solver stops, never its iterates: the gradient rule alone, capped
    # at k, reaches the same point
    same = _solve(dataclasses.replace(plain, maxiter=k))
    assert int(same.iterations) == k and not bool(same.stalled)
    np.testing.assert_allclose(np.asarray(res.x), np.asarray(same.x), rtol=0, atol=1e-6)
    # f_{k-P} - f_k <= rtol |f_k| holds at k and not at k - 1 (which would have stopped it there)
    f = {i: float(_solve(dataclasses.replace(plain, maxiter=i)).value) for i in (k - 1 - P, k - P, k - 1)}
    f[k] = float(res.value)
    met = lambda i: f[i - P] - f[i] <= RTOL * abs(f[i])
    assert met(k) and not met(k - 1)
    # without the rule the same problem runs on (the rule is what stopped it)
    assert int(_solve(plain).iterations) > k


def test_the_progress_rule_is_the_same_alone_and_in_a_batch():
    cfg = SolverConfig(tol=1e-9, progress_window=P, progress_rtol=RTOL)
    x0s = jnp.stack([_X0, 0.5 * _X0, jnp.zeros(30)])
    batch = jax.jit(jax.vmap(lambda x: minimise(_F, x, cfg)))(x0s)
    for i in range(3):
        one = jax.jit(lambda x: minimise(_F, x, cfg))(x0s[i])
        assert int(batch.iterations[i]) == int(one.iterations)
        assert bool(batch.stalled[i]) == bool(one.stalled)
        # float32 reductions batch differently, and x is loose along the flat directions
        # (curvature 1e-4): the same objective value
        np.testing.assert_allclose(float(batch.value[i]), float(one.value), rtol=1e-5)


def test_progress_rule_configuration_is_checked():
    assert PLANNING_SOLVER.progress and PLANNING_SOLVER.name == "lbfgs" and PLANNING_SOLVER.maxiter == 100
    assert not SolverConfig().progress  # the bare solver: gradient rule and cap only
    with pytest.raises(ValueError, match="go together"):
        SolverConfig(progress_window=10)
    with pytest.raises(ValueError, match="go together"):
        SolverConfig(progress_rtol=1e-3)
    with pytest.raises(ValueError, match=">= 0"):
        SolverConfig(progress_window=-1, progress_rtol=1e-3)
    with pytest.raises(ValueError, match="pgd"):
        SolverConfig(name="pgd", progress_window=10, progress_rtol=1e-3)
