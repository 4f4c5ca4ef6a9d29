"""What is on the wire between the ground station and a PX4-like vehicle.

The one module both sides (``groundstation`` and ``sim_link``) use for MAVLink: the project's
dialect (development.xml plus a private jerk message, generated from ``dialect/gs_px4.xml`` with
pymavlink's mavgen), codec set-up (MAVLink 2), PX4's custom-mode encoding, the NED/ENU frame
conversions and PX4's parameter encoding. It imports only the standard library, numpy and pymavlink,
so that a vehicle process starts fast.

Frames: the project works in ENU (x east, y north, z up) with a FLU body; PX4 works in NED with an
FRD body. Every conversion between the two lives here and nowhere else.
"""

from __future__ import annotations

import contextlib
import enum
import hashlib
import importlib.util
import io
import math
import os
import shutil
import struct
import sys
import tempfile
from functools import lru_cache
from pathlib import Path
from types import ModuleType

import numpy as np

# --------------------------------------------------------------------------------------------
# Dialect and codec
# --------------------------------------------------------------------------------------------

DIALECT_XML = Path(__file__).with_name("dialect") / "gs_px4.xml"
DIALECT_NAME = "gs_px4"


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dynaware-groundstation" / "mavlink"


@lru_cache(maxsize=1)
def dialect() -> ModuleType:
    """The generated dialect module (cached on disk by the XML's hash and pymavlink's version).

    The dialect is defined once, in ``dialect/gs_px4.xml``; generating it takes a fraction of a
    second, so it is generated on first use rather than committed as 1.8 MB of generated code.
    """
    import pymavlink
    from pymavlink.generator import mavgen

    xml = DIALECT_XML.read_bytes()
    version = getattr(pymavlink, "__version__", "") or _pymavlink_version()
    key = hashlib.sha256(xml + version.encode()).hexdigest()[:16]
    out_dir = _cache_dir() / key
    out_py = out_dir / f"{DIALECT_NAME}.py"
    if not out_py.exists():
        src = Path(pymavlink.__file__).parent / "dialects" / "v20"
        with tempfile.TemporaryDirectory() as tmp:
            for name in ("development.xml", "common.xml", "standard.xml", "minimal.xml"):
                shutil.copy(src / name, tmp)
            shutil.copy(DIALECT_XML, tmp)
            opts = mavgen.Opts(os.path.join(tmp, DIALECT_NAME), wire_protocol="2.0",
                               language="Python3", validate=False)
            # mavgen prints its progress; keep the operator's terminal clean.
            with contextlib.redirect_stdout(io.StringIO()):
                ok = mavgen.mavgen(opts, [os.path.join(tmp, DIALECT_XML.name)])
            if not ok:
                raise RuntimeError(f"mavgen failed to generate the dialect from {DIALECT_XML}")
            out_dir.mkdir(parents=True, exist_ok=True)
            # Atomic publish: parallel processes may generate at the same time.
            fd, tmp_py = tempfile.mkstemp(dir=out_dir, suffix=".py")
            os.close(fd)
            shutil.copy(os.path.join(tmp, f"{DIALECT_NAME}.py"), tmp_py)
            os.replace(tmp_py, out_py)
    spec = importlib.util.spec_from_file_location(f"_{DIALECT_NAME}_{key}", out_py)
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _pymavlink_version() -> str:
    try:
        from importlib.metadata import version

        return version("pymavlink")
    except Exception:  # pragma: no cover - metadata missing only in odd installs
        return "unknown"


def make_codec(src_system: int, src_component: int):
    """A MAVLink 2 codec (pymavlink ``MAVLink`` object) with our dialect and identity.

    ``robust_parsing`` makes the parser skip garbage instead of raising: bad bytes are counted by
    the caller (``codec.total_receive_errors``) and dropped.
    """
    d = dialect()
    codec = d.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
    codec.robust_parsing = True
    return codec


