"""The flight recorder: MCAP + Rerun, off the 100 Hz path.

The link, the streamer and the mission call ``record_*`` from the asyncio event loop. Each call only
appends one small tuple to a ``collections.deque`` (atomic under the GIL, no lock, no I/O): about a
few microseconds on the caller's thread (bench/recorder_micro.py: median 2-4 us, p99 4-7 us). A
writer THREAD (not the event loop) wakes every ``drain_period_s`` (0.1 s), drains the queue in one
batch and writes it to MCAP (foxglove-sdk) while gathering Rerun columns; every ``flush_period_s``
(0.5 s) it sends the gathered columns (``send_columns``, one chunk per entity) and flushes both files,
so that a SIGKILL loses at most about 0.6 s (measured: 0.1-0.35 s of MCAP, under 0.12 s of RRD).
The writer hands the GIL back every few records so the event loop never waits a whole switch
interval for it. ``close()`` (idempotent; also registered with ``atexit``; safe to call from a signal
handler or ``loop.add_signal_handler``) drains, flushes, finishes both files and writes summary.json.

Signals are the app's: on SIGTERM it should raise SystemExit (or call ``close()``), SIGINT's
KeyboardInterrupt is handled by the context manager; a SIGKILL leaves a truncated flight.mcap that
``groundstation.mcaplog.recover_mcap`` rewrites, and a footer-less flight.rrd that still reads.

Time: every ``t`` argument is the ground station's monotonic clock in seconds, the same clock the
streamer schedules on (the ``clock`` given to the Recorder, default ``time.monotonic``). Records store
``t - t0`` (t0 = clock() at ``start()``) as the flight time, plus the vehicle time where the record has
one (time_boot_ms / time_usec, in seconds); the MCAP metadata record ``flight`` holds the wall-clock
epoch of the start and t0, so either is recoverable.

Frames: ENU world, FLU body, as everywhere in the project. The recorder converts no frames: the
vehicle-state code passes odometry already in ENU (``groundstation.wire`` does the conversions) and the
streamer passes both the ENU setpoint and the NED fields it put on the wire. Raw MAVLink records stay
in PX4's frames (NED/FRD), as received.

Tracking error (recorded at every odometry sample, against the latest setpoint sent before it):
e = p - p_ref (ENU), |e|, and wrap(psi - psi_ref).

No jax here: importing this module costs about 0.3 s (numpy); start() imports foxglove-sdk and rerun
and builds the blueprint (0.3-1.5 s on a loaded 2-core machine) BEFORE taking t0; call preload()
earlier to move that cost out of the way.
"""

from __future__ import annotations

import atexit
import collections
import dataclasses
import datetime as _dt
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from groundstation import logfolder, mcaplog, rrdlog

_log = logging.getLogger(__name__)

# Record kinds (first element of each queued tuple).
_MAV_IN, _MAV_OUT, _ODOM, _SETPOINT, _PLAN, _EVENT = range(6)
_KIND_NAMES = ("mavlink_in", "mavlink_out", "odometry", "setpoint", "plan", "event")

LEVELS = ("debug", "info", "warning", "error", "fatal")
EVENT_KINDS = ("mode", "command_ack", "statustext", "operator", "transition", "fault", "info")

# MAV_SEVERITY (0 emergency .. 7 debug) -> our levels.
_SEVERITY_LEVEL = {0: "fatal", 1: "fatal", 2: "error", 3: "error", 4: "warning", 5: "info", 6: "info",
                   7: "debug"}
_MAV_TYPE_GCS = 6
_MAV_MODE_FLAG_SAFETY_ARMED = 128
_MAX_PATH_POSES = 2000      # planned paths are decimated to at most this many poses / strip points
_YIELD_EVERY = 16           # the writer releases the GIL every few records (see _process)


@dataclass(frozen=True)
class RecorderConfig:
    """drain_period_s: writer wake-up period [s]; flush_period_s: MCAP/RRD flush period [s] (the most
    a SIGKILL loses is about their sum); max_queue: records held before new ones are dropped (and
    counted in summary.json: never silently); mcap / rerun: write flight.mcap / flight.rrd (the
    mission's ``logging.mcap`` / ``logging.rerun``; with both off only the side files and
    summary.json are written, the records are still counted); mcap_sink: the MCAP writer's options."""

    drain_period_s: float = 0.1
    flush_period_s: float = 0.5
    max_queue: int = 200_000
    mcap: bool = True
    rerun: bool = True
    rerun_flush_tick_s: float = 0.05
    mcap_sink: mcaplog.McapSinkConfig = field(default_factory=mcaplog.McapSinkConfig)
    close_timeout_s: float = 20.0

    def __post_init__(self):
        if not (0 < self.drain_period_s <= self.flush_period_s):
            raise ValueError("RecorderConfig needs 0 < drain_period_s <= flush_period_s")
        if self.max_queue < 1:
            raise ValueError("RecorderConfig.max_queue must be positive")
        if not isinstance(self.mcap, bool) or not isinstance(self.rerun, bool):
            raise ValueError("RecorderConfig.mcap and .rerun are on/off switches (bool)")


