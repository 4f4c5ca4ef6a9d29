"""The telemetry the vehicle streams, built as PX4 v1.16 builds it, from the estimated state.

Every frame conversion (ENU/FLU -> NED/FRD, geodetic) is done by ``groundstation.wire``. Streams
are scheduled on the simulated clock (``Streams``: interval per message, SET_MESSAGE_INTERVAL
honoured). The estimate is the true state plus the estimator's position offset plus seeded
Gaussian sensor noise (``NoiseConfig``), drawn once per control period.
"""

from __future__ import annotations

import math
import time

import numpy as np

from groundstation import wire
from planner.params import GRAVITY
from sim_link.config import NoiseConfig

# AUTOPILOT_VERSION as PX4 v1.16 SITL answered it (px4-capture/main/summary.json).
CAPABILITIES = 0xE8FF
FLIGHT_SW_VERSION = 0x011000FF
OS_SW_VERSION = 0x6122CFF

# SYS_STATUS sensor bits PX4 SITL reports (MAV_SYS_STATUS_SENSOR_*).
_SENSORS = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x400 | 0x800 | 0x1000 | 0x2000 | 0x4000 | 0x8000 | 0x200000 | 0x2000000
_POS_BITS = 0x2000 | 0x4000
_PREARM = 0x10000000
_RC = 0x10000

# ESTIMATOR_STATUS flags: attitude, velocity h/v, position h rel/abs, v abs, predicted h rel/abs.
_EST_OK = 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512

# CURRENT_MODE.standard_mode (MAV_STANDARD_MODE) for PX4's modes, as captured.
_STANDARD_MODE = {"POSCTL": 1, "ALTCTL": 4, "AUTO.RTL": 5, "AUTO.MISSION": 6, "AUTO.LAND": 7, "AUTO.TAKEOFF": 8}

# ODOMETRY covariances (upper triangles, 21 values; never mutated) and the magnetic field.
_POSE_VAR = {0: 1e-4, 6: 1e-4, 11: 1e-4, 15: 1e-5, 18: 1e-5, 20: 1e-5}
_ODOM_POSE_COV = [_POSE_VAR.get(i, 0.0) for i in range(21)]
_ODOM_VEL_COV = [4e-4 if i in (0, 6, 11) else 0.0 for i in range(21)]
_MAG_NED = np.array([0.21, 0.015, 0.43])  # Zurich-like field, gauss


def _rodrigues(phi: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(phi))
    K = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    if th < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th**2 * (K @ K)


class Battery:
    """A simple discharge model: 4S LiPo, current from the thrust command, linear voltage."""

    def __init__(self, cells: int = 4, capacity_mah: float = 5000.0):
        self.cells = cells
        self.capacity = capacity_mah
        self.used_mah = 0.0
        self.current_a = 0.5

    def update(self, dt: float, thrust_frac: float, armed: bool) -> None:
        self.current_a = 0.5 + (25.0 * max(thrust_frac, 0.0) ** 1.5 if armed else 0.0)
        self.used_mah += self.current_a * dt / 3.6

    @property
    def remaining(self) -> float:
        return max(0.0, 1.0 - self.used_mah / self.capacity)

    @property
    def cell_v(self) -> float:
        return 3.5 + 0.7 * self.remaining - 0.004 * self.current_a

    @property
    def voltage(self) -> float:
        return self.cells * self.cell_v


class Estimate:
    """The estimate published at one control step, in PX4's frames (NED, FRD)."""

    __slots__ = ("p", "v", "q", "R", "rates", "euler", "acc_frd", "valid")

    def __init__(self, p, v, q, R, rates, euler, acc_frd, valid):
        self.p, self.v, self.q, self.R, self.rates = p, v, q, R, rates
        self.euler, self.acc_frd, self.valid = euler, acc_frd, valid


