"""Frames: the project works in ENU (x east, y north, z up) with a FLU body; PX4 works in NED
with an FRD body. Every conversion between the two, and between local NED and geodetic
coordinates, lives here and nowhere else."""

from __future__ import annotations

import math

import numpy as np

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


def interp_angle(t, ts, angle):
    """An angle sampled at ts (rad) interpolated at t through its unwrapped track (never the short
    way round the wrong side of +-pi), wrapped to [-pi, pi)."""
    return wrap_pi(np.interp(t, ts, np.unwrap(np.asarray(angle, dtype=float))))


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
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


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


#: setpoint_enu_to_ned's gather and signs: enu_to_ned (swap x and y, negate z) applied to each of
#: the p, v, a, j triples of a 14-value reference at once.
_SP_NED_INDEX = np.array([1, 0, 2, 4, 3, 5, 7, 6, 8, 10, 9, 11])
_SP_NED_SIGN = np.tile([1.0, 1.0, -1.0], 4)
_SP_NED_KEYS = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "jx", "jy", "jz")


def setpoint_enu_to_ned(r14) -> dict:
    """A 14-value ENU reference [p, v, a, j, yaw, yaw_rate] -> the NED fields of message 84 + jerk.

    Returns plain floats: x, y, z, vx, vy, vz, afx, afy, afz, jx, jy, jz, yaw, yaw_rate. The
    streamer calls it at 100 Hz: one gather for the twelve vector entries (``enu_to_ned``'s rule,
    tests/test_wire.py holds the two equal) and float arithmetic for yaw (``yaw_enu_to_ned``,
    ``yaw_rate_enu_to_ned``), not a NumPy call chain per field.
    """
    r = np.asarray(r14, dtype=float)
    if r.shape != (14,):
        raise ValueError(f"setpoint must have 14 values, got shape {r.shape}")
    out = dict(zip(_SP_NED_KEYS, (r[_SP_NED_INDEX] * _SP_NED_SIGN).tolist()))
    yaw, rate = r[12:14].tolist()
    out["yaw"] = (math.pi / 2.0 - yaw + math.pi) % (2.0 * math.pi) - math.pi
    out["yaw_rate"] = -rate
    return out


def setpoint_ned_to_enu(x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate, jx=0.0, jy=0.0, jz=0.0) -> np.ndarray:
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
# Euler angles, BODY_NED setpoints, local NED <-> geodetic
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


def geodetic_to_ned(
    lat_deg: float, lon_deg: float, alt_m: float, lat0_deg: float, lon0_deg: float, alt0_m: float
) -> np.ndarray:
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
