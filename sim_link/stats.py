"""What the vehicle received and did: counters that tests (in-process or across the process
boundary, via the JSON stats file) assert on.

Incoming traffic is split into
- read-only: HEARTBEAT, PARAM_REQUEST_READ / _LIST, COMMAND_LONG/INT requests that only ask for
  information (REQUEST_MESSAGE 512, legacy 520, SET_MESSAGE_INTERVAL 511, 519, 521),
  TIMESYNC, PING, other messages that do not act on the vehicle;
- state-changing: PARAM_SET, every other COMMAND_LONG / COMMAND_INT (arm, mode, take-off, land,
  RTL, ... counted when received, accepted or not), SET_POSITION_TARGET_LOCAL_NED (valid or not),
  the private setpoint messages, and any other message that would act on a vehicle
  (SET_ATTITUDE_TARGET, MANUAL_CONTROL, MISSION uploads, ...);
- bad: garbage bytes, bad CRC, truncated packets, messages addressed to another system (counted
  and dropped; the vehicle never crashes on input).

The ground truth: ``estimate_error`` summarises the estimate's error (estimate - truth, PX4's local
NED, before the telemetry's sensor noise) on the floor and in the air (``ErrorSummary``), and
``TruthLog`` writes the true and the estimated pose as CSV (``--truth-log``).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

# COMMAND ids that only request information.
READ_ONLY_COMMANDS = frozenset({511, 512, 519, 520, 521, 2504, 2505})
READ_ONLY_MESSAGES = frozenset(
    {
        "HEARTBEAT",
        "PARAM_REQUEST_READ",
        "PARAM_REQUEST_LIST",
        "PARAM_EXT_REQUEST_READ",
        "PARAM_EXT_REQUEST_LIST",
        "TIMESYNC",
        "PING",
        "SYSTEM_TIME",
        "MISSION_REQUEST_LIST",
        "MISSION_REQUEST_INT",
        "MISSION_REQUEST",
        "MISSION_ACK",
        "REQUEST_DATA_STREAM",
        "FILE_TRANSFER_PROTOCOL",
        "LOG_REQUEST_LIST",
        "STATUSTEXT",
        "COMMAND_ACK",
    }
)
STATE_CHANGING_MESSAGES = frozenset(
    {
        "PARAM_SET",
        "PARAM_EXT_SET",
        "SET_POSITION_TARGET_LOCAL_NED",
        "SET_POSITION_TARGET_GLOBAL_INT",
        "SET_ATTITUDE_TARGET",
        "MANUAL_CONTROL",
        "RC_CHANNELS_OVERRIDE",
        "SET_MODE",
        "MISSION_COUNT",
        "MISSION_ITEM_INT",
        "MISSION_ITEM",
        "MISSION_CLEAR_ALL",
        "MISSION_SET_CURRENT",
        "SET_HOME_POSITION",
        "SET_GPS_GLOBAL_ORIGIN",
        "GS_SETPOINT_JERK",
        "GS_SETPOINT_SEQ",
    }
)


def classify(msg_type: str, command: int | None = None) -> str:
    """'read_only' or 'state_changing' for an incoming, well-formed, correctly addressed message."""
    if msg_type in ("COMMAND_LONG", "COMMAND_INT"):
        return "read_only" if command in READ_ONLY_COMMANDS else "state_changing"
    if msg_type in STATE_CHANGING_MESSAGES:
        return "state_changing"
    return "read_only"


@dataclass(frozen=True)
class FailsafeRecord:
    """One failsafe: which, when (sim time, s) and, for an offboard loss, the delay from the last
    valid setpoint to the failsafe on the vehicle's clock."""

    kind: str  # "offboard_loss", "rc_loss"
    t: float
    last_setpoint_t: float | None
    delay_s: float | None
    action: str  # e.g. "POSCTL (descend, no RC)", "AUTO.LAND"
    mode: str  # mode label entered


@dataclass(frozen=True)
class ModeTransition:
    t: float
    from_mode: str
    to_mode: str
    reason: str  # "command", "rc", "failsafe", "takeoff_done", "disarm", ...


