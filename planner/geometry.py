"""Rotations on SO(3) for the planner: hat/vee, yaw, quaternions, angle wrapping.

Conventions (ARCHITECTURE.md): world frame ENU, body frame FLU, R in SO(3) maps body vectors to
world vectors (world-from-body), so the body z axis in the world is R e3. Quaternions here are
scalar-first q = [w, x, y, z] (note: RotorPy and scipy use scalar-last [x, y, z, w]).
Yaw psi is the heading of the body x axis from east, counter-clockwise: psi = atan2(R21, R11).

Layout: component-first. A vector is (3, *batch), a matrix (3, 3, *batch), a quaternion
(4, *batch): for a single sample this is the usual (3,) / (3, 3), and the same code also runs on
a batch held in the trailing axes (structure of arrays), which XLA vectorises well on CPU (this is
how planner.rollout.rollout_batch runs quadrotor batches; vmap works too). All functions are pure
and have finite gradients everywhere the quadrotor can be (safe norms, no acos).
"""

from __future__ import annotations

import jax.numpy as jnp

_TINY = 1e-12


def wrap_angle(a):
    """Wrap an angle to (-pi, pi]; smooth (atan2 of sin, cos), so gradients are 1 everywhere.
    The traced form (cost E, features, rollouts); host-side numpy code uses
    ``planner.angles.wrap_pi``."""
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def hat(w):
    """[w]x: the skew matrix with hat(w) @ a = w x a. w: (3,) -> (3, 3)."""
    z = jnp.zeros_like(w[0])
    return jnp.stack(
        [
            jnp.stack([z, -w[2], w[1]]),
            jnp.stack([w[2], z, -w[0]]),
            jnp.stack([-w[1], w[0], z]),
        ]
    )


def transpose(A):
    """A^T for a (3, 3, *batch) matrix."""
    return jnp.swapaxes(A, 0, 1)


def eye3(like):
    """The identity, broadcastable against a (3, 3, *batch) matrix like ``like``."""
    e = jnp.eye(3, dtype=like.dtype)
    return e.reshape((3, 3) + (1,) * (like.ndim - 2))


def col(values, like):
    """Constant per-component values (k,) shaped (k, 1, ..., 1) to broadcast against an array
    ``like`` of shape (k, *batch) (component-first layout)."""
    a = jnp.asarray(values, like.dtype)
    return a.reshape(a.shape + (1,) * (like.ndim - 1))


def scale(v, values):
    """Per-component constants times v: (values[i] * v[i])_i. Python-float constants applied
    component by component fuse better in XLA than a broadcast (k, 1, ...) constant array."""
    return jnp.stack([float(values[i]) * v[i] for i in range(len(values))])


def offset(v, values):
    """v + constant per component (values: Python floats)."""
    return jnp.stack([v[i] + float(values[i]) for i in range(len(values))])


def clip(v, lo, hi):
    """Per-component clip with Python-float bounds lo[i], hi[i] (+-inf allowed)."""
    return jnp.stack([jnp.clip(v[i], float(lo[i]), float(hi[i])) for i in range(len(lo))])


def dot(a, b):
    """a . b over the component axis: (k, *batch) x (k, *batch) -> (*batch). Written as a sum of
    products rather than a reduction so that it fuses with its neighbours."""
    out = a[0] * b[0]
    for i in range(1, a.shape[0]):
        out = out + a[i] * b[i]
    return out


def vee(S):
    """Inverse of hat for a skew matrix: (3, 3) -> (3,). (Reads the same entries as RotorPy.)"""
    return jnp.stack([-S[1, 2], S[0, 2], -S[0, 1]])


def matvec(A, x):
    """A @ x for a 3x3 matrix, written out component by component: XLA fuses such elementwise
    code into a few kernels, where tiny dot_generals or reductions each cost a kernel launch."""
    return jnp.stack([A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2] for i in range(3)])


def matmul(A, B):
    """A @ B for 3x3 matrices as a broadcast sum (see matvec)."""
    return jnp.stack(
        [jnp.stack([A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j] for j in range(3)]) for i in range(3)]
    )  # (3, 3, *batch)


def cross(a, b):
    """a x b for (3,) vectors."""
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def norm(v):
    """Euclidean norm over the component axis, with a finite gradient at 0 (taken as 0 there)."""
    return jnp.sqrt(jnp.maximum(dot(v, v), _TINY))


def normalize(v):
    """v / |v| with a finite value and gradient at v = 0."""
    return v / norm(v)


