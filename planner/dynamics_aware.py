"""Dynamics-aware planning (paper eq. quad-problem; ARCHITECTURE.md "dynamics-aware planning").

The reference is a piecewise polynomial in (x, y, z, psi) (planner.polynomials conventions:
segment i of dimension j is sum_k c^j_{i,k} s^k, s = (t - t_i) / h_i in [0, 1]), sampled into
r_{0:N} = M c (linear), and the planner solves

    minimise_c   sum_{tau in T_w} |r_tau - w_tau|^2  +  g(x_0, r_{0:N}(c))  +  lambda S(c)  +  w_L L(r)

warm-started from minimum jerk, where g is the learned penalty g_hat (``penalty="learned"``) or the
true closed-loop cost rho E + U of the planner's own model differentiated through the rollout
(``penalty="exact"``: the upper bound), S is the integrated squared jerk relative to minimum
jerk's (a small smoothness term: it keeps the optimum unique where g is flat), and L the vehicle's
limits as a smooth term (``limits``; planner.objectives.limit_excess; beyond the paper).

Constraints (the affine set c in C, exact by construction)
----------------------------------------------------------
Every coefficient set is ``c_j = c_p,j + Z xi_j`` with Z an orthonormal basis of the null space of
the affine constraints and c_p the minimum-jerk solution (xi = 0 is the warm start), so every
iterate satisfies, to rounding:
- C^2 (``continuity``, default 2) at every interior knot: position, velocity, acceleration;
- the window's start: position = the first waypoint, velocity and acceleration = ``start``
  (rest by default; the previous window's end values when replanning);
- the window's end: velocity and acceleration = ``end`` (rest by default), or free (``end=None``);
- ``waypoints="hard"`` (the default): the reference passes every waypoint (position and yaw) at
  its time. The paper's form, one unweighted soft term sum |r_tau - w_tau|^2 against g summed
  over 301 steps, lets the optimum shrink the path towards a hover (22-45 cm off the waypoints
  on a prototype, design.md), hence hard waypoints. ``waypoints="soft"`` is the paper's
  formulation (weight ``waypoint_weight``, 1 in the paper) for the reproduction: only the start
  is held.

The flown-path objective (``objective="flown_path"``, beyond the paper)
---------------------------------------------------------------------
The reference's own waypoints are *not* held (its positions at the knots are free, so it may
lead); what is scored is the flown path against the intended path p_int = the minimum-jerk path
through the waypoints (planner.objectives.flown_objective), at K sample times along the path
(``flown_samples="path"``, every ``flown_stride`` steps) or at the waypoint times. The start
(position = where the vehicle is, the splice) stays held, and with ``hold_end`` (default) the
final position too: the plan ends at rest there and the vehicle settles on it. Yaw keeps its
waypoints. Learned version: the penalty's flown-path head predicts p_flown (``flown_hat``).

Solvers: planner.solvers (default optax L-BFGS; the paper's jaxopt L-BFGS-B selectable). The
objective is divided by its value at the warm start, so the gradient tolerance is scale-free.
Every solve is compiled once per shape (number of segments, order, N, policy, vehicle, solver)
by ``jax.jit``'s cache; ``planner.compile_cache`` keeps the programs across processes.
"""

from __future__ import annotations

import dataclasses
import math
import time
from functools import partial
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from planner import objectives as obj
from planner import polynomials as poly
from planner.cost import RHO_DEFAULT
from planner.solvers import PLANNING_SOLVER, SolverConfig, minimise

if TYPE_CHECKING:
    from planner.protocols import System, TrackingPolicy

OBJECTIVES = ("tracking", "flown_path")
PENALTIES = ("learned", "exact")
WAYPOINT_FORMS = ("hard", "soft")
FLOWN_SAMPLES = ("path", "waypoints")
DT = 0.01


class DynamicsAwareError(ValueError):
    """A dynamics-aware planning request that cannot be solved as stated (one-line reason)."""


@dataclasses.dataclass(frozen=True)
class Boundary:
    """Time derivatives of the reference at one end of a window, per dimension (x, y, z, yaw):
    v = (vx, vy, vz, yaw rate) [m/s, rad/s], a = (ax, ay, az, yaw acceleration) [m/s^2, rad/s^2]."""

    v: tuple = (0.0, 0.0, 0.0, 0.0)
    a: tuple = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        for name in ("v", "a"):
            val = tuple(float(x) for x in np.asarray(getattr(self, name), float).reshape(-1))
            if len(val) != 4 or not all(math.isfinite(x) for x in val):
                raise DynamicsAwareError(f"Boundary.{name} must be 4 finite numbers, got {val}")
            object.__setattr__(self, name, val)


REST = Boundary()


DEFAULT_TRUST_RADIUS = 0.5  # for a checkpoint without a selected radius (the original data's reach)


