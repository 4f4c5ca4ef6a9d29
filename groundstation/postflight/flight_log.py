"""A flight folder as arrays (``load_flight``).

flight.mcap is the source of truth (groundstation.recording.mcap_file). A truncated file (no footer:
the recorder was killed) is first rewritten by ``mcap_file.recover_mcap`` into
``flight.recovered.mcap`` beside it (the original is never modified) and the log says so
(``FlightLog.recovery``). mission.yaml (the resolved mission; or the copy attached to the MCAP) gives
the Mission, parsed by groundstation.flight.mission_config. Everything is returned as numpy arrays on
the ground station's clock in flight time (seconds since the recorder started, the ``t`` of every
record); vehicle stamps stay in vehicle seconds (``t_vehicle``) until
groundstation.postflight.timealign maps them.

Frames: /setpoint and /vehicle/odometry are in PX4's local frame expressed in ENU (the recorder's
convention); ATTITUDE_TARGET body rates are converted from FRD to FLU here (groundstation.wire).
The mission frame (origin and heading, from the mission's ``frame`` event, ``FlightLog.frame``) maps
them to the planner's mission coordinates (groundstation.postflight.analysis).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from groundstation import wire
from groundstation.exit_codes import ExitCode
from groundstation.flight.mission_config import ConfigError, Mission, parse_mission_text
from groundstation.postflight import timealign
from groundstation.recording import log_folder, mcap_file

RECOVERED_NAME = "flight.recovered.mcap"
_TOPICS = (
    "/setpoint",
    mcap_file.TOPIC_ODOMETRY,
    mcap_file.TOPIC_EVENTS,
    mcap_file.TOPIC_PLAN,
    "/mavlink/in/TIMESYNC",
    "/mavlink/out/TIMESYNC",
    "/mavlink/in/ATTITUDE_TARGET",
    "/mavlink/in/PARAM_VALUE",
)


class FlightLogError(Exception):
    """A flight folder that cannot be read: missing, not a flight folder, corrupt file (exit 8)."""

    exit_code = ExitCode.BAD_FILE


# --------------------------------------------------------------------------------------------
# The arrays
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Setpoints:
    """Setpoints as sent: t [s, ground flight time], t_plan [s, plan time], seq, lateness [s],
    r (n, 14) ENU local frame."""

    t: np.ndarray
    t_plan: np.ndarray
    seq: np.ndarray
    lateness: np.ndarray
    r: np.ndarray


@dataclass(frozen=True)
class Odometry:
    """t_rx [s, ground flight time], t_vehicle [s, vehicle clock; NaN if none], p, v (n, 3) ENU,
    yaw (n,) rad, q (n, 4) ENU-from-FLU (w, x, y, z), w (n, 3) body rates FLU (NaN if absent)."""

    t_rx: np.ndarray
    t_vehicle: np.ndarray
    p: np.ndarray
    v: np.ndarray
    yaw: np.ndarray
    q: np.ndarray
    w: np.ndarray


@dataclass(frozen=True)
class AttitudeTarget:
    """PX4's controller output as reported in ATTITUDE_TARGET: t_rx, t_vehicle [s], thrust (n,)
    normalised [0, 1] as PX4 sends it, rates (n, 3) body-rate command FLU [rad/s]."""

    t_rx: np.ndarray
    t_vehicle: np.ndarray
    thrust: np.ndarray
    rates: np.ndarray

    @property
    def n(self) -> int:
        return int(self.t_rx.shape[0])


@dataclass(frozen=True)
class Event:
    t: float
    kind: str
    level: str
    message: str
    data: dict


@dataclass(frozen=True)
class Window:
    """One replanning window mission[k]: plan times t0..t1 [s] and its waypoints (mission frame)."""

    name: str
    t0: float
    t1: float
    waypoints: tuple


@dataclass(frozen=True)
class MissionFrameLog:
    """The mission frame as the flight used it: p_local = origin + Rz(heading) p_mission."""

    origin: tuple[float, float, float]
    heading: float


@dataclass(frozen=True)
class FlightLog:
    folder: Path
    mcap_path: Path
    recovery: mcap_file.RecoveryReport | None
    metadata: dict
    mission: Mission
    mission_yaml: str
    setpoints: Setpoints
    odometry: Odometry
    attitude_target: AttitudeTarget
    round_trips: timealign.RoundTrips
    one_way: timealign.OneWay
    params: dict
    events: tuple[Event, ...]
    windows: tuple[Window, ...]
    plan_span: tuple[float, float] | None
    frame: MissionFrameLog | None
    checkpoint: dict | None
    summary: dict | None
    notes: tuple[str, ...] = field(default=())

    def transitions(self) -> list[tuple[float, str, str]]:
        """(t, from, to) of the mission's state transitions."""
        return [
            (e.t, str(e.data.get("from", "")), str(e.data.get("to", ""))) for e in self.events if e.kind == "transition"
        ]


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


