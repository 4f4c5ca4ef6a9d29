"""Cross-checks of the SE(3) policy and the quadrotor model against RotorPy (test-only dependency).

RotorPy quaternions are scalar-last [i, j, k, w]; ours scalar-first. Comparisons in float64."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax import enable_x64
from rotorpy.controllers.quadrotor_control import SE3Control
from rotorpy.vehicles.hummingbird_params import quad_params as HB
from rotorpy.vehicles.multirotor import Multirotor
from scipy.spatial.transform import Rotation

from planner import geometry as geo
from planner import reference as ref
from planner.params import HUMMINGBIRD, SE3Gains
from planner.quadrotor import Quadrotor, QuadState, derivatives, hover_state
from planner.rollout import rollout_jit
from planner.se3 import SE3Policy, se3_terms


def min_jerk_rest_to_rest(p0, p1, yaw0, yaw1, T=3.0, dt=0.01):
    """Quintic rest-to-rest reference r_{0:N} (N = T / dt) with its exact derivatives."""
    N = int(round(T / dt))
    s = np.arange(N + 1) * dt / T
    c = np.array([0, 0, 0, 10, -15, 6.0])  # s(t) = 10 s^3 - 15 s^4 + 6 s^5

    def d(k):
        cc = c.copy()
        for _ in range(k):
            cc = np.array([i * cc[i] for i in range(1, len(cc))])
        return np.polyval(cc[::-1], s) / T**k

    dp = np.asarray(p1, float) - np.asarray(p0, float)
    parts = [np.asarray(p0, float) + d(0)[:, None] * dp] + [d(k)[:, None] * dp for k in (1, 2, 3)]
    yaw = yaw0 + d(0) * (yaw1 - yaw0)
    yaw_rate = d(1) * (yaw1 - yaw0)
    return np.concatenate(parts + [yaw[:, None], yaw_rate[:, None]], axis=1)


def _flat(r):
    return {
        "x": r[0:3],
        "x_dot": r[3:6],
        "x_ddot": r[6:9],
        "x_dddot": r[9:12],
        "x_ddddot": np.zeros(3),
        "yaw": r[12],
        "yaw_dot": r[13],
    }


def _state(x):
    R = np.asarray(x.R)
    return {
        "x": np.asarray(x.p),
        "v": np.asarray(x.v),
        "q": Rotation.from_matrix(R).as_quat(),
        "w": np.asarray(x.w),
        "wind": np.zeros(3),
        "rotor_speeds": np.zeros(4),
    }


def test_se3_thrust_and_desired_attitude_equal_rotorpy():
    rng = np.random.default_rng(7)
    ctl = SE3Control(HB)
    gains = SE3Gains(kp=tuple(ctl.kp_pos), kd=tuple(ctl.kd_pos))
    with enable_x64():
        for _ in range(30):
            R = Rotation.from_rotvec(rng.normal(size=3) * 0.5).as_matrix()
            x = QuadState(
                p=jnp.asarray(rng.normal(size=3)),
                v=jnp.asarray(rng.normal(size=3)),
                R=jnp.asarray(R),
                c=jnp.asarray(9.81),
                w=jnp.asarray(rng.normal(size=3)),
            )
            r = np.concatenate(
                [
                    rng.normal(size=3),
                    rng.normal(size=3),
                    rng.normal(size=3) * 2,
                    rng.normal(size=3),
                    [rng.uniform(-3, 3)],
                    [rng.normal()],
                ]
            )
            out = ctl.update(0.0, _state(x), _flat(r))
            t = se3_terms(HUMMINGBIRD, gains, x, jnp.asarray(r))
            # Thrust: RotorPy's u1 = F_des . R e3 in N; ours is mass-normalised.
            assert float(t.c) * HB["mass"] == pytest.approx(out["cmd_thrust"], rel=1e-12)
            R_des_rp = Rotation.from_quat(out["cmd_q"]).as_matrix()
            np.testing.assert_allclose(t.R_des, R_des_rp, atol=1e-12)
            np.testing.assert_allclose(t.a_des, out["cmd_acc"], atol=1e-12)
            # e_R: RotorPy's cmd_w = -kp_att e_R - kd_att (w - (0, 0, yaw_dot)).
            w_err = np.asarray(x.w) - np.array([0, 0, r[13]])
            e_R_rp = -(out["cmd_w"] + ctl.kd_att * w_err) / ctl.kp_att
            np.testing.assert_allclose(t.e_R, e_R_rp, atol=1e-12)


def test_translational_dynamics_and_attitude_kinematics_equal_rotorpy():
    veh = Multirotor(HB, control_abstraction="cmd_motor_speeds", aero=False)
    rng = np.random.default_rng(3)
    with enable_x64():
        for _ in range(20):
            rot = Rotation.random(random_state=rng)
            w = rng.normal(size=3) * 2
            v = rng.normal(size=3)
            thrust = rng.uniform(1.0, 15.0)  # N, shared equally: no moment
            speed = math.sqrt(thrust / 4 / HB["k_eta"])
            st = {
                "x": rng.normal(size=3),
                "v": v,
                "q": rot.as_quat(),
                "w": w,
                "wind": np.zeros(3),
                "rotor_speeds": np.full(4, speed),
            }
            sd = veh.statedot(st, {"cmd_motor_speeds": np.full(4, speed)}, 0.01)
            x = QuadState(
                p=jnp.asarray(st["x"]),
                v=jnp.asarray(v),
                R=jnp.asarray(rot.as_matrix()),
                c=jnp.asarray(0.0),
                w=jnp.asarray(w),
            )
            u = jnp.concatenate([jnp.asarray([thrust / HB["mass"]]), jnp.asarray(w)])
            dp, dv, dR = derivatives(HUMMINGBIRD, x, u)
            np.testing.assert_allclose(dp, v, atol=1e-12)
            np.testing.assert_allclose(dv, sd["vdot"], atol=1e-10)
            # Attitude: RotorPy integrates q' = quat_dot(q, w); map it to R' through the
            # derivative of our (scalar-first) quaternion -> rotation map.
            from rotorpy.vehicles.multirotor import quat_dot

            qd = quat_dot(st["q"], w)
            q_sf = jnp.asarray(np.r_[st["q"][3], st["q"][:3]])
            qd_sf = jnp.asarray(np.r_[qd[3], qd[:3]])
            _, dR_rp = jax.jvp(geo.quat_to_rot, (q_sf,), (qd_sf,))
            np.testing.assert_allclose(dR, dR_rp, atol=1e-10)


def _rotorpy_closed_loop(r_all, dt):
    w0 = math.sqrt(HB["mass"] * 9.81 / 4 / HB["k_eta"])
    st = {
        "x": r_all[0, 0:3].copy(),
        "v": np.zeros(3),
        "q": np.array([0, 0, 0, 1.0]),
        "w": np.zeros(3),
        "wind": np.zeros(3),
        "rotor_speeds": np.full(4, w0),
    }
    veh = Multirotor(HB, st, control_abstraction="cmd_motor_speeds", aero=False)
    ctl = SE3Control(HB)
    ps, yaws = [st["x"].copy()], [0.0]
    for k in range(len(r_all) - 1):
        st = veh.step(st, ctl.update(k * dt, st, _flat(r_all[k])), dt)
        ps.append(st["x"].copy())
        yaws.append(Rotation.from_quat(st["q"]).as_euler("ZYX")[0])
    return np.array(ps), np.array(yaws)


def test_closed_loop_agrees_with_rotorpy_on_min_jerk_reference():
    """Same position gains and reference; RotorPy flies its SE3Control on the rigid body with
    motor-speed commands (attitude PD kp_att 544, kd_att 46.6 and the 5 ms motor lag, no jerk
    feed-forward); ours commands body rates (kR = 10, w_ff from jerk) through a 5 ms rate lag.
    The attitude loops differ, so the flown paths differ by their attitude-tracking lag:
    RotorPy's own tracking error on this reference is about 1 cm RMS, ours below 1 mm, so the
    paths must agree to 3 cm RMS (the position loops are identical; a sign or frame error in the
    model or the controller would give decimetres)."""
    dt = 0.01
    r = min_jerk_rest_to_rest([0.0, 0.0, 0.0], [1.0, -0.6, 0.5], 0.0, 1.0, T=3.0, dt=dt)
    p_rp, yaw_rp = _rotorpy_closed_loop(r, dt)
    veh = HUMMINGBIRD
    ro = rollout_jit(Quadrotor(veh), SE3Policy(veh), hover_state(veh), jnp.asarray(r, jnp.float32))
    p = np.asarray(ro.xs.p, np.float64)
    rms_diff = np.sqrt(np.mean(np.sum((p - p_rp) ** 2, axis=1)))
    rms_rp = np.sqrt(np.mean(np.sum((p_rp - r[:, :3]) ** 2, axis=1)))
    rms_ours = np.sqrt(np.mean(np.sum((p - r[:, :3]) ** 2, axis=1)))
    print(f"RMS |ours - RotorPy| = {rms_diff:.4f} m; tracking RMS RotorPy {rms_rp:.4f} m, ours {rms_ours:.4f} m")
    assert rms_diff < 0.03
    assert rms_rp < 0.03 and rms_ours < 0.03
    np.testing.assert_allclose(p[-1], r[-1, :3], atol=0.02)
    np.testing.assert_allclose(p_rp[-1], r[-1, :3], atol=0.03)
    yaw = np.asarray(geo.yaw_of(jnp.moveaxis(ro.xs.R, 0, -1)))
    assert np.max(np.abs(yaw - yaw_rp)) < 0.05


_act = jax.jit(lambda x, r: SE3Policy(HUMMINGBIRD).act((), x, r)[0])


@settings(max_examples=40, deadline=None)
@given(p=st.lists(st.floats(-50.0, 50.0), min_size=3, max_size=3), yaw=st.floats(-3.14, 3.14))
def test_se3_hover_is_an_equilibrium(p, yaw):
    """At rest on a hover reference (any position, any heading) the SE(3) input is u_hover."""
    x = hover_state(HUMMINGBIRD, p, yaw)
    u = _act(x, ref.hover(x.p, yaw))
    np.testing.assert_allclose(u, [HUMMINGBIRD.gravity, 0.0, 0.0, 0.0], atol=2e-5)


def test_se3_hover_rollout_stays_put():
    veh = dataclasses.replace(HUMMINGBIRD, drag=0.3)
    x0 = hover_state(veh, (1.0, 2.0, -0.5), -2.0)
    ro = rollout_jit(Quadrotor(veh), SE3Policy(veh), x0, ref.hover(x0.p, -2.0, 301))
    np.testing.assert_allclose(ro.xs.p, np.broadcast_to(x0.p, ro.xs.p.shape), atol=1e-5)
    assert float(ro.E) < 1e-8 and float(ro.U) < 1e-8
