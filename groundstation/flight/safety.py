"""Watchdogs: what makes a flight stop, as small pure checks plus one monitor task.

Checks (each returns a ``Trip`` or None):
- heartbeat loss: no autopilot HEARTBEAT for ``heartbeat_timeout_s`` (3 s: PX4's beat averages
  1.18 s, up to 1.35 s, so one late beat never trips it);
- stale odometry: the newest ODOMETRY is older than ``odometry_max_age_s``;
- estimator reset that moved the position: ODOMETRY.reset_counter changed since the check and the
  position jumped by more than the velocity explains (the local frame moved, so the plan's
  coordinates no longer mean the same place). A reset of the heading or the velocity alone (EKF2's
  in-flight heading realignment after every take-off) is reported and flown through: the position
  loop's frame did not move (``groundstation.vehicle.estimator_reset``);
- fence: the vehicle, or the setpoint being sent, outside the mission's geofence;
- mode taken: the vehicle left the modes the mission expects (pilot RC, another GCS, a failsafe).

The mission decides what a trip does (hold then land; or, for a mode taken away, stop streaming and
never ask for OFFBOARD again). Nothing is clamped here: a plan outside limits is refused before flight.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from groundstation import wire
from groundstation.vehicle.estimator_reset import EstimatorReset


@dataclass(frozen=True)
class Trip:
    kind: str  # heartbeat_lost | odometry_stale | estimator_reset | fence_vehicle | fence_setpoint | mode_taken
    reason: str
    t: float

    @property
    def is_mode_taken(self) -> bool:
        return self.kind == "mode_taken"


def check_heartbeat(hb_t_recv: float | None, now: float, timeout_s: float) -> Trip | None:
    if hb_t_recv is None:
        return Trip("heartbeat_lost", "no heartbeat received", now)
    age = now - hb_t_recv
    if age > timeout_s:
        return Trip("heartbeat_lost", f"no heartbeat for {age:.1f} s (limit {timeout_s:g} s)", now)
    return None


def check_odometry(odo_t_recv: float | None, now: float, max_age_s: float) -> Trip | None:
    if odo_t_recv is None:
        return Trip("odometry_stale", "no odometry received", now)
    age = now - odo_t_recv
    if age > max_age_s:
        return Trip("odometry_stale", f"odometry {age * 1000:.0f} ms old (limit {max_age_s * 1000:.0f} ms)", now)
    return None


def check_estimator_reset(reset: EstimatorReset, position_limit_m: float, now: float) -> Trip | None:
    """A trip when the reset moved the local frame (or when nobody can tell that it did not)."""
    if reset.frame_moved(position_limit_m):
        return Trip("estimator_reset", reset.describe(position_limit_m), now)
    return None


def check_fence(
    fence, p_mission: np.ndarray, altitude: float, now: float, *, what: str, check_min: bool
) -> Trip | None:
    """``fence`` is the mission's ``GeofenceConfig``; ``p_mission`` the horizontal position in the
    mission frame, ``altitude`` above the origin's ground point."""
    x, y = float(p_mission[0]), float(p_mission[1])
    if not fence.contains(x, y, altitude, check_min=check_min):
        kind = "fence_vehicle" if what == "vehicle" else "fence_setpoint"
        return Trip(kind, f"{what} outside the geofence at ({x:.2f}, {y:.2f}) m, altitude {altitude:.2f} m", now)
    return None


# The modes PX4's own failsafes switch to (COM_OBL_RC_ACT, NAV_RCL_ACT, COM_DL_LOSS_T actions):
# a switch to one of them may be the vehicle's failsafe, not a person. The hand-over is the same.
_FAILSAFE_MODES = frozenset(
    m.custom_mode for m in (wire.PX4Mode.AUTO_LAND, wire.PX4Mode.AUTO_RTL, wire.PX4Mode.AUTO_LOITER)
)


def check_mode(custom_mode: int | None, expected: frozenset[int], label: str, now: float) -> Trip | None:
    if custom_mode is not None and custom_mode not in expected:
        who = "its own failsafe or someone else" if custom_mode in _FAILSAFE_MODES else "someone else"
        return Trip("mode_taken", f"vehicle switched to {label} by {who}", now)
    return None


@dataclass(frozen=True)
class SafetyLimits:
    heartbeat_timeout_s: float
    odometry_max_age_s: float
    reset_position_jump_m: float = 0.25
    max_tracking_error_m: float = 1.5
    tracking_error_hold_s: float = 0.5