def rot_z(psi):
    """Rotation by the yaw angle psi about the world z axis: (3, 3)."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    o, z = jnp.ones_like(psi), jnp.zeros_like(psi)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def yaw_of(R):
    """ENU heading psi of the body x axis: atan2(R[1,0], R[0,0])."""
    return jnp.arctan2(R[1, 0], R[0, 0])


def orthonormalize(R):
    """Project a nearly orthogonal matrix back onto SO(3) by Gram-Schmidt on its columns
    (b1 = R1/|R1|, b2 = the unit part of R2 orthogonal to b1, b3 = b1 x b2). The RK4 step leaves R
    off SO(3) by O(h^5) per step, far below the size where the choice of projection matters; this
    one is cheap (no matrix product) and smooth (differentiable), unlike an SVD."""
    b1 = normalize(R[:, 0])
    r2 = R[:, 1]
    b2 = normalize(r2 - dot(b1, r2) * b1)
    return jnp.stack([b1, b2, cross(b1, b2)], axis=1)


def mul_hat(R, w):
    """R [w]x without a matrix product: its columns are w3 R2 - w2 R3, w1 R3 - w3 R1, w2 R1 - w1 R2."""
    R1, R2, R3 = R[:, 0], R[:, 1], R[:, 2]
    return jnp.stack([w[2] * R2 - w[1] * R3, w[0] * R3 - w[2] * R1, w[1] * R1 - w[0] * R2], axis=1)


def expm_so3(phi):
    """Rodrigues' formula exp([phi]x) with a series near 0 (finite gradient at phi = 0)."""
    th2 = jnp.sum(phi * phi, axis=0)
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    K = hat(phi)
    return eye3(K) + a * K + b * matmul(K, K)


# ---------------------------------------------------------------- quaternions [w, x, y, z]


def quat_mul(p, q):
    """Hamilton product p * q (scalar first)."""
    pw, px, py, pz = p[0], p[1], p[2], p[3]
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def quat_conj(q):
    """Conjugate (the inverse of a unit quaternion)."""
    return jnp.stack([q[0], -q[1], -q[2], -q[3]])


def quat_to_rot(q):
    """Unit quaternion [w, x, y, z] -> rotation matrix (3, 3)."""
    q = q / jnp.sqrt(jnp.sum(q * q, axis=0))
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def rot_to_quat(R):
    """Rotation matrix -> unit quaternion [w, x, y, z] with w >= 0 (Shepperd's method: the
    branch with the largest diagonal term is used, so it is accurate for every rotation)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cands = [
        jnp.stack([1 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]),
        jnp.stack([R[2, 1] - R[1, 2], 1 + 2 * R[0, 0] - tr, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]),
        jnp.stack([R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1 + 2 * R[1, 1] - tr, R[1, 2] + R[2, 1]]),
        jnp.stack([R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 + 2 * R[2, 2] - tr]),
    ]
    k = jnp.argmax(jnp.stack([tr, R[0, 0], R[1, 1], R[2, 2]]), axis=0)
    q = jnp.where(k == 0, cands[0], jnp.where(k == 1, cands[1], jnp.where(k == 2, cands[2], cands[3])))
    q = q / jnp.sqrt(jnp.sum(q * q, axis=0))
    return jnp.where(q[0] < 0, -q, q)


def quat_from_two_vectors(src, dst):
    """Shortest-arc unit quaternion rotating unit vector src onto unit vector dst (PX4's
    Quaternion(src, dst) constructor). For antiparallel vectors (never reached with a tilt-limited
    setpoint) a rotation by pi about an axis orthogonal to src is returned, as PX4 does."""
    src = jnp.broadcast_to(src, dst.shape)
    cr = cross(src, dst)
    d = jnp.sum(src * dst, axis=0)
    q = jnp.concatenate([(d + 1.0)[None], cr], axis=0)
    anti = (jnp.sum(cr * cr, axis=0) < 1e-10) & (d < 0)
    e1 = jnp.array([1.0, 0.0, 0.0], src.dtype)
    e2 = jnp.array([0.0, 1.0, 0.0], src.dtype)
    ax = normalize(jnp.where(jnp.abs(src[0]) < 0.9, cross(src, e1), cross(src, e2)))
    q_anti = jnp.concatenate([jnp.zeros_like(d)[None], ax], axis=0)
    q = jnp.where(anti, q_anti, q)
    return q / jnp.sqrt(jnp.maximum(jnp.sum(q * q, axis=0), _TINY))
