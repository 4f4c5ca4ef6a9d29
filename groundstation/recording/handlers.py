"""What the flight recorder writes for each record kind: one function per kind, on the writer thread.

``groundstation.recording.recorder.Recorder`` owns the queue, the writer thread and the life cycle;
it drains a batch of queued tuples ``(kind, *fields)`` and calls ``HANDLERS[kind](target, *fields)``
for each. A handler turns its plain inputs (a pymavlink message, ENU arrays, floats) into

- MCAP records on ``target.mcap`` (None when flight.mcap is off: the derived values remain),
- rows of the Rerun columns ``target.cols`` (sent once per flush by ``Columns.send``),
- and, for odometry against the latest setpoint, the tracking error e = p - p_ref (ENU), |e| and
  wrap(psi - psi_ref), summed into ``target.state.tracking`` for summary.json.

Times: ``t`` is the ground station's monotonic clock [s]; records store the flight time t - t0 and
MCAP log times epoch_start + (t - t0) in ns (``TimeBase``). Frames are converted nowhere here.

Numbers are written as short as they are exact (a third of the bytes of Python's float64 repr,
which printed every MAVLink float32 with 17 digits): a MAVLink ``float`` field as the shortest
decimal that reads back as the same float32 (lossless: numpy float32 through orjson); the flight time rounded to
the nanosecond (the monotonic clock's resolution) and the vehicle time to its field's unit (ms or
us); values computed in float64 from float32 inputs or sent as float32 (odometry's quaternion and
yaw, the tracking error, the setpoint) to 9 significant digits (:func:`sig9`: 1e-9 relative,
60 x finer than the float32 they came from or went to).
``groundstation.wire`` loads pymavlink only when a codec is made, so importing this module costs
numpy only.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from groundstation import wire
from groundstation.recording import mcap_file, rrd_file
from groundstation.storage import jsonio

__all__ = [
    "MAV_IN",
    "MAV_OUT",
    "ODOM",
    "SETPOINT",
    "PLAN",
    "EVENT",
    "KIND_NAMES",
    "TimeBase",
    "TrackingTotals",
    "WriterState",
    "Columns",
    "Target",
    "HANDLERS",
    "mavlink_in",
    "mavlink_out",
    "odometry",
    "setpoint",
    "plan",
    "event",
]

# Record kinds: the first element of each queued tuple, the index into HANDLERS and KIND_NAMES.
MAV_IN, MAV_OUT, ODOM, SETPOINT, PLAN, EVENT = range(6)
KIND_NAMES = ("mavlink_in", "mavlink_out", "odometry", "setpoint", "plan", "event")

# MAV_SEVERITY (0 emergency .. 7 debug) -> the recorder's levels.
_SEVERITY_LEVEL = {0: "fatal", 1: "fatal", 2: "error", 3: "error", 4: "warning", 5: "info", 6: "info", 7: "debug"}
_MAX_PATH_POSES = 2000  # planned paths are decimated to at most this many poses / strip points


@dataclass(frozen=True)
class TimeBase:
    """t0: the monotonic clock at the recorder's start [s]; epoch_ns: the wall clock then [ns]."""

    t0: float
    epoch_ns: int

    def flight(self, t: float) -> float:
        """Flight time t - t0 [s], to the nanosecond (the monotonic clock's resolution)."""
        return round(t - self.t0, 9)

    def ns(self, t: float) -> int:
        """MCAP / Rerun log time [ns]: epoch_start + (t - t0)."""
        return self.epoch_ns + int(round((t - self.t0) * 1e9))


