"""PX4's take-off handling, as the planned take-off segment must respect it.

PX4 v1.16's multicopter position controller does not fly an OFFBOARD take-off as asked
(``mc_pos_control`` TakeoffHandling; ../shared/px4-facts.md). From arming it spools the motors up for
COM_SPOOLUP_TIME (t_s) at zero thrust. Then, once the setpoint *asks* for a take-off (in OFFBOARD: a
position setpoint above the estimate, or an upward velocity or acceleration setpoint), it ramps
the allowed climb rate

    v_lim(tau) = v_0 + (v_up - v_0) tau / T_r,    v_0 = -g / MPC_Z_VEL_P_ACC,

over MPC_TKO_RAMP_T (T_r) to v_up = MPC_Z_VEL_MAX_UP, with the thrust floor at zero until the ramp
is over. v_0 is chosen so that the ramp starts from zero thrust; the vertical velocity integrator
runs during the ramp, and while v_lim < 0 it winds down (the vehicle, on the ground, is asked to
descend). The vehicle leaves the ground only when P_v vz_sp + I (+ a_ff) turns positive, which
needs vz_sp well above zero: measured on PX4 SITL (SIH ground truth in the ULog), the vehicle left
the ground 3.0 s after arming for a reference that climbed from the start (the plan before this
module; the reference was then 1.2-1.4 m ahead, the flight's largest error), and 4.2 s after
arming for a reference that held 0.1 m up until the zero crossing of v_lim (2.35 s) and climbed
only then (vz_sp stayed 0.1 m/s, the integrator wound down to about -3 m/s^2).

So the take-off is planned against a model of that loop (:func:`simulate_takeoff`, PX4's vertical
position P, velocity PI with its anti-windup, thrust floor and limits, the ramp, and the ground) and
not against fixed delays: the reference holds ``trigger_m`` above the ground point (so that PX4's
ramp starts as soon as it has spooled up: a hold on the ground point itself would leave that to the
estimate's noise), then climbs along the minimum-jerk profile in the limits' shortest time;
:func:`plan_climb` picks the hold from the model (the shortest within KNEE_M of the best). On the
20 PX4 SITL flights of results/px4_sitl the modelled lift-off (3.48 and 3.38 s after arming for
the two missions) met SIH's truth (3.55 and 3.26 s, medians) and the take-off's largest error
fell from 1.2-1.5 m to 0.57-0.75 m.

The ground station starts the plan clock at the OFFBOARD switch, which comes some tenths of a
second after arming; PX4's spool-up counts from arming, so the runner starts the clock up to t_s
early (:meth:`TakeoffRamp.clock_lead_s`); the hold's setpoint is constant, so no setpoint jumps.

Pure: numbers in, numbers out (numpy; no I/O).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from planner.params import GRAVITY, PX4CascadeParams

__all__ = [
    "DISARM_MARGIN_S",
    "KNEE_M",
    "PX4_TAKEOFF_PARAMS",
    "ClimbPlan",
    "TakeoffRamp",
    "plan_climb",
    "simulate_takeoff",
]

#: The PX4 parameters :meth:`TakeoffRamp.from_px4_params` reads beyond the cascade's.
PX4_TAKEOFF_PARAMS = (
    "COM_DISARM_PRFLT",
    "COM_SPOOLUP_TIME",
    "MPC_TKO_RAMP_T",
    "MPC_Z_P",
    "MPC_Z_VEL_P_ACC",
    "MPC_Z_VEL_I_ACC",
    "MPC_Z_VEL_MAX_UP",
)

# The minimum-jerk rest-to-rest profile sigma(u) = 10 u^3 - 15 u^4 + 6 u^5 (planner.plan).
_SIGMA = (10.0, -15.0, 6.0)


@dataclass(frozen=True)
class TakeoffRamp:
    """PX4's spool-up and take-off ramp (defaults: PX4 v1.16's, as on SIH SITL).

    spoolup_s: COM_SPOOLUP_TIME (s) t_s; ramp_s: MPC_TKO_RAMP_T (s) T_r, 0 = no ramp;
    disarm_preflight_s: COM_DISARM_PRFLT (s; PX4 disarms a vehicle that has not taken off that
    long after arming, 0 = never); cascade:
    the vertical loop's gains and limits (MPC_Z_P, MPC_Z_VEL_P_ACC, MPC_Z_VEL_I_ACC,
    MPC_Z_VEL_MAX_UP/DN, MPC_THR_HOVER/MIN/MAX); trigger_m: how far above the ground point the
    take-off holds (m); hover_ratio: the thrust that holds the vehicle in the model, relative to
    MPC_THR_HOVER. 1.15 is fitted to SIH's ground truth in the ULogs of three PX4 SITL take-offs
    (../shared/px4-flights full_flight and abort_reset, climbing from the start; one flight holding
    until 2.35 s): the modelled height then differs from the truth by 0.05, 0.09 and 0.09 m RMS over
    the 7 s after arming (1.0, PX4's own figure: 0.15, 0.11, 0.19 m; the lift-off came later and the
    climb slower than a vehicle at MPC_THR_HOVER would fly them).
    """

    spoolup_s: float = 1.0
    ramp_s: float = 3.0
    disarm_preflight_s: float = 10.0
    cascade: PX4CascadeParams = field(default_factory=PX4CascadeParams)
    trigger_m: float = 0.1
    hover_ratio: float = 1.15

    def __post_init__(self):
        for name in ("spoolup_s", "ramp_s", "disarm_preflight_s", "trigger_m", "hover_ratio"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"TakeoffRamp.{name} must be a finite number >= 0, got {v!r}")
        if self.cascade.MPC_Z_VEL_P_ACC <= 0:
            raise ValueError("TakeoffRamp: MPC_Z_VEL_P_ACC must be > 0")

    @classmethod
    def from_px4_params(cls, values: Mapping[str, float], **kw) -> TakeoffRamp:
        """From PX4 parameters as read from the vehicle (names as PX4 spells them; a missing one
        keeps the v1.16 default)."""
        d = cls()
        return cls(
            spoolup_s=float(values.get("COM_SPOOLUP_TIME", d.spoolup_s)),
            ramp_s=float(values.get("MPC_TKO_RAMP_T", d.ramp_s)),
            disarm_preflight_s=max(0.0, float(values.get("COM_DISARM_PRFLT", d.disarm_preflight_s))),
            cascade=PX4CascadeParams.from_mapping(values),
            **kw,
        )

    @property
    def v_start(self) -> float:
        """v_0 = -g / MPC_Z_VEL_P_ACC (m/s, up positive): the ramp's first climb-rate limit."""
        return -GRAVITY / self.cascade.MPC_Z_VEL_P_ACC

    def clock_lead_s(self, armed_for_s: float) -> float:
        """How far the plan clock is ahead of the OFFBOARD switch, which came ``armed_for_s`` after
        arming: PX4's spool-up counts from arming, so min(armed_for_s, t_s) of the hold is over."""
        return min(max(float(armed_for_s), 0.0), self.spoolup_s)


