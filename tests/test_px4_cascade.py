"""The PX4 v1.16 OFFBOARD cascade emulation (planner.px4_cascade)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax import enable_x64
from scipy.spatial.transform import Rotation

from planner import geometry as geo
from planner import reference as ref
from planner.params import HUMMINGBIRD, PX4_SIH, PX4CascadeParams
from planner.px4_cascade import PX4CascadePolicy, attitude_p, attitude_p_reference, cascade_step, constrain_xy
from planner.quadrotor import Quadrotor, QuadState, hover_state, u_hover
from planner.rollout import rollout_jit

PX4 = PX4CascadeParams()
_step = jax.jit(lambda cs, x, r: cascade_step(PX4, 9.81, 0.01, cs, x, r))


def constrain_xy_literal(v0, v1, vmax):
    """ControlMath::constrainXY transcribed line by line (numpy, float64)."""
    v0, v1 = np.asarray(v0, float), np.asarray(v1, float)
    if np.linalg.norm(v0 + v1) <= vmax:
        return v0 + v1
    if np.linalg.norm(v0) >= vmax:
        return v0 / np.linalg.norm(v0) * vmax
    if abs(np.linalg.norm(v1 - v0)) < 0.001:
        return v0 / np.linalg.norm(v0) * vmax
    if np.linalg.norm(v0) < 0.001:
        return v1 / np.linalg.norm(v1) * vmax
    u1 = v1 / np.linalg.norm(v1)
    m = u1 @ v0
    c = v0 @ v0 - vmax * vmax
    s = -m + math.sqrt(m * m - c)
    return v0 + u1 * s


def test_constrain_xy_matches_px4_on_every_branch():
    rng = np.random.default_rng(0)
    cases = [
        ([1.0, 0.0], [0.5, 0.0], 2.0),  # fits
        ([3.0, 1.0], [1.0, 1.0], 2.0),  # P part alone too large
        ([1.0, 1.0], [1.0, 1.0], 1.0),  # equal vectors
        ([0.0, 0.0], [3.0, 4.0], 2.0),  # zero P part
        ([1.0, 0.0], [0.0, 5.0], 2.0),
    ]  # general: keep P, fill with feed-forward
    cases += [(rng.normal(size=2) * 3, rng.normal(size=2) * 3, 2.5) for _ in range(50)]
    with enable_x64():
        for v0, v1, vmax in cases:
            got = constrain_xy(jnp.asarray(v0, float), jnp.asarray(v1, float), vmax)
            np.testing.assert_allclose(got, constrain_xy_literal(v0, v1, vmax), atol=1e-9)
            assert np.linalg.norm(got) <= vmax + 1e-9


def test_attitude_closed_form_equals_literal_quaternion_law():
    rng = np.random.default_rng(1)
    fa = jax.jit(attitude_p, static_argnums=0)
    fb = jax.jit(attitude_p_reference, static_argnums=0)
    with enable_x64():
        for lim in (PX4, dataclasses.replace(PX4, MC_ROLLRATE_MAX=1e4, MC_PITCHRATE_MAX=1e4, MC_YAWRATE_MAX=1e4)):
            for _ in range(40):
                R = Rotation.random(random_state=rng).as_matrix()
                R_sp = R @ Rotation.from_rotvec(rng.normal(size=3) * 0.8).as_matrix()
                yr = rng.normal()
                a = fa(lim, jnp.asarray(R), jnp.asarray(R_sp), yr)
                b = fb(lim, jnp.asarray(R), jnp.asarray(R_sp), yr)
                np.testing.assert_allclose(a, b, atol=1e-10)


def test_signs_in_enu_flu():
    """East error tilts the thrust east (positive pitch rate about FLU y), north error tilts
    north (negative roll rate), a yaw setpoint to the left gives a positive yaw rate."""
    pol = PX4CascadePolicy(PX4_SIH)
    x = hover_state(PX4_SIH)
    cs = pol.init(x)
    for target, axis, sign in (((1.0, 0, 0), 1, +1), ((0, 1.0, 0), 0, -1)):
        r = ref.hover(jnp.asarray(target, jnp.float32), 0.0)
        t, _ = _step(cs, x, r)
        assert float(t.thr_sp[0 if axis == 1 else 1]) > 0
        assert sign * float(t.rate_sp[axis]) > 0
    t, _ = _step(cs, x, ref.hover(jnp.zeros(3), 0.5))
    assert float(t.rate_sp[2]) > 0
    t, _ = _step(cs, x, ref.hover(jnp.array([0.0, 0.0, 1.0]), 0.0))
    assert float(t.c) > 9.81 and float(t.vel_sp[2]) == pytest.approx(1.0)


def test_hover_is_an_equilibrium():
    for veh in (PX4_SIH, HUMMINGBIRD):
        pol = PX4CascadePolicy(veh)
        x0 = hover_state(veh, (0.5, -1.0, 2.0), 1.2)
        r = ref.hover(x0.p, 1.2, 301)
        u, cs = jax.jit(pol.act)(pol.init(x0), x0, r[0])
        np.testing.assert_allclose(u, u_hover(veh), atol=1e-6)
        ro = rollout_jit(Quadrotor(veh), pol, x0, r)
        np.testing.assert_allclose(ro.us, np.broadcast_to(u_hover(veh), ro.us.shape), atol=1e-5)
        np.testing.assert_allclose(ro.xs.p, np.broadcast_to(x0.p, ro.xs.p.shape), atol=1e-5)
        assert float(ro.E) < 1e-8 and float(ro.U) < 1e-8


_vec = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3)


@settings(max_examples=60, deadline=None)
@given(
    pos_err=st.lists(st.floats(-200.0, 200.0), min_size=3, max_size=3),
    vel=st.lists(st.floats(-15.0, 15.0), min_size=3, max_size=3),
    v_ff=st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3),
    a_ff=st.lists(st.floats(-30.0, 30.0), min_size=3, max_size=3),
    integ=st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3),
    rotvec=_vec,
    yaw=st.floats(-math.pi, math.pi),
)
def test_limits_hold_for_large_errors(pos_err, vel, v_ff, a_ff, integ, rotvec, yaw):
    R = jnp.asarray(Rotation.from_rotvec(np.asarray(rotvec) * 0.8).as_matrix(), jnp.float32)
    x = QuadState(p=jnp.zeros(3), v=jnp.asarray(vel, jnp.float32), R=R, c=jnp.float32(9.81), w=jnp.zeros(3))
    r = ref.pack(
        jnp.asarray(pos_err, jnp.float32),
        jnp.asarray(v_ff, jnp.float32),
        jnp.asarray(a_ff, jnp.float32),
        jnp.zeros(3),
        jnp.float32(yaw),
        jnp.float32(0.3),
    )
    pol = PX4CascadePolicy(PX4_SIH)
    cs = pol.init(x)._replace(vel_int=jnp.asarray(integ, jnp.float32))
    t, cs2 = _step(cs, x, r)
    assert np.all(np.isfinite(np.asarray(t.rate_sp))) and np.isfinite(float(t.c))
    # Velocity limits: horizontal norm and vertical up/down (ENU: up positive).
    assert float(jnp.linalg.norm(t.vel_sp[:2])) <= PX4.MPC_XY_VEL_MAX * (1 + 1e-5)
    assert -PX4.MPC_Z_VEL_MAX_DN - 1e-5 <= float(t.vel_sp[2]) <= PX4.MPC_Z_VEL_MAX_UP + 1e-5
    # Tilt limit on the thrust setpoint and on the attitude setpoint's body z axis.
    thr = np.asarray(t.thr_sp, np.float64)
    tilt = math.degrees(math.acos(thr[2] / np.linalg.norm(thr)))
    assert tilt <= PX4.MPC_TILTMAX_AIR + 1e-3
    assert math.degrees(math.acos(min(1.0, float(t.R_sp[2, 2])))) <= PX4.MPC_TILTMAX_AIR + 1e-3
    # Thrust limits (normalised) and body-rate limits.
    assert np.linalg.norm(thr) <= PX4.MPC_THR_MAX + 1e-5
    assert np.linalg.norm(thr) >= PX4.MPC_THR_MIN * math.cos(math.radians(PX4.MPC_TILTMAX_AIR)) - 1e-5
    lim = np.radians([PX4.MC_ROLLRATE_MAX, PX4.MC_PITCHRATE_MAX, PX4.MC_YAWRATE_MAX])
    assert np.all(np.abs(np.asarray(t.rate_sp)) <= lim * (1 + 1e-5))
    assert float(jnp.abs(jnp.clip(cs.vel_int[2], -9.81, 9.81) - cs2.vel_int[2])) <= 2.0 * 0.01 * 30 + 1e-4


def test_closed_loop_step_respects_speed_limits_and_converges():
    veh = PX4_SIH
    pol = PX4CascadePolicy(veh)
    x0 = hover_state(veh)
    far = ref.hover(jnp.array([40.0, 30.0, 25.0]), 0.0, 1001)  # 10 s towards a far point
    ro = rollout_jit(Quadrotor(veh), pol, x0, far)
    v = np.asarray(ro.xs.v)
    assert np.max(np.linalg.norm(v[:, :2], axis=1)) <= PX4.MPC_XY_VEL_MAX * 1.05
    assert np.max(v[:, 2]) <= PX4.MPC_Z_VEL_MAX_UP * 1.05
    down = ref.hover(jnp.array([0.0, 0.0, -20.0]), 0.0, 1001)
    ro = rollout_jit(Quadrotor(veh), pol, x0, down)
    assert np.min(np.asarray(ro.xs.v)[:, 2]) >= -PX4.MPC_Z_VEL_MAX_DN * 1.05
    tilt = np.degrees(np.arccos(np.clip(np.asarray(ro.xs.R)[:, 2, 2], -1, 1)))
    assert np.max(tilt) <= PX4.MPC_TILTMAX_AIR + 2.0
    step = ref.hover(jnp.array([1.0, -1.0, 0.5]), 0.8, 1001)
    ro = rollout_jit(Quadrotor(veh), pol, x0, step)
    np.testing.assert_allclose(ro.xs.p[-1], [1.0, -1.0, 0.5], atol=0.05)
    assert float(geo.yaw_of(ro.xs.R[-1])) == pytest.approx(0.8, abs=0.02)
