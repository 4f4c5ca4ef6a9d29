"""PX4's own log of a flight (ULog, read with pyulog): its estimate, SIH's ground truth, and the
setpoints it flew, in the project's frame.

PX4 SITL with SIH logs ``vehicle_local_position`` (EKF2's estimate) and
``vehicle_local_position_groundtruth`` (the simulator's truth) in its local frame, NED, and
``trajectory_setpoint`` (what the OFFBOARD setpoints became), and the attitude beside its truth
(``vehicle_attitude`` and ``vehicle_attitude_groundtruth``, quaternions NED/FRD; the true body rates
``vehicle_angular_velocity_groundtruth``, FRD), and PX4's parameters at the log's start. Times are PX4's boot clock in
microseconds, the clock of ODOMETRY.time_usec. Here every series is on that clock in seconds,
positions in ENU metres (``groundstation.wire.frames``, the one conversion), z up.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from groundstation.wire import frames

__all__ = ["AttitudeTrack", "PX4Ulog", "Track", "UlogError", "read_px4_ulog"]


class UlogError(ValueError):
    """A ULog that cannot be read or lacks what is asked of it (file and reason in the message)."""


@dataclass(frozen=True)
class Track:
    """t (n,) s on PX4's boot clock; p, v (n, 3) ENU m, m/s (NaN where PX4 logged none)."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray

    def at(self, t) -> np.ndarray:
        """Position (m, 3) interpolated at times t (s, PX4's boot clock)."""
        t = np.asarray(t, float)
        return np.stack([np.interp(t, self.t, self.p[:, k]) for k in range(3)], axis=-1)


@dataclass(frozen=True)
class AttitudeTrack:
    """t (n,) s on PX4's boot clock; R (n, 3, 3) world-from-body, ENU/FLU; w (n, 3) body rates FLU
    rad/s, or None where the log has none (the estimate's attitude is logged without them)."""

    t: np.ndarray
    R: np.ndarray
    w: np.ndarray | None

    def yaw(self) -> np.ndarray:
        """Heading (rad, ENU: from east, counter-clockwise), wrapped to (-pi, pi]."""
        return np.arctan2(self.R[:, 1, 0], self.R[:, 0, 0])


@dataclass(frozen=True)
class PX4Ulog:
    """One ULog: arming times (s, PX4's boot clock), the estimate, SIH's truth in EKF2's local frame
    (None, and why in ``truth_reason``, without SIH or without one EKF2 origin), and the
    trajectory setpoints (p and v as a Track, a in ``setpoint_acc``)."""

    path: Path
    armed_at: tuple[float, ...]
    estimate: Track
    truth: Track | None
    truth_reason: str
    setpoint: Track
    setpoint_acc: np.ndarray
    attitude: AttitudeTrack | None = None
    truth_attitude: AttitudeTrack | None = None
    params: dict = field(default_factory=dict)  # PX4's parameters at the log's start (name -> value)

    def first_arming(self) -> float:
        if not self.armed_at:
            raise UlogError(f"{self.path}: the vehicle was never armed in this log")
        return self.armed_at[0]


def _topic(ulog, name: str):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0:
            return d.data
    return None


def _ned(data, *keys) -> np.ndarray:
    """(n, 3) ENU from three NED columns (missing or NaN columns stay NaN)."""
    cols = [np.asarray(data[k], float) if k in data else np.full(len(data["timestamp"]), np.nan) for k in keys]
    return frames.ned_to_enu(np.stack(cols, axis=-1))


def _time(data) -> np.ndarray:
    """The sample's time (s): ``timestamp_sample`` where the topic has it (ODOMETRY.time_usec is
    EKF2's timestamp_sample), else ``timestamp``."""
    return np.asarray(data["timestamp_sample" if "timestamp_sample" in data else "timestamp"], float) * 1e-6


def _track(data, pos, vel) -> Track:
    return Track(t=_time(data), p=_ned(data, *pos), v=_ned(data, *vel))


