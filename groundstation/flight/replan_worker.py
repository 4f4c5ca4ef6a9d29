"""In-flight replanning in a process of its own, at a lower CPU priority than the stream.

Why a process: in the ground station's own process a window's solve (XLA's threads, and the
Python around jaxopt's L-BFGS-B, the prediction and the checks) competed with the 100 Hz
streamer for the cores AND for the GIL: a streamer thread woken at its deadline waited behind
the planner's Python for up to the interpreter's switch interval (5 ms), and on a 2-core machine
beside PX4 SITL the stream skipped deadlines while a window was solved. Here everything that
computes (x_meas from the odometry, the prediction to t_k, the solve and its model check, the
penalty's domain report, the continuity and feasibility checks of the candidate plan, the
record of the window) runs in a child process started with ``spawn`` (never ``fork`` a process
that has JAX's threads) and ``nice``d (:data:`WORKER_NICE`), so that the kernel gives the
streamer, the link and the autopilot the CPU first. The ground station's side only sends a
request, waits for the answer with a deadline and swaps the Plan (``live_plan.FlightReplanner``).

The protocol over one ``multiprocessing`` pipe (pickled tuples):

- child -> parent, once: ``("ready", info)`` or ``("init_failed", reason)``;
- parent -> child: ``(call_id, method, payload)``; ``("stop",)`` ends the child;
- child -> parent: ``(call_id, ok, value_or_reason, child_cpu_s)``: every answer carries the
  child's process CPU time, so the flight's summary can say what planning cost.

A child that dies fails every pending call with :class:`WorkerDied` (the window is then kept
as pre-planned, and the outcome says why): the flight never waits on a dead planner. A call
that raises in the child fails that call alone with :class:`WorkerCallFailed` ("Type: message"
of the child's exception); the child lives on and answers the next call.

The fault matrix's drill (``fly --drill planner_raise``): the call ``drill_raise`` arms the child
so that its next ``solve`` raises :class:`PlannerDrillError` inside the solve, after the window
was solved and before any segment leaves the child (``_Child.solve``); the child's chain of
windows is untouched, so the following window is solved as usual. Nothing else calls it.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import itertools
import multiprocessing as mp
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

__all__ = [
    "WORKER_NICE",
    "WorkerInit",
    "SolveRequest",
    "SolveResult",
    "WorkerDied",
    "WorkerCallFailed",
    "PlannerDrillError",
    "DRILL_RAISE_MESSAGE",
    "ReplanWorker",
]

#: nice increment of the planning process: a weight of 110 against the streamer's 1024 at nice 0
#: (Linux CFS), so that a solve takes the CPU the flight leaves, never the stream's.
WORKER_NICE = 10


class WorkerDied(RuntimeError):
    """The planning process ended (or never started): one-line reason with its exit code."""


class WorkerCallFailed(RuntimeError):
    """A call raised in the planning process: "ExceptionType: message" of the child's exception."""


class PlannerDrillError(RuntimeError):
    """Raised on purpose in the planning process's solve (the fault matrix's ``planner_raise``
    drill): an exception the ground station must survive like any other in the solve."""


#: The drill's message (the window's name is appended): what the event log then shows in
#: ``replan mission[k] failed (PlannerDrillError: ...)``.
DRILL_RAISE_MESSAGE = "drill planner_raise: the planning process raised in its solve"


@dataclass(frozen=True)
class WorkerInit:
    """What the child needs to plan exactly as the offline plan did.

    mission: groundstation.flight.mission_config.Mission (the child rebuilds the
    DynamicsAwareSetup from it: same checkpoint, same checks); limits: the
    planner.feasibility.VehicleLimits a spliced plan must respect (the mission's and PX4's);
    shift: plan time minus mission-window time (s); config: the flight's live_plan.ReplanConfig
    (its continuity tolerances are checked here); compile_cache: the parent's persistent JAX
    compilation cache folder (None: off), so the child loads the offline plan's programs."""

    mission: object
    limits: object
    shift: float
    config: object
    compile_cache: str | None = None
    nice: int = WORKER_NICE