def simulate_takeoff(
    ramp: TakeoffRamp, z_ref, vz_ref, az_ref, dt: float, z_est_error=None
) -> tuple[np.ndarray, np.ndarray]:
    """PX4's vertical loop from arming, against references sampled every dt from arming:
    z_ref, vz_ref, az_ref of shape (n, k) (up positive, m above the ground point; k references
    at once). Returns the modelled vehicle's (z, vz), each (n, k).

    The loop (mc_pos_control PositionControl, vertical axis, MPC_Z_VEL_D_ACC taken as 0, thrust
    acting at once, the vehicle holding at ``hover_ratio`` MPC_THR_HOVER): nothing until t_s; the ramp starts
    at the first sample after t_s whose setpoint asks to climb; vz_sp = clip(vz_ref + P_z (z_ref -
    z), -MPC_Z_VEL_MAX_DN, v_lim); a = az_ref + P_v (vz_sp - vz) + I; thrust = hover (1 + a/g) in
    [floor, MPC_THR_MAX] with floor 0 during the ramp and MPC_THR_MIN after it; I integrates
    I_v (vz_sp - vz) except where the thrust saturates in the error's direction, within +- g; the
    ground stops the vehicle from sinking. ``z_est_error`` (n, k) or None: the estimate's height
    error (estimate - truth), which PX4's loop sees; the returned z is the truth."""
    c = ramp.cascade
    g = GRAVITY
    z_ref, vz_ref, az_ref = (np.asarray(a, float) for a in (z_ref, vz_ref, az_ref))
    n, k = z_ref.shape
    z = np.zeros(k)
    vz = np.zeros(k)
    integ = np.zeros(k)
    t_ramp = np.full(k, np.inf)
    zs, vs = np.empty((n, k)), np.empty((n, k))
    ez = np.zeros((n, k)) if z_est_error is None else np.broadcast_to(np.asarray(z_est_error, float), (n, k))
    v0, v_up = ramp.v_start, c.MPC_Z_VEL_MAX_UP
    hover = c.MPC_THR_HOVER
    hover_true = hover * ramp.hover_ratio
    for i in range(n):
        t = i * dt
        if t >= ramp.spoolup_s:
            asks = (z_ref[i] > z + ez[i]) | (vz_ref[i] > 0.0) | (az_ref[i] > 0.0)
            t_ramp = np.where(np.isinf(t_ramp) & asks, t, t_ramp)
        ramping = np.isfinite(t_ramp)
        tau = np.where(ramping, t - t_ramp, 0.0)
        if ramp.ramp_s > 0:
            lim = np.where(tau < ramp.ramp_s, v0 + (v_up - v0) * tau / ramp.ramp_s, v_up)
        else:
            lim = np.full(k, v_up)
        floor = np.where(tau < ramp.ramp_s, 0.0, c.MPC_THR_MIN)
        vz_sp = np.clip(vz_ref[i] + c.MPC_Z_P * (z_ref[i] - z - ez[i]), -c.MPC_Z_VEL_MAX_DN, lim)
        err = vz_sp - vz
        acc = az_ref[i] + c.MPC_Z_VEL_P_ACC * err + integ
        thr = hover * (1.0 + acc / g)
        stop = ((thr <= floor) & (err <= 0)) | ((thr >= c.MPC_THR_MAX) & (err >= 0))
        integ = np.where(
            ramping & ~stop, np.clip(integ + c.MPC_Z_VEL_I_ACC * err * dt, -g, g), np.where(ramping, integ, 0.0)
        )
        thrust = np.where(ramping, np.clip(thr, floor, c.MPC_THR_MAX), 0.0)
        a = g * (thrust / hover_true - 1.0)
        grounded = (z <= 0.0) & (a <= 0.0) & (vz <= 0.0)
        vz = np.where(grounded, 0.0, vz + a * dt)
        z = np.maximum(z + vz * dt, 0.0)
        zs[i], vs[i] = z, vz
    return zs, vs