@dataclass(frozen=True)
class CommandRecord:
    t: float
    command: int
    source: tuple[int, int]
    results: tuple[int, ...]


@dataclass(frozen=True)
class StatsSnapshot:
    """A frozen copy of the counters (``SimVehicle.stats()``); ``to_json()`` for the stats file."""

    sim_time: float
    wall_time: float
    rx_datagrams: int
    rx_bytes: int
    rx_messages: int
    rx_by_type: dict[str, int]
    read_only: dict[str, int]
    read_only_total: int
    state_changing: dict[str, int]
    state_changing_total: int
    state_changing_by_sysid: dict[str, int]
    bad: dict[str, int]
    bad_total: int
    tx_messages: int
    tx_by_type: dict[str, int]
    tx_dropped_by_fault: int
    rx_dropped_by_fault: int
    setpoints_valid: int
    setpoints_invalid: int
    setpoints_skipped: int
    setpoints_jerk_matched: int
    setpoints_jerk_unmatched: int
    setpoints_per_second: tuple[int, ...]
    commands: tuple[CommandRecord, ...]
    failsafes: tuple[FailsafeRecord, ...]
    mode_transitions: tuple[ModeTransition, ...]
    arm_events: tuple[tuple[float, bool, str], ...]
    statustexts: tuple[tuple[float, int, str], ...]
    params_set: tuple[tuple[float, str, float], ...]
    control_ticks: int
    late_ticks: int  # control steps that started more than one period late
    clock_lost_s: float  # simulated time lost to late steps: how far the clock fell behind the wall
    signed_accepted: int  # packets taken with a valid signature (0 unless signing is required)
    max_lateness_s: float  # worst start delay of a control step behind its deadline (host load)
    max_tick_s: float  # longest control step itself (state machine + physics + telemetry)
    max_rx_s: float  # longest handling of one incoming datagram
    position_resets: int
    heading_resets: tuple[tuple[float, float], ...]  # EKF2-like in-flight realignments: (t, jump deg)
    estimate_error: dict[str, Any]  # ErrorSummary.summary(): RMS and max per axis, ground and air
    gcs_seen: bool
    process_cpu_s: float  # CPU time of the whole process so far (user + system), s
    #: messages PX4 would count as lost from each source "sysid/compid" by their MAVLink
    #: sequence numbers (RxSequence: PX4's update_rx_stats), and how many were received
    rx_seq_lost: dict[str, int] = field(default_factory=dict)
    rx_seq_received: dict[str, int] = field(default_factory=dict)

    @property
    def failsafe_delays(self) -> tuple[float, ...]:
        return tuple(f.delay_s for f in self.failsafes if f.delay_s is not None)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["failsafe_delays"] = list(self.failsafe_delays)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, default=_json_default)


def _json_default(o):
    if isinstance(o, float) and o != o:
        return None
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class ErrorSummary:
    """The estimate's error per control step, summarised: samples, RMS and max |e| per axis (NED
    x north, y east, z down, m; yaw deg), separately on the floor ("ground": the true vehicle in
    contact) and in the air."""

    AXES = ("x_m", "y_m", "z_m", "yaw_deg")

    def __init__(self):
        self._n = {"ground": 0, "air": 0}
        self._sq = {"ground": np.zeros(4), "air": np.zeros(4)}
        self._max = {"ground": np.zeros(4), "air": np.zeros(4)}

    def add(self, err_ned: np.ndarray, yaw_err_rad: float, airborne: bool) -> None:
        k = "air" if airborne else "ground"
        e = np.abs([err_ned[0], err_ned[1], err_ned[2], math.degrees(yaw_err_rad)])
        self._n[k] += 1
        self._sq[k] += e * e
        np.maximum(self._max[k], e, out=self._max[k])

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"frame": "local NED (x north, y east, z down), estimate - truth"}
        for k, n in self._n.items():
            rms = np.sqrt(self._sq[k] / n) if n else np.zeros(4)
            out[k] = {
                "samples": n,
                "rms": {a: float(v) for a, v in zip(self.AXES, rms)},
                "max": {a: float(v) for a, v in zip(self.AXES, self._max[k])},
            }
        return out