class SafetyMonitor:
    """Runs the checks at ``rate_hz`` on the event loop; the first trip calls ``on_trip`` once.

    ``armed_checks`` picks what is watched: the mission enables the fence and mode checks once it
    flies, the link and estimator checks from arming on. ``alive`` is the streamer's health check
    for this monitor (a dead watchdog must stop the stream).
    """

    def __init__(
        self,
        state,
        limits: SafetyLimits,
        *,
        fence=None,
        to_mission: Callable[[np.ndarray], tuple[np.ndarray, float]] | None = None,
        on_trip: Callable[[Trip], None],
        on_reset: Callable[[EstimatorReset, str], None] | None = None,
        rate_hz: float = 20.0,
    ):
        self.state = state
        self.limits = limits
        self.fence = fence
        self.to_mission = to_mission
        self.on_trip = on_trip
        self.on_reset = on_reset  # every reset after the check, with its description
        self.period = 1.0 / rate_hz
        self.last_beat = time.monotonic()
        # VehicleState.odometry_resets at the check: the resets after it are judged (None: not yet).
        self.resets_seen: int | None = None
        self.expected_modes: frozenset[int] | None = None  # None: mode not watched
        self.watch_link = False
        self.watch_fence = False
        self.expect_armed = False  # in flight: a disarm we did not ask for is a takeover
        self.setpoint_probe: Callable[[], tuple[np.ndarray, bool] | None] | None = None
        self.tripped: Trip | None = None  # the first trip
        self._far_since: float | None = None  # when the vehicle went beyond max_tracking_error_m
        self._reported: set[str] = set()

    def alive(self, now: float) -> str | None:
        silence = now - self.last_beat
        return None if silence < max(0.5, 10 * self.period) else f"safety monitor silent for {silence:.2f} s"

    def evaluate(self, now: float) -> Trip | None:
        s = self.state
        lim = self.limits
        # A disarmed vehicle changing mode is not a takeover: PX4 falls back to the last selected
        # mode when it disarms after landing (OFFBOARD after AUTO.LAND, px4-capture).
        if self.expected_modes is not None and s.heartbeat is not None and s.heartbeat.armed:
            trip = check_mode(s.heartbeat.custom_mode, self.expected_modes, s.heartbeat.mode_label, now)
            if trip:
                return trip
        if self.expect_armed and s.heartbeat is not None and not s.heartbeat.armed:
            return Trip("mode_taken", "vehicle disarmed by someone else (or by its own failsafe)", now)
        if self.watch_link:
            trip = check_heartbeat(
                None if s.heartbeat is None else s.heartbeat.t_recv, now, lim.heartbeat_timeout_s
            ) or check_odometry(None if s.odometry is None else s.odometry.t_recv, now, lim.odometry_max_age_s)
            if trip:
                return trip
            trip = self._judge_resets(now)
            if trip:
                return trip
        if self.watch_fence and self.fence is not None and self.to_mission is not None:
            if s.odometry is not None:
                p_m, alt = self.to_mission(s.odometry.p)
                trip = check_fence(self.fence, p_m, alt, now, what="vehicle", check_min=False)
                if trip:
                    return trip
            if self.setpoint_probe is not None:
                probe = self.setpoint_probe()
                if probe is not None:
                    p_local, in_mission_window = probe
                    p_m, alt = self.to_mission(p_local)
                    trip = check_fence(self.fence, p_m, alt, now, what="setpoint", check_min=in_mission_window)
                    if trip:
                        return trip
                    # Mission windows only: in the take-off PX4 lags its climb by up to 1.7 m
                    # (spool-up on the ground; real PX4 SITL, fault matrix) and that is no fault.
                    if s.odometry is not None and in_mission_window:
                        trip = self._judge_tracking(np.asarray(s.odometry.p) - np.asarray(p_local), now)
                        if trip:
                            return trip
                    else:
                        self._far_since = None
        return None

    def _judge_tracking(self, error: np.ndarray, now: float) -> Trip | None:
        """The vehicle farther than ``max_tracking_error_m`` from its setpoint for
        ``tracking_error_hold_s``: it cannot follow (thrust authority lost, a motor, a gust)."""
        lim = self.limits
        e = float(np.linalg.norm(error))
        if not e > lim.max_tracking_error_m:
            self._far_since = None
            return None
        self._far_since = now if self._far_since is None else self._far_since
        if now - self._far_since < lim.tracking_error_hold_s:
            return None
        return Trip(
            "tracking_lost",
            f"tracking lost: vehicle {e:.2f} m from its setpoint for {now - self._far_since:.2f} s"
            f" (limit {lim.max_tracking_error_m:g} m for {lim.tracking_error_hold_s:g} s)",
            now,
        )

    def _judge_resets(self, now: float) -> Trip | None:
        s = self.state
        if self.resets_seen is None or s.odometry_resets == self.resets_seen:
            return None
        n_new = s.odometry_resets - self.resets_seen
        recent = s.resets_after(self.resets_seen)
        self.resets_seen = s.odometry_resets
        if recent is None:  # more resets than the state kept: some were never judged
            return Trip("estimator_reset", f"{n_new} estimator resets at once (frame unknown)", now)
        lim = self.limits.reset_position_jump_m
        first_trip = None
        for r in recent:
            if self.on_reset is not None:
                self.on_reset(r, r.describe(lim))
            first_trip = first_trip or check_estimator_reset(r, lim, now)
        return first_trip

    async def run(self) -> None:
        while True:
            now = time.monotonic()
            self.last_beat = now
            trip = self.evaluate(now)
            # Each kind of trip is reported once: a recovery in progress still hears a new one
            # (the pilot taking over during an abort), not the same condition 20 times a second.
            if trip is not None and trip.kind not in self._reported:
                self._reported.add(trip.kind)
                if self.tripped is None:
                    self.tripped = trip
                self.on_trip(trip)
            await asyncio.sleep(self.period)