@dataclasses.dataclass(frozen=True)
class DynamicsAwareConfig:
    """Everything that fixes the problem's form (hashable; the defaults are the project's).

    objective: "tracking" (paper) or "flown_path" (beyond the paper, see the module docstring).
    penalty: "learned" (g_hat / flown_hat of a planner.penalty.LearnedPenalty) or "exact" (the
        rollout of the planner's own model: the upper bound).
    waypoints: "hard" (default, null-space parametrisation) or "soft" (the paper's unweighted term,
        ``waypoint_weight`` = 1). Tracking objective only.
    rho: tracking weight of g = rho E + U (and of J_flown).
    order, continuity: polynomial order per segment (quintic) and the continuity imposed at the
        interior knots (2: C^2; higher needs order >= continuity + 3 to leave freedom).
    smoothness: lambda of the relative jerk term lambda * S(c) / S(c_minjerk), added to the
        objective normalised to 1 at the warm start.
    flown_samples, flown_stride: where J_flown samples the path ("path": every stride steps).
    hold_end: flown_path only: keep the reference's final position on the final waypoint.
    trust_radius: R, the largest deviation |Z xi_j| = |xi_j| (coefficient units, m for x, y, z and
        rad for yaw) of each dimension from minimum jerk: the solver's variable z maps to
        xi = R tanh(|z| / R) z / |z| (an open ball, smooth). A learned penalty is only trusted near
        its training data; without a bound the optimiser finds where the network is wrong
        (measured, SE(3), rho = 10, 8 held-out sets, a penalty trained on |xi_j| up to ~0.6: predicted
        g fell to 0.37 of minimum jerk's while the true g rose to 1.24 of it; with R = 0.5 the true
        g fell to 0.94). None (default): the radius selected for the checkpoint on validation sets
        (``PenaltyMeta.trust_radius`` / ``flown_trust_radius``, groundstation.research.trust), else
        DEFAULT_TRUST_RADIUS for a learned penalty and none (inf) for the exact one; a number
        overrides; inf switches it off.
    limits: a planner.feasibility.VehicleLimits, or None (the paper: no limits in the objective).
        Given, the objective gains ``limit_weight`` * L(r) (planner.objectives.limit_excess: the
        squared relative excess of every checked quantity over ``limit_margin`` times its limit,
        and of the geofence), so that the shaped reference stays flyable; the feasibility check
        still decides. Measured on the PX4 checkpoint without it: at R = 5 the true g fell to 0.43
        of minimum jerk's on validation sets, but only 12 % of the plans kept PX4's 220 deg/s body
        rate (minimum jerk: 54 %).
    dt: sample period of r_{0:N}, s.
    solver: planner.solvers.SolverConfig (default PLANNING_SOLVER: the gradient rule, the progress
        rule and 100 iterations at most).
    """

    objective: str = "tracking"
    penalty: str = "learned"
    waypoints: str = "hard"
    waypoint_weight: float = 1.0
    rho: float = RHO_DEFAULT
    order: int = poly.MIN_JERK_ORDER
    continuity: int = 2
    smoothness: float = 1e-2
    flown_samples: str = "path"
    flown_stride: int = 15
    hold_end: bool = True
    trust_radius: float | None = None
    limits: Any | None = None
    limit_weight: float = 10.0
    limit_margin: float = 0.95
    dt: float = DT
    solver: SolverConfig = PLANNING_SOLVER

    def __post_init__(self):
        for name, allowed in (
            ("objective", OBJECTIVES),
            ("penalty", PENALTIES),
            ("waypoints", WAYPOINT_FORMS),
            ("flown_samples", FLOWN_SAMPLES),
        ):
            if getattr(self, name) not in allowed:
                raise DynamicsAwareError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        if self.objective == "flown_path" and self.waypoints == "soft":
            raise DynamicsAwareError(
                "waypoints='soft' is the paper's tracking form; the flown-path "
                "objective does not hold the reference's waypoints at all"
            )
        if not self.rho > 0:
            raise DynamicsAwareError(f"rho must be > 0, got {self.rho}")
        if not self.waypoint_weight > 0:
            raise DynamicsAwareError(f"waypoint_weight must be > 0, got {self.waypoint_weight}")
        if not self.smoothness >= 0:
            raise DynamicsAwareError(f"smoothness must be >= 0, got {self.smoothness}")
        if self.continuity < 2:
            raise DynamicsAwareError(f"continuity must be >= 2 (flyable plans are C^2), got {self.continuity}")
        if self.order < self.continuity + 1 or self.order < 5:
            raise DynamicsAwareError(f"order {self.order} is too low for rest ends and C^{self.continuity} (need >= 5)")
        if self.trust_radius is not None and not self.trust_radius > 0:
            raise DynamicsAwareError(f"trust_radius must be > 0 (inf: none), got {self.trust_radius}")
        if not self.limit_weight >= 0:
            raise DynamicsAwareError(f"limit_weight must be >= 0, got {self.limit_weight}")
        if not 0 < self.limit_margin <= 1:
            raise DynamicsAwareError(f"limit_margin must be in (0, 1], got {self.limit_margin}")
        if self.flown_stride < 1:
            raise DynamicsAwareError(f"flown_stride must be >= 1, got {self.flown_stride}")
        if not self.dt > 0:
            raise DynamicsAwareError(f"dt must be > 0, got {self.dt}")