def _complete(path: Path) -> bool:
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(len(mcap_file.MCAP_MAGIC))
            if size < 2 * len(mcap_file.MCAP_MAGIC) + 29:
                return False
            f.seek(-len(mcap_file.MCAP_MAGIC), os.SEEK_END)
            return head == mcap_file.MCAP_MAGIC and f.read() == mcap_file.MCAP_MAGIC
    except OSError:
        return False


def _vec(d) -> list[float]:
    if not isinstance(d, dict):
        return [math.nan] * 3
    return [_f(d.get("x")), _f(d.get("y")), _f(d.get("z"))]


def _f(x) -> float:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else math.nan


def resolve_mcap(folder: Path) -> tuple[Path, mcap_file.RecoveryReport | None]:
    """The readable MCAP of a folder: flight.mcap if complete, else a recovered copy (made now, or
    an earlier one that is newer than the source)."""
    src = folder / log_folder.MCAP_NAME
    if not src.exists():
        raise FlightLogError(
            f"{folder}: no {log_folder.MCAP_NAME} (not a flight folder, or the recording never started)"
        )
    if src.is_dir():
        raise FlightLogError(f"{src}: is a directory, not an MCAP file")
    if _complete(src):
        return src, None
    dst = folder / RECOVERED_NAME
    try:
        rep = mcap_file.recover_mcap(src, dst)
    except mcap_file.McapFileError as exc:
        raise FlightLogError(str(exc)) from None
    if rep.messages == 0:
        raise FlightLogError(f"{src}: truncated MCAP with nothing recoverable ({rep.error})")
    return dst, rep


