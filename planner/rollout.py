"""Closed-loop rollouts x_{t+1} = f(x_t, pi(x_t, r_t)) and their tracking cost (planner.cost).

``rollout(system, policy, x0, ref)`` runs N = len(ref) - 1 controller steps with ``lax.scan``:
states x_0..x_N (N+1), inputs u_0..u_{N-1} (N), and E, U of g = rho E + U. It is differentiable
w.r.t. ref and x0 (jax.grad through the scan). ``rollout_batch`` runs a batch of (x0, ref).

It is generic over (system, policy) pairs with these shapes (frozen dataclasses, hashable, so they
are static arguments to jit):

    system.step(x, u, dt) -> x           one control period, ZOH input
    system.position(x) -> (k,)           read-outs used by the cost ...
    system.yaw(x) -> ()
    system.ref_position(r) -> (k,)       ... and the same read-outs of a reference row r_t
    system.ref_yaw(r) -> ()
    system.u_hover() -> (m,)             the input the cost's deviation is measured from
    policy.init(x0) -> cstate            cstate: any pytree (() for a stateless policy)
    policy.act(cstate, x, r_t) -> (u, cstate)
    policy.dt                            the controller period it assumes, s (Python float)

The input at step t is computed from x_t and r_t, then held for dt (x_{t+1} = step(x_t, u_t)).

Batches: ``rollout_batch`` (trajectories) and ``rollout_cost_batch`` (E, U only, accumulated in
the scan carry) take x0s with a leading batch axis B and refs (B, N+1, d). By default a batch is
``vmap(rollout)``. If both system and policy declare ``component_first = True`` (their code
indexes components on the leading axis and broadcasts over trailing ones, as planner.quadrotor /
se3 / px4_cascade do), the batch is moved to the trailing axis and the same scan runs on
structure-of-arrays data, which XLA vectorises far better on CPU; results come back batch-first
either way. ``chunk`` runs the batch as sequential chunks (lax.map), see ``_batched``.
"""

from __future__ import annotations

from functools import partial
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from planner.cost import RHO_DEFAULT, CostWeights, input_cost, tracking_cost, tracking_error
from planner.geometry import dot, wrap_angle

if TYPE_CHECKING:
    from planner.protocols import System, TrackingPolicy


class Rollout(NamedTuple):
    """xs: states x_0..x_N (pytree with leading N+1), us: (N, m) inputs, E, U: scalars.
    (From rollout_batch every field has a leading batch axis B.)"""

    xs: Any
    us: jnp.ndarray
    E: jnp.ndarray
    U: jnp.ndarray

    def g(self, rho=RHO_DEFAULT):
        """g = rho * E + U."""
        return tracking_cost(self.E, self.U, rho)


def _check(system: System, policy: TrackingPolicy, ref, ndim: int):
    for name in ("step", "position", "yaw", "ref_position", "ref_yaw", "u_hover"):
        if not callable(getattr(system, name, None)):
            raise TypeError(f"system {type(system).__name__} has no method {name}()")
    for name in ("init", "act"):
        if not callable(getattr(policy, name, None)):
            raise TypeError(f"policy {type(policy).__name__} has no method {name}()")
    dt = getattr(policy, "dt", None)
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not dt > 0:
        raise TypeError(f"policy.dt must be a positive Python float, got {dt!r}")
    shape = getattr(ref, "shape", None)
    if shape is None or len(shape) != ndim or shape[-2 if ndim == 3 else 0] < 2:
        want = "(N+1, d)" if ndim == 2 else "(B, N+1, d)"
        raise ValueError(f"ref must have shape {want} with N >= 1, got {shape}")


def _scan(system: System, policy: TrackingPolicy, x0, ref, weights: CostWeights) -> Rollout:
    """The closed loop on ref (N+1, d, *batch) (time first; any trailing axes are a batch)."""
    dt = float(policy.dt)

    def body(carry, r_t):
        x, cs = carry
        u, cs = policy.act(cs, x, r_t)
        x_next = system.step(x, u, dt)
        return (x_next, cs), (x_next, u, system.position(x_next), system.yaw(x_next))

    _, (xs_next, us, ps, psis) = jax.lax.scan(body, (x0, policy.init(x0)), ref[:-1])

    def prepend(a, b):
        return jnp.concatenate([jnp.asarray(a)[None], b], axis=0)

    xs = jax.tree_util.tree_map(prepend, x0, xs_next)
    p = prepend(system.position(x0), ps)
    psi = prepend(system.yaw(x0), psis)
    p_ref = jax.vmap(system.ref_position)(ref)
    psi_ref = jax.vmap(system.ref_yaw)(ref)
    E = tracking_error(p, psi, p_ref, psi_ref)
    U = input_cost(us, system.u_hover(us.dtype), weights)
    return Rollout(xs=xs, us=us, E=E, U=U)


def rollout(system: System, policy: TrackingPolicy, x0, ref, weights: CostWeights = CostWeights()) -> Rollout:
    """Closed loop from x0 along ref (N+1, d): see the module docstring."""
    _check(system, policy, ref, 2)
    return _scan(system, policy, x0, ref, weights)


def _component_first(system, policy) -> bool:
    return bool(getattr(system, "component_first", False) and getattr(policy, "component_first", False))


