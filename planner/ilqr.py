"""Iterative LQR (Li and Todorov 2004) in JAX: lax.scan passes, lax.while_loop iterations.

Problem:  minimise  sum_{t=0}^{N-1} l(x_t, u_t, t) + l_N(x_N)  s.t.  x_{t+1} = f(x_t, u_t, t),
x_0 given. Each iteration linearises f (Jacobians A_t, B_t; second derivatives of f are dropped,
which is what makes it iLQR rather than DDP), takes the exact second-order expansion of the cost,
runs the Riccati backward pass with a Levenberg-Marquardt term ``reg * I`` on Q_uu, and a forward
pass with the feedback law u = u_bar + alpha k + K (x - x_bar). All step sizes alpha in
``1, 1/2, ..., 1/2^(n-1)`` are rolled out at once (vmap) and the largest with a sufficient
decrease (Armijo ratio of actual to predicted reduction) is kept; when none is, reg grows by
``reg_factor`` and the pass is repeated, otherwise reg shrinks. Converged when an accepted step
lowers the cost by less than ``tol * (1 + |J|)``.

Everything is pure and jit-able: pass the functions, call ``ilqr`` inside ``jax.jit`` (closures
over traced arrays, such as augmented-Lagrangian multipliers, are fine) and ``vmap`` over x_0 or
the data the closures capture. The paper's unicycle problem (eq. uni-ocp) that uses it is
``planner.unicycle.easy_reference``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class ILQRConfig:
    """Solver settings (hashable, static)."""

    max_iter: int = 100
    tol: float = 1e-6  # relative cost decrease at which an accepted step counts as converged
    reg_init: float = 1e-6
    reg_min: float = 1e-9
    reg_max: float = 1e8  # giving up: the backward pass cannot be made well posed
    reg_factor: float = 10.0
    n_line_search: int = 8  # alphas 1, 1/2, ..., 1/2^(n-1)
    armijo: float = 1e-4  # accepted if actual reduction >= armijo * predicted reduction

    def __post_init__(self):
        if self.max_iter < 1 or self.n_line_search < 1:
            raise ValueError("ILQRConfig: max_iter and n_line_search must be >= 1")
        if not (0 < self.reg_min <= self.reg_init <= self.reg_max and self.reg_factor > 1):
            raise ValueError("ILQRConfig: need 0 < reg_min <= reg_init <= reg_max, reg_factor > 1")


class ILQRResult(NamedTuple):
    xs: jax.Array  # (N+1, n)
    us: jax.Array  # (N, m)
    cost: jax.Array  # J at (xs, us)
    iterations: jax.Array  # number of backward/forward passes made
    converged: jax.Array  # bool


Dynamics = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
StageCost = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
TerminalCost = Callable[[jax.Array], jax.Array]


def rollout(dynamics: Dynamics, x0: jax.Array, us: jax.Array) -> jax.Array:
    """Open-loop states x_{0:N} (N+1, n) under inputs u_{0:N-1}."""

    def body(x, tu):
        t, u = tu
        xn = dynamics(x, u, t)
        return xn, xn

    ts = jnp.arange(us.shape[0])
    _, xs = jax.lax.scan(body, x0, (ts, us))
    return jnp.concatenate([x0[None], xs], axis=0)


def total_cost(stage_cost: StageCost, terminal_cost: TerminalCost, xs, us) -> jax.Array:
    ts = jnp.arange(us.shape[0])
    return jnp.sum(jax.vmap(stage_cost)(xs[:-1], us, ts)) + terminal_cost(xs[-1])


def _linearise(dynamics, stage_cost, terminal_cost, xs, us):
    ts = jnp.arange(us.shape[0])
    A, B = jax.vmap(jax.jacfwd(dynamics, argnums=(0, 1)))(xs[:-1], us, ts)
    lx, lu = jax.vmap(jax.grad(stage_cost, argnums=(0, 1)))(xs[:-1], us, ts)
    (lxx, lxu), (_, luu) = jax.vmap(jax.hessian(stage_cost, argnums=(0, 1)))(xs[:-1], us, ts)
    vx = jax.grad(terminal_cost)(xs[-1])
    vxx = jax.hessian(terminal_cost)(xs[-1])
    return A, B, lx, lu, lxx, jnp.swapaxes(lxu, -1, -2), luu, vx, vxx


def _backward(lin, reg):
    """Riccati recursion; returns gains k (N, m), K (N, m, n), the predicted reduction terms
    (sum k^T Q_u, sum 1/2 k^T Q_uu k) and whether every Q_uu + reg I was positive definite."""
    A, B, lx, lu, lxx, lux, luu, vx, vxx = lin
    m = B.shape[-1]

    def body(carry, z):
        vx, vxx, d1, d2, ok = carry
        a, b, qx_, qu_, qxx_, qux_, quu_ = z
        qx = qx_ + a.T @ vx
        qu = qu_ + b.T @ vx
        qxx = qxx_ + a.T @ vxx @ a
        qux = qux_ + b.T @ vxx @ a
        quu = quu_ + b.T @ vxx @ b
        quu = 0.5 * (quu + quu.T) + reg * jnp.eye(m, dtype=quu.dtype)
        ok = ok & (jnp.linalg.eigvalsh(quu)[0] > 0)
        sol = jnp.linalg.solve(quu, jnp.concatenate([qu[:, None], qux], axis=1))
        k, K = -sol[:, 0], -sol[:, 1:]
        vx = qx + K.T @ quu @ k + K.T @ qu + qux.T @ k
        vxx = qxx + K.T @ quu @ K + K.T @ qux + qux.T @ K
        vxx = 0.5 * (vxx + vxx.T)
        return (vx, vxx, d1 + k @ qu, d2 + 0.5 * k @ quu @ k, ok), (k, K)

    init = (vx, vxx, jnp.zeros((), vx.dtype), jnp.zeros((), vx.dtype), jnp.array(True))
    (_, _, d1, d2, ok), (k, K) = jax.lax.scan(body, init, (A, B, lx, lu, lxx, lux, luu), reverse=True)
    return k, K, d1, d2, ok


def _forward(dynamics, xs, us, k, K, alpha):
    def body(x, z):
        t, xb, ub, kt, Kt = z
        u = ub + alpha * kt + Kt @ (x - xb)
        return dynamics(x, u, t), (x, u)

    ts = jnp.arange(us.shape[0])
    xN, (xs_new, us_new) = jax.lax.scan(body, xs[0], (ts, xs[:-1], us, k, K))
    return jnp.concatenate([xs_new, xN[None]], axis=0), us_new


def ilqr(
    dynamics: Dynamics,
    stage_cost: StageCost,
    terminal_cost: TerminalCost,
    x0: jax.Array,
    us_init: jax.Array,
    config: ILQRConfig = ILQRConfig(),
) -> ILQRResult:
    """Solve the problem in the module docstring from the input guess ``us_init`` (N, m)."""
    x0 = jnp.asarray(x0)
    us_init = jnp.asarray(us_init, x0.dtype)
    if us_init.ndim != 2:
        raise ValueError(f"us_init must have shape (N, m), got {us_init.shape}")
    alphas = 0.5 ** jnp.arange(config.n_line_search, dtype=x0.dtype)
    cost = lambda xs, us: total_cost(stage_cost, terminal_cost, xs, us)

    xs0 = rollout(dynamics, x0, us_init)
    j0 = cost(xs0, us_init)

    def cond(s):
        xs, us, j, reg, it, conv = s
        return (~conv) & (it < config.max_iter) & (reg <= config.reg_max) & jnp.isfinite(j)

    def body(s):
        xs, us, j, reg, it, conv = s
        lin = _linearise(dynamics, stage_cost, terminal_cost, xs, us)
        k, K, d1, d2, ok = _backward(lin, reg)
        trial_x, trial_u = jax.vmap(lambda a: _forward(dynamics, xs, us, k, K, a))(alphas)
        trial_j = jax.vmap(cost)(trial_x, trial_u)
        predicted = -(alphas * d1 + alphas**2 * d2)  # > 0 for a descent direction
        actual = j - trial_j
        good = ok & jnp.isfinite(trial_j) & (actual > 0) & (actual >= config.armijo * predicted)
        accept = jnp.any(good)
        i = jnp.argmax(good)  # first (largest) acceptable alpha
        new_j = jnp.where(accept, trial_j[i], j)
        xs = jnp.where(accept, trial_x[i], xs)
        us = jnp.where(accept, trial_u[i], us)
        conv = accept & ((j - new_j) < config.tol * (1.0 + jnp.abs(j)))
        # A step too small to count is also convergence if the model predicts nothing more.
        conv = conv | (ok & (jnp.abs(d1) < config.tol * (1.0 + jnp.abs(j))))
        reg = jnp.where(accept, jnp.maximum(reg / config.reg_factor, config.reg_min), reg * config.reg_factor)
        return xs, us, new_j, reg, it + 1, conv

    init = (xs0, us_init, j0, jnp.asarray(config.reg_init, x0.dtype), jnp.array(0), jnp.array(False))
    xs, us, j, _, it, conv = jax.lax.while_loop(cond, body, init)
    return ILQRResult(xs=xs, us=us, cost=j, iterations=it, converged=conv)