def preload(rerun: bool = True, mcap: bool = True) -> None:
    """Import the writers' libraries and build the Rerun blueprint now (0.3-1.5 s on this machine).
    ``start()`` calls it; an app may call it earlier, e.g. while the planner runs."""
    if mcap:
        import foxglove  # noqa: F401
        import foxglove.channels  # noqa: F401

    if rerun:
        rrdlog.preload()


def _wrap(a: float) -> float:
    """wrap(a) into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _vec(a) -> dict:
    return {"x": float(a[0]), "y": float(a[1]), "z": float(a[2])}


def _jsonable(obj):
    """Diagnostics and event data: dataclasses, mappings, numpy -> plain JSON values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


def _vehicle_time(fields: Mapping) -> float | None:
    """Vehicle time [s] of a MAVLink message: time_boot_ms, else time_usec, else None."""
    ms = fields.get("time_boot_ms")
    if isinstance(ms, (int, float)):
        return ms * 1e-3
    us = fields.get("time_usec")
    if isinstance(us, (int, float)):
        return us * 1e-6
    return None


class Recorder:
    """Records one flight into ``root/<UTC>_<mission>/`` (see groundstation.logfolder).

    Usage (asyncio app)::

        rec = Recorder("logs", mission.name, mission_yaml=text, checkpoint=meta)
        with rec:                                  # start(); close() on exit, even on Ctrl-C
            ...  rec.record_mavlink_in(msg, loop.time())  ...
        # or rec.start() ... rec.close(exit_status=6, reason="geofence")

    All ``record_*`` methods are non-blocking and safe from any thread; the arrays passed in are
    kept by reference until the writer thread handles them (within ~0.1 s): pass fresh arrays
    (Plan.setpoint returns one), do not mutate a buffer you already handed over.
    """

    def __init__(self, root: str | Path, mission_name: str, *, clock: Callable[[], float] = time.monotonic,
                 config: RecorderConfig = RecorderConfig(), mission_yaml: str | None = None,
                 checkpoint: Mapping | None = None, metadata: Mapping[str, str] | None = None,
                 mode_label: Callable[[int], str] | None = None):
        logfolder.safe_mission_name(mission_name)  # fail now on an unusable name
        self.root = Path(root)
        self.mission_name = mission_name
        self.clock = clock
        self.config = config
        self._mission_yaml = mission_yaml
        self._checkpoint = dict(checkpoint) if checkpoint is not None else None
        self._metadata = dict(metadata or {})
        self._mode_label = mode_label
        self._q: collections.deque = collections.deque()
        self._max_queue = config.max_queue
        self._accepting = True
        self._dropped = 0
        self._started = False
        self._closed = False
        self._close_lock = threading.RLock()
        self._closing = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._summary: dict | None = None
        self.folder: logfolder.FlightFolder | None = None
        self.t0: float | None = None
        self.epoch_start: float | None = None
        self._epoch_ns = 0
        # writer-thread state
        self._mcap: mcaplog.McapSink | None = None
        self._rrd: rrdlog.RrdSink | None = None
        self._records = [0] * len(_KIND_NAMES)
        self._writer_errors = 0
        self._first_error: str | None = None
        self._writer_cpu = 0.0
        self._last_sp = None           # (t, r, seq) of the latest setpoint handled
        self._last_sp_t = None
        self._heartbeat_state: dict[int, tuple] = {}
        self._flown_last = None
        self._track = [0, 0.0, 0.0, 0.0]   # samples, sum |e|^2, max |e|, sum yaw_err^2

    # ------------------------------------------------------------------------------------------
    # Life cycle
    # ------------------------------------------------------------------------------------------
    def start(self) -> logfolder.FlightFolder:
        """Create the flight folder and its side files, open flight.mcap and flight.rrd (the Rerun
        set-up is also the warm-up), and start the writer thread. t0 = clock() now."""
        if self._started:
            raise RuntimeError("Recorder.start() called twice")
        if self._closed:
            raise RuntimeError("Recorder already closed")
        if self._mode_label is None:
            from groundstation.wire import mode_label  # numpy + pymavlink only
            self._mode_label = mode_label
        preload(rerun=self.config.rerun, mcap=self.config.mcap)  # heavy imports before t0: flight time starts when ready
        self.t0 = float(self.clock())
        self.epoch_start = time.time()
        self._epoch_ns = int(self.epoch_start * 1e9)
        start_utc = _dt.datetime.fromtimestamp(self.epoch_start, _dt.timezone.utc)
        self.folder = logfolder.create_flight_folder(self.root, self.mission_name, start_utc)
        f = self.folder
        if self._mission_yaml is not None:
            logfolder.write_text_atomic(f.mission_yaml, self._mission_yaml)
        if self._checkpoint is not None:
            logfolder.write_json_atomic(f.checkpoint_json, self._checkpoint)
        version = logfolder.code_version()
        logfolder.write_json_atomic(f.version_json, version)
        if self.config.mcap:
            self._mcap = mcaplog.McapSink(f.mcap, self.config.mcap_sink)
        try:
            self._open_rest(version, start_utc)
        except BaseException:
            if self._mcap is not None:
                self._mcap.close()  # leave a finished (if short) flight.mcap, not a 42-byte stub
            raise
        self._started = True
        self._thread = threading.Thread(target=self._run, name="flight-recorder", daemon=True)
        self._thread.start()
        atexit.register(self._atexit_close)
        self.record_event("info", "recording started", source="recorder", t=self.t0)
        return self.folder

    def _open_rest(self, version: dict, start_utc: _dt.datetime) -> None:
        f = self.folder
        meta = {
            "mission": self.mission_name,
            "start_utc": start_utc.isoformat(),
            "epoch_start": repr(self.epoch_start),
            "t0_monotonic": repr(self.t0),
            "time_base": "log_time = epoch_start + (t - t0); records carry t - t0 [s] and t_vehicle [s]",
            "frames": "world ENU, body FLU; /mavlink/* records as PX4 sent them (NED/FRD)",
            "git_describe": str(version.get("git_describe")),
            "git_commit": str(version.get("git_commit")),
            "package_version": str(version.get("package_version")),
            **{str(k): str(v) for k, v in self._metadata.items()},
        }
        if self._mcap is not None:
            self._mcap.write_metadata(mcaplog.METADATA_NAME, meta)
            if self._mission_yaml is not None:
                self._mcap.attach("mission.yaml", "application/yaml", self._mission_yaml.encode(),
                                  self._epoch_ns)
            for topic, schema in ((mcaplog.TOPIC_ODOMETRY, mcaplog.ODOMETRY_SCHEMA),
                                  (mcaplog.TOPIC_SETPOINT, mcaplog.SETPOINT_SCHEMA),
                                  (mcaplog.TOPIC_TRACKING, mcaplog.TRACKING_SCHEMA),
                                  (mcaplog.TOPIC_PLAN, mcaplog.PLAN_SCHEMA),
                                  (mcaplog.TOPIC_EVENTS, mcaplog.EVENT_SCHEMA)):
                self._mcap.add_json_channel(topic, schema)
            self._mcap.flush()
        if self.config.rerun:
            self._rrd = rrdlog.RrdSink(f.rrd, application_id="groundstation",
                                       recording_name=f.path.name, start_time_ns=self._epoch_ns,
                                       flush_tick_s=self.config.rerun_flush_tick_s)

    def __enter__(self) -> "Recorder":
        if not self._started:
            self.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        elif issubclass(exc_type, KeyboardInterrupt):
            self.close(exit_status=130, reason="interrupted (SIGINT)")
        elif issubclass(exc_type, SystemExit):
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            self.close(exit_status=code, reason=f"SystemExit({exc.code!r})")
        else:
            self.close(exit_status=1, reason=f"{exc_type.__name__}: {exc}")

    def _atexit_close(self) -> None:
        self.close(exit_status=1, reason="process exit without Recorder.close()")

    def close(self, exit_status: int = 0, reason: str = "", tracking: Mapping[str, float] | None = None,
              *, link: Mapping | None = None, streamer: Mapping | None = None) -> dict:
        """Stop accepting records, drain the queue, finish flight.mcap and flight.rrd, write
        summary.json and return its content. Idempotent: later calls return the first summary.
        ``tracking``: the caller's tracking figures (e.g. E, U, g, RMS errors), stored as given;
        ``link`` / ``streamer``: the link's and the streamer's counters (messages received and sent
        per type...), stored as given under those keys, beside the recorder's own counts.

        Safe from a signal handler: a close() re-entered while one is running on the same thread
        returns at once (the running one finishes); a close() interrupted by an exception (a second
        Ctrl-C during the join) can be called again, e.g. by the atexit hook."""
        with self._close_lock:  # an RLock: re-entry from a signal handler must not deadlock
            if self._summary is not None:
                return self._summary
            if self._closing:
                return {"exit_status": exit_status, "reason": "close() re-entered; the first call finishes"}
            self._closing = True
            try:
                return self._close(exit_status, reason, tracking, link, streamer)
            finally:
                self._closing = False

    def _close(self, exit_status: int, reason: str, tracking, link=None, streamer=None) -> dict:
        if self._started and self._accepting:
            self._put((_EVENT, float(self.clock()), "info", "info",
                       f"recording closed: exit status {exit_status}" + (f" ({reason})" if reason else ""),
                       "recorder", None, None))
        self._accepting = False
        if not self._started:
            self._closed = True
            self._summary = {"exit_status": exit_status, "reason": reason, "started": False}
            return self._summary
        writer_hung = False
        if self._thread is not None and self._thread is not threading.current_thread():
            self._stop.set()
            self._thread.join(self.config.close_timeout_s)
            writer_hung = self._thread.is_alive()
        if writer_hung:
            self._note_error(RuntimeError(f"writer thread did not finish in {self.config.close_timeout_s} s"))
        self._closed = True
        try:
            atexit.unregister(self._atexit_close)
        except Exception:  # noqa: BLE001 - interpreter shutting down
            pass
        summary = self._make_summary(exit_status, reason, tracking, writer_hung)
        summary["link"] = _jsonable(dict(link)) if link is not None else None
        summary["streamer"] = _jsonable(dict(streamer)) if streamer is not None else None
        logfolder.write_json_atomic(self.folder.summary_json, summary)
        self._summary = summary
        return summary

    @property
    def closed(self) -> bool:
        return self._closed

    def stats(self) -> dict:
        """Cheap counters for a status line: queued, dropped, records handled, writer errors."""
        return {"queued": len(self._q), "dropped": self._dropped, "writer_errors": self._writer_errors,
                "records": dict(zip(_KIND_NAMES, self._records))}

    # ------------------------------------------------------------------------------------------
    # Hot path: enqueue only
    # ------------------------------------------------------------------------------------------
    def _put(self, item: tuple) -> None:
        if not self._accepting:
            return
        if len(self._q) >= self._max_queue:
            self._dropped += 1
            return
        self._q.append(item)

    def record_mavlink_in(self, msg, t_rx: float) -> None:
        """A received pymavlink message (any type, unknown ids included) and its receive time."""
        self._put((_MAV_IN, t_rx, msg))

    def record_mavlink_out(self, msg, t_tx: float) -> None:
        """A sent pymavlink message (commands, parameter sets...; the 100 Hz setpoints go through
        ``record_setpoint``) and its send time."""
        self._put((_MAV_OUT, t_tx, msg))

    def record_odometry(self, t_rx: float, t_vehicle: float | None, p, v, yaw: float,
                        q_wxyz=None, w_body=None) -> None:
        """Vehicle odometry already in ENU: p, v (3,), yaw psi [rad], optional attitude
        ``q_wxyz`` (ENU-from-FLU, w first, as groundstation.wire returns it; default: level at yaw)
        and body rates ``w_body`` (FLU). t_vehicle: the message's time_usec in seconds (or None)."""
        self._put((_ODOM, t_rx, t_vehicle, p, v, yaw, q_wxyz, w_body))

    def record_setpoint(self, t_tx: float, t_plan: float, r, ned: Mapping[str, float] | None = None,
                        seq: int = 0, lateness: float | None = None, type_mask: int | None = None) -> None:
        """One sent setpoint: r the 14-value ENU reference r_t (planner.reference order), t_plan the
        plan time it was evaluated at, ``ned`` the fields put on the wire (the dict of
        ``wire.setpoint_enu_to_ned``), seq the streamer's sequence number, lateness = send time minus
        its deadline [s]."""
        self._put((_SETPOINT, t_tx, t_plan, r, ned, seq, lateness, type_mask))

    def record_plan(self, t: float, times, refs, *, kind: str = "plan", name: str = "plan",
                    method: str = "", waypoints=None, diagnostics=None) -> None:
        """A plan (kind 'plan') or one replanned window (kind 'window'): ``times`` (K,) plan times and
        ``refs`` (K, 14) references sampled from it (e.g. ``plan.sample(0.05)``), the waypoints (an
        object with t (W,), p (W, 3), yaw (W,), e.g. planner.polynomials.Waypoints), the method name
        and its diagnostics (dataclass or mapping)."""
        if kind not in ("plan", "window"):
            raise ValueError(f"record_plan kind must be 'plan' or 'window', not {kind!r}")
        self._put((_PLAN, t, kind, name, method, times, refs, waypoints, diagnostics))

    def record_event(self, kind: str, message: str, *, level: str = "info", source: str = "",
                     data: Mapping | None = None, t: float | None = None,
                     t_vehicle: float | None = None) -> None:
        """An event: kind one of mode, command_ack, statustext, operator, transition, fault, info;
        level debug | info | warning | error | fatal; t defaults to clock() now. STATUSTEXT,
        COMMAND_ACK and vehicle mode/arming changes (HEARTBEAT) are derived from
        ``record_mavlink_in`` automatically: do not record them twice."""
        if level not in LEVELS:
            raise ValueError(f"event level must be one of {', '.join(LEVELS)}, not {level!r}")
        self._put((_EVENT, self.clock() if t is None else t, kind, level, str(message), source, data,
                   t_vehicle))

    # ------------------------------------------------------------------------------------------
    # Writer thread
    # ------------------------------------------------------------------------------------------
    def _ns(self, t: float) -> int:
        return self._epoch_ns + int(round((t - self.t0) * 1e9))

    def _note_error(self, exc: BaseException) -> None:
        self._writer_errors += 1
        if self._first_error is None:
            self._first_error = f"{type(exc).__name__}: {exc}"
            _log.error("flight recorder: %s (further errors are counted in summary.json)", self._first_error,
                       exc_info=exc)

    def _run(self) -> None:
        """Drain every drain_period_s into MCAP (+ Rerun columns); every flush_period_s send the
        gathered Rerun columns (one chunk per entity: fewer, larger chunks keep the .rrd small) and
        flush both files."""
        cpu0 = time.thread_time()
        period = self.config.drain_period_s
        last_flush = time.monotonic()
        cols = _Columns()
        while True:
            stopping = self._stop.wait(period)
            try:
                self._drain(cols)
                now = time.monotonic()
                if stopping or now - last_flush >= self.config.flush_period_s:
                    last_flush = now
                    if self._mcap is not None:
                        self._mcap.flush()
                    batch, cols = cols, _Columns()   # (without Rerun the columns are dropped)
                    if self._rrd is not None:
                        self._flown_last = batch.send(self._rrd, self._flown_last)
                        self._rrd.flush()
            except Exception as exc:  # noqa: BLE001 - the flight goes on; counted and logged
                self._note_error(exc)
            if stopping:
                break
        # A record_* racing close() may have been enqueued after the last drain.
        try:
            self._drain(cols)
            if self._rrd is not None:
                self._flown_last = cols.send(self._rrd, self._flown_last)
        except Exception as exc:  # noqa: BLE001
            self._note_error(exc)
        try:
            if self._mcap is not None:
                self._mcap.close()
        except Exception as exc:  # noqa: BLE001
            self._note_error(exc)
        try:
            if self._rrd is not None:
                self._rrd.close()
        except Exception as exc:  # noqa: BLE001
            self._note_error(exc)
        self._writer_cpu = time.thread_time() - cpu0

    def _drain(self, cols: "_Columns") -> None:
        q = self._q
        items = []
        pop = q.popleft
        try:
            while True:
                items.append(pop())
        except IndexError:
            pass
        if items:
            self._process(items, cols)

    def _process(self, items: list, cols: "_Columns") -> None:
        handlers = (self._h_mav_in, self._h_mav_out, self._h_odom, self._h_setpoint, self._h_plan,
                    self._h_event)
        for k, item in enumerate(items):
            try:
                handlers[item[0]](item, cols)
                self._records[item[0]] += 1
            except Exception as exc:  # noqa: BLE001 - one bad record must not lose the batch
                self._note_error(exc)
            if k % _YIELD_EVERY == _YIELD_EVERY - 1:
                # Hand the GIL to the event loop now rather than after the 5 ms switch interval:
                # keeps the streamer's wake-ups punctual while a batch is being encoded.
                time.sleep(0)

    # -- handlers (writer thread) ------------------------------------------------------------------
    def _h_mav(self, prefix: str, t: float, msg) -> dict:
        mtype = msg.get_type()
        fields = msg.to_dict()
        fields.pop("mavpackettype", None)
        if not getattr(msg, "fieldnames", None):  # unknown id / bad data: keep the raw bytes
            raw = getattr(msg, "data", b"")
            fields = {"data": list(raw.encode("latin-1") if isinstance(raw, str) else bytes(raw))}
            if hasattr(msg, "reason"):
                fields["reason"] = str(msg.reason)
        mc = self._mcap
        if mc is None:      # no flight.mcap: only the derived events (and the counts) remain
            return fields
        topic = prefix + mtype
        if not mc.has_json_channel(topic):
            types = dict(zip(getattr(msg, "fieldnames", ()), getattr(msg, "fieldtypes", ())))
            mc.add_json_channel(topic, mcaplog.mavlink_schema(mtype, fields, types))
        tv = _vehicle_time(fields)
        record = {"t": t - self.t0, "t_vehicle": tv, "sysid": msg.get_srcSystem(),
                  "compid": msg.get_srcComponent(), "msg": fields}
        mc.write_json(topic, mcaplog.json_payload(record), self._ns(t))
        return fields

    def _h_mav_in(self, item, cols) -> None:
        _, t, msg = item
        fields = self._h_mav(mcaplog.TOPIC_MAVLINK_IN, t, msg)
        mtype = msg.get_type()
        if mtype == "STATUSTEXT":
            text = str(fields.get("text", "")).rstrip("\t\x00 ")
            sev = int(fields.get("severity", 6))
            self._event(t, "statustext", _SEVERITY_LEVEL.get(sev, "info"), text, f"sys{msg.get_srcSystem()}",
                        {"severity": sev, "id": fields.get("id"), "chunk_seq": fields.get("chunk_seq")}, None, cols)
        elif mtype == "COMMAND_ACK":
            from groundstation.wire import Result
            result = int(fields.get("result", -1))
            try:
                rname = Result(result).name
            except ValueError:
                rname = str(result)
            level = "info" if result in (0, 5) else "warning"
            self._event(t, "command_ack", level, f"COMMAND_ACK command {fields.get('command')}: {rname}",
                        f"sys{msg.get_srcSystem()}", {"command": fields.get("command"), "result": result,
                                                      "target_system": fields.get("target_system"),
                                                      "target_component": fields.get("target_component")},
                        None, cols)
        elif mtype == "HEARTBEAT" and fields.get("type") != _MAV_TYPE_GCS:
            sysid = msg.get_srcSystem()
            armed = bool(int(fields.get("base_mode", 0)) & _MAV_MODE_FLAG_SAFETY_ARMED)
            state = (int(fields.get("custom_mode", 0)), armed)
            if self._heartbeat_state.get(sysid) != state:
                self._heartbeat_state[sysid] = state
                label = self._mode_label(state[0])
                self._event(t, "mode", "info", f"vehicle {sysid}: {label}, {'armed' if armed else 'disarmed'}",
                            f"sys{sysid}", {"custom_mode": state[0], "armed": armed,
                                            "base_mode": fields.get("base_mode"),
                                            "system_status": fields.get("system_status")}, None, cols)

    def _h_mav_out(self, item, cols) -> None:
        _, t, msg = item
        self._h_mav(mcaplog.TOPIC_MAVLINK_OUT, t, msg)

    def _h_odom(self, item, cols) -> None:
        _, t, tv, p, v, yaw, q, w = item
        p = np.asarray(p, dtype=float)
        v = np.asarray(v, dtype=float)
        yaw = float(yaw)
        if q is None:
            q = np.array([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)])
        else:
            q = np.asarray(q, dtype=float)
        ft = t - self.t0
        ns = self._ns(t)
        mc = self._mcap
        if mc is not None:
            body = {"t": ft, "t_vehicle": tv, "p": _vec(p), "v": _vec(v), "yaw": yaw,
                    "q": {"w": float(q[0]), "x": float(q[1]), "y": float(q[2]), "z": float(q[3])}}
            if w is not None:
                body["w_body"] = _vec(w)
            mc.write_json(mcaplog.TOPIC_ODOMETRY, mcaplog.json_payload(body), ns)
            mc.write_pose(ns, p, q)
        tvv = math.nan if tv is None else float(tv)
        cols.odom.append((ft, tvv, p[0], p[1], p[2], yaw, q[0], q[1], q[2], q[3]))
        if self._last_sp is not None:
            t_sp, r, seq = self._last_sp
            e = p - r[0:3]
            norm = float(math.sqrt(e @ e))
            yaw_err = _wrap(yaw - float(r[12])) if math.isfinite(float(r[12])) else math.nan
            if mc is not None:
                rec = {"t": ft, "t_vehicle": tv, "e": _vec(e), "norm": norm,
                       "yaw_error": yaw_err if math.isfinite(yaw_err) else None, "setpoint_seq": int(seq),
                       "setpoint_age": t - t_sp}
                mc.write_json(mcaplog.TOPIC_TRACKING, mcaplog.json_payload(rec), ns)
            cols.track.append((ft, tvv, e[0], e[1], e[2], norm, yaw_err))
            tr = self._track
            tr[0] += 1
            tr[1] += norm * norm
            tr[2] = max(tr[2], norm)
            if math.isfinite(yaw_err):
                tr[3] += yaw_err * yaw_err

    def _h_setpoint(self, item, cols) -> None:
        _, t, t_plan, r, ned, seq, lateness, type_mask = item
        r = np.asarray(r, dtype=float)
        if r.shape != (14,):
            raise ValueError(f"setpoint must have 14 values, got shape {r.shape}")
        ft = t - self.t0
        if self._mcap is not None:
            body = {"t": ft, "t_vehicle": None, "t_plan": float(t_plan), "seq": int(seq),
                    "lateness": None if lateness is None else float(lateness),
                    "p": _vec(r[0:3]), "v": _vec(r[3:6]), "a": _vec(r[6:9]), "j": _vec(r[9:12]),
                    "yaw": float(r[12]), "yaw_rate": float(r[13])}
            if ned is not None:
                wire = {k: float(ned[k]) for k in mcaplog.NED_KEYS if k in ned}
                if type_mask is not None:
                    wire["type_mask"] = int(type_mask)
                body["ned"] = wire
            self._mcap.write_json(mcaplog.TOPIC_SETPOINT, mcaplog.json_payload(body), self._ns(t))
        period = math.nan if self._last_sp_t is None else (t - self._last_sp_t) * 1e3
        late = math.nan if lateness is None else lateness * 1e3
        cols.sp.append((ft, r[0], r[1], r[2], r[12], period, late))
        self._last_sp = (t, r, seq)
        self._last_sp_t = t

    def _h_plan(self, item, cols) -> None:
        _, t, kind, name, method, times, refs, waypoints, diagnostics = item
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
            wps = [{"t": float(a), "x": float(b[0]), "y": float(b[1]), "z": float(b[2]), "yaw": float(c)}
                   for a, b, c in zip(wt, wp, wy)]
        ft = t - self.t0
        body = {"t": ft, "t_vehicle": None, "kind": kind, "name": str(name), "method": str(method),
                "t0": float(times[0]) if len(times) else None, "t1": float(times[-1]) if len(times) else None,
                "n_samples": int(len(times)), "waypoints": wps,
                "diagnostics": _jsonable(diagnostics) if diagnostics is not None else {}}
        ns = self._ns(t)
        if self._mcap is not None:
            self._mcap.write_json(mcaplog.TOPIC_PLAN, mcaplog.json_payload(body), ns)
            topic = mcaplog.TOPIC_PLAN_PATH if kind == "plan" else mcaplog.TOPIC_PLAN_WINDOW
            self._mcap.write_path(topic, ns, refs[idx, 0:3], refs[idx, 12])
        cols.plans.append((kind, ft, refs[idx, 0:3].copy()))

    def _h_event(self, item, cols) -> None:
        _, t, kind, level, message, source, data, tv = item
        self._event(t, kind, level, message, source, data, tv, cols)

    def _event(self, t, kind, level, message, source, data, tv, cols) -> None:
        ft = t - self.t0
        body = {"t": ft, "t_vehicle": tv, "kind": str(kind), "level": level, "source": str(source),
                "message": message, "data": _jsonable(data) if data is not None else {}}
        ns = self._ns(t)
        if self._mcap is not None:
            self._mcap.write_json(mcaplog.TOPIC_EVENTS, mcaplog.json_payload(body), ns)
            self._mcap.write_log(ns, level, f"[{kind}] {message}", str(source) or "groundstation")
        cols.events.append((ft, f"[{kind}] {source + ': ' if source else ''}{message}", level))

    # ------------------------------------------------------------------------------------------
    def _make_summary(self, exit_status: int, reason: str, tracking, writer_hung: bool) -> dict:
        f = self.folder
        n, se2, emax, sy2 = self._track
        recorded = {"samples": n,
                    "rms_position_error_m": math.sqrt(se2 / n) if n else None,
                    "max_position_error_m": emax if n else None,
                    "rms_yaw_error_rad": math.sqrt(sy2 / n) if n else None}
        files = {name: (p.stat().st_size if p.exists() else None)
                 for name, p in (("flight.mcap", f.mcap), ("flight.rrd", f.rrd))}
        return {
            "mission": self.mission_name,
            "folder": str(f.path),
            "exit_status": int(exit_status),
            "reason": reason,
            "start_utc": f.start_utc.isoformat(),
            "epoch_start": self.epoch_start,
            "t0_monotonic": self.t0,
            "duration_s": float(self.clock()) - self.t0,
            "mcap_counts": dict(sorted(self._mcap.counts.items())) if self._mcap is not None else None,
            "rrd_rows": dict(sorted(self._rrd.rows.items())) if self._rrd is not None else None,
            "records": dict(zip(_KIND_NAMES, self._records)),
            "dropped_records": self._dropped,
            "writer_errors": self._writer_errors,
            "first_writer_error": self._first_error,
            "writer_hung": writer_hung,
            "writer_cpu_s": self._writer_cpu,
            "tracking_recorded": recorded,
            "tracking": _jsonable(dict(tracking)) if tracking is not None else None,
            "files_bytes": files,
        }