def _truth_in_ekf_frame(path: Path, lp, gt) -> Track:
    """SIH's truth in EKF2's local frame. The two topics' local frames have different origins
    (their ref_lat/ref_lon/ref_alt: 0.33 m north and 0.53 m in height apart in
    ../shared/px4-flights/full_flight), so the truth goes to geodetic about SIH's origin and back to
    NED about EKF2's (``wire.frames``, PX4's azimuthal equidistant projection)."""
    ok = (
        np.isfinite(np.asarray(lp["ref_lat"], float))
        & (np.asarray(lp["xy_global"]) > 0)
        & (np.asarray(lp["z_global"]) > 0)
    )
    refs = {(float(lp["ref_lat"][i]), float(lp["ref_lon"][i]), float(lp["ref_alt"][i])) for i in np.flatnonzero(ok)}
    if len(refs) != 1:
        raise UlogError(f"{path}: EKF2's local origin is {'never set' if not refs else 'moved'} in this log")
    e_ref = refs.pop()
    g_ref = (float(gt["ref_lat"][0]), float(gt["ref_lon"][0]), float(gt["ref_alt"][0]))
    raw = np.stack([np.asarray(gt[k], float) for k in ("x", "y", "z")], axis=-1)
    ned = np.array([frames.geodetic_to_ned(*frames.ned_to_geodetic(p, *g_ref), *e_ref) for p in raw]).reshape(-1, 3)
    return Track(t=_time(gt), p=frames.ned_to_enu(ned), v=_ned(gt, "vx", "vy", "vz"))


def _attitude(att, rates=None) -> AttitudeTrack | None:
    """The attitude topic as ENU/FLU rotations (``wire.frames``), with the body rates of ``rates``
    (same clock, FRD) interpolated onto its samples."""
    if att is None or "q[0]" not in att:
        return None
    t = _time(att)
    q = np.stack([np.asarray(att[f"q[{i}]"], float) for i in range(4)], axis=-1)
    R = np.array([frames.quat_wxyz_to_matrix(frames.quat_frd_ned_to_flu_enu(x)) for x in q]).reshape(-1, 3, 3)
    w = None
    if rates is not None and "xyz[0]" in rates:
        tw = _time(rates)
        wf = frames.body_rates_frd_to_flu(np.stack([np.asarray(rates[f"xyz[{i}]"], float) for i in range(3)], -1))
        w = np.stack([np.interp(t, tw, wf[:, k]) for k in range(3)], axis=-1)
    return AttitudeTrack(t=t, R=R, w=w)


def read_px4_ulog(path: str | os.PathLike) -> PX4Ulog:
    """Read PX4's ULog at path. Raises :class:`UlogError` for a file pyulog cannot parse or one
    without the estimate or the setpoints."""
    from pyulog import ULog

    path = Path(path)
    try:
        u = ULog(str(path))
    except Exception as exc:  # pyulog raises whatever its parser met
        raise UlogError(f"{path}: not a readable ULog ({type(exc).__name__}: {exc})") from None
    lp = _topic(u, "vehicle_local_position")
    sp = _topic(u, "trajectory_setpoint")
    if lp is None or sp is None:
        raise UlogError(f"{path}: no vehicle_local_position or trajectory_setpoint in this log")
    gt = _topic(u, "vehicle_local_position_groundtruth")
    arm = _topic(u, "actuator_armed")
    armed_at: list[float] = []
    if arm is not None:
        a = np.asarray(arm["armed"]) > 0
        rising = np.flatnonzero(a & ~np.concatenate([[False], a[:-1]]))
        armed_at = [float(arm["timestamp"][i]) * 1e-6 for i in rising]
    truth, why = None, "no vehicle_local_position_groundtruth (not SIH?)"
    if gt is not None:
        try:
            truth, why = _truth_in_ekf_frame(path, lp, gt), ""
        except UlogError as exc:
            why = str(exc)
    return PX4Ulog(
        path=path,
        armed_at=tuple(armed_at),
        estimate=_track(lp, ("x", "y", "z"), ("vx", "vy", "vz")),
        truth=truth,
        truth_reason=why,
        setpoint=_track(
            sp, ("position[0]", "position[1]", "position[2]"), ("velocity[0]", "velocity[1]", "velocity[2]")
        ),
        setpoint_acc=_ned(sp, "acceleration[0]", "acceleration[1]", "acceleration[2]"),
        attitude=_attitude(_topic(u, "vehicle_attitude")),
        truth_attitude=_attitude(
            _topic(u, "vehicle_attitude_groundtruth"), _topic(u, "vehicle_angular_velocity_groundtruth")
        ),
        params={str(k): float(v) for k, v in (u.initial_parameters or {}).items()},
    )
