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

The position error (``position``, ENU m; estimate = truth + error)
----------------------------------------------------------------

Measured by ``tests/px4_estimate_error.py`` on the same two ULogs: e = EKF2's
``vehicle_local_position`` minus SIH's ``vehicle_local_position_groundtruth`` expressed in EKF2's
own frame (the two topics have different origins: SIH's is 0.33 m north and 0.53 m up of EKF2's in
``full_flight``, 0.14 m east and 0.28 m down in ``abort_reset``; their raw difference is no error
of the estimate), at the truth's 50 Hz. Phases: ground = "Ready for takeoff" -> lift-off (13.6
and 15.6 s), air = lift-off -> touchdown (11.9 and 20.3 s), then touchdown -> end of log (7.0 and
11.0 s, "Landing detected" in between). Per axis (NED; the model is sign-symmetric, so ENU is
the same up to the order of x and y, which share parameters):

    e = b + x(t) + s(t)

- ``b``: a bias drawn at boot, N(0, ``bias_xy_m``^2) for x, y and N(0, ``bias_z_m``^2) for z. From
  the ground phases' means (N +0.019 / +0.009, E +0.005 / +0.041, D -0.027 / -0.120 m in
  abort_reset / full_flight), less the share of the process x that a 14-16 s mean still holds.
- ``x``: a first-order Gauss-Markov process, stationary std sigma and time constant tau, advanced
  exactly per control step dt (phi = exp(-dt / tau), q = sigma sqrt(1 - phi^2): x <- phi x + q n,
  n ~ N(0, 1)), started from its stationary distribution at boot. Its parameters are those of the
  regime: ``ground_*`` from boot until the first lift-off (EKF2 fuses SIH's range finder there:
  the height is good), ``air_*`` from then on (also after landing: the horizontal error after the
  touchdowns, 0.04-0.22 m RMS, is the air's, not the ground's). sigma^2 = the phase's mean square
  (about the truth) minus b's variance; tau fits the phase's semivariogram
  E[(e(t+L) - e(t))^2] / 2 = sigma^2 (1 - exp(-L / tau)) over lags 0.3-6 s (no mean needed, so
  neither the bias nor the short phases bias it) where the lag at which the de-meaned
  autocorrelation falls to 1/e cannot pin it; otherwise tau is the value whose EXPECTED 1/e lag
  over windows as short as the phases equals theirs (a 12-20 s window shortens the lag).
  The script prints the table, the fit and the model's statistics over the flights' own windows.

  The defaults (``EstimatorConfig``; script output, abort_reset / full_flight, NED):

  ================  =====  ==================================================================
  bias_xy_m         0.017  ground means N +0.019 / +0.009, E +0.005 / +0.041 (RMS 0.023), less
                           the 16 % share of x that a 14-16 s mean holds
  bias_z_m          0.069  ground means D -0.027 / -0.120 (RMS 0.087), less x's 34 % share
  ground_xy_std_m   0.038  ground RMS N 0.038 / 0.038, E 0.028 / 0.056 (pooled 0.042), less b
  ground_xy_tau_s   1.3    ground 1/e lags N 0.98 / 1.01, E 0.70 / 0.97 s over 13.6 / 15.6 s
  ground_z_std_m    0.090  ground RMS D 0.063 / 0.144 (pooled 0.113), less b
  ground_z_tau_s    3.2    ground 1/e lags D 0.62 / 2.32 s
  air_xy_std_m      0.083  air RMS N 0.058 / 0.067, E 0.121 / 0.087 (pooled 0.085), less b
  air_xy_tau_s      2.9    air 1/e lags N 1.08 / 1.56, E 1.18 / 2.06 s over 11.9 / 20.3 s
  air_z_std_m       0.23   air RMS D 0.198 / 0.258 (pooled 0.238), less b
  air_z_tau_s       7.3    air 1/e lags D 1.31 / 3.96 s; no tau gives 3.96 s over 20.3 s (at
                           most 3.1 s: full_flight's height error is a trend, -0.38 -> +0.33 m
                           in 12 s), so the semivariogram's (0.3-6 s lags, sigma as above)
  touchdown_z_std_m 0.91   steps +0.75 m (abort_reset, a lower bound: still rising at the end
                           of the log) and -1.04 m (full_flight), RMS
  touchdown_z_rate  0.13   ramps of 0.110 and 0.155 m/s (``touchdown_z_rate_mps``)
  ================  =====  ==================================================================

  With these, the model's std, RMS, max and 1/e lag over each flight's phases (100 seeds)
  bracket PX4's (10-90 %) but for: full_flight's air D std 0.255 m (model 0.10-0.21) and lag
  4.0 s (1.0-3.5 s), and the horizontal error after abort_reset's touchdown, mean 0.14 m (model
  0.03-0.10 m): two flights are all there is, and they disagree with each other that much.
- ``s``: the height excursion after a touchdown (z only). On the floor SIH's range finder reads
  -0.03 m (below its 0.1 m minimum) and EKF2 stops fusing it, and with the baro in its
  ground-effect dead zone the height follows the GNSS height: the D error ramped by +0.75 m in 7 s
  (abort_reset, still rising when the log ended) and by -1.04 m in 7 s, then stayed
  (full_flight), i.e. 0.11 and 0.15 m/s, well past "Landing detected". Modelled: at each
  touchdown (the true contact with the floor after at least ``TOUCHDOWN_MIN_AIRBORNE_S`` in the
  air) a step is drawn, N(0, ``touchdown_z_std_m``^2), and s ramps to it at
  ``touchdown_z_rate_mps``; airborne again, s ramps back to 0 at the same rate (PX4's range
  finder is fused again in flight; not seen in the logs, which end on the ground).

