"""The planner's closed-loop models are symmetric; the lopsided figure is PX4's cascade, not a bug.

Issue 14 asked for the lopsided figure: the px4_sitl mission's reference has y in [-0.45, 0.45] m
but the rehearsal flew y in about [-0.13, 0.54]. Measured (2026-12-24) on a rehearsal's own logged
setpoints: the planner's rollout (PX4 cascade on PX4_SIH, the code sim_link flies) of that
reference flies the same lopsided path (mean y +0.135 m), with the yaw held still too (+0.125),
and the mirrored reference flies exactly the mirrored path. The model holds no asymmetry; the
offset is the cascade's own: PX4's acceleration-to-thrust step (MPC_ACC_DECOUPLE = 1) tilts the
thrust for the horizontal acceleration against g alone and scales the collective for the vertical
one, so the horizontal acceleration produced is a_xy (1 + a_z / g). This figure's y and z move in
phase (y = A_y sin, z = A_z sin), so a_y a_z / g has a mean, and the flight settles to a steady
y offset (0.19-0.20 m per period from the second period on, over six periods: not a transient).
With A_z = 0 it is gone, with A_z negated it flips, and the SE(3) controller (thrust along the
whole acceleration) has none. A PX4 SITL flight of the same mission (flights/s24) had its estimate
+0.24 m in y on average: PX4 flies it lopsided the same way.

The tests hold the symmetries, for both closed loops the planner models, and that dependence.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from planner import dataset as dsm
from planner import lissajous as liss
from planner import plan as planmod
from planner.polynomials import Waypoints
from planner.rollout import rollout_jit

# flight_configs/px4_sitl.yaml's figure: two periods of 3 s, 5 waypoints per period
AMPLITUDES = np.array([[0.4, 0.4, 0.25, np.radians(10.0)]] * 2)


def _reference(amplitudes) -> np.ndarray:
    """Minimum jerk through the windows' waypoints, sampled at 100 Hz: (N+1, 14). The waypoints in
    float64, rounded to 1e-9 as groundstation.flight.mission_config makes them (windows must meet)."""
    with jax.enable_x64(True):
        w = liss.lissajous_windows(jnp.asarray(amplitudes, jnp.float64))
        w = Waypoints(
            t=np.round(np.asarray(w.t), 9),
            p=np.round(np.asarray(w.p), 9) + 0.0,
            yaw=np.round(np.asarray(w.yaw), 9) + 0.0,
        )
    _, r = planmod.plan_min_jerk(w).sample(0.01)
    return np.asarray(r, float)


def _fly(policy_name: str, vehicle: str, r: np.ndarray, yaw0: float = 0.0) -> np.ndarray:
    """The model's flown positions (N+1, 3) from hover at r_0 with heading yaw0."""
    system, policy, q = dsm.make_system_policy("quadrotor", policy_name, vehicle)
    c, s = np.cos(yaw0), np.sin(yaw0)
    R = jnp.asarray([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], jnp.float32)
    x0 = system.hover_state()._replace(p=jnp.asarray(r[0, :3], jnp.float32), R=R)
    return np.asarray(rollout_jit(system, policy, x0, jnp.asarray(r, jnp.float32)).xs.p, float)


def _mirror(r: np.ndarray) -> np.ndarray:
    """y -> -y of every vector channel (p, v, a, j), yaw and yaw rate negated."""
    out = r.copy()
    out[:, [1, 4, 7, 10, 12, 13]] *= -1.0
    return out


def _rotate(r: np.ndarray, ang: float) -> np.ndarray:
    """Every vector channel rotated by ang about the vertical, the yaw turned by ang."""
    out = r.copy()
    c, s = np.cos(ang), np.sin(ang)
    for k in (0, 3, 6, 9):
        out[:, k], out[:, k + 1] = c * r[:, k] - s * r[:, k + 1], s * r[:, k] + c * r[:, k + 1]
    out[:, 12] = r[:, 12] + ang
    return out


@pytest.fixture(scope="module")
def reference() -> np.ndarray:
    return _reference(AMPLITUDES)


@pytest.mark.parametrize(("policy", "vehicle"), [("px4_cascade", "px4_sih"), ("se3", "hummingbird")])
def test_the_mirrored_and_rotated_figure_flies_the_mirrored_and_rotated_flight(reference, policy, vehicle):
    r = reference
    assert abs(r[:, 1].mean()) < 1e-6 and abs(r[:, 1].min() + r[:, 1].max()) < 1e-6  # a symmetric figure
    p = _fly(policy, vehicle, r)
    pm = _fly(policy, vehicle, _mirror(r))
    np.testing.assert_allclose(pm, p * [1.0, -1.0, 1.0], rtol=0, atol=1e-4)
    for ang in (0.7, np.pi / 2, -2.5):
        pr = _fly(policy, vehicle, _rotate(r, ang), yaw0=ang)
        c, s = np.cos(ang), np.sin(ang)
        expect = np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2]], axis=1)
        np.testing.assert_allclose(pr, expect, rtol=0, atol=1e-4)


def _steady_offset(policy: str, vehicle: str, amplitudes) -> np.ndarray:
    """Mean position error (flown - reference) over the last of four periods, m."""
    r = _reference(np.tile(np.asarray(amplitudes, float), (4, 1)))
    e = _fly(policy, vehicle, r) - r[:, :3]
    return e[900:1200].mean(axis=0)


def test_the_lopsided_offset_is_the_cascades_vertical_coupling():
    """PX4 cascade: a steady +y offset for y and z in phase (measured 0.196 m), none without the
    vertical motion, the opposite one with it in antiphase; SE(3): none."""
    a = np.array([0.4, 0.4, 0.25, np.radians(10.0)])
    e = _steady_offset("px4_cascade", "px4_sih", a)
    assert e[1] > 0.1
    assert abs(_steady_offset("px4_cascade", "px4_sih", a * [1, 1, 0, 1])[1]) < 0.02
    assert _steady_offset("px4_cascade", "px4_sih", a * [1, 1, -1, 1])[1] < -0.1
    assert np.all(np.abs(_steady_offset("se3", "hummingbird", a)) < 0.02)