def make_estimate(p_enu, v_enu, R_enu_flu, w_flu, a_enu, noise: NoiseConfig, rng, valid: bool) -> Estimate:
    """Estimated state in NED/FRD, with seeded Gaussian sensor noise when enabled."""
    p_enu = np.asarray(p_enu, float)
    v_enu = np.asarray(v_enu, float)
    R = np.asarray(R_enu_flu, float)
    w = np.asarray(w_flu, float)
    if noise.enabled:
        n = rng.standard_normal(12)
        p_enu = p_enu + noise.pos_std * n[0:3]
        v_enu = v_enu + noise.vel_std * n[3:6]
        R = R @ _rodrigues(noise.att_std * n[6:9])
        w = w + noise.rate_std * n[9:12]
    R_ned = wire.rotation_flu_enu_to_frd_ned(R)
    # Specific force measured by the accelerometer: R^T (a - g), body FLU -> FRD.
    f_flu = R.T @ (np.asarray(a_enu, float) + np.array([0.0, 0.0, GRAVITY]))
    return Estimate(
        p=wire.enu_to_ned(p_enu),
        v=wire.enu_to_ned(v_enu),
        q=wire.matrix_to_quat_wxyz(R_ned),
        R=R_ned,
        rates=wire.body_rates_flu_to_frd(w),
        euler=wire.euler_zyx_from_matrix(R_ned),
        acc_frd=wire.body_rates_flu_to_frd(f_flu),
        valid=valid,
    )


class Streams:
    """Per-message intervals on the simulated clock (first message at ``start``)."""

    def __init__(self, rates: dict[str, float], start: float, dialect):
        self.interval: dict[str, float] = {}
        self.default: dict[str, float] = {}
        self.next_due: dict[str, float] = {}
        self._ids: dict[int, str] = {}
        for name, hz in rates.items():
            iv = 1.0 / hz if hz > 0 else 0.0
            self.interval[name] = self.default[name] = iv
            self.next_due[name] = start
            mid = getattr(dialect, f"MAVLINK_MSG_ID_{name}", None)
            if mid is not None:
                self._ids[int(mid)] = name
        self._start = start

    def name_of(self, msg_id: int) -> str | None:
        return self._ids.get(int(msg_id))

    def set_interval(self, msg_id: int, interval_us: float, t: float) -> bool:
        """SET_MESSAGE_INTERVAL: -1 disables, 0 restores the default, > 0 sets (us)."""
        name = self.name_of(msg_id)
        if name is None:
            return False
        if interval_us == -1:
            iv = 0.0
        elif interval_us == 0:
            iv = self.default[name]
        elif interval_us > 0:
            iv = interval_us * 1e-6
        else:
            return False
        self.interval[name] = iv
        self.next_due[name] = max(t, self._start)
        return True

    def due(self, t: float) -> list[str]:
        out = []
        for name, iv in self.interval.items():
            if iv <= 0:
                continue
            nd = self.next_due[name]
            if t + 1e-9 >= nd:
                out.append(name)
                nd += iv
                if nd <= t:  # fell behind (interval below the tick): do not burst
                    nd = t + iv
                self.next_due[name] = nd
        return out


