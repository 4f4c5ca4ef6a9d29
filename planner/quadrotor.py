"""The paper's quadrotor model f_q (eq. quad_dynamics), with the imperfections of a real vehicle.

Arrays are component-first (planner.geometry): one sample is p (3,), R (3, 3), c (), and the same
code runs on a batch in the trailing axes (p (3, B), R (3, 3, B), c (B,), u (4, B)).

State x = (p, v, R, c, w): position p and velocity v (world ENU), attitude R in SO(3)
(world-from-body, body FLU), and the *actual* collective thrust c (mass-normalised, m/s^2) and
body rates w (rad/s), which lag the commands. Input u = (c_cmd, wx, wy, wz), an array of 4.

    p' = v
    v' = R e3 c + g - (drag / m) v          g = (0, 0, -9.81)
    R' = R [w]x
    c' = (sat(c_cmd) - c) / tau_thrust      (c = sat(c_cmd) when tau_thrust = 0)
    w' = (sat(w_cmd) - w) / tau_rate        (w = sat(w_cmd) when tau_rate = 0; per body axis)

Discretisation (``step``): the input is held over dt (zero-order hold). The lags are linear with a
constant input, so c(s) = u + (c_0 - u) exp(-s / tau) is *exact* on the step and is evaluated in
closed form inside the integrator: the stiff 5 ms lag at dt = 10 ms is no longer stiff. (p, v, R)
are integrated by classical RK4 with those exact c(s), w(s), on sub-steps no longer than the
shortest lag time constant (one sub-step for PX4 SIH at 100 Hz, two for the hummingbird).
R is integrated in the embedding R^{3x3} and projected back onto SO(3) after every step by one
Gram-Schmidt step on its columns (planner.geometry.orthonormalize): RK4 leaves R off SO(3) by
O(h^5), which that step removes to rounding, and it is smooth (differentiable).
Saturation acts on the command, so the lagged actual values stay inside the limits too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp

from planner import geometry as geo
from planner import reference as ref
from planner.params import QuadParams


class QuadState(NamedTuple):
    """x = (p (3,), v (3,), R (3, 3) world-from-body, c () actual thrust m/s^2, w (3,) actual rates)."""

    p: jnp.ndarray
    v: jnp.ndarray
    R: jnp.ndarray
    c: jnp.ndarray
    w: jnp.ndarray


def u_hover(params: QuadParams, dtype=jnp.float32):
    """Hover input u_hover = (g, 0, 0, 0)."""
    return jnp.array([params.gravity, 0.0, 0.0, 0.0], dtype)


def hover_state(params: QuadParams, p=(0.0, 0.0, 0.0), yaw=0.0, dtype=jnp.float32) -> QuadState:
    """At rest at p with heading yaw, thrust at hover (c = g), zero rates."""
    p = jnp.asarray(p, dtype)
    if p.shape != (3,):
        raise ValueError(f"p must have shape (3,), got {p.shape}")
    return QuadState(
        p=p,
        v=jnp.zeros(3, dtype),
        R=geo.rot_z(jnp.asarray(yaw, dtype)),
        c=jnp.asarray(params.gravity, dtype),
        w=jnp.zeros(3, dtype),
    )


def saturate(params: QuadParams, u):
    """Apply the thrust and body-rate limits to a command u = (c, wx, wy, wz)."""
    c = jnp.clip(u[0], params.c_min, params.c_max)
    w = geo.clip(u[1:4], tuple(-r for r in params.rate_max), params.rate_max)
    return c, w


def _lag(x0, target, tau: float, s):
    """Exact first-order lag response at time s into a ZOH step (tau = 0: no lag)."""
    if tau == 0.0:
        return target + 0.0 * x0
    return target + (x0 - target) * jnp.exp(-s / tau)


def n_substeps(params: QuadParams, dt: float) -> int:
    """RK4 sub-steps per control step: sub-step <= the shortest non-zero lag time constant."""
    taus = [t for t in (params.tau_thrust, *params.tau_rates) if t > 0]
    return max(1, math.ceil(dt / min(taus) - 1e-9)) if taus else 1


def step(params: QuadParams, x: QuadState, u, dt: float) -> QuadState:
    """x_{t+1} = f_q(x_t, u_t) over one control period dt (ZOH input), see the module docstring."""
    dt = float(dt)
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    u = jnp.asarray(u)
    c_cmd, w_cmd = saturate(params, u)
    k_drag = params.drag / params.mass
    g = (0.0, 0.0, -params.gravity)

    def thrust(s):
        return _lag(x.c, c_cmd, params.tau_thrust, s)

    taus = params.tau_rates

    def rates(s):
        if taus[0] == taus[1] == taus[2]:
            return _lag(x.w, w_cmd, taus[0], s)
        # per axis (component-first: axis 0 is the body axis, any trailing axes a batch)
        return jnp.stack([_lag(x.w[k], w_cmd[k], taus[k], s) for k in range(3)], axis=0)

    def f(s, p, v, R):
        dv = geo.offset(R[:, 2] * thrust(s) - k_drag * v, g)
        return v, dv, geo.mul_hat(R, rates(s))

    n = n_substeps(params, dt)
    h = dt / n
    p, v, R = x.p, x.v, x.R
    for i in range(n):  # n is static and small (1-2): unrolled
        s0 = i * h
        k1 = f(s0, p, v, R)
        k2 = f(s0 + h / 2, p + h / 2 * k1[0], v + h / 2 * k1[1], R + h / 2 * k1[2])
        k3 = f(s0 + h / 2, p + h / 2 * k2[0], v + h / 2 * k2[1], R + h / 2 * k2[2])
        k4 = f(s0 + h, p + h * k3[0], v + h * k3[1], R + h * k3[2])
        p = p + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        R = R + h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
    R = geo.orthonormalize(R)
    return QuadState(p=p, v=v, R=R, c=thrust(dt), w=rates(dt))


def derivatives(params: QuadParams, x: QuadState, u):
    """Continuous-time (p', v', R') at x under u with the lags bypassed (the paper's model with
    drag): used to cross-check against a rigid-body simulator's derivatives."""
    c, w = saturate(params, jnp.asarray(u))
    dv = geo.offset(x.R[:, 2] * c - params.drag / params.mass * x.v, (0.0, 0.0, -params.gravity))
    return x.v, dv, geo.mul_hat(x.R, w)


@dataclass(frozen=True)
class Quadrotor:
    """The quadrotor as a *system* for planner.rollout: step, read-outs for the cost, u_hover."""

    component_first = True  # batches may sit in trailing axes (planner.rollout)

    params: QuadParams

    def step(self, x: QuadState, u, dt: float) -> QuadState:
        return step(self.params, x, u, dt)

    def position(self, x: QuadState):
        return x.p

    def yaw(self, x: QuadState):
        return geo.yaw_of(x.R)

    def ref_position(self, r):
        return r[ref.POS]

    def ref_yaw(self, r):
        return r[ref.YAW]

    def u_hover(self, dtype=jnp.float32):
        return u_hover(self.params, dtype)

    def hover_state(self, p=(0.0, 0.0, 0.0), yaw=0.0, dtype=jnp.float32) -> QuadState:
        return hover_state(self.params, p, yaw, dtype)