def _batched(fn, system, policy, x0s, refs, chunk: int | None):
    """Apply fn(x0, ref) -> pytree over a batch, batch-first in and out.

    Component-first pairs run as structure-of-arrays scans (batch in the trailing axis), in
    chunks of ``chunk`` samples mapped sequentially with lax.map: XLA's CPU backend compiles a
    scan whose carry is small into one kernel, and past a few tens of kB of carry falls back to
    a much slower per-operation execution, so moderate chunks are several times faster than one
    wide scan. Other pairs are vmapped (chunked the same way when chunk is given)."""
    B = refs.shape[0]
    soa = _component_first(system, policy)
    if chunk is None or chunk >= B:
        if soa:
            to_last = partial(jnp.moveaxis, source=0, destination=-1)
            out = fn(jax.tree_util.tree_map(to_last, x0s), to_last(refs))
            return jax.tree_util.tree_map(partial(jnp.moveaxis, source=-1, destination=0), out)
        return jax.vmap(fn)(x0s, refs)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    n = -(-B // chunk)
    pad = n * chunk - B

    def split(a):  # (B, ...) -> (n, chunk, ...), padding with copies of sample 0
        if pad:
            a = jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])], axis=0)
        return a.reshape((n, chunk) + a.shape[1:])

    x0c = jax.tree_util.tree_map(split, x0s)
    rc = split(refs)
    if soa:

        def one(args):
            x0, r = args
            to_last = partial(jnp.moveaxis, source=0, destination=-1)
            out = fn(jax.tree_util.tree_map(to_last, x0), to_last(r))
            return jax.tree_util.tree_map(partial(jnp.moveaxis, source=-1, destination=0), out)
    else:

        def one(args):
            return jax.vmap(fn)(*args)

    out = jax.lax.map(one, (x0c, rc))
    return jax.tree_util.tree_map(lambda a: a.reshape((n * chunk,) + a.shape[2:])[:B], out)


def rollout_batch(
    system: System, policy: TrackingPolicy, x0s, refs, weights: CostWeights = CostWeights(), chunk: int | None = 64
) -> Rollout:
    """A batch of rollouts: x0s pytree with leading B, refs (B, N+1, d) -> Rollout with leading B.
    ``chunk``: run the batch in sequential chunks of this size (see ``_batched``; None: at once).
    The result does not depend on chunk."""
    _check(system, policy, refs, 3)
    return _batched(lambda x0, r: _scan(system, policy, x0, r, weights), system, policy, x0s, refs, chunk)


def _scan_cost(system: System, policy: TrackingPolicy, x0, ref, weights: CostWeights):
    """(E, U) of the closed loop, accumulated in the scan carry (no trajectory is stored)."""
    dt = float(policy.dt)
    uh = system.u_hover(ref.dtype)

    def stage_E(x, r_t):
        e = system.position(x) - system.ref_position(r_t)
        return dot(e, e) + wrap_angle(system.yaw(x) - system.ref_yaw(r_t)) ** 2

    def body(carry, r_t):
        x, cs, E, U = carry
        u, cs = policy.act(cs, x, r_t)
        m = u.shape[0]
        extra = (1,) * (u.ndim - 1)
        du = u - uh.reshape((m,) + extra)
        D = jnp.asarray(weights.D, u.dtype).reshape((m,) + extra)
        E = E + stage_E(x, r_t)
        U = U + dot(D * du, du)
        return (system.step(x, u, dt), cs, E, U), None

    zero = jnp.zeros(ref.shape[2:], ref.dtype)
    (x_N, _, E, U), _ = jax.lax.scan(body, (x0, policy.init(x0), zero, zero), ref[:-1])
    return E + stage_E(x_N, ref[-1]), U


def rollout_cost(system: System, policy: TrackingPolicy, x0, ref, weights: CostWeights = CostWeights()):
    """(E, U) of one closed loop without storing the trajectory (cheaper; differentiable)."""
    _check(system, policy, ref, 2)
    return _scan_cost(system, policy, x0, ref, weights)


def rollout_cost_batch(
    system: System, policy: TrackingPolicy, x0s, refs, weights: CostWeights = CostWeights(), chunk: int | None = 64
):
    """(E (B,), U (B,)) for a batch, in chunks (default 64, the fastest size measured on CPU)."""
    _check(system, policy, refs, 3)
    return _batched(lambda x0, r: _scan_cost(system, policy, x0, r, weights), system, policy, x0s, refs, chunk)


@partial(jax.jit, static_argnums=(0, 1, 4, 5))
def rollout_cost_batch_jit(
    system: System, policy: TrackingPolicy, x0s, refs, weights: CostWeights = CostWeights(), chunk: int | None = 64
):
    """jit-compiled rollout_cost_batch (system, policy, weights, chunk static)."""
    return rollout_cost_batch(system, policy, x0s, refs, weights, chunk)


@partial(jax.jit, static_argnums=(0, 1, 4))
def rollout_jit(system: System, policy: TrackingPolicy, x0, ref, weights: CostWeights = CostWeights()) -> Rollout:
    """jit-compiled rollout (system, policy, weights static)."""
    return rollout(system, policy, x0, ref, weights)


@partial(jax.jit, static_argnums=(0, 1, 4, 5))
def rollout_batch_jit(
    system: System, policy: TrackingPolicy, x0s, refs, weights: CostWeights = CostWeights(), chunk: int | None = 64
) -> Rollout:
    """jit-compiled rollout_batch."""
    return rollout_batch(system, policy, x0s, refs, weights, chunk)


def cost(system: System, policy: TrackingPolicy, x0, ref, rho=RHO_DEFAULT, weights: CostWeights = CostWeights()):
    """g_{rho,pi}(x0, ref) = rho E + U from one rollout (differentiable w.r.t. ref)."""
    ro = rollout(system, policy, x0, ref, weights)
    return tracking_cost(ro.E, ro.U, rho)
