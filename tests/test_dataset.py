"""planner.dataset: reproducible, labelled by real closed-loop rollouts, saved with its config."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from groundstation.storage import penalty_io as pio
from planner import dataset as dsm
from planner import lissajous as liss
from planner import polynomials as poly
from planner import rollout as ro
from planner.cost import CostWeights


def _cfg(**kw):
    base = dict(n_sets=4, refs_per_set=4, chunk=16, p_time_scale=0.0, p_jitter=0.0)
    base.update(kw)
    return dsm.DatasetConfig(**base)


@pytest.fixture(scope="module")
def ds():
    return dsm.generate(_cfg(), seed=5)


def test_same_seed_same_data_other_seed_other_data(ds):
    again = dsm.generate(_cfg(), seed=5)
    for a, b in (
        (ds.E, again.E),
        (ds.U, again.U),
        (ds.coefficients, again.coefficients),
        (ds.flown, again.flown),
        (ds.x0["p"], again.x0["p"]),
    ):
        assert np.array_equal(a, b)
    other = dsm.generate(_cfg(), seed=6)
    assert not np.allclose(ds.E, other.E)


def test_labels_are_the_closed_loop_rollout(ds):
    system, policy, _ = dsm.make_system_policy("quadrotor", "se3", "hummingbird")
    refs = dsm.references(ds)
    x0s = dsm.x0_tree(ds.x0, "quadrotor")
    out = ro.rollout_batch_jit(system, policy, x0s, refs, CostWeights(ds.config.D))
    np.testing.assert_allclose(np.asarray(out.E), ds.E, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(out.U), ds.U, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(out.xs.p)[:, list(ds.config.flown_indices)], ds.flown, atol=1e-5)


def test_variants_min_jerk_polynomial_and_null_space_noise(ds):
    wps = liss.sample_waypoints(jax.random.PRNGKey(5), 4)
    v = ds.family["variant"]
    for s in range(4):
        w = poly.Waypoints(t=np.asarray(wps.t[s]), p=np.asarray(wps.p[s]), yaw=np.asarray(wps.yaw[s]))
        i_mj, i_pl = 4 * s, 4 * s + 1
        assert v[i_mj] == 0 and v[i_pl] == 1
        np.testing.assert_allclose(ds.coefficients[i_mj], np.asarray(poly.min_jerk(w).coefficients), atol=1e-5)
        np.testing.assert_allclose(ds.coefficients[i_pl], np.asarray(poly.piecewise_linear(w).coefficients), atol=1e-6)
        # Exact initial state on the two pure variants.
        np.testing.assert_allclose(ds.x0["p"][i_mj], np.asarray(w.p[0]), atol=1e-6)
    # Easy vs hard: minimum jerk is tracked far better than the non-smooth polynomial.
    assert np.all(ds.E[v == 0] < ds.E[v == 1])
    # Coefficient noise stays in the planner's space: the waypoints still hold (no jitter, no
    # time scaling in this config), whatever sigma.
    refs = np.asarray(dsm.references(ds))
    idx = [0, 75, 150, 225, 300]
    for i in np.nonzero((ds.family["sigma"] > 0) & (ds.family["alpha"] == 0))[0]:
        s = ds.family["set_index"][i]
        np.testing.assert_allclose(refs[i, idx, :3], np.asarray(wps.p[s]), atol=2e-4)


def test_dataset_file_round_trip(ds, tmp_path):
    path = pio.save_dataset(ds, tmp_path / "d.npz")
    back = pio.load_dataset(path)
    assert back.config == ds.config and back.seed == ds.seed
    for k in ds.x0:
        assert np.array_equal(back.x0[k], ds.x0[k])
    assert np.array_equal(back.E, ds.E) and np.array_equal(back.coefficients, ds.coefficients)
    with pytest.raises(pio.CheckpointError, match="not found"):
        pio.load_dataset(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(pio.CheckpointError):
        pio.load_dataset(tmp_path / "bad.npz")


def test_bad_config_is_a_clear_error():
    with pytest.raises(dsm.DatasetError, match="policy"):
        dsm.DatasetConfig(policy="lqr")
    with pytest.raises(dsm.DatasetError, match="vehicle"):
        dsm.DatasetConfig(vehicle="boeing")
    with pytest.raises(dsm.DatasetError, match="flown_stride"):
        dsm.DatasetConfig(flown_stride=7)