# --------------------------------------------------------------------------------------------
# Problem construction (host side, float64): constraints, null space, sampling rows
# --------------------------------------------------------------------------------------------


def _row(s: float, h: float, d: int, K: int) -> np.ndarray:
    """d-th *time* derivative row at normalised time s of a segment of duration h."""
    row = np.zeros(K)
    for k in range(d, K):
        row[k] = math.perm(k, d) * (s ** (k - d) if k > d else 1.0) / h**d
    return row


def _place(row: np.ndarray, seg: int, n_seg: int) -> np.ndarray:
    out = np.zeros(n_seg * row.shape[0])
    out[seg * row.shape[0] : (seg + 1) * row.shape[0]] = row
    return out


def constraint_system(
    breaks, values, hold, start: Boundary, end: Boundary | None, continuity: int, order: int, dim: int
):
    """A (m, S K), b (m,) for one dimension ``dim`` (0..3 = x, y, z, yaw).

    Rows: continuity of the time derivatives 0..continuity at the interior knots; the value at
    every knot i with hold[i] (values (S+1,)); velocity and acceleration at the start = ``start``
    and, unless ``end`` is None, at the end = ``end``. Derivative rows are scaled by h^d so that
    every row has O(1) entries (the constraints do not change)."""
    t = np.asarray(breaks, float)
    n_seg, K = t.shape[0] - 1, order + 1
    h = np.diff(t)
    rows, rhs = [], []
    for i in range(1, n_seg):
        for d in range(continuity + 1):
            scale = (0.5 * (h[i - 1] + h[i])) ** d
            rows.append(
                (_place(_row(1.0, h[i - 1], d, K), i - 1, n_seg) - _place(_row(0.0, h[i], d, K), i, n_seg)) * scale
            )
            rhs.append(0.0)
    for i in range(n_seg + 1):
        if hold[i]:
            seg, s = (i, 0.0) if i < n_seg else (n_seg - 1, 1.0)
            rows.append(_place(_row(s, h[seg], 0, K), seg, n_seg))
            rhs.append(float(values[i]))
    for d, key in ((1, "v"), (2, "a")):
        rows.append(_place(_row(0.0, h[0], d, K), 0, n_seg) * h[0] ** d)
        rhs.append(getattr(start, key)[dim] * h[0] ** d)
        if end is not None:
            rows.append(_place(_row(1.0, h[-1], d, K), n_seg - 1, n_seg) * h[-1] ** d)
            rhs.append(getattr(end, key)[dim] * h[-1] ** d)
    A = np.stack(rows)
    if A.shape[0] > A.shape[1]:
        raise DynamicsAwareError(
            f"{A.shape[0]} constraints exceed the {A.shape[1]} coefficients: lower the continuity or raise the order"
        )
    return A, np.asarray(rhs)


def _jerk_matrix(breaks, order: int) -> np.ndarray:
    """Q (S K, S K): c^T Q c = integral of the squared third time derivative."""
    t = np.asarray(breaks, float)
    K = order + 1
    f = np.array([math.perm(k, 3) if k >= 3 else 0 for k in range(K)], float)
    q = np.zeros((K, K))
    for k in range(3, K):
        for l in range(3, K):
            q[k, l] = f[k] * f[l] / (k + l - 5)
    h = np.diff(t)
    Q = np.zeros((len(h) * K, len(h) * K))
    for i, hi in enumerate(h):
        Q[i * K : (i + 1) * K, i * K : (i + 1) * K] = q / hi**5
    return Q


def _null_space(A: np.ndarray) -> np.ndarray:
    _, sv, vt = np.linalg.svd(A, full_matrices=True)
    rank = int(np.sum(sv > 1e-10 * max(sv[0], 1.0)))
    if rank < A.shape[0]:
        raise DynamicsAwareError("the waypoint/continuity constraints are contradictory (rank-deficient)")
    return vt[rank:].T


def _min_jerk_coeffs(Q, A, b) -> np.ndarray:
    """argmin c^T Q c s.t. A c = b (KKT, float64)."""
    n, m = Q.shape[0], A.shape[0]
    scale = np.mean(np.abs(np.diag(Q))) or 1.0
    kkt = np.block([[Q / scale, A.T], [A, np.zeros((m, m))]])
    sol = np.linalg.lstsq(kkt, np.concatenate([np.zeros(n), b]), rcond=None)[0]
    return sol[:n]


def _sampling_rows(breaks, dt: float, n_steps: int, order: int) -> np.ndarray:
    """B (4 derivatives, N+1, S K) at t_n = t_0 + n dt (beyond t_S: end value, zero derivatives)."""
    t = np.asarray(breaks, float)
    n_seg, K = t.shape[0] - 1, order + 1
    B = np.zeros((4, n_steps + 1, n_seg * K))
    slack = 1e-9 * (t[-1] - t[0])
    for n in range(n_steps + 1):
        tn = t[0] + n * dt
        seg = int(np.clip(np.searchsorted(t, tn, side="right") - 1, 0, n_seg - 1))
        h = t[seg + 1] - t[seg]
        s = float(np.clip((tn - t[seg]) / h, 0.0, 1.0))
        inside = tn <= t[-1] + slack
        for d in range(4):
            if d == 0 or inside:
                B[d, n, seg * K : (seg + 1) * K] = _row(s, h, d, K)
    return B


