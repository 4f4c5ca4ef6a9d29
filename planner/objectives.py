"""The terms of the dynamics-aware planning objective (paper eq. quad-problem and beyond).

Over polynomial coefficients c (r_{0:N} = M c, linear):

    J(c) = sum_{tau in T_w} |r_tau - w_tau|^2  +  g_{rho,pi}(x_0, r_{0:N})          (paper)

with g either the learned penalty g_hat = exp(phi(mu)) (``LearnedTracking``) or the true
closed-loop cost rho E + U from a differentiable rollout of the planner's own model
(``ExactTracking``: the upper bound of what any learned penalty can reach).

The flown-path objective (beyond the paper) scores the *flown* path against the *intended* path
p_int (the minimum-jerk path through the waypoints) instead of the reference against the
waypoints, so that the reference may lead the vehicle:

    J_flown(c) = rho * (N + 1) / K * sum_{k=1..K} |p_flown(t_k; x_0, r) - p_int(t_k)|^2

at K sample times t_k (the waypoint times, or every few steps along the path; the factor
(N+1)/K makes it comparable to E, which sums over all N+1 steps). p_flown is the rollout's
position (``ExactFlown``) or the learned flown-path head's prediction (``LearnedFlown``).

Each penalty term is a frozen (hashable) dataclass: a static argument of ``jit``; whatever
arrays it needs at run time (network weights) come in separately as ``params`` so that one
compiled program serves every checkpoint of the same shape.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp

from planner.cost import CostWeights
from planner.params import GRAVITY
from planner.rollout import rollout

# --------------------------------------------------------------------------------------------
# Reference from coefficients, and the terms that depend only on it
# --------------------------------------------------------------------------------------------


def assemble_reference(B: jax.Array, coeffs: jax.Array) -> jax.Array:
    """r_{0:N} (N+1, 14) from the derivative sampling rows B (4 derivatives, N+1, S*K) and the
    flattened coefficients (4 dims, S*K): [p, v, a, j] of x, y, z then yaw and yaw rate."""
    D = jnp.einsum("dns,js->dnj", B, coeffs)  # (4 derivatives, N+1, 4 dims)
    return jnp.concatenate([D[0, :, :3], D[1, :, :3], D[2, :, :3], D[3, :, :3], D[0, :, 3:4], D[1, :, 3:4]], axis=-1)


def waypoint_error(Bw: jax.Array, coeffs: jax.Array, w_vals: jax.Array) -> jax.Array:
    """sum_tau |r_tau - w_tau|^2 over position and yaw: Bw (W+1, S*K) the value rows at the
    waypoint times, w_vals (W+1, 4) = (x, y, z, yaw)."""
    vals = Bw @ coeffs.T  # (W+1, 4)
    return jnp.sum((vals - w_vals) ** 2)


def jerk_energy(Q: jax.Array, coeffs: jax.Array) -> jax.Array:
    """sum_j c_j^T Q c_j: integrated squared jerk (and yaw jerk), Q block-diagonal per segment."""
    return jnp.sum(jnp.einsum("js,st,jt->j", coeffs, Q, coeffs))


def flown_error(p_flown: jax.Array, p_int: jax.Array) -> jax.Array:
    """sum_k |p_flown,k - p_int,k|^2 over K samples (K, 3)."""
    return jnp.sum((p_flown - p_int) ** 2)


# --------------------------------------------------------------------------------------------
# Penalty terms: g (tracking) or the flown path, exact or learned
# --------------------------------------------------------------------------------------------

# Every term is called as term(params, x0, ref) with params = (rho, weights): rho is a run-time
# scalar (one compiled program serves every rho), weights the network's arrays (None if exact).


@dataclasses.dataclass(frozen=True)
class ExactTracking:
    """g_{rho,pi}(x_0, r) = rho E + U from a closed-loop rollout (planner.rollout) of
    ``system`` under ``policy``: the true cost, differentiated through lax.scan."""

    system: Any
    policy: Any
    weights: CostWeights = CostWeights()
    kind: str = dataclasses.field(default="tracking", init=False)
    learned: bool = dataclasses.field(default=False, init=False)

    def __call__(self, params, x0, ref):
        ro = rollout(self.system, self.policy, x0, ref, self.weights)
        return params[0] * ro.E + ro.U


def learned_params(penalty, rho):
    """params for a learned term: (rho, (cost_params, flown_params)) of a LearnedPenalty."""
    return (jnp.float32(rho), (tuple(penalty.cost_params), penalty.flown_params))


def exact_params(rho):
    return (jnp.float32(rho), None)


def _rebuild(meta, weights):
    from planner.penalty import LearnedPenalty

    return LearnedPenalty(meta=meta, cost_params=tuple(weights[0]), flown_params=weights[1])


@dataclasses.dataclass(frozen=True)
class LearnedTracking:
    """g_hat(x_0, r) of a learned penalty (planner.penalty.LearnedPenalty).

    ``meta`` (the checkpoint's PenaltyMeta, hashable) is static; the weights come in at run time,
    never baked into the program, so one compiled solve serves every checkpoint of the same
    architecture. A rho-free checkpoint gives g_hat = rho exp(phi_E) + exp(phi_U) with rho a run-time
    value; a per-rho checkpoint (the paper's one network per rho) needs ``per_rho`` = the rho of its
    network (static: it selects the network)."""

    meta: Any
    per_rho: float | None = None
    kind: str = dataclasses.field(default="tracking", init=False)
    learned: bool = dataclasses.field(default=True, init=False)

    def __call__(self, params, x0, ref):
        pen = _rebuild(self.meta, params[1])
        if self.meta.mode == "rho_free":
            le, lu = pen.log_terms(x0, ref)
            return params[0] * jnp.exp(le) + jnp.exp(lu)
        return pen.g_hat(x0, ref, self.per_rho)


@dataclasses.dataclass(frozen=True)
class ExactFlown:
    """Flown positions p_flown(t_k) (K, 3) at the sample indices ``idx`` from a rollout."""

    system: Any
    policy: Any
    idx: tuple
    kind: str = dataclasses.field(default="flown_path", init=False)
    learned: bool = dataclasses.field(default=False, init=False)

    def __call__(self, params, x0, ref):
        ro = rollout(self.system, self.policy, x0, ref)
        p = jax.vmap(self.system.position)(ro.xs)
        return p[jnp.asarray(self.idx)]


@dataclasses.dataclass(frozen=True)
class LearnedFlown:
    """Flown positions predicted by the learned flown-path head, ``flown_hat(x0, ref)`` (K, 3), at
    the steps ``meta.flown_indices`` it was trained for (``idx`` must equal them)."""

    meta: Any
    idx: tuple
    kind: str = dataclasses.field(default="flown_path", init=False)
    learned: bool = dataclasses.field(default=True, init=False)

    def __post_init__(self):
        if tuple(self.idx) != tuple(self.meta.flown_indices):
            raise ValueError(f"flown-path samples {self.idx} differ from the head's {tuple(self.meta.flown_indices)}")

    def __call__(self, params, x0, ref):
        return _rebuild(self.meta, params[1]).flown_hat(x0, ref)


def flown_objective(term, params, x0, ref, p_int_samples, n_steps: int):
    """J_flown = rho (N+1)/K sum_k |p_flown,k - p_int,k|^2 for a flown-path term."""
    p_flown = term(params, x0, ref)
    K = p_int_samples.shape[0]
    return params[0] * (n_steps + 1) / K * flown_error(p_flown, p_int_samples)


def true_costs(
    system,
    policy,
    x0,
    ref,
    rho,
    weights: CostWeights = CostWeights(),
    waypoint_idx: jax.Array | None = None,
    w_pos: jax.Array | None = None,
):
    """The fair comparison's numbers from one closed-loop rollout: E, U, g_true = rho E + U and,
    given the waypoint sample indices and positions, the flown path's RMS waypoint distance (m)."""
    ro = rollout(system, policy, x0, ref, weights)
    out = {"E": ro.E, "U": ro.U, "g_true": rho * ro.E + ro.U}
    if waypoint_idx is not None:
        p = jax.vmap(system.position)(ro.xs)[waypoint_idx]
        out["flown_waypoint_rms_m"] = jnp.sqrt(jnp.mean(jnp.sum((p - w_pos) ** 2, axis=-1)))
    return out


# --------------------------------------------------------------------------------------------
# The vehicle's limits as a smooth term (beyond the paper)
# --------------------------------------------------------------------------------------------

#: Geofence excess (m) that costs as much as exceeding a rate limit by 100 %.
FENCE_SCALE_M = 0.1
#: How far inside the geofence the limit term aims when it aims under the limits (margin < 1).
FENCE_INSET_M = 0.05


@dataclasses.dataclass(frozen=True)
class LimitBounds:
    """The bounds the limit term keeps a reference under (hashable: static in the compiled
    solve), from a planner.feasibility.VehicleLimits shrunk by ``margin`` (< 1 aims under the
    limit, so that a plan the check samples more finely, or float32 rounding, does not land on
    it). inf (or thrust_min <= 0) switches a bound off. Units as VehicleLimits; ``cos_tilt`` is
    cos(margin * max_tilt); ``fence`` is () or ("cylinder", R, z_min, z_max) or
    ("box", x_min, x_max, y_min, y_max, z_min, z_max) in plan coordinates, moved inwards by
    ``fence_inset_m`` (default FENCE_INSET_M when margin < 1, none at the limits themselves).
    ``yaw_accel`` bounds |psi_ddot|, taken from the samples' yaw rate every ``dt`` s as the
    feasibility check takes it (PX4's real yaw authority is below MC_YAWRATE_MAX's promise)."""

    speed_xy: float
    speed_up: float
    speed_down: float
    accel: float
    thrust_max: float
    thrust_min: float
    cos_tilt: float
    body_rate: float
    yaw_rate: float
    fence: tuple = ()
    yaw_accel: float = math.inf
    dt: float = 0.01

    @classmethod
    def from_limits(
        cls, limits, margin: float = 0.95, fence_inset_m: float | None = None, dt: float = 0.01
    ) -> LimitBounds:
        if not 0 < margin <= 1:
            raise ValueError(f"limit margin must be in (0, 1], got {margin}")
        if fence_inset_m is None:
            fence_inset_m = FENCE_INSET_M if margin < 1 else 0.0
        m = lambda v: float(v) * margin
        fence = ()
        gf = limits.geofence
        if gf is not None:
            z = (gf.z_min + fence_inset_m, gf.z_max - fence_inset_m)
            if gf.shape == "cylinder":
                fence = ("cylinder", float(gf.max_radius) - fence_inset_m) + z
            else:
                fence = (
                    "box",
                    gf.x_min + fence_inset_m,
                    gf.x_max - fence_inset_m,
                    gf.y_min + fence_inset_m,
                    gf.y_max - fence_inset_m,
                ) + z
        t_min = float(limits.thrust_min)
        return cls(
            speed_xy=m(limits.max_speed_xy),
            speed_up=m(limits.max_speed_up),
            speed_down=m(limits.max_speed_down),
            accel=m(limits.max_accel),
            thrust_max=GRAVITY + margin * (float(limits.thrust_max) - GRAVITY),
            thrust_min=t_min + (1 - margin) * (GRAVITY - t_min) if t_min > 0 else 0.0,
            cos_tilt=math.cos(margin * float(limits.max_tilt)),
            body_rate=m(limits.max_body_rate),
            yaw_rate=m(limits.max_yaw_rate),
            fence=fence,
            yaw_accel=m(limits.max_yaw_accel),
            dt=float(dt),
        )


def _safe_norm(x, axis=-1):
    return jnp.sqrt(jnp.sum(x * x, axis=axis) + 1e-9)


def limit_excess(ref: jax.Array, b: LimitBounds) -> jax.Array:
    """L(r) = sum over the samples and the limits of relu(q / q_max - 1)^2: the relative excess of
    every quantity planner.feasibility checks (speeds, |a|, thrust c = |a + g e3| both ways, tilt,
    roll/pitch body rate |j_perp| / c, yaw rate and acceleration) by differential flatness, plus the geofence excess
    in units of FENCE_SCALE_M. Zero inside the bounds, smooth (C^1) across them."""
    v, a, j, yaw_rate = ref[:, 3:6], ref[:, 6:9], ref[:, 9:12], ref[:, 13]
    f = a + jnp.array([0.0, 0.0, GRAVITY], ref.dtype)
    c = _safe_norm(f)
    n = f / c[:, None]
    j_perp = j - jnp.sum(j * n, axis=-1, keepdims=True) * n
    rel = []

    def over(q, bound):
        if math.isfinite(bound):
            rel.append(jax.nn.relu(q / bound - 1.0))

    over(_safe_norm(v[:, :2]), b.speed_xy)
    over(jax.nn.relu(v[:, 2]), b.speed_up)
    over(jax.nn.relu(-v[:, 2]), b.speed_down)
    over(_safe_norm(a), b.accel)
    over(c, b.thrust_max)
    if b.thrust_min > 0:
        rel.append(jax.nn.relu(1.0 - c / b.thrust_min))
    if b.cos_tilt > 0:  # 1 - cos(tilt) is monotone in the tilt and smooth at zero tilt
        rel.append(jax.nn.relu((1.0 - n[:, 2]) / (1.0 - b.cos_tilt) - 1.0))
    over(_safe_norm(j_perp) / c, b.body_rate)
    over(jnp.abs(yaw_rate), b.yaw_rate)
    if math.isfinite(b.yaw_accel) and ref.shape[0] > 1:
        over(jnp.abs(jnp.gradient(yaw_rate, b.dt)), b.yaw_accel)  # np.gradient, as the check
    p = ref[:, 0:3]
    if b.fence:
        if b.fence[0] == "cylinder":
            _, radius, z_min, z_max = b.fence
            out = [_safe_norm(p[:, :2]) - radius]
        else:
            _, x0, x1, y0, y1, z_min, z_max = b.fence
            out = [x0 - p[:, 0], p[:, 0] - x1, y0 - p[:, 1], p[:, 1] - y1]
        out += [z_min - p[:, 2], p[:, 2] - z_max]
        rel += [jax.nn.relu(e) / FENCE_SCALE_M for e in out]
    if not rel:
        return jnp.zeros((), ref.dtype)
    return sum(jnp.sum(e * e) for e in rel)
