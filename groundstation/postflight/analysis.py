"""Post-flight analysis: the TRUE tracking cost of the flown trajectory, from the log.

``analyze`` turns a loaded flight folder (groundstation.postflight.flight_log: flight.mcap is the
source of truth; a truncated file is recovered first, and the notes say so) into the figures below,
an ``Analysis``. ``groundstation analyze FLIGHT_FOLDER`` (groundstation.postflight.report) writes
them as ``report.md``, ``analysis.json`` and PNG plots (groundstation.postflight.plots) into the folder.

Per replanning window mission[k] (plan times t0 .. t1 = t0 + N dt) and over all of them:

* Clocks: odometry and ATTITUDE_TARGET carry the vehicle's timestamps; groundstation.postflight.timealign
  maps them to the ground station's clock from the logged TIMESYNC round trips (min-RTT filter), so
  the reference sent at ground time t is compared with where the vehicle was at that same instant.
  Without TIMESYNC the log cannot be aligned: the report says so in its first lines and the
  figures are computed on receive times (which include the link latency), flagged
  ``time_alignment.aligned = false``; nothing is substituted silently.
* Reference grid: the setpoints' plan time t_plan and send time t are related by
  t = t_plan + (t_plan0 - t_start) once OFFBOARD is accepted (the streamer evaluates the plan at
  its send time), so the window's 100 Hz grid t_plan = t0 + n dt (n = 0..N) has known ground
  times. r_n is interpolated linearly (yaw unwrapped) between the sent setpoints (10 ms apart: the
  interpolation error of a smooth reference is below 0.1 mm); odometry p (cubic Hermite with its
  velocity) and yaw (unwrapped, linear) are interpolated to the same ground times.
* E = sum_{n=0}^{N} |p_n - p_ref,n|^2 + wrap(psi_n - psi_ref,n)^2 (planner.cost), position in ENU.
* U = sum_{n=0}^{N-1} (u_n - u_hover)^T D (u_n - u_hover) from ATTITUDE_TARGET (thrust and body
  rates), where the vehicle sends it. PX4's thrust is normalised to [0, 1]; it is converted to the
  mass-normalised collective thrust of the model with the hover thrust, c = g thr / MPC_THR_HOVER
  (the same mapping as planner.px4_cascade: a linear thrust curve with PX4's hover thrust, read
  from the vehicle's PARAM_VALUE in the log, PX4's default 0.5 if it was never read), g the
  vehicle's gravity; body rates FRD -> FLU. ATTITUDE_TARGET comes at a few Hz to tens of Hz, not
  100: U is estimated as N times the mean of (u - u_hover)^T D (u - u_hover) over the samples in
  the window (an unbiased estimate of the time average; the report gives the sample count). No
  ATTITUDE_TARGET: U is not reported and g is rho E only, said so.
* g = rho E + U for the mission's rho and D (planner.cost.CostWeights, or the checkpoint's D).
* What the learned penalty predicted for the window, g_hat(x_0, r_{0:N}, rho) with x_0 from the
  odometry at the window start, when checkpoint.json names a loadable checkpoint that fits.
* What the planner's model predicts: a closed-loop rollout (planner.rollout) of the same reference
  from the same logged x_0 with the mission's vehicle and policy (``--no-rollout`` skips it).
  x_0 = (p, v, R, c, w) at the window start: p, v, w interpolated and R slerped between odometry
  samples; the actual (lagged) thrust c, which no message carries, is the ATTITUDE_TARGET command
  history passed through the vehicle's thrust lag tau_thrust. The controller's own state (PX4's
  integrators) is not observable: the rollout starts it from zero, as planner.rollout does.
* The counterfactual (issue 14: what the method buys): the same model's rollout, from the same x_0,
  of minimum jerk through the window's own waypoints at rest at its ends (what a ``min_jerk``
  mission flies there, planner.plan.plan_min_jerk), in mission coordinates (the closed loops are
  invariant to the frame's shift and heading: tests/test_emulation_symmetry.py): min_jerk_rollout_g
  beside rollout_g, and overall their ratio model_gain = rollout_g / min_jerk_rollout_g (< 1: the
  flown reference is predicted to track better than minimum jerk would have). For a minimum-jerk
  flight the two are the same reference. A window that left rest (a replanned window anchored to
  the one before) is compared with minimum jerk from rest through the same waypoints: that is
  what the minimum-jerk planner would have flown, not the same boundary conditions.
* RMS and maximum position and yaw errors; lag = the time shift of the odometry that best matches
  the reference (positive: the vehicle lags); saturation time: thrust at MPC_THR_MIN/MAX and tilt
  at MPC_TILTMAX_AIR (within margins); setpoint timing at the sender: period deviation p50 / p99
  / max, gaps (> 1.5 periods) and skipped deadlines.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from groundstation import wire
from groundstation.postflight import flight_log, ground_truth, timealign


@dataclass(frozen=True)
class AnalysisOptions:
    """rollout: also roll the planner's model out on each window; lag_max_s: largest lag searched
    (both signs up to lag_min_s); tilt_margin_deg / thrust_margin: how close to a limit counts as
    at it; max_interp_gap_s: odometry gaps longer than this inside a window make it unusable."""

    rollout: bool = True
    penalty: bool = True
    lag_max_s: float = 1.0
    lag_min_s: float = -0.2
    tilt_margin_deg: float = 1.0
    thrust_margin: float = 0.01
    max_interp_gap_s: float = 0.25


@dataclass(frozen=True)
class WindowResult:
    """Figures of one replanning window (units: m^2 + rad^2 for E, SI for the rest)."""

    name: str
    t_plan0: float
    t_plan1: float
    t_ground0: float
    N: int
    usable: bool
    reason: str = ""
    E: float | None = None
    E_position: float | None = None
    E_yaw: float | None = None
    U: float | None = None
    U_samples: int = 0
    g: float | None = None
    g_is_rho_E_only: bool = False
    rms_position_m: float | None = None
    max_position_m: float | None = None
    rms_yaw_rad: float | None = None
    max_yaw_rad: float | None = None
    lag_s: float | None = None
    setpoint_gaps: int = 0
    setpoint_longest_gap_ms: float | None = None
    thrust_saturated_s: float | None = None
    tilt_saturated_s: float | None = None
    g_hat: float | None = None
    g_hat_in_domain: bool | None = None
    rollout_E: float | None = None
    rollout_U: float | None = None
    rollout_g: float | None = None
    min_jerk_rollout_g: float | None = None
    # the same E and g with the vehicle's true position (and heading) in place of its estimate,
    # where the folder has the ground truth (ground_truth.load_truth)
    E_truth: float | None = None
    g_truth: float | None = None


@dataclass(frozen=True)
class WindowSample:
    """The arrays of one usable window, local ENU frame: x0 (dict of QuadState fields, numpy),
    ref r_{0:N} (N+1, 14), p (N+1, 3) the flown positions on the same grid, E and U (None
    without ATTITUDE_TARGET). groundstation.research.flight_data turns them into training samples."""

    name: str
    x0: dict
    ref: np.ndarray
    p: np.ndarray
    E: float
    U: float | None
    E_truth: float | None = None


@dataclass(frozen=True)
class Analysis:
    """Everything analysis.json holds (``to_dict``) plus the series the plots need."""

    folder: str
    mission: str
    policy: str
    vehicle: str
    rho: float
    D: tuple[float, ...]
    exit_status: int | None
    exit_reason: str
    notes: tuple[str, ...]
    time_alignment: dict
    thrust_model: dict
    windows: tuple[WindowResult, ...]
    overall: dict
    flight: dict
    setpoint_timing: dict
    saturation: dict
    penalty: dict
    rollout: dict
    phases: tuple[tuple[str, float, float], ...]
    truth: dict = field(default_factory=dict)
    series: dict = field(repr=False, compare=False, default_factory=dict)
    samples: tuple = field(repr=False, compare=False, default=())

    def to_dict(self) -> dict:
        d = {
            k: getattr(self, k)
            for k in (
                "folder",
                "mission",
                "policy",
                "vehicle",
                "rho",
                "D",
                "exit_status",
                "exit_reason",
                "notes",
                "time_alignment",
                "thrust_model",
                "overall",
                "flight",
                "setpoint_timing",
                "saturation",
                "penalty",
                "rollout",
                "truth",
            )
        }
        d["D"] = list(self.D)
        d["notes"] = list(self.notes)
        d["phases"] = [{"phase": p, "t0": a, "t1": b} for p, a, b in self.phases]
        d["windows"] = [dataclasses.asdict(w) for w in self.windows]
        return d


# --------------------------------------------------------------------------------------------
# The inputs of a window: the log's arrays on one clock, the mission's cost and the vehicle's model
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SentReference:
    """The setpoints sent while the plan ran: plan times t_plan (s, strictly increasing) and
    r (n, 14) local ENU, with the plan clock t_ground = t_plan + offset (None: it never ran)."""

    offset: float | None
    t_plan: np.ndarray
    r: np.ndarray


@dataclass(frozen=True, eq=False)
class AlignedOdometry:
    """Odometry on the ground station's flight-time clock (TIMESYNC-aligned vehicle stamps, else
    receive times), t strictly increasing: p, v (n, 3) and yaw (n,) ENU, q (n, 4) ENU-from-FLU
    (w, x, y, z), w (n, 3) body rates FLU."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    yaw: np.ndarray
    q: np.ndarray
    w: np.ndarray