class WindowData(NamedTuple):
    """Device arrays of one planning window (a pytree: batch it with leading axes and vmap).

    c_p (4, S K): the warm start (minimum jerk through the waypoints under the boundary
    conditions); Zp (S K, nzp), Zy (S K, nzy): null-space bases for x, y, z and for yaw;
    B (4, N+1, S K): sampling rows of p, v, a, j; Bw (W+1, S K): value rows at the waypoint
    times; w_vals (W+1, 4); Q (S K, S K): jerk energy; p_int (K, 3): the intended path (minimum
    jerk) at the flown-path sample indices; jerk0: S(c_p)."""

    c_p: jax.Array
    Zp: jax.Array
    Zy: jax.Array
    B: jax.Array
    Bw: jax.Array
    w_vals: jax.Array
    Q: jax.Array
    p_int: jax.Array
    jerk0: jax.Array


class Window(NamedTuple):
    """A planning window: its device data and the host-side facts about it."""

    data: WindowData
    breaks: np.ndarray  # (S+1,) knot times = waypoint times
    waypoint_idx: np.ndarray  # (W+1,) sample index of each waypoint time (nearest)
    flown_idx: tuple  # sample indices of J_flown
    n_steps: int  # N
    c_p64: np.ndarray  # float64 copies: the plan's coefficients are assembled on the
    Zp64: np.ndarray  # host in float64 from the solver's xi, so that the constraints
    Zy64: np.ndarray  # (waypoints, splices) hold to ~1e-12, not to float32 rounding
    B64: np.ndarray


def flown_indices(config: DynamicsAwareConfig, waypoint_idx, n_steps: int) -> tuple:
    """Sample indices of the flown-path objective (t = 0 excluded: the flown path starts at x_0)."""
    if config.flown_samples == "waypoints":
        return tuple(int(i) for i in waypoint_idx if i > 0)
    return tuple(range(config.flown_stride, n_steps + 1, config.flown_stride))


def build_window(
    waypoints: poly.Waypoints,
    config: DynamicsAwareConfig,
    n_steps: int | None = None,
    start: Boundary = REST,
    end: Boundary | None = REST,
    flown_idx: tuple | None = None,
) -> Window:
    """Host-side construction of one window (float64, then float32 on the device).

    ``n_steps`` defaults to the waypoints' span / dt (300 for the paper's 3 s). ``end=None``
    leaves the end velocity and acceleration free."""
    t = np.asarray(waypoints.t, float)
    p = np.asarray(waypoints.p, float)
    yaw = np.asarray(waypoints.yaw, float)
    if t.ndim != 1:
        raise DynamicsAwareError(f"build_window takes one waypoint set, got t of shape {t.shape}")
    span = t[-1] - t[0]
    if n_steps is None:
        n_steps = int(round(span / config.dt))
    if n_steps < 1:
        raise DynamicsAwareError(f"the window must have at least one step, got N = {n_steps}")
    n_seg, order = t.shape[0] - 1, config.order
    vals = np.concatenate([p, yaw[:, None]], axis=1)  # (W+1, 4)
    all_held = np.ones(n_seg + 1, bool)
    if config.objective == "flown_path":
        hold_p = np.zeros(n_seg + 1, bool)
        hold_p[0] = True
        hold_p[-1] = config.hold_end
        hold_y = all_held
    elif config.waypoints == "soft":
        hold_p = np.zeros(n_seg + 1, bool)
        hold_p[0] = True
        hold_y = hold_p
    else:
        hold_p = hold_y = all_held
    Q = _jerk_matrix(t, order)
    c_p, Zs = [], {}
    for j in range(4):
        A_full, b_full = constraint_system(t, vals[:, j], all_held, start, end, config.continuity, order, j)
        c_p.append(_min_jerk_coeffs(Q, A_full, b_full))
    for key, hold in (("p", hold_p), ("y", hold_y)):
        A, _ = constraint_system(t, vals[:, 0], hold, start, end, config.continuity, order, 0)
        Zs[key] = _null_space(A)
    c_p = np.stack(c_p)
    B = _sampling_rows(t, config.dt, n_steps, order)
    K = order + 1
    Bw = np.stack(
        [_place(_row(0.0 if i < n_seg else 1.0, 1.0, 0, K), min(i, n_seg - 1), n_seg) for i in range(n_seg + 1)]
    )
    waypoint_idx = np.clip(np.round((t - t[0]) / config.dt).astype(int), 0, n_steps)
    if flown_idx is None:
        flown_idx = flown_indices(config, waypoint_idx, n_steps)
    flown_idx = tuple(int(i) for i in flown_idx)
    if any(not 0 <= i <= n_steps for i in flown_idx) or not flown_idx:
        raise DynamicsAwareError(f"flown-path sample indices must lie in 0..{n_steps}, got {flown_idx}")
    r_int = np.einsum("ns,js->nj", B[0], c_p)  # (N+1, 4)
    jerk0 = float(np.einsum("js,st,jt->", c_p, Q, c_p))
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    data = WindowData(
        c_p=f32(c_p),
        Zp=f32(Zs["p"]),
        Zy=f32(Zs["y"]),
        B=f32(B),
        Bw=f32(Bw),
        w_vals=f32(vals),
        Q=f32(Q),
        p_int=f32(r_int[list(flown_idx), :3]),
        jerk0=f32(jerk0),
    )
    return Window(
        data=data,
        breaks=t,
        waypoint_idx=waypoint_idx,
        flown_idx=flown_idx,
        n_steps=n_steps,
        c_p64=c_p,
        Zp64=Zs["p"],
        Zy64=Zs["y"],
        B64=B,
    )


