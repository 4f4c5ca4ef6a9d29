"""Piecewise polynomial references for x, y, z and yaw (paper, quadrotor section).

The paper parameterises the flat outputs (x, y, z, psi) as piecewise polynomials: segment i of
dimension j is ``sum_k c^j_{i,k} s^k``. Here ``s = (t - t_i) / h_i`` is the *normalised* segment
time in [0, 1] with ``h_i = t_{i+1} - t_i``; working on [0, 1] keeps the coefficient magnitudes
and the KKT system well conditioned whatever the segment durations.

Representation
--------------
``PiecewisePoly.coefficients`` has shape ``(4, S, K)``: dimension j in (x, y, z, yaw), segment i,
coefficient k (ascending powers of s, ``K = order + 1``). Wherever coefficients are flattened
(``sampling_map``, ``constraint_matrix``, ``affine_parametrisation``) the order is C order of that
array: index ``j * S * K + i * K + k``; the per-dimension constraint maps act on
``coefficients[j].reshape(-1)`` (index ``i * K + k``).

The reference ``r_t`` (ARCHITECTURE.md) is ``[p(3), v(3), a(3), j(3), yaw, yaw_rate]`` in ENU:
position and its first three time derivatives for x, y, z; yaw and its first derivative.

The public functions are jitted (static: integer sizes, orders, continuity), so eager calls
compile once per shape; they inline into an enclosing jit or vmap.

Time outside [t_0, t_S] is clamped: the value is that of the nearest end and every derivative is
zero (the vehicle holds the end point). Inside, a time exactly on an interior knot belongs to the
later segment (right-continuous), which matters only for ``piecewise_linear``'s velocity steps.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

N_DIMS = 4  # x, y, z, yaw
MIN_JERK_ORDER = 5  # quintic segments
# Relative slack on the ends of [t_0, t_S] so that t_0 + N * dt landing a rounding error past t_S
# (float32: 0.01 * 300 != 3.0 exactly) still counts as inside.
_END_SLACK = 1e-6


def _is_concrete(x) -> bool:
    """True for host or device arrays that hold values (not tracers or abstract shapes)."""
    if isinstance(x, np.ndarray):
        return True
    return isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer)


def _as_array(x):
    """Lists, tuples and numbers become arrays; anything else (arrays, tracers, the placeholders
    JAX passes when it rebuilds pytrees) is left untouched."""
    if isinstance(x, (list, tuple, int, float)):
        return jnp.asarray(x, dtype=float)
    return x


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Waypoints:
    """Waypoints ``(tau_i, p_i, psi_i)_{i=0..W}`` of the paper; both ends are included.

    t: (..., W+1) strictly increasing times [s]; p: (..., W+1, 3) ENU positions [m];
    yaw: (..., W+1) ENU yaw psi [rad]. Leading batch axes are allowed (``vmap`` over them).
    Shapes and increasing times are checked whenever the values are concrete (not inside ``jit``).
    """

    t: jax.Array
    p: jax.Array
    yaw: jax.Array

    def __post_init__(self):
        object.__setattr__(self, "t", _as_array(self.t))
        object.__setattr__(self, "p", _as_array(self.p))
        object.__setattr__(self, "yaw", _as_array(self.yaw))
        if all(_is_concrete(x) for x in (self.t, self.p, self.yaw)):
            validate_waypoints(self)

    @property
    def n_segments(self) -> int:
        return self.t.shape[-1] - 1


def validate_waypoints(w: Waypoints) -> None:
    """Raise ValueError with a one-line reason if ``w`` is malformed."""
    t, p, yaw = np.asarray(w.t), np.asarray(w.p), np.asarray(w.yaw)
    if t.ndim < 1 or t.shape[-1] < 2:
        raise ValueError(f"Waypoints need at least 2 times (both ends), got t of shape {t.shape}")
    if p.shape != t.shape + (3,):
        raise ValueError(f"Waypoints.p must have shape {t.shape + (3,)} to match t, got {p.shape}")
    if yaw.shape != t.shape:
        raise ValueError(f"Waypoints.yaw must have shape {t.shape} to match t, got {yaw.shape}")
    for name, x in (("t", t), ("p", p), ("yaw", yaw)):
        if not np.all(np.isfinite(x)):
            raise ValueError(f"Waypoints.{name} contains non-finite values")
    dt = np.diff(t, axis=-1)
    if np.any(dt <= 0):
        i = int(np.argwhere(dt <= 0)[0][-1])
        raise ValueError(
            f"Waypoint times must be strictly increasing: t[{i}]={t.reshape(-1, t.shape[-1])[0, i]:g} "
            f"is not before t[{i + 1}]={t.reshape(-1, t.shape[-1])[0, i + 1]:g}"
        )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PiecewisePoly:
    """Piecewise polynomial in x, y, z, yaw.

    breaks: (S+1,) knot times t_0 < ... < t_S [s].
    coefficients: (4, S, K) with dimension (x, y, z, yaw), segment, ascending power of the
    normalised time s = (t - t_i) / (t_{i+1} - t_i).
    Leading batch axes (the same on both) are allowed, as vmap produces.
    """

    breaks: jax.Array
    coefficients: jax.Array

    def __post_init__(self):
        object.__setattr__(self, "breaks", _as_array(self.breaks))
        object.__setattr__(self, "coefficients", _as_array(self.coefficients))
        b, c = self.breaks, self.coefficients
        if not (_is_concrete(b) and _is_concrete(c)):
            return
        if b.ndim < 1 or b.shape[-1] < 2:
            raise ValueError(f"PiecewisePoly.breaks must have shape (..., S+1) with S >= 1, got {b.shape}")
        want = b.shape[:-1] + (N_DIMS, b.shape[-1] - 1)
        if c.ndim != b.ndim + 2 or c.shape[:-1] != want:
            raise ValueError(f"PiecewisePoly.coefficients must have shape {want + ('K',)}, got {c.shape}")
        if np.any(np.diff(np.asarray(b), axis=-1) <= 0):
            raise ValueError("PiecewisePoly.breaks must be strictly increasing")

    @property
    def n_segments(self) -> int:
        return self.breaks.shape[-1] - 1

    @property
    def order(self) -> int:
        return self.coefficients.shape[-1] - 1


# --------------------------------------------------------------------------------------------
# Polynomial basis on the normalised segment
# --------------------------------------------------------------------------------------------


def _powers(s, n):
    """[1, s, s^2, ..., s^(n-1)] along a new last axis; built by products so that 0^0 = 1 and
    gradients stay finite at s = 0."""
    s = jnp.asarray(s)
    if n == 0:
        return jnp.zeros(s.shape + (0,), s.dtype)
    reps = jnp.broadcast_to(s[..., None], s.shape + (n - 1,))
    return jnp.concatenate([jnp.ones(s.shape + (1,), s.dtype), jnp.cumprod(reps, axis=-1)], axis=-1)


def _falling(k_count: int, d: int) -> np.ndarray:
    """k! / (k - d)! for k = 0..k_count-1 (0 for k < d): the d-th derivative factor of s^k."""
    return np.array([math.perm(k, d) if k >= d else 0 for k in range(k_count)], dtype=float)


def _basis(s, h, d: int, n_coef: int):
    """Row of the d-th *time* derivative at normalised time s of a segment of duration h:
    d^d/dt^d sum_k c_k s^k = h^-d sum_k k!/(k-d)! s^(k-d) c_k."""
    s = jnp.asarray(s)
    if d >= n_coef:
        return jnp.zeros(jnp.broadcast_shapes(s.shape, jnp.shape(h)) + (n_coef,), s.dtype)
    pw = _powers(s, n_coef)
    # shift the powers: entry k gets s^(k-d)
    shifted = jnp.concatenate([jnp.zeros(s.shape + (d,), pw.dtype), pw[..., : n_coef - d]], axis=-1) if d > 0 else pw
    return shifted * jnp.asarray(_falling(n_coef, d), pw.dtype) / jnp.asarray(h)[..., None] ** d


def _locate(breaks, t):
    """Segment index, normalised time s and the 'inside [t_0, t_S]' mask for times t."""
    breaks = jnp.asarray(breaks)
    t = jnp.asarray(t, breaks.dtype)
    n_seg = breaks.shape[-1] - 1
    idx = jnp.clip(jnp.searchsorted(breaks, t, side="right") - 1, 0, n_seg - 1)
    h = breaks[idx + 1] - breaks[idx]
    slack = _END_SLACK * (breaks[-1] - breaks[0])
    inside = (t >= breaks[0] - slack) & (t <= breaks[-1] + slack)
    # No clip on s inside: its derivative in t must stay 1/h, also exactly on a knot.
    s = (t - breaks[idx]) / h
    s = jnp.where(t < breaks[0], 0.0, jnp.where(t > breaks[-1], 1.0, s))
    return idx, s, h, inside


def _derivative_rows(breaks, t, n_coef: int, max_d: int):
    """Rows (..., max_d+1, K) of the time derivatives 0..max_d at t (zero derivatives outside),
    and the segment index (...)."""
    idx, s, h, inside = _locate(breaks, t)
    rows = []
    for d in range(max_d + 1):
        row = _basis(s, h, d, n_coef)
        if d > 0:
            row = jnp.where(inside[..., None], row, 0.0)
        rows.append(row)
    return jnp.stack(rows, axis=-2), idx


@jax.jit
def evaluate(poly: PiecewisePoly, t) -> jax.Array:
    """The 14-value reference r(t) = [p, v, a, j, yaw, yaw_rate] at times t (any shape).

    Exact derivatives of the polynomials; vectorised over t; returns shape t.shape + (14,).
    Outside [t_0, t_S] the position / yaw are clamped to the end values and all derivatives are
    zero. On an interior knot the later segment is used (right-continuous).
    """
    coef = jnp.asarray(poly.coefficients)
    rows, idx = _derivative_rows(poly.breaks, t, coef.shape[-1], 3)  # (..., 4, K)
    c = jnp.moveaxis(coef[:, idx, :], 0, -2)  # (..., 4 dims, K)
    vals = jnp.einsum("...dk,...jk->...dj", rows, c)  # (..., 4 derivs, 4 dims)
    xyz = vals[..., :, :3].reshape(vals.shape[:-2] + (12,))  # [p, v, a, j] each (x, y, z)
    yaw = vals[..., :2, 3]  # yaw, yaw rate
    return jnp.concatenate([xyz, yaw], axis=-1)


# --------------------------------------------------------------------------------------------
# Linear maps: coefficients -> sampled reference, constraints on the coefficients
# --------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("N", "order"))
def derivative_sampling_matrices(breaks, dt: float, N: int, order: int = MIN_JERK_ORDER):
    """B (4, N+1, S*K): B[d] @ coefficients[j].reshape(-1) is the d-th time derivative of
    dimension j at the times t_n = t_0 + n dt, n = 0..N (same clamping as ``evaluate``)."""
    breaks = jnp.asarray(breaks, dtype=float)
    n_seg, n_coef = breaks.shape[-1] - 1, order + 1
    t = breaks[0] + dt * jnp.arange(N + 1, dtype=breaks.dtype)
    rows, idx = _derivative_rows(breaks, t, n_coef, 3)  # (N+1, 4, K)
    onehot = jax.nn.one_hot(idx, n_seg, dtype=rows.dtype)  # (N+1, S)
    B = onehot[:, None, :, None] * rows[:, :, None, :]  # (N+1, 4, S, K)
    return jnp.moveaxis(B, 1, 0).reshape(4, N + 1, n_seg * n_coef)


def _ref_layout() -> np.ndarray:
    """S[c, d, j] = 1 when entry c of r_t is the d-th derivative of dimension j."""
    S = np.zeros((14, 4, N_DIMS))
    for d in range(4):
        for j in range(3):
            S[3 * d + j, d, j] = 1.0
    S[12, 0, 3] = S[13, 1, 3] = 1.0
    return S


_REF_LAYOUT = _ref_layout()


@functools.partial(jax.jit, static_argnames=("N", "order"))
def sampling_map(breaks, dt: float, N: int, order: int = MIN_JERK_ORDER) -> jax.Array:
    """The linear map M from polynomial coefficients to the sampled reference r_{0:N}.

    ``r.reshape(-1) = M @ coefficients.reshape(-1)`` with r of shape (N+1, 14) sampled at
    t_n = breaks[0] + n dt (n = 0..N) and coefficients of shape (4, S, order+1), both flattened
    in C order. M has shape ((N+1) * 14, 4 * S * (order+1)). It depends only on the breaks, so a
    planner that optimises coefficients builds it once.
    """
    B = derivative_sampling_matrices(breaks, dt, N, order)  # (4 derivs, N+1, S*K)
    n_per_dim = B.shape[-1]
    M = jnp.einsum("cdj,dnp->ncjp", jnp.asarray(_REF_LAYOUT, B.dtype), B)
    return M.reshape((N + 1) * 14, N_DIMS * n_per_dim)


def sample_reference(M: jax.Array, coefficients: jax.Array) -> jax.Array:
    """r_{0:N} (N+1, 14) = M @ coefficients.reshape(-1), for M from ``sampling_map``."""
    return (M @ coefficients.reshape(-1)).reshape(-1, 14)


def _check_constraint_args(n_seg: int, continuity: int, rest_ends: bool, order: int) -> int:
    if order < 1:
        raise ValueError(f"polynomial order must be >= 1, got {order}")
    if not 0 <= continuity <= order - 1:
        raise ValueError(f"continuity must be in 0..{order - 1} for order {order}, got {continuity}")
    if rest_ends and order < 5:
        raise ValueError(f"rest ends (v = a = 0 at both ends) need order >= 5, got {order}")
    m = 2 * n_seg + (4 if rest_ends else 0) + continuity * (n_seg - 1)
    if m > n_seg * (order + 1):
        raise ValueError(
            f"{m} constraints exceed the {n_seg * (order + 1)} coefficients of {n_seg} segments of "
            f"order {order}: lower the continuity"
        )
    return m


def _s_basis(s: float, d: int, n_coef: int) -> np.ndarray:
    """Row of d^d/ds^d of sum_k c_k s^k at a constant s (numpy)."""
    return np.array([math.perm(k, d) * s ** (k - d) if k >= d else 0.0 for k in range(n_coef)])


def _constraint_rows(breaks, continuity: int, rest_ends: bool, order: int):
    """A (m, S*K) and the constant selection E (m, W+1) with b = E @ waypoint_values.

    Rows, in this order: the waypoint values at both ends of every segment (this also makes
    position continuous); v = a = 0 at t_0 and t_S if ``rest_ends``; continuity of the time
    derivatives 1..continuity at the interior knots. Every derivative row is multiplied by a
    local h^d (so entries are O(1) whatever the durations): rest rows become pure s-derivative
    rows, and knot rows get the factors (h_bar / h_{i-1})^d and (h_bar / h_i)^d with h_bar the
    mean of the two durations. Only those factors depend on the times, so A is a constant
    pattern plus two scaled patterns (cheap to build, also under jit/vmap)."""
    breaks = jnp.asarray(breaks, dtype=float)
    n_seg, n_coef = breaks.shape[-1] - 1, order + 1
    m = _check_constraint_args(n_seg, continuity, rest_ends, order)
    n = n_seg * n_coef
    const, left, right = np.zeros((m, n)), np.zeros((m, n)), np.zeros((m, n))
    E = np.zeros((m, n_seg + 1))
    r = 0
    for i in range(n_seg):
        for end in (0, 1):
            const[r, i * n_coef : (i + 1) * n_coef] = _s_basis(float(end), 0, n_coef)
            E[r, i + end] = 1.0
            r += 1
    if rest_ends:
        for d in (1, 2):
            const[r, :n_coef] = _s_basis(0.0, d, n_coef)
            const[r + 1, n - n_coef :] = _s_basis(1.0, d, n_coef)
            r += 2
    knot, power = [], []
    for i in range(1, n_seg):
        for d in range(1, continuity + 1):
            left[r, (i - 1) * n_coef : i * n_coef] = _s_basis(1.0, d, n_coef)
            right[r, i * n_coef : (i + 1) * n_coef] = -_s_basis(0.0, d, n_coef)
            knot.append(i)
            power.append(d)
            r += 1
    A = jnp.asarray(const, breaks.dtype)
    if knot:
        h = jnp.diff(breaks)
        ki, pw = np.array(knot), np.array(power, float)
        h_bar = 0.5 * (h[ki - 1] + h[ki])
        n_fixed = m - len(knot)
        pad = jnp.zeros(n_fixed, breaks.dtype)
        sl = jnp.concatenate([pad, (h_bar / h[ki - 1]) ** pw])
        sr = jnp.concatenate([pad, (h_bar / h[ki]) ** pw])
        A = A + jnp.asarray(left, A.dtype) * sl[:, None] + jnp.asarray(right, A.dtype) * sr[:, None]
    return A, jnp.asarray(E, A.dtype)


def _waypoint_values(w: Waypoints) -> jax.Array:
    """(W+1, 4): x, y, z, yaw at the waypoints."""
    return jnp.concatenate([jnp.asarray(w.p), jnp.asarray(w.yaw)[..., None]], axis=-1)


@functools.partial(jax.jit, static_argnames=("continuity", "rest_ends", "order"))
def constraint_matrix(waypoints: Waypoints, continuity: int = 2, rest_ends: bool = True, order: int = MIN_JERK_ORDER):
    """Affine constraints A c_j = b_j on the coefficients of each dimension j.

    Returns A (m, S*K), shared by the four dimensions, and b (4, m), so that
    ``A @ coefficients[j].reshape(-1) == b[j]`` for j in (x, y, z, yaw) exactly when the
    polynomial passes every waypoint, has continuous time derivatives up to ``continuity`` at
    the interior knots (position continuity comes with the waypoints) and, if ``rest_ends``,
    zero velocity and acceleration at t_0 and t_S. The dynamics-aware planner uses
    continuity = 2 (C^2); continuity = 4 with rest ends leaves no freedom for quintics (it is the
    minimum-jerk spline).
    """
    A, E = _constraint_rows(waypoints.t, continuity, rest_ends, order)
    b = (E @ _waypoint_values(waypoints)).T
    return A, b


@jax.jit
def null_space_basis(A: jax.Array) -> jax.Array:
    """Orthonormal basis Z (n, n - m) of the null space of a full-row-rank A (m, n) (SVD); the
    constraint matrices above have full row rank by construction."""
    m, n = A.shape
    _, _, vt = jnp.linalg.svd(A, full_matrices=True)
    return vt[m:].T


@functools.partial(jax.jit, static_argnames=("order",))
def jerk_cost_matrix(breaks, order: int = MIN_JERK_ORDER) -> jax.Array:
    """Q (S*K, S*K), block diagonal: c_j^T Q c_j = integral over [t_0, t_S] of (d^3 p_j/dt^3)^2.

    On the normalised segment, integral_0^h (p''')^2 dt = h^-5 integral_0^1 (d^3p/ds^3)^2 ds and
    integral_0^1 s^(k-3) s^(l-3) ds = 1 / (k + l - 5)."""
    breaks = jnp.asarray(breaks, dtype=float)
    n_coef = order + 1
    f = _falling(n_coef, 3)
    q = np.zeros((n_coef, n_coef))
    for k in range(3, n_coef):
        for l in range(3, n_coef):
            q[k, l] = f[k] * f[l] / (k + l - 5)
    h = jnp.diff(breaks)
    n_seg = h.shape[0]
    pattern = jnp.asarray(np.kron(np.eye(n_seg), q), breaks.dtype)
    return pattern * jnp.repeat(h**-5.0, n_coef)[:, None]


@functools.partial(jax.jit, static_argnames=("dims",))
def jerk_cost(poly: PiecewisePoly, dims=(0, 1, 2, 3)) -> jax.Array:
    """Integral of the squared jerk summed over the chosen dimensions (default all four)."""
    Q = jerk_cost_matrix(poly.breaks, poly.order)
    c = poly.coefficients.reshape(poly.coefficients.shape[0], -1)
    return sum(c[j] @ Q @ c[j] for j in dims)


@functools.partial(jax.jit, static_argnames=("continuity", "rest_ends", "order"))
def min_jerk_operator(t, continuity: int = 2, rest_ends: bool = True, order: int = MIN_JERK_ORDER) -> jax.Array:
    """G (S*K, W+1): the minimum-jerk coefficients of one dimension are G @ waypoint_values.

    Solves the KKT system of  min c^T Q c  s.t.  A c = b:  [[Q, A^T], [A, 0]] [c; lambda] = [0; b]
    once for all right-hand sides b = E w. It depends only on the times t, so it is built once
    per set of times and applied to any positions (linear, hence differentiable in them).
    Q is scaled by the mean h^5 (the minimiser does not change) to balance the KKT blocks.
    """
    t = jnp.asarray(t, dtype=float)
    A, E = _constraint_rows(t, continuity, rest_ends, order)
    Q = jerk_cost_matrix(t, order) * jnp.mean(jnp.diff(t)) ** 5
    m, n = A.shape
    kkt = jnp.block([[Q, A.T], [A, jnp.zeros((m, m), A.dtype)]])
    rhs = jnp.concatenate([jnp.zeros((n, E.shape[1]), A.dtype), E], axis=0)
    return jnp.linalg.solve(kkt, rhs)[:n]


def _poly_from_operator(w: Waypoints, G, order: int) -> PiecewisePoly:
    vals = _waypoint_values(w)  # (W+1, 4)
    n_seg = w.t.shape[-1] - 1
    coef = (G @ vals).T.reshape(N_DIMS, n_seg, order + 1)
    return PiecewisePoly(breaks=jnp.asarray(w.t), coefficients=coef)


@jax.jit
def min_jerk(waypoints: Waypoints) -> PiecewisePoly:
    """Minimum-jerk piecewise quintic through every waypoint, at rest at both ends.

    Minimises integral (d^3/dt^3)^2 for each of x, y, z and yaw subject to the waypoints,
    v = a = 0 at t_0 and t_S (yaw: rate and its derivative zero) and C^2 continuity at the
    interior knots. Jerk and snap continuity are not imposed: they are the optimality conditions
    of this problem, so the solution is the C^4 quintic spline (the minimiser over all
    functions). Note: the paper's global problem also names the yaw rate; rest ends need a
    higher-order yaw profile, so yaw gets the same minimum-jerk treatment (as the paper's data
    set's 'minimum jerk' references). jit-able; linear in the waypoint values.
    """
    G = min_jerk_operator(waypoints.t, 2, True, MIN_JERK_ORDER)
    return _poly_from_operator(waypoints, G, MIN_JERK_ORDER)


@functools.partial(jax.jit, static_argnames=("continuity", "rest_ends", "order"))
def affine_parametrisation(
    waypoints: Waypoints, continuity: int = 2, rest_ends: bool = True, order: int = MIN_JERK_ORDER
):
    """(c_p, Z): every coefficient set satisfying ``constraint_matrix(...)`` exactly is
    ``coefficients[j].reshape(-1) = c_p[j].reshape(-1) + Z @ xi[j]`` for some xi (4, n - m).

    c_p (4, S, K) is the minimum-jerk solution under these constraints (so xi = 0 is the
    minimum-jerk warm start); Z (S*K, n - m) is an orthonormal null-space basis of A.
    """
    A, _ = _constraint_rows(waypoints.t, continuity, rest_ends, order)
    G = min_jerk_operator(waypoints.t, continuity, rest_ends, order)
    c_p = _poly_from_operator(waypoints, G, order).coefficients
    return c_p, null_space_basis(A)


@functools.partial(jax.jit, static_argnames=("order",))
def piecewise_linear(waypoints: Waypoints, order: int = MIN_JERK_ORDER) -> PiecewisePoly:
    """The paper's 'polynomial without smoothness constraints' baseline.

    The piecewise-linear interpolant of the waypoints (x, y, z, yaw), stored with ``order + 1``
    coefficients (zero-padded, default quintic, so that it shares shapes and sampling maps with
    ``min_jerk``). Its exact derivatives are the feed-forward: the velocity and yaw rate are
    constant on each segment and step at the waypoints (it does not start or end at rest inside
    [t_0, t_S]); acceleration and jerk are zero.
    """
    vals = _waypoint_values(waypoints)  # (W+1, 4)
    n_seg = waypoints.t.shape[-1] - 1
    coef = jnp.zeros((N_DIMS, n_seg, order + 1), vals.dtype)
    coef = coef.at[:, :, 0].set(vals[:-1].T).at[:, :, 1].set((vals[1:] - vals[:-1]).T)
    return PiecewisePoly(breaks=jnp.asarray(waypoints.t), coefficients=coef)


class ReferenceWindow(NamedTuple):
    """A sampled reference r_{0:N} (N+1, 14) and its sample times (N+1,)."""

    t: jax.Array
    r: jax.Array


@functools.partial(jax.jit, static_argnames=("N",))
def sample(poly: PiecewisePoly, dt: float, N: int) -> ReferenceWindow:
    """r_{0:N} at t_n = t_0 + n dt via ``evaluate``."""
    t = poly.breaks[0] + dt * jnp.arange(N + 1, dtype=poly.breaks.dtype)
    return ReferenceWindow(t=t, r=evaluate(poly, t))