def load_flight(folder: str | os.PathLike) -> FlightLog:
    """Read one flight folder (see the module docstring). FlightLogError (exit 8) when it cannot."""
    folder = Path(folder)
    if not folder.exists():
        raise FlightLogError(f"{folder}: no such flight folder")
    if not folder.is_dir():
        raise FlightLogError(f"{folder}: not a folder (give the flight folder logs/<UTC>_<mission>/)")
    path, recovery = resolve_mcap(folder)
    notes = []
    if recovery is not None:
        notes.append(
            f"flight.mcap was truncated (the recorder did not finish it): recovered "
            f"{recovery.messages} messages into {path.name} ({recovery.error or 'clean end'})"
        )
    try:
        _, metadata = mcap_file.read_summary(path)
        buckets: dict[str, list] = {t: [] for t in _TOPICS}
        for m in mcap_file.read_messages(path, topics=_TOPICS):
            buckets[m.topic].append(m.data)
    except mcap_file.McapFileError as exc:
        raise FlightLogError(str(exc)) from None
    meta = metadata.get(mcap_file.METADATA_NAME, {})
    try:
        t0 = float(meta["t0_monotonic"])
    except (KeyError, ValueError):
        raise FlightLogError(
            f"{path}: no 'flight' metadata with t0_monotonic (not written by groundstation.recording.recorder?)"
        ) from None

    # The mission: the resolved mission.yaml, else the copy attached to the MCAP.
    myaml = folder / log_folder.MISSION_NAME
    if myaml.is_file():
        text = myaml.read_text(encoding="utf-8")
        source = str(myaml)
    else:
        text = _attachment(path, "mission.yaml")
        source = f"{path}:mission.yaml"
        if text is None:
            raise FlightLogError(f"{folder}: no mission.yaml (neither the file nor the MCAP attachment)")
        notes.append("mission.yaml missing from the folder: used the copy attached to flight.mcap")
    try:
        mission = parse_mission_text(text, source=source, base_dir=folder)
    except ConfigError as exc:
        raise FlightLogError(f"{source}: not a valid mission ({exc})") from None
    except Exception as exc:
        raise FlightLogError(f"{source}: not readable as a mission ({type(exc).__name__})") from None

    sp = _setpoints(buckets["/setpoint"])
    od = _odometry(buckets[mcap_file.TOPIC_ODOMETRY])
    at = _attitude_target(buckets["/mavlink/in/ATTITUDE_TARGET"])
    rt, ow = _timesync(buckets["/mavlink/in/TIMESYNC"], buckets["/mavlink/out/TIMESYNC"], t0)
    params = _params(buckets["/mavlink/in/PARAM_VALUE"])
    events = tuple(
        Event(
            float(e.get("t", math.nan)),
            str(e.get("kind", "")),
            str(e.get("level", "")),
            str(e.get("message", "")),
            e.get("data") or {},
        )
        for e in buckets[mcap_file.TOPIC_EVENTS]
    )
    windows, span = _windows(buckets[mcap_file.TOPIC_PLAN])
    frame = None
    for e in events:
        if e.message == "frame" and "origin" in e.data and "heading" in e.data:
            o = e.data["origin"]
            frame = MissionFrameLog(origin=(float(o[0]), float(o[1]), float(o[2])), heading=float(e.data["heading"]))
    checkpoint = summary = None
    if (folder / log_folder.CHECKPOINT_NAME).is_file():
        try:
            checkpoint = log_folder.read_json(folder / log_folder.CHECKPOINT_NAME)
        except log_folder.FlightFolderError as exc:
            notes.append(f"checkpoint.json unreadable: {exc}")
    if (folder / log_folder.SUMMARY_NAME).is_file():
        try:
            summary = log_folder.read_json(folder / log_folder.SUMMARY_NAME)
        except log_folder.FlightFolderError as exc:
            notes.append(f"summary.json unreadable: {exc}")
    else:
        notes.append("no summary.json: the recorder did not close normally")
    return FlightLog(
        folder=folder,
        mcap_path=path,
        recovery=recovery,
        metadata=meta,
        mission=mission,
        mission_yaml=text,
        setpoints=sp,
        odometry=od,
        attitude_target=at,
        round_trips=rt,
        one_way=ow,
        params=params,
        events=events,
        windows=windows,
        plan_span=span,
        frame=frame,
        checkpoint=checkpoint,
        summary=summary,
        notes=tuple(notes),
    )


def _attachment(path: Path, name: str) -> str | None:
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            for a in make_reader(f).iter_attachments():
                if a.name == name:
                    return bytes(a.data).decode("utf-8")
    except Exception:
        return None
    return None


def _setpoints(recs: list) -> Setpoints:
    n = len(recs)
    t = np.array([_f(r.get("t")) for r in recs])
    tp = np.array([_f(r.get("t_plan")) for r in recs])
    seq = np.array([int(r.get("seq", -1)) for r in recs], dtype=np.int64)
    late = np.array([_f(r.get("lateness")) for r in recs])
    r14 = np.full((n, 14), math.nan)
    for i, rec in enumerate(recs):
        r14[i, 0:3] = _vec(rec.get("p"))
        r14[i, 3:6] = _vec(rec.get("v"))
        r14[i, 6:9] = _vec(rec.get("a"))
        r14[i, 9:12] = _vec(rec.get("j"))
        r14[i, 12] = _f(rec.get("yaw"))
        r14[i, 13] = _f(rec.get("yaw_rate"))
    order = np.argsort(t, kind="stable")
    return Setpoints(t=t[order], t_plan=tp[order], seq=seq[order], lateness=late[order], r=r14[order])