def host_coefficients(window: Window, xi) -> np.ndarray:
    """c = c_p + Z xi in float64 on the host (4, S K)."""
    xp, xy = (np.asarray(a, np.float64) for a in xi)
    return window.c_p64 + np.concatenate([xp @ window.Zp64.T, (window.Zy64 @ xy)[None]], axis=0)


def host_reference(window: Window, coeffs64: np.ndarray) -> np.ndarray:
    """r_{0:N} (N+1, 14) in float64 from float64 coefficients."""
    D = np.einsum("dns,js->dnj", window.B64, coeffs64)
    return np.concatenate([D[0, :, :3], D[1, :, :3], D[2, :, :3], D[3, :, :3], D[0, :, 3:4], D[1, :, 3:4]], axis=-1)


def stack_windows(windows) -> Window:
    """Batch windows of identical shapes (leading axis on every WindowData leaf) for a vmapped
    solve; host facts are taken from the first (they must agree in shape)."""
    windows = list(windows)
    shapes = {tuple(l.shape for l in w.data) for w in windows}
    if len(shapes) != 1:
        raise DynamicsAwareError("windows of different shapes cannot be solved as one batch")
    if any(not np.allclose(w.breaks, windows[0].breaks) for w in windows):
        raise DynamicsAwareError("a batch of windows must share its waypoint times")
    data = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[w.data for w in windows])
    return windows[0]._replace(data=data, c_p64=np.stack([w.c_p64 for w in windows]))


# --------------------------------------------------------------------------------------------
# The objective and the compiled solve
# --------------------------------------------------------------------------------------------


def zero_xi(data: WindowData):
    """The warm start xi = 0 (minimum jerk) for a window: (xi_p (3, nzp), xi_y (nzy,))."""
    return (jnp.zeros((3, data.Zp.shape[-1]), data.c_p.dtype), jnp.zeros((data.Zy.shape[-1],), data.c_p.dtype))


def squash(xi, radius: float):
    """xi -> R tanh(|xi_j| / R) xi_j / |xi_j| per dimension row (identity for R = inf)."""
    if not math.isfinite(radius):
        return xi
    xp, xy = xi

    def one(v, axis):
        n = jnp.sqrt(jnp.sum(v * v, axis=axis, keepdims=True) + 1e-12)
        return v * (radius * jnp.tanh(n / radius) / n)

    return one(xp, -1), one(xy, -1)


def coefficients(xi, data: WindowData) -> jax.Array:
    """c = c_p + Z xi, flattened (4 dims, S K)."""
    xp, xy = xi
    return data.c_p + jnp.concatenate([xp @ data.Zp.T, (data.Zy @ xy)[None]], axis=0)


class ObjectiveTerms(NamedTuple):
    """The objective's parts at one point: waypoint = sum |r_tau - w_tau|^2 (m^2 + rad^2);
    penalty = g (tracking) or J_flown (flown path), learned or exact as configured;
    jerk = S(c); total = the minimised objective in its own units (waypoint term only when soft,
    weighted) + penalty, without the smoothness and limit terms; limits = L(r), the limit term
    before its weight (0 when the configuration has no limits)."""

    waypoint: jax.Array
    penalty: jax.Array
    jerk: jax.Array
    total: jax.Array
    limits: jax.Array


@dataclasses.dataclass(frozen=True)
class _Static:
    """The static part of a compiled solve."""

    term: Any
    solver: SolverConfig
    smoothness: float
    soft_weight: float  # 0: waypoints not in the objective (hard, or flown path)
    n_steps: int
    trust_radius: float = math.inf
    limits: obj.LimitBounds | None = None
    limit_weight: float = 0.0


def _terms(st: _Static, params, z, data: WindowData, x0) -> ObjectiveTerms:
    c = coefficients(squash(z, st.trust_radius), data)
    r = obj.assemble_reference(data.B, c)
    wp = obj.waypoint_error(data.Bw, c, data.w_vals)
    if st.term.kind == "tracking":
        pen = st.term(params, x0, r)
    else:
        pen = obj.flown_objective(st.term, params, x0, r, data.p_int, st.n_steps)
    total = st.soft_weight * wp + pen
    lim = obj.limit_excess(r, st.limits) if st.limits is not None else jnp.zeros((), r.dtype)
    return ObjectiveTerms(waypoint=wp, penalty=pen, jerk=obj.jerk_energy(data.Q, c), total=total, limits=lim)