@dataclass(frozen=True, eq=False)
class AlignedCommands:
    """ATTITUDE_TARGET on the same clock: t (n,), thrust (n,) PX4-normalised [0, 1], rates (n, 3)
    body-rate command FLU [rad/s]."""

    t: np.ndarray
    thrust: np.ndarray
    rates: np.ndarray

    @property
    def n(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True, eq=False)
class WindowCost:
    """g = rho E + U over a window of N steps of dt [s], U with the input weights D (diagonal, 4)."""

    N: int
    dt: float
    rho: float
    D: np.ndarray


@dataclass(frozen=True)
class ThrustModel:
    """PX4's normalised thrust to the model's collective thrust, c = g0 thrust / hover (m/s^2), the
    first-order thrust lag tau_thrust [s], and the limits that count as saturation: MPC_THR_MIN /
    MPC_THR_MAX (normalised) and MPC_TILTMAX_AIR as tilt_max [rad]."""

    g0: float
    hover: float
    tau_thrust: float
    thr_min: float
    thr_max: float
    tilt_max: float


@dataclass(frozen=True)
class Prediction:
    """What predicts g_hat for a window: the learned penalty (None: not evaluated) and the mission
    frame that takes x_0 and r_{0:N} to the planner's coordinates."""

    penalty: object | None
    frame: flight_log.MissionFrameLog | None


@dataclass(frozen=True, eq=False)
class WindowInputs:
    """Everything a window's figures are computed from, shared by every window of the flight."""

    cost: WindowCost
    reference: SentReference
    odometry: AlignedOdometry
    commands: AlignedCommands
    thrust: ThrustModel
    prediction: Prediction
    options: AnalysisOptions


@dataclass(frozen=True, eq=False)
class WindowArrays:
    """The arrays of one usable window for the sample, the rollout and the overall figures: x_0,
    r_{0:N} (N+1, 14), the flown p (N+1, 3) on the grid, and the errors e (N+1, 3), e_yaw (N+1,)."""

    x0: dict
    ref: np.ndarray
    p: np.ndarray
    e_pos: np.ndarray
    e_yaw: np.ndarray
    tg: np.ndarray  # (N+1,) the grid's ground times


# --------------------------------------------------------------------------------------------
# Small pure helpers
# --------------------------------------------------------------------------------------------


