"""The Plan: one flight's reference as contiguous piecewise-polynomial segments.

A :class:`Plan` is what every planning method produces and what the streamer flies: segments
``takeoff``, ``mission[k]`` (one per replanning window r_{0:N}) and ``land``, each a
``planner.polynomials.PiecewisePoly`` in x, y, z, psi over absolute plan time, plus
:class:`PlanDiagnostics`. ``Plan.setpoint(t)`` gives the 14-value reference
r(t) = [p, v, a, j, psi, psi_dot] (ENU, SI; ``planner.reference``) with numpy only: the streamer
calls it at 100 Hz, so no JAX is on that path. The polynomials are copied to host float64 once,
as one table of all pieces with their derivative coefficients already in time units, so a
setpoint costs one bisection and one (14 x K) @ (K,) product.

Conventions follow ``planner.polynomials``: time outside [t_start, t_end] holds the end value with
zero derivatives; a time exactly on a knot belongs to the later piece (right-continuous).

Constructors (pure; they compute with JAX in float64 since planning happens once, before flight):

- :func:`plan_min_jerk` (windows): the minimum-jerk spline of each window, at rest at both ends.
- :func:`plan_polynomial` (windows): the paper's non-smooth baseline (piecewise linear with its
  own derivatives as feed-forward). Evaluation only: its velocity steps at every waypoint.
- :func:`rest_to_rest_segment`, :func:`rest_to_rest_duration`: minimum-jerk moves between two
  rests (take-off and landing), and :func:`with_takeoff_and_landing`, which wraps mission windows
  into a whole flight. Joins between segments are at rest, hence continuous in p, v and a.

Continuity is not asserted here (the baseline is deliberately discontinuous):
``planner.feasibility.check`` measures it and refuses a plan that is not C^2.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planner.angles import wrap_pi

__all__ = [
    "ObjectiveTerms",
    "PlanDiagnostics",
    "PlanSegment",
    "Plan",
    "plan_min_jerk",
    "plan_polynomial",
    "rest_to_rest_duration",
    "rest_to_rest_segment",
    "with_takeoff_and_landing",
    "window_list",
    "PlanError",
]

# Row of the 14-value reference -> (derivative d, dimension j) of the flat outputs (x, y, z, psi):
# p (d 0), v (1), a (2), j (3) for x, y, z, then psi (d 0) and psi_dot (d 1) of yaw.
_ROWS = tuple((d, j) for d in range(4) for j in range(3)) + ((0, 3), (1, 3))


class PlanError(ValueError):
    """A plan cannot be built from the given input (one-line reason)."""


@dataclass(frozen=True)
class ObjectiveTerms:
    """Terms of the planning objective of the paper (prob. quad-problem), for the windows planned.

    waypoint_error: sum over waypoint times tau of |r_tau - w_tau|^2, position (m^2) plus the
        wrapped yaw error (rad^2).
    jerk_integral: integral of |d^3 p / dt^3|^2 dt over x, y, z (m^2/s^5); the minimum-jerk term.
    penalty: the learned tracking penalty g_hat(x_0, r) summed over windows (dynamics_aware
        only; None otherwise).
    """

    waypoint_error: float
    jerk_integral: float
    penalty: float | None = None

    def __add__(self, other: ObjectiveTerms) -> ObjectiveTerms:
        pen = None if self.penalty is None and other.penalty is None else (self.penalty or 0.0) + (other.penalty or 0.0)
        return ObjectiveTerms(self.waypoint_error + other.waypoint_error, self.jerk_integral + other.jerk_integral, pen)


@dataclass(frozen=True)
class PlanDiagnostics:
    """How a plan (or one window of it) was obtained.

    method: ``min_jerk`` | ``polynomial`` | ``dynamics_aware`` | ``rest_to_rest``.
    iterations: optimiser iterations (0 for the closed-form methods).
    objective: the objective terms at the solution.
    solve_time_s: wall-clock time of the solve (includes any compilation on a first call).
    converged: whether the optimiser met a stopping rule before its cap (gradient or progress,
        planner.solvers; True for closed forms).
    penalty_in_domain: whether the penalty's input stayed inside its training domain (None when
        no penalty was used).
    note: one line on anything else that decided the segment (planner.replan's model check of a
        learned window), or None.
    """

    method: str
    iterations: int
    objective: ObjectiveTerms
    solve_time_s: float
    converged: bool
    penalty_in_domain: bool | None = None
    note: str | None = None

    @staticmethod
    def combine(parts: Sequence[PlanDiagnostics]) -> PlanDiagnostics:
        """One summary of several windows: sums, all-converged, all-in-domain; the method is the
        common one (or ``mixed``)."""
        if not parts:
            raise PlanError("no diagnostics to combine")
        methods = {p.method for p in parts}
        obj = parts[0].objective
        for p in parts[1:]:
            obj = obj + p.objective
        dom = [p.penalty_in_domain for p in parts if p.penalty_in_domain is not None]
        return PlanDiagnostics(
            method=methods.pop() if len(methods) == 1 else "mixed",
            iterations=sum(p.iterations for p in parts),
            objective=obj,
            solve_time_s=sum(p.solve_time_s for p in parts),
            converged=all(p.converged for p in parts),
            penalty_in_domain=all(dom) if dom else None,
        )


@dataclass(frozen=True, eq=False)
class PlanSegment:
    """One segment of a plan over [t0, t1] (absolute plan time, s).

    poly: ``planner.polynomials.PiecewisePoly`` whose breaks run from t0 to t1 (host numpy
        float64 arrays). method: how it was made. waypoints: the waypoints w_tau it was planned
        through (``planner.polynomials.Waypoints`` with times on the plan's clock; None for
        take-off and landing). diagnostics: this segment's own (mission windows). note: one line
        on how a take-off or landing was shaped (``planner.takeoff``), or None.
    """

    name: str
    t0: float
    t1: float
    poly: object
    method: str
    waypoints: object | None = None
    diagnostics: PlanDiagnostics | None = None
    note: str | None = None

    def shifted(self, dt: float) -> PlanSegment:
        """The same segment dt seconds later."""
        from planner.polynomials import PiecewisePoly, Waypoints

        poly = PiecewisePoly(breaks=np.asarray(self.poly.breaks) + dt, coefficients=np.asarray(self.poly.coefficients))
        wps = None
        if self.waypoints is not None:
            wps = Waypoints(
                t=np.asarray(self.waypoints.t) + dt, p=np.asarray(self.waypoints.p), yaw=np.asarray(self.waypoints.yaw)
            )
        return dataclasses.replace(self, t0=self.t0 + dt, t1=self.t1 + dt, poly=poly, waypoints=wps)


def _derivative_table(breaks: np.ndarray, coef: np.ndarray, k_max: int) -> np.ndarray:
    """(S, 14, k_max): row i of piece s gives reference entry i at normalised time u as
    table[s, i] @ [1, u, u^2, ...]. The d-th time derivative of sum_k c_k u^k with u = (t - t_s)/h
    is h^-d sum_m c_{m+d} (m+d)!/m! u^m."""
    n_seg, K = coef.shape[1], coef.shape[2]
    h = np.diff(breaks)
    out = np.zeros((n_seg, 14, k_max))
    for i, (d, j) in enumerate(_ROWS):
        for m in range(K - d):
            out[:, i, m] = coef[j, :, m + d] * (math.perm(m + d, d)) / h**d
    return out


@dataclass(frozen=True, eq=False)
class Plan:
    """A whole flight's (or a set of windows') reference. Build with the constructors below or
    :meth:`from_segments`; segments must be contiguous in time.

    segments: tuple of :class:`PlanSegment` in time order. t_start, t_end: s.
    diagnostics: summary of the planned mission windows.
    """

    segments: tuple[PlanSegment, ...]
    t_start: float
    t_end: float
    diagnostics: PlanDiagnostics
    # host evaluation tables (built by from_segments)
    _knots: tuple = dataclasses.field(default=(), repr=False)
    _knots_np: np.ndarray = dataclasses.field(default=None, repr=False)
    _h: np.ndarray = dataclasses.field(default=None, repr=False)
    _table: np.ndarray = dataclasses.field(default=None, repr=False)
    _hold_start: np.ndarray = dataclasses.field(default=None, repr=False)
    _hold_end: np.ndarray = dataclasses.field(default=None, repr=False)

    @staticmethod
    def from_segments(segments: Sequence[PlanSegment], diagnostics: PlanDiagnostics) -> Plan:
        """Check the segments are contiguous (t1 of one = t0 of the next, breaks matching) and
        build the host evaluation table."""
        segs = tuple(segments)
        if not segs:
            raise PlanError("a plan needs at least one segment")
        knots: list[float] = []
        tables = []
        k_max = max(int(np.asarray(s.poly.coefficients).shape[-1]) for s in segs)
        names = set()
        for i, s in enumerate(segs):
            if s.name in names:
                raise PlanError(f"segment name {s.name!r} appears twice")
            names.add(s.name)
            br = np.asarray(s.poly.breaks, dtype=float)
            cf = np.asarray(s.poly.coefficients, dtype=float)
            if cf.ndim != 3 or cf.shape[0] != 4 or cf.shape[1] != br.shape[0] - 1:
                raise PlanError(
                    f"segment {s.name}: coefficients of shape {cf.shape} do not match "
                    f"{br.shape[0] - 1} pieces in x, y, z, yaw"
                )
            if not (np.all(np.isfinite(br)) and np.all(np.isfinite(cf))):
                raise PlanError(f"segment {s.name}: non-finite breaks or coefficients")
            if np.any(np.diff(br) <= 0):
                raise PlanError(f"segment {s.name}: breaks must increase")
            if abs(br[0] - s.t0) > 1e-9 or abs(br[-1] - s.t1) > 1e-9:
                raise PlanError(
                    f"segment {s.name}: breaks [{br[0]:g}, {br[-1]:g}] differ from [t0, t1] = [{s.t0:g}, {s.t1:g}]"
                )
            if i and abs(s.t0 - segs[i - 1].t1) > 1e-9:
                raise PlanError(
                    f"segment {s.name} starts at {s.t0:g} s but {segs[i - 1].name} "
                    f"ends at {segs[i - 1].t1:g} s: segments must be contiguous"
                )
            knots.extend(br[:-1].tolist())
            tables.append(_derivative_table(br, cf, k_max))
        knots.append(float(segs[-1].t1))
        table = np.concatenate(tables, axis=0)
        knots_np = np.asarray(knots)
        h = np.diff(knots_np)
        hold_start = table[0, :, 0].copy()
        hold_end = table[-1].sum(axis=-1)  # u = 1
        # outside the plan: hold the end value, zero derivatives (polynomials.evaluate's rule)
        for hv in (hold_start, hold_end):
            hv[3:12] = 0.0
            hv[13] = 0.0
        return Plan(
            segments=segs,
            t_start=float(segs[0].t0),
            t_end=float(segs[-1].t1),
            diagnostics=diagnostics,
            _knots=tuple(knots),
            _knots_np=knots_np,
            _h=h,
            _table=table,
            _hold_start=hold_start,
            _hold_end=hold_end,
        )

    # ---- evaluation (numpy only) ----------------------------------------------------------
    @property
    def duration(self) -> float:
        return self.t_end - self.t_start

    def setpoint(self, t: float) -> np.ndarray:
        """r(t), shape (14,), float64: [p, v, a, j, psi, psi_dot] in ENU. Numpy only."""
        if t < self.t_start:
            return self._hold_start.copy()
        if t > self.t_end:
            return self._hold_end.copy()
        i = bisect.bisect_right(self._knots, t) - 1
        n = len(self._h)
        if i >= n:
            i = n - 1
        u = (t - self._knots[i]) / self._h[i]
        K = self._table.shape[-1]
        powers = np.empty(K)
        powers[0] = 1.0
        for k in range(1, K):
            powers[k] = powers[k - 1] * u
        return self._table[i] @ powers

    def evaluate(self, times) -> np.ndarray:
        """r at an array of times, shape times.shape + (14,). Numpy only, vectorised."""
        t = np.asarray(times, dtype=float)
        flat = t.reshape(-1)
        idx = np.clip(np.searchsorted(self._knots_np, flat, side="right") - 1, 0, len(self._h) - 1)
        u = np.clip((flat - self._knots_np[idx]) / self._h[idx], 0.0, 1.0)
        powers = u[:, None] ** np.arange(self._table.shape[-1])[None, :]
        out = np.einsum("nik,nk->ni", self._table[idx], powers)
        out[flat < self.t_start] = self._hold_start
        out[flat > self.t_end] = self._hold_end
        return out.reshape(t.shape + (14,))

    def sample(self, dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """(times, refs): times t_start + n dt for n = 0..round(duration / dt) (the last one
        clamped to t_end), refs of shape (len(times), 14)."""
        if not dt > 0:
            raise PlanError(f"dt must be > 0, got {dt}")
        n = int(round(self.duration / dt))
        times = np.minimum(self.t_start + dt * np.arange(n + 1), self.t_end)
        return times, self.evaluate(times)

    # ---- lookup ---------------------------------------------------------------------------
    def segment(self, name: str) -> PlanSegment:
        for s in self.segments:
            if s.name == name:
                return s
        raise KeyError(f"no segment {name!r} (segments: {', '.join(self.names)})")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.segments)

    def segment_at(self, t: float) -> PlanSegment:
        """The segment flown at time t (the later one on a join; ends clamp)."""
        for s in self.segments:
            if t < s.t1:
                return s
        return self.segments[-1]

    @property
    def mission_segments(self) -> tuple[PlanSegment, ...]:
        return tuple(s for s in self.segments if s.name.startswith("mission["))

    def shifted(self, dt: float) -> Plan:
        """The same plan dt seconds later."""
        return Plan.from_segments([s.shifted(dt) for s in self.segments], self.diagnostics)


# --------------------------------------------------------------------------------------------
# Windows of waypoints
# --------------------------------------------------------------------------------------------
def window_list(windows) -> list:
    """Normalise the windows argument to a list of single-window ``Waypoints`` (host float64).

    Accepts one ``Waypoints`` (t of shape (W+1,)), a batch ``Waypoints`` (t of shape (K, W+1),
    e.g. from ``planner.lissajous.lissajous_windows``) or a sequence of ``Waypoints``.
    """
    from planner.polynomials import Waypoints

    if isinstance(windows, Waypoints):
        t = np.asarray(windows.t, dtype=float)
        p, yaw = np.asarray(windows.p, dtype=float), np.asarray(windows.yaw, dtype=float)
        if t.ndim == 1:
            return [Waypoints(t=t, p=p, yaw=yaw)]
        if t.ndim == 2:
            return [Waypoints(t=t[k], p=p[k], yaw=yaw[k]) for k in range(t.shape[0])]
        raise PlanError(f"windows: expected t of shape (W+1,) or (K, W+1), got {t.shape}")
    try:
        items = list(windows)
    except TypeError:
        raise PlanError(f"windows: expected Waypoints or a sequence of them, got {type(windows).__name__}") from None
    out = []
    for k, w in enumerate(items):
        if not isinstance(w, Waypoints) or np.asarray(w.t).ndim != 1:
            raise PlanError(f"windows[{k}]: expected a single-window Waypoints")
        out.append(Waypoints(t=np.asarray(w.t, float), p=np.asarray(w.p, float), yaw=np.asarray(w.yaw, float)))
    if not out:
        raise PlanError("windows: need at least one window")
    return out


def _check_windows_contiguous(ws: list) -> None:
    for k in range(1, len(ws)):
        a, b = ws[k - 1], ws[k]
        if abs(float(a.t[-1]) - float(b.t[0])) > 1e-9:
            raise PlanError(f"window {k} starts at {float(b.t[0]):g} s but window {k - 1} ends at {float(a.t[-1]):g} s")
        gap = np.abs(np.append(np.asarray(a.p)[-1] - np.asarray(b.p)[0], float(a.yaw[-1]) - float(b.yaw[0])))
        if np.max(gap) > 1e-9:
            raise PlanError(
                f"window {k} starts at {np.asarray(b.p)[0].tolist()} but window "
                f"{k - 1} ends at {np.asarray(a.p)[-1].tolist()}: windows must meet"
            )


def _objective(poly_np, w) -> ObjectiveTerms:
    """Waypoint error and jerk integral of one window's polynomial (host numpy, float64)."""
    plan = Plan.from_segments(
        [PlanSegment("w", float(poly_np.breaks[0]), float(poly_np.breaks[-1]), poly_np, "tmp")],
        PlanDiagnostics("tmp", 0, ObjectiveTerms(0.0, 0.0), 0.0, True),
    )
    r = plan.evaluate(np.asarray(w.t))
    # the polynomial's own value at each waypoint: the last waypoint is the end of the last piece
    err = float(np.sum((r[:, :3] - np.asarray(w.p)) ** 2) + np.sum(wrap_pi(r[:, 12] - np.asarray(w.yaw)) ** 2))
    # integral of |jerk|^2 over x, y, z: jerk of a quintic piece in u is quadratic, integrate
    # exactly with 4-point Gauss-Legendre per piece (exact to degree 7)
    br, cf = np.asarray(poly_np.breaks), np.asarray(poly_np.coefficients)
    gx, gw = np.polynomial.legendre.leggauss(4)
    total = 0.0
    tab = plan._table  # (S, 14, K)
    for s in range(cf.shape[1]):
        h = br[s + 1] - br[s]
        u = 0.5 * (gx + 1.0)
        pw = u[:, None] ** np.arange(tab.shape[-1])[None, :]
        jerk = pw @ tab[s, 9:12].T  # (4, 3)
        total += 0.5 * h * float(np.sum(gw[:, None] * jerk**2))
    return ObjectiveTerms(waypoint_error=err, jerk_integral=float(total))