class SolveOutput(NamedTuple):
    xi: Any
    coeffs: jax.Array  # (4, S K)
    ref: jax.Array  # (N+1, 14)
    before: ObjectiveTerms
    after: ObjectiveTerms
    iterations: jax.Array
    converged: jax.Array
    grad_norm: jax.Array
    stalled: jax.Array


def _solve_one(st: _Static, params, data: WindowData, x0) -> SolveOutput:
    xi0 = zero_xi(data)
    before = _terms(st, params, xi0, data, x0)
    f0 = jax.lax.stop_gradient(jnp.maximum(before.total, 1e-12))
    j0 = jax.lax.stop_gradient(jnp.maximum(data.jerk0, 1e-9))

    def fun(xi):
        t = _terms(st, params, xi, data, x0)
        # the limit term is relative already (excess / limit): it is not divided by f0
        return t.total / f0 + st.smoothness * t.jerk / j0 + st.limit_weight * t.limits

    res = minimise(fun, xi0, st.solver)
    after = _terms(st, params, res.x, data, x0)
    xi = squash(res.x, st.trust_radius)
    c = coefficients(xi, data)
    return SolveOutput(
        xi=xi,
        coeffs=c,
        ref=obj.assemble_reference(data.B, c),
        before=before,
        after=after,
        iterations=res.iterations,
        converged=res.converged,
        grad_norm=res.grad_norm,
        stalled=jnp.asarray(res.stalled),
    )


@partial(jax.jit, static_argnums=0)
def _solve_jit(st: _Static, params, data: WindowData, x0) -> SolveOutput:
    return _solve_one(st, params, data, x0)


@partial(jax.jit, static_argnums=0)
def _solve_batch_jit(st: _Static, params, data: WindowData, x0) -> SolveOutput:
    return jax.vmap(lambda d, x: _solve_one(st, params, d, x))(data, x0)


# --------------------------------------------------------------------------------------------
# Penalty terms from the configuration
# --------------------------------------------------------------------------------------------


def make_term(
    config: DynamicsAwareConfig,
    window: Window,
    *,
    penalty=None,
    system: System | None = None,
    policy: TrackingPolicy | None = None,
):
    """The objective's penalty term (planner.objectives) and its run-time params."""
    if config.penalty == "exact":
        if system is None or policy is None:
            raise DynamicsAwareError("penalty='exact' needs the system and policy to roll out")
        params = obj.exact_params(config.rho)
        if config.objective == "tracking":
            return obj.ExactTracking(system=system, policy=policy), params
        return obj.ExactFlown(system=system, policy=policy, idx=window.flown_idx), params
    if penalty is None:
        raise DynamicsAwareError("penalty='learned' needs a LearnedPenalty (planner.penalty)")
    meta = getattr(penalty, "meta", None)
    if meta is None or not hasattr(penalty, "cost_params"):
        raise DynamicsAwareError(f"penalty must be a planner.penalty.LearnedPenalty, got {type(penalty).__name__}")
    if int(meta.N) != window.n_steps or abs(float(meta.dt) - config.dt) > 1e-12:
        raise DynamicsAwareError(
            f"the penalty was trained for N = {meta.N}, dt = {meta.dt} s; the "
            f"window has N = {window.n_steps}, dt = {config.dt} s"
        )
    params = obj.learned_params(penalty, config.rho)
    if config.objective == "tracking":
        from planner.penalty import check_rho

        check_rho(meta, config.rho)  # the rho must be one the checkpoint was trained / measured for
        per_rho = None if meta.mode == "rho_free" else float(config.rho)
        return obj.LearnedTracking(meta=meta, per_rho=per_rho), params
    return obj.LearnedFlown(meta=meta, idx=window.flown_idx), params


def learned_flown_indices(penalty) -> tuple | None:
    """The sample steps the penalty's flown-path head predicts (``meta.flown_indices``)."""
    meta = getattr(penalty, "meta", None)
    idx = getattr(meta, "flown_indices", None)
    return None if idx is None else tuple(int(i) for i in idx)


def trust_radius_for(config: DynamicsAwareConfig, meta=None) -> float:
    """The trust radius R a solve uses (see DynamicsAwareConfig.trust_radius): the config's number
    if given; else, for a learned penalty, the one selected for its checkpoint and objective
    (``meta.trust_radius`` or ``meta.flown_trust_radius``, 0 when none was selected) or
    DEFAULT_TRUST_RADIUS; inf for the exact penalty."""
    if config.trust_radius is not None:
        return float(config.trust_radius)
    if config.penalty == "exact":
        return math.inf
    field = "trust_radius" if config.objective == "tracking" else "flown_trust_radius"
    r = float(getattr(meta, field, 0.0)) if meta is not None else 0.0
    return r if r > 0 else DEFAULT_TRUST_RADIUS


