"""The paper's unicycle example (section 'Unicycle Control').

Vehicle: x = (x1, x2, theta), u = (v, omega),  dx/dt = g(x) u,  g(x) = [[cos theta, 0],
[sin theta, 0], [0, 1]]; f_uni is its RK4 discretisation with u held over a step.

Time step: the paper does not give one. We use dt = 0.1 s and N = 50 steps (a 5 s horizon): the
paper's problems go from [0, 2]^2 to [1, 3]^2 (at most 3 sqrt(2) ~ 4.2 m), i.e. below 1 m/s on
average, well within what the feedback below tracks at dt = 0.1 s.

Policy: pi_uni(x, r) = g(x)^dagger (r_dot + K_p (r - x)), heading error wrapped to (-pi, pi].
The paper prints K_p (x - r): with K_p > 0 that is positive feedback and the error grows
exponentially; the stable sign (r - x) is used here. Since g^T g = I, g^dagger = g^T:
v = cos(theta) e_1 + sin(theta) e_2 and omega = e_3, with e = r_dot + K_p (r - x).
K_p = diag(2, 2, 2) 1/s by default (not given in the paper). The vehicle cannot move sideways:
along-track and heading errors decay at rate K_p, a pure lateral error is not corrected.

Reference sample r_t (6,) = (x1, x2, theta, dx1/dt, dx2/dt, dtheta/dt): the reference state and
its time derivative (the feed-forward r_dot). A window r_{0:N} has shape (N+1, 6).

Tracking cost (paper eq. pi-tracking): g = rho * E + U with
E = sum_{t=0}^{N} |x_t - r_t|^2 (position and wrapped heading), U = sum_{t=0}^{N-1} u_t^T R u_t,
R = diag(0.01, 0.01) by default (``Unicycle.input_weight``; the unicycle's 'hover' input is 0).

Closed loop as a system (paper eq. uni-cts-dyn): xbar = (x, r) in R^6, input Delta r = r_dot,
dx/dt = g(x) g(x)^dagger (Delta r + K_p (r - x)), dr/dt = Delta r; f_{pi,uni} is its RK4
discretisation with Delta r held over a step (the policy acts continuously inside the step,
as in the paper; ``closed_loop_rollout`` (planner.rollout) holds u over the step instead; on
the easy references below the two state trajectories differ by under 1 mm).

The constrained problem for easy references (eq. uni-ocp) and the paper's data recipe are at the
end of this module; the generic solver is ``planner.ilqr``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from planner import polynomials as poly
from planner.cost import CostWeights
from planner.geometry import wrap_angle
from planner.ilqr import ILQRConfig, ilqr
from planner.rollout import rollout

DT = 0.1  # [s]
N = 50  # steps: 5 s horizon


def g_matrix(x: jax.Array) -> jax.Array:
    """g(x) (3, 2) of dx/dt = g(x) u."""
    c, s = jnp.cos(x[2]), jnp.sin(x[2])
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.array([[c, z], [s, z], [z, o]])


def state_error(x: jax.Array, r: jax.Array) -> jax.Array:
    """r - x for (x1, x2, theta) with the heading difference wrapped."""
    e = r[:3] - x[:3]
    return e.at[2].set(wrap_angle(e[2]))


def _rk4(f, x, dt):
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


@dataclasses.dataclass(frozen=True)
class Unicycle:
    """The vehicle f_uni and its cost read-outs (hashable; a static argument to jit).

    dt: default step [s]; input_weight: diagonal of R in u^T R u, for (v, omega)."""

    dt: float = DT
    input_weight: tuple[float, float] = (0.01, 0.01)
    state_dim: ClassVar[int] = 3
    input_dim: ClassVar[int] = 2

    def __post_init__(self):
        if not self.dt > 0:
            raise ValueError(f"Unicycle.dt must be positive, got {self.dt}")
        if len(self.input_weight) != 2 or min(self.input_weight) < 0:
            raise ValueError(f"Unicycle.input_weight must be two non-negative weights, got {self.input_weight}")

    def derivative(self, x, u):
        """dx/dt = g(x) u."""
        return g_matrix(x) @ u

    def step(self, x, u, dt=None):
        """x_{t+1} = f_uni(x_t, u_t): RK4 over dt (default self.dt) with u held."""
        dt = self.dt if dt is None else dt
        return _rk4(lambda y: self.derivative(y, u), x, dt)

    def u_hover(self, dtype=None):
        """The input whose deviation is penalised from: zero for the unicycle."""
        return jnp.zeros(2, dtype)

    # Read-outs planner.rollout uses for E (a reference row r_t is (x1, x2, theta, r_dot)).
    def position(self, x):
        return x[:2]

    def yaw(self, x):
        return x[2]

    def ref_position(self, r):
        return r[:2]

    def ref_yaw(self, r):
        return r[2]

    @property
    def cost_weights(self) -> CostWeights:
        """R as planner.cost.CostWeights, for planner.rollout.rollout(..., weights)."""
        return CostWeights(D=self.input_weight)

    def tracking_error(self, x, r_t):
        """|x - r|^2 with the heading difference wrapped (E's summand)."""
        e = state_error(x, r_t)
        return e @ e

    def input_cost(self, u):
        """u^T R u (U's summand)."""
        return u @ (jnp.asarray(self.input_weight) * u)


@dataclasses.dataclass(frozen=True)
class UnicyclePolicy:
    """pi_uni(x, r) = g(x)^dagger (r_dot + K_p (r - x)) (stable sign; see module docstring).

    kp: diagonal of K_p for (x1, x2, theta) [1/s]; dt: the control period it runs at [s].
    The controller has no memory: the cstate is ()."""

    kp: tuple[float, float, float] = (2.0, 2.0, 2.0)
    dt: float = DT

    def __post_init__(self):
        if len(self.kp) != 3 or min(self.kp) <= 0:
            raise ValueError(f"UnicyclePolicy.kp must be three positive gains, got {self.kp}")
        if not self.dt > 0:
            raise ValueError(f"UnicyclePolicy.dt must be positive, got {self.dt}")

    def init(self, x0):
        return ()

    def command(self, x, r, r_dot):
        """Continuous-time law u = g(x)^T (r_dot + K_p wrap(r - x))."""
        return g_matrix(x).T @ (r_dot + jnp.asarray(self.kp) * state_error(x, r))

    def act(self, cstate, x, r_t):
        """(u, cstate) for the reference sample r_t = (x1, x2, theta, dx1, dx2, dtheta)."""
        return self.command(x, r_t[:3], r_t[3:6]), cstate


def closed_loop_derivative(policy: UnicyclePolicy, xbar, dr):
    """f^cts_{pi,uni}(xbar, Delta r) for xbar = (x, r) (6,), Delta r = r_dot (3,)."""
    x, r = xbar[:3], xbar[3:]
    u = policy.command(x, r, dr)
    return jnp.concatenate([g_matrix(x) @ u, dr])


def closed_loop_step(policy: UnicyclePolicy, xbar, dr, dt: float = DT):
    """xbar_{t+1} = f_{pi,uni}(xbar_t, Delta r_t): RK4 with Delta r held over the step."""
    return _rk4(lambda y: closed_loop_derivative(policy, y, dr), xbar, dt)


def closed_loop_rollout(system: Unicycle, policy: UnicyclePolicy, x0, ref):
    """Sampled closed loop u_t = pi(x_t, r_t) held over policy.dt, via planner.rollout.rollout
    with R = system.input_weight: returns Rollout(xs (N+1, 3), us (N, 2), E, U)."""
    return rollout(system, policy, x0, ref, system.cost_weights)


def tracking_cost(E, U, rho):
    """g_{rho, pi_uni} = rho E + U."""
    return rho * E + U


# --------------------------------------------------------------------------------------------
# The paper's data recipe and the constrained problem for 'easy' references (eq. uni-ocp)
# --------------------------------------------------------------------------------------------


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class UnicycleTask:
    """A waypoint problem: start state x0 = (x1, x2, theta) (3,), waypoint states w (M, 3) at
    the time steps ``steps`` (static; the last is the goal at step N)."""

    x0: jax.Array
    w: jax.Array
    steps: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))


