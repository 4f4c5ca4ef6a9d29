"""VehicleState: what the ground station knows about the vehicle, maintained from its telemetry.

One ``VehicleState`` per link, updated by ``VehicleState.apply(msg, t_recv)`` on the event loop for
every message from the vehicle's autopilot component. Every record keeps the vehicle's own time
(time_boot_ms / time_usec) and the ground station's receive time ``t_recv`` (``time.monotonic``).
Frames: everything stored here is already in the project's ENU / FLU frame (converted by
``groundstation.wire``, the only place that knows NED).
"""

from __future__ import annotations

import collections
import functools
import math
from dataclasses import dataclass, field

import numpy as np

from groundstation import wire
from groundstation.vehicle.clock_rate import ClockRateMeter
from groundstation.vehicle.estimator_reset import classify_reset


@dataclass(frozen=True)
class Heartbeat:
    """A HEARTBEAT of the autopilot: mode (PX4 custom mode), armed flag, system_status."""

    t_recv: float
    custom_mode: int
    base_mode: int
    system_status: int
    mav_type: int
    autopilot: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & wire.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> wire.PX4Mode | None:
        return wire.PX4Mode.from_custom_mode(self.custom_mode)

    @property
    def mode_label(self) -> str:
        return wire.mode_label(self.custom_mode)


@dataclass(frozen=True)
class Odometry:
    """ODOMETRY in ENU: position p, velocity v (world), attitude q (ENU from FLU, w x y z), rates w (FLU).

    ``reset_counter`` is the estimator's reset counter (PX4: the sum of EKF2's position, velocity
    and heading reset counters): a change means something was reset, ``estimator_reset`` tells what.
    """

    t_recv: float
    time_usec: int
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    w: np.ndarray
    reset_counter: int

    @property
    def yaw(self) -> float:
        """ENU heading psi of the body x axis."""
        w, x, y, z = self.q
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass(frozen=True)
class Attitude:
    """ATTITUDE_QUATERNION as it came (PX4: 41 Hz); its ENU/FLU forms are made when read, not
    for every message: the flight reads only ``time_boot_ms`` (the vehicle's boot clock)."""

    t_recv: float
    time_boot_ms: int
    q_frd_ned: tuple[float, float, float, float]  # body FRD to NED (w, x, y, z), as on the wire
    w_frd: tuple[float, float, float]  # body rates FRD (rad/s), as on the wire

    @functools.cached_property
    def q(self) -> np.ndarray:
        """ENU from FLU (w, x, y, z)."""
        return wire.quat_frd_ned_to_flu_enu(self.q_frd_ned)

    @functools.cached_property
    def w(self) -> np.ndarray:
        """Body rates FLU (rad/s)."""
        return wire.body_rates_frd_to_flu(self.w_frd)


@dataclass(frozen=True)
class Battery:
    t_recv: float
    voltage_v: float  # NaN when unknown
    remaining: float  # fraction 0..1, NaN when unknown


@dataclass(frozen=True)
class Home:
    t_recv: float
    p: np.ndarray  # local ENU position of home
    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class StatusText:
    t_recv: float
    severity: int
    text: str


@dataclass(frozen=True)
class Ack:
    t_recv: float
    command: int
    result: int


@dataclass(frozen=True)
class AutopilotVersion:
    t_recv: float
    capabilities: int
    flight_sw_version: int
    vendor_id: int
    product_id: int
    uid: int

    @property
    def version_str(self) -> str:
        v = self.flight_sw_version
        return f"{(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"


def _nan_if(value: float, missing: float) -> float:
    return float("nan") if value == missing else float(value)