def static_for(config: DynamicsAwareConfig, term, n_steps: int) -> _Static:
    soft = config.waypoint_weight if (config.objective == "tracking" and config.waypoints == "soft") else 0.0
    bounds = None
    if config.limits is not None and config.limit_weight > 0:
        bounds = obj.LimitBounds.from_limits(config.limits, config.limit_margin, dt=config.dt)
    return _Static(
        term=term,
        solver=config.solver,
        smoothness=float(config.smoothness),
        soft_weight=float(soft),
        n_steps=int(n_steps),
        trust_radius=trust_radius_for(config, getattr(term, "meta", None)),
        limits=bounds,
        limit_weight=float(config.limit_weight) if bounds else 0.0,
    )


class Solution(NamedTuple):
    """One solved window, host side: the polynomial, its sampled reference and the numbers."""

    poly: poly.PiecewisePoly
    ref: np.ndarray  # (N+1, 14)
    before: ObjectiveTerms  # at the minimum-jerk warm start
    after: ObjectiveTerms
    iterations: int
    converged: bool
    grad_norm: float
    solve_time_s: float
    waypoint_rms_m: float  # reference vs waypoints at the waypoint times
    window: Window
    screen: Screen | None = None  # planner.replan's model check, when it ran
    stalled: bool = False  # the solver's progress rule stopped it (planner.solvers)


class Screen(NamedTuple):
    """A learned window checked against minimum jerk under the same boundary conditions by the
    planner's own model (``model_objective``: the configured objective's exact value from a
    closed-loop rollout from x_0) and by the vehicle's limits themselves (``limit_value`` at
    margin 1, zero inside them): ``accepted`` iff the learned window is no worse on both;
    otherwise minimum jerk is flown in its place."""

    learned: float
    min_jerk: float
    limits_learned: float
    limits_min_jerk: float
    accepted: bool

    def describe(self) -> str:
        verdict = "kept" if self.accepted else "replaced by minimum jerk"
        return (
            f"model check: objective {self.learned:.4g} (learned) vs {self.min_jerk:.4g} "
            f"(minimum jerk), limit excess {self.limits_learned:.3g} vs {self.limits_min_jerk:.3g}: "
            f"{verdict}"
        )


def _to_poly(window: Window, coeffs64: np.ndarray, order: int) -> poly.PiecewisePoly:
    """Host float64 PiecewisePoly (the form planner.plan stores)."""
    n_seg = window.breaks.shape[0] - 1
    return poly.PiecewisePoly(
        breaks=np.asarray(window.breaks, np.float64),
        coefficients=np.asarray(coeffs64, np.float64).reshape(4, n_seg, order + 1),
    )


def _waypoint_residual64(window: Window, coeffs64: np.ndarray) -> np.ndarray:
    """(W+1, 4) reference minus waypoint (x, y, z, yaw) at the waypoint times, host float64."""
    return np.asarray(window.data.Bw, np.float64) @ coeffs64.T - np.asarray(window.data.w_vals, np.float64)


def _waypoint_rms64(window: Window, coeffs64: np.ndarray) -> float:
    d = _waypoint_residual64(window, coeffs64)[:, :3]
    return float(np.sqrt(np.mean(np.sum(d**2, axis=-1))))


def min_jerk_solution(window: Window, order: int) -> Solution:
    """The window's warm start, minimum jerk under its boundary conditions, as a Solution: no
    solve (0 iterations, converged), its own waypoint error and jerk, no penalty (nan). What
    planner.replan flies when a solve is late or its model check turns a learned window down."""
    c64 = window.c_p64
    wp = float(np.sum(_waypoint_residual64(window, c64) ** 2))
    jerk = float(np.einsum("js,st,jt->", c64, np.asarray(window.data.Q, np.float64), c64))
    nan = float("nan")
    terms = ObjectiveTerms(waypoint=wp, penalty=nan, jerk=jerk, total=nan, limits=nan)
    return Solution(
        poly=_to_poly(window, c64, order),
        ref=host_reference(window, c64),
        before=terms,
        after=terms,
        iterations=0,
        converged=True,
        grad_norm=0.0,
        solve_time_s=0.0,
        waypoint_rms_m=_waypoint_rms64(window, c64),
        window=window,
    )


def solve_window(
    window: Window,
    x0,
    config: DynamicsAwareConfig,
    *,
    penalty=None,
    system: System | None = None,
    policy: TrackingPolicy | None = None,
) -> Solution:
    """Solve one window (compiled once per shape; later calls reuse the program). The returned
    polynomial and reference are assembled in float64 (``host_coefficients``)."""
    term, params = make_term(config, window, penalty=penalty, system=system, policy=policy)
    st = static_for(config, term, window.n_steps)
    t0 = time.perf_counter()
    out = _solve_jit(st, params, window.data, x0)
    out = jax.block_until_ready(out)
    dt = time.perf_counter() - t0
    c64 = host_coefficients(window, out.xi)
    host = lambda t: ObjectiveTerms(*(float(v) for v in t))
    return Solution(
        poly=_to_poly(window, c64, config.order),
        ref=host_reference(window, c64),
        before=host(out.before),
        after=host(out.after),
        iterations=int(out.iterations),
        converged=bool(out.converged),
        grad_norm=float(out.grad_norm),
        solve_time_s=dt,
        waypoint_rms_m=_waypoint_rms64(window, c64),
        window=window,
        stalled=bool(out.stalled),
    )