def _host_poly(poly):
    from planner.polynomials import PiecewisePoly

    return PiecewisePoly(
        breaks=np.asarray(poly.breaks, dtype=np.float64), coefficients=np.asarray(poly.coefficients, dtype=np.float64)
    )


_JITTED: dict = {}


def _jitted(fn):
    """``jax.jit(fn)``, made once per function: one XLA program per window shape (about 4x faster
    than eager dispatch on a first call, and cacheable by planner.compile_cache)."""
    import jax

    if fn not in _JITTED:
        _JITTED[fn] = jax.jit(fn)
    return _JITTED[fn]


def _plan_windows(windows, method: str, fn) -> Plan:
    import jax

    fn = _jitted(fn)
    ws = window_list(windows)
    _check_windows_contiguous(ws)
    segs = []
    for k, w in enumerate(ws):
        t0 = time.perf_counter()
        with jax.enable_x64(True):  # planning happens once, before flight: do it in float64
            poly = _host_poly(fn(w))
        solve = time.perf_counter() - t0
        diag = PlanDiagnostics(
            method=method, iterations=0, objective=_objective(poly, w), solve_time_s=solve, converged=True
        )
        segs.append(
            PlanSegment(
                name=f"mission[{k}]",
                t0=float(w.t[0]),
                t1=float(w.t[-1]),
                poly=poly,
                method=method,
                waypoints=w,
                diagnostics=diag,
            )
        )
    return Plan.from_segments(segs, PlanDiagnostics.combine([s.diagnostics for s in segs]))