@dataclass
class TrackingTotals:
    """Running sums of the tracking error over the odometry samples that had a setpoint before
    them: n, sum |e|^2, max |e|, sum wrap(psi - psi_ref)^2 (summary.json's ``tracking_recorded``)."""

    samples: int = 0
    sum_e2: float = 0.0
    max_e: float = 0.0
    sum_yaw2: float = 0.0

    def add(self, norm: float, yaw_err: float) -> None:
        self.samples += 1
        self.sum_e2 += norm * norm
        self.max_e = max(self.max_e, norm)
        if math.isfinite(yaw_err):
            self.sum_yaw2 += yaw_err * yaw_err

    def summary(self) -> dict:
        n = self.samples
        return {
            "samples": n,
            "rms_position_error_m": math.sqrt(self.sum_e2 / n) if n else None,
            "max_position_error_m": self.max_e if n else None,
            "rms_yaw_error_rad": math.sqrt(self.sum_yaw2 / n) if n else None,
        }


@dataclass
class WriterState:
    """What the handlers carry from one record to the next (writer thread only): the latest
    setpoint (t, r, seq) and its time, each vehicle's last (custom_mode, armed) seen in HEARTBEAT,
    and the tracking sums."""

    last_setpoint: tuple | None = None
    last_setpoint_t: float | None = None
    heartbeats: dict[int, tuple] = field(default_factory=dict)
    tracking: TrackingTotals = field(default_factory=TrackingTotals)
    trail: collections.deque = field(default_factory=collections.deque)  # (ft, x, y, z, yaw)
    _codec: object = None  # pymavlink's, for received datagrams (made on the first)

    def rx_codec(self):
        """The codec that decodes received datagrams (``Recorder.record_mavlink_raw``)."""
        if self._codec is None:
            self._codec = wire.make_codec(0, 0)
        return self._codec


#: The flown path in flight.mcap (``/vehicle/trail``): the last TRAIL_S seconds, a pose every
#: TRAIL_STEP_S, re-sent whole once per writer batch, because Foxglove's 3D panel draws the latest
#: message of a topic. Bounded: at most 151 poses (~9 KB) per message, ~0.3 MB per flight minute.
TRAIL_S = 30.0
TRAIL_STEP_S = 0.2


def write_trail(mcap: mcap_file.McapSink | None, state: WriterState, cols: Columns, time: TimeBase) -> None:
    """Extend the trail with the batch's odometry and write it (a PosesInFrame, frame "world")."""
    if mcap is None or not cols.odom:
        return
    trail = state.trail
    for row in cols.odom:
        if not trail or row[0] - trail[-1][0] >= TRAIL_STEP_S:
            trail.append((row[0], row[2], row[3], row[4], row[5]))
    while trail and trail[-1][0] - trail[0][0] > TRAIL_S:
        trail.popleft()
    if len(trail) < 2:
        return
    a = np.array(trail, dtype=float)
    mcap.write_path(mcap_file.TOPIC_TRAIL, time.epoch_ns + int(round(a[-1, 0] * 1e9)), a[:, 1:4], a[:, 4])


