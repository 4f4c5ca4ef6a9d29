"""The estimate's error as PX4's EKF2 makes it, and its reset counter.

What PX4 v1.16 SITL with SIH shows (``../shared/px4-flights``, ULog ``vehicle_local_position`` and
``vehicle_attitude`` against SIH's ground truth):

- ODOMETRY.reset_counter is the sum of EKF2's xy, z, vxy, vz and heading reset counters. They all
  move while EKF2 initialises after boot (before the vehicle is ready); at ready it reads 13
  (4 + 3 + 3 + 2 + 1) on every boot of both flights. ``boot_reset_counter`` is that value.
- In-flight heading realignment: EKF2 realigns the heading in flight, 5.7-5.8 s after "Takeoff
  detected" in both flights (at 1.5 and 2.5 m above the take-off point: the time is what agrees,
  ``realign_delay_s``); the heading counter goes 1 -> 2, so ODOMETRY's goes 13 -> 14, and the
  estimated yaw jumps while the position stays continuous. The estimate was within 1 deg of the truth
  before; the jump made its error -19.7 deg (``abort_reset``; -6.4 deg 1 s later, -1.1 deg at 5 s)
  and -3.7 deg (``full_flight``; -1.0 deg at 8 s).

Modelled here: ``realign_delay_s`` after each take-off the estimated heading jumps by a seeded angle
of ``realign_min_deg``..``realign_max_deg`` (random sign), the counter increments, and the heading
error then decays with ``realign_decay_s`` (a fit to those two decays, not EKF2's filter). A position reset (fault
injection) increments the same counter. ``model: perfect`` turns all of it off (counter stays at 0,
estimate = truth) for tests whose point is the physics.
"""

from __future__ import annotations

import math

import numpy as np

from sim_link.config import EstimatorConfig


class EstimatorErrors:
    """The estimate's error (heading) and ODOMETRY.reset_counter on the simulated clock."""

    def __init__(self, cfg: EstimatorConfig, seed: int):
        self.cfg = cfg
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xEF2]))
        self.reset_counter = cfg.boot_reset_counter if cfg.model == "px4" else 0
        self._jump = 0.0  # rad, the last realignment's jump
        self._t_jump: float | None = None
        self._t_airborne: float | None = None  # when this flight's "Takeoff detected" came
        self._aligned_this_flight = False
        self.realignments: list[tuple[float, float]] = []  # (t, jump rad)

    def position_reset(self) -> None:
        self.reset_counter += 1

    def update(self, t: float, in_air: bool) -> None:
        """One control step at t (simulated s); in_air from "Takeoff detected" to "Landing detected"."""
        if self.cfg.model != "px4":
            return
        if not in_air:
            self._t_airborne = None
            self._aligned_this_flight = False
            return
        if self._t_airborne is None:
            self._t_airborne = t
        if not self._aligned_this_flight and t - self._t_airborne >= self.cfg.realign_delay_s:
            self._aligned_this_flight = True
            mag = self._rng.uniform(self.cfg.realign_min_deg, self.cfg.realign_max_deg)
            sign = 1.0 if self._rng.random() < 0.5 else -1.0
            # The new error is the jump (the estimate was right before, px4-flights); it adds to
            # whatever is left of an earlier one.
            self._jump = self.yaw_error(t) + math.radians(sign * mag)
            self._t_jump = t
            self.reset_counter += 1
            self.realignments.append((t, math.radians(sign * mag)))

    def yaw_error(self, t: float) -> float:
        """Estimated minus true heading (rad) at t."""
        if self._t_jump is None:
            return 0.0
        return self._jump * math.exp(-max(0.0, t - self._t_jump) / self.cfg.realign_decay_s)