@dataclass
class VehicleState:
    """Latest telemetry from one vehicle (mutable: updated in place on the event loop).

    The records themselves are frozen; readers on other threads (the streamer) see either the old
    or the new record, never a half-written one, because each is replaced by one assignment.
    """

    sysid: int | None = None
    compid: int | None = None
    heartbeat: Heartbeat | None = None
    odometry: Odometry | None = None
    attitude: Attitude | None = None
    battery: Battery | None = None
    landed_state: int = wire.LandedState.UNDEFINED
    landed_t_recv: float | None = None
    home: Home | None = None
    autopilot_version: AutopilotVersion | None = None
    estimator_flags: int | None = None
    statustexts: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    acks: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    heartbeat_count: int = 0
    odometry_resets: int = 0
    # Each change of ODOMETRY.reset_counter, classified by what moved (estimator_reset); the
    # safety monitor reads the ones after its check by index (odometry_resets counts them all).
    estimator_resets: collections.deque = field(default_factory=lambda: collections.deque(maxlen=100))
    clock_rate: ClockRateMeter = field(default_factory=ClockRateMeter)  # vehicle vs ground clock
    _text_chunks: dict = field(default_factory=dict)

    def resets_after(self, count: int) -> list | None:
        """The classified estimator resets after the first ``count`` (``odometry_resets`` then);
        None when more came than ``estimator_resets`` keeps (some can no longer be judged)."""
        n_new = self.odometry_resets - count
        if n_new <= 0:
            return []
        recent = list(self.estimator_resets)[-n_new:]
        return recent if len(recent) == n_new else None

    # ------------------------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and self.heartbeat.armed

    @property
    def mode(self) -> wire.PX4Mode | None:
        return None if self.heartbeat is None else self.heartbeat.mode

    def heartbeat_age(self, now: float) -> float:
        return math.inf if self.heartbeat is None else now - self.heartbeat.t_recv

    # ------------------------------------------------------------------------------------------
    def apply(self, msg, t_recv: float) -> StatusText | None:
        """Update from one message of the vehicle's autopilot. Returns a completed STATUSTEXT, if any."""
        kind = msg.get_type()
        handler = _HANDLERS.get(kind)
        if handler is None:
            return None
        return handler(self, msg, t_recv)

    def _on_heartbeat(self, m, t):
        self.heartbeat = Heartbeat(
            t, int(m.custom_mode), int(m.base_mode), int(m.system_status), int(m.type), int(m.autopilot)
        )
        self.heartbeat_count += 1

    def _on_odometry(self, m, t):
        p_ned = np.array([m.x, m.y, m.z], dtype=float)
        q_ned = np.array(m.q, dtype=float)
        v = np.array([m.vx, m.vy, m.vz], dtype=float)
        try:
            R_ned_frd = wire.quat_wxyz_to_matrix(q_ned)
        except ValueError:
            R_ned_frd = np.eye(3)
        # PX4 sends the velocity in LOCAL_NED (child_frame_id 1); the MAVLink spec allows it in
        # the body frame (BODY_FRD 12), which must be rotated into the world first.
        if int(m.child_frame_id) == 12:
            v = R_ned_frd @ v
        reset = int(getattr(m, "reset_counter", 0))
        R_enu_flu = wire.rotation_frd_ned_to_flu_enu(R_ned_frd)
        new = Odometry(
            t_recv=t,
            time_usec=int(m.time_usec),
            p=wire.ned_to_enu(p_ned),
            v=wire.ned_to_enu(v),
            q=wire.matrix_to_quat_wxyz(R_enu_flu),
            w=wire.body_rates_frd_to_flu([m.rollspeed, m.pitchspeed, m.yawspeed]),
            reset_counter=reset,
        )
        old = self.odometry
        if old is not None and reset != old.reset_counter:
            self.odometry_resets += 1
            R_old = wire.quat_wxyz_to_matrix(old.q)
            yaw_rate = float((R_old @ old.w)[2])  # world-z rate of the body rates
            self.estimator_resets.append(
                classify_reset(
                    t,
                    old.reset_counter,
                    reset,
                    old.time_usec,
                    old.p,
                    old.v,
                    old.yaw,
                    yaw_rate,
                    new.time_usec,
                    new.p,
                    new.v,
                    new.yaw,
                )
            )
        self.odometry = new
        self.clock_rate.add(t, new.time_usec * 1e-6)

    def _on_attitude_quaternion(self, m, t):
        q = (m.q1, m.q2, m.q3, m.q4)
        if q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] == 0.0:
            return  # no attitude (quat_wxyz_to_matrix's one refusal)
        self.attitude = Attitude(t, int(m.time_boot_ms), q, (m.rollspeed, m.pitchspeed, m.yawspeed))

    def _on_sys_status(self, m, t):
        # SYS_STATUS: voltage in mV (UINT16_MAX unknown), remaining in % (-1 unknown).
        volt = _nan_if(m.voltage_battery, 65535) / 1000.0
        rem = _nan_if(m.battery_remaining, -1) / 100.0
        self.battery = Battery(t, volt, rem)

    def _on_battery_status(self, m, t):
        cells = [c for c in m.voltages if c not in (65535, 0)]
        volt = sum(cells) / 1000.0 if cells else float("nan")
        rem = _nan_if(m.battery_remaining, -1) / 100.0
        prev = self.battery
        self.battery = Battery(t, volt if not math.isnan(volt) or prev is None else prev.voltage_v, rem)

    def _on_extended_sys_state(self, m, t):
        self.landed_state = int(m.landed_state)
        self.landed_t_recv = t

    def _on_home_position(self, m, t):
        self.home = Home(t, wire.ned_to_enu([m.x, m.y, m.z]), m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)

    def _on_autopilot_version(self, m, t):
        self.autopilot_version = AutopilotVersion(
            t, int(m.capabilities), int(m.flight_sw_version), int(m.vendor_id), int(m.product_id), int(m.uid)
        )

    def _on_estimator_status(self, m, t):
        self.estimator_flags = int(m.flags)

    def _on_command_ack(self, m, t):
        self.acks.append(Ack(t, int(m.command), int(m.result)))

    def _on_statustext(self, m, t) -> StatusText | None:
        """Join PX4's chunks (same non-zero id, chunk_seq counting up; a chunk under 50 bytes ends it)."""
        raw = m.text if isinstance(m.text, (bytes, bytearray)) else str(m.text).encode("ascii", "replace")
        raw = bytes(raw).split(b"\x00", 1)[0]
        text_id = int(getattr(m, "id", 0) or 0)
        if text_id == 0:
            done = StatusText(t, int(m.severity), wire.join_statustext([raw]))
        else:
            chunks = self._text_chunks.setdefault(text_id, [])
            chunks.append(raw)
            if len(raw) >= wire.STATUSTEXT_CHUNK:
                # Guard against a lost final chunk: keep at most a few texts in flight.
                if len(self._text_chunks) > 8:
                    self._text_chunks.pop(next(iter(self._text_chunks)))
                return None
            del self._text_chunks[text_id]
            done = StatusText(t, int(m.severity), wire.join_statustext(chunks))
        self.statustexts.append(done)
        return done


_HANDLERS = {
    "HEARTBEAT": VehicleState._on_heartbeat,
    "ODOMETRY": VehicleState._on_odometry,
    "ATTITUDE_QUATERNION": VehicleState._on_attitude_quaternion,
    "SYS_STATUS": VehicleState._on_sys_status,
    "BATTERY_STATUS": VehicleState._on_battery_status,
    "EXTENDED_SYS_STATE": VehicleState._on_extended_sys_state,
    "HOME_POSITION": VehicleState._on_home_position,
    "AUTOPILOT_VERSION": VehicleState._on_autopilot_version,
    "ESTIMATOR_STATUS": VehicleState._on_estimator_status,
    "COMMAND_ACK": VehicleState._on_command_ack,
    "STATUSTEXT": VehicleState._on_statustext,
}

#: The message types VehicleState reads (the link decodes these on its event loop).
HANDLED_TYPES = frozenset(_HANDLERS)