def waypoint_steps(n_waypoints: int, n_steps: int = N) -> tuple[int, ...]:
    """Intermediate waypoints equally spaced in time, then the goal at step N."""
    if n_waypoints < 0:
        raise ValueError(f"n_waypoints must be >= 0, got {n_waypoints}")
    return tuple(round(n_steps * (k + 1) / (n_waypoints + 1)) for k in range(n_waypoints)) + (n_steps,)


def sample_task(key: jax.Array, n_waypoints: int = 1, n_steps: int = N) -> UnicycleTask:
    """The paper's recipe: start position ~ U[0, 2]^2, goal position ~ U[1, 3]^2, start heading
    ~ U[0, pi], goal heading 0; each intermediate waypoint a convex combination
    lambda start + (1 - lambda) goal with lambda ~ U(0, 1) (sorted so the waypoints progress
    towards the goal). The paper does not say what heading an intermediate waypoint has: we use
    the same convex combination of the start and goal headings. vmap over keys for batches."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    start = jax.random.uniform(k1, (2,), minval=0.0, maxval=2.0)
    goal = jax.random.uniform(k2, (2,), minval=1.0, maxval=3.0)
    th0 = jax.random.uniform(k3, (), minval=0.0, maxval=jnp.pi)
    lam = jnp.sort(jax.random.uniform(k4, (n_waypoints,)))[::-1]  # weight on the start
    x0 = jnp.concatenate([start, th0[None]])
    xg = jnp.concatenate([goal, jnp.zeros(1)])
    mids = lam[:, None] * x0[None] + (1.0 - lam[:, None]) * xg[None]
    return UnicycleTask(x0=x0, w=jnp.concatenate([mids, xg[None]], axis=0), steps=waypoint_steps(n_waypoints, n_steps))


def sample_tasks(key: jax.Array, n: int, n_waypoints: int = 1, n_steps: int = N) -> UnicycleTask:
    """n tasks (batched leaves)."""
    return jax.vmap(lambda k: sample_task(k, n_waypoints, n_steps))(jax.random.split(key, n))


def task_waypoints(task: UnicycleTask, dt: float = DT) -> poly.Waypoints:
    """The task as polynomial waypoints (start, intermediate waypoints, goal); z = 0, yaw = theta."""
    pts = jnp.concatenate([task.x0[None], task.w], axis=0)
    t = dt * jnp.asarray((0,) + task.steps, dtype=pts.dtype)
    p = jnp.concatenate([pts[:, :2], jnp.zeros_like(pts[:, :1])], axis=1)
    return poly.Waypoints(t=t, p=p, yaw=pts[:, 2])


def reference_from_poly(pp: poly.PiecewisePoly, dt: float, n_steps: int) -> jax.Array:
    """Unicycle reference (n_steps+1, 6) = (x, y, yaw, vx, vy, yaw_rate) of a PiecewisePoly."""
    r = poly.sample(pp, dt, n_steps).r
    return jnp.stack([r[:, 0], r[:, 1], r[:, 12], r[:, 3], r[:, 4], r[:, 13]], axis=-1)


def polynomial_reference(task: UnicycleTask, dt: float = DT) -> jax.Array:
    """'Hard' reference: the minimum-jerk polynomials through start, waypoints and goal (at rest
    at both ends), oblivious to the nonholonomic closed loop."""
    return reference_from_poly(poly.min_jerk(task_waypoints(task, dt)), dt, task.steps[-1])


@dataclasses.dataclass(frozen=True)
class EasyReferenceConfig:
    """Settings of the constrained problem (eq. uni-ocp).

    rw: diagonal of R_w in Delta r^T R_w Delta r (per step).
    tracking_weight: rho_w in an added stage term rho_w |x_t - r_t|^2 (heading wrapped). The
    paper's printed eq. uni-ocp has no such term (tracking_weight = 0 reproduces it literally);
    without it the optimum lets the reference lead the vehicle (nothing penalises x != r before
    step N), and some of those 'easy' references cost MORE to track than the polynomial ones
    (measured at rho = 1: 2 of 6 tasks for key 0, 3 of 40 for key 123). With rho_w = 1 all 40
    were cheaper (median ratio 0.02), which is what the paper calls easy to track. The
    terminal constraint
    x_N = r_N is enforced by an augmented Lagrangian: iLQR on
    J + lambda^T h + mu/2 |h|^2 with h = x_N - r_N (heading wrapped), then lambda += mu h,
    mu *= mu_factor, until |h|_inf <= constraint_tol or al_iters outer rounds.
    x_0 = r_0 holds by construction (xbar_0 = (x_0, x_0))."""

    rw: tuple[float, float, float] = (0.01, 0.01, 0.01)
    tracking_weight: float = 1.0
    mu_init: float = 10.0
    mu_factor: float = 10.0
    al_iters: int = 6
    constraint_tol: float = 1e-3
    ilqr: ILQRConfig = ILQRConfig(max_iter=50, tol=1e-6)


class EasyReference(NamedTuple):
    ref: jax.Array  # (N+1, 6) reference r_t = (r, Delta r) for the sampled rollout
    xbar: jax.Array  # (N+1, 6) closed-loop (x, r) of the solution
    dr: jax.Array  # (N, 3) Delta r
    cost: jax.Array  # the objective of uni-ocp at the solution (without the AL terms)
    violation: jax.Array  # |x_N - r_N|_inf
    iterations: jax.Array  # iLQR passes summed over the AL rounds
    converged: jax.Array  # last iLQR round converged and the constraint holds


def easy_reference(
    task: UnicycleTask,
    policy: UnicyclePolicy = UnicyclePolicy(),
    config: EasyReferenceConfig = EasyReferenceConfig(),
    dr_init: jax.Array | None = None,
) -> EasyReference:
    """Solve eq. uni-ocp with iLQR over the closed loop f_{pi,uni}:

        min_{Delta r}  sum_{tau in T_w} |x_tau - w_tau|^2 + sum_t Delta r_t^T R_w Delta r_t
                       (+ rho_w sum_t |x_t - r_t|^2, see EasyReferenceConfig.tracking_weight)
        s.t.  xbar_{t+1} = f_{pi,uni}(xbar_t, Delta r_t),  x_0 = r_0,  x_N = r_N.

    Warm start: Delta r from the polynomial reference's r_dot (or ``dr_init`` (N, 3)). jit-able
    (``policy`` and ``config`` static) and vmap-able over tasks."""
    n_steps, dt = task.steps[-1], policy.dt
    target = jnp.zeros((n_steps + 1, 3), task.w.dtype).at[jnp.asarray(task.steps)].set(task.w)
    weight = jnp.zeros(n_steps + 1, task.w.dtype).at[jnp.asarray(task.steps)].set(1.0)
    rw = jnp.asarray(config.rw, task.w.dtype)

    def dyn(xbar, dr, t):
        return closed_loop_step(policy, xbar, dr, dt)

    def waypoint_cost(xbar, t):
        e = state_error(xbar, target[t])
        return weight[t] * (e @ e)

    def stage(xbar, dr, t):
        e = state_error(xbar[:3], xbar[3:])
        return waypoint_cost(xbar, t) + dr @ (rw * dr) + config.tracking_weight * (e @ e)

    def violation(xbar):
        return state_error(xbar[:3], xbar[3:])  # r_N - x_N, heading wrapped

    if dr_init is None:
        dr_init = polynomial_reference(task, dt)[:-1, 3:]
    xbar0 = jnp.concatenate([task.x0, task.x0])

    def al_round(state):
        dr, lam, mu, k, iters, _, _ = state
        terminal = lambda xb: (
            waypoint_cost(xb, n_steps) + lam @ violation(xb) + 0.5 * mu * violation(xb) @ violation(xb)
        )
        res = ilqr(dyn, stage, terminal, xbar0, dr, config.ilqr)
        h = violation(res.xs[-1])
        return (
            res.us,
            lam + mu * h,
            mu * config.mu_factor,
            k + 1,
            iters + res.iterations,
            res.converged,
            jnp.max(jnp.abs(h)),
        )

    def not_done(state):
        _, _, _, k, _, conv, h = state
        return (k < config.al_iters) & ((k == 0) | (h > config.constraint_tol) | ~conv)

    dtype = task.w.dtype
    init = (
        jnp.asarray(dr_init, dtype),
        jnp.zeros(3, dtype),
        jnp.asarray(config.mu_init, dtype),
        jnp.array(0),
        jnp.array(0),
        jnp.array(False),
        jnp.asarray(jnp.inf, dtype),
    )
    dr, _, _, _, iters, conv, _ = jax.lax.while_loop(not_done, al_round, init)
    xbar = _closed_loop_states(policy, xbar0, dr, dt)
    ts = jnp.arange(n_steps)
    cost = jnp.sum(jax.vmap(stage)(xbar[:-1], dr, ts)) + waypoint_cost(xbar[-1], n_steps)
    viol = jnp.max(jnp.abs(violation(xbar[-1])))
    ref = jnp.concatenate([xbar[:, 3:], jnp.concatenate([dr, jnp.zeros((1, 3), dr.dtype)])], axis=1)
    return EasyReference(
        ref=ref,
        xbar=xbar,
        dr=dr,
        cost=cost,
        violation=viol,
        iterations=iters,
        converged=conv & (viol <= config.constraint_tol),
    )


def _closed_loop_states(policy, xbar0, dr, dt):
    def body(xb, d):
        xn = closed_loop_step(policy, xb, d, dt)
        return xn, xn

    _, xs = jax.lax.scan(body, xbar0, dr)
    return jnp.concatenate([xbar0[None], xs], axis=0)
