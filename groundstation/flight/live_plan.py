"""In-flight receding-horizon replanning of a dynamics-aware mission (paper: "we allow for
replanning after every 300 time steps"; ARCHITECTURE.md, planner.replan).

Before flight, ``groundstation.flight.planning.plan_mission`` has solved EVERY window offline (x_0 of
window k+1 predicted along window k by the planner's model), and that Plan is what the flight
starts with. In flight, window k is re-solved shortly before it is flown, from what the vehicle
actually does:

1. At plan time t_k - ``lead_s`` (t_k = the start of ``mission[k]``; with the default lead this
   is while window k-1 flies, or the take-off / hover for k = 0), ``FlightReplanner.tick`` (called
   by the mission's flight loop, never blocking) takes the latest ODOMETRY and hands it to a
   worker thread.
2. The worker builds the planner state x_meas = (p, v, R, c, w) from it in mission coordinates
   (:func:`planner_state`) and predicts the state at the splice time t_k by rolling the planner's
   closed loop (system, policy) from x_meas along the reference being flown
   (:func:`predict_at`: ``planner.replan.predict_state`` over the remaining reference, as one
   fixed-length program so that flight never compiles). That prediction is window k's x_0.
3. ``planner.replan.Replanner.submit(k, x_0)`` solves window k in its own worker thread
   (boundary conditions: the previous window's end, ``end="anchored"``, exactly as offline),
   and its model check flies minimum jerk under the same boundary conditions instead when the
   planner's closed loop from x_0 finds the learned window worse (the outcome says so).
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
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ReplanConfig",
    "ReplanError",
    "LivePlan",
    "WindowOutcome",
    "FlightReplanner",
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


# --------------------------------------------------------------------------------------------
# The flight replanner
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WindowOutcome:
    """What happened to the in-flight re-solve of window k (times are plan times, s)."""

    k: int
    spliced: bool
    reason: str  # "spliced" or why the pre-planned window was kept
    t_measured: float | None = None
    t_submitted: float | None = None
    t_decided: float | None = None
    prediction_steps: int | None = None
    solve_time_s: float | None = None
    iterations: int | None = None
    converged: bool | None = None
    in_domain: bool | None = None
    jumps: dict | None = None
    method: str | None = None  # of the spliced window: dynamics_aware, or min_jerk when the
    # model check (planner.replan) turned the learned one down

    def message(self) -> str:
        if self.spliced:
            what = " minimum jerk (the model check found the learned window worse)" if self.method == "min_jerk" else ""
            return (
                f"replan mission[{self.k}]: spliced{what} (solve {self.solve_time_s:.3f} s, "
                f"{self.iterations} iterations, x_0 from odometry at t={self.t_measured:.2f} s "
                f"+ {self.prediction_steps} predicted steps)"
            )
        return f"replan mission[{self.k}] {self.reason}: kept the pre-planned window"


class FlightReplanner:
    """Re-solve a dynamics-aware mission's windows in flight (see the module docstring).

    mission: groundstation.flight.mission_config.Mission; setup: groundstation.flight.planning.DynamicsAwareSetup
    (the same penalty, model and problem form as the offline plan); live: the LivePlan the
    streamer reads (initially the offline plan); frame: its MissionFrame; limits: the
    planner.feasibility.VehicleLimits a plan must respect (mission's and PX4's); t_plan_fn(): the
    plan time now; odometry_fn(): the latest Odometry; recorder: the flight recorder;
    notify(text): a thread-safe one-line report of each outcome (console)."""

    def __init__(
        self,
        mission,
        setup,
        live: LivePlan,
        *,
        frame,
        limits,
        t_plan_fn,
        odometry_fn,
        recorder=None,
        notify: Callable[[str], None] | None = None,
        config: ReplanConfig = ReplanConfig(),
    ):
        from groundstation.flight.planning import mission_windows
        from planner import replan as rp

        self.mission, self.setup, self.live, self.frame = mission, setup, live, frame
        self.limits, self.config = limits, config
        self.t_plan_fn, self.odometry_fn = t_plan_fn, odometry_fn
        self.rec, self.notify = recorder, notify
        self.n_steps = int(mission.trajectory.window_steps)
        self.dt = float(mission.trajectory.dt_s)
        if config.lead_s > self.n_steps * self.dt + 1e-9:
            raise ReplanError(f"lead_s {config.lead_s:g} s exceeds the window ({self.n_steps * self.dt:g} s)")
        windows = mission_windows(mission)
        plan = live.plan
        names = [s.name for s in plan.mission_segments]
        if names != [f"mission[{k}]" for k in range(len(windows))]:
            raise ReplanError(f"the plan's windows {names} are not the mission's {len(windows)}")
        self.t_splice = [plan.segment(f"mission[{k}]").t0 for k in range(len(windows))]
        self.shift = self.t_splice[0] - float(np.asarray(windows[0].t)[0])
        # The solves run in a worker of our own (so that close() never waits for one).
        self._solver = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="replan-solve")
        self.replanner = rp.Replanner(
            windows,
            setup.config,
            penalty=setup.penalty,
            system=setup.system,
            policy=setup.policy,
            end="anchored",
            executor=self._solver,
        )
        self._jobs = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="replan-flight")
        self._next = 0
        self._stopped = False
        self._lock = threading.Lock()
        self.outcomes: list[WindowOutcome] = []

    @property
    def n_windows(self) -> int:
        return len(self.t_splice)

    # -- before flight -------------------------------------------------------------------------
    def warmup(self) -> float:
        """Compile what flight needs (the prediction rollout; the solve was compiled by the
        offline plan in this process, or loads from planner.compile_cache), so no compilation
        happens in flight. Returns the seconds it took."""
        import jax

        t0 = time.perf_counter()
        x = self.setup.hover_state(np.zeros(3), 0.0)
        xk, _ = predict_at(
            self.setup.system,
            self.setup.policy,
            x,
            self.live.plan,
            self.t_splice[0] - self.config.lead_s,
            self.t_splice[0],
            self.n_steps,
            self.dt,
        )
        jax.block_until_ready(xk)
        self.setup.penalty.domain_report(x, _window_ref(self.live.plan, self.t_splice[0], self.n_steps, self.dt))
        return time.perf_counter() - t0

    # -- in flight (event loop) ----------------------------------------------------------------
    def tick(self) -> None:
        """Submit the next window whose time has come (non-blocking; call it every few tens of
        ms from the flight loop)."""
        if self._stopped or self._next >= self.n_windows:
            return
        k = self._next
        t_now = self.t_plan_fn()
        if t_now < self.t_splice[k] - self.config.lead_s:
            return
        self._next += 1
        odo = self.odometry_fn()
        self._jobs.submit(self._job, k, odo, t_now)

    def close(self) -> None:
        """Stop: no further submissions; queued work is dropped (a solve already running ends on
        its own in its worker and is recorded, never spliced after the mission ended)."""
        self._stopped = True
        self._jobs.shutdown(wait=False, cancel_futures=True)
        self._solver.shutdown(wait=False, cancel_futures=True)

    # -- the worker ----------------------------------------------------------------------------
    def _t_meas(self, odo, t_now: float) -> float:
        """Plan time of an odometry sample (its receive time on the ground station's clock)."""
        return t_now - (time.monotonic() - float(odo.t_recv))

    def _job(self, k: int, odo, t_submit: float) -> None:
        try:
            self._solve_and_splice(k, odo, t_submit)
        except Exception as exc:
            self._finish(
                WindowOutcome(
                    k, False, f"failed ({type(exc).__name__}: {exc})", t_submitted=t_submit, t_decided=self._now()
                )
            )

    def _now(self) -> float:
        return float(self.t_plan_fn())

    def _solve_and_splice(self, k: int, odo, t_submit: float) -> None:
        cfg, s = self.config, self.setup
        t_k = self.t_splice[k]
        if odo is None:
            self._finish(
                WindowOutcome(k, False, "impossible (no odometry)", t_submitted=t_submit, t_decided=self._now())
            )
            self._stopped = True  # later windows need this one submitted first
            return
        t_meas = self._t_meas(odo, self._now())
        plan = self.live.plan
        a_ref = plan.setpoint(t_meas)[6:9]
        x_meas = planner_state(odo, self.frame, a_ref, s.vehicle.gravity)
        x0, n_pred = predict_at(s.system, s.policy, x_meas, plan, t_meas, t_k, self.n_steps, self.dt)
        fut = self.replanner.submit(k, x0)
        base = dict(t_measured=t_meas, t_submitted=t_submit, prediction_steps=n_pred)
        wait = (t_k - cfg.guard_s) - self._now()
        try:
            sol = fut.result(timeout=max(wait, 0.0))
        except cf.TimeoutError:
            self._finish(
                WindowOutcome(
                    k,
                    False,
                    f"late (not solved {cfg.guard_s:g} s before the splice at t={t_k:.2f} s)",
                    t_decided=self._now(),
                    **base,
                )
            )
            fut.add_done_callback(lambda f, k=k: self._record_late(k, f))
            return
        seg = self.replanner.segment(k).shifted(self.shift)
        d = seg.diagnostics
        base.update(
            solve_time_s=sol.solve_time_s, iterations=sol.iterations, converged=sol.converged, method=seg.method
        )
        report = s.penalty.domain_report(x0, _window_ref_from(sol.ref))
        base["in_domain"] = bool(report.in_domain)
        reason = None
        if not report.in_domain:
            reason = f"infeasible ({report.message()})"
        cand = replace_segment(plan, seg)
        jumps = join_jumps(cand, seg.name)
        base["jumps"] = jumps
        if reason is None and (jumps["p"] > cfg.tol_p or jumps["v"] > cfg.tol_v or jumps["a"] > cfg.tol_a):
            reason = (
                f"infeasible (does not splice: jumps p {jumps['p']:.2e} m, v {jumps['v']:.2e} "
                f"m/s, a {jumps['a']:.2e} m/s^2)"
            )
        if reason is None:
            from planner.feasibility import check

            rep = check(cand, self.limits, dt=self.dt)
            if not rep.ok:
                reason = f"infeasible ({rep.first_violation()})"
        spliced = False
        if reason is None:

            def in_time() -> bool:
                return not self._stopped and self._now() < t_k - 0.5 * cfg.guard_s

            spliced = self.live.swap(lambda current: replace_segment(current, seg), in_time)
            if not spliced:
                reason = (
                    "late (checked after the swap deadline)"
                    if not self._stopped
                    else "late (the mission left its nominal flight)"
                )
        out = WindowOutcome(k, spliced, "spliced" if spliced else reason, t_decided=self._now(), **base)
        self._record(seg, d, out)
        self._finish(out)

    # -- reports -------------------------------------------------------------------------------
    def _record(self, seg, diag, out: WindowOutcome) -> None:
        if self.rec is None:
            return
        times = np.round(seg.t0 + self.dt * np.arange(int(round((seg.t1 - seg.t0) / self.dt)) + 1), 9)
        times = np.minimum(times, seg.t1)
        from planner.plan import Plan

        refs = Plan.from_segments([seg], diag).evaluate(times)
        info = dataclasses.asdict(diag) if diag is not None else {}
        # The polynomial itself: the log then says exactly what was (or would have been) flown.
        info.update(
            replanned=True,
            spliced=out.spliced,
            reason=out.reason,
            t_measured=out.t_measured,
            prediction_steps=out.prediction_steps,
            poly={
                "breaks": np.asarray(seg.poly.breaks, float).tolist(),
                "coefficients": np.asarray(seg.poly.coefficients, float).tolist(),
            },
        )
        try:
            self.rec.record_plan(
                time.monotonic(),
                times,
                refs,
                kind="window",
                name=seg.name,
                method=seg.method,
                waypoints=seg.waypoints,
                diagnostics=info,
            )
        except Exception:
            pass

    def _record_late(self, k: int, fut) -> None:
        """A late solve that finished after its deadline: recorded (never spliced)."""
        if fut.cancelled() or fut.exception() is not None:
            return
        try:
            seg = self.replanner.segment(k).shifted(self.shift)
        except Exception:
            return
        self._record(seg, seg.diagnostics, WindowOutcome(k, False, "late"))

    def _finish(self, out: WindowOutcome) -> None:
        with self._lock:
            self.outcomes.append(out)
        if self.rec is not None:
            data = {k: v for k, v in dataclasses.asdict(out).items() if v is not None}
            try:
                self.rec.record_event(
                    "info", out.message(), level="info" if out.spliced else "warning", source="replan", data=data
                )
            except Exception:
                pass
        if self.notify is not None:
            try:
                self.notify(out.message())
            except Exception:
                pass

    def summary(self) -> dict:
        """{"windows": n, "spliced": [k...], "kept": {k: reason}} for the flight summary."""
        with self._lock:
            outs = list(self.outcomes)
        return {
            "windows": self.n_windows,
            "spliced": [o.k for o in outs if o.spliced],
            "kept": {str(o.k): o.reason for o in outs if not o.spliced},
        }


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