def plan_min_jerk(windows) -> Plan:
    """Minimum-jerk windows (``planner.polynomials.min_jerk``): each window is the C^4 quintic
    spline through its waypoints, at rest (v = a = 0) at both ends; segments ``mission[k]`` on
    the waypoints' own clock. Windows must meet (end time, position and yaw of window k = start
    of window k+1)."""
    from planner.polynomials import min_jerk

    return _plan_windows(windows, "min_jerk", min_jerk)


def plan_polynomial(windows) -> Plan:
    """The non-smooth baseline (``planner.polynomials.piecewise_linear``): interpolates the
    waypoints, velocity steps at every waypoint. For evaluation only; feasibility refuses it."""
    from planner.polynomials import piecewise_linear

    return _plan_windows(windows, "polynomial", piecewise_linear)


# --------------------------------------------------------------------------------------------
# Rest-to-rest moves: take-off and landing
# --------------------------------------------------------------------------------------------
# The rest-to-rest minimum-jerk profile sigma(u) = 10 u^3 - 15 u^4 + 6 u^5 on u in [0, 1] has
# peak |sigma'| = 15/8, peak |sigma''| = 10 / sqrt(3) and peak |sigma'''| = 60 (at the ends).
_PEAK_V = 15.0 / 8.0
_PEAK_A = 10.0 / math.sqrt(3.0)
_PEAK_J = 60.0
_SIGMA = np.array([0.0, 0.0, 0.0, 10.0, -15.0, 6.0])