@dataclass(frozen=True)
class ClimbPlan:
    """The take-off's shape: hold ``hold_s`` at ``lift_m`` above the ground point, then the
    minimum-jerk climb over ``climb_s``; with the model's predicted lift-off (s after arming, the
    vehicle 5 cm up), its largest height error, and that of a climb from the start (no hold)."""

    hold_s: float
    climb_s: float
    lift_m: float
    predicted_liftoff_s: float
    predicted_max_error_m: float
    no_hold_max_error_m: float
    lifts_off_in_time: bool = True

    def describe(self) -> str:
        """The one line the flight and ``groundstation plan`` print (the take-off segment's note)."""
        return (
            f"take-off: hold {self.hold_s:.2f} s (PX4's spool-up and climb-rate ramp), climb in {self.climb_s:.2f} s; "
            f"modelled lift-off {self.predicted_liftoff_s:.2f} s after arming, largest height error "
            f"{self.predicted_max_error_m:.2f} m ({self.no_hold_max_error_m:.2f} m without the hold)"
        )

    def late_reason(self, ramp: TakeoffRamp) -> str:
        """Why a take-off that does not lift off in time is refused (one line)."""
        return (
            f"the modelled lift-off comes {self.predicted_liftoff_s:.1f} s after arming, less than "
            f"{DISARM_MARGIN_S:g} s before PX4 disarms a vehicle that has not taken off (COM_DISARM_PRFLT "
            f"{ramp.disarm_preflight_s:g} s): climb faster or start closer to the first point"
        )