class Columns:
    """Rerun columns gathered over one writer batch, sent with one send_columns per entity."""

    __slots__ = ("odom", "sp", "track", "plans", "events")

    def __init__(self):
        self.odom: list[tuple] = []
        self.sp: list[tuple] = []
        self.track: list[tuple] = []
        self.plans: list[tuple] = []
        self.events: list[tuple] = []

    def extend(self, other: Columns) -> None:
        """Append another batch's rows (the later one) to this one."""
        for name in self.__slots__:
            getattr(self, name).extend(getattr(other, name))

    def send(self, rrd: rrd_file.RrdSink, flown_last):
        """Send the batch; returns the last flown point (the next batch's strip starts there)."""
        if self.sp:
            a = np.array(self.sp, dtype=float)
            t = a[:, 0]
            for k, axis in enumerate(rrd_file.AXES):
                rrd.send_scalars(rrd_file.ENT_SERIES_REF[axis], t, a[:, 1 + k])
            rrd.send_scalars(rrd_file.ENT_TIMING, t, a[:, 5:7])
        if self.odom:
            a = np.array(self.odom, dtype=float)
            for sel, tv in _split_vehicle_time(a[:, 1]):
                b = a[sel]
                t = b[:, 0]
                for k, axis in enumerate(rrd_file.AXES):
                    rrd.send_scalars(rrd_file.ENT_SERIES_ODOM[axis], t, b[:, 2 + k], tv)
                rrd.send_transforms(rrd_file.ENT_VEHICLE, t, b[:, 2:5], b[:, 6:10], tv)
            pts = a[:, 2:5]
            if flown_last is not None:
                pts = np.vstack([flown_last, pts])
            if len(pts) >= 2:
                rrd.send_strips(rrd_file.ENT_FLOWN, a[-1:, 0], [pts], color=[255, 120, 0], radius=0.01)
            flown_last = a[-1, 2:5].copy()
        if self.track:
            a = np.array(self.track, dtype=float)
            for sel, tv in _split_vehicle_time(a[:, 1]):
                b = a[sel]
                rrd.send_scalars(rrd_file.ENT_TRACK_POS, b[:, 0], b[:, 2:6], tv)
                rrd.send_scalars(rrd_file.ENT_TRACK_YAW, b[:, 0], b[:, 6], tv)
        for kind, ft, pts in self.plans:
            if len(pts) >= 2:
                ent = rrd_file.ENT_PLAN if kind == "plan" else rrd_file.ENT_WINDOWS
                color = [30, 120, 255] if kind == "plan" else [120, 200, 255]
                rrd.send_strips(ent, np.array([ft]), [pts], color=color, radius=0.015)
        if self.events:
            rrd.send_text(
                rrd_file.ENT_EVENTS,
                np.array([e[0] for e in self.events]),
                [e[1] for e in self.events],
                [e[2] for e in self.events],
            )
        return flown_last


def _split_vehicle_time(tv: np.ndarray):
    """Row selections with and without a vehicle time: (mask, tv or None) pairs, non-empty only."""
    has = np.isfinite(tv)
    if has.all():
        return [(slice(None), tv)]
    if not has.any():
        return [(slice(None), None)]
    return [(has, tv[has]), (~has, None)]


@dataclass(frozen=True)
class Target:
    """Where one batch goes: the time base, flight.mcap (or None), the carried state and the
    batch's Rerun columns."""

    time: TimeBase
    mcap: mcap_file.McapSink | None
    state: WriterState
    cols: Columns


def sig9(v: float) -> float:
    """``v`` to 9 significant digits (non-finite values pass through)."""
    return float(f"{v:.9g}") if math.isfinite(v) else v


def _vec(a) -> dict:
    return {"x": sig9(float(a[0])), "y": sig9(float(a[1])), "z": sig9(float(a[2]))}


#: Per MAVLink type: its ``float`` fields, (scalars, arrays).
_FLOAT32_FIELDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {}


def _compact_float32(msg, fields: dict) -> None:
    """Every MAVLink ``float`` field of ``fields`` as numpy float32 (scalars and arrays, exact: the
    values were float32 on the wire), which ``mcap_file.json_payload`` writes as the shortest
    decimal that reads back as that float32: lossless, and 7-9 digits instead of 17 (one
    conversion per message, not one ``str`` per value: that was a quarter of the recorder's time
    per message)."""
    mtype = msg.get_type()
    names = _FLOAT32_FIELDS.get(mtype)
    if names is None:
        floats = [n for n, ty in zip(msg.fieldnames, msg.fieldtypes) if ty == "float"]
        names = (
            tuple(n for n in floats if isinstance(fields.get(n), float)),
            tuple(n for n in floats if isinstance(fields.get(n), list)),
        )
        _FLOAT32_FIELDS[mtype] = names
    scalars, arrays = names
    if scalars:
        fields.update(zip(scalars, np.array([fields[n] for n in scalars], np.float32)))
    for n in arrays:
        fields[n] = np.array(fields[n], np.float32)


