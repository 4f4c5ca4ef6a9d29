"""planner.dataset's opt-in families: "wide" null-space references, the line to the exact-bound
optimum, and the line to a learned planner's optimum (data aggregation); and the trust radius that
a checkpoint carries (planner.dynamics_aware.trust_radius_for)."""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np
import pytest

from groundstation.storage import penalty_io as pio
from planner import dataset as dsm
from planner import dynamics_aware as da
from planner import lissajous as liss
from planner import penalty as pen
from planner import polynomials as poly


def _cfg(**kw):
    base = dict(
        n_sets=3,
        refs_per_set=5,
        chunk=16,
        p_time_scale=0.0,
        p_jitter=0.0,
        p_coef_noise=0.0,
        p_offset=0.0,
        exact_maxiter=8,
        exact_batch=2,
        exact_beta=(0.7, 1.2),
    )
    base.update(kw)
    return dsm.DatasetConfig(**base)


@pytest.fixture(scope="module")
def planner_penalty():
    return pio.load_shipped("quadrotor", "se3", "hummingbird")


@pytest.fixture(scope="module")
def ds(planner_penalty):
    cfg = _cfg(p_wide=0.0, exact_sets=1, planned_sets=1, planned_penalty=pen.fingerprint(planner_penalty))
    return dsm.generate(cfg, seed=11, penalty=planner_penalty)


def _basis(cfg, seed):
    wps = liss.sample_waypoints(jax.random.PRNGKey(seed), cfg.n_sets, T=cfg.period, n_waypoints=cfg.n_waypoints)
    nominal = poly.Waypoints(t=np.asarray(wps.t[0]), p=np.asarray(wps.p[0]), yaw=np.asarray(wps.yaw[0]))
    _, Z = poly.affine_parametrisation(nominal, continuity=2, rest_ends=True)
    return wps, np.asarray(Z, np.float32)


def _line_direction(ds, set_index):
    """Coefficient change from the set's minimum jerk (variant 0) of its free variants, / beta."""
    sel = np.flatnonzero(ds.family["set_index"] == set_index)
    mj = ds.coefficients[sel[0]].reshape(4, -1)
    free = sel[2:]
    beta = ds.family["beta"][free]
    dc = np.stack([ds.coefficients[i].reshape(4, -1) - mj for i in free])
    return free, beta, dc


def test_family_codes_follow_the_set_ranges(ds):
    fam, var, sets = ds.family["family"], ds.family["variant"], ds.family["set_index"]
    assert dsm.FAMILIES[2] == "exact_line" and dsm.FAMILIES[3] == "planned_line"
    assert np.all(fam[(var >= 2) & (sets == 0)] == 2)
    assert np.all(fam[(var >= 2) & (sets == 1)] == 3)
    assert np.all(fam[sets == 2] == 0) and np.all(fam[var < 2] == 0)
    assert np.all(np.isnan(ds.family["beta"][fam == 0]))


@pytest.mark.parametrize("set_index", [0, 1])
def test_line_samples_lie_on_one_line_through_the_solvers_optimum(ds, planner_penalty, set_index):
    free, beta, dc = _line_direction(ds, set_index)
    assert np.all((beta >= 0.7) & (beta <= 1.2))
    unit = dc / beta[:, None, None]
    # one direction (no coefficient noise in this config): every variant is beta times the optimum
    np.testing.assert_allclose(unit, np.broadcast_to(unit[0], unit.shape), rtol=2e-3, atol=2e-5)
    cfg = ds.config
    wps, Z = _basis(cfg, ds.seed)
    if set_index == 0:
        xi = dsm.exact_optima(cfg, wps, Z)[0]
    else:
        xi = dsm.planned_optima(cfg, wps, Z, planner_penalty)[0]
    np.testing.assert_allclose(unit[0], xi @ Z.T, rtol=2e-3, atol=2e-5)
    assert np.max(np.abs(xi)) > 1e-3  # the solver moved away from minimum jerk


def test_exact_line_lowers_the_true_cost_towards_the_optimum(ds):
    """Labels are true rollouts: on the line to the exact-bound optimum (rho = exact_rho) the cost
    near beta = 1 is below minimum jerk's (variant 0, same waypoints and initial state)."""
    rho = ds.config.exact_rho
    g = ds.g(rho)
    free, beta, _ = _line_direction(ds, 0)
    g_mj = g[np.flatnonzero(ds.family["set_index"] == 0)[0]]
    assert np.all(g[free] < g_mj)  # beta in [0.7, 1.2] (the config's exact_beta)


def test_planned_family_checks_the_penalty(planner_penalty):
    fp = pen.fingerprint(planner_penalty)
    cfg = _cfg(planned_sets=1, planned_penalty=fp)
    with pytest.raises(dsm.DatasetError, match="needs the learned penalty"):
        dsm.generate(cfg, seed=11)
    wrong = dataclasses.replace(cfg, planned_penalty="0" * 64)
    with pytest.raises(dsm.DatasetError, match="fingerprint"):
        dsm.generate(wrong, seed=11, penalty=planner_penalty)
    with pytest.raises(dsm.DatasetError, match="planned_penalty"):
        _cfg(planned_sets=1)
    with pytest.raises(dsm.DatasetError, match="planned_sets"):
        _cfg(exact_sets=2, planned_sets=2, planned_penalty=fp)


def test_fingerprint_names_the_checkpoint(planner_penalty, tmp_path):
    fp = pen.fingerprint(planner_penalty)
    pio.save_penalty(planner_penalty, tmp_path / "p")
    assert pen.fingerprint(pio.load_penalty(tmp_path / "p")) == fp
    other = dataclasses.replace(planner_penalty, meta=dataclasses.replace(planner_penalty.meta, trust_radius=3.0))
    assert pen.fingerprint(other) != fp


def test_trust_radius_resolution(planner_penalty):
    meta = planner_penalty.meta
    track = da.DynamicsAwareConfig()
    flown = da.DynamicsAwareConfig(objective="flown_path")
    unset = dataclasses.replace(meta, trust_radius=0.0, flown_trust_radius=0.0)
    assert da.trust_radius_for(track, unset) == da.DEFAULT_TRUST_RADIUS
    assert da.trust_radius_for(track, None) == da.DEFAULT_TRUST_RADIUS
    chosen = dataclasses.replace(meta, trust_radius=5.0, flown_trust_radius=2.0)
    assert da.trust_radius_for(track, chosen) == 5.0
    assert da.trust_radius_for(flown, chosen) == 2.0
    assert da.trust_radius_for(dataclasses.replace(track, trust_radius=1.5), chosen) == 1.5
    assert da.trust_radius_for(dataclasses.replace(track, penalty="exact"), chosen) == math.inf
    # what a checkpoint says survives its file
    back = pen.canonical_meta(dataclasses.replace(chosen, trust_selection=(("seed", 7), ("sets", 4))))
    assert (back.trust_radius, back.flown_trust_radius) == (5.0, 2.0)
    assert dict(back.trust_selection) == {"seed": 7, "sets": 4}
    hash(back)  # static in the compiled solves