def rest_to_rest_duration(
    p0,
    p1,
    yaw0: float,
    yaw1: float,
    *,
    max_speed_xy: float,
    max_speed_up: float,
    max_speed_down: float,
    max_accel: float,
    max_yaw_rate: float,
    max_jerk: float = math.inf,
    max_yaw_accel: float = math.inf,
    margin: float = 0.5,
    min_duration: float = 1.0,
) -> float:
    """The shortest duration T of a minimum-jerk rest-to-rest move p0 -> p1 (yaw0 -> yaw1) whose
    peak speeds, acceleration, yaw rate (and yaw acceleration) stay within ``margin`` times the limits:
    peak speed 15/8 D / T, peak acceleration 10/sqrt(3) D / T^2, peak jerk 60 D / T^3."""
    if not 0.0 < margin <= 1.0:
        raise PlanError(f"margin must be in (0, 1], got {margin}")
    d = np.asarray(p1, float) - np.asarray(p0, float)
    dxy, dz = float(np.hypot(d[0], d[1])), float(d[2])
    dist = float(np.linalg.norm(d))
    dyaw = abs(float(wrap_pi(yaw1 - yaw0)))
    vz = max_speed_up if dz > 0 else max_speed_down
    cands = [
        min_duration,
        _PEAK_V * dxy / (margin * max_speed_xy),
        _PEAK_V * abs(dz) / (margin * vz),
        math.sqrt(_PEAK_A * dist / (margin * max_accel)),
        _PEAK_V * dyaw / (margin * max_yaw_rate),
    ]
    if math.isfinite(max_yaw_accel):
        cands.append(math.sqrt(_PEAK_A * dyaw / (margin * max_yaw_accel)))
    if math.isfinite(max_jerk):
        cands.append((_PEAK_J * dist / (margin * max_jerk)) ** (1.0 / 3.0))
    # round up to the 0.01 s control grid so that segment joins fall on samples
    return math.ceil(max(cands) * 100.0 - 1e-9) / 100.0


