"""Receding-horizon replanning of long missions (paper: "we allow for replanning after every 300
time steps"; ARCHITECTURE.md "dynamics-aware planning").

A long mission is a sequence of windows of N = 300 steps (3 s at 100 Hz), each a set of waypoints
whose first time is the previous window's last. Window k is a dynamics-aware problem
(planner.dynamics_aware) whose constraints make the splice exact:

- its first point and derivatives are the previous *reference's* end values: position and yaw
  = r^{k-1}(t_k), velocity and acceleration (and yaw rate / yaw acceleration) = those of the
  previous polynomial at t_k, so the reference is continuous in p, v and a across the splice
  (window 0: the first waypoint, at rest);
- its end velocity and acceleration are anchored (``end="anchored"``, default) to the minimum-jerk
  spline through *all* the mission's waypoints (at rest at the mission's ends), so that every
  window's problem is known in advance and a minimum-jerk window is always a valid substitute;
  ``end="free"`` leaves them to the optimiser; the last window always ends at rest;
- the measured or predicted vehicle state enters only as the penalty's x_0: it never moves the
  reference (the reference is what the vehicle is asked to follow, continuous by construction).

Solving ahead: ``Replanner.submit(k, x0_predicted)`` queues window k on a worker (one thread by
default, so windows are solved in order) and returns at once; ``Replanner.result(k, timeout)``
waits at most ``timeout`` s. The mission submits window k+1 as soon as window k starts (x0
predicted at the splice time t_{k+1}, e.g. by ``predict_state``), and the 100 Hz setpoint stream
never waits for a solve: if the result is late, ``fallback(k)`` (minimum jerk under the same
boundary conditions) splices just as exactly.

Model check (``screen``, on by default for a learned penalty with the model at hand): a solved
learned window is compared with minimum jerk under the same boundary conditions by the planner's
own closed loop from the same x_0 (``planner.dynamics_aware.model_objective``: two rollouts, a few
ms) and by the vehicle's limits (the limit term at the limits themselves), and minimum jerk takes
its place unless the learned window is no worse on both (``Solution.screen`` says which, and the
segment's diagnostics carry the line). The learned penalty proposes; the model it was learned
from decides. Without the check (``groundstation evaluate``, SE(3), 4 windows, every window
inside the penalty's domain) the learned replanned mission's true g was 1.25x minimum jerk's.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import threading
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from planner import dynamics_aware as da
from planner import polynomials as poly
from planner.rollout import rollout

if TYPE_CHECKING:
    from planner.protocols import System, TrackingPolicy

END_MODES = ("anchored", "free")


class WindowPlanError(ValueError):
    """A replanning request that cannot be served (one-line reason)."""


def _host_window(w) -> poly.Waypoints:
    return poly.Waypoints(t=np.asarray(w.t, float), p=np.asarray(w.p, float), yaw=np.asarray(w.yaw, float))


def split_windows(waypoints: poly.Waypoints, window_steps: int = 300, dt: float = da.DT) -> list:
    """Cut one long waypoint set into consecutive windows of ``window_steps`` steps. Every window
    boundary t_0 + k N dt must be a waypoint time (the mission's waypoints define the splices)."""
    w = _host_window(waypoints)
    t = w.t
    T = window_steps * dt
    n_win = int(round((t[-1] - t[0]) / T))
    if n_win < 1 or abs(t[0] + n_win * T - t[-1]) > 1e-6:
        raise WindowPlanError(f"the mission lasts {t[-1] - t[0]:g} s, not a whole number of {T:g} s windows")
    out = []
    for k in range(n_win):
        a, b = t[0] + k * T, t[0] + (k + 1) * T
        ia, ib = np.argmin(np.abs(t - a)), np.argmin(np.abs(t - b))
        if abs(t[ia] - a) > 1e-6 or abs(t[ib] - b) > 1e-6:
            raise WindowPlanError(f"window {k} boundary at {a:g} s or {b:g} s is not a waypoint time")
        out.append(poly.Waypoints(t=t[ia : ib + 1], p=w.p[ia : ib + 1], yaw=w.yaw[ia : ib + 1]))
    return out


def _concatenate(windows: list) -> poly.Waypoints:
    t = np.concatenate([windows[0].t] + [w.t[1:] for w in windows[1:]])
    p = np.concatenate([windows[0].p] + [w.p[1:] for w in windows[1:]])
    yaw = np.concatenate([windows[0].yaw] + [w.yaw[1:] for w in windows[1:]])
    return poly.Waypoints(t=t, p=p, yaw=yaw)


def anchor_boundaries(windows: list, config: da.DynamicsAwareConfig) -> list:
    """Velocity and acceleration (x, y, z, yaw) of the minimum-jerk spline through all the
    mission's waypoints (rest at both mission ends) at each window's end: ``Boundary`` per window."""
    w = _concatenate(windows)
    t = w.t
    vals = np.concatenate([w.p, w.yaw[:, None]], axis=1)
    K = config.order + 1
    Q = da._jerk_matrix(t, config.order)
    held = np.ones(t.shape[0], bool)
    coef = []
    for j in range(4):
        A, b = da.constraint_system(t, vals[:, j], held, da.REST, da.REST, config.continuity, config.order, j)
        coef.append(da._min_jerk_coeffs(Q, A, b).reshape(-1, K))
    coef = np.stack(coef)  # (4, S, K)
    out, seg = [], 0
    for win in windows:
        seg += win.t.shape[0] - 1
        h = t[seg] - t[seg - 1]
        v = [float(da._row(1.0, h, 1, K) @ coef[j, seg - 1]) for j in range(4)]
        a = [float(da._row(1.0, h, 2, K) @ coef[j, seg - 1]) for j in range(4)]
        out.append(da.Boundary(v=tuple(v), a=tuple(a)))
    out[-1] = da.REST
    return out


def end_values(p: poly.PiecewisePoly):
    """(values (4,), Boundary) of a polynomial at its final time, evaluated in float64 from its
    coefficients: what the next window must start with."""
    br = np.asarray(p.breaks, float)
    c = np.asarray(p.coefficients, float)[:, -1, :]  # (4, K) last segment
    K = c.shape[-1]
    h = br[-1] - br[-2]
    val = c @ da._row(1.0, h, 0, K)
    v = c @ da._row(1.0, h, 1, K)
    a = c @ da._row(1.0, h, 2, K)
    return val, da.Boundary(v=tuple(v), a=tuple(a))


def predict_state(system: System, policy: TrackingPolicy, x0, ref):
    """x_N of the planner's closed loop along ref from x0: the predicted vehicle state at the end
    of a window (the next window's penalty x_0)."""
    ro = rollout(system, policy, x0, jnp.asarray(ref))
    return jax.tree_util.tree_map(lambda a: a[-1], ro.xs)


@dataclasses.dataclass(frozen=True)
class WindowRequest:
    """What window k was solved from: its waypoints (first point = the splice), boundaries."""

    k: int
    waypoints: poly.Waypoints
    start: da.Boundary
    end: da.Boundary | None


class Replanner:
    """Solve a mission's windows ahead of their splice times (see the module docstring).

    windows: a list of single-window Waypoints (consecutive), or one long Waypoints (cut with
    ``split_windows``). config, penalty, system, policy: as planner.dynamics_aware.solve_window.
    executor: where solves run (default: a private one-thread pool, shut down by ``close``).
    screen: the model check of each learned window (module docstring); None (default): on for a
    learned penalty when system and policy are given.
    """

    def __init__(
        self,
        windows,
        config: da.DynamicsAwareConfig = da.DynamicsAwareConfig(),
        *,
        penalty=None,
        system: System | None = None,
        policy: TrackingPolicy | None = None,
        end: str = "anchored",
        window_steps: int = 300,
        executor: cf.Executor | None = None,
        screen: bool | None = None,
    ):
        if end not in END_MODES:
            raise WindowPlanError(f"end must be one of {', '.join(END_MODES)}, got {end!r}")
        if (
            isinstance(windows, poly.Waypoints)
            and np.asarray(windows.t).ndim == 1
            and np.asarray(windows.t)[-1] - np.asarray(windows.t)[0] > window_steps * config.dt + 1e-6
        ):
            ws = split_windows(windows, window_steps, config.dt)
        else:
            from planner.plan import window_list

            ws = [_host_window(w) for w in window_list(windows)]
        for k in range(1, len(ws)):
            if abs(ws[k].t[0] - ws[k - 1].t[-1]) > 1e-9:
                raise WindowPlanError(
                    f"window {k} starts at {ws[k].t[0]:g} s, window {k - 1} ends at {ws[k - 1].t[-1]:g} s"
                )
        self.windows = ws
        self.config = config
        self.penalty, self.system, self.policy = penalty, system, policy
        has_model = system is not None and policy is not None
        if screen is None:
            screen = config.penalty == "learned" and has_model
        if screen and not has_model:
            raise WindowPlanError("the model check of learned windows needs the system and policy")
        self.screen = bool(screen)
        self.end_mode = end
        self._anchors = anchor_boundaries(ws, config) if end == "anchored" else [None] * (len(ws) - 1) + [da.REST]
        self._own_executor = executor is None
        self._executor = executor or cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="replan")
        self._futures: dict[int, cf.Future] = {}
        self._requests: dict[int, WindowRequest] = {}
        self._x0: dict[int, object] = {}
        self._lock = threading.Lock()

    # -- the windows -------------------------------------------------------------------------
    @property
    def n_windows(self) -> int:
        return len(self.windows)

    def _request(self, k: int) -> WindowRequest:
        """Window k's problem: it starts at window k-1's end values (window 0: at rest).

        Window k-1 must have been submitted; this waits for it. If its solve raised, window k
        still has a start when the ends are anchored: whatever is flown in window k-1 instead
        (the pre-planned window, or ``fallback(k - 1)``) ends at the same anchored boundary, so
        one failed window does not take the later ones with it. With free ends there is no
        such start, and window k fails with the reason."""
        w = self.windows[k]
        start = da.REST
        if k > 0:
            if (k - 1) not in self._futures:
                raise WindowPlanError(f"window {k} needs window {k - 1} first (its start is that end)")
            fut = self._futures[k - 1]
            exc = fut.exception()
            if exc is None:
                val, start = end_values(fut.result().poly)
            elif self.end_mode == "anchored":
                # window k-1's last waypoint (held) and anchored boundary: where any substitute
                # for it ends (the two windows' copies of that waypoint may differ by an ulp)
                prev = self.windows[k - 1]
                val, start = np.append(prev.p[-1], prev.yaw[-1]), self._anchors[k - 1]
            else:
                raise WindowPlanError(
                    f"window {k} starts at window {k - 1}'s free end, and window {k - 1} failed "
                    f"({type(exc).__name__}: {exc})"
                )
            p = w.p.copy()
            yaw = w.yaw.copy()
            p[0], yaw[0] = val[:3], val[3]
            w = poly.Waypoints(t=w.t, p=p, yaw=yaw)
        return WindowRequest(k=k, waypoints=w, start=start, end=self._anchors[k])

    def _build(self, req: WindowRequest) -> da.Window:
        flown_idx = None
        if self.config.objective == "flown_path" and self.config.penalty == "learned" and self.penalty is not None:
            flown_idx = da.learned_flown_indices(self.penalty)
        return da.build_window(req.waypoints, self.config, start=req.start, end=req.end, flown_idx=flown_idx)

    def _solve(self, k: int, x0) -> da.Solution:
        req = self._request(k)
        window = self._build(req)
        sol = da.solve_window(window, x0, self.config, penalty=self.penalty, system=self.system, policy=self.policy)
        if self.screen:
            sol = self._screened(sol, window, x0)
        with self._lock:
            self._requests[k] = req
        return sol

    def _screened(self, sol: da.Solution, window: da.Window, x0) -> da.Solution:
        """The learned solution, or minimum jerk under the same boundary conditions if the model
        finds the learned one worse (objective or limit excess); either way with its Screen."""
        mj = da.min_jerk_solution(window, self.config.order)
        value = lambda ref: da.model_objective(self.config, window, x0, ref, system=self.system, policy=self.policy)
        j_l, j_m = value(sol.ref), value(mj.ref)
        # the limits themselves (margin 1), not the 95 % the objective aims at: a learned window
        # inside the vehicle's limits is never turned down for grazing the aim
        l_l, l_m = (da.limit_value(self.config, r, margin=1.0) for r in (sol.ref, mj.ref))
        ok = bool(j_l <= j_m and l_l <= l_m)
        scr = da.Screen(learned=j_l, min_jerk=j_m, limits_learned=l_l, limits_min_jerk=l_m, accepted=ok)
        if ok:
            return sol._replace(screen=scr)
        return mj._replace(
            iterations=sol.iterations,
            converged=sol.converged,
            grad_norm=sol.grad_norm,
            solve_time_s=sol.solve_time_s,
            screen=scr,
        )

    # -- the API the mission uses ------------------------------------------------------------
    def warmup(self, x0) -> float:
        """Compile the mission's solve before flight (every window of a mission has one shape, so
        one program serves them all; planner.compile_cache keeps it across processes). Returns
        the seconds it took; nothing is stored."""
        req = self._request(0)
        sol = da.solve_window(
            self._build(req), x0, self.config, penalty=self.penalty, system=self.system, policy=self.policy
        )
        return sol.solve_time_s

    def submit(self, k: int, x0_predicted) -> cf.Future:
        """Queue window k (x0_predicted: the vehicle state expected at its start time) and return
        at once. Window k-1 must have been submitted before (its end is window k's start)."""
        if not 0 <= k < self.n_windows:
            raise WindowPlanError(f"window index {k} outside 0..{self.n_windows - 1}")
        with self._lock:
            if k in self._futures:
                raise WindowPlanError(f"window {k} was already submitted")
            if k > 0 and (k - 1) not in self._futures:
                raise WindowPlanError(f"window {k} needs window {k - 1} first (its start is that end)")
            self._x0[k] = x0_predicted
            fut = self._executor.submit(self._solve, k, x0_predicted)
            self._futures[k] = fut
        return fut

    def result(self, k: int, timeout: float | None = None) -> da.Solution:
        """Window k's solution, waiting at most ``timeout`` s (concurrent.futures.TimeoutError)."""
        if k not in self._futures:
            raise WindowPlanError(f"window {k} was not submitted")
        return self._futures[k].result(timeout=timeout)

    def done(self, k: int) -> bool:
        return k in self._futures and self._futures[k].done()

    def fallback(self, k: int) -> da.Solution:
        """Minimum jerk for window k under the same boundary conditions as its dynamics-aware
        problem (the previous window must have been submitted; if its solve failed, the anchored
        boundary stands in for its end): a substitute that splices exactly."""
        return da.min_jerk_solution(self._build(self._request(k)), self.config.order)

    def segment(self, k: int):
        """planner.plan.PlanSegment ``mission[k]`` of window k's solution."""
        sol = self.result(k)
        return da.solution_segment(
            sol, k, self._requests[k].waypoints, self.config, penalty=self.penalty, x0=self._x0[k]
        )

    def plan(self):
        """planner.plan.Plan of every window (all must have been submitted)."""
        from planner.plan import Plan, PlanDiagnostics

        if len(self._futures) != self.n_windows:
            raise WindowPlanError(f"{len(self._futures)} of {self.n_windows} windows submitted")
        segs = [self.segment(k) for k in range(self.n_windows)]
        return Plan.from_segments(segs, PlanDiagnostics.combine([s.diagnostics for s in segs]))

    def close(self):
        if self._own_executor:
            self._executor.shutdown(wait=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def plan_mission(
    windows,
    x0,
    config: da.DynamicsAwareConfig = da.DynamicsAwareConfig(),
    *,
    penalty=None,
    system: System | None = None,
    policy: TrackingPolicy | None = None,
    end: str = "anchored",
    screen: bool | None = None,
):
    """All windows solved in order (offline planning): window k's penalty x0 is the state the
    planner's closed loop (system, policy) reaches at the end of window k-1 from x0. ``screen``:
    the model check of learned windows (Replanner)."""
    with Replanner(windows, config, penalty=penalty, system=system, policy=policy, end=end, screen=screen) as rp:
        if rp.n_windows > 1 and (system is None or policy is None):
            raise WindowPlanError(
                "planning several windows needs the system and policy to predict each window's initial state"
            )
        xk = x0
        for k in range(rp.n_windows):
            rp.submit(k, xk)
            sol = rp.result(k)
            if k + 1 < rp.n_windows:
                xk = predict_state(system, policy, xk, sol.ref)
        return rp.plan()
