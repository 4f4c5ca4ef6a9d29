"""The learned tracking penalty: input layout, checkpoint format, compatibility and domain checks,
and the shipped checkpoints (planner.features, planner.penalty, groundstation.storage.penalty_io)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from groundstation.storage import penalty_io as pio
from planner import dataset as dsm
from planner import features as ft
from planner import geometry as geo
from planner import lissajous as liss
from planner import penalty as pen
from planner import polynomials as poly
from planner import quadrotor as quad
from planner import training as tr
from planner.params import CRAZYFLIE, HUMMINGBIRD, PX4_SIH, SE3Gains
from planner.px4_cascade import PX4CascadePolicy
from planner.se3 import SE3Policy

N, DT = 300, 0.01
featurize = jax.jit(ft.featurize, static_argnums=0)  # eager jnp compiles every op: slow


def _cfg(n_sets=4, **kw):
    return dsm.DatasetConfig(n_sets=n_sets, refs_per_set=4, chunk=16, **kw)


@pytest.fixture(scope="module")
def tiny():
    """A tiny rho-free penalty fitted on 16 rollouts (SE(3), hummingbird) and its data."""
    train = dsm.generate(_cfg(), seed=11)
    test = dsm.generate(_cfg(), seed=12)
    spec = tr.PenaltySpec(hidden=(16,), flown_hidden=(8,))
    out = tr.fit_penalty(
        train, test, spec, tr.TrainConfig(batch=8, max_steps=20, eval_every=10, warmup=2), code_version="test"
    )
    return out.penalty, train


def _sample(ds, i):
    x0 = jax.tree_util.tree_map(lambda a: a[i], dsm._x0_slice(ds, 0, ds.size))
    return x0, dsm.references(ds, i, i + 1)[0]


def _mj_ref(amplitudes=(0.5, 0.4, 0.3, 1.0)):
    w = liss.lissajous_waypoints(jnp.asarray(amplitudes))
    return poly.sample(poly.min_jerk(w), DT, N).r


# ------------------------------------------------------------------------------ features


def test_relative_layout_is_translation_and_yaw_invariant():
    layout = ft.FeatureLayout()
    ref = _mj_ref()
    x0 = quad.QuadState(
        p=ref[0, :3] + jnp.array([0.03, -0.02, 0.01]),
        v=jnp.array([0.1, 0.0, -0.05]),
        R=geo.rot_z(jnp.float32(0.05)),
        c=jnp.float32(9.81),
        w=jnp.zeros(3),
    )
    mu = featurize(layout, x0, ref)
    assert mu.shape == (layout.size,) == (864,)
    # Move and turn the whole problem about z: same closed loop, same input.
    psi, shift = 0.7, jnp.array([3.0, -2.0, 1.5])
    Rz = geo.rot_z(jnp.float32(psi))
    rot = lambda a: a @ Rz.T
    ref2 = (
        ref.at[:, 0:3]
        .set(rot(ref[:, 0:3]) + shift)
        .at[:, 3:6]
        .set(rot(ref[:, 3:6]))
        .at[:, 6:9]
        .set(rot(ref[:, 6:9]))
        .at[:, 9:12]
        .set(rot(ref[:, 9:12]))
        .at[:, 12]
        .add(psi)
    )
    x02 = quad.QuadState(p=Rz @ x0.p + shift, v=Rz @ x0.v, R=Rz @ x0.R, c=x0.c, w=x0.w)
    np.testing.assert_allclose(featurize(layout, x02, ref2), mu, atol=2e-5)
    # ... whereas the paper's raw layout changes.
    raw = ft.FeatureLayout(kind="paper_raw")
    assert raw.size == 1204
    assert not np.allclose(featurize(raw, x02, ref2), featurize(raw, x0, ref))


def test_featurize_rejects_wrong_horizon():
    with pytest.raises(ft.FeatureError, match="shape"):
        ft.featurize(ft.FeatureLayout(), quad.hover_state(HUMMINGBIRD), jnp.zeros((200, 14)))
    with pytest.raises(ft.FeatureError, match="multiple"):
        ft.FeatureLayout(N=300, stride=7)


# ------------------------------------------------------------------------------ checkpoints


def test_checkpoint_round_trips_bit_exactly(tiny, tmp_path):
    p, train = tiny
    jp, mp = pio.save_penalty(p, tmp_path / "ck")
    q = pio.load_penalty(tmp_path / "ck")
    assert q.meta == p.meta
    a = jax.tree_util.tree_leaves((p.cost_params, p.flown_params))
    b = jax.tree_util.tree_leaves((q.cost_params, q.flown_params))
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        assert x.dtype == y.dtype == np.float16 and x.shape == y.shape
        assert np.array_equal(np.asarray(x).view(np.uint16), np.asarray(y).view(np.uint16))
    pio.save_penalty(q, tmp_path / "again")
    assert (tmp_path / "again.json").read_bytes() == jp.read_bytes()
    assert (tmp_path / "again.msgpack").read_bytes() == mp.read_bytes()
    x0, ref = _sample(train, 3)
    g = lambda pp: float(jax.jit(lambda a, b: pp.g_hat(a, b, 10.0))(x0, ref))
    assert g(q) == g(p)


def test_rho_free_penalty_is_rho_E_plus_U(tiny):
    p, train = tiny
    x0, ref = _sample(train, 5)
    E, U = (float(x) for x in jax.jit(lambda a, b: (p.E_hat(a, b), p.U_hat(a, b)))(x0, ref))
    g = jax.jit(lambda a, b: jnp.stack([p.g_hat(a, b, rho) for rho in (1.0, 10.0, 100.0)]))(x0, ref)
    for gr, rho in zip(np.asarray(g), (1.0, 10.0, 100.0)):
        assert float(gr) == pytest.approx(rho * E + U, rel=1e-5)


def test_mismatched_checkpoint_is_refused_with_the_field(tiny, tmp_path):
    p, _ = tiny
    pio.save_penalty(p, tmp_path / "ck")
    ok = pio.load_penalty(
        tmp_path / "ck",
        system="quadrotor",
        policy=SE3Policy(params=HUMMINGBIRD),
        vehicle=HUMMINGBIRD,
        rho=10.0,
        N=300,
        dt=0.01,
    )
    assert ok.meta.policy == "se3"
    cases = [
        (dict(vehicle=CRAZYFLIE), "vehicle"),
        (dict(vehicle=dataclasses.replace(HUMMINGBIRD, tau_rate=0.02)), "vehicle_params.tau_rate"),
        (dict(policy=PX4CascadePolicy(params=HUMMINGBIRD)), "policy"),
        (dict(policy=SE3Policy(params=HUMMINGBIRD, gains=SE3Gains(kp=(5.0, 5.0, 15.0)))), "policy_gains.kp"),
        (dict(rho=1000.0), "rho"),
        (dict(N=200), "N"),
        (dict(dt=0.02), "dt"),
        (dict(system="unicycle"), "system"),
    ]
    for kw, field in cases:
        with pytest.raises(pen.PenaltyMismatch) as e:
            pio.load_penalty(tmp_path / "ck", **kw)
        assert e.value.field == field
        assert field in str(e.value) and "checkpoint has" in str(e.value)


def test_per_rho_penalty_refuses_an_untrained_rho(tiny):
    p, _ = tiny
    meta = dataclasses.replace(p.meta, mode="per_rho", rhos=(1.0, 10.0))
    q = pen.LearnedPenalty(meta=meta, cost_params=(p.cost_params[0], p.cost_params[0]), flown_params=p.flown_params)
    with pytest.raises(pen.PenaltyMismatch, match="rho"):
        pen.check_compatible(q.meta, rho=3.0)
    assert pen.check_rho(q.meta, 10.0) == 1


def test_missing_or_corrupt_checkpoint_is_a_checkpoint_error(tiny, tmp_path):
    p, _ = tiny
    with pytest.raises(pio.CheckpointError, match="not found"):
        pio.load_penalty(tmp_path / "nothing")
    jp, mp = pio.save_penalty(p, tmp_path / "ck")
    mp.write_bytes(mp.read_bytes()[:100])
    with pytest.raises(pio.CheckpointError):
        pio.load_penalty(tmp_path / "ck")
    jp2, mp2 = pio.save_penalty(p, tmp_path / "ck2")
    jp2.write_text(jp2.read_text().replace('"hidden": [\n  16\n ]', '"hidden": [\n  17\n ]'))
    with pytest.raises(pio.CheckpointError, match="shape"):
        pio.load_penalty(tmp_path / "ck2")


# ------------------------------------------------------------------------------ domain


def test_out_of_domain_input_is_flagged_with_the_feature(tiny):
    p, train = tiny
    x0, ref = _sample(train, 0)
    assert p.domain_report(x0, ref).in_domain
    big = _mj_ref((3.0, 0.2, 0.2, 0.5))  # x amplitude 3 m: far outside [-0.65, 0.65]
    rep = p.domain_report(quad.hover_state(HUMMINGBIRD, big[0, :3]), big)
    assert not rep.in_domain
    names = {v.feature for v in rep.violations}
    assert "extent_x" in names and "max_speed" in names
    assert "extent_x" in rep.message()
    off = quad.hover_state(HUMMINGBIRD, ref[0, :3] + jnp.array([1.0, 0.0, 0.0]))
    rep2 = p.domain_report(off, ref)
    assert "pos_offset" in {v.feature for v in rep2.violations}


# ------------------------------------------------------------------------------ shipped checkpoints

SHIPPED = [
    ("se3", SE3Policy(params=HUMMINGBIRD), HUMMINGBIRD),
    ("px4_cascade", PX4CascadePolicy(params=PX4_SIH), PX4_SIH),
]


@pytest.mark.parametrize("name,policy,vehicle", SHIPPED, ids=[s[0] for s in SHIPPED])
def test_shipped_checkpoint_loads_and_matches(name, policy, vehicle):
    p = pio.load_shipped("quadrotor", policy, vehicle, N=300, dt=0.01, rho=10.0)
    assert (p.meta.policy, p.meta.vehicle, p.meta.system) == (name, vehicle.name, "quadrotor")
    assert p.meta.code_version != "unknown"
    assert len(p.meta.metrics) >= 4
    assert max(m.rho for m in p.meta.metrics) / min(m.rho for m in p.meta.metrics) >= 100
    for m in p.meta.metrics:
        assert m.spearman >= 0.95 and m.r2 >= 0.9, m
    path = pio.shipped_path("quadrotor", name, vehicle.name)
    with pytest.raises(pen.PenaltyMismatch, match="vehicle"):
        pio.load_penalty(path, vehicle=CRAZYFLIE)
    with pytest.raises(pio.CheckpointError, match="not found"):
        pio.load_shipped("quadrotor", policy, CRAZYFLIE)  # no shipped crazyflie penalty


@pytest.mark.parametrize("name,policy,vehicle", SHIPPED, ids=[s[0] for s in SHIPPED])
def test_gradient_points_towards_easier_references(name, policy, vehicle):
    """Along blend(min-jerk, polynomial, alpha) the sign of d g_hat / d alpha (autodiff through
    the network w.r.t. the reference) is the sign of the TRUE cost's slope (closed-loop rollouts)
    wherever the true cost changes clearly (> 10 % per 0.1 of alpha). For SE(3) (the paper's
    set-up) the minimum-jerk end is the easy one: d/dalpha g_hat > 0 on [0.25, 0.75]. For PX4's
    cascade a blend with the polynomial's leading velocity feed-forward is easier than minimum
    jerk (the cascade lags), and the penalty must say so too."""
    from planner import rollout as ro

    system, pol, _ = dsm.make_system_policy("quadrotor", name, vehicle.name)
    p = pio.load_shipped("quadrotor", policy, vehicle)
    g = lambda x0, mj, pl, al: p.g_hat(x0, (1 - al) * mj + al * pl, 10.0)
    dg = jax.jit(jax.vmap(jax.grad(g, argnums=3), in_axes=(None, None, None, 0)))
    grad_ref = jax.jit(jax.grad(lambda x0, r: p.g_hat(x0, r, 10.0), argnums=1))
    grid = jnp.linspace(0.0, 1.0, 11)
    mids = 0.5 * (grid[1:] + grid[:-1])
    checked = 0
    for a in liss.sample_amplitudes(jax.random.PRNGKey(5), 4):
        w = liss.lissajous_waypoints(a)
        mj = poly.sample(poly.min_jerk(w), DT, N).r
        pl = poly.sample(poly.piecewise_linear(w), DT, N).r
        x0 = quad.hover_state(vehicle, mj[0, :3], mj[0, 12])
        refs = (1 - grid)[:, None, None] * mj + grid[:, None, None] * pl
        x0s = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (11,) + v.shape), x0)
        out = ro.rollout_batch_jit(system, pol, x0s, refs)
        g_true = np.asarray(10.0 * out.E + out.U)
        d_true = np.diff(g_true)
        d_hat = np.asarray(dg(x0, mj, pl, mids))
        assert np.all(np.isfinite(d_hat))
        clear = np.abs(d_true) > 0.1 * g_true[:-1]
        assert np.all(np.sign(d_hat[clear]) == np.sign(d_true[clear])), (a, d_true, d_hat)
        checked += int(clear.sum())
        if name == "se3":
            assert np.all(np.asarray(dg(x0, mj, pl, jnp.array([0.25, 0.5, 0.75]))) > 0)
        gr = grad_ref(x0, 0.5 * (mj + pl))
        assert gr.shape == (N + 1, 14) and bool(jnp.all(jnp.isfinite(gr)))
    assert checked >= 16