def rest_to_rest_segment(
    name: str,
    t0: float,
    p0,
    yaw0: float,
    p1,
    yaw1: float,
    duration: float,
    *,
    hold_before: float = 0.0,
    hold_after: float = 0.0,
) -> PlanSegment:
    """A segment at rest at (p0, yaw0), optionally holding for ``hold_before`` s, moving along the
    minimum-jerk rest-to-rest profile to (p1, yaw1) in ``duration`` s, then holding
    ``hold_after`` s. Quintic pieces; v = a = j = 0 at both ends of the move. Yaw takes the
    shorter way round: it ends at exactly yaw1 and starts at yaw0 up to a whole turn."""
    from planner.polynomials import PiecewisePoly

    if not duration > 0 or hold_before < 0 or hold_after < 0:
        raise PlanError(f"{name}: duration must be > 0 and holds >= 0 (got {duration}, {hold_before}, {hold_after})")
    # The end yaw is kept exactly (the next segment starts there); the start is moved by a whole
    # turn if need be so that the yaw takes the shorter way round (same heading physically).
    end = np.append(np.asarray(p1, float), float(yaw1))
    start = np.append(np.asarray(p0, float), float(yaw1) - float(wrap_pi(float(yaw1) - float(yaw0))))
    pieces, breaks = [], [float(t0)]

    def const(v):
        c = np.zeros((4, 6))
        c[:, 0] = v
        return c

    if hold_before > 0:
        pieces.append(const(start))
        breaks.append(breaks[-1] + hold_before)
    move = (end - start)[:, None] * _SIGMA[None, :]
    move[:, 0] += start
    pieces.append(move)
    breaks.append(breaks[-1] + duration)
    if hold_after > 0:
        pieces.append(const(end))
        breaks.append(breaks[-1] + hold_after)
    coef = np.stack(pieces, axis=1)  # (4, S, 6)
    poly = PiecewisePoly(breaks=np.asarray(breaks), coefficients=coef)
    return PlanSegment(name=name, t0=breaks[0], t1=breaks[-1], poly=poly, method="rest_to_rest")