@dataclass(frozen=True)
class SolveRequest:
    """Re-solve window k from an ODOMETRY sample (local ENU arrays) measured at plan time
    t_meas, for the splice at t_k, against ``plan`` (the Plan being flown) and ``frame``."""

    k: int
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    w: np.ndarray
    t_meas: float
    t_k: float
    plan: object
    frame: object


@dataclass(frozen=True)
class SolveResult:
    """The child's answer: the segment, what the solver did, and the verdict of every check
    made on the candidate plan (``reason`` None: it may be spliced). ``record``: the window as
    the recorder stores it (times, refs, diagnostics dict)."""

    segment: object
    prediction_steps: int
    solve_time_s: float
    iterations: int
    converged: bool
    method: str
    in_domain: bool
    jumps: dict
    reason: str | None
    record_times: np.ndarray
    record_refs: np.ndarray
    record_info: dict


# --------------------------------------------------------------------------------------------
# The child
# --------------------------------------------------------------------------------------------


class _Child:
    """The planning process's state: the setup, the Replanner (which keeps each in-flight
    window's solution: window k starts where window k-1's re-solve ended, as offline)."""

    def __init__(self, init: WorkerInit):
        from groundstation.flight.planning import dynamics_aware_setup, mission_windows
        from planner import replan as rp

        self.init = init
        m = init.mission
        self.setup = s = dynamics_aware_setup(m)
        self.n_steps = int(m.trajectory.window_steps)
        self.dt = float(m.trajectory.dt_s)
        self.replanner = rp.Replanner(
            mission_windows(m), s.config, penalty=s.penalty, system=s.system, policy=s.policy, end="anchored"
        )
        self._drill_raise: str | None = None  # armed by drill_raise: the next solve raises it

    def drill_raise(self, message) -> str:
        """The fault matrix's drill: the next ``solve`` raises PlannerDrillError(message)."""
        self._drill_raise = str(message or DRILL_RAISE_MESSAGE)
        return "armed"

    def warmup(self, payload) -> dict:
        """Compile (or load from the persistent cache) every program a flight's solve runs: the
        prediction rollout, the window's solve with its model check, the domain report."""
        import jax

        from groundstation.flight import live_plan as lp

        plan, t_k0, lead_s = payload
        t0 = time.perf_counter()
        x = self.setup.hover_state(np.zeros(3), 0.0)
        xk, _ = lp.predict_at(self.setup.system, self.setup.policy, x, plan, t_k0 - lead_s, t_k0, self.n_steps, self.dt)
        jax.block_until_ready(xk)
        self.setup.penalty.domain_report(x, lp._window_ref(plan, t_k0, self.n_steps, self.dt))
        t1 = time.perf_counter()
        self.replanner.warmup(x)
        return {"prediction_s": t1 - t0, "solve_s": time.perf_counter() - t1}

    def solve(self, req: SolveRequest) -> SolveResult:
        """Everything of one window that computes (module docstring), in the order the splice
        rules need it; the parent only swaps."""
        from groundstation.flight import live_plan as lp
        from planner.feasibility import check
        from planner.plan import Plan

        s, plan = self.setup, req.plan
        odo = _Odometry(req.p, req.v, req.q, req.w)
        a_ref = plan.setpoint(req.t_meas)[6:9]
        x_meas = lp.planner_state(odo, req.frame, a_ref, s.vehicle.gravity)
        x0, n_pred = lp.predict_at(s.system, s.policy, x_meas, plan, req.t_meas, req.t_k, self.n_steps, self.dt)
        sol = self.replanner.submit(req.k, x0).result()
        if self._drill_raise is not None:
            # the drill: raised in this process's solve, before anything of the window leaves
            # it (an exception inside the planner's own solve leaves the later windows solvable
            # too: planner.replan starts them at the failed window's anchored end, test_replan)
            message, self._drill_raise = self._drill_raise, None
            raise PlannerDrillError(f"{message} (mission[{req.k}])")
        seg = self.replanner.segment(req.k).shifted(self.init.shift)
        report = s.penalty.domain_report(x0, lp._window_ref_from(sol.ref))
        reason = None if report.in_domain else f"infeasible ({report.message()})"
        cand = lp.replace_segment(plan, seg)
        jumps = lp.join_jumps(cand, seg.name)
        tol = self.init.config
        if reason is None and (jumps["p"] > tol.tol_p or jumps["v"] > tol.tol_v or jumps["a"] > tol.tol_a):
            reason = (
                f"infeasible (does not splice: jumps p {jumps['p']:.2e} m, v {jumps['v']:.2e} "
                f"m/s, a {jumps['a']:.2e} m/s^2)"
            )
        if reason is None:
            rep = check(cand, self.init.limits, dt=self.dt)
            if not rep.ok:
                reason = f"infeasible ({rep.first_violation()})"
        # the window as the recorder stores it: the log then says exactly what was (or would
        # have been) flown
        times = np.round(seg.t0 + self.dt * np.arange(int(round((seg.t1 - seg.t0) / self.dt)) + 1), 9)
        times = np.minimum(times, seg.t1)
        diag = seg.diagnostics
        refs = Plan.from_segments([seg], diag if diag is not None else lp._DIAG).evaluate(times)
        info = dataclasses.asdict(diag) if diag is not None else {}
        info["poly"] = {
            "breaks": np.asarray(seg.poly.breaks, float).tolist(),
            "coefficients": np.asarray(seg.poly.coefficients, float).tolist(),
        }
        return SolveResult(
            segment=seg,
            prediction_steps=int(n_pred),
            solve_time_s=float(sol.solve_time_s),
            iterations=int(sol.iterations),
            converged=bool(sol.converged),
            method=str(seg.method),
            in_domain=bool(report.in_domain),
            jumps=jumps,
            reason=reason,
            record_times=times,
            record_refs=np.asarray(refs, float),
            record_info=info,
        )


