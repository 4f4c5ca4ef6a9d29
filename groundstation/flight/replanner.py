"""The flight replanner: when each window is re-solved in flight, and whether its solution is
spliced into the plan being flown (the steps are in ``groundstation.flight.live_plan``'s
docstring; the solve itself runs in the planning process, ``groundstation.flight.replan_worker``).

This side never computes a plan: it takes the odometry at t_k - lead_s, sends it with the plan
being flown to the planning process, waits (in a thread of its own, never on the event loop or
the streamer) until ``guard_s`` before t_k, and swaps the answer in if every check passed. It
needs neither JAX nor the penalty.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from groundstation.flight.live_plan import LivePlan, ReplanConfig, ReplanError, replace_segment
from groundstation.flight.replan_worker import (
    DRILL_RAISE_MESSAGE,
    ReplanWorker,
    SolveRequest,
    SolveResult,
    WorkerCallFailed,
    WorkerDied,
    WorkerInit,
)

__all__ = ["WindowOutcome", "FlightReplanner"]

#: How long the planning process may take to start and build the planner (spawn, import JAX,
#: load and check the penalty); the warm-up's compilation (or cache load) comes on top of it.
READY_TIMEOUT_S = 120.0
#: The warm-up: every flight program compiled or loaded from the persistent cache. A cold
#: 2-core machine compiles the PX4-cascade solve in well under a minute.
WARMUP_TIMEOUT_S = 300.0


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
    """Re-solve a dynamics-aware mission's windows in flight.

    mission: groundstation.flight.mission_config.Mission; live: the LivePlan the streamer reads
    (initially the offline plan); frame: its MissionFrame (replaced when the take-off point is
    read again at arming); limits: the planner.feasibility.VehicleLimits a plan must respect
    (mission's and PX4's); t_plan_fn(): the plan time now; odometry_fn(): the latest Odometry;
    recorder: the flight recorder; notify(text): a thread-safe one-line report of each outcome
    (console); compile_cache: the persistent JAX cache folder the planning process loads from."""

    def __init__(
        self,
        mission,
        live: LivePlan,
        *,
        frame,
        limits,
        t_plan_fn,
        odometry_fn,
        recorder=None,
        notify: Callable[[str], None] | None = None,
        config: ReplanConfig = ReplanConfig(),
        compile_cache: str | None = None,
    ):
        from groundstation.flight.planning import mission_windows

        self.mission, self.live, self.frame = mission, live, frame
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
        shift = self.t_splice[0] - float(np.asarray(windows[0].t)[0])
        self.worker = ReplanWorker(WorkerInit(mission, limits, shift, config, compile_cache=compile_cache))
        self._jobs = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="replan-flight")
        self._next = 0
        self._stopped = False
        self._lock = threading.Lock()
        self.outcomes: list[WindowOutcome] = []

    @property
    def n_windows(self) -> int:
        return len(self.t_splice)

    # -- before flight -------------------------------------------------------------------------
    def warmup(self) -> dict:
        """Start the planning process and have it compile (or load from planner.compile_cache)
        every program a flight's solve runs, so that nothing compiles in flight. Blocks: call it
        from a worker thread. Raises ReplanError with the reason when the process cannot plan."""
        t0 = time.perf_counter()
        self.worker.start()
        try:
            info = self.worker.wait_ready(READY_TIMEOUT_S)
            t1 = time.perf_counter()
            parts = self.worker.call("warmup", (self.live.plan, self.t_splice[0], self.config.lead_s)).result(
                timeout=WARMUP_TIMEOUT_S
            )
        except (WorkerDied, WorkerCallFailed, cf.TimeoutError) as exc:
            self.worker.close()
            raise ReplanError(f"in-flight replanning unavailable: {exc or 'warm-up timed out'}") from None
        self.worker.cpu_s_at_ready = self.worker.cpu_s
        return {
            "warmup_s": time.perf_counter() - t0,
            "start_s": t1 - t0,
            **parts,
            "pid": info.get("pid"),
            "nice": info.get("nice"),
        }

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

    def drill_planner_raise(self) -> None:
        """The fault matrix's drill (``fly --drill planner_raise``): the planning process raises
        in its next solve. Non-blocking (call it from the event loop): the arming call is sent
        by the replanning thread, after the window it may be busy with and before the next one,
        so it is the next window submitted that fails (``failed (PlannerDrillError: ...)``) and
        is kept as pre-planned; the windows after it are re-solved as usual."""
        if self._stopped:
            return
        try:
            self._jobs.submit(self._arm_drill)
        except RuntimeError:
            pass  # closed meanwhile: nothing left to drill

    def _arm_drill(self) -> None:
        # never waited for: the pipe keeps the order, the child arms before it reads the next solve
        fut = self.worker.call("drill_raise", DRILL_RAISE_MESSAGE)
        failed = fut.done() and fut.exception() is not None
        text = (
            f"drill planner_raise: not armed ({fut.exception()})"
            if failed
            else "drill planner_raise: the planning process will raise in its next solve"
        )
        self._say(text, "warning", {"drill": "planner_raise"})

    def close(self) -> None:
        """Stop: no further submissions; queued work is dropped and the planning process ends
        (a solve in progress is abandoned: nothing is spliced after the mission's nominal flight)."""
        self._stopped = True
        self._jobs.shutdown(wait=False, cancel_futures=True)
        self.worker.close()

    # -- the worker thread ---------------------------------------------------------------------
    def _t_meas(self, odo, t_now: float) -> float:
        """Plan time of an odometry sample (its receive time on the ground station's clock)."""
        return t_now - (time.monotonic() - float(odo.t_recv))

    def _job(self, k: int, odo, t_submit: float) -> None:
        try:
            self._solve_and_splice(k, odo, t_submit)
        except Exception as exc:
            why = str(exc) if isinstance(exc, WorkerCallFailed | WorkerDied) else f"{type(exc).__name__}: {exc}"
            self._finish(WindowOutcome(k, False, f"failed ({why})", t_submitted=t_submit, t_decided=self._now()))

    def _now(self) -> float:
        return float(self.t_plan_fn())

    def _solve_and_splice(self, k: int, odo, t_submit: float) -> None:
        cfg = self.config
        t_k = self.t_splice[k]
        if odo is None:
            self._finish(
                WindowOutcome(k, False, "impossible (no odometry)", t_submitted=t_submit, t_decided=self._now())
            )
            self._stopped = True  # later windows need this one submitted first
            return
        t_meas = self._t_meas(odo, self._now())
        req = SolveRequest(
            k=k,
            p=np.asarray(odo.p, float),
            v=np.asarray(odo.v, float),
            q=np.asarray(odo.q, float),
            w=np.asarray(odo.w, float),
            t_meas=t_meas,
            t_k=t_k,
            plan=self.live.plan,
            frame=self.frame,
        )
        fut = self.worker.call("solve", req)
        base = dict(t_measured=t_meas, t_submitted=t_submit)
        wait = (t_k - cfg.guard_s) - self._now()
        try:
            res: SolveResult = fut.result(timeout=max(wait, 0.0))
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
        base.update(
            prediction_steps=res.prediction_steps,
            solve_time_s=res.solve_time_s,
            iterations=res.iterations,
            converged=res.converged,
            method=res.method,
            in_domain=res.in_domain,
            jumps=res.jumps,
        )
        reason, spliced = res.reason, False
        if reason is None:
            seg = res.segment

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
        self._record(res, out)
        self._finish(out)

    # -- reports -------------------------------------------------------------------------------
    def _record(self, res: SolveResult, out: WindowOutcome) -> None:
        if self.rec is None:
            return
        seg = res.segment
        info = dict(res.record_info)
        info.update(
            replanned=True,
            spliced=out.spliced,
            reason=out.reason,
            t_measured=out.t_measured,
            prediction_steps=out.prediction_steps,
        )
        try:
            self.rec.record_plan(
                time.monotonic(),
                res.record_times,
                self.frame.reference_to_local(res.record_refs),  # drawn where it is flown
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
        self._record(fut.result(), WindowOutcome(k, False, "late"))

    def _finish(self, out: WindowOutcome) -> None:
        with self._lock:
            self.outcomes.append(out)
        data = {k: v for k, v in dataclasses.asdict(out).items() if v is not None}
        self._say(out.message(), "info" if out.spliced else "warning", data)

    def _say(self, text: str, level: str, data: dict) -> None:
        """One line to the event log (source "replan") and the console; a failure of either
        never reaches the replanning thread."""
        if self.rec is not None:
            try:
                self.rec.record_event("info", text, level=level, source="replan", data=data)
            except Exception:
                pass
        if self.notify is not None:
            try:
                self.notify(text)
            except Exception:
                pass

    def summary(self) -> dict:
        """{"windows": n, "spliced": [k...], "kept": {k: reason}, "process": {...}} for the
        flight summary; "process" is the planning process (pid, and its CPU seconds in flight:
        after the warm-up, up to its last answer)."""
        with self._lock:
            outs = list(self.outcomes)
        w = self.worker
        flight_cpu = None if w.cpu_s_at_ready is None else max(w.cpu_s - w.cpu_s_at_ready, 0.0)
        return {
            "windows": self.n_windows,
            "spliced": [o.k for o in outs if o.spliced],
            "kept": {str(o.k): o.reason for o in outs if not o.spliced},
            "process": {"pid": w.pid, "nice": w.info.get("nice"), "cpu_s_in_flight": flight_cpu},
        }
