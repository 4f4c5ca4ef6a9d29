"""In-flight receding-horizon replanning of a dynamics-aware mission (paper: "we allow for
replanning after every 300 time steps"; ARCHITECTURE.md, planner.replan).

Before flight, ``groundstation.flight.planning.plan_mission`` has solved EVERY window offline (x_0 of
window k+1 predicted along window k by the planner's model), and that Plan is what the flight
starts with. In flight, window k is re-solved shortly before it is flown, from what the vehicle
actually does:

1. At plan time t_k - ``lead_s`` (t_k = the start of ``mission[k]``; with the default lead this
   is while window k-1 flies, or the take-off / hover for k = 0),
   ``groundstation.flight.replanner.FlightReplanner.tick`` (called by the mission's flight loop,
   never blocking) takes the latest ODOMETRY and sends it, with the Plan being flown, to the
   planning process (``groundstation.flight.replan_worker``: its own process, niced, so that a
   solve takes neither the streamer's core nor its GIL).
2. There, the planner state x_meas = (p, v, R, c, w) is built from it in mission coordinates
   (:func:`planner_state`) and the state at the splice time t_k predicted by rolling the
   planner's closed loop (system, policy) from x_meas along the reference being flown
   (:func:`predict_at`: ``planner.replan.predict_state`` over the remaining reference, as one
   fixed-length program so that flight never compiles). That prediction is window k's x_0.
3. ``planner.replan.Replanner.submit(k, x_0)`` solves window k (boundary conditions: the
   previous window's end, ``end="anchored"``, exactly as offline), and its model check flies
   minimum jerk under the same boundary conditions instead when the planner's closed loop from
   x_0 finds the learned window worse (the outcome says so).
4. The result is spliced into the Plan the streamer reads (:class:`LivePlan`, one atomic
   reference swap under a lock) only if ALL hold: it is ready ``guard_s`` before t_k, the
   penalty's input stayed in its training domain, the whole new plan passes
   ``planner.feasibility.check`` against the mission's and PX4's limits, and the new window's
   start and end match the neighbouring segments of the plan being flown in p, v and a (checked
   numerically, :func:`join_jumps`). Otherwise the pre-planned window stays, and an event
   "replan mission[k] <why>: kept the pre-planned window" is logged: never silently.

Every re-solved window is recorded (``recorder.record_plan(kind="window", ...)``, with
``replanned`` / ``spliced`` / ``reason`` in its diagnostics), spliced or not. The 100 Hz stream
never waits: the streamer's program reads ``LivePlan.plan`` (one attribute read) and a swap only
ever replaces a segment that starts at least ``guard_s`` in the future.

This module holds the plan being flown and the arithmetic of a splice (pure functions, used by
the planning process); ``replanner`` decides, ``replan_worker`` computes.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ReplanConfig",
    "ReplanError",
    "LivePlan",
    "planner_state",
    "predict_at",
    "join_jumps",
    "replace_segment",
]


class ReplanError(ValueError):
    """A flight replanner that cannot be set up as asked (one-line reason)."""


@dataclass(frozen=True)
class ReplanConfig:
    """When to re-solve and how strictly to splice.

    lead_s: window k is submitted at plan time t_k - lead_s (at most one window duration: the
        prediction rolls at most N steps). Shorter predicts from fresher odometry; longer leaves
        more time for the solve on a loaded machine.
    guard_s: a solution must be ready, checked and swapped in at least this long before t_k.
    tol_p, tol_v, tol_a: largest |jump| of position (m), velocity (m/s), acceleration (m/s^2)
        accepted where the new window meets its neighbours (windows are assembled in float64 and
        meet to ~1e-12; anything visible means the boundary conditions differ).
    """

    lead_s: float = 1.5
    guard_s: float = 0.25
    tol_p: float = 1e-6
    tol_v: float = 1e-6
    tol_a: float = 1e-5

    def __post_init__(self):
        if not (self.lead_s > 0 and self.guard_s >= 0 and self.lead_s > self.guard_s):
            raise ReplanError(f"need lead_s > guard_s >= 0, got {self.lead_s}, {self.guard_s}")
        if not all(x > 0 for x in (self.tol_p, self.tol_v, self.tol_a)):
            raise ReplanError("continuity tolerances must be > 0")


# --------------------------------------------------------------------------------------------
# The plan the streamer reads
# --------------------------------------------------------------------------------------------


class LivePlan:
    """The Plan being flown, swapped atomically. Readers (the streamer's 100 Hz program) read
    ``live.plan`` once per setpoint: one attribute read, so they see the old or the new Plan,
    never a mixture. Writers swap under a lock, with a last check of the deadline."""

    def __init__(self, plan):
        self._plan = plan
        self._lock = threading.Lock()
        self.swaps = 0
        #: called after each swap (the streamer's ``reprogram``: the ticks it prepared ahead
        #: from the old plan are prepared again)
        self.on_swap: Callable[[], None] | None = None

    @property
    def plan(self):
        return self._plan

    def swap(self, make_new: Callable, still_in_time: Callable[[], bool]) -> bool:
        """Under the lock: new = make_new(current); swap it in if still_in_time(). Returns
        whether it was swapped."""
        with self._lock:
            new = make_new(self._plan)
            if not still_in_time():
                return False
            self._plan = new
            self.swaps += 1
        if self.on_swap is not None:
            self.on_swap()
        return True


def replace_segment(plan, segment):
    """The same Plan with the segment of ``segment.name`` replaced (same t0, t1)."""
    from planner.plan import Plan

    old = plan.segment(segment.name)
    if abs(old.t0 - segment.t0) > 1e-9 or abs(old.t1 - segment.t1) > 1e-9:
        raise ReplanError(
            f"{segment.name}: replacement spans [{segment.t0:g}, {segment.t1:g}] s, "
            f"the plan's [{old.t0:g}, {old.t1:g}] s"
        )
    segs = [segment if s.name == segment.name else s for s in plan.segments]
    return Plan.from_segments(segs, plan.diagnostics)


def _own_ends(segment) -> tuple[np.ndarray, np.ndarray]:
    """(r at t0, r at t1) of one segment's own polynomial (exact ends, no neighbour involved)."""
    from planner.plan import Plan

    own = Plan.from_segments([segment], _DIAG)
    tab = own._table
    return tab[0][:, 0].copy(), tab[-1].sum(axis=-1)


def join_jumps(plan, name: str) -> dict:
    """Largest |jump| of p, v, a where segment ``name`` meets its neighbours in ``plan``, from
    the segments' own polynomials: {"p": m, "v": m/s, "a": m/s^2}."""
    names = plan.names
    i = names.index(name)
    seg = plan.segments[i]
    start, end = _own_ends(seg)
    out = {"p": 0.0, "v": 0.0, "a": 0.0}
    pairs = []
    if i > 0:
        pairs.append((_own_ends(plan.segments[i - 1])[1], start))
    if i + 1 < len(names):
        pairs.append((end, _own_ends(plan.segments[i + 1])[0]))
    for a, b in pairs:
        d = np.abs(a - b)
        out["p"] = max(out["p"], float(d[0:3].max()), float(d[12]))
        out["v"] = max(out["v"], float(d[3:6].max()), float(d[13]))
        out["a"] = max(out["a"], float(d[6:9].max()))
    return out


# --------------------------------------------------------------------------------------------
# The vehicle state as the planner sees it
# --------------------------------------------------------------------------------------------


def planner_state(odometry, frame, a_ref, gravity: float):
    """planner.quadrotor.QuadState (float32, mission coordinates) from an ODOMETRY (local ENU,
    ``groundstation.vehicle.state.Odometry``) and the mission frame.

    p = R_h^T (p_local - o), v = R_h^T v_local, R = R_h^T R_local (R_h the frame's heading
    rotation), w = the body rates (FLU, frame-independent). The actual collective thrust c is
    not measured: it is taken as the thrust that produces the reference's acceleration a_ref
    with the measured attitude, c = (R e3) . (a_ref + g e3) (the value a tracking vehicle is
    near; hover gives g)."""
    import jax.numpy as jnp

    from groundstation import wire
    from planner.quadrotor import QuadState

    Rh = frame._R
    p = frame.position_to_mission(np.asarray(odometry.p, float))
    v = np.asarray(odometry.v, float) @ Rh
    R = Rh.T @ wire.quat_wxyz_to_matrix(np.asarray(odometry.q, float))
    c = float(R[:, 2] @ (np.asarray(a_ref, float) + np.array([0.0, 0.0, gravity])))
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return QuadState(p=f32(p), v=f32(v), R=f32(R), c=f32(c), w=f32(np.asarray(odometry.w, float)))


def _rollout_states(system, policy, x0, ref):
    from planner.rollout import rollout

    return rollout(system, policy, x0, ref).xs


_ROLLOUT_JIT = {}


def _rollout_jit():
    import jax

    if "f" not in _ROLLOUT_JIT:
        _ROLLOUT_JIT["f"] = jax.jit(_rollout_states, static_argnums=(0, 1))
    return _ROLLOUT_JIT["f"]


def predict_at(system, policy, x_meas, plan, t_meas: float, t_target: float, n_steps: int, dt: float):
    """The state at plan time t_target predicted from x_meas (measured at t_meas) by the
    planner's closed loop along ``plan``'s reference: planner.replan.predict_state over the
    remaining reference r(t_meas .. t_target). Rolled as one fixed program of n_steps steps
    (r(t_meas + n dt), n = 0..n_steps) whose state at n = round((t_target - t_meas) / dt) is
    taken: the controller is causal, so the steps after it do not change it, and the flight
    never compiles a new shape. Returns (QuadState, steps predicted)."""
    import jax
    import jax.numpy as jnp

    n = int(round((t_target - t_meas) / dt))
    if n > n_steps:
        raise ReplanError(f"cannot predict {n} steps ahead with a {n_steps}-step rollout")
    n = max(n, 0)
    times = t_meas + dt * np.arange(n_steps + 1)
    ref = jnp.asarray(plan.evaluate(times), jnp.float32)
    xs = _rollout_jit()(system, policy, x_meas, ref)
    return jax.tree_util.tree_map(lambda a: a[n], xs), n


def _window_ref(plan, t0: float, n_steps: int, dt: float):
    import jax.numpy as jnp

    return jnp.asarray(plan.evaluate(t0 + dt * np.arange(n_steps + 1)), jnp.float32)


def _window_ref_from(ref):
    import jax.numpy as jnp

    return jnp.asarray(ref, jnp.float32)


def _diag():
    from planner.plan import ObjectiveTerms, PlanDiagnostics

    return PlanDiagnostics("replan", 0, ObjectiveTerms(0.0, 0.0), 0.0, True)


_DIAG = _diag()