def _odometry(recs: list) -> Odometry:
    n = len(recs)
    t = np.array([_f(r.get("t")) for r in recs])
    tv = np.array([_f(r.get("t_vehicle")) for r in recs])
    p = np.array([_vec(r.get("p")) for r in recs]).reshape(n, 3)
    v = np.array([_vec(r.get("v")) for r in recs]).reshape(n, 3)
    yaw = np.array([_f(r.get("yaw")) for r in recs])
    q = np.array([[_f((r.get("q") or {}).get(k)) for k in "wxyz"] for r in recs]).reshape(n, 4)
    w = np.array([_vec(r.get("w_body")) for r in recs]).reshape(n, 3)
    order = np.argsort(t, kind="stable")
    return Odometry(t_rx=t[order], t_vehicle=tv[order], p=p[order], v=v[order], yaw=yaw[order], q=q[order], w=w[order])


def _attitude_target(recs: list) -> AttitudeTarget:
    n = len(recs)
    t = np.array([_f(r.get("t")) for r in recs])
    tv = np.array([_f(r.get("t_vehicle")) for r in recs])
    thr = np.array([_f((r.get("msg") or {}).get("thrust")) for r in recs])
    frd = np.array(
        [
            [_f((r.get("msg") or {}).get(k)) for k in ("body_roll_rate", "body_pitch_rate", "body_yaw_rate")]
            for r in recs
        ]
    ).reshape(n, 3)
    rates = wire.body_rates_frd_to_flu(frd) if n else frd
    order = np.argsort(t, kind="stable")
    return AttitudeTarget(t_rx=t[order], t_vehicle=tv[order], thrust=thr[order], rates=rates[order])


def _timesync(rx: list, tx: list, t0: float):
    """Round trips we started (answers with tc1 != 0 to our requests) and the vehicle's own
    requests (tc1 == 0), on the flight-time clock (s = ts1 [our monotonic ns] - t0)."""
    ours = {int(r["msg"]["ts1"]) for r in tx if (r.get("msg") or {}).get("tc1") == 0 and "ts1" in r["msg"]}
    s, c, r, a, b = [], [], [], [], []
    for rec in rx:
        m = rec.get("msg") or {}
        tc1, ts1, t = m.get("tc1"), m.get("ts1"), _f(rec.get("t"))
        if not isinstance(tc1, (int, float)) or not isinstance(ts1, (int, float)):
            continue
        if tc1 != 0:
            if ours and int(ts1) not in ours:
                continue  # not an answer to one of our requests
            s.append(int(ts1) * 1e-9 - t0)
            c.append(int(tc1) * 1e-9)
            r.append(t)
        else:
            a.append(int(ts1) * 1e-9)
            b.append(t)
    return timealign.RoundTrips(np.array(s), np.array(c), np.array(r)), timealign.OneWay(np.array(a), np.array(b))


def _params(recs: list) -> dict:
    out = {}
    for rec in recs:
        m = rec.get("msg") or {}
        name = m.get("param_id")
        if not isinstance(name, str):
            continue
        try:
            ptype = int(m["param_type"])
            value = wire.decode_param_value(float(m["param_value"]), ptype)
        except (KeyError, ValueError, TypeError):
            continue
        if ptype == wire.MAV_PARAM_TYPE_REAL32:
            # The shortest decimal of the float32 (0.12, not 0.11999999731779099): the value PX4 shows
            # and the one a checkpoint's PX4 parameters are compared with.
            value = float(str(np.float32(value)))
        out[name.rstrip("\x00")] = value
    return out


def _windows(recs: list) -> tuple[tuple[Window, ...], tuple[float, float] | None]:
    # A window re-solved in flight is recorded again under its name: one window per name (the
    # latest record), since the analysis scores the setpoints actually sent over its time span.
    wins: dict[str, Window] = {}
    span = None
    for rec in recs:
        if rec.get("kind") == "plan" and rec.get("t0") is not None:
            span = (float(rec["t0"]), float(rec["t1"]))
        elif rec.get("kind") == "window" and rec.get("t0") is not None:
            name = str(rec.get("name"))
            wins[name] = Window(name, float(rec["t0"]), float(rec["t1"]), tuple(rec.get("waypoints") or ()))
    return tuple(sorted(wins.values(), key=lambda w: w.t0)), span
