"""The 14-value reference / setpoint r_t of the paper's hardware interface (ENU, SI):

    r_t = [px, py, pz, vx, vy, vz, ax, ay, az, jx, jy, jz, psi, psi_dot]

i.e. position p_ref, velocity v_ref, acceleration a_ref, jerk j_ref (3 each), yaw psi_ref and yaw
rate. A window r_{0:N} has shape (N+1, 14). These slices are the one place the layout is written.

``pos(r)`` etc. read the trailing axis (r of shape (..., 14)). The policies index one row
component-first instead, ``r[POS]``, so that the same code runs on a batch held in trailing axes
(r_t of shape (14, B), see planner.rollout); for a single row (14,) both are the same.
"""

from __future__ import annotations

import jax.numpy as jnp

DIM = 14
POS = slice(0, 3)
VEL = slice(3, 6)
ACC = slice(6, 9)
JERK = slice(9, 12)
YAW = 12
YAW_RATE = 13


def pos(r):
    """p_ref: (..., 3)."""
    return r[..., POS]


def vel(r):
    """v_ref: (..., 3)."""
    return r[..., VEL]


def acc(r):
    """a_ref: (..., 3)."""
    return r[..., ACC]


def jerk(r):
    """j_ref: (..., 3)."""
    return r[..., JERK]


def yaw(r):
    """psi_ref: (...)."""
    return r[..., YAW]


def yaw_rate(r):
    """psi_dot_ref: (...)."""
    return r[..., YAW_RATE]


def pack(p, v, a, j, psi, psi_dot):
    """Assemble r from its parts (broadcast over leading dimensions)."""
    p, v, a, j = (jnp.asarray(x) for x in (p, v, a, j))
    psi, psi_dot = jnp.asarray(psi), jnp.asarray(psi_dot)
    return jnp.concatenate([p, v, a, j, psi[..., None], psi_dot[..., None]], axis=-1)


def hover(p, psi, n: int | None = None, dtype=jnp.float32):
    """A hover reference at p with heading psi; with n, a window of n rows."""
    p = jnp.asarray(p, dtype)
    z = jnp.zeros(p.shape, dtype)
    r = pack(p, z, z, z, jnp.asarray(psi, dtype), jnp.zeros(p.shape[:-1], dtype))
    return r if n is None else jnp.broadcast_to(r, (n, DIM))


def check(r, name: str = "reference"):
    """Raise ValueError unless r has a trailing dimension of 14."""
    shape = getattr(r, "shape", None)
    if shape is None or len(shape) == 0 or shape[-1] != DIM:
        raise ValueError(f"{name} must have shape (..., {DIM}) [p, v, a, j, yaw, yaw_rate], got {shape}")