def with_takeoff_and_landing(
    mission: Plan,
    *,
    start_p,
    start_yaw: float,
    takeoff_duration: float,
    land_p,
    land_duration: float,
    hover_before: float = 0.0,
    hover_after: float = 0.0,
    takeoff_hold: float = 0.0,
    takeoff_lift: float = 0.0,
    takeoff_note: str | None = None,
) -> Plan:
    """The whole flight: ``takeoff`` (rest ``takeoff_lift`` m above start_p, the vehicle's place
    on the ground, for ``takeoff_hold`` s, then rest-to-rest to the first mission point, then
    hover ``hover_before`` s), the mission windows shifted to follow it, and ``land`` (hover
    ``hover_after`` s at the last mission point, then rest at land_p on the ground). Plan time 0
    is the start of the take-off; the hold and the lift are PX4's spool-up and take-off ramp
    (``planner.takeoff``). The joins are at rest on both sides, so the whole plan is continuous in
    p, v and a wherever the mission windows are."""
    r0 = mission.setpoint(mission.t_start)
    r1 = mission.setpoint(mission.t_end)
    lifted = np.asarray(start_p, float) + np.array([0.0, 0.0, float(takeoff_lift)])
    takeoff = rest_to_rest_segment(
        "takeoff",
        0.0,
        lifted,
        start_yaw,
        r0[:3],
        float(r0[12]),
        takeoff_duration,
        hold_before=takeoff_hold,
        hold_after=hover_before,
    )
    if takeoff_note:
        takeoff = dataclasses.replace(takeoff, note=takeoff_note)
    shift = takeoff.t1 - mission.t_start
    segs = [takeoff] + [s.shifted(shift) for s in mission.segments]
    end = segs[-1].t1
    land = rest_to_rest_segment(
        "land", end, r1[:3], float(r1[12]), land_p, float(r1[12]), land_duration, hold_before=hover_after
    )
    return Plan.from_segments(segs + [land], mission.diagnostics)
