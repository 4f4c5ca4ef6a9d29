"""Mission -> Plan for the whole flight, and its feasibility check.

``plan_mission(mission)`` builds ``takeoff`` (from the ground under the start point up to the
first mission point, then ``hover_before_s``), one ``mission[k]`` segment per replanning window
and ``land`` (``hover_after_s``, then down to the ground), in mission coordinates: ENU metres
relative to the mission origin lifted to the take-off height (groundstation.flight.mission_config). It then
checks the plan against the mission's limits intersected with the vehicle model's
(``planner.feasibility``).

The windows are planned by the mission's ``trajectory.planner``:

- ``min_jerk``: ``planner.plan.plan_min_jerk``, each window at rest at both ends;
- ``dynamics_aware`` (the paper): EVERY window is solved offline, before anything is sent
  to a vehicle (``plan_dynamics_aware_windows``), against the learned penalty g_hat of the
  mission's checkpoint or the shipped one for its (policy, vehicle preset), loaded and checked
  with ``groundstation.storage.penalty_io`` (``check_compatible``: policy and its gains, vehicle
  parameters, rho, N, dt). Window 0's penalty state x_0 is the hover at the first mission point;
  window k+1's is ``planner.replan.predict_state`` along window k (the planner's closed loop).
  Windows splice exactly (``planner.replan``, ``end="anchored"``: the end velocity and
  acceleration of every window are those of the minimum-jerk spline through all the waypoints),
  so a window re-solved in flight (``groundstation.flight.live_plan``) starts exactly where the
  pre-planned one does. A penalty input outside the checkpoint's training domain
  (``LearnedPenalty.domain_report``) refuses the plan.

Refusals are :class:`planner.plan.PlanError` subclasses with a one-line message and the CLI's
exit code in ``exit_code`` (ARCHITECTURE.md): :class:`PenaltyMismatchRefused` 3 (the mission's
checkpoint is not for this mission), :class:`PenaltyFileError` 8 (missing / unreadable),
:class:`PenaltyOutOfDomain` 4.

``MissionFrame`` maps mission coordinates to PX4's local frame in ENU (translation by the origin
lifted to take-off height, rotation by the reference heading). Only ``groundstation.wire``
converts ENU to NED.

Nothing here does I/O; a plan is built before any traffic to the vehicle.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundstation.exit_codes import ExitCode
from groundstation.flight.mission_config import Mission
from groundstation.flight.phases import MissionFailure
from planner.feasibility import FeasibilityReport, Geofence, VehicleLimits, check
from planner.plan import (
    Plan,
    PlanError,
    plan_min_jerk,
    rest_to_rest_duration,
    with_takeoff_and_landing,
)
from planner.takeoff import TakeoffRamp, plan_climb

__all__ = [
    "MissionFrame",
    "InfeasiblePlan",
    "mission_frame",
    "mission_windows",
    "mission_limits",
    "mission_geofence",
    "vehicle_params",
    "plan_mission",
    "require_feasible",
    "PenaltyRefused",
    "PenaltyMismatchRefused",
    "PenaltyFileError",
    "PenaltyOutOfDomain",
    "DynamicsAwareSetup",
    "mission_system_policy",
    "mission_penalty_path",
    "load_mission_penalty",
    "dynamics_aware_setup",
    "plan_dynamics_aware_windows",
    "plan_diagnostics_lines",
    "TAKEOFF_MARGIN",
    "MIN_TAKEOFF_S",
]

#: Take-off and landing use at most this fraction of the speed/acceleration limits: they are
#: flown close to the ground (PX4's spool-up and climb-rate ramp: ``planner.takeoff``).
TAKEOFF_MARGIN = 0.5
MIN_TAKEOFF_S = 2.0


class InfeasiblePlan(ValueError):
    """The plan breaks a limit; the message is the one-line reason (exit code 4)."""

    def __init__(self, report: FeasibilityReport, source: str = ""):
        self.report = report
        where = f"{source}: " if source else ""
        super().__init__(f"{where}plan infeasible: {report.first_violation()}")


@dataclass(frozen=True)
class MissionFrame:
    """Mission coordinates -> PX4 local ENU: p_local = origin + Rz(heading) p_mission,
    yaw_local = yaw_mission + heading. ``origin`` is the mission point (0, 0, 0) in the local
    frame: the origin's ground point lifted by the take-off height."""

    origin: tuple[float, float, float]
    heading: float
    # Rz(heading) and the origin as arrays, computed once: reference_to_local runs at 100 Hz.
    _R: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)
    _o: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self):
        c, s = math.cos(self.heading), math.sin(self.heading)
        object.__setattr__(self, "_R", np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
        object.__setattr__(self, "_o", np.asarray(self.origin, dtype=float))

    def reference_to_local(self, r: np.ndarray) -> np.ndarray:
        """A reference (..., 14) in mission coordinates -> local ENU (p, v, a, j rotated, p
        translated, yaw offset by the heading, yaw rate unchanged)."""
        r = np.asarray(r, dtype=float)
        out = np.empty_like(r)
        vecs = r[..., :12].reshape(r.shape[:-1] + (4, 3)) @ self._R.T
        out[..., :12] = vecs.reshape(r.shape[:-1] + (12,))
        out[..., 0:3] += self._o
        out[..., 12] = r[..., 12] + self.heading
        out[..., 13] = r[..., 13]
        return out

    def position_to_mission(self, p_local) -> np.ndarray:
        """A local ENU position (..., 3) -> mission coordinates."""
        return (np.asarray(p_local, float) - self._o) @ self._R

    def yaw_to_mission(self, yaw_local: float) -> float:
        return float(yaw_local - self.heading)


def mission_frame(mission: Mission, takeoff_position_enu, takeoff_yaw: float) -> MissionFrame:
    """The frame of ``mission`` given where the vehicle stands (local ENU, m) and its heading (rad,
    ENU) at the start: origin = the take-off point (``origin: takeoff_point``) or the explicit
    origin, lifted by ``takeoff_height_m``; heading = the vehicle's (``heading: keep``) or the
    explicit one."""
    f = mission.frame
    ground = (
        np.asarray(takeoff_position_enu, float) if f.origin == "takeoff_point" else np.asarray(f.origin_enu_m, float)
    )
    heading = float(takeoff_yaw) if f.heading == "keep" else math.radians(f.heading_deg)
    o = ground + np.array([0.0, 0.0, f.takeoff_height_m])
    return MissionFrame(origin=(float(o[0]), float(o[1]), float(o[2])), heading=heading)


def mission_windows(mission: Mission) -> list:
    """The mission's replanning windows as ``planner.polynomials.Waypoints`` (mission
    coordinates, yaw in rad, times from the start of the first window)."""
    from planner.polynomials import Waypoints

    out = []
    for win in mission.trajectory.windows:
        out.append(
            Waypoints(
                t=np.array([w.t for w in win], float),
                p=np.array([[w.x, w.y, w.z] for w in win], float),
                yaw=np.radians(np.array([w.yaw_deg for w in win], float)),
            )
        )
    return out


def vehicle_params(mission: Mission):
    """The mission's ``planner.params.QuadParams``: the preset with the overrides applied."""
    from planner.params import PRESETS

    base = PRESETS[mission.vehicle.preset]
    return dataclasses.replace(base, **dict(mission.vehicle.overrides)) if mission.vehicle.overrides else base


def mission_geofence(mission: Mission) -> Geofence:
    """The mission's geofence in plan coordinates (z relative to the take-off height)."""
    g, h = mission.geofence, mission.frame.takeoff_height_m
    return Geofence(
        shape=g.shape,
        z_max=g.max_altitude_m - h,
        z_min=g.min_altitude_m - h,
        z_ground=-h,
        max_radius=g.max_radius_m,
        x_min=g.x_min_m,
        x_max=g.x_max_m,
        y_min=g.y_min_m,
        y_max=g.y_max_m,
    )


def vehicle_limits(policy: str, params) -> VehicleLimits:
    """The limits of the vehicle itself, without a mission's own: the model's
    (``from_quad_params``) and, for the PX4 cascade, PX4's v1.16 defaults (``from_px4_params({})``:
    the ground station pins no other values)."""
    out = VehicleLimits.from_quad_params(params)
    if policy == "px4_cascade":
        out = out.intersect(VehicleLimits.from_px4_params({}))
    return out


def mission_limits(mission: Mission) -> VehicleLimits:
    """The limits a plan of this mission must respect: the mission's own, intersected with
    :func:`vehicle_limits`, with the geofence."""
    lim = mission.limits
    q = vehicle_params(mission)
    own = VehicleLimits(
        max_speed_xy=lim.max_speed_xy_m_s,
        max_speed_up=lim.max_speed_up_m_s,
        max_speed_down=lim.max_speed_down_m_s,
        max_accel=lim.max_accel_m_s2,
        max_tilt=lim.max_tilt_rad,
        max_body_rate=lim.max_body_rate_rad_s,
        max_yaw_rate=lim.max_yaw_rate_rad_s,
        max_yaw_accel=lim.max_yaw_accel_rad_s2,
        thrust_min=lim.thrust_min_m_s2 if lim.thrust_min_m_s2 is not None else 0.0,
        thrust_max=lim.thrust_max_m_s2 if lim.thrust_max_m_s2 is not None else math.inf,
        geofence=mission_geofence(mission),
    )
    return own.intersect(vehicle_limits(mission.vehicle.policy, q))


# --------------------------------------------------------------------------------------------
# Dynamics-aware windows: the learned penalty of the mission, every window offline
# --------------------------------------------------------------------------------------------
#: The CLI's exit codes for the refusals below (ARCHITECTURE.md "Exit codes").


class PenaltyRefused(PlanError):
    """The mission's learned penalty cannot serve its plan (one-line reason, ``exit_code``)."""

    exit_code = ExitCode.INFEASIBLE


class PenaltyMismatchRefused(PenaltyRefused):
    """The checkpoint the mission names was learned for another system, policy (or gains),
    vehicle, rho, N or dt (``planner.penalty.PenaltyMismatch``): the mission file is wrong."""

    exit_code = ExitCode.CONFIG


class PenaltyFileError(PenaltyRefused):
    """The checkpoint is missing or cannot be read (``groundstation.storage.penalty_io.CheckpointError``)."""

    exit_code = ExitCode.BAD_FILE


class PenaltyOutOfDomain(PenaltyRefused):
    """A window's penalty input (x_0, r_{0:N}) lies outside the checkpoint's training domain:
    g_hat is not to be trusted there, so the plan is refused rather than flown."""

    exit_code = ExitCode.INFEASIBLE


@dataclass(frozen=True)
class DynamicsAwareSetup:
    """Everything a dynamics-aware mission plans with: the problem's form (``config``), the
    learned penalty g_hat (``penalty``, checked against the mission), the planner's model of the
    closed loop (``system``, ``policy``: x_{t+1} = f(x_t, pi(x_t, r_t)), used to predict each
    window's x_0) and the vehicle parameters; ``checkpoint`` is the stem path it came from."""

    config: object  # planner.dynamics_aware.DynamicsAwareConfig
    penalty: object  # planner.penalty.LearnedPenalty
    system: object  # planner.quadrotor.Quadrotor
    policy: object  # planner.px4_cascade.PX4CascadePolicy | planner.se3.SE3Policy
    vehicle: object  # planner.params.QuadParams
    checkpoint: Path

    def hover_state(self, p, yaw: float):
        """x_0 at rest at p (mission frame) with heading yaw: the state window 0 starts from."""
        from planner.quadrotor import hover_state

        return hover_state(self.vehicle, tuple(float(x) for x in np.asarray(p, float)), float(yaw))


def mission_system_policy(mission: Mission):
    """(system, policy, vehicle params) the mission assumes: the preset with its overrides, and
    the PX4 cascade with PX4's v1.16 defaults (what the shipped PX4 checkpoint was learned for;
    the ground station pins no controller parameter) or the SE(3) controller, at the mission's
    dt."""
    from planner.policies import make_policy
    from planner.quadrotor import Quadrotor

    q = vehicle_params(mission)
    return Quadrotor(q), make_policy(mission.vehicle.policy, q, dt=float(mission.trajectory.dt_s)), q


def mission_penalty_path(mission: Mission) -> Path:
    """The checkpoint stem of the mission: ``penalty.checkpoint`` (a path) or, with ``shipped``,
    the one shipped for (quadrotor, policy, vehicle preset)."""
    from groundstation.storage import penalty_io

    pc = mission.penalty
    if pc.shipped:
        return penalty_io.shipped_path("quadrotor", mission.vehicle.policy, mission.vehicle.preset)
    if pc.checkpoint is None:
        raise PenaltyMismatchRefused(
            f"{mission.source}: penalty.checkpoint: trajectory.planner "
            "dynamics_aware needs a learned penalty (a path or 'shipped')"
        )
    return Path(pc.checkpoint)


def load_mission_penalty(mission: Mission, policy, vehicle):
    """The mission's LearnedPenalty, checked (``penalty_io.load_penalty``: system, policy name
    and every gain, vehicle parameters, rho, N, dt). Refusals are one line naming the file:
    :class:`PenaltyFileError` (exit 8) or :class:`PenaltyMismatchRefused` (exit 3)."""
    from groundstation.storage import penalty_io
    from planner.penalty import PenaltyMismatch

    path = mission_penalty_path(mission)
    t = mission.trajectory
    try:
        return penalty_io.load_penalty(
            path,
            system="quadrotor",
            policy=policy,
            vehicle=vehicle,
            rho=mission.penalty.rho,
            N=t.window_steps,
            dt=t.dt_s,
        )
    except penalty_io.CheckpointError as exc:
        raise PenaltyFileError(f"{mission.source}: penalty.checkpoint: {exc}") from None
    except PenaltyMismatch as exc:
        raise PenaltyMismatchRefused(f"{mission.source}: penalty.checkpoint {path}: {exc}") from None


_SETUPS: dict = {}
_SETUPS_LOCK = threading.Lock()


def _make_setup(mission: Mission) -> DynamicsAwareSetup:
    from planner.dynamics_aware import DynamicsAwareConfig

    system, policy, q = mission_system_policy(mission)
    penalty = load_mission_penalty(mission, policy, q)
    # the mission's limits enter the objective (a smooth term) so that the shaped windows stay
    # flyable; the feasibility check of the whole plan still decides before flight
    config = DynamicsAwareConfig(
        rho=float(mission.penalty.rho), dt=float(mission.trajectory.dt_s), limits=mission_limits(mission)
    )
    return DynamicsAwareSetup(
        config=config,
        penalty=penalty,
        system=system,
        policy=policy,
        vehicle=q,
        checkpoint=mission_penalty_path(mission),
    )


def dynamics_aware_setup(mission: Mission) -> DynamicsAwareSetup:
    """The mission's :class:`DynamicsAwareSetup`. The checkpoint is read once per process and
    file version (the offline plan and the flight's replanner share it); refusals as
    :func:`load_mission_penalty`."""
    path = mission_penalty_path(mission)
    try:
        stamp = tuple(
            f.stat().st_mtime_ns for f in (path.with_name(path.name + ".json"), path.with_name(path.name + ".msgpack"))
        )
    except OSError:
        return _make_setup(mission)  # missing: load_mission_penalty says which file
    key = (
        str(path.resolve()),
        stamp,
        mission.vehicle,
        float(mission.penalty.rho),
        int(mission.trajectory.window_steps),
        float(mission.trajectory.dt_s),
        mission.limits,
        mission.geofence,
        float(mission.frame.takeoff_height_m),
    )
    with _SETUPS_LOCK:
        if key not in _SETUPS:
            _SETUPS[key] = _make_setup(mission)
        return _SETUPS[key]


def _domain_refusal(mission: Mission, k: int, report) -> str:
    return f"mission[{k}]: {report.message()}"


def window_progress_line(k: int, n: int, sol, elapsed_s: float) -> str:
    """One line per solved window while a mission is planned (long_figure with the PX4 penalty
    takes about 14 s on a 2-core machine: the operator sees it move)."""
    kept = "" if sol.screen is None or sol.screen.accepted else ", minimum jerk kept (model check)"
    return (
        f"planning mission[{k}] ({k + 1}/{n}): {sol.iterations} iterations, {sol.solve_time_s:.2f} s, "
        f"converged {sol.converged}{' (progress rule)' if sol.stalled else ''}{kept}; {elapsed_s:.1f} s so far"
    )


def plan_dynamics_aware_windows(
    mission: Mission,
    windows: list,
    setup: DynamicsAwareSetup | None = None,
    progress: Callable[[str], None] | None = None,
) -> Plan:
    """Every window of the mission solved offline (``planner.replan.Replanner``, in order): the
    Plan of segments ``mission[k]`` on the windows' clock, each with its PlanDiagnostics
    (iterations, solve time, converged, penalty in domain).

    x_0 of window 0 = hover at the first mission point; x_0 of window k+1 = the planner's closed
    loop (setup.system, setup.policy) rolled along window k from x_0 of window k
    (``planner.replan.predict_state``). Raises :class:`PenaltyOutOfDomain` naming every window
    whose (x_0, r_{0:N}) left the penalty's training domain, and PlanError for a problem the
    planner cannot solve as stated. ``progress(line)``: called after each window
    (:func:`window_progress_line`), from the planning thread."""
    import time

    import jax.numpy as jnp

    from planner import replan as rp
    from planner.dynamics_aware import DynamicsAwareError

    setup = setup or dynamics_aware_setup(mission)
    first = windows[0]
    x = setup.hover_state(np.asarray(first.p)[0], float(np.asarray(first.yaw)[0]))
    refusals = []
    t_start = time.monotonic()
    if progress is not None:
        progress(
            f"planning {len(windows)} window(s), dynamics-aware with {setup.checkpoint.name} "
            "(the first includes compiling, unless cached)"
        )
    try:
        with rp.Replanner(
            windows, setup.config, penalty=setup.penalty, system=setup.system, policy=setup.policy, end="anchored"
        ) as planner:
            for k in range(planner.n_windows):
                planner.submit(k, x)
                sol = planner.result(k)
                if progress is not None:
                    progress(window_progress_line(k, planner.n_windows, sol, time.monotonic() - t_start))
                report = setup.penalty.domain_report(x, jnp.asarray(sol.ref, jnp.float32))
                if not report.in_domain:
                    refusals.append(_domain_refusal(mission, k, report))
                if k + 1 < planner.n_windows:
                    x = rp.predict_state(setup.system, setup.policy, x, jnp.asarray(sol.ref, jnp.float32))
            plan = planner.plan()
    except (DynamicsAwareError, rp.WindowPlanError) as exc:
        raise PlanError(f"{mission.source}: dynamics-aware planning: {exc}") from None
    if refusals:
        raise PenaltyOutOfDomain(
            f"{mission.source}: plan refused, the learned penalty "
            f"({setup.checkpoint.name}) is not trusted there: " + "; ".join(refusals)
        )
    return plan


def plan_diagnostics_lines(plan: Plan) -> list[str]:
    """One line per planned mission window: method, optimiser iterations, solve time, converged,
    penalty in its training domain, objective terms (what ``groundstation plan`` prints)."""
    out = []
    for s in plan.mission_segments:
        d = s.diagnostics
        if d is None:
            continue
        o = d.objective
        dom = "-" if d.penalty_in_domain is None else ("yes" if d.penalty_in_domain else "NO")
        pen = "" if o.penalty is None else f", penalty {o.penalty:.4g}"
        out.append(
            f"{s.name}: {d.method}, {d.iterations} iterations, solve {d.solve_time_s:.3f} s, "
            f"converged {d.converged}, penalty in domain {dom}, waypoint error "
            f"{o.waypoint_error:.3g}{pen}, jerk integral {o.jerk_integral:.3g}" + (f"; {d.note}" if d.note else "")
        )
    return out


def plan_mission(
    mission: Mission,
    *,
    start=None,
    start_yaw: float = 0.0,
    dt: float | None = None,
    window_planner: Callable[[Mission, list], Plan] | None = None,
    progress: Callable[[str], None] | None = None,
    takeoff: TakeoffRamp | None = None,
) -> tuple[Plan, FeasibilityReport]:
    """The whole flight's Plan (mission coordinates, plan time 0 = start of take-off) and its
    feasibility report against :func:`mission_limits`.

    start: the vehicle's position on the ground in mission coordinates (default: under the
    origin, (0, 0, -takeoff_height_m)); start_yaw: its yaw in the mission frame (rad; 0 with
    ``heading: keep``). The landing goes straight down from the last mission point to the
    ground (z = -takeoff_height_m). dt: sampling step of the check (default the mission's dt_s).

    window_planner(mission, windows) -> Plan plans the mission windows (``mission_windows``) into
    segments ``mission[k]`` on the windows' clock; default: ``plan_min_jerk`` for ``min_jerk``,
    :func:`plan_dynamics_aware_windows` (every window solved now, offline) for
    ``dynamics_aware``. Raises ``PlanError`` (subclasses :class:`PenaltyRefused` carry their
    exit code) if the windows cannot be planned. ``progress(line)``: a line per dynamics-aware
    window as it is solved. ``takeoff``: PX4's spool-up and take-off ramp, which the take-off
    segment waits out and climbs within (``planner.takeoff``; default PX4 v1.16's parameters); the
    take-off segment's ``note`` says how (hold, modelled lift-off and error).
    """
    h = mission.frame.takeoff_height_m
    start_p = np.array([0.0, 0.0, -h]) if start is None else np.asarray(start, float)
    if start_p.shape != (3,) or not np.all(np.isfinite(start_p)):
        raise PlanError(f"start must be a finite position (3,), got {start!r}")
    method = mission.trajectory.planner
    windows = mission_windows(mission)
    if window_planner is not None:
        mission_plan = window_planner(mission, windows)
        if not isinstance(mission_plan, Plan):
            raise PlanError(f"window_planner returned {type(mission_plan).__name__}, not a Plan")
    elif method == "min_jerk":
        mission_plan = plan_min_jerk(windows)
    elif method == "dynamics_aware":
        mission_plan = plan_dynamics_aware_windows(mission, windows, progress=progress)
    else:
        raise PlanError(f"{mission.source}: trajectory.planner {method!r} is not available in this build")
    limits = mission_limits(mission)
    kw = dict(
        max_speed_xy=limits.max_speed_xy,
        max_speed_up=limits.max_speed_up,
        max_speed_down=limits.max_speed_down,
        max_accel=limits.max_accel,
        max_yaw_rate=limits.max_yaw_rate,
        max_yaw_accel=limits.max_yaw_accel,
        margin=TAKEOFF_MARGIN,
        min_duration=MIN_TAKEOFF_S,
    )
    first = windows[0]
    last = windows[-1]
    p_first, yaw_first = np.asarray(first.p)[0], float(np.asarray(first.yaw)[0])
    p_last, yaw_last = np.asarray(last.p)[-1], float(np.asarray(last.yaw)[-1])
    land_p = np.array([p_last[0], p_last[1], -h])
    ramp = TakeoffRamp() if takeoff is None else takeoff
    lifted = start_p + np.array([0.0, 0.0, ramp.trigger_m])
    # The hold and climb that PX4's take-off handling follows best (planner.takeoff).
    try:
        climb = plan_climb(
            ramp, float(p_first[2] - start_p[2]), rest_to_rest_duration(lifted, p_first, start_yaw, yaw_first, **kw)
        )
    except ValueError as exc:  # the first point is not above the ground
        raise PlanError(f"{mission.source}: take-off: {exc}") from None
    land_s = rest_to_rest_duration(p_last, land_p, yaw_last, yaw_last, **kw)
    plan = with_takeoff_and_landing(
        mission_plan,
        start_p=start_p,
        start_yaw=start_yaw,
        takeoff_duration=climb.climb_s,
        land_p=land_p,
        land_duration=land_s,
        hover_before=mission.timing.hover_before_s,
        hover_after=mission.timing.hover_after_s,
        takeoff_hold=climb.hold_s,
        takeoff_lift=ramp.trigger_m,
        takeoff_note=climb.describe(),
    )
    report = check(plan, limits, dt=mission.trajectory.dt_s if dt is None else dt)
    if report.ok and not climb.lifts_off_in_time:
        # After the limits: a plan outside the fence says that first.
        raise PlanError(f"{mission.source}: take-off: {climb.late_reason(ramp)}")
    return plan, report


def require_feasible(mission: Mission, report: FeasibilityReport) -> None:
    """Raise :class:`InfeasiblePlan` (one-line reason naming segment, time, quantity, value and
    limit) unless the report is ok."""
    if not report.ok:
        raise InfeasiblePlan(report, mission.source)


def plan_for_vehicle(
    mission: Mission, px4_params: dict, start=None, start_yaw: float = 0.0, progress=None
) -> tuple[Plan, FeasibilityReport]:
    """The whole flight's Plan, refused (``MissionFailure``, exit 4) unless feasible for the
    mission's limits AND for the limits PX4 itself enforces (its parameters as read from the
    vehicle; none given: the mission's only), with the take-off shaped by the vehicle's own
    spool-up and take-off ramp parameters. Never clamped. A :class:`PenaltyRefused` keeps its
    own exit code: 3 for a checkpoint that does not fit the mission, 8 for a missing one, 4 for a
    penalty out of its domain."""
    takeoff = TakeoffRamp.from_px4_params(px4_params or {})
    try:
        plan, report = plan_mission(mission, start=start, start_yaw=start_yaw, progress=progress, takeoff=takeoff)
    except PlanError as exc:
        raise MissionFailure(ExitCode(getattr(exc, "exit_code", ExitCode.INFEASIBLE)), str(exc)) from None
    if not report.ok:
        raise MissionFailure(ExitCode.INFEASIBLE, f"plan infeasible: {report.first_violation()}")
    if plan.diagnostics.penalty_in_domain is False:
        raise MissionFailure(ExitCode.INFEASIBLE, "the learned penalty's input left its training domain")
    if px4_params:
        rep = check(plan, VehicleLimits.from_px4_params(px4_params), dt=mission.trajectory.dt_s)
        if not rep.ok:
            raise MissionFailure(
                ExitCode.INFEASIBLE, f"plan exceeds the vehicle's own limits (PX4 parameters): {rep.first_violation()}"
            )
    return plan, report