class TelemetryBuilder:
    """Builds each message from the vehicle state; ``build(name, t)``."""

    def __init__(self, codec, cfg, vehicle, battery: Battery, server):
        self.codec = codec
        self.cfg = cfg
        self.veh = vehicle
        self.bat = battery
        self.server = server
        self.est: Estimate | None = None
        self.ping_seq = 0
        self.home_geo = (cfg.home_lat, cfg.home_lon, cfg.home_alt)
        self._builders: dict = {}  # message name -> bound m_* method (or None), looked up once

    def _boot_ms(self, t: float) -> int:
        return int(t * 1000.0) & 0xFFFFFFFF

    def thrust_frac(self) -> float:
        """PX4's normalised thrust of the command: thr = c MPC_THR_HOVER / g, the inverse of the
        cascade's c = g thr / MPC_THR_HOVER (so a log of sim_link and of a real PX4 convert alike)."""
        return float(self.veh.u[0]) * float(self.veh.params["MPC_THR_HOVER"]) / GRAVITY

    def build(self, name: str, t: float):
        try:
            fn = self._builders[name]
        except KeyError:
            fn = self._builders[name] = getattr(self, "m_" + name.lower(), None)
        return fn(t) if fn is not None else None

    # --- identity / status ---------------------------------------------------------------
    def m_heartbeat(self, t):
        v = self.veh
        return self.codec.heartbeat_encode(
            wire.MAV_TYPE_QUADROTOR, wire.MAV_AUTOPILOT_PX4, v.base_mode, v.custom_mode, v.system_status(t), 3
        )

    def m_sys_status(self, t):
        v = self.veh
        health = _SENSORS
        if self.est is not None and not self.est.valid:
            health &= ~_POS_BITS
        present = _SENSORS | _PREARM | (_RC if v.rc_present else 0)
        if v.rc_present:
            health |= _RC
        if v.ready(t) and v.mode_can_run(v.mode, t):
            health |= _PREARM
        b = self.bat
        return self.codec.sys_status_encode(
            present,
            present,
            health,
            250,
            int(b.voltage * 1000),
            int(b.current_a * 100),
            int(round(b.remaining * 100)),
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def m_extended_sys_state(self, t):
        return self.codec.extended_sys_state_encode(0, int(self.veh.landed_state()))

    def m_current_mode(self, t):
        v = self.veh
        return self.codec.current_mode_encode(
            _STANDARD_MODE.get(v.mode.label, 0), v.custom_mode, v.user_mode.custom_mode
        )

    def m_battery_status(self, t):
        b = self.bat
        cells = [int(b.cell_v * 1000)] * b.cells + [65535] * (10 - b.cells)
        return self.codec.battery_status_encode(
            0, 1, 1, 32767, cells, int(b.current_a * 100), int(b.used_mah), -1, int(round(b.remaining * 100)), 0, 1
        )

    def m_system_time(self, t):
        return self.codec.system_time_encode(int(time.time() * 1e6), self._boot_ms(t))

    def m_timesync(self, t):
        return self.codec.timesync_encode(0, int(t * 1e9))

    def m_ping(self, t):
        self.ping_seq = (self.ping_seq + 1) & 0xFFFFFFFF
        return self.codec.ping_encode(int(t * 1e6), self.ping_seq, 0, 0)

    def m_estimator_status(self, t):
        ok = self.est is None or self.est.valid
        return self.codec.estimator_status_encode(
            int(t * 1e6), _EST_OK if ok else 1, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0, 0.5, 0.8
        )

    def m_autopilot_version(self, t):
        sysid = self.cfg.sysid
        return self.codec.autopilot_version_encode(
            CAPABILITIES,
            FLIGHT_SW_VERSION,
            FLIGHT_SW_VERSION,
            OS_SW_VERSION,
            1,
            [0x00, 0x00, 0x00, 0x57, 0x91, 0x53, 0xA3, 0x6E],
            [0] * 8,
            [0] * 8,
            0,
            0,
            0x5151_0000_0000_0000 | sysid,
            [sysid] + [0] * 17,
        )

    def m_protocol_version(self, t):
        return self.codec.protocol_version_encode(200, 100, 200, [0] * 8, [0] * 8)

    def m_home_position(self, t):
        hn = wire.enu_to_ned(self.veh.home)
        lat, lon, alt = wire.ned_to_geodetic(hn, *self.home_geo)
        return self.codec.home_position_encode(
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000)),
            float(hn[0]),
            float(hn[1]),
            float(hn[2]),
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            int(t * 1e6),
        )

    # --- state estimate --------------------------------------------------------------------
    def m_attitude(self, t):
        e = self.est
        r, p, y = e.euler
        return self.codec.attitude_encode(self._boot_ms(t), r, p, y, *map(float, e.rates))

    def m_attitude_quaternion(self, t):
        e = self.est
        return self.codec.attitude_quaternion_encode(
            self._boot_ms(t), *map(float, e.q), *map(float, e.rates), [0.0, 0.0, 0.0, 0.0]
        )

    def m_local_position_ned(self, t):
        e = self.est
        if not e.valid:
            return None
        return self.codec.local_position_ned_encode(self._boot_ms(t), *map(float, e.p), *map(float, e.v))

    def m_odometry(self, t):
        e = self.est
        if not e.valid:
            return None
        return self.codec.odometry_encode(
            int(t * 1e6),
            wire.MAV_FRAME_LOCAL_NED,
            wire.MAV_FRAME_LOCAL_NED,
            *map(float, e.p),
            [float(x) for x in e.q],
            *map(float, e.v),
            *map(float, e.rates),
            _ODOM_POSE_COV,
            _ODOM_VEL_COV,
            self.server.estimator.reset_counter & 0xFF,
            0,
            100,
        )

    def _geo(self):
        e = self.est
        return wire.ned_to_geodetic(e.p, *self.home_geo)

    def m_global_position_int(self, t):
        e = self.est
        if not e.valid:
            return None
        lat, lon, alt = self._geo()
        hdg = int(round(math.degrees(e.euler[2]) * 100)) % 36000
        return self.codec.global_position_int_encode(
            self._boot_ms(t),
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000)),
            int(round(-e.p[2] * 1000)),
            int(round(e.v[0] * 100)),
            int(round(e.v[1] * 100)),
            int(round(e.v[2] * 100)),
            hdg,
        )

    def m_gps_raw_int(self, t):
        e = self.est
        lat, lon, alt = self._geo()
        vel = int(round(math.hypot(e.v[0], e.v[1]) * 100))
        cog = int(round(math.degrees(math.atan2(e.v[1], e.v[0])) * 100)) % 36000
        return self.codec.gps_raw_int_encode(
            int(t * 1e6), 3, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), 80, 120, vel, cog, 10
        )

    def m_vfr_hud(self, t):
        e = self.est
        gs = float(math.hypot(e.v[0], e.v[1]))
        hdg = int(round(math.degrees(e.euler[2]))) % 360
        thr = int(round(min(max(self.thrust_frac(), 0.0), 1.0) * 100)) if self.veh.armed else 0
        return self.codec.vfr_hud_encode(gs, gs, hdg, thr, float(self.home_geo[2] - e.p[2]), float(-e.v[2]))

    def m_altitude(self, t):
        e = self.est
        alt = float(self.home_geo[2] - e.p[2])
        return self.codec.altitude_encode(
            int(t * 1e6), alt, alt, float(-e.p[2]), float(-e.p[2]), float("nan"), float(-e.p[2])
        )

    def m_highres_imu(self, t):
        e = self.est
        mag = e.R.T @ _MAG_NED  # NED -> FRD
        alt = float(self.home_geo[2] - e.p[2])
        press = 1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588
        return self.codec.highres_imu_encode(
            int(t * 1e6),
            *map(float, e.acc_frd),
            *map(float, e.rates),
            *map(float, mag),
            press,
            0.0,
            alt,
            35.0,
            0x1FFF,
            0,
        )

    # --- controller ---------------------------------------------------------------------------
    def m_attitude_target(self, t):
        """The controller's command u = (c, w): thrust normalised as PX4's (``thrust_frac``), body
        rates FRD.
        The attitude field is not a setpoint here (type_mask ATTITUDE_IGNORE, 128)."""
        v = self.veh
        rates = wire.body_rates_flu_to_frd(v.u[1:4])
        q = self.est.q if self.est is not None else [1.0, 0.0, 0.0, 0.0]
        return self.codec.attitude_target_encode(
            self._boot_ms(t), 128, [float(x) for x in q], *map(float, rates), float(self.thrust_frac())
        )

    def m_position_target_local_ned(self, t):
        v = self.veh
        nan = float("nan")
        if v.target_kind == "idle":
            return self.codec.position_target_local_ned_encode(
                self._boot_ms(t),
                wire.MAV_FRAME_LOCAL_NED,
                63,
                nan,
                nan,
                nan,
                nan,
                nan,
                nan,
                0.0,
                0.0,
                100.0,
                float(wire.yaw_enu_to_ned(v.yaw)),
                0.0,
            )
        s = wire.setpoint_enu_to_ned(v.r)
        if v.target_kind == "descend":
            return self.codec.position_target_local_ned_encode(
                self._boot_ms(t),
                wire.MAV_FRAME_LOCAL_NED,
                31,
                nan,
                nan,
                nan,
                nan,
                nan,
                s["vz"],
                s["afx"],
                s["afy"],
                s["afz"],
                s["yaw"],
                s["yaw_rate"],
            )
        return self.codec.position_target_local_ned_encode(
            self._boot_ms(t),
            wire.MAV_FRAME_LOCAL_NED,
            0,
            s["x"],
            s["y"],
            s["z"],
            s["vx"],
            s["vy"],
            s["vz"],
            s["afx"],
            s["afy"],
            s["afz"],
            s["yaw"],
            s["yaw_rate"],
        )