@dataclass(frozen=True)
class _Odometry:
    """The fields of groundstation.vehicle.state.Odometry that live_plan.planner_state reads."""

    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    w: np.ndarray


def _child_main(conn, init: WorkerInit) -> None:
    """The planning process (spawned): lower its priority, build the planner, answer calls."""
    try:
        os.nice(int(init.nice))
    except OSError:
        pass  # a platform without nice: the process still plans, at the parent's priority
    try:
        if init.compile_cache is not None:
            from planner import compile_cache

            compile_cache.enable(init.compile_cache)
        child = _Child(init)
    except Exception as exc:
        conn.send(("init_failed", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", {"pid": os.getpid(), "nice": os.nice(0) if hasattr(os, "nice") else None}))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the ground station has gone: nothing left to plan for
        if msg[0] == "stop":
            return
        call_id, method, payload = msg
        try:
            value = getattr(child, method)(payload)
            answer = (call_id, True, value, time.process_time())
        except Exception as exc:
            answer = (call_id, False, f"{type(exc).__name__}: {exc}", time.process_time())
        try:
            conn.send(answer)
        except (BrokenPipeError, OSError):
            return


# --------------------------------------------------------------------------------------------
# The ground station's side
# --------------------------------------------------------------------------------------------


class ReplanWorker:
    """The planning process seen from the ground station: ``start``, ``wait_ready``, then
    ``call(method, payload)`` -> concurrent.futures.Future; ``close`` ends it at once (a solve
    in progress is abandoned: after the mission nothing may be spliced anyway)."""

    def __init__(self, init: WorkerInit):
        self.init = init
        self._ctx = mp.get_context("spawn")
        self._conn = None
        self._proc = None
        self._reader: threading.Thread | None = None
        self._ready: cf.Future = cf.Future()
        self._pending: dict[int, cf.Future] = {}
        self._ids = itertools.count()
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        # Process.join / .exitcode reap the child with waitpid: from two threads at once (the
        # reader at EOF, a caller of join) one of them gets ECHILD and reads the exit code as
        # None. Every reaping call holds this lock; close() only signals, so it never waits on it.
        self._proc_lock = threading.Lock()
        self._closed = False
        self.cpu_s = 0.0  # the child's process CPU time at its last answer
        self.cpu_s_at_ready = None  # ... at the end of the warm-up (set by the caller)
        self.info: dict = {}

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def start(self) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        self._conn = parent
        self._proc = self._ctx.Process(target=_child_main, args=(child, self.init), name="replan-worker", daemon=True)
        self._proc.start()
        child.close()  # the child holds its end: EOF here means the child has gone
        self._reader = threading.Thread(target=self._read, name="replan-worker-reader", daemon=True)
        self._reader.start()

    def wait_ready(self, timeout_s: float) -> dict:
        """Block (call from a worker thread) until the child has built the planner; raises
        WorkerDied with the child's reason, or on timeout."""
        try:
            self.info = self._ready.result(timeout=timeout_s)
        except cf.TimeoutError:
            self.close()
            raise WorkerDied(f"the planning process was not ready within {timeout_s:g} s") from None
        return self.info

    def call(self, method: str, payload) -> cf.Future:
        fut: cf.Future = cf.Future()
        with self._lock:
            if self._closed:
                fut.set_exception(WorkerDied("the planning process is closed"))
                return fut
            call_id = next(self._ids)
            self._pending[call_id] = fut
        try:
            with self._send_lock:
                self._conn.send((call_id, method, payload))
        except (BrokenPipeError, OSError, ValueError) as exc:
            with self._lock:
                self._pending.pop(call_id, None)
            fut.set_exception(WorkerDied(f"cannot reach the planning process: {exc}"))
        return fut

    def close(self) -> None:
        """End the child now (never blocks on it) and fail what is pending."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._proc is not None:
            try:
                with self._send_lock:
                    self._conn.send(("stop",))
            except (BrokenPipeError, OSError, ValueError):
                pass
            try:
                self._proc.terminate()  # SIGTERM: a solve in progress is not waited for
            except OSError:
                pass  # already gone
        self._fail_pending("the planning process was closed")

    def join(self, timeout_s: float = 5.0) -> int | None:
        """Reap the child (after close); its exit code, or None if it is still running."""
        if self._proc is None:
            return None
        with self._proc_lock:
            self._proc.join(timeout_s)
            return self._proc.exitcode

    # -- the reader thread ---------------------------------------------------------------------
    def _read(self) -> None:
        conn = self._conn
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            except Exception as exc:  # an answer that does not unpickle: fail that call, go on
                self._fail_pending(f"unreadable answer from the planning process: {exc}")
                continue
            if msg[0] == "ready":
                _set(self._ready, msg[1])
                continue
            if msg[0] == "init_failed":
                _fail(self._ready, WorkerDied(f"the planning process could not start: {msg[1]}"))
                continue
            call_id, ok, value, cpu_s = msg
            self.cpu_s = float(cpu_s)
            with self._lock:
                fut = self._pending.pop(call_id, None)
            if fut is None:
                continue
            if ok:
                _set(fut, value)
            else:
                _fail(fut, WorkerCallFailed(value))
        code = None
        if self._proc is not None:
            with self._proc_lock:
                self._proc.join(1.0)  # EOF: the child is exiting, or has
                code = self._proc.exitcode
        why = f"the planning process ended (exit {code})"
        _fail(self._ready, WorkerDied(why))
        self._fail_pending(why)

    def _fail_pending(self, why: str) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
        for fut in pending.values():
            _fail(fut, WorkerDied(why))


def _set(fut: cf.Future, value) -> None:
    if not fut.done():
        try:
            fut.set_result(value)
        except cf.InvalidStateError:
            pass


def _fail(fut: cf.Future, exc: BaseException) -> None:
    if not fut.done():
        try:
            fut.set_exception(exc)
        except cf.InvalidStateError:
            pass
