"""Emulation of PX4 v1.16's OFFBOARD controller as a tracking policy pi (body-rate output).

What PX4 runs on a 14-value setpoint r_t (px4-facts.md; PX4 sources PositionControl.cpp,
ControlMath.cpp, AttitudeControl.cpp), transcribed in ENU/FLU (PX4 itself works in NED/FRD; every
vertical sign below is flipped accordingly: "up" quantities are positive):

1. Position P with velocity feed-forward:  v_sp = v_ref + Kp (p_ref - p), Kp = (MPC_XY_P,
   MPC_XY_P, MPC_Z_P). Horizontal |v_sp| <= MPC_XY_VEL_MAX with priority to the P part
   (ControlMath::constrainXY); vertical v_sp_z in [-MPC_Z_VEL_MAX_DN, +MPC_Z_VEL_MAX_UP]
   (MPC_Z_VEL_MAX_UP is an upward speed).
2. Velocity PID with acceleration feed-forward:  a_sp = a_ref + Kv (v_sp - v) + I - Kd v_dot,
   the D term on the measured velocity derivative, low-passed at MPC_VELD_LP (PX4's BlockDerivative:
   first-order low pass, alpha = b / (1 + b), b = 2 pi f dt). Vertical integrator clamped to
   [-g, g]; vertical anti-windup stops integrating when the thrust is at a limit and the error
   pushes further into it; horizontal tracking anti-windup (gain 2 / Kv_xy, Rundqwist 1990).
3. Acceleration -> thrust vector (MPC_ACC_DECOUPLE = 1, PX4's default): thrust direction
   b3 = normalize(a_x, a_y, g), tilted at most MPC_TILTMAX_AIR from vertical; normalised vertical
   thrust thr_z = MPC_THR_HOVER (1 + a_z / g), collective thr_z / cos(tilt) >= MPC_THR_MIN;
   then vertical first within MPC_THR_MAX keeping a horizontal margin MPC_THR_XY_MARG.
4. Attitude setpoint from the thrust vector and yaw_ref (PX4's bodyzToAttitude: the body x axis
   lies in the vertical plane of the heading), then PX4's attitude P law: the reduced (tilt-only)
   rotation is followed fully, the yaw part only by the fraction MC_YAW_WEIGHT, with the yaw gain
   MC_YAW_P / MC_YAW_WEIGHT on it; error e_q = 2 imag(q_e); w_cmd = (MC_ROLL_P, MC_PITCH_P,
   MC_YAW_P / w) * e_q + R^T e3 psi_dot_ref (yaw-rate feed-forward), clipped to MC_*RATE_MAX.
5. The rate PID (250 Hz) and the motors are below the body-rate abstraction of the input u: the
   vehicle model's body-rate lag (QuadParams.tau_rate) stands in for them.

Thrust mapping: PX4's normalised collective thrust thr in [0, 1] is turned into the mass-normalised
c of the model through the hover thrust, c = g thr / MPC_THR_HOVER: it assumes the thrust curve is
linear and MPC_THR_HOVER is exact (PX4 estimates it online, MPC_USE_HTE). MPC_THR_MAX = 1 then
means c = g / MPC_THR_HOVER (2 g at 0.5); the vehicle's own limit QuadParams.c_max saturates c.

Timing: PX4 runs 1.-3. at each local-position update (~100-125 Hz) and 4. at 250 Hz; here both run
once per controller step dt (0.01 s). Setpoints are taken as finite (no NaN "ignore" fields).

Layout: component-first (planner.geometry): ``act`` runs on one sample (x.p (3,), r (14,)) or on
a batch in the trailing axes (x.p (3, B), r (14, B)).

cstate (``PX4CascadeState``): the velocity integrator, the filtered velocity derivative, and the
previous velocity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import jax.numpy as jnp

from planner import geometry as geo
from planner import reference as ref
from planner.params import PX4_SIH, PX4CascadeParams, QuadParams
from planner.quadrotor import QuadState

_EPS = 1e-12


class PX4CascadeState(NamedTuple):
    """Controller state: vel_int (3,) m/s^2, vel_dot (3,) filtered dv/dt m/s^2, v_prev (3,) m/s (ENU)."""

    vel_int: jnp.ndarray
    vel_dot: jnp.ndarray
    v_prev: jnp.ndarray


class PX4CascadeTerms(NamedTuple):
    """Intermediate quantities (for tests and diagnostics)."""

    vel_sp: jnp.ndarray  # (3,) velocity setpoint after limits, m/s
    acc_sp: jnp.ndarray  # (3,) acceleration setpoint, m/s^2
    thr_sp: jnp.ndarray  # (3,) normalised thrust vector after limits (ENU, up positive)
    R_sp: jnp.ndarray  # (3, 3) attitude setpoint
    rate_sp: jnp.ndarray  # (3,) body-rate command, rad/s
    c: jnp.ndarray  # () mass-normalised thrust command, m/s^2


def _safe_sqrt(x):
    return jnp.sqrt(jnp.maximum(x, _EPS))


def constrain_xy(v0, v1, vmax):
    """ControlMath::constrainXY: v0 + v1 limited to |.| <= vmax, keeping v0 (priority) whole
    when possible and then as much of v1 as fits. v0, v1: (2,)."""
    n01 = geo.norm(v0 + v1)
    n0 = geo.norm(v0)
    u0 = geo.normalize(v0)
    u1 = geo.normalize(v1)
    m = geo.dot(u1, v0)
    cc = geo.dot(v0, v0) - vmax * vmax
    s = -m + _safe_sqrt(m * m - cc)
    general = v0 + u1 * s
    out = jnp.where(n0 < 0.001, u1 * vmax, general)
    out = jnp.where(geo.norm(v1 - v0) < 0.001, u0 * vmax, out)
    out = jnp.where(n0 >= vmax, u0 * vmax, out)
    return jnp.where(n01 <= vmax, v0 + v1, out)


def limit_tilt(b3, max_angle: float):
    """ControlMath::limitTilt: rotate the unit vector b3 towards e3 so that its angle from e3 is at
    most max_angle (rad). Written without acos so that its gradient is finite at b3 = e3."""
    cos_max, sin_max = math.cos(max_angle), math.sin(max_angle)
    rej = jnp.stack([b3[0], b3[1], jnp.zeros_like(b3[2])])
    limited = geo.offset(sin_max * geo.normalize(rej), (0.0, 0.0, cos_max))
    return jnp.where(b3[2] < cos_max, limited, b3)


def body_z_to_attitude(thr_sp, yaw):
    """PX4's bodyzToAttitude in ENU/FLU: R_sp with body z along thr_sp and the body x axis in the
    vertical plane of the heading yaw. Returns (R_sp, collective |thr_sp|)."""
    # PX4's corner cases (zero thrust -> level; inverted thrust -> flip body x) cannot occur here:
    # the cascade's collective is >= MPC_THR_MIN along a direction within the tilt limit, so
    # thr_sp points upwards with |thr_sp| > 0.
    mag = geo.norm(thr_sp)
    bz = thr_sp / mag
    y_c = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw), jnp.zeros_like(yaw)])
    bx = geo.normalize(geo.cross(y_c, bz))
    by = geo.cross(bz, bx)
    return jnp.stack([bx, by, bz], axis=1), mag


def attitude_p(px4: PX4CascadeParams, R, R_sp, yaw_rate_sp):
    """PX4's AttitudeControl::update: body-rate setpoint (rad/s) from attitude R to setpoint R_sp.

    PX4 forms q_e = q^-1 q_red q_yaw, where q_red takes the body z axis onto the desired one by the
    shortest arc and q_yaw is MC_YAW_WEIGHT times the remaining rotation about z. In the body
    frame this is q_e = q_arc * q_yaw, q_arc the shortest arc from e3 to n = R^T R_sp e3:
    q_arc = (1 + n3, k) / sqrt(2 (1 + n3)), k = e3 x n = (-n2, n1, 0); the remaining yaw theta is
    the angle about z of A^T R^T R_sp (A = rot(q_arc)), read off its first column
    A^T (R^T b1_sp) = v - k x v + k x (k x v) / (1 + n3). e_q = 2 imag(q_e) (canonical, w >= 0)."""
    Rt = geo.transpose(R)
    n = geo.matvec(Rt, R_sp[:, 2])
    v = geo.matvec(Rt, R_sp[:, 0])
    one_c = jnp.maximum(1.0 + n[2], 1e-6)  # 1 + cos(tilt error); 0 only if exactly inverted
    z = jnp.zeros_like(n[0])
    k = jnp.stack([-n[1], n[0], z])
    kv = geo.cross(k, v)
    col = v - kv + geo.cross(k, kv) / one_c
    theta = jnp.arctan2(col[1], col[0])
    yaw_w = min(max(px4.MC_YAW_WEIGHT, 0.0), 1.0)
    half = 0.5 * yaw_w * theta
    cy, sy = jnp.cos(half), jnp.sin(half)
    s_arc = jnp.sqrt(2.0 * one_c)
    aw, ax, ay = one_c / s_arc, k[0] / s_arc, k[1] / s_arc  # q_arc (its z part is 0)
    qe = jnp.stack([aw * cy, ax * cy + ay * sy, ay * cy - ax * sy, aw * sy])  # q_arc * q_yaw
    # q_e is already canonical: aw >= 0 and |yaw_w theta / 2| <= pi / 2 make its w part >= 0.
    eq = 2.0 * qe[1:]
    k_yaw = px4.MC_YAW_P / yaw_w if yaw_w > 1e-4 else px4.MC_YAW_P
    rate_sp = geo.scale(eq, (px4.MC_ROLL_P, px4.MC_PITCH_P, k_yaw)) + R[2, :] * yaw_rate_sp  # R^T e3
    lim = (math.radians(px4.MC_ROLLRATE_MAX), math.radians(px4.MC_PITCHRATE_MAX), math.radians(px4.MC_YAWRATE_MAX))
    return geo.clip(rate_sp, tuple(-x for x in lim), lim)


def attitude_p_reference(px4: PX4CascadeParams, R, R_sp, yaw_rate_sp):
    """A literal quaternion transcription of AttitudeControl::update (single sample, float64 use in
    tests): the check that the closed form of ``attitude_p`` is PX4's law."""
    q = geo.rot_to_quat(R)
    qd = geo.rot_to_quat(R_sp)
    e_z, e_z_d = R[:, 2], R_sp[:, 2]
    qd_red = geo.quat_mul(geo.quat_from_two_vectors(e_z, e_z_d), q)
    q_mix = geo.quat_mul(geo.quat_conj(qd_red), qd)
    q_mix = jnp.where(q_mix[0] < 0, -q_mix, q_mix)
    w0 = jnp.clip(q_mix[0], -1.0, 1.0)
    w3 = jnp.clip(q_mix[3], -1.0, 1.0)
    yaw_w = min(max(px4.MC_YAW_WEIGHT, 0.0), 1.0)
    qd = geo.quat_mul(
        qd_red, jnp.stack([jnp.cos(yaw_w * jnp.arccos(w0)), 0.0 * w0, 0.0 * w0, jnp.sin(yaw_w * jnp.arcsin(w3))])
    )
    qe = geo.quat_mul(geo.quat_conj(q), qd)
    qe = jnp.where(qe[0] < 0, -qe, qe)
    eq = 2.0 * qe[1:]
    k_yaw = px4.MC_YAW_P / yaw_w if yaw_w > 1e-4 else px4.MC_YAW_P
    rate_sp = jnp.array([px4.MC_ROLL_P, px4.MC_PITCH_P, k_yaw]) * eq + R[2, :] * yaw_rate_sp
    lim = jnp.deg2rad(jnp.array([px4.MC_ROLLRATE_MAX, px4.MC_PITCHRATE_MAX, px4.MC_YAWRATE_MAX]))
    return jnp.clip(rate_sp, -lim, lim)


