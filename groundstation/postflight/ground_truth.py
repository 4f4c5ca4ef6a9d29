"""Where the vehicle really was: the ground truth beside the estimate, when the flight folder has it.

The ground station sees only the vehicle's estimate (ODOMETRY), so the tracking error it logs is
*estimate versus reference*. On PX4 SITL the estimate is EKF2's over SIH's simulated sensors and it
is off the truth by tenths of a metre; SIH's truth is in PX4's own log (``px4.ulg``, copied into the
flight folder by the PX4 harness), and sim_link writes its own (``vehicle_truth.csv``, written by
``sim_link --truth-log``; the rehearsal keeps it). This module reads either and reports, over the
flight under the plan and on the ground before it:

- the estimate's error (estimate - truth), RMS and max, per axis and in norm;
- the tracking error of the vehicle as it really flew (truth - reference as sent), beside the
  logged one (estimate - reference as sent).

Both sources are on the vehicle's boot clock (ODOMETRY.time_usec's), which the analysis maps to
the ground station's with its TIMESYNC alignment; positions are ENU in PX4's local frame.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundstation.wire import frames

__all__ = ["TRUTH_CSV_HEADER", "TruthTrack", "compare", "load_truth"]

#: sim_link's truth log (``--truth-log``): PX4's local frame NED, time on the vehicle's boot clock.
TRUTH_CSV_HEADER = ("time_boot_us", "x_m", "y_m", "z_m", "yaw_rad", "est_x_m", "est_y_m", "est_z_m", "est_yaw_rad")


@dataclass(frozen=True)
class TruthTrack:
    """t (n,) s on the vehicle's boot clock; p (n, 3) true position, ENU m; source: where from;
    yaw (n,) the true heading, ENU rad (None where the source has none)."""

    t: np.ndarray
    p: np.ndarray
    source: str
    yaw: np.ndarray | None = None


def _from_csv(path: Path) -> TruthTrack:
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows or tuple(rows[0]) != TRUTH_CSV_HEADER:
        raise ValueError(f"{path}: not a truth log (header {rows[0] if rows else 'missing'})")
    try:
        a = np.array([[float(x) for x in r[:5]] for r in rows[1:] if r], float).reshape(-1, 5)
    except ValueError as exc:
        raise ValueError(f"{path}: unreadable row ({exc})") from None
    return TruthTrack(
        t=a[:, 0] * 1e-6,
        p=frames.ned_to_enu(a[:, 1:4]),
        source="sim_link (vehicle_truth.csv)",
        yaw=frames.yaw_ned_to_enu(a[:, 4]),
    )


def load_truth(folder: str | os.PathLike) -> tuple[TruthTrack | None, str]:
    """The folder's ground truth, or None and why not. PX4's ULog first (the autopilot's own), else
    sim_link's truth log. A file that is there but unreadable is said, never skipped silently."""
    folder = Path(folder)
    ulg, csv_path = folder / "px4.ulg", folder / "vehicle_truth.csv"
    if ulg.is_file():
        from groundstation.postflight.px4_ulog import UlogError, read_px4_ulog

        try:
            log = read_px4_ulog(ulg)
        except UlogError as exc:
            return None, str(exc)
        if log.truth is None:
            return None, log.truth_reason if log.truth_reason.startswith(str(ulg)) else f"{ulg}: {log.truth_reason}"
        yaw = None
        if log.truth_attitude is not None:
            att = log.truth_attitude
            yaw = frames.interp_angle(log.truth.t, att.t, att.yaw())
        return TruthTrack(t=log.truth.t, p=log.truth.p, source="PX4 ULog (SIH ground truth)", yaw=yaw), ""
    if csv_path.is_file():
        try:
            return _from_csv(csv_path), ""
        except (OSError, ValueError) as exc:
            return None, str(exc)
    return None, "no px4.ulg or vehicle_truth.csv in the folder"


def _stats(e: np.ndarray) -> dict:
    n = np.linalg.norm(e, axis=1)
    return {
        "rms_m": float(np.sqrt(np.mean(n**2))),
        "max_m": float(n.max()),
        "rms_xyz_m": [float(x) for x in np.sqrt(np.mean(e**2, axis=0))],
        "mean_xyz_m": [float(x) for x in e.mean(axis=0)],
    }


def compare(truth: TruthTrack, to_ground, t_od, p_od, t_sp, r_sp, t_fly0, t_fly1) -> dict:
    """Figures of the module docstring. to_ground: vehicle time -> ground time (the analysis's
    alignment); t_od, p_od: the aligned odometry (ground time, ENU); t_sp, r_sp: the setpoints as
    sent (ground time, ENU local); t_fly0, t_fly1: the flight under the plan (ground time)."""
    tg = np.asarray(to_ground(truth.t), float)
    order = np.argsort(tg, kind="stable")
    tg, pt = tg[order], truth.p[order]
    span = (t_od >= tg[0]) & (t_od <= tg[-1])
    p_true = np.stack([np.interp(t_od, tg, pt[:, k]) for k in range(3)], axis=1)
    out: dict = {"source": truth.source, "samples": int(span.sum())}
    if t_fly0 is not None and len(t_sp) >= 2:
        f = span & (t_od >= t_fly0) & (t_od <= t_fly1) & (t_od >= t_sp[0]) & (t_od <= t_sp[-1])
        if f.any():
            ref = np.stack([np.interp(t_od[f], t_sp, r_sp[:, k]) for k in range(3)], axis=1)
            out["in_flight"] = {
                "samples": int(f.sum()),
                "estimate_error": _stats(p_od[f] - p_true[f]),
                "tracking_estimate_vs_reference": _stats(p_od[f] - ref),
                "tracking_truth_vs_reference": _stats(p_true[f] - ref),
            }
    g = span & (t_od < (t_fly0 if t_fly0 is not None else math.inf))
    if g.any():
        out["on_ground_before"] = {"samples": int(g.sum()), "estimate_error": _stats(p_od[g] - p_true[g])}
    return out