def _vehicle_time(fields: Mapping) -> float | None:
    """Vehicle time [s] of a MAVLink message: time_boot_ms, else time_usec, else None."""
    ms = fields.get("time_boot_ms")
    if isinstance(ms, (int, float)):
        return round(ms * 1e-3, 3)
    us = fields.get("time_usec")
    if isinstance(us, (int, float)):
        return round(us * 1e-6, 6)
    return None


def _mavlink(target: Target, prefix: str, t: float, msg) -> dict:
    """The raw record of one MAVLink message on ``prefix + type`` (a channel per message type,
    its schema from the first message seen); returns the message's fields."""
    mtype = msg.get_type()
    fields = msg.to_dict()
    fields.pop("mavpackettype", None)
    if not getattr(msg, "fieldnames", None):  # unknown id / bad data: keep the raw bytes
        raw = getattr(msg, "data", b"")
        fields = {"data": list(raw.encode("latin-1") if isinstance(raw, str) else bytes(raw))}
        if hasattr(msg, "reason"):
            fields["reason"] = str(msg.reason)
    mc = target.mcap
    if mc is None:  # no flight.mcap: only the derived events (and the counts) remain
        return fields
    topic = prefix + mtype
    if not mc.has_json_channel(topic):  # the schema from the decoded shapes (lists are arrays)
        types = dict(zip(getattr(msg, "fieldnames", ()), getattr(msg, "fieldtypes", ())))
        mc.add_json_channel(topic, mcap_file.mavlink_schema(mtype, fields, types))
    tv = _vehicle_time(fields)
    if getattr(msg, "fieldtypes", None):
        _compact_float32(msg, fields)
    record = {
        "t": target.time.flight(t),
        "t_vehicle": tv,
        "sysid": msg.get_srcSystem(),
        "compid": msg.get_srcComponent(),
        "msg": fields,
    }
    mc.write_json(topic, mcap_file.json_payload(record), target.time.ns(t))
    return fields


def mavlink_in(target: Target, t: float, msg) -> None:
    """A received message (pymavlink's, or the bytes of its datagram: decoded here): its raw
    record, plus the events derived from STATUSTEXT, COMMAND_ACK and a vehicle's HEARTBEAT whose
    (custom mode, armed) changed."""
    if isinstance(msg, (bytes, bytearray)):
        for m in wire.parse_datagram(target.state.rx_codec(), msg):
            mavlink_in(target, t, m)
        return
    fields = _mavlink(target, mcap_file.TOPIC_MAVLINK_IN, t, msg)
    mtype = msg.get_type()
    if mtype == "STATUSTEXT":
        text = str(fields.get("text", "")).rstrip("\t\x00 ")
        sev = int(fields.get("severity", 6))
        event(
            target,
            t,
            "statustext",
            _SEVERITY_LEVEL.get(sev, "info"),
            text,
            f"sys{msg.get_srcSystem()}",
            {"severity": sev, "id": fields.get("id"), "chunk_seq": fields.get("chunk_seq")},
            None,
        )
    elif mtype == "COMMAND_ACK":
        result = int(fields.get("result", -1))
        try:
            rname = wire.Result(result).name
        except ValueError:
            rname = str(result)
        level = "info" if result in (wire.Result.ACCEPTED, wire.Result.IN_PROGRESS) else "warning"
        event(
            target,
            t,
            "command_ack",
            level,
            f"COMMAND_ACK command {fields.get('command')}: {rname}",
            f"sys{msg.get_srcSystem()}",
            {
                "command": fields.get("command"),
                "result": result,
                "target_system": fields.get("target_system"),
                "target_component": fields.get("target_component"),
            },
            None,
        )
    elif mtype == "HEARTBEAT" and fields.get("type") != wire.MAV_TYPE_GCS:
        sysid = msg.get_srcSystem()
        armed = bool(int(fields.get("base_mode", 0)) & wire.MAV_MODE_FLAG_SAFETY_ARMED)
        state = (int(fields.get("custom_mode", 0)), armed)
        seen = target.state.heartbeats
        if seen.get(sysid) != state:
            seen[sysid] = state
            label = wire.mode_label(state[0])
            event(
                target,
                t,
                "mode",
                "info",
                f"vehicle {sysid}: {label}, {'armed' if armed else 'disarmed'}",
                f"sys{sysid}",
                {
                    "custom_mode": state[0],
                    "armed": armed,
                    "base_mode": fields.get("base_mode"),
                    "system_status": fields.get("system_status"),
                },
                None,
            )