def solve_batch(
    windows: Window,
    x0s,
    config: DynamicsAwareConfig,
    *,
    penalty=None,
    system: System | None = None,
    policy: TrackingPolicy | None = None,
) -> SolveOutput:
    """vmapped solve of a stacked batch of windows (``stack_windows``) from a batch of x0 (leading
    axis); returns the device SolveOutput with a leading batch axis (for the evaluation)."""
    term, params = make_term(config, windows, penalty=penalty, system=system, policy=policy)
    st = static_for(config, term, windows.n_steps)
    return jax.block_until_ready(_solve_batch_jit(st, params, windows.data, x0s))


@partial(jax.jit, static_argnums=(0, 1))
def _model_value_jit(term, n_steps: int, params, x0, ref, p_int):
    if term.kind == "tracking":
        return term(params, x0, ref)
    return obj.flown_objective(term, params, x0, ref, p_int, n_steps)


def model_objective(
    config: DynamicsAwareConfig, window: Window, x0, ref, *, system: System, policy: TrackingPolicy
) -> float:
    """The configured objective's penalty part, exact (closed-loop rollout of the planner's model
    from x0 along ``ref`` (N+1, 14)): rho E + U for tracking, J_flown for the flown path; plus the
    soft waypoint term when the waypoints are soft."""
    exact = dataclasses.replace(config, penalty="exact")
    term, params = make_term(exact, window, system=system, policy=policy)
    r = jnp.asarray(ref, jnp.float32)
    v = float(_model_value_jit(term, int(window.n_steps), params, x0, r, window.data.p_int))
    if config.objective == "tracking" and config.waypoints == "soft":
        vals = np.asarray(ref, float)[window.waypoint_idx][:, [0, 1, 2, 12]]
        v += config.waypoint_weight * float(np.sum((vals - np.asarray(window.data.w_vals, float)) ** 2))
    return v


def limit_value(config: DynamicsAwareConfig, ref, margin: float | None = None) -> float:
    """L(r) of the configured limits (0 without limits), aimed at ``margin`` of each (default the
    configuration's; 1: the limits themselves, 0 exactly when the feasibility check passes)."""
    if config.limits is None:
        return 0.0
    b = obj.LimitBounds.from_limits(config.limits, config.limit_margin if margin is None else margin, dt=config.dt)
    return float(_limit_jit(b, jnp.asarray(ref, jnp.float32)))


@partial(jax.jit, static_argnums=0)
def _limit_jit(bounds, ref):
    return obj.limit_excess(ref, bounds)


# --------------------------------------------------------------------------------------------
# A solved window as a segment of the Plan
# --------------------------------------------------------------------------------------------


def jerk_integral(window: Window, coeffs) -> float:
    """Integral of |d^3 p / dt^3|^2 over x, y, z (m^2/s^5), host float64."""
    c = np.asarray(coeffs, float).reshape(4, -1)[:3]
    Q = np.asarray(window.data.Q, float)
    return float(np.einsum("js,st,jt->", c, Q, c))


def solution_segment(
    sol: Solution, k: int, waypoints: poly.Waypoints, config: DynamicsAwareConfig, *, penalty=None, x0=None
):
    """The PlanSegment ``mission[k]`` of a solved window, with its PlanDiagnostics (objective terms
    at the solution, iterations, solve time, converged, penalty in its training domain)."""
    from planner.plan import ObjectiveTerms as PlanTerms
    from planner.plan import PlanDiagnostics, PlanSegment

    in_domain = None
    if config.penalty == "learned" and penalty is not None and x0 is not None:
        in_domain = bool(penalty.domain_report(x0, jnp.asarray(sol.ref)).in_domain)
    method = "min_jerk" if sol.screen is not None and not sol.screen.accepted else "dynamics_aware"
    host = sol.poly
    coef = np.asarray(host.coefficients, np.float64)
    pen = None if math.isnan(sol.after.penalty) else sol.after.penalty  # nan: minimum jerk, no solve
    terms = PlanTerms(waypoint_error=sol.after.waypoint, jerk_integral=jerk_integral(sol.window, coef), penalty=pen)
    diag = PlanDiagnostics(
        method=method,
        iterations=sol.iterations,
        objective=terms,
        solve_time_s=sol.solve_time_s,
        converged=sol.converged,
        penalty_in_domain=in_domain,
        note=None if sol.screen is None else sol.screen.describe(),
    )
    w_host = poly.Waypoints(
        t=np.asarray(waypoints.t, float), p=np.asarray(waypoints.p, float), yaw=np.asarray(waypoints.yaw, float)
    )
    return PlanSegment(
        name=f"mission[{k}]",
        t0=float(host.breaks[0]),
        t1=float(host.breaks[-1]),
        poly=host,
        method=method,
        waypoints=w_host,
        diagnostics=diag,
    )