def cascade_step(px4: PX4CascadeParams, gravity: float, dt: float, cs: PX4CascadeState, x: QuadState, r):
    """One controller step: (PX4CascadeTerms, new cstate). gravity = |g| (PX4's CONSTANTS_ONE_G)."""
    g = gravity
    p = x.p
    hover = px4.MPC_THR_HOVER
    thr_min, thr_max = px4.MPC_THR_MIN, px4.MPC_THR_MAX

    # Velocity derivative (BlockDerivative with BlockLowPass at MPC_VELD_LP).
    b = 2.0 * math.pi * px4.MPC_VELD_LP * dt
    alpha = b / (1.0 + b)
    vel_dot = alpha * (x.v - cs.v_prev) / dt + (1.0 - alpha) * cs.vel_dot

    # 1. Position P + velocity feed-forward, velocity limits.
    vel_sp_pos = geo.scale(
        r[ref.POS] - p, (px4.MPC_XY_P, px4.MPC_XY_P, px4.MPC_Z_P)
    )  # r is component-first: r[POS] is p_ref (3, *batch)
    v_ff = r[ref.VEL]
    vxy = constrain_xy(vel_sp_pos[:2], v_ff[:2], px4.MPC_XY_VEL_MAX)
    vz = jnp.clip(v_ff[2] + vel_sp_pos[2], -px4.MPC_Z_VEL_MAX_DN, px4.MPC_Z_VEL_MAX_UP)
    vel_sp = jnp.concatenate([vxy, vz[None]], axis=0)

    # 2. Velocity PID + acceleration feed-forward.
    vel_int = jnp.stack([cs.vel_int[0], cs.vel_int[1], jnp.clip(cs.vel_int[2], -g, g)])
    kv = (px4.MPC_XY_VEL_P_ACC, px4.MPC_XY_VEL_P_ACC, px4.MPC_Z_VEL_P_ACC)
    ki = (px4.MPC_XY_VEL_I_ACC, px4.MPC_XY_VEL_I_ACC, px4.MPC_Z_VEL_I_ACC)
    kd = (px4.MPC_XY_VEL_D_ACC, px4.MPC_XY_VEL_D_ACC, px4.MPC_Z_VEL_D_ACC)
    vel_err = vel_sp - x.v
    acc_sp = r[ref.ACC] + geo.scale(vel_err, kv) + vel_int - geo.scale(vel_dot, kd)

    # 3. Acceleration -> normalised thrust vector (decoupled horizontal / vertical).
    b3 = geo.normalize(jnp.stack([acc_sp[0], acc_sp[1], jnp.full_like(acc_sp[0], g)]))
    b3 = limit_tilt(b3, math.radians(px4.MPC_TILTMAX_AIR))
    thr_up = hover * (1.0 + acc_sp[2] / g)
    collective = jnp.maximum(thr_up / b3[2], thr_min)
    thr_sp = b3 * collective

    # Vertical anti-windup (on the thrust before the vertical-first saturation, as PX4).
    stop_z = ((thr_sp[2] <= thr_min) & (vel_err[2] <= 0)) | ((thr_sp[2] >= thr_max) & (vel_err[2] >= 0))
    vel_err = jnp.stack([vel_err[0], vel_err[1], jnp.where(stop_z, 0.0, vel_err[2])])

    # Vertical first, keeping a horizontal margin.
    thr_xy = thr_sp[:2]
    xy_norm = geo.norm(thr_xy)
    allocated_xy = jnp.minimum(xy_norm, px4.MPC_THR_XY_MARG)
    thr_z = jnp.minimum(thr_sp[2], _safe_sqrt(thr_max**2 - allocated_xy**2))
    max_xy = _safe_sqrt(thr_max**2 - thr_z**2)
    thr_xy = jnp.where(xy_norm > max_xy, thr_xy / xy_norm * max_xy, thr_xy)
    thr_sp = jnp.concatenate([thr_xy, thr_z[None]], axis=0)

    # Horizontal tracking anti-windup.
    acc_prod_xy = thr_xy * (g / hover)
    acc_xy = acc_sp[:2]
    acc_lim_xy = jnp.where(geo.dot(acc_xy, acc_xy) > geo.dot(acc_prod_xy, acc_prod_xy), acc_prod_xy, acc_xy)
    arw = 2.0 / px4.MPC_XY_VEL_P_ACC if px4.MPC_XY_VEL_P_ACC > 0 else 0.0
    vel_err = jnp.concatenate([vel_err[:2] - arw * (acc_xy - acc_lim_xy), vel_err[2:]], axis=0)
    vel_int = vel_int + geo.scale(vel_err, tuple(k * dt for k in ki))

    # 4. Attitude setpoint and attitude P.
    R_sp, thr_mag = body_z_to_attitude(thr_sp, r[ref.YAW])
    rate_sp = attitude_p(px4, x.R, R_sp, r[ref.YAW_RATE])
    c = g * thr_mag / hover

    terms = PX4CascadeTerms(vel_sp=vel_sp, acc_sp=acc_sp, thr_sp=thr_sp, R_sp=R_sp, rate_sp=rate_sp, c=c)
    return terms, PX4CascadeState(vel_int=vel_int, vel_dot=vel_dot, v_prev=x.v)


@dataclass(frozen=True)
class PX4CascadePolicy:
    """pi_PX4: PX4's OFFBOARD cascade as a policy with u = (c, w_cmd).

    Attributes: params (the vehicle; only its gravity enters the controller, its limits act in the
    vehicle model), px4 (PX4's parameters), dt (controller period it assumes, s)."""

    component_first = True  # batches may sit in trailing axes (planner.rollout)

    params: QuadParams = PX4_SIH
    px4: PX4CascadeParams = field(default_factory=PX4CascadeParams)
    dt: float = 0.01

    def init(self, x0: QuadState) -> PX4CascadeState:
        z = jnp.zeros_like(x0.v)
        return PX4CascadeState(vel_int=z, vel_dot=z, v_prev=x0.v)

    def act(self, cstate: PX4CascadeState, x: QuadState, r):
        t, cs = cascade_step(self.px4, self.params.gravity, self.dt, cstate, x, r)
        return jnp.concatenate([t.c[None], t.rate_sp], axis=0), cs
