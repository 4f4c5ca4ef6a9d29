"""The quadrotor model f_q (planner.quadrotor), its parameters and the rotation helpers."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64
from px4capture import SHARED
from scipy.spatial.transform import Rotation

from planner import geometry as geo
from planner.params import CRAZYFLIE, HUMMINGBIRD, PX4_SIH, PX4CascadeParams, QuadParams
from planner.quadrotor import QuadState, hover_state, n_substeps, step, u_hover

PARAM_LIST = SHARED / "px4-capture" / "main" / "param_list.json"


# ------------------------------------------------------------------ parameters


def test_presets_copy_rotorpy_and_sih_numbers():
    from rotorpy.vehicles.crazyflie_params import quad_params as cf
    from rotorpy.vehicles.hummingbird_params import quad_params as hb

    for preset, qp in ((HUMMINGBIRD, hb), (CRAZYFLIE, cf)):
        assert preset.mass == qp["mass"]
        assert preset.inertia == (qp["Ixx"], qp["Iyy"], qp["Izz"])
        assert preset.tau_thrust == qp["tau_m"]
        c_max = 4 * qp["k_eta"] * qp["rotor_speed_max"] ** 2 / qp["mass"]
        assert preset.c_max == pytest.approx(c_max, rel=1e-12)
        assert preset.c_min == 4 * qp["k_eta"] * qp["rotor_speed_min"] ** 2 / qp["mass"]
    assert HUMMINGBIRD.c_max == pytest.approx(100.26, abs=0.01)

    sih = {k: v["value"] for k, v in json.loads(PARAM_LIST.read_text()).items()}
    assert PX4_SIH.mass == pytest.approx(sih["SIH_MASS"])
    assert PX4_SIH.inertia == pytest.approx((sih["SIH_IXX"], sih["SIH_IYY"], sih["SIH_IZZ"]))
    assert PX4_SIH.c_max == pytest.approx(4 * sih["SIH_T_MAX"] / sih["SIH_MASS"])
    assert PX4_SIH.tau_thrust == pytest.approx(sih["SIH_T_TAU"])
    assert PX4_SIH.drag == pytest.approx(sih["SIH_KDV"])
    assert PX4_SIH.rate_max == (6 * math.pi,) * 3


def test_params_are_hashable_static_jit_arguments():
    assert len({HUMMINGBIRD, CRAZYFLIE, PX4_SIH, dataclasses.replace(PX4_SIH)}) == 3
    f = jax.jit(step, static_argnums=(0, 3))
    x = hover_state(PX4_SIH)
    out = f(PX4_SIH, x, u_hover(PX4_SIH), 0.01)
    np.testing.assert_allclose(out.p, x.p, atol=1e-6)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"mass": -1.0}, "mass"),
        ({"tau_rate": -0.1}, "lag"),
        ({"c_max": 5.0}, "thrust limits"),
        ({"rate_max": (1.0, 2.0)}, "rate_max"),
        ({"drag": float("nan")}, "drag"),
        ({"mass": "heavy"}, "mass"),
    ],
)
def test_bad_quad_params_raise_one_line_errors(kw, match):
    with pytest.raises(ValueError, match=match):
        QuadParams(**kw)


def test_ideal_switches_every_imperfection_off():
    p = PX4_SIH.ideal()
    assert (p.tau_thrust, p.tau_rate, p.drag) == (0.0, 0.0, 0.0)
    assert p.c_max == math.inf and p.c_min == -math.inf and p.rate_max == (math.inf,) * 3
    assert p.mass == PX4_SIH.mass


def test_px4_params_from_vehicle_mapping():
    values = {k: v["value"] for k, v in json.loads(PARAM_LIST.read_text()).items()}
    got = PX4CascadeParams.from_mapping(values, strict=True)
    want = PX4CascadeParams()
    for name in PX4CascadeParams.names():  # the SITL runs v1.16 defaults (float32 on the wire)
        assert getattr(got, name) == pytest.approx(getattr(want, name), rel=1e-6), name
    assert PX4CascadeParams.from_mapping({"MPC_XY_P": 0.5}).MPC_XY_P == 0.5
    with pytest.raises(KeyError, match="MPC_Z_P"):
        PX4CascadeParams.from_mapping({"MPC_XY_P": 0.5}, strict=True)
    with pytest.raises(ValueError, match="MPC_THR_HOVER"):
        PX4CascadeParams.from_mapping({"MPC_THR_HOVER": "x"})
    with pytest.raises(ValueError, match="MPC_THR_HOVER"):
        PX4CascadeParams.from_mapping({"MPC_THR_HOVER": 1.5})
    with pytest.raises(TypeError, match="mapping"):
        PX4CascadeParams.from_mapping([("MPC_XY_P", 1.0)])


# ------------------------------------------------------------------ geometry


def test_quaternion_and_rotation_helpers_match_scipy():
    rng = np.random.default_rng(1)
    with enable_x64():
        for _ in range(20):
            r = Rotation.random(random_state=rng)
            R = r.as_matrix()
            x, y, z, w = r.as_quat()
            q = jnp.array([w, x, y, z])
            np.testing.assert_allclose(geo.quat_to_rot(q), R, atol=1e-12)
            q2 = np.asarray(geo.rot_to_quat(jnp.asarray(R)))
            np.testing.assert_allclose(q2 * np.sign(q2[0]), np.asarray(q) * np.sign(w), atol=1e-12)
            r2 = Rotation.random(random_state=rng)
            x2, y2, z2, w2 = r2.as_quat()
            prod = geo.quat_to_rot(geo.quat_mul(q, jnp.array([w2, x2, y2, z2])))
            np.testing.assert_allclose(prod, R @ r2.as_matrix(), atol=1e-12)
            phi = rng.normal(size=3)
            np.testing.assert_allclose(
                geo.expm_so3(jnp.asarray(phi)), Rotation.from_rotvec(phi).as_matrix(), atol=1e-12
            )
            a, b = rng.normal(size=3), rng.normal(size=3)
            np.testing.assert_allclose(geo.hat(jnp.asarray(a)) @ b, np.cross(a, b), atol=1e-12)
            np.testing.assert_allclose(geo.vee(geo.hat(jnp.asarray(a))), a, atol=1e-12)
            np.testing.assert_allclose(
                geo.mul_hat(jnp.asarray(R), jnp.asarray(a)), R @ geo.hat(jnp.asarray(a)), atol=1e-12
            )
            psi = rng.uniform(-3, 3)
            assert float(geo.yaw_of(geo.rot_z(jnp.asarray(psi)))) == pytest.approx(psi, abs=1e-12)
    assert float(geo.wrap_angle(jnp.float32(3 * math.pi / 2))) == pytest.approx(-math.pi / 2, abs=1e-6)


def test_geometry_runs_on_trailing_batches():
    rng = np.random.default_rng(2)
    Rs = Rotation.random(5, random_state=rng).as_matrix().astype(np.float32)
    ws = rng.normal(size=(5, 3)).astype(np.float32)
    soa = geo.matvec(jnp.moveaxis(Rs, 0, -1), jnp.moveaxis(ws, 0, -1))
    np.testing.assert_allclose(
        np.moveaxis(np.asarray(soa), -1, 0), np.einsum("bij,bj->bi", Rs, ws), rtol=1e-5, atol=1e-6
    )
    orth = geo.orthonormalize(jnp.moveaxis(Rs * 1.01, 0, -1))
    np.testing.assert_allclose(np.moveaxis(np.asarray(orth), -1, 0), Rs, atol=1e-5)


# ------------------------------------------------------------------ dynamics


@pytest.mark.parametrize("params", [HUMMINGBIRD, CRAZYFLIE, PX4_SIH, PX4_SIH.ideal()])
def test_hover_is_an_equilibrium(params):
    x = hover_state(params, (1.0, -2.0, 3.0), 0.7)
    u = u_hover(params)
    f = jax.jit(lambda x: jax.lax.fori_loop(0, 300, lambda i, x: step(params, x, u, 0.01), x))
    x300 = f(x)
    for a, b in zip(x300, x):
        np.testing.assert_allclose(a, b, atol=2e-6)


def test_exact_lag_and_saturation():
    p = dataclasses.replace(PX4_SIH, drag=0.0)
    x = hover_state(p)
    dt = 0.01
    x1 = step(p, x, jnp.array([15.0, 1.0, -2.0, 0.5], jnp.float32), dt)
    a = math.exp(-dt / p.tau_thrust)
    assert float(x1.c) == pytest.approx(15.0 + (p.gravity - 15.0) * a, rel=1e-6)
    np.testing.assert_allclose(x1.w, np.array([1.0, -2.0, 0.5]) * (1 - math.exp(-dt / p.tau_rate)), rtol=1e-5)
    # Saturation: beyond c_max and the rate limit, and below c_min.
    x2 = step(p, x, jnp.array([500.0, 100.0, -100.0, 0.0], jnp.float32), 10.0)
    assert float(x2.c) == pytest.approx(p.c_max, rel=1e-5)
    np.testing.assert_allclose(x2.w[:2], [6 * math.pi, -6 * math.pi], rtol=1e-5)
    x3 = step(p, x, jnp.array([-50.0, 0.0, 0.0, 0.0], jnp.float32), 10.0)
    assert float(x3.c) == pytest.approx(p.c_min, abs=1e-5)
    # No lag: the actual values are the (saturated) command at once.
    x4 = step(p.ideal(), x, jnp.array([15.0, 1.0, -2.0, 0.5], jnp.float32), dt)
    assert float(x4.c) == 15.0
    np.testing.assert_allclose(x4.w, [1.0, -2.0, 0.5])


def test_substeps_follow_the_shortest_lag():
    assert n_substeps(PX4_SIH, 0.01) == 1
    assert n_substeps(HUMMINGBIRD, 0.01) == 2
    assert n_substeps(PX4_SIH.ideal(), 0.01) == 1


def test_rk4_matches_closed_form_solutions():
    with enable_x64():
        p = dataclasses.replace(PX4_SIH.ideal(), drag=0.5)
        R0 = jnp.asarray(Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix())
        x = QuadState(p=jnp.zeros(3), v=jnp.array([1.0, -2.0, 0.5]), R=R0, c=jnp.asarray(0.0), w=jnp.zeros(3))
        w = jnp.array([0.4, -1.1, 2.0])
        u = jnp.concatenate([jnp.zeros(1), w])
        xs = jax.lax.fori_loop(0, 100, lambda i, x: step(p, x, u, 0.01), x)
        t = 1.0
        # Constant body rates: R(t) = R0 exp(t [w]x).
        np.testing.assert_allclose(xs.R, R0 @ geo.expm_so3(t * w), atol=1e-9)
        # Zero thrust, linear drag k: v(t) = v_inf + (v0 - v_inf) e^{-kt}, v_inf = g / k.
        k = p.drag / p.mass
        g = np.array([0.0, 0.0, -p.gravity])
        v_inf = g / k
        v_t = v_inf + (np.array(x.v) - v_inf) * math.exp(-k * t)
        p_t = v_inf * t + (np.array(x.v) - v_inf) * (1 - math.exp(-k * t)) / k
        np.testing.assert_allclose(xs.v, v_t, atol=1e-9)
        np.testing.assert_allclose(xs.p, p_t, atol=1e-9)


def test_attitude_stays_on_so3_under_fast_rotation():
    p = PX4_SIH
    x = hover_state(p)
    u = jnp.array([12.0, 9.0, -7.0, 11.0], jnp.float32)
    xs = jax.jit(lambda x: jax.lax.fori_loop(0, 2000, lambda i, x: step(p, x, u, 0.01), x))(x)
    R = np.asarray(xs.R, np.float64)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-5)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-5)


def test_step_rejects_bad_dt():
    with pytest.raises(ValueError, match="dt"):
        step(PX4_SIH, hover_state(PX4_SIH), u_hover(PX4_SIH), 0.0)
    with pytest.raises(ValueError, match="shape"):
        hover_state(PX4_SIH, (0.0, 0.0))
