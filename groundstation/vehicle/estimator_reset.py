"""Estimator resets: what actually moved when ODOMETRY.reset_counter changed.

PX4 puts one number in ODOMETRY.reset_counter: the sum of EKF2's position (xy, z), velocity
(vxy, vz) and heading reset counters (on v1.16 SITL it boots at 13 = 4 + 3 + 3 + 2 + 1, px4-flights).
A change therefore says only that *something* was reset. The most common one is harmless to a
position-controlled flight: about 1.5 m above the take-off point EKF2 realigns its heading in flight
(heading counter 1 -> 2), the attitude estimate jumps by up to ~20 deg (-21 deg in
``px4-flights/abort_reset``) while the position stays continuous (0.251, -0.302 -> 0.274, -0.339 m
NED in 32 ms at 0.72, -0.77 m/s: what the velocity predicts, to 12 mm).

So a reset is judged by the two consecutive samples around it: the position jump is the part of
the change the velocity does not explain, the heading jump the part the yaw rate does not explain,
the velocity jump the change beyond what the vehicle's acceleration can do in that interval.
The local frame has moved (and the plan's coordinates now mean another place) only when the
position jumped; a heading or velocity reset leaves the position loop's frame where it was.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from groundstation import wire

# What the vehicle may do between two samples without a reset: the position's prediction error
# with an acceleration of up to A_MAX (1/2 a dt^2) and the velocity's change (a dt). 15 m/s^2
# is beyond any mission's limits; a PX4 ODOMETRY arrives every ~32 ms.
A_MAX = 15.0
# A longer gap than this and two samples no longer say what moved (the odometry is stale anyway).
MAX_GAP_S = 0.5
# Heading reset threshold beyond the yaw rate's prediction: EKF2's realignment is degrees, the
# sample-to-sample noise hundredths of one.
HEADING_JUMP_RAD = math.radians(1.0)
VELOCITY_JUMP_MPS = 0.3


@dataclass(frozen=True)
class EstimatorReset:
    """One change of ODOMETRY.reset_counter, classified by the samples before and after it.

    ``t_recv``: receive time (ground clock, s) of the first sample after the reset; ``dt``: vehicle
    time between the two samples (s); ``position_jump_m``: |p1 - (p0 + v0 dt)| (m, ENU);
    ``heading_jump_rad``: wrapped psi1 - (psi0 + r0 dt) (rad); ``velocity_jump_mps``: |v1 - v0|
    beyond A_MAX dt (m/s, >= 0). ``classified`` is False when the samples are too far apart
    (gap > MAX_GAP_S or a vehicle clock that went backwards) to tell what moved.
    """

    t_recv: float
    counter_before: int
    counter_after: int
    dt: float
    position_jump_m: float
    heading_jump_rad: float
    velocity_jump_mps: float
    classified: bool

    def moved(self, position_limit_m: float) -> tuple[str, ...]:
        """What the reset moved: any of "position", "velocity", "heading" (empty: nothing seen)."""
        out = []
        if not self.classified or self.position_jump_m > position_limit_m + 0.5 * A_MAX * self.dt**2:
            out.append("position")
        if self.classified and self.velocity_jump_mps > VELOCITY_JUMP_MPS:
            out.append("velocity")
        if self.classified and abs(self.heading_jump_rad) > HEADING_JUMP_RAD:
            out.append("heading")
        return tuple(out)

    def frame_moved(self, position_limit_m: float) -> bool:
        """The local frame jumped (or nobody can tell that it did not): the plan no longer holds."""
        return "position" in self.moved(position_limit_m)

    def describe(self, position_limit_m: float) -> str:
        what = ", ".join(self.moved(position_limit_m)) or "nothing measurable"
        if not self.classified:
            return (
                f"estimator reset (ODOMETRY reset_counter {self.counter_before} -> {self.counter_after}) "
                f"across a {self.dt:.2f} s gap in the odometry: cannot tell what moved"
            )
        return (
            f"estimator reset (ODOMETRY reset_counter {self.counter_before} -> {self.counter_after}): "
            f"{what}; position jump {self.position_jump_m:.3f} m, heading jump "
            f"{math.degrees(self.heading_jump_rad):+.1f} deg, velocity jump {self.velocity_jump_mps:.2f} m/s"
        )


def classify_reset(
    t_recv: float,
    counter_before: int,
    counter_after: int,
    t0_usec: int,
    p0: np.ndarray,
    v0: np.ndarray,
    yaw0: float,
    yaw_rate0: float,
    t1_usec: int,
    p1: np.ndarray,
    v1: np.ndarray,
    yaw1: float,
) -> EstimatorReset:
    """Classify the reset between sample 0 (before) and sample 1 (after); any one frame (ENU here),
    yaw_rate0 the world-z rate of sample 0 (rad/s)."""
    dt = (int(t1_usec) - int(t0_usec)) * 1e-6
    classified = 0.0 <= dt <= MAX_GAP_S
    dtc = min(max(dt, 0.0), MAX_GAP_S)
    p0, v0, p1, v1 = (np.asarray(x, float) for x in (p0, v0, p1, v1))
    dp = float(np.linalg.norm(p1 - (p0 + v0 * dtc)))
    dv = max(0.0, float(np.linalg.norm(v1 - v0)) - A_MAX * dtc)
    dpsi = float(wire.wrap_pi(float(yaw1) - (float(yaw0) + float(yaw_rate0) * dtc)))
    return EstimatorReset(
        t_recv=float(t_recv),
        counter_before=int(counter_before),
        counter_after=int(counter_after),
        dt=dt,
        position_jump_m=dp,
        heading_jump_rad=dpsi,
        velocity_jump_mps=dv,
        classified=classified,
    )