def parse_datagram(codec, data: bytes) -> list:
    """All complete messages in one datagram; unknown ids and bad bytes are skipped quietly.

    PX4 sends ids from its development dialect (410, 411, 8, 380) that pymavlink's common set
    lacks; they come back as ``MAVLink_unknown`` / bad data and are dropped here.
    """
    out = []
    try:
        msgs = codec.parse_buffer(data) or []
    except Exception:
        # A malformed packet that the robust parser still chokes on: drop the datagram.
        codec.total_receive_errors += 1
        return out
    for m in msgs:
        if m.get_type() in ("BAD_DATA",) or m.get_type().startswith("UNKNOWN"):
            continue
        out.append(m)
    return out


# --------------------------------------------------------------------------------------------
# PX4 identity and custom modes (src/modules/commander/px4_custom_mode.h)
# --------------------------------------------------------------------------------------------

MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128


class MainMode(enum.IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSubMode(enum.IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class PX4Mode(enum.Enum):
    """PX4 flight modes by (main, sub), with their HEARTBEAT custom_mode value."""

    MANUAL = (MainMode.MANUAL, 0)
    ALTCTL = (MainMode.ALTCTL, 0)
    POSCTL = (MainMode.POSCTL, 0)
    ACRO = (MainMode.ACRO, 0)
    OFFBOARD = (MainMode.OFFBOARD, 0)
    STABILIZED = (MainMode.STABILIZED, 0)
    AUTO_TAKEOFF = (MainMode.AUTO, AutoSubMode.TAKEOFF)
    AUTO_LOITER = (MainMode.AUTO, AutoSubMode.LOITER)
    AUTO_MISSION = (MainMode.AUTO, AutoSubMode.MISSION)
    AUTO_RTL = (MainMode.AUTO, AutoSubMode.RTL)
    AUTO_LAND = (MainMode.AUTO, AutoSubMode.LAND)

    @property
    def main(self) -> int:
        return int(self.value[0])

    @property
    def sub(self) -> int:
        return int(self.value[1])

    @property
    def custom_mode(self) -> int:
        return encode_custom_mode(self.main, self.sub)

    @property
    def label(self) -> str:
        """PX4's spelling, e.g. ``AUTO.LOITER``."""
        return self.name.replace("_", ".", 1) if self.name.startswith("AUTO_") else self.name

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> "PX4Mode | None":
        main, sub = decode_custom_mode(custom_mode)
        for mode in cls:
            if mode.main == main and (mode.sub == sub or (main != MainMode.AUTO and sub == 0)):
                return mode
        return None

    @classmethod
    def from_label(cls, label: str) -> "PX4Mode":
        for mode in cls:
            if mode.label == label or mode.name == label:
                return mode
        raise ValueError(f"unknown PX4 mode {label!r}")


def encode_custom_mode(main: int, sub: int = 0) -> int:
    """custom_mode = main_mode << 16 | sub_mode << 24 (PX4's union of two bytes at offsets 2, 3)."""
    return ((int(main) & 0xFF) << 16) | ((int(sub) & 0xFF) << 24)


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def mode_label(custom_mode: int) -> str:
    mode = PX4Mode.from_custom_mode(custom_mode)
    if mode is None:
        main, sub = decode_custom_mode(custom_mode)
        return f"UNKNOWN({main}.{sub})"
    return mode.label


# Observed base_mode values (px4-capture): AUTO.LOITER disarmed 29 (0x1d), armed 157 (0x9d);
# OFFBOARD armed 145 (0x91), disarmed 17 (0x11); POSCTL armed 209 (0xd1); AUTO.LAND armed 157.
_BASE_MODE_FLAGS = {
    MainMode.MANUAL: 0x40 | 0x01,          # manual input enabled + custom
    MainMode.STABILIZED: 0x40 | 0x10 | 0x01,
    MainMode.ACRO: 0x40 | 0x01,
    MainMode.ALTCTL: 0x40 | 0x10 | 0x01,
    MainMode.POSCTL: 0x40 | 0x10 | 0x01,   # 0x51 (0xd1 armed), as captured
    MainMode.AUTO: 0x10 | 0x08 | 0x04 | 0x01,  # 0x1d (0x9d armed), as captured
    MainMode.OFFBOARD: 0x10 | 0x01,        # 0x11 (0x91 armed), as captured
}


def base_mode_for(custom_mode: int, armed: bool) -> int:
    """HEARTBEAT base_mode as PX4 sends it: CUSTOM_MODE_ENABLED, the mode's flags, ARMED."""
    main, _ = decode_custom_mode(custom_mode)
    flags = _BASE_MODE_FLAGS.get(main, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    return flags | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)



class SystemStatus(enum.IntEnum):
    UNINIT = 0
    BOOT = 1
    CALIBRATING = 2
    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5
    EMERGENCY = 6
    POWEROFF = 7


class LandedState(enum.IntEnum):
    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Result(enum.IntEnum):
    """MAV_RESULT of COMMAND_ACK."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6


# MAV_CMD ids used by the project.
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
ARM_FORCE_MAGIC = 21196

# SET_POSITION_TARGET_LOCAL_NED type_mask bits: a set bit IGNORES the field.
TM_X, TM_Y, TM_Z = 1, 2, 4
TM_VX, TM_VY, TM_VZ = 8, 16, 32
TM_AX, TM_AY, TM_AZ = 64, 128, 256
TM_FORCE = 512
TM_YAW = 1024
TM_YAW_RATE = 2048
TM_POS = TM_X | TM_Y | TM_Z
TM_VEL = TM_VX | TM_VY | TM_VZ
TM_ACC = TM_AX | TM_AY | TM_AZ
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_ENU = 4
MAV_FRAME_BODY_NED = 8

# --------------------------------------------------------------------------------------------
# Frames: ENU/FLU (project) <-> NED/FRD (PX4)
# --------------------------------------------------------------------------------------------

# The same permutation maps ENU->NED and NED->ENU (it is its own inverse).
_P = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def enu_to_ned(v) -> np.ndarray:
    """(x east, y north, z up) -> (north, east, down), for positions, velocities, accelerations, jerks."""
    v = np.asarray(v, dtype=float)
    return v[..., [1, 0, 2]] * np.array([1.0, 1.0, -1.0])


def ned_to_enu(v) -> np.ndarray:
    """(north, east, down) -> (x east, y north, z up)."""
    v = np.asarray(v, dtype=float)
    return v[..., [1, 0, 2]] * np.array([1.0, 1.0, -1.0])


def wrap_pi(a):
    """Wrap an angle to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + math.pi) % (2.0 * math.pi) - math.pi


def yaw_enu_to_ned(yaw_enu):
    """ENU heading (from east, counter-clockwise) -> NED heading (from north, clockwise)."""
    return wrap_pi(math.pi / 2.0 - np.asarray(yaw_enu, dtype=float))


def yaw_ned_to_enu(yaw_ned):
    return wrap_pi(math.pi / 2.0 - np.asarray(yaw_ned, dtype=float))


def yaw_rate_enu_to_ned(rate_enu):
    """A heading rate changes sign between the two conventions (z up vs z down)."""
    return -np.asarray(rate_enu, dtype=float)


yaw_rate_ned_to_enu = yaw_rate_enu_to_ned

# Body FRD -> body FLU is a rotation of pi about x: diag(1, -1, -1).
_F = np.diag([1.0, -1.0, -1.0])


def rotation_frd_ned_to_flu_enu(R_ned_frd) -> np.ndarray:
    """World-from-body rotation: PX4's (NED from FRD) -> the project's (ENU from FLU)."""
    return _P @ np.asarray(R_ned_frd, dtype=float) @ _F


def rotation_flu_enu_to_frd_ned(R_enu_flu) -> np.ndarray:
    return _P @ np.asarray(R_enu_flu, dtype=float) @ _F


def quat_wxyz_to_matrix(q) -> np.ndarray:
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n == 0.0:
        raise ValueError("zero quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat_wxyz(R) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_frd_ned_to_flu_enu(q_wxyz) -> np.ndarray:
    """PX4 attitude quaternion (w, x, y, z; body FRD to NED) -> ENU-from-FLU quaternion (w, x, y, z)."""
    return matrix_to_quat_wxyz(rotation_frd_ned_to_flu_enu(quat_wxyz_to_matrix(q_wxyz)))


def quat_flu_enu_to_frd_ned(q_wxyz) -> np.ndarray:
    return matrix_to_quat_wxyz(rotation_flu_enu_to_frd_ned(quat_wxyz_to_matrix(q_wxyz)))


def body_rates_frd_to_flu(w) -> np.ndarray:
    """Body rates (roll, pitch, yaw rate) FRD <-> FLU: y and z change sign. Its own inverse."""
    w = np.asarray(w, dtype=float)
    return w * np.array([1.0, -1.0, -1.0])


body_rates_flu_to_frd = body_rates_frd_to_flu


def setpoint_enu_to_ned(r14) -> dict:
    """A 14-value ENU reference [p, v, a, j, yaw, yaw_rate] -> the NED fields of message 84 + jerk.

    Returns plain floats: x, y, z, vx, vy, vz, afx, afy, afz, jx, jy, jz, yaw, yaw_rate.
    """
    r = np.asarray(r14, dtype=float)
    if r.shape != (14,):
        raise ValueError(f"setpoint must have 14 values, got shape {r.shape}")
    p, v, a, j = (enu_to_ned(r[i:i + 3]) for i in (0, 3, 6, 9))
    return {
        "x": float(p[0]), "y": float(p[1]), "z": float(p[2]),
        "vx": float(v[0]), "vy": float(v[1]), "vz": float(v[2]),
        "afx": float(a[0]), "afy": float(a[1]), "afz": float(a[2]),
        "jx": float(j[0]), "jy": float(j[1]), "jz": float(j[2]),
        "yaw": float(yaw_enu_to_ned(r[12])), "yaw_rate": float(yaw_rate_enu_to_ned(r[13])),
    }


def setpoint_ned_to_enu(x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate,
                        jx=0.0, jy=0.0, jz=0.0) -> np.ndarray:
    """The inverse of ``setpoint_enu_to_ned``; NaN (ignored) fields stay NaN."""
    out = np.empty(14)
    out[0:3] = ned_to_enu([x, y, z])
    out[3:6] = ned_to_enu([vx, vy, vz])
    out[6:9] = ned_to_enu([afx, afy, afz])
    out[9:12] = ned_to_enu([jx, jy, jz])
    out[12] = yaw_ned_to_enu(yaw)
    out[13] = yaw_rate_ned_to_enu(yaw_rate)
    return out


# --------------------------------------------------------------------------------------------
# Parameters on the wire (PX4 encodes integers "bytewise" in the float field)
# --------------------------------------------------------------------------------------------

MAV_PARAM_TYPE_UINT8 = 1
MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_UINT16 = 3
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_UINT32 = 5
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

_INT_FORMATS = {
    MAV_PARAM_TYPE_UINT8: "<B", MAV_PARAM_TYPE_INT8: "<b",
    MAV_PARAM_TYPE_UINT16: "<H", MAV_PARAM_TYPE_INT16: "<h",
    MAV_PARAM_TYPE_UINT32: "<I", MAV_PARAM_TYPE_INT32: "<i",
}


def encode_param_value(value: float | int, param_type: int) -> float:
    """Value -> the float that goes into PARAM_VALUE / PARAM_SET.param_value (PX4 bytewise)."""
    if param_type == MAV_PARAM_TYPE_REAL32:
        return float(np.float32(value))
    fmt = _INT_FORMATS.get(param_type)
    if fmt is None:
        raise ValueError(f"unsupported MAV_PARAM_TYPE {param_type}")
    if float(value) != int(value):
        raise ValueError(f"integer parameter cannot take {value!r}")
    raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
    return struct.unpack("<f", raw)[0]


def decode_param_value(param_value: float, param_type: int) -> float | int:
    """The float in PARAM_VALUE.param_value -> the parameter's value (int for integer types)."""
    if param_type == MAV_PARAM_TYPE_REAL32:
        return float(param_value)
    fmt = _INT_FORMATS.get(param_type)
    if fmt is None:
        raise ValueError(f"unsupported MAV_PARAM_TYPE {param_type}")
    raw = struct.pack("<f", float(param_value))
    size = struct.calcsize(fmt)
    return struct.unpack(fmt, raw[:size])[0]


def param_id_str(param_id) -> str:
    """PARAM_VALUE.param_id (bytes or str, NUL padded to 16) -> str."""
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", errors="replace")
    return param_id.split("\x00", 1)[0]


# --------------------------------------------------------------------------------------------
# STATUSTEXT as PX4 words it
# --------------------------------------------------------------------------------------------

STATUSTEXT_CHUNK = 50


def statustext_chunks(text: str) -> list[bytes]:
    """PX4 ends every text with a TAB and splits texts over 50 characters into 50-byte chunks."""
    raw = (text + "\t").encode("ascii", errors="replace")
    return [raw[i:i + STATUSTEXT_CHUNK] for i in range(0, len(raw), STATUSTEXT_CHUNK)] or [b""]


def join_statustext(chunks: list) -> str:
    text = "".join(c.decode("ascii", errors="replace") if isinstance(c, bytes) else c for c in chunks)
    return text.split("\x00", 1)[0].rstrip("\t")


# --------------------------------------------------------------------------------------------
# Added for sim_link (issue 5): Euler angles, BODY_NED setpoints, local NED <-> geodetic
# --------------------------------------------------------------------------------------------

def euler_zyx_from_matrix(R) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a world-from-body rotation, ZYX convention (as PX4's ATTITUDE for
    the NED-from-FRD matrix)."""
    R = np.asarray(R, dtype=float)
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def body_ned_to_local_ned(vec_body, yaw_ned: float) -> np.ndarray:
    """A MAV_FRAME_BODY_NED vector (x forward, y right, z down, heading-aligned) -> local NED,
    by the vehicle's NED heading (PX4 rotates BODY_NED setpoints by the current yaw)."""
    v = np.asarray(vec_body, dtype=float)
    c, s = math.cos(yaw_ned), math.sin(yaw_ned)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


EARTH_RADIUS = 6371000.0


def ned_to_geodetic(ned, lat0_deg: float, lon0_deg: float, alt0_m: float) -> tuple[float, float, float]:
    """Local NED (m) about a reference point -> (lat deg, lon deg, alt m AMSL), azimuthal
    equidistant projection as PX4's map_projection (exact enough over a few km)."""
    n, e, d = (float(x) for x in np.asarray(ned, dtype=float)[:3])
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    x, y = n / EARTH_RADIUS, e / EARTH_RADIUS
    c = math.hypot(x, y)
    if c < 1e-12:
        return lat0_deg, lon0_deg, alt0_m - d
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
    lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
    return math.degrees(lat), math.degrees(lon), alt0_m - d


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float, lat0_deg: float, lon0_deg: float,
                    alt0_m: float) -> np.ndarray:
    """The inverse of ``ned_to_geodetic``."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    cos_c = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * math.cos(lon - lon0)
    cos_c = max(-1.0, min(1.0, cos_c))
    c = math.acos(cos_c)
    k = 1.0 if c < 1e-12 else c / math.sin(c)
    n = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * math.cos(lon - lon0)) * EARTH_RADIUS
    e = k * math.cos(lat) * math.sin(lon - lon0) * EARTH_RADIUS
    return np.array([n, e, alt0_m - alt_m])