The regime follows the TRUE contact with the floor (PX4's land detector lags it: "Takeoff
detected" 1.1-1.2 s before the lift-off, "Landing detected" 4-8 s after the touchdown), given to
``update`` by the caller. Every draw comes from one numpy Generator seeded from the vehicle's seed
(its own SeedSequence, so the heading draws are those of before).
"""

from __future__ import annotations

import math

import numpy as np

from sim_link.config import EstimatorConfig

DT = 0.01  # the control step (SimConfig.control_rate is 100 Hz)
TOUCHDOWN_MIN_AIRBORNE_S = 1.0  # a shorter hop is no new touchdown (the step drawn before stays)


def gauss_markov_coefficients(std: np.ndarray, tau: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of dx = -x/tau dt + sqrt(2 std^2 / tau) dW over dt: (phi, q) with
    x_{k+1} = phi x_k + q n_k, n_k ~ N(0, 1), whose stationary std is ``std``."""
    phi = np.exp(-dt / np.asarray(tau, float))
    return phi, np.asarray(std, float) * np.sqrt(1.0 - phi**2)


class EstimatorErrors:
    """The estimate's error (position, heading) and ODOMETRY.reset_counter on the simulated clock.

    ``update(t, in_air, airborne)`` once per control step of ``dt``; then ``position`` (ENU m) and
    ``yaw_error(t)`` (rad) are the model's error at t (injected position resets are the server's)."""

    def __init__(self, cfg: EstimatorConfig, seed: int, dt: float = DT):
        self.cfg = cfg
        self.dt = dt
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xEF2]))
        self._pos_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x9E55]))
        self.on = cfg.model == "px4"
        self.reset_counter = cfg.boot_reset_counter if self.on else 0
        self._jump = 0.0  # rad, the last realignment's jump
        self._t_jump: float | None = None
        self._t_airborne: float | None = None  # when this flight's "Takeoff detected" came
        self._aligned_this_flight = False
        self.realignments: list[tuple[float, float]] = []  # (t, jump rad)

        c = cfg
        self._coef = {
            "ground": gauss_markov_coefficients(
                [c.ground_xy_std_m, c.ground_xy_std_m, c.ground_z_std_m],
                [c.ground_xy_tau_s, c.ground_xy_tau_s, c.ground_z_tau_s],
                dt,
            ),
            "air": gauss_markov_coefficients(
                [c.air_xy_std_m, c.air_xy_std_m, c.air_z_std_m], [c.air_xy_tau_s, c.air_xy_tau_s, c.air_z_tau_s], dt
            ),
        }
        self.regime = "ground"  # "ground" until the first lift-off, then "air"
        self.airborne = False  # the true state of contact, as last given to update
        self._airborne_since: float | None = None
        self.touchdown_step = 0.0  # m (ENU z), the excursion's target while on the floor after a flight
        self.excursion = 0.0  # m (ENU z), s: the height excursion now
        self._ramp = c.touchdown_z_rate_mps * dt
        self.touchdowns: list[tuple[float, float]] = []  # (t, step m ENU z)
        if self.on:
            self.bias = np.array([c.bias_xy_m, c.bias_xy_m, c.bias_z_m]) * self._pos_rng.standard_normal(3)
            std0 = np.array([c.ground_xy_std_m, c.ground_xy_std_m, c.ground_z_std_m])
            self._x = std0 * self._pos_rng.standard_normal(3)
        else:
            self.bias = np.zeros(3)
            self._x = np.zeros(3)
        self.position = self.bias + self._x  # ENU m, e = b + x + (0, 0, s)

    def position_reset(self) -> None:
        self.reset_counter += 1

    def update(self, t: float, in_air: bool, airborne: bool = False) -> None:
        """One control step at t (simulated s). ``in_air``: from "Takeoff detected" to "Landing
        detected" (the heading realignment's clock); ``airborne``: the true vehicle is off the
        floor (the position error's regime and the touchdown excursion)."""
        if not self.on:
            return
        self._position_step(t, airborne)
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

    def _position_step(self, t: float, airborne: bool) -> None:
        if airborne and not self.airborne:  # lift-off
            self._airborne_since = t
            self.regime = "air"
        elif self.airborne and not airborne:  # touchdown
            if t - self._airborne_since >= TOUCHDOWN_MIN_AIRBORNE_S:
                self.touchdown_step = self.cfg.touchdown_z_std_m * float(self._pos_rng.standard_normal())
                self.touchdowns.append((t, self.touchdown_step))
        self.airborne = airborne
        phi, q = self._coef[self.regime]
        self._x = phi * self._x + q * self._pos_rng.standard_normal(3)
        target = 0.0 if airborne else self.touchdown_step
        self.excursion += min(max(target - self.excursion, -self._ramp), self._ramp)
        self.position = self.bias + self._x
        self.position[2] += self.excursion

    def yaw_error(self, t: float) -> float:
        """Estimated minus true heading (rad) at t."""
        if self._t_jump is None:
            return 0.0
        return self._jump * math.exp(-max(0.0, t - self._t_jump) / self.cfg.realign_decay_s)