class _Columns:
    """Rerun columns gathered over one writer batch, sent with one send_columns per entity."""

    __slots__ = ("odom", "sp", "track", "plans", "events")

    def __init__(self):
        self.odom: list[tuple] = []
        self.sp: list[tuple] = []
        self.track: list[tuple] = []
        self.plans: list[tuple] = []
        self.events: list[tuple] = []

    def send(self, rrd: rrdlog.RrdSink, flown_last):
        """Send the batch; returns the last flown point (the next batch's strip starts there)."""
        if self.sp:
            a = np.array(self.sp, dtype=float)
            t = a[:, 0]
            for k, axis in enumerate(rrdlog.AXES):
                rrd.send_scalars(rrdlog.ENT_SERIES_REF[axis], t, a[:, 1 + k])
            rrd.send_scalars(rrdlog.ENT_TIMING, t, a[:, 5:7])
        if self.odom:
            a = np.array(self.odom, dtype=float)
            for sel, tv in _split_vehicle_time(a[:, 1]):
                b = a[sel]
                t = b[:, 0]
                for k, axis in enumerate(rrdlog.AXES):
                    rrd.send_scalars(rrdlog.ENT_SERIES_ODOM[axis], t, b[:, 2 + k], tv)
                rrd.send_transforms(rrdlog.ENT_VEHICLE, t, b[:, 2:5], b[:, 6:10], tv)
            pts = a[:, 2:5]
            if flown_last is not None:
                pts = np.vstack([flown_last, pts])
            if len(pts) >= 2:
                rrd.send_strips(rrdlog.ENT_FLOWN, a[-1:, 0], [pts], color=[255, 120, 0], radius=0.01)
            flown_last = a[-1, 2:5].copy()
        if self.track:
            a = np.array(self.track, dtype=float)
            for sel, tv in _split_vehicle_time(a[:, 1]):
                b = a[sel]
                rrd.send_scalars(rrdlog.ENT_TRACK_POS, b[:, 0], b[:, 2:6], tv)
                rrd.send_scalars(rrdlog.ENT_TRACK_YAW, b[:, 0], b[:, 6], tv)
        for kind, ft, pts in self.plans:
            if len(pts) >= 2:
                ent = rrdlog.ENT_PLAN if kind == "plan" else rrdlog.ENT_WINDOWS
                color = [30, 120, 255] if kind == "plan" else [120, 200, 255]
                rrd.send_strips(ent, np.array([ft]), [pts], color=color, radius=0.015)
        if self.events:
            rrd.send_text(rrdlog.ENT_EVENTS, np.array([e[0] for e in self.events]),
                          [e[1] for e in self.events], [e[2] for e in self.events])
        return flown_last


def _split_vehicle_time(tv: np.ndarray):
    """Row selections with and without a vehicle time: (mask, tv or None) pairs, non-empty only."""
    has = np.isfinite(tv)
    if has.all():
        return [(slice(None), tv)]
    if not has.any():
        return [(slice(None), None)]
    return [(has, tv[has]), (~has, None)]