def _min_jerk(t, t0, T, z0, z1):
    """z, vz, az of the rest-to-rest minimum-jerk move z0 -> z1 over [t0, t0 + T] (held outside)."""
    u = np.clip((t - t0) / T, 0.0, 1.0)
    a3, a4, a5 = _SIGMA
    d = z1 - z0
    inside = (t > t0) & (t < t0 + T)
    s = a3 * u**3 + a4 * u**4 + a5 * u**5
    ds = (3 * a3 * u**2 + 4 * a4 * u**3 + 5 * a5 * u**4) / T
    dds = (6 * a3 * u + 12 * a4 * u**2 + 20 * a5 * u**3) / T**2
    return z0 + d * s, np.where(inside, d * ds, 0.0), np.where(inside, d * dds, 0.0)


#: A modelled lift-off must come this long before PX4's pre-take-off disarm (COM_DISARM_PRFLT).
DISARM_MARGIN_S = 3.0
#: The hold chosen is the shortest whose modelled error is within this of the best hold's (m).
KNEE_M = 0.1


def plan_climb(
    ramp: TakeoffRamp, height: float, climb_s: float, *, dt: float = 0.01, settle_s: float = 2.0
) -> ClimbPlan:
    """The hold before a minimum-jerk climb of ``climb_s`` (the limits' shortest) to ``height`` m
    above the ground point, from the model of PX4's take-off (:func:`simulate_takeoff`).

    Candidates: holds from 0 (a climb from the start, the plan before this module) to 0.5 s past
    the ramp's end, in 0.05 s steps, whose modelled lift-off comes DISARM_MARGIN_S before PX4's
    pre-take-off disarm (if none does, the best of all, marked ``lifts_off_in_time`` False: the
    caller refuses it). Each is judged by its largest height error over the take-off and
    ``settle_s`` after it. The error falls steeply with the hold until the ramp has made the
    vehicle able to climb, then slowly (the integrator PX4 wound down on the ground costs a lag
    whatever the hold): the hold chosen is the shortest within KNEE_M of the best, since a longer
    one buys less than that for seconds of waiting on the ground."""
    lift = ramp.trigger_m
    if not height > lift:
        raise ValueError(f"take-off height {height} m must be above the take-off trigger {lift} m")
    H = np.round(np.arange(0.0, ramp.spoolup_s + ramp.ramp_s + 0.5 + 1e-9, 0.05), 2)
    C = np.full_like(H, math.ceil(float(climb_s) * 100.0 - 1e-9) / 100.0)
    n = int(math.ceil((float(np.max(H + C)) + settle_s) / dt)) + 1
    t = (np.arange(n) * dt)[:, None]
    z_ref, vz_ref, az_ref = _min_jerk(t, H[None, :], C[None, :], lift, height)
    z, _ = simulate_takeoff(ramp, z_ref, vz_ref, az_ref, dt)
    within = t <= (H + C + settle_s)[None, :]
    err = np.where(within, np.abs(z_ref - z), 0.0).max(axis=0)
    up = z > 0.05
    liftoff = np.where(up.any(axis=0), t[np.argmax(up, axis=0), 0], np.inf)
    in_time = (
        liftoff <= ramp.disarm_preflight_s - DISARM_MARGIN_S if ramp.disarm_preflight_s > 0 else np.isfinite(liftoff)
    )
    pool = np.where(in_time, err, np.inf) if in_time.any() else err
    best = int(np.argmax(pool <= pool.min() + KNEE_M))
    return ClimbPlan(
        hold_s=float(H[best]),
        climb_s=float(C[best]),
        lift_m=lift,
        predicted_liftoff_s=float(liftoff[best]),
        predicted_max_error_m=float(err[best]),
        no_hold_max_error_m=float(err[0]),
        lifts_off_in_time=bool(in_time[best]),
    )