def mavlink_out(target: Target, t: float, msg) -> None:
    """A sent message: its raw record only."""
    _mavlink(target, mcap_file.TOPIC_MAVLINK_OUT, t, msg)


def odometry(target: Target, t: float, tv: float | None, p, v, yaw: float, q, w) -> None:
    """One ENU odometry sample (q_wxyz None: level at yaw), and its tracking error against the
    latest setpoint handled before it."""
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    yaw = float(yaw)
    if q is None:
        q = np.array([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)])
    else:
        q = np.asarray(q, dtype=float)
    ft = target.time.flight(t)
    ns = target.time.ns(t)
    mc = target.mcap
    if mc is not None:
        body = {
            "t": ft,
            "t_vehicle": tv,
            "p": _vec(p),
            "v": _vec(v),
            "yaw": sig9(yaw),
            "q": {"w": sig9(float(q[0])), "x": sig9(float(q[1])), "y": sig9(float(q[2])), "z": sig9(float(q[3]))},
        }
        if w is not None:
            body["w_body"] = _vec(w)
        mc.write_json(mcap_file.TOPIC_ODOMETRY, mcap_file.json_payload(body), ns)
        mc.write_pose(ns, p, q)
    tvv = math.nan if tv is None else float(tv)
    cols = target.cols
    cols.odom.append((ft, tvv, p[0], p[1], p[2], yaw, q[0], q[1], q[2], q[3]))
    last = target.state.last_setpoint
    if last is not None:
        t_sp, r, seq = last
        e = p - r[0:3]
        norm = float(math.sqrt(e @ e))
        yaw_err = float(wire.wrap_pi(yaw - float(r[12]))) if math.isfinite(float(r[12])) else math.nan
        if mc is not None:
            rec = {
                "t": ft,
                "t_vehicle": tv,
                "e": _vec(e),
                "norm": sig9(norm),
                "yaw_error": sig9(yaw_err) if math.isfinite(yaw_err) else None,
                "setpoint_seq": int(seq),
                "setpoint_age": round(t - t_sp, 9),
            }
            mc.write_json(mcap_file.TOPIC_TRACKING, mcap_file.json_payload(rec), ns)
        cols.track.append((ft, tvv, e[0], e[1], e[2], norm, yaw_err))
        target.state.tracking.add(norm, yaw_err)


def setpoint(
    target: Target,
    t: float,
    t_plan: float,
    r,
    ned: Mapping[str, float] | None,
    seq: int,
    lateness: float | None,
    type_mask: int | None,
) -> None:
    """One sent setpoint r_t (14 values, ENU) with the NED fields put on the wire; it becomes the
    reference the following odometry samples are compared with."""
    r = np.asarray(r, dtype=float)
    if r.shape != (14,):
        raise ValueError(f"setpoint must have 14 values, got shape {r.shape}")
    ft = target.time.flight(t)
    if target.mcap is not None:
        body = {
            "t": ft,
            "t_vehicle": None,
            "t_plan": round(float(t_plan), 9),
            "seq": int(seq),
            "lateness": None if lateness is None else round(float(lateness), 9),
            "p": _vec(r[0:3]),
            "v": _vec(r[3:6]),
            "a": _vec(r[6:9]),
            "j": _vec(r[9:12]),
            "yaw": sig9(float(r[12])),
            "yaw_rate": sig9(float(r[13])),
        }
        if ned is not None:
            on_wire = {k: sig9(float(ned[k])) for k in mcap_file.NED_KEYS if k in ned}
            if type_mask is not None:
                on_wire["type_mask"] = int(type_mask)
            body["ned"] = on_wire
        target.mcap.write_json(mcap_file.TOPIC_SETPOINT, mcap_file.json_payload(body), target.time.ns(t))
    state = target.state
    period = math.nan if state.last_setpoint_t is None else (t - state.last_setpoint_t) * 1e3
    late = math.nan if lateness is None else lateness * 1e3
    target.cols.sp.append((ft, r[0], r[1], r[2], r[12], period, late))
    state.last_setpoint = (t, r, seq)
    state.last_setpoint_t = t