def interp_reference(t_plan_sp: np.ndarray, r_sp: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Setpoints (t_plan increasing, r (n, 14)) at plan times t: linear per channel, yaw unwrapped."""
    out = np.empty((len(t), 14))
    for k in range(14):
        y = np.unwrap(r_sp[:, k]) if k == 12 else r_sp[:, k]
        out[:, k] = np.interp(t, t_plan_sp, y)
    return out


def hermite(t_k: np.ndarray, y: np.ndarray, dy: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of samples y (n, d) with derivatives dy (n, d) at times t_k
    (strictly increasing) to times t (clamped to the end values outside [t_k[0], t_k[-1]])."""
    t = np.clip(np.asarray(t, dtype=float), t_k[0], t_k[-1])
    i = np.clip(np.searchsorted(t_k, t, side="right") - 1, 0, len(t_k) - 2)
    h = (t_k[i + 1] - t_k[i])[:, None]
    s = ((t - t_k[i])[:, None]) / h
    s2, s3 = s * s, s * s * s
    return (
        (2 * s3 - 3 * s2 + 1) * y[i]
        + (s3 - 2 * s2 + s) * h * dy[i]
        + (-2 * s3 + 3 * s2) * y[i + 1]
        + (s3 - s2) * h * dy[i + 1]
    )


def odometry_interpolant(t_od: np.ndarray, p: np.ndarray, v: np.ndarray, yaw: np.ndarray):
    """t -> (p (m, 3), yaw (m,)): cubic Hermite on (p, v) (linear where v is missing), yaw
    unwrapped and linear. t_od strictly increasing."""
    yaw_u = np.unwrap(yaw)
    hermite_ok = bool(np.all(np.isfinite(v))) and len(t_od) >= 2

    def at(t):
        t = np.asarray(t, dtype=float)
        if hermite_ok:
            pos = hermite(t_od, p, v, t)
        else:
            pos = np.stack([np.interp(t, t_od, p[:, k]) for k in range(3)], axis=1)
        return pos, np.interp(t, t_od, yaw_u)

    return at


def interp_odometry(t_od: np.ndarray, p: np.ndarray, v: np.ndarray, yaw: np.ndarray, t: np.ndarray):
    """(p (m, 3), yaw (m,)) at times t (see ``odometry_interpolant``)."""
    return odometry_interpolant(t_od, p, v, yaw)(t)


def tilt_of_quaternions(q: np.ndarray) -> np.ndarray:
    """Tilt angle [rad] of ENU-from-FLU quaternions (w, x, y, z): angle of body z from world z."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    n2 = w * w + x * x + y * y + z * z
    r22 = 1.0 - 2.0 * (x * x + y * y) / np.where(n2 > 0, n2, 1.0)
    return np.arccos(np.clip(r22, -1.0, 1.0))


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (groundstation.wire)."""
    return wire.quat_wxyz_to_matrix(q)


def percentiles_ms(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not len(x):
        return {"p50_ms": None, "p99_ms": None, "max_ms": None, "n": 0}
    return {
        "p50_ms": float(np.percentile(x, 50) * 1e3),
        "p99_ms": float(np.percentile(x, 99) * 1e3),
        "max_ms": float(np.max(x) * 1e3),
        "n": int(len(x)),
    }


def setpoint_timing(t: np.ndarray, lateness: np.ndarray, rate_hz: float) -> dict:
    """Sender-side timing of the setpoint stream: period deviation |dt - 1/rate| p50/p99/max,
    gaps (periods > 1.5 nominal), skipped deadlines (deadline index jumps, from send time minus
    lateness), lateness p50/p99/max."""
    nominal = 1.0 / rate_hz
    out = {"count": int(len(t)), "rate_hz_nominal": rate_hz}
    if len(t) < 2:
        return out | {
            "period_deviation": percentiles_ms(np.array([])),
            "gaps": 0,
            "longest_gap_ms": None,
            "skipped": 0,
            "lateness": percentiles_ms(np.array([])),
        }
    period = np.diff(t)
    dev = np.abs(period - nominal)
    gaps = period > 1.5 * nominal
    late = np.where(np.isfinite(lateness), lateness, 0.0)
    deadline = t - late
    k = np.round((deadline - deadline[0]) / nominal).astype(np.int64)
    skipped = int(np.sum(np.maximum(np.diff(k) - 1, 0)))
    return out | {
        "rate_hz_measured": float((len(t) - 1) / (t[-1] - t[0])) if t[-1] > t[0] else None,
        "period_deviation": percentiles_ms(dev),
        "gaps": int(gaps.sum()),
        "longest_gap_ms": float(period.max() * 1e3),
        "skipped": skipped,
        "lateness": percentiles_ms(lateness),
    }


def best_lag(
    t: np.ndarray,
    p_ref: np.ndarray,
    t_od: np.ndarray,
    p_od: np.ndarray,
    v_od: np.ndarray,
    yaw_od: np.ndarray,
    lag_min: float,
    lag_max: float,
    step: float = 0.01,
) -> float | None:
    """The shift tau in [lag_min, lag_max] minimising sum |p(t + tau) - p_ref(t)|^2 (odometry
    covering every shifted time), refined by a parabola through the best three; None if no shift
    is covered."""
    taus = np.arange(lag_min, lag_max + 1e-9, step)
    cost = np.full(len(taus), np.inf)
    at = odometry_interpolant(t_od, p_od, v_od, yaw_od)
    for i, tau in enumerate(taus):
        ts = t + tau
        if ts[0] < t_od[0] or ts[-1] > t_od[-1]:
            continue
        p, _ = at(ts)
        cost[i] = float(np.sum((p - p_ref) ** 2))
    if not np.isfinite(cost).any():
        return None
    i = int(np.argmin(cost))
    if 0 < i < len(taus) - 1 and np.all(np.isfinite(cost[i - 1 : i + 2])):
        c0, c1, c2 = cost[i - 1 : i + 2]
        den = c0 - 2 * c1 + c2
        if den > 0:
            return float(taus[i] + 0.5 * step * (c0 - c2) / den)
    return float(taus[i])


# --------------------------------------------------------------------------------------------
# Mission-derived objects
# --------------------------------------------------------------------------------------------


def mission_cost_weights(mission, checkpoint_meta=None):
    """D of the mission: the checkpoint's when there is one, else planner.cost's default."""
    from planner.cost import CostWeights

    if checkpoint_meta is not None:
        return CostWeights(D=tuple(checkpoint_meta.D))
    return CostWeights()


def system_and_policy(mission, params: dict):
    """(system, policy, vehicle params) the mission assumes: its preset with overrides, and the
    PX4 cascade with the vehicle's logged PX4 parameters (defaults for the rest) or SE(3)."""
    from groundstation.flight.planning import vehicle_params
    from planner.params import PX4CascadeParams
    from planner.policies import make_policy
    from planner.quadrotor import Quadrotor

    q = vehicle_params(mission)
    px4 = PX4CascadeParams.from_mapping({k: float(v) for k, v in params.items() if k in PX4CascadeParams.names()})
    return Quadrotor(q), make_policy(mission.vehicle.policy, q, px4=px4, dt=mission.trajectory.dt_s), q


def to_mission_frame(frame: flight_log.MissionFrameLog | None, p: np.ndarray) -> np.ndarray:
    """Local ENU positions (..., 3) -> mission coordinates (identity without a frame)."""
    if frame is None:
        return p
    c, s = math.cos(frame.heading), math.sin(frame.heading)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (np.asarray(p, float) - np.asarray(frame.origin)) @ Rz


def phases_from(log: flight_log.FlightLog, t_end: float) -> tuple[tuple[str, float, float], ...]:
    """(phase, t0, t1) for take-off, mission and landing (landing = LAND + AUTO.LAND), from the
    mission's transitions."""
    marks = []
    for t, _, to in log.transitions():
        if to == "takeoff":
            marks.append(("takeoff", t))
        elif to == "mission":
            marks.append(("mission", t))
        elif to in ("land", "landing", "abort_land", "abort_hold"):
            marks.append(("land", t))
        elif to in ("done", "failed", "ended_by_pilot"):
            marks.append(("end", t))
    out = []
    for i, (name, t) in enumerate(marks):
        if name == "end":
            continue
        if out and out[-1][0] == name:
            continue  # mission[k] -> mission[k+1] stays one phase
        t1 = next((tt for nn, tt in marks[i + 1 :] if nn != name), t_end)
        out.append((name, float(t), float(t1)))
    return tuple(out)


# --------------------------------------------------------------------------------------------
# The analysis
# --------------------------------------------------------------------------------------------


def analyze(log: flight_log.FlightLog, options: AnalysisOptions = AnalysisOptions()) -> Analysis:
    """Compute every figure of the module docstring from a loaded flight log."""
    m = log.mission
    notes = list(log.notes)
    N = m.trajectory.window_steps
    dt = m.trajectory.dt_s
    rho = float(m.penalty.rho)
    od, sp, at = log.odometry, log.setpoints, log.attitude_target

    # ---- clocks ---------------------------------------------------------------------------
    try:
        clock = timealign.estimate(log.round_trips, log.one_way)
        t0 = float(log.metadata.get("t0_monotonic", "nan"))
        ta = {
            "aligned": True,
            "method": "TIMESYNC (min-RTT filter)",
            **clock.to_dict(),
            "offset_is": "vehicle time minus flight time (ground monotonic time minus t0_monotonic)",
            "offset_vs_monotonic_s": clock.theta0 - t0,
            "summary": timealign.describe(clock),
        }
    except timealign.AlignmentError as exc:
        clock = None
        ta = {"aligned": False, "method": "receive time (NOT aligned: includes the link latency)", "reason": str(exc)}
        notes.insert(
            0,
            f"CLOCKS NOT ALIGNED: {exc}. Odometry and ATTITUDE_TARGET are placed at "
            f"their ground-station receive times, so every error below includes the "
            f"link latency.",
        )
    t_od = od.t_rx.copy()
    if clock is not None:
        has = np.isfinite(od.t_vehicle)
        t_od[has] = clock.to_ground(od.t_vehicle[has])
        if not has.all():
            notes.append(f"{int((~has).sum())} odometry samples without a vehicle timestamp: placed at receive time")
        age = od.t_rx[has] - t_od[has]
        ta["odometry_transport"] = percentiles_ms(age)
    t_at = at.t_rx.copy()
    if clock is not None and at.n:
        has = np.isfinite(at.t_vehicle)
        t_at[has] = clock.to_ground(at.t_vehicle[has])
    order = np.argsort(t_od, kind="stable")
    keep = order[np.r_[True, np.diff(t_od[order]) > 1e-9]] if len(order) else order
    t_od, p_od, v_od, yaw_od = t_od[keep], od.p[keep], od.v[keep], od.yaw[keep]
    q_od, w_od = od.q[keep], od.w[keep]

    odo = AlignedOdometry(t=t_od, p=p_od, v=v_od, yaw=yaw_od, q=q_od, w=w_od)
    cmd = AlignedCommands(t=t_at, thrust=at.thrust, rates=at.rates)
    sent = sent_reference(sp)
    plan_offset = sent.offset

    # ---- vehicle, policy, thrust model ------------------------------------------------------
    system, policy, qp = system_and_policy(m, log.params)
    g0 = float(qp.gravity)
    hover = log.params.get("MPC_THR_HOVER")
    tm = {"mapping": "c = g * thrust / MPC_THR_HOVER (linear thrust curve, PX4's hover thrust)", "gravity_m_s2": g0}
    if hover is None:
        from planner.params import PX4CascadeParams

        hover = PX4CascadeParams().MPC_THR_HOVER
        tm["MPC_THR_HOVER"] = hover
        tm["MPC_THR_HOVER_source"] = "PX4 v1.16 default (the vehicle's value is not in the log)"
        notes.append(f"MPC_THR_HOVER not in the log: PX4's default {hover} used for the thrust conversion")
    else:
        tm["MPC_THR_HOVER"] = float(hover)
        tm["MPC_THR_HOVER_source"] = "PARAM_VALUE from the vehicle (logged)"
    hover = float(hover)
    thr_min = float(log.params.get("MPC_THR_MIN", 0.12))
    thr_max = float(log.params.get("MPC_THR_MAX", 1.0))
    tilt_max = math.radians(float(log.params.get("MPC_TILTMAX_AIR", 45.0)))
    tm["ATTITUDE_TARGET_samples"] = at.n

    # ---- penalty checkpoint ----------------------------------------------------------------
    pen, pen_info = (None, {"available": False, "reason": "disabled (--no-penalty)"})
    if options.penalty:
        pen, pen_info = load_checkpoint(log, system, policy, qp, rho, N, dt)
        if pen is None and log.checkpoint is not None:
            notes.append(f"learned penalty not evaluated: {pen_info['reason']}")
    weights = mission_cost_weights(m, pen.meta if pen is not None else None)
    D = np.asarray(weights.D, float)
    thrust = ThrustModel(
        g0=g0, hover=hover, tau_thrust=float(qp.tau_thrust), thr_min=thr_min, thr_max=thr_max, tilt_max=tilt_max
    )
    inputs = WindowInputs(
        cost=WindowCost(N=N, dt=dt, rho=rho, D=D),
        reference=sent,
        odometry=odo,
        commands=cmd,
        thrust=thrust,
        prediction=Prediction(penalty=pen, frame=log.frame),
        options=options,
    )

    # ---- phases -----------------------------------------------------------------------------
    t_end = float(max(sp.t[-1] if len(sp.t) else 0.0, t_od[-1] if len(t_od) else 0.0))
    phases = phases_from(log, t_end)
    flying = [(a, b) for name, a, b in phases]
    t_fly0 = min((a for a, _ in flying), default=None)
    t_fly1 = max((b for _, b in flying), default=None)

    # The estimate's resets change what the odometry means: each one, as the safety monitor judged it.
    for e in log.events:
        if e.kind == "estimator_reset":
            notes.append(f"t = {e.t:.2f} s: {e.message}")

    # ---- windows ----------------------------------------------------------------------------
    if not log.windows:
        notes.append("no replanning windows in the log (the mission planned none?)")
    if plan_offset is None:
        notes.append("the plan clock never ran (OFFBOARD never accepted?): no window can be analysed")
    results = []
    usable_arrays: list[tuple[int, WindowArrays, flight_log.Window]] = []  # (index in results, ...)
    for w in log.windows:
        res, arrays = _window(w, inputs)
        results.append(res)
        if arrays is not None:
            usable_arrays.append((len(results) - 1, arrays, w))
    all_e = [arr.e_pos for _, arr, _ in usable_arrays]
    all_y = [arr.e_yaw for _, arr, _ in usable_arrays]

    rollout_info = {"enabled": options.rollout, "policy": m.vehicle.policy, "vehicle": qp.name}
    if options.rollout and usable_arrays:
        results, rollout_info = _rollouts(
            results, usable_arrays, system, policy, weights, rho, rollout_info, log.frame, dt
        )
    elif options.rollout:
        rollout_info["reason"] = "no usable window"

    usable = [r for r in results if r.usable]
    overall = {"windows": len(results), "usable_windows": len(usable)}
    if usable:
        E = sum(r.E for r in usable)
        has_u = all(r.U is not None for r in usable)
        U = sum(r.U for r in usable) if has_u else None
        e = np.concatenate(all_e)
        y = np.concatenate(all_y)
        overall.update(
            {
                "E": E,
                "E_position": sum(r.E_position for r in usable),
                "E_yaw": sum(r.E_yaw for r in usable),
                "U": U,
                "g": rho * E + (U if U is not None else 0.0),
                "g_is_rho_E_only": not has_u,
                "rms_position_m": float(np.sqrt(np.mean(np.sum(e**2, axis=1)))),
                "max_position_m": float(np.max(np.linalg.norm(e, axis=1))),
                "rms_yaw_rad": float(np.sqrt(np.mean(y**2))),
                "max_yaw_rad": float(np.max(np.abs(y))),
                "lag_s": _overall_lag(usable, sent, odo, dt, options),
            }
        )
        if all(r.g_hat is not None for r in usable):
            overall["g_hat"] = sum(r.g_hat for r in usable)
        if all(r.rollout_g is not None for r in usable):
            overall["rollout_E"] = sum(r.rollout_E for r in usable)
            overall["rollout_U"] = sum(r.rollout_U for r in usable)
            overall["rollout_g"] = sum(r.rollout_g for r in usable)
        if all(r.min_jerk_rollout_g is not None for r in usable):
            overall["min_jerk_rollout_g"] = sum(r.min_jerk_rollout_g for r in usable)
            if overall.get("rollout_g") is not None and overall["min_jerk_rollout_g"] > 0:
                overall["model_gain"] = overall["rollout_g"] / overall["min_jerk_rollout_g"]
        if not has_u:
            notes.append(
                "the vehicle sent no ATTITUDE_TARGET in (some) windows: U is not known there; g is rho * E only"
            )

    # ---- whole flight (odometry-time errors against the reference as sent) -------------------
    flight, series = _flight_series(sp, odo, log.frame, t_fly0, t_fly1, phases)
    # ---- the ground truth, where the folder has it (PX4's ULog with SIH's, or sim_link's) ------
    truth_track, why = ground_truth.load_truth(log.folder)
    if truth_track is not None and clock is not None and len(t_od):
        truth = {
            "available": True,
            **ground_truth.compare(truth_track, clock.to_ground, t_od, p_od, sp.t, sp.r[:, 0:3], t_fly0, t_fly1),
        }
        results, truth_overall = _truth_costs(results, usable_arrays, truth_track, clock.to_ground, rho)
        overall.update(truth_overall)
    else:
        truth = {"available": False, "reason": why if truth_track is None else "clocks not aligned"}
    series.update(phases=phases, windows=[(r.name, r.t_ground0, r.t_ground0 + r.N * dt) for r in results])

    # ---- saturation over the flight ---------------------------------------------------------
    sat = {
        "MPC_THR_MIN": thr_min,
        "MPC_THR_MAX": thr_max,
        "MPC_TILTMAX_AIR_deg": math.degrees(tilt_max),
        "thrust_margin": options.thrust_margin,
        "tilt_margin_deg": options.tilt_margin_deg,
    }
    if t_fly0 is not None:
        sat.update(_saturation(cmd, odo, t_fly0, t_fly1, thrust, options))
        # The in-flight thrust level, as a check on the hover-thrust conversion.
        sel = (t_at >= t_fly0) & (t_at <= t_fly1) & np.isfinite(at.thrust) & (at.thrust > 0)
        if sel.any():
            med = float(np.median(at.thrust[sel]))
            tm["in_flight_median_thrust"] = med
            if abs(med / hover - 1.0) > 0.1:
                notes.append(
                    f"in-flight median thrust {med:.3f} differs from MPC_THR_HOVER {hover:.3f} by "
                    f"more than 10 %: the thrust conversion (and U) may be off"
                )
    else:
        sat["reason"] = "the vehicle never flew under the plan"

    timing = setpoint_timing(sp.t, sp.lateness, float(m.stream.rate_hz))
    if plan_offset is not None:
        tsel = sp.t >= (t_fly0 if t_fly0 is not None else -np.inf)
        timing["in_flight"] = setpoint_timing(sp.t[tsel], sp.lateness[tsel], float(m.stream.rate_hz))

    summ = log.summary or {}
    series.update(
        t_od=t_od,
        p_od_m=to_mission_frame(log.frame, p_od),
        yaw_od=yaw_od,
        t_sp=sp.t,
        p_sp_m=to_mission_frame(log.frame, sp.r[:, 0:3]) if len(sp.t) else np.zeros((0, 3)),
        yaw_sp=sp.r[:, 12] if len(sp.t) else np.zeros(0),
        frame_known=log.frame is not None,
    )
    return Analysis(
        folder=str(log.folder),
        mission=m.name,
        policy=m.vehicle.policy,
        vehicle=qp.name,
        rho=rho,
        D=tuple(float(x) for x in D),
        exit_status=summ.get("exit_status"),
        exit_reason=str(summ.get("reason", "")),
        notes=tuple(notes),
        time_alignment=ta,
        thrust_model=tm,
        windows=tuple(results),
        overall=overall,
        flight=flight,
        setpoint_timing=timing,
        saturation=sat,
        penalty=pen_info,
        rollout=rollout_info,
        phases=phases,
        truth=truth,
        series=series,
        samples=tuple(
            WindowSample(w.name, arr.x0, arr.ref, arr.p, results[i].E, results[i].U, results[i].E_truth)
            for i, arr, w in usable_arrays
        ),
    )


def sent_reference(sp: flight_log.Setpoints) -> SentReference:
    """The setpoints sent under the plan and the plan clock: t_ground = t_plan + offset once the plan
    runs (the median over the setpoints whose t_plan advances; the last hold setpoint before them
    is the plan's start too). Repeated plan times are dropped."""
    plan_offset = None
    run = np.zeros(len(sp.t), bool)
    if len(sp.t) >= 2:
        run = np.r_[False, np.diff(sp.t_plan) > 0]
        if run.any():
            plan_offset = float(np.median(sp.t[run] - sp.t_plan[run]))
            first = int(np.argmax(run))
            run[max(0, first - 1)] = True  # the last hold setpoint is the plan's start too
    ts_plan = sp.t_plan[run]
    r_run = sp.r[run]
    if len(ts_plan):
        u_idx = np.r_[True, np.diff(ts_plan) > 1e-9]
        ts_plan, r_run = ts_plan[u_idx], r_run[u_idx]
    return SentReference(offset=plan_offset, t_plan=ts_plan, r=r_run)


def _truth_costs(results, usable_arrays, truth_track, to_ground, rho: float):
    """Each usable window's E and g with the true position (and heading, where the truth has it;
    else the estimate's heading error) on the window's grid, and their sums: (results, overall
    figures or {} when the truth covers no window). U is the vehicle's commands either way."""
    tg_truth = np.asarray(to_ground(truth_track.t), float)
    order = np.argsort(tg_truth, kind="stable")
    tg_truth, p_truth = tg_truth[order], truth_track.p[order]
    yaw_truth = None if truth_track.yaw is None else np.unwrap(truth_track.yaw[order])
    out = list(results)
    E_sum = g_sum = 0.0
    n = 0
    for i, arr, _ in usable_arrays:
        if arr.tg[0] < tg_truth[0] or arr.tg[-1] > tg_truth[-1]:
            continue
        p = np.stack([np.interp(arr.tg, tg_truth, p_truth[:, k]) for k in range(3)], axis=1)
        E_pos = float(np.sum((p - arr.ref[:, 0:3]) ** 2))
        if yaw_truth is not None:
            E_yaw = float(np.sum(wire.wrap_pi(np.interp(arr.tg, tg_truth, yaw_truth) - arr.ref[:, 12]) ** 2))
        else:
            E_yaw = float(np.sum(arr.e_yaw**2))
        r = out[i]
        E_t = E_pos + E_yaw
        g_t = rho * E_t + (r.U if r.U is not None else 0.0)
        out[i] = dataclasses.replace(r, E_truth=E_t, g_truth=g_t)
        E_sum += E_t
        g_sum += g_t
        n += 1
    if not n:
        return out, {}
    return out, {"E_truth": E_sum, "g_truth": g_sum, "truth_windows": n}


def _window(w: flight_log.Window, inp: WindowInputs) -> tuple[WindowResult, WindowArrays | None]:
    """The figures of window w (the module docstring), and its arrays when it is usable."""
    N, dt, rho, D = inp.cost.N, inp.cost.dt, inp.cost.rho, inp.cost.D
    plan_offset, ts_plan, r_run = inp.reference.offset, inp.reference.t_plan, inp.reference.r
    od, cmd, th, options = inp.odometry, inp.commands, inp.thrust, inp.options
    t_od = od.t
    n_win = int(round((w.t1 - w.t0) / dt))
    base = dict(
        name=w.name,
        t_plan0=w.t0,
        t_plan1=w.t1,
        N=N,
        t_ground0=(w.t0 + plan_offset) if plan_offset is not None else math.nan,
    )
    if n_win != N:
        return WindowResult(usable=False, reason=f"window spans {n_win} steps, the mission's N is {N}", **base), None
    if plan_offset is None or not len(ts_plan):
        return WindowResult(usable=False, reason="the plan clock never ran", **base), None
    tp = w.t0 + dt * np.arange(N + 1)
    if tp[0] < ts_plan[0] - 0.5 * dt or tp[-1] > ts_plan[-1] + 0.5 * dt:
        return WindowResult(
            usable=False,
            reason=f"setpoints cover plan time {ts_plan[0]:.2f}-{ts_plan[-1]:.2f} s only (the flight left the plan)",
            **base,
        ), None
    tg = tp + plan_offset
    if not len(t_od) or tg[0] < t_od[0] or tg[-1] > t_od[-1]:
        return WindowResult(usable=False, reason="odometry does not cover the window", **base), None
    inside = (t_od >= tg[0] - options.max_interp_gap_s) & (t_od <= tg[-1] + options.max_interp_gap_s)
    gaps = np.diff(t_od[inside])
    if len(gaps) and gaps.max() > options.max_interp_gap_s:
        return WindowResult(
            usable=False, reason=f"odometry gap of {gaps.max() * 1e3:.0f} ms in the window", **base
        ), None
    ref = interp_reference(ts_plan, r_run, tp)
    p, yaw = interp_odometry(t_od, od.p, od.v, od.yaw, tg)
    e = p - ref[:, 0:3]
    ey = wire.wrap_pi(yaw - ref[:, 12])
    E_pos = float(np.sum(e**2))
    E_yaw = float(np.sum(ey**2))
    E = E_pos + E_yaw

    # U from the ATTITUDE_TARGET samples nearest to the grid instants 0..N-1: ground times in
    # [t_0 - dt/2, t_N - dt/2) (a sample stamped in whole ms, mapped with a sub-ms clock error, still
    # lands on its own step).
    sel = (
        (cmd.t >= tg[0] - 0.5 * dt) & (cmd.t < tg[-1] - 0.5 * dt) & np.isfinite(cmd.thrust)
        if cmd.n
        else np.zeros(0, bool)
    )
    U = None
    n_u = int(sel.sum()) if cmd.n else 0
    if n_u:
        c = th.g0 * cmd.thrust[sel] / th.hover
        du = np.column_stack([c - th.g0, cmd.rates[sel]])
        U = float(N * np.mean(np.sum(D * du * du, axis=1)))
    g = rho * E + (U if U is not None else 0.0)

    # Saturation inside the window.
    thr_s = tilt_s = None
    if n_u:
        at_lim = (cmd.thrust[sel] >= th.thr_max - options.thrust_margin) | (
            cmd.thrust[sel] <= th.thr_min + options.thrust_margin
        )
        thr_s = float(at_lim.mean() * N * dt)
    osel = (t_od >= tg[0]) & (t_od <= tg[-1])
    if osel.any():
        tilt = tilt_of_quaternions(od.q[osel])
        tilt_s = float((tilt >= th.tilt_max - math.radians(options.tilt_margin_deg)).mean() * N * dt)

    lag = best_lag(tg, ref[:, 0:3], t_od, od.p, od.v, od.yaw, options.lag_min_s, options.lag_max_s)
    # Setpoints missing inside the window (a loaded ground station): the vehicle held a stale one.
    sp_in = ts_plan[(ts_plan >= tp[0] - dt) & (ts_plan <= tp[-1] + dt)]
    per = np.diff(sp_in)
    n_gaps = int(np.sum(per > 1.5 * dt)) if len(per) else 0
    longest = float(per.max() * 1e3) if len(per) else None

    # x_0 from the odometry at the window start (local ENU).
    x0 = _state_at(tg[0], od, cmd, th)
    g_hat = in_dom = None
    if inp.prediction.penalty is not None:
        g_hat, in_dom = _predict(inp.prediction.penalty, x0, ref, rho, inp.prediction.frame)
    res = WindowResult(
        usable=True,
        E=E,
        E_position=E_pos,
        E_yaw=E_yaw,
        U=U,
        U_samples=n_u,
        g=g,
        g_is_rho_E_only=U is None,
        rms_position_m=float(np.sqrt(np.mean(np.sum(e**2, axis=1)))),
        max_position_m=float(np.max(np.linalg.norm(e, axis=1))),
        rms_yaw_rad=float(np.sqrt(np.mean(ey**2))),
        max_yaw_rad=float(np.max(np.abs(ey))),
        lag_s=lag,
        setpoint_gaps=n_gaps,
        setpoint_longest_gap_ms=longest,
        thrust_saturated_s=thr_s,
        tilt_saturated_s=tilt_s,
        g_hat=g_hat,
        g_hat_in_domain=in_dom,
        **base,
    )
    return res, WindowArrays(x0=x0, ref=ref, p=p, e_pos=e, e_yaw=ey, tg=tg)


def _bracket(t_od: np.ndarray, t: float) -> tuple[int, int, float]:
    """(i, j, s): the odometry samples around t and the fraction s of the way from i to j."""
    j = int(np.clip(np.searchsorted(t_od, t), 1, len(t_od) - 1)) if len(t_od) > 1 else 0
    i = max(j - 1, 0)
    if j == i:
        return i, j, 0.0
    return i, j, float(np.clip((t - t_od[i]) / (t_od[j] - t_od[i]), 0.0, 1.0))


def _slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
    else:
        th = math.acos(d)
        q = (math.sin((1 - s) * th) * q0 + math.sin(s * th) * q1) / math.sin(th)
    return q / np.linalg.norm(q)


def lagged_thrust(
    t: float, t_at: np.ndarray, c_cmd: np.ndarray, tau: float, g0: float, history_s: float = 0.5
) -> float | None:
    """The actual collective thrust c at t (m/s^2, the lagged state of the model), from the commands
    reported before it: the first-order lag c' = (c_cmd - c) / tau of planner.quadrotor run over
    the last ``history_s`` of samples (zero-order hold between them), started at hover g. None
    when no command was reported in that span; the command itself when tau = 0."""
    sel = (t_at <= t) & (t_at >= t - history_s) & np.isfinite(c_cmd)
    if not sel.any():
        return None
    ts, cs = t_at[sel], c_cmd[sel]
    if tau <= 0.0:
        return float(cs[-1])
    c = float(cs[0]) if len(cs) == 1 else g0
    for k in range(len(ts)):
        t_next = ts[k + 1] if k + 1 < len(ts) else t
        c = cs[k] + (c - cs[k]) * math.exp(-(t_next - ts[k]) / tau)
    return float(c)


def _state_at(t: float, od: AlignedOdometry, cmd: AlignedCommands, th: ThrustModel) -> dict:
    """x_0 = (p, v, R, c, w) at ground time t, as numpy (local ENU): p cubic Hermite, v and the body
    rates w linear, R slerped between the odometry samples around t; c, which the log shows only
    as the command (ATTITUDE_TARGET), is the command history passed through the vehicle's thrust
    lag (``lagged_thrust``), hover g without ATTITUDE_TARGET."""
    p, _ = interp_odometry(od.t, od.p, od.v, od.yaw, np.array([t]))
    v = np.array([np.interp(t, od.t, od.v[:, k]) for k in range(3)])
    i, j, s = _bracket(od.t, t)
    R = quat_to_matrix(_slerp(od.q[i], od.q[j], s))
    wi, wj = od.w[i], od.w[j]
    w = (1 - s) * wi + s * wj if np.all(np.isfinite(wi)) and np.all(np.isfinite(wj)) else np.zeros(3)
    c = None
    if cmd.n:
        c = lagged_thrust(t, cmd.t, th.g0 * cmd.thrust / th.hover, th.tau_thrust, th.g0)
    return {"p": p[0], "v": v, "R": R, "c": float(th.g0 if c is None else c), "w": np.asarray(w, float)}


def quad_state(x0: dict):
    import jax.numpy as jnp

    from planner.quadrotor import QuadState

    return QuadState(
        p=jnp.asarray(x0["p"], jnp.float32),
        v=jnp.asarray(x0["v"], jnp.float32),
        R=jnp.asarray(x0["R"], jnp.float32),
        c=jnp.asarray(x0["c"], jnp.float32),
        w=jnp.asarray(x0["w"], jnp.float32),
    )


def mission_state_and_ref(frame, x0: dict, ref: np.ndarray) -> tuple[dict, np.ndarray]:
    """(x_0, r_{0:N}) from the local ENU frame to mission coordinates (the planner's frame)."""
    if frame is None:
        return x0, ref
    c, s = math.cos(frame.heading), math.sin(frame.heading)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    o = np.asarray(frame.origin)
    out = np.array(ref, dtype=float, copy=True)
    for k in range(4):
        out[:, 3 * k : 3 * k + 3] = ref[:, 3 * k : 3 * k + 3] @ Rz
    out[:, 0:3] -= o @ Rz
    out[:, 12] = ref[:, 12] - frame.heading
    x = {"p": (x0["p"] - o) @ Rz, "v": x0["v"] @ Rz, "R": Rz.T @ x0["R"], "c": x0["c"], "w": x0["w"]}
    return x, out


def _predict(pen, x0, ref, rho, frame):
    import jax.numpy as jnp

    xm, rm = mission_state_and_ref(frame, x0, ref)
    xs = quad_state(xm)
    r32 = jnp.asarray(rm, jnp.float32)
    g_hat = float(pen.g_hat(xs, r32, rho))
    try:
        dom = pen.domain_report(xs, r32)
        in_dom = bool(dom.in_domain)
    except Exception:
        in_dom = None
    return g_hat, in_dom


def load_checkpoint(log, system, policy, qp, rho, N, dt):
    """(LearnedPenalty or None, info) from the folder's checkpoint.json: a ``path`` (checkpoint stem
    or .json, relative to the folder or absolute), or ``shipped: true`` with system/policy/vehicle.
    Any failure is returned as the reason (it never stops the analysis)."""
    ck = log.checkpoint
    if ck is None:
        return None, {"available": False, "reason": "no checkpoint.json in the flight folder"}
    path = None
    for key in ("path", "checkpoint", "stem"):
        if isinstance(ck.get(key), str):
            path = Path(ck[key])
            break
    try:
        from groundstation.storage import penalty_io

        if path is None and ck.get("shipped"):
            path = penalty_io.shipped_path(
                ck.get("system", "quadrotor"), ck.get("policy", policy_name(policy)), ck.get("vehicle", qp.name)
            )
        if path is None:
            return None, {"available": False, "reason": "checkpoint.json names no checkpoint path (key 'path')"}
        if not path.is_absolute():
            cand = log.folder / path
            path = cand if penalty_io.checkpoint_paths(cand)[0].exists() else path
        pen = penalty_io.load_penalty(path, system="quadrotor", policy=policy, vehicle=qp, rho=rho, N=N, dt=dt)
    except Exception as exc:
        return None, {"available": False, "path": str(path) if path else None, "reason": f"{type(exc).__name__}: {exc}"}
    return pen, {
        "available": True,
        "path": str(path),
        "mode": pen.meta.mode,
        "policy": pen.meta.policy,
        "vehicle": pen.meta.vehicle,
    }


def policy_name(policy) -> str:
    return "px4_cascade" if type(policy).__name__ == "PX4CascadePolicy" else "se3"


def min_jerk_reference(waypoints: tuple, n_steps: int, dt: float) -> np.ndarray:
    """r_{0:N} (N+1, 14), mission coordinates, of minimum jerk at rest at both ends through a
    window's logged waypoints (dicts t, x, y, z, yaw [rad]), on the window's grid t_0 + n dt."""
    from planner.plan import plan_min_jerk
    from planner.polynomials import Waypoints

    t = np.array([float(w["t"]) for w in waypoints])
    p = np.array([[float(w["x"]), float(w["y"]), float(w["z"])] for w in waypoints])
    yaw = np.array([float(w["yaw"]) for w in waypoints])
    plan = plan_min_jerk(Waypoints(t=t, p=p, yaw=yaw))
    return plan.evaluate(t[0] + dt * np.arange(n_steps + 1))


def _rollouts(results, inputs, system, policy, weights, rho, info, frame, dt):
    """Model rollouts of the windows' references from their logged x_0 (one compiled rollout),
    and of the minimum-jerk counterfactual (module docstring) where the window has waypoints."""
    import jax.numpy as jnp

    from planner.rollout import rollout_jit

    def g_of(x0: dict, ref: np.ndarray) -> tuple[float, float]:
        ro = rollout_jit(system, policy, quad_state(x0), jnp.asarray(ref, jnp.float32), weights)
        return float(ro.E), float(ro.U)

    out = list(results)
    counterfactuals = 0
    for i, arr, w in inputs:
        x0, ref = arr.x0, arr.ref
        E, U = g_of(x0, ref)
        cf = None
        if len(w.waypoints) >= 2:
            xm, _ = mission_state_and_ref(frame, x0, ref)
            E_mj, U_mj = g_of(xm, min_jerk_reference(w.waypoints, ref.shape[0] - 1, dt))
            cf = rho * E_mj + U_mj
            counterfactuals += 1
        out[i] = dataclasses.replace(out[i], rollout_E=E, rollout_U=U, rollout_g=rho * E + U, min_jerk_rollout_g=cf)
    info = dict(
        info,
        windows=len(inputs),
        min_jerk_counterfactuals=counterfactuals,
        note="x_0 from the logged odometry at each window start; controller state (integrators) "
        "starts from zero as in planner.rollout; the counterfactual flies minimum jerk at rest at "
        "the window's ends through its waypoints from the same x_0",
    )
    return out, info


def _overall_lag(
    usable: list[WindowResult], sent: SentReference, od: AlignedOdometry, dt: float, options: AnalysisOptions
) -> float | None:
    """``best_lag`` over the span of the usable windows, on the dt grid of plan time."""
    t0 = min(r.t_plan0 for r in usable)
    t1 = max(r.t_plan1 for r in usable)
    tp = np.arange(t0, t1 + 0.5 * dt, dt)
    ref = interp_reference(sent.t_plan, sent.r, tp)
    return best_lag(tp + sent.offset, ref[:, 0:3], od.t, od.p, od.v, od.yaw, options.lag_min_s, options.lag_max_s)


def _saturation(
    cmd: AlignedCommands, od: AlignedOdometry, t0: float, t1: float, th: ThrustModel, options: AnalysisOptions
) -> dict:
    """Time [s] at the thrust and tilt limits over [t0, t1], as the fraction of samples at them."""
    dur = t1 - t0
    out = {"flight_s": dur}
    sel = (cmd.t >= t0) & (cmd.t <= t1) & np.isfinite(cmd.thrust) if cmd.n else np.zeros(0, bool)
    if cmd.n and sel.any():
        thr = cmd.thrust[sel]
        out["thrust_at_max_s"] = float((thr >= th.thr_max - options.thrust_margin).mean() * dur)
        out["thrust_at_min_s"] = float((thr <= th.thr_min + options.thrust_margin).mean() * dur)
        out["thrust_samples"] = int(sel.sum())
    else:
        out["thrust"] = "no ATTITUDE_TARGET in flight: thrust saturation unknown"
    osel = (od.t >= t0) & (od.t <= t1)
    if osel.any():
        tilt = tilt_of_quaternions(od.q[osel])
        out["tilt_at_limit_s"] = float((tilt >= th.tilt_max - math.radians(options.tilt_margin_deg)).mean() * dur)
        out["max_tilt_deg"] = float(np.degrees(tilt.max()))
    return out


def _flight_series(
    sp: flight_log.Setpoints,
    od: AlignedOdometry,
    frame: flight_log.MissionFrameLog | None,
    t0: float | None,
    t1: float | None,
    phases: tuple[tuple[str, float, float], ...] = (),
) -> tuple[dict, dict]:
    """Whole-flight error at the odometry samples against the reference as sent (linear in send
    time), and its summary over the flight under the plan (take-off to landing) and per phase
    (``by_phase``: take-off, mission, land; each its RMS and max position error)."""
    series = {}
    flight = {}
    t_od, p_od, yaw_od = od.t, od.p, od.yaw
    if len(sp.t) >= 2 and len(t_od):
        inside = (t_od >= sp.t[0]) & (t_od <= sp.t[-1])
        tt = t_od[inside]
        pr = np.stack([np.interp(tt, sp.t, sp.r[:, k]) for k in range(3)], axis=1)
        yr = np.interp(tt, sp.t, np.unwrap(sp.r[:, 12]))
        e = p_od[inside] - pr
        ey = wire.wrap_pi(yaw_od[inside] - yr)
        series.update(
            t_err=tt,
            e_norm=np.linalg.norm(e, axis=1),
            e_yaw=ey,
            e_mission=to_mission_frame(frame, p_od[inside]) - to_mission_frame(frame, pr),
        )
        if t0 is not None:
            f = (tt >= t0) & (tt <= t1)
            if f.any():
                flight = {
                    "t0": t0,
                    "t1": t1,
                    "samples": int(f.sum()),
                    "rms_position_m": float(np.sqrt(np.mean(np.sum(e[f] ** 2, axis=1)))),
                    "max_position_m": float(np.max(np.linalg.norm(e[f], axis=1))),
                    "rms_yaw_rad": float(np.sqrt(np.mean(ey[f] ** 2))),
                    "note": "odometry samples against the reference as sent (not the 100 Hz grid)",
                }
                by_phase = {}
                for name, a, b in phases:
                    ph = (tt >= a) & (tt <= b)
                    if ph.any() and name not in by_phase:
                        en = np.linalg.norm(e[ph], axis=1)
                        by_phase[name] = {
                            "samples": int(ph.sum()),
                            "rms_position_m": float(np.sqrt(np.mean(en**2))),
                            "max_position_m": float(en.max()),
                        }
                flight["by_phase"] = by_phase
    return flight, series
