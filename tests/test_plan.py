"""planner.plan: the Plan interface, its host-side evaluation and the take-off / landing joins."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from planner import polynomials as P
from planner.lissajous import lissajous_windows
from planner.plan import (
    Plan,
    PlanError,
    PlanSegment,
    plan_min_jerk,
    plan_polynomial,
    rest_to_rest_duration,
    rest_to_rest_segment,
    with_takeoff_and_landing,
)

AMPS = np.array([[0.4, 0.4, 0.25, math.radians(30.0)], [-0.3, 0.5, -0.2, math.radians(-60.0)]])


@pytest.fixture(scope="module")
def windows():
    with jax.enable_x64(True):
        return lissajous_windows(AMPS)


@pytest.fixture(scope="module")
def mj(windows):
    return plan_min_jerk(windows)


@pytest.fixture(scope="module")
def flight(mj):
    return with_takeoff_and_landing(
        mj,
        start_p=[0.2, -0.1, -1.5],
        start_yaw=3.0,
        takeoff_duration=3.0,
        land_p=[0.0, 0.0, -1.5],
        land_duration=3.5,
        hover_before=1.0,
        hover_after=1.5,
    )


def _jumps(plan: Plan, t: float, eps: float = 1e-7) -> np.ndarray:
    """|r(t + eps) - r(t - eps)| for p, v, a (3 norms)."""
    d = plan.setpoint(t + eps) - plan.setpoint(t - eps)
    return np.array([np.linalg.norm(d[0:3]), np.linalg.norm(d[3:6]), np.linalg.norm(d[6:9])])


def _all_knots(plan: Plan) -> list[float]:
    ks = []
    for s in plan.segments:
        ks += np.asarray(s.poly.breaks).tolist()
    return sorted(set(ks))[1:-1]


def test_min_jerk_windows_pass_their_waypoints_and_start_and_end_at_rest(mj, windows):
    assert mj.names == ("mission[0]", "mission[1]")
    assert (mj.t_start, mj.t_end) == (0.0, 6.0)
    t, p, yaw = np.asarray(windows.t), np.asarray(windows.p), np.asarray(windows.yaw)
    for k in range(2):
        seg = mj.segment(f"mission[{k}]")
        assert (seg.t0, seg.t1) == (3.0 * k, 3.0 * (k + 1)) and seg.method == "min_jerk"
        for i in range(t.shape[1]):
            r = mj.setpoint(float(t[k, i]) + (1e-12 if i == 0 else -1e-12))
            np.testing.assert_allclose(r[0:3], p[k, i], atol=1e-9)
            assert r[12] == pytest.approx(yaw[k, i], abs=1e-9)
        for tt in (seg.t0 + 1e-9, seg.t1 - 1e-9):
            r = mj.setpoint(tt)
            np.testing.assert_allclose(r[3:9], 0.0, atol=1e-6)  # v = a = 0 at both ends
            assert abs(r[13]) < 1e-6


def test_host_setpoint_matches_the_jax_evaluation(mj, windows):
    rng = np.random.default_rng(0)
    for k in range(2):
        w = P.Waypoints(t=np.asarray(windows.t[k]), p=np.asarray(windows.p[k]), yaw=np.asarray(windows.yaw[k]))
        with jax.enable_x64(True):
            poly = jax.jit(P.min_jerk)(w)
            ts = np.sort(rng.uniform(3.0 * k + 0.01, 3.0 * (k + 1) - 0.01, 50))
            ref = np.asarray(jax.jit(P.evaluate)(poly, ts))
        host = np.stack([mj.setpoint(float(x)) for x in ts])
        assert host.dtype == np.float64 and host.shape == (50, 14)
        np.testing.assert_allclose(host, ref, atol=1e-8, rtol=1e-8)
        np.testing.assert_allclose(mj.evaluate(ts), host, atol=1e-12)


def test_setpoint_is_numpy_and_holds_outside_the_plan(flight):
    r = flight.setpoint(flight.t_start + 0.5)
    assert type(r) is np.ndarray and r.shape == (14,) and r.dtype == np.float64
    before, after = flight.setpoint(-5.0), flight.setpoint(flight.t_end + 5.0)
    np.testing.assert_allclose(before[0:3], [0.2, -0.1, -1.5])
    np.testing.assert_allclose(after[0:3], [0.0, 0.0, -1.5], atol=1e-12)
    np.testing.assert_array_equal(before[3:12], 0.0)
    np.testing.assert_array_equal(after[3:12], 0.0)
    # callers may modify what they get
    after[0] = 99.0
    assert flight.setpoint(flight.t_end + 5.0)[0] != 99.0


def test_whole_flight_segments_and_continuity(flight, mj):
    assert flight.names == ("takeoff", "mission[0]", "mission[1]", "land")
    to, m0, m1, land = flight.segments
    assert (to.t0, to.t1) == (0.0, 4.0)  # 3 s climb + 1 s hover
    assert m0.t0 == 4.0 and m1.t1 == 10.0
    assert land.t1 == pytest.approx(15.0)  # 1.5 s hover + 3.5 s descent
    # take-off: at rest on the ground, ends at rest at the first mission point
    r0 = flight.setpoint(0.0)
    np.testing.assert_allclose(r0[0:3], [0.2, -0.1, -1.5], atol=1e-12)
    np.testing.assert_allclose(r0[3:9], 0.0, atol=1e-12)  # v = a = 0 (jerk is not)
    np.testing.assert_allclose(flight.setpoint(3.0)[0:3], mj.setpoint(0.0)[0:3], atol=1e-12)
    # the same mission, shifted by the take-off
    for tt in (0.3, 1.7, 4.4, 5.99):
        np.testing.assert_allclose(flight.setpoint(4.0 + tt), mj.setpoint(tt), atol=1e-12)
    # p, v, a continuous at every knot, joins included; the sampled steps are small too
    for t in _all_knots(flight):
        jp, jv, ja = _jumps(flight, t)
        assert jp < 1e-5 and jv < 1e-4 and ja < 1e-3, (t, jp, jv, ja)
    times, refs = flight.sample(0.01)
    assert refs.shape == (len(times), 14) and times[0] == 0.0 and times[-1] == flight.t_end
    # sampled steps bounded by the next derivative (mean value theorem): no hidden jumps
    for lo in (0, 3, 6):
        step = np.max(np.abs(np.diff(refs[:, lo : lo + 3], axis=0)))
        bound = np.max(np.abs(refs[:, lo + 3 : lo + 6])) * 0.01
        assert step <= bound * 1.0001 + 1e-12, (lo, step, bound)
    # yaw goes the short way from 3.0 rad to the mission's 0 (no 2 pi jump anywhere)
    assert np.max(np.abs(np.diff(refs[:, 12]))) < 0.05
    assert abs(refs[0, 12] - 3.0) < 1e-12 or abs(refs[0, 12] - (3.0 - 2 * math.pi)) < 1e-12


def test_polynomial_baseline_interpolates_but_jumps_in_velocity(windows):
    pl = plan_polynomial(windows)
    assert pl.diagnostics.method == "polynomial"
    assert pl.diagnostics.objective.waypoint_error < 1e-20
    interior = np.asarray(windows.t)[0, 1:-1]
    assert max(_jumps(pl, float(t))[1] for t in interior) > 0.1
    # and at rest only outside the plan: velocity right after the start is not zero
    assert np.linalg.norm(pl.setpoint(0.01)[3:6]) > 0.1


def test_diagnostics_of_min_jerk(mj):
    d = mj.diagnostics
    assert d.method == "min_jerk" and d.iterations == 0 and d.converged
    assert d.penalty_in_domain is None and d.objective.penalty is None
    assert d.solve_time_s > 0
    assert d.objective.waypoint_error < 1e-18
    # the jerk integral agrees with planner.polynomials.jerk_cost over x, y, z
    expect = 0.0
    for s in mj.segments:
        with jax.enable_x64(True):
            poly = P.PiecewisePoly(breaks=np.asarray(s.poly.breaks), coefficients=np.asarray(s.poly.coefficients))
            expect += float(P.jerk_cost(poly, dims=(0, 1, 2)))
        assert s.diagnostics.objective.jerk_integral > 0
    assert d.objective.jerk_integral == pytest.approx(expect, rel=1e-9)


def test_rest_to_rest_duration_respects_the_limits():
    lim = dict(max_speed_xy=2.0, max_speed_up=1.0, max_speed_down=0.5, max_accel=3.0, max_yaw_rate=1.0)
    for p1, yaw1 in (([0, 0, 1.5], 0.0), ([0, 0, -1.5], 0.0), ([3, 1, 0], 0.0), ([0, 0, 0.1], 3.0)):
        T = rest_to_rest_duration([0, 0, 0], p1, 0.0, yaw1, margin=0.5, min_duration=0.5, **lim)
        seg = rest_to_rest_segment("s", 0.0, [0, 0, 0], 0.0, p1, yaw1, T)
        plan = Plan.from_segments([seg], plan_min_jerk_diag())
        _, r = plan.sample(0.001)
        assert np.max(np.hypot(r[:, 3], r[:, 4])) <= 0.5 * 2.0 + 1e-9
        assert np.max(r[:, 5]) <= 0.5 * 1.0 + 1e-9 and np.max(-r[:, 5]) <= 0.5 * 0.5 + 1e-9
        assert np.max(np.linalg.norm(r[:, 6:9], axis=1)) <= 0.5 * 3.0 + 1e-9
        assert np.max(np.abs(r[:, 13])) <= 0.5 * 1.0 + 1e-9
        # and it is not needlessly slow: some limit is within 5 % of binding (or the minimum)
        ratios = [
            np.max(np.hypot(r[:, 3], r[:, 4])) / 1.0,
            np.max(r[:, 5]) / 0.5,
            np.max(-r[:, 5]) / 0.25,
            np.max(np.linalg.norm(r[:, 6:9], axis=1)) / 1.5,
            np.max(np.abs(r[:, 13])) / 0.5,
        ]
        assert max(ratios) > 0.95 or T == 0.5


def plan_min_jerk_diag():
    from planner.plan import ObjectiveTerms, PlanDiagnostics

    return PlanDiagnostics("rest_to_rest", 0, ObjectiveTerms(0.0, 0.0), 0.0, True)


def test_bad_inputs_are_refused(windows):
    w0 = P.Waypoints(t=np.asarray(windows.t[0]), p=np.asarray(windows.p[0]), yaw=np.asarray(windows.yaw[0]))
    late = P.Waypoints(t=np.asarray(windows.t[1]) + 0.5, p=np.asarray(windows.p[1]), yaw=np.asarray(windows.yaw[1]))
    with pytest.raises(PlanError, match="window 1 starts at 3.5 s but window 0 ends at 3 s"):
        plan_min_jerk([w0, late])
    moved = P.Waypoints(t=np.asarray(windows.t[1]), p=np.asarray(windows.p[1]) + 0.1, yaw=np.asarray(windows.yaw[1]))
    with pytest.raises(PlanError, match="windows must meet"):
        plan_min_jerk([w0, moved])
    a = rest_to_rest_segment("a", 0.0, [0, 0, 0], 0.0, [0, 0, 1], 0.0, 2.0)
    b = rest_to_rest_segment("b", 2.5, [0, 0, 1], 0.0, [0, 0, 0], 0.0, 2.0)
    with pytest.raises(PlanError, match="must be contiguous"):
        Plan.from_segments([a, b], plan_min_jerk_diag())
    with pytest.raises(PlanError, match="appears twice"):
        Plan.from_segments([a, a.shifted(2.0)], plan_min_jerk_diag())
    with pytest.raises(PlanError, match="expected Waypoints"):
        plan_min_jerk(42)


def test_shifted_plan_is_the_same_reference_later(mj):
    later = mj.shifted(2.5)
    assert (later.t_start, later.t_end) == (2.5, 8.5)
    for t in (0.1, 1.3, 3.7, 5.5):
        np.testing.assert_allclose(later.setpoint(t + 2.5), mj.setpoint(t), atol=1e-12)
    assert isinstance(later.segments[0], PlanSegment)
    np.testing.assert_allclose(np.asarray(later.segments[1].waypoints.t), np.asarray(mj.segments[1].waypoints.t) + 2.5)