def plan(target: Target, t: float, kind: str, name: str, method: str, times, refs, waypoints, diagnostics) -> None:
    """A plan or a replanned window: its description and waypoints, and its path (decimated to
    at most _MAX_PATH_POSES poses)."""
    times = np.asarray(times, dtype=float)
    refs = np.asarray(refs, dtype=float)
    if refs.ndim != 2 or refs.shape[1] != 14 or refs.shape[0] != times.shape[0]:
        raise ValueError(f"record_plan needs times (K,) and refs (K, 14), got {times.shape} and {refs.shape}")
    step = max(1, int(math.ceil(len(times) / _MAX_PATH_POSES)))
    idx = np.unique(np.r_[np.arange(0, len(times), step), len(times) - 1]) if len(times) else np.arange(0)
    wps = []
    if waypoints is not None:
        wt = np.asarray(waypoints.t, dtype=float).reshape(-1)
        wp = np.asarray(waypoints.p, dtype=float).reshape(-1, 3)
        wy = np.asarray(waypoints.yaw, dtype=float).reshape(-1)
        wps = [
            {"t": float(a), "x": float(b[0]), "y": float(b[1]), "z": float(b[2]), "yaw": float(c)}
            for a, b, c in zip(wt, wp, wy)
        ]
    ft = target.time.flight(t)
    body = {
        "t": ft,
        "t_vehicle": None,
        "kind": kind,
        "name": str(name),
        "method": str(method),
        "t0": float(times[0]) if len(times) else None,
        "t1": float(times[-1]) if len(times) else None,
        "n_samples": int(len(times)),
        "waypoints": wps,
        "diagnostics": jsonio.jsonable(diagnostics) if diagnostics is not None else {},
    }
    ns = target.time.ns(t)
    if target.mcap is not None:
        target.mcap.write_json(mcap_file.TOPIC_PLAN, mcap_file.json_payload(body), ns)
        topic = mcap_file.TOPIC_PLAN_PATH if kind == "plan" else mcap_file.TOPIC_PLAN_WINDOW
        target.mcap.write_path(topic, ns, refs[idx, 0:3], refs[idx, 12])
    target.cols.plans.append((kind, ft, refs[idx, 0:3].copy()))


def event(target: Target, t: float, kind: str, level: str, message: str, source: str, data, tv: float | None) -> None:
    """An event: one record on /events, one MCAP log line and one Rerun text row."""
    ft = target.time.flight(t)
    body = {
        "t": ft,
        "t_vehicle": tv,
        "kind": str(kind),
        "level": level,
        "source": str(source),
        "message": message,
        "data": jsonio.jsonable(data) if data is not None else {},
    }
    ns = target.time.ns(t)
    if target.mcap is not None:
        target.mcap.write_json(mcap_file.TOPIC_EVENTS, mcap_file.json_payload(body), ns)
        target.mcap.write_log(ns, level, f"[{kind}] {message}", str(source) or "groundstation")
    target.cols.events.append((ft, f"[{kind}] {source + ': ' if source else ''}{message}", level))


#: The handler of each record kind, indexed by MAV_IN .. EVENT.
HANDLERS: tuple[Callable[..., None], ...] = (mavlink_in, mavlink_out, odometry, setpoint, plan, event)
