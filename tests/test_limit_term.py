"""The vehicle's limits as a smooth objective term (planner.objectives.limit_excess): it agrees
with the host-side feasibility check (planner.feasibility, numpy, written separately) on every
limit, and a dynamics-aware solve with it respects a limit that the same solve without it
breaks."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

from planner import dynamics_aware as da
from planner import feasibility as fz
from planner import lissajous as liss
from planner import mission as pm
from planner import objectives as obj
from planner import plan as planmod
from planner.params import HUMMINGBIRD
from planner.quadrotor import Quadrotor, hover_state
from planner.se3 import SE3Policy
from planner.solvers import SolverConfig

HARD = liss.lissajous_waypoints(jnp.array([0.65, -0.55, 0.55, 0.6 * np.pi]))


@pytest.fixture(scope="module")
def ref():
    _, r = planmod.plan_min_jerk(HARD).sample(0.01)
    return np.asarray(r, np.float64)


def _peaks(r):
    q = fz.flatness_quantities(r)
    return {
        "max_speed_xy": np.hypot(r[:, 3], r[:, 4]).max(),
        "max_speed_up": max(r[:, 5].max(), 1e-3),
        "max_speed_down": max((-r[:, 5]).max(), 1e-3),
        "max_accel": np.linalg.norm(r[:, 6:9], axis=1).max(),
        "max_tilt": q.tilt.max(),
        "max_body_rate": q.body_rate.max(),
        "max_yaw_rate": q.yaw_rate.max(),
        "max_yaw_accel": np.abs(np.gradient(r[:, 13], 0.01)).max(),
        "thrust_max": q.thrust.max(),
        "thrust_min": q.thrust.min(),
    }


@pytest.mark.parametrize(
    "field",
    [
        "max_speed_xy",
        "max_speed_up",
        "max_speed_down",
        "max_accel",
        "max_tilt",
        "max_body_rate",
        "max_yaw_rate",
        "max_yaw_accel",
        "thrust_max",
        "thrust_min",
    ],
)
def test_limit_term_is_zero_exactly_when_the_check_passes(ref, field):
    peak = _peaks(ref)[field]
    for factor in (0.9, 1.1):  # a limit just under, then just over, the reference's peak
        value = peak * (2 - factor if field == "thrust_min" else factor)
        limits = fz.VehicleLimits(**{field: value})
        inside = fz.within_limits(ref, limits)
        excess = float(obj.limit_excess(jnp.asarray(ref, jnp.float32), obj.LimitBounds.from_limits(limits, 1.0)))
        assert inside == (factor > 1), (field, factor)
        assert (excess > 0) == (not inside), (field, factor, excess)


def test_geofence_excess_matches_the_fence(ref):
    r_xy = np.hypot(ref[:, 0], ref[:, 1]).max()
    for radius, outside in ((0.9 * r_xy, True), (1.1 * r_xy, False)):
        fence = fz.Geofence(shape="cylinder", max_radius=radius, z_min=-1.0, z_max=2.0, z_ground=-1.0)
        b = obj.LimitBounds.from_limits(fz.VehicleLimits(geofence=fence), 1.0, fence_inset_m=0.0)
        assert (float(obj.limit_excess(jnp.asarray(ref, jnp.float32), b)) > 0) == outside
    box = fz.Geofence(
        shape="box",
        x_min=-5,
        x_max=5,
        y_min=-5,
        y_max=5,
        z_min=-1.0,
        z_max=float(ref[:, 2].max()) - 0.05,
        z_ground=-1.0,
    )
    b = obj.LimitBounds.from_limits(fz.VehicleLimits(geofence=box), 1.0, fence_inset_m=0.0)
    assert float(obj.limit_excess(jnp.asarray(ref, jnp.float32), b)) > 0


def test_margin_aims_under_the_limit():
    lim = fz.VehicleLimits(max_body_rate=2.0, max_tilt=0.5, thrust_min=2.0, thrust_max=20.0)
    b = obj.LimitBounds.from_limits(lim, 0.9)
    assert b.body_rate == pytest.approx(1.8)
    assert b.cos_tilt == pytest.approx(math.cos(0.45))
    assert 2.0 < b.thrust_min < fz.GRAVITY < b.thrust_max < 20.0
    with pytest.raises(ValueError):
        obj.LimitBounds.from_limits(lim, 0.0)


def test_a_solve_with_the_limit_term_keeps_a_limit_the_unlimited_solve_breaks():
    """Exact penalty, SE(3) on the hummingbird, rho 100 (the tracking term wants an aggressive
    reference): a body-rate limit between minimum jerk's peak and the unlimited optimum's."""
    system, policy, x0 = Quadrotor(HUMMINGBIRD), SE3Policy(), hover_state(HUMMINGBIRD)
    cfg = da.DynamicsAwareConfig(penalty="exact", rho=100.0, solver=SolverConfig(maxiter=25))
    free = pm.plan_with("dynamics_aware", HARD, x0=x0, config=cfg, system=system, policy=policy)
    _, r_free = free.sample(0.01)
    _, r_mj = planmod.plan_min_jerk(HARD).sample(0.01)
    peak_free = fz.flatness_quantities(r_free).body_rate.max()
    peak_mj = fz.flatness_quantities(r_mj).body_rate.max()
    assert peak_free > 1.1 * peak_mj, "the unlimited optimum must ask for more body rate than minimum jerk"
    limits = fz.VehicleLimits(max_body_rate=float(peak_mj + 0.5 * (peak_free - peak_mj)))
    assert not fz.within_limits(r_free, limits)
    held = pm.plan_with(
        "dynamics_aware", HARD, x0=x0, config=dataclasses.replace(cfg, limits=limits), system=system, policy=policy
    )
    _, r_held = held.sample(0.01)
    report = fz.check(held, limits)
    assert report.ok, report.first_violation()
    # and it still improves on minimum jerk in the true cost, though less than without the limit
    g = lambda r: float(obj.true_costs(system, policy, x0, jnp.asarray(r, jnp.float32), 100.0)["g_true"])
    assert g(r_free) < g(r_held) < g(r_mj)
    assert held.segments[0].diagnostics.objective.penalty == pytest.approx(g(r_held), rel=1e-3)
