"""The simulated vehicle's physics and onboard controller: the planner's own model and policy.

One jitted function advances the closed loop by one control period dt (0.01 s, the planner's rate):

    u_t, cstate <- pi.act(cstate, x_est_t, r_t)          (policy at 1/dt = 100 Hz)
    x_{t+1}     <- f_q^{substeps}(x_t, u_{t-L})           (physics sub-stepped at substeps/dt Hz)

with f_q = ``planner.quadrotor.step`` on the TRUE vehicle parameters (which may differ from the
nominal ones the policy was tuned for: model mismatch), x_est = x with the estimator's position
offset (a position reset shifts the estimated frame), L control periods of actuation latency, a
thrust-authority scale (loss of thrust) and ground contact (the vehicle cannot go below the
floor; resting on it, it stays level and still). While ``idle`` (disarmed, or armed on the ground
before take-off), PX4 replaces the setpoint by zero thrust: u = 0 and the controller's integrators
are reset.

This is the only module of sim_link that imports JAX, so that the MAVLink side starts fast.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np

if "jax" not in sys.modules:
    # One tiny computation per 10 ms: XLA's thread pools only add latency (a thread hop per call).
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import jax
import jax.numpy as jnp

from planner import geometry as geo
from planner import params as qparams
from planner import quadrotor as quad
from planner.policies import make_policy
from sim_link import physics_out as po

try:
    # Run each step synchronously on the calling thread: the result is needed at once anyway,
    # and asynchronous dispatch costs a thread hop (measured: 1.7 ms -> 0.7 ms wall per step on
    # a loaded 2-core machine). Results are identical.
    jax.config.update("jax_cpu_enable_async_dispatch", False)
except Exception:  # pragma: no cover - older/newer jax without the option
    pass

# Layout of the flat read-out vector returned by one control step (one device->host copy per tick).
OUT_SIZE = po.SIZE


@dataclass(frozen=True)
class Mismatch:
    """Model mismatch of the simulated vehicle against the planner's nominal one (sim-to-real).

    mass_scale: true mass / nominal mass (the same motors lift a heavier vehicle less: the
        mass-normalised thrust is divided by it; drag acceleration too).
    drag_scale: true / nominal linear drag coefficient.
    lag_scale: true / nominal thrust and body-rate lag time constants.
    latency_steps: actuation latency L in control periods (0.01 s each).
    """

    mass_scale: float = 1.0
    drag_scale: float = 1.0
    lag_scale: float = 1.0
    latency_steps: int = 0

    def __post_init__(self):
        for n in ("mass_scale", "drag_scale", "lag_scale"):
            v = float(getattr(self, n))
            if not (math.isfinite(v) and v > 0) and not (n != "mass_scale" and v == 0):
                raise ValueError(f"mismatch {n} must be a positive number, got {v!r}")
            object.__setattr__(self, n, v)
        if int(self.latency_steps) != self.latency_steps or self.latency_steps < 0:
            raise ValueError(f"mismatch latency_steps must be an integer >= 0, got {self.latency_steps!r}")
        object.__setattr__(self, "latency_steps", int(self.latency_steps))


def true_params(nominal: qparams.QuadParams, mm: Mismatch) -> qparams.QuadParams:
    """The simulated vehicle: nominal parameters with the mismatch applied (same motors)."""
    return dataclasses.replace(
        nominal,
        name=f"{nominal.name}*",
        mass=nominal.mass * mm.mass_scale,
        drag=nominal.drag * mm.drag_scale,
        tau_thrust=nominal.tau_thrust * mm.lag_scale,
        tau_rate=tuple(t * mm.lag_scale for t in nominal.tau_rates),
        c_min=nominal.c_min / mm.mass_scale,
        c_max=nominal.c_max / mm.mass_scale,
    )


@dataclass(frozen=True)
class PhysicsSpec:
    """Everything the jitted step depends on (hashable: one compiled function per spec)."""

    policy: Any
    true: qparams.QuadParams
    thrust_cmd_scale: float = 1.0
    dt: float = 0.01
    substeps: int = 5
    latency_steps: int = 0
    floor_z: float = 0.0


class Carry(NamedTuple):
    """Closed-loop state carried between control steps: true state, controller state, u FIFO."""

    x: quad.QuadState
    cstate: Any
    ubuf: jnp.ndarray  # (latency_steps + 1, 4): oldest first


def _contact(true: qparams.QuadParams, floor_z: float, x: quad.QuadState) -> tuple[quad.QuadState, jnp.ndarray]:
    """Ground contact: no penetration; resting on the floor (thrust below weight) it is still."""
    below = x.p[2] <= floor_z
    p = x.p.at[2].set(jnp.maximum(x.p[2], floor_z))
    v = x.v.at[2].set(jnp.where(below, jnp.maximum(x.v[2], 0.0), x.v[2]))
    resting = below & (x.c * x.R[2, 2] <= true.gravity)
    level = geo.rot_z(geo.yaw_of(x.R))
    v = jnp.where(resting, jnp.zeros_like(v), v)
    R = jnp.where(resting, level, x.R)
    w = jnp.where(resting, jnp.zeros_like(x.w), x.w)
    return quad.QuadState(p=p, v=v, R=R, c=x.c, w=w), below


def control_step(spec: PhysicsSpec, carry: Carry, r, est_offset, thrust_scale, idle):
    """One control period: (new carry, flat read-out of OUT_SIZE floats). Pure; jitted by ``compiled``.

    The controller flies the estimate, as PX4's does: ``est_offset`` = (dp ENU (3), dpsi) is the
    estimate's error, p_est = p + dp and R_est = R_z(dpsi) R (a heading error rotates the estimated
    attitude about world z). The read-out is the true state."""
    x = carry.x
    x_est = x._replace(p=x.p + est_offset[:3], R=geo.rot_z(est_offset[3]) @ x.R)
    u, cs = spec.policy.act(carry.cstate, x_est, r)
    cs0 = spec.policy.init(x_est)
    u = jnp.where(idle, jnp.zeros_like(u), u)
    cs = jax.tree_util.tree_map(lambda a, b: jnp.where(idle, a, b), cs0, cs)
    ubuf = jnp.concatenate([carry.ubuf[1:], u[None, :]], axis=0)
    u_app = ubuf[0]
    u_true = u_app.at[0].multiply(thrust_scale * spec.thrust_cmd_scale)
    h = spec.dt / spec.substeps
    contact = jnp.asarray(False)
    for _ in range(spec.substeps):  # static, small: unrolled
        x = quad.step(spec.true, x, u_true, h)
        x, c_i = _contact(spec.true, spec.floor_z, x)
        contact = contact | c_i
    out = jnp.concatenate([x.p, x.v, x.R.reshape(-1), x.c[None], x.w, u, contact.astype(x.p.dtype)[None]])
    return Carry(x=x, cstate=cs, ubuf=ubuf), out


def initial_carry(spec: PhysicsSpec, p=(0.0, 0.0, 0.0), yaw: float = 0.0) -> Carry:
    """At rest on the floor at p (ENU) with heading yaw, motors off."""
    x = quad.hover_state(spec.true, p, yaw)._replace(c=jnp.asarray(0.0, jnp.float32))
    return Carry(x=x, cstate=spec.policy.init(x), ubuf=jnp.zeros((spec.latency_steps + 1, 4), jnp.float32))


@lru_cache(maxsize=16)
def compiled(spec: PhysicsSpec):
    """The jitted, ahead-of-time compiled control step for spec (cached per spec)."""
    carry = initial_carry(spec)
    fn = jax.jit(lambda c, r, off, ts, idle: control_step(spec, c, r, off, ts, idle))
    args = (
        carry,
        jnp.zeros(14, jnp.float32),
        jnp.zeros(4, jnp.float32),
        jnp.asarray(1.0, jnp.float32),
        jnp.asarray(True),
    )
    return fn.lower(*args).compile()


def build_spec(
    policy_name: str,
    nominal: qparams.QuadParams,
    px4: qparams.PX4CascadeParams,
    mismatch: Mismatch = Mismatch(),
    dt: float = 0.01,
    physics_hz: float = 500.0,
    floor_z: float = 0.0,
) -> PhysicsSpec:
    substeps = max(1, int(math.ceil(physics_hz * dt - 1e-9)))
    return PhysicsSpec(
        policy=make_policy(policy_name, nominal, px4=px4, dt=dt),
        true=true_params(nominal, mismatch),
        thrust_cmd_scale=1.0 / mismatch.mass_scale,
        dt=dt,
        substeps=substeps,
        latency_steps=mismatch.latency_steps,
        floor_z=floor_z,
    )


def preset(name: str) -> qparams.QuadParams:
    try:
        return qparams.PRESETS[name]
    except KeyError:
        raise ValueError(
            f"unknown vehicle preset {name!r} (choose from {', '.join(sorted(qparams.PRESETS))})"
        ) from None


class Physics:
    """Host-side holder of the closed loop: the carry stays on the device between ticks; one flat
    read-out array comes back per tick."""

    def __init__(self, spec: PhysicsSpec, p0=(0.0, 0.0, 0.0), yaw0: float = 0.0):
        self.spec = spec
        self._fn = compiled(spec)
        self.carry = initial_carry(spec, p0, yaw0)
        self.out = np.zeros(OUT_SIZE)
        self.out[po.R] = np.asarray(self.carry.x.R).reshape(-1)
        self.out[po.P] = np.asarray(self.carry.x.p)

    def swap(self, spec: PhysicsSpec, fn) -> None:
        """Use a new controller/vehicle (compiled off the hot path); the true state carries over,
        the controller state is re-initialised when its structure changed."""
        old = self.carry
        cs = spec.policy.init(old.x)
        same = jax.tree_util.tree_structure(cs) == jax.tree_util.tree_structure(old.cstate)
        ubuf = (
            old.ubuf
            if old.ubuf.shape[0] == spec.latency_steps + 1
            else jnp.zeros((spec.latency_steps + 1, 4), jnp.float32)
        )
        self.carry = Carry(x=old.x, cstate=old.cstate if same else cs, ubuf=ubuf)
        self.spec, self._fn = spec, fn

    def step(self, r: np.ndarray, est_offset: np.ndarray, thrust_scale: float, idle: bool) -> np.ndarray:
        """One control period with the estimate's error est_offset = (dp ENU, dpsi) (see control_step)."""
        # Every input goes to the compiled step as a numpy array of its dtype: it is taken as it
        # is (about 10 us each), where a jnp.asarray costs about 100 us, four times per tick.
        self.carry, out = self._fn(
            self.carry,
            np.asarray(r, np.float32),
            np.asarray(est_offset, np.float32),
            np.asarray(thrust_scale, np.float32),
            np.asarray(bool(idle)),
        )
        self.out = np.asarray(out, dtype=float)
        return self.out