TRUTH_HEADER = "time_boot_us,x_m,y_m,z_m,yaw_rad,est_x_m,est_y_m,est_z_m,est_yaw_rad"


class TruthLog:
    """The true and the estimated pose as CSV (``TRUTH_HEADER``), one row per call: PX4's local
    frame NED (x north, y east, z down, m; yaw about down from north, rad, in [-pi, pi)), the
    estimate before the telemetry's sensor noise; time_boot_us is ODOMETRY.time_usec's clock.
    Buffered, flushed about once a second (wall clock), closed by ``close``."""

    FLUSH_S = 1.0

    def __init__(self, path: str | os.PathLike):
        self.path = str(path)
        self._f = open(self.path, "w", buffering=1 << 16, newline="")
        self._f.write(TRUTH_HEADER + "\n")
        self._last_flush = time.monotonic()
        self.rows = 0

    def write(self, time_boot_us: int, p_ned, yaw: float, est_ned, est_yaw: float) -> None:
        self._f.write(
            f"{time_boot_us},{p_ned[0]:.6f},{p_ned[1]:.6f},{p_ned[2]:.6f},{yaw:.6f},"
            f"{est_ned[0]:.6f},{est_ned[1]:.6f},{est_ned[2]:.6f},{est_yaw:.6f}\n"
        )
        self.rows += 1
        now = time.monotonic()
        if now - self._last_flush >= self.FLUSH_S:
            self._last_flush = now
            self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


class RxSequence:
    """Messages lost by their MAVLink sequence numbers, per source (system, component), counted as
    PX4 v1.16 counts them (src/modules/mavlink/mavlink_receiver.cpp, ``update_rx_stats``; it
    feeds telemetry_status.rx_message_lost_count and ``mavlink status``' "rx loss"): the first
    message of a source sets its sequence; after that, with ``expected = last + 1`` (mod 256),
    a message with ``seq < expected`` counts ``seq + 255 - expected`` lost (PX4's 255, not 256:
    a repeat or a reordering reads as 254 lost) and any other ``seq - expected``."""

    def __init__(self):
        self._last: dict[tuple[int, int], int] = {}
        self._lost: Counter = Counter()
        self._received: Counter = Counter()

    def add(self, sysid: int, compid: int, seq: int) -> None:
        key = (sysid, compid)
        self._received[key] += 1
        last = self._last.get(key)
        self._last[key] = seq
        if last is None:
            return
        expected = (last + 1) & 0xFF
        self._lost[key] += seq + 255 - expected if seq < expected else seq - expected

    def lost_by_source(self) -> dict[str, int]:
        return {f"{s}/{c}": self._lost[(s, c)] for (s, c) in self._received}

    def received_by_source(self) -> dict[str, int]:
        return {f"{s}/{c}": n for (s, c), n in self._received.items()}


