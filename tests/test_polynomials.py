"""planner.polynomials and planner.lissajous: minimum-jerk, piecewise-linear, sampling and
constraint maps, Lissajous waypoint sets."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner import lissajous as lj
from planner import polynomials as pp

SETTINGS = settings(max_examples=10, deadline=None, derandomize=True)


@st.composite
def waypoint_sets(draw, max_segments=4):
    n_seg = draw(st.sampled_from([1, max_segments]))  # few shapes: few compilations
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    h = rng.uniform(0.3, 2.0, n_seg)
    t = np.concatenate([[rng.uniform(-1.0, 1.0)], h]).cumsum()
    p = rng.uniform(-2.0, 2.0, (n_seg + 1, 3))
    yaw = rng.uniform(-math.pi, math.pi, n_seg + 1)
    return pp.Waypoints(t=t.astype(np.float32), p=p.astype(np.float32), yaw=yaw.astype(np.float32))


def _values(w):
    return np.concatenate([np.asarray(w.p), np.asarray(w.yaw)[:, None]], axis=1)


def _ends(poly, d):
    """d-th time derivatives (4, S, 2) at s = 0 and s = 1 of every segment, computed in float64
    numpy from the coefficients (independently of planner.polynomials' basis code)."""
    c = np.asarray(poly.coefficients, np.float64)
    h = np.diff(np.asarray(poly.breaks, np.float64))
    K = c.shape[-1]
    fac = np.array([math.perm(k, d) if k >= d else 0 for k in range(K)], np.float64)
    at0 = c[..., d] * fac[d] if d < K else np.zeros(c.shape[:2])
    at1 = (c * fac).sum(-1)
    return np.stack([at0, at1], -1) / h[None, :, None] ** d


def _bound(poly, d):
    """An upper bound on |d-th derivative|: for float32 tolerances."""
    c = np.abs(np.asarray(poly.coefficients, np.float64)).max()
    h = np.diff(np.asarray(poly.breaks, np.float64)).min()
    return max(1.0, c * 6 * math.perm(5, min(d, 5)) / h**d)


_min_jerk = jax.jit(pp.min_jerk)
_evaluate = jax.jit(pp.evaluate)
_jerk_cost = jax.jit(pp.jerk_cost)
_affine = jax.jit(pp.affine_parametrisation, static_argnames=("continuity", "rest_ends", "order"))
_constraints = jax.jit(pp.constraint_matrix, static_argnames=("continuity", "rest_ends", "order"))
_piecewise_linear = jax.jit(pp.piecewise_linear)
_sampling_map = jax.jit(pp.sampling_map, static_argnums=(2,))  # dt traced, N static
_sample = jax.jit(pp.sample, static_argnums=(2,))


def _rest_to_rest(w):
    """Per segment the rest-to-rest quintic 10 s^3 - 15 s^4 + 6 s^5 between the waypoints:
    passes them, v = a = 0 at every knot (so C^2 with rest ends), but not minimum jerk."""
    vals = _values(w)
    shape = np.array([0, 0, 0, 10, -15, 6], np.float32)
    coef = np.zeros((4, w.n_segments, 6), np.float32)
    coef[:, :, 0] = vals[:-1].T
    coef += (vals[1:] - vals[:-1]).T[:, :, None] * shape
    return pp.PiecewisePoly(breaks=jnp.asarray(w.t), coefficients=jnp.asarray(coef))


@SETTINGS
@given(waypoint_sets())
def test_min_jerk_interpolates_rests_and_is_c4(w):
    poly = _min_jerk(w)
    r = np.asarray(_evaluate(poly, w.t))
    np.testing.assert_allclose(r[:, 0:3], w.p, atol=1e-4)
    np.testing.assert_allclose(r[:, 12], w.yaw, atol=1e-4)
    for d in (1, 2):  # at rest at both ends, all four dimensions
        ends = _ends(poly, d)
        assert np.abs(ends[:, 0, 0]).max() < 1e-5 * _bound(poly, d)
        assert np.abs(ends[:, -1, 1]).max() < 1e-5 * _bound(poly, d)
    # Continuity of p, v, a (imposed) and of jerk and snap (optimality, not imposed).
    for d in range(5):
        ends = _ends(poly, d)
        np.testing.assert_allclose(
            ends[:, :-1, 1], ends[:, 1:, 0], atol=1e-5 * _bound(poly, d), err_msg=f"derivative {d}"
        )
    # The crackle (5th derivative) is not continuous in general: the check above can fail.
    if w.n_segments > 1:
        ends = _ends(poly, 5)
        assert np.abs(ends[:, :-1, 1] - ends[:, 1:, 0]).max() > 1e-2 * np.abs(ends).max()


@SETTINGS
@given(waypoint_sets(), st.integers(0, 2**31 - 1))
def test_min_jerk_has_least_jerk_among_interpolants(w, seed):
    poly = _min_jerk(w)
    j_min = float(_jerk_cost(poly))
    # Same constraints (waypoints, rest ends, C^2): min-jerk + a random null-space perturbation.
    c_p, Z = _affine(w, continuity=2, rest_ends=True)
    np.testing.assert_allclose(c_p, poly.coefficients, atol=1e-3 * float(jnp.abs(c_p).max()))
    rng = np.random.default_rng(seed)
    A, b = _constraints(w, continuity=2, rest_ends=True)
    for scale in (1e-2, 1.0):
        xi = jnp.asarray(scale * rng.standard_normal((4, Z.shape[1])), jnp.float32)
        coef = c_p.reshape(4, -1) + xi @ Z.T
        np.testing.assert_allclose(coef @ A.T, b, atol=1e-3 * (1 + float(jnp.abs(coef).max())))
        other = pp.PiecewisePoly(w.t, coef.reshape(c_p.shape))
        assert float(_jerk_cost(other)) >= j_min * (1 - 1e-4)
    assert float(_jerk_cost(_rest_to_rest(w))) >= j_min * (1 - 1e-4)
    if w.n_segments > 1:  # with interior knots the rest-to-rest spline is strictly worse
        assert float(_jerk_cost(_rest_to_rest(w))) > j_min * 1.01


def test_jerk_cost_matrix_matches_quadrature():
    w = pp.Waypoints(t=[0.0, 0.4, 1.5, 2.0], p=[[0, 0, 0], [1, -1, 0.5], [0.3, 2, -1], [0, 0, 1]], yaw=[0, 1, -1, 0.5])
    poly = pp.min_jerk(w)
    t = np.linspace(0.0, 2.0, 40001)
    r = np.asarray(pp.evaluate(poly, jnp.asarray(t, jnp.float32)), np.float64)
    jerk_xyz = np.trapezoid(np.sum(r[:, 9:12] ** 2, axis=1), t)
    assert float(pp.jerk_cost(poly, dims=(0, 1, 2))) == pytest.approx(jerk_xyz, rel=1e-3)


def test_evaluate_derivatives_are_exact():
    w = pp.Waypoints(
        t=[0.0, 0.75, 1.5, 2.25, 3.0],
        p=[[0, 0, 0], [0.6, 0.5, -0.4], [1.2, 0, 0], [0.6, -0.5, 0.4], [0, 0, 0]],
        yaw=[0, 1.5, 0, -1.5, 0],
    )
    poly = pp.min_jerk(w)
    t = jnp.linspace(0.01, 2.99, 37)
    r = pp.evaluate(poly, t)
    # Exact: autodiff through the polynomial in t.
    d_dt = jax.jit(jax.vmap(jax.jacfwd(lambda s: pp.evaluate(poly, s))))(t)
    np.testing.assert_allclose(d_dt[:, 0:9], r[:, 3:12], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(d_dt[:, 12], r[:, 13], rtol=1e-4, atol=1e-4)
    # Central finite differences (float32: h = 1e-3).
    h = 1e-3
    fd = (pp.evaluate(poly, t + h) - pp.evaluate(poly, t - h)) / (2 * h)
    np.testing.assert_allclose(fd[:, 0:9], r[:, 3:12], rtol=2e-3, atol=2e-2)
    np.testing.assert_allclose(fd[:, 12], r[:, 13], atol=2e-3)


def test_evaluate_clamps_outside_the_window():
    w = pp.Waypoints(t=[1.0, 2.0, 3.0], p=[[0, 0, 0], [1, 2, 3], [2, 0, 1]], yaw=[0.1, 0.2, 0.3])
    for poly in (pp.min_jerk(w), pp.piecewise_linear(w)):
        r = np.asarray(pp.evaluate(poly, jnp.array([0.0, 0.5, 3.5, 10.0])))
        np.testing.assert_allclose(r[:2, :3], [[0, 0, 0]] * 2, atol=1e-6)
        np.testing.assert_allclose(r[2:, :3], [[2, 0, 1]] * 2, atol=1e-5)
        np.testing.assert_allclose(r[:2, 12], 0.1, atol=1e-6)
        np.testing.assert_allclose(r[2:, 12], 0.3, atol=1e-6)
        assert np.all(r[:, 3:12] == 0) and np.all(r[:, 13] == 0)


@SETTINGS
@given(waypoint_sets())
def test_piecewise_linear_interpolates_with_its_own_derivatives(w):
    poly = _piecewise_linear(w)
    vals = _values(w)
    r = np.asarray(_evaluate(poly, w.t))
    np.testing.assert_allclose(r[:, 0:3], w.p, atol=1e-5)
    np.testing.assert_allclose(r[:, 12], w.yaw, atol=1e-5)
    h = np.diff(np.asarray(w.t))
    mid = np.asarray(w.t[:-1]) + 0.3 * h
    rm = np.asarray(_evaluate(poly, mid))
    slope = (vals[1:] - vals[:-1]) / h[:, None]
    np.testing.assert_allclose(rm[:, 3:6], slope[:, :3], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(rm[:, 13], slope[:, 3], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(rm[:, 0:3], vals[:-1, :3] + 0.3 * (vals[1:, :3] - vals[:-1, :3]), atol=1e-4)
    assert np.all(rm[:, 6:12] == 0)


@SETTINGS
@given(waypoint_sets(max_segments=3))
def test_sampling_map_reproduces_evaluate(w):
    N = 64
    dt = 1.1 * float(w.t[-1] - w.t[0]) / N  # runs past the end: the last samples are clamped
    M = _sampling_map(w.t, dt, N)
    assert M.shape == ((N + 1) * 14, 4 * w.n_segments * 6)
    for poly in (_min_jerk(w), _piecewise_linear(w)):
        ref = _sample(poly, dt, N)
        got = pp.sample_reference(M, poly.coefficients)
        scale = float(jnp.abs(ref.r).max())
        np.testing.assert_allclose(got, ref.r, atol=1e-5 * max(1.0, scale))
    # Linear in any coefficients, not just interpolating ones.
    rng = np.random.default_rng(0)
    coef = jnp.asarray(rng.standard_normal((4, w.n_segments, 6)), jnp.float32)
    poly = pp.PiecewisePoly(w.t, coef)
    np.testing.assert_allclose(pp.sample_reference(M, coef), _sample(poly, dt, N).r, atol=1e-3)


def test_constraint_matrix_and_null_space():
    w = lj.lissajous_waypoints(jnp.array([0.5, -0.4, 0.3, 1.2]))
    poly = pp.min_jerk(w)
    c = poly.coefficients.reshape(4, -1)
    for cont in (2, 3, 4):
        A, b = pp.constraint_matrix(w, continuity=cont)
        assert A.shape == (2 * 4 + 4 + cont * 3, 24)
        np.testing.assert_allclose(c @ A.T, b, atol=2e-3)  # float32; rows up to 4! = 24
        assert pp.null_space_basis(A).shape == (24, 24 - A.shape[0])
    # C^4 with rest ends determines the quintic spline: nothing left to optimise.
    assert pp.affine_parametrisation(w, continuity=4)[1].shape == (24, 0)
    # A perturbation that breaks a waypoint violates the constraints.
    A, b = pp.constraint_matrix(w, continuity=2)
    bad = c.at[0, 0].add(0.1)
    assert float(jnp.abs(bad @ A.T - b).max()) > 0.05
    with pytest.raises(ValueError, match="continuity"):
        pp.constraint_matrix(w, continuity=5)


def test_min_jerk_is_jittable_linear_and_differentiable():
    w = lj.lissajous_waypoints(jnp.array([0.5, -0.4, 0.3, 1.2]))
    f = jax.jit(lambda p: pp.min_jerk(pp.Waypoints(w.t, p, w.yaw)).coefficients)
    np.testing.assert_allclose(f(w.p), pp.min_jerk(w).coefficients, atol=1e-5)
    G = pp.min_jerk_operator(w.t)  # coefficients of one dimension = G @ waypoint values
    jac = jax.jacfwd(f)(w.p)  # (4, S, K, W+1, 3)
    np.testing.assert_allclose(jac[0, :, :, :, 0].reshape(24, 5), G, atol=1e-5)
    np.testing.assert_allclose(jac[0, :, :, :, 1], 0.0, atol=1e-7)
    # vmap over a batch of waypoint sets.
    batch = lj.sample_waypoints(jax.random.PRNGKey(3), 4)
    coefs = jax.vmap(pp.min_jerk)(batch).coefficients
    assert coefs.shape == (4, 4, 4, 6)
    single = pp.min_jerk(jax.tree.map(lambda x: x[2], batch)).coefficients
    np.testing.assert_allclose(coefs[2], single, atol=1e-5)


def test_waypoints_reject_bad_input():
    with pytest.raises(ValueError, match="strictly increasing"):
        pp.Waypoints(t=[0.0, 1.0, 1.0], p=np.zeros((3, 3)), yaw=np.zeros(3))
    with pytest.raises(ValueError, match="strictly increasing"):
        pp.Waypoints(t=[0.0, 2.0, 1.0], p=np.zeros((3, 3)), yaw=np.zeros(3))
    with pytest.raises(ValueError, match="p must have shape"):
        pp.Waypoints(t=[0.0, 1.0], p=np.zeros((3, 3)), yaw=np.zeros(2))
    with pytest.raises(ValueError, match="at least 2"):
        pp.Waypoints(t=[0.0], p=np.zeros((1, 3)), yaw=np.zeros(1))
    with pytest.raises(ValueError, match="non-finite"):
        pp.Waypoints(t=[0.0, 1.0], p=[[0, 0, np.nan], [0, 0, 0]], yaw=np.zeros(2))


def test_lissajous_waypoints_follow_the_paper():
    a = jnp.array([0.6, -0.5, 0.4, 1.5])
    w = lj.lissajous_waypoints(a, offset=(1.0, 2.0, 3.0))
    np.testing.assert_allclose(w.t, [0, 0.75, 1.5, 2.25, 3.0], atol=1e-6)
    # quarter, half, three-quarter period
    np.testing.assert_allclose(w.p[1], [1.6, 1.5, 3.4], atol=1e-5)
    np.testing.assert_allclose(w.p[2], [2.2, 2.0, 3.0], atol=1e-5)
    np.testing.assert_allclose(w.p[3], [1.6, 2.5, 2.6], atol=1e-5)
    np.testing.assert_allclose(w.p[0], [1, 2, 3], atol=1e-6)
    np.testing.assert_allclose(w.p[-1], [1, 2, 3], atol=1e-5)
    np.testing.assert_allclose(w.yaw, [0, 1.5, 0, -1.5, 0], atol=1e-5)


def test_lissajous_amplitudes_are_symmetric_uniform_and_seeded():
    amps = np.asarray(lj.sample_amplitudes(jax.random.PRNGKey(0), 4000))
    bounds = np.asarray(lj.AMPLITUDE_BOUNDS)
    assert np.all(np.abs(amps) <= bounds)
    np.testing.assert_allclose(amps.mean(0) / bounds, 0.0, atol=0.05)  # symmetric
    np.testing.assert_allclose(np.abs(amps).max(0) / bounds, 1.0, atol=0.01)  # fills the interval
    np.testing.assert_allclose(amps.std(0) / bounds, 1 / math.sqrt(3), atol=0.02)  # uniform
    b1 = lj.sample_waypoints(jax.random.PRNGKey(7), 3)
    b2 = lj.sample_waypoints(jax.random.PRNGKey(7), 3)
    assert b1.p.shape == (3, 5, 3) and b1.t.shape == (3, 5)
    np.testing.assert_array_equal(b1.p, b2.p)
    assert not np.allclose(b1.p, lj.sample_waypoints(jax.random.PRNGKey(8), 3).p)


def test_lissajous_windows_chain_into_a_long_figure():
    amps = jnp.array([[0.5, 0.4, 0.3, 1.0], [-0.3, 0.2, -0.5, -1.0], [0.1, -0.5, 0.2, 0.5]])
    windows = lj.lissajous_windows(amps, t0=2.0)
    assert windows.t.shape == (3, 5)
    np.testing.assert_allclose(windows.t[:, 0], [2.0, 5.0, 8.0], atol=1e-6)
    long = lj.concatenate_windows(windows)
    assert long.t.shape == (13,) and long.p.shape == (13, 3)
    np.testing.assert_allclose(long.t, 2.0 + 0.75 * np.arange(13), atol=1e-5)
    np.testing.assert_allclose(long.p[4:9], windows.p[1], atol=1e-6)
    poly = _min_jerk(long)  # one plan through all windows
    np.testing.assert_allclose(_evaluate(poly, long.t)[:, :3], long.p, atol=1e-4)
    with pytest.raises(ValueError, match="consecutive"):
        lj.concatenate_windows(jax.tree.map(lambda x: x[::2], windows))


def test_piecewise_poly_rejects_bad_shapes():
    with pytest.raises(ValueError, match="coefficients must have shape"):
        pp.PiecewisePoly(breaks=[0.0, 1.0, 2.0], coefficients=np.zeros((4, 3, 6)))
    with pytest.raises(ValueError, match="strictly increasing"):
        pp.PiecewisePoly(breaks=[0.0, 2.0, 1.0], coefficients=np.zeros((4, 2, 6)))