@dataclass
class Stats:
    """The mutable counters the vehicle updates (single-threaded: the asyncio loop)."""

    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_by_type: Counter = field(default_factory=Counter)
    read_only: Counter = field(default_factory=Counter)
    state_changing: Counter = field(default_factory=Counter)
    state_changing_by_sysid: Counter = field(default_factory=Counter)  # who sent it (a second GCS)
    bad: Counter = field(default_factory=Counter)
    tx_by_type: Counter = field(default_factory=Counter)
    tx_dropped_by_fault: int = 0
    rx_dropped_by_fault: int = 0
    setpoints_valid: int = 0
    setpoints_invalid: int = 0
    setpoints_skipped: int = 0
    jerk_matched: int = 0
    jerk_unmatched: int = 0
    setpoints_per_second: list = field(default_factory=list)  # index = whole sim second
    commands: list = field(default_factory=list)
    failsafes: list = field(default_factory=list)
    mode_transitions: list = field(default_factory=list)
    arm_events: list = field(default_factory=list)
    statustexts: list = field(default_factory=list)
    params_set: list = field(default_factory=list)
    control_ticks: int = 0
    late_ticks: int = 0
    clock_lost_s: float = 0.0
    signed_accepted: int = 0  # packets whose signature was checked and valid (signing required)
    max_lateness_s: float = 0.0
    max_tick_s: float = 0.0
    max_rx_s: float = 0.0
    position_resets: int = 0
    heading_resets: list = field(default_factory=list)
    estimate_error: ErrorSummary = field(default_factory=ErrorSummary)
    gcs_seen: bool = False
    rx_seq: RxSequence = field(default_factory=RxSequence)

    _MAX_LIST = 5000

    def count_rx(self, msg_type: str, category: str, key: str | None = None, src_sysid: int | None = None) -> None:
        self.rx_by_type[msg_type] += 1
        (self.read_only if category == "read_only" else self.state_changing)[key or msg_type] += 1
        if category != "read_only" and src_sysid is not None:
            self.state_changing_by_sysid[str(src_sysid)] += 1

    def count_setpoint_second(self, t: float) -> None:
        s = int(t)
        if s >= 36000:  # ten hours of per-second counts is plenty
            return
        while len(self.setpoints_per_second) <= s:
            self.setpoints_per_second.append(0)
        self.setpoints_per_second[s] += 1

    def append(self, name: str, item) -> None:
        lst = getattr(self, name)
        if len(lst) < self._MAX_LIST:
            lst.append(item)

    def snapshot(self, sim_time: float, wall_time: float) -> StatsSnapshot:
        return StatsSnapshot(
            sim_time=sim_time,
            wall_time=wall_time,
            rx_datagrams=self.rx_datagrams,
            rx_bytes=self.rx_bytes,
            rx_messages=sum(self.rx_by_type.values()),
            rx_by_type=dict(self.rx_by_type),
            read_only=dict(self.read_only),
            read_only_total=sum(self.read_only.values()),
            state_changing=dict(self.state_changing),
            state_changing_total=sum(self.state_changing.values()),
            state_changing_by_sysid=dict(self.state_changing_by_sysid),
            bad=dict(self.bad),
            bad_total=sum(self.bad.values()),
            tx_messages=sum(self.tx_by_type.values()),
            tx_by_type=dict(self.tx_by_type),
            tx_dropped_by_fault=self.tx_dropped_by_fault,
            rx_dropped_by_fault=self.rx_dropped_by_fault,
            setpoints_valid=self.setpoints_valid,
            setpoints_invalid=self.setpoints_invalid,
            setpoints_skipped=self.setpoints_skipped,
            setpoints_jerk_matched=self.jerk_matched,
            setpoints_jerk_unmatched=self.jerk_unmatched,
            setpoints_per_second=tuple(self.setpoints_per_second),
            commands=tuple(self.commands),
            failsafes=tuple(self.failsafes),
            mode_transitions=tuple(self.mode_transitions),
            arm_events=tuple(self.arm_events),
            statustexts=tuple(self.statustexts),
            params_set=tuple(self.params_set),
            control_ticks=self.control_ticks,
            late_ticks=self.late_ticks,
            clock_lost_s=self.clock_lost_s,
            signed_accepted=self.signed_accepted,
            max_lateness_s=self.max_lateness_s,
            max_tick_s=self.max_tick_s,
            max_rx_s=self.max_rx_s,
            position_resets=self.position_resets,
            heading_resets=tuple(self.heading_resets),
            estimate_error=self.estimate_error.summary(),
            gcs_seen=self.gcs_seen,
            process_cpu_s=time.process_time(),
            rx_seq_lost=self.rx_seq.lost_by_source(),
            rx_seq_received=self.rx_seq.received_by_source(),
        )


def write_json_atomic(path: str, text: str) -> None:
    """Write a file so that a reader never sees a half-written one."""
    d = os.path.dirname(os.path.abspath(path)) or "."
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".stats-", suffix=".json")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
