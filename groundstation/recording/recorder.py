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
``groundstation.recording.mcap_file.recover_mcap`` rewrites, and a footer-less flight.rrd that still reads.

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

What is written for each record kind is ``groundstation.recording.handlers`` (one function per
kind); this module is the queue, the writer thread and the life cycle.

No jax here: importing this module costs about 0.3 s (numpy); start() imports foxglove-sdk and rerun
and builds the blueprint (0.3-1.5 s on a loaded 2-core machine) BEFORE taking t0; call preload()
earlier to move that cost out of the way.
"""

from __future__ import annotations

import atexit
import collections
import datetime as _dt
import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from groundstation.recording import foxglove_layout, handlers, live_view, log_folder, mcap_file, rrd_file
from groundstation.storage import jsonio

_log = logging.getLogger(__name__)

# Record kinds (first element of each queued tuple): what groundstation.recording.handlers writes.
_MAV_IN, _MAV_OUT, _ODOM, _SETPOINT, _PLAN, _EVENT = (
    handlers.MAV_IN,
    handlers.MAV_OUT,
    handlers.ODOM,
    handlers.SETPOINT,
    handlers.PLAN,
    handlers.EVENT,
)
_KIND_NAMES = handlers.KIND_NAMES

LEVELS = ("debug", "info", "warning", "error", "fatal")
EVENT_KINDS = ("mode", "command_ack", "statustext", "operator", "transition", "fault", "info", "estimator_reset")
_YIELD_EVERY = 16  # the writer releases the GIL every few records (see _process)


@dataclass(frozen=True)
class RecorderConfig:
    """drain_period_s: writer wake-up period [s]; flush_period_s: MCAP flush period [s] (the most
    a SIGKILL loses of flight.mcap, the log of record, is about their sum); rerun_batch_s: how
    often the gathered Rerun columns are sent to flight.rrd [s]: every send makes one chunk per
    entity, each with its own Arrow schema (~0.5-1 KB), which at 0.5 s was half of the .rrd's
    bytes; at 2 s a SIGKILL loses up to ~2 s of the .rrd (the MCAP keeps them); max_queue: records held before new ones are dropped (and
    counted in summary.json: never silently); mcap / rerun: write flight.mcap / flight.rrd (the
    mission's ``logging.mcap`` / ``logging.rerun``; with both off only the side files and
    summary.json are written, the records are still counted); live: the live view's target (the
    mission's ``logging.live``; needs rerun), and live_batch_s the period of the viewer's own Rerun
    batches (what it lags by; the file's batches stay rerun_batch_s, so the .rrd is the same size
    live or not: at 0.5 s for both it was 2.60 against 1.47 MB per flight minute); mcap_sink: the
    MCAP writer's options."""

    drain_period_s: float = 0.1
    flush_period_s: float = 0.5
    rerun_batch_s: float = 2.0
    max_queue: int = 200_000
    mcap: bool = True
    rerun: bool = True
    live: live_view.LiveTarget | None = None
    live_batch_s: float = 0.5
    rerun_flush_tick_s: float = 0.05
    mcap_sink: mcap_file.McapSinkConfig = field(default_factory=mcap_file.McapSinkConfig)
    close_timeout_s: float = 20.0

    def __post_init__(self):
        if not (0 < self.drain_period_s <= self.flush_period_s <= self.rerun_batch_s):
            raise ValueError("RecorderConfig needs 0 < drain_period_s <= flush_period_s <= rerun_batch_s")
        if self.max_queue < 1:
            raise ValueError("RecorderConfig.max_queue must be positive")
        if not isinstance(self.mcap, bool) or not isinstance(self.rerun, bool):
            raise ValueError("RecorderConfig.mcap and .rerun are on/off switches (bool)")
        if self.live is not None and not self.rerun:
            raise ValueError("RecorderConfig.live streams the Rerun recording: it needs rerun=True")
        if self.live is not None and not (self.flush_period_s <= self.live_batch_s <= self.rerun_batch_s):
            raise ValueError("RecorderConfig needs flush_period_s <= live_batch_s <= rerun_batch_s when live")


def preload(rerun: bool = True, mcap: bool = True) -> None:
    """Import the writers' libraries and build the Rerun blueprint now (0.3-1.5 s on this machine).
    ``start()`` calls it; an app may call it earlier, e.g. while the planner runs."""
    if mcap:
        import foxglove
        import foxglove.channels  # noqa: F401

    if rerun:
        rrd_file.preload()


class Recorder:
    """Records one flight into ``root/<UTC>_<mission>/`` (see groundstation.recording.log_folder).

    Usage (asyncio app)::

        rec = Recorder("logs", mission.name, mission_yaml=text, checkpoint=meta)
        with rec:                                  # start(); close() on exit, even on Ctrl-C
            ...  rec.record_mavlink_in(msg, loop.time())  ...
        # or rec.start() ... rec.close(exit_status=6, reason="geofence")

    All ``record_*`` methods are non-blocking and safe from any thread; the arrays passed in are
    kept by reference until the writer thread handles them (within ~0.1 s): pass fresh arrays
    (Plan.setpoint returns one), do not mutate a buffer you already handed over.
    """

    def __init__(
        self,
        root: str | Path,
        mission_name: str,
        *,
        clock: Callable[[], float] = time.monotonic,
        config: RecorderConfig = RecorderConfig(),
        mission_yaml: str | None = None,
        checkpoint: Mapping | None = None,
        metadata: Mapping[str, str] | None = None,
    ):
        log_folder.safe_mission_name(mission_name)  # fail now on an unusable name
        self.root = Path(root)
        self.mission_name = mission_name
        self.clock = clock
        self.config = config
        self._mission_yaml = mission_yaml
        self._checkpoint = dict(checkpoint) if checkpoint is not None else None
        self._metadata = dict(metadata or {})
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
        self.folder: log_folder.FlightFolder | None = None
        self.t0: float | None = None
        self.epoch_start: float | None = None
        self._epoch_ns = 0
        # writer-thread state
        self._mcap: mcap_file.McapSink | None = None
        self._rrd: rrd_file.RrdSink | None = None
        self._records = [0] * len(_KIND_NAMES)
        self._writer_errors = 0
        self._first_error: str | None = None
        self._writer_cpu = 0.0
        self._time: handlers.TimeBase | None = None  # set by start()
        self._state: handlers.WriterState | None = None  # the handlers' carried state, from start()
        self._flown_last = None  # the flown path's last point in the file (the next strip starts there)
        self._flown_live = None  # ... and in the viewer's batches
        self._live_lost_said = False

    # ------------------------------------------------------------------------------------------
    # Life cycle
    # ------------------------------------------------------------------------------------------
    def start(self) -> log_folder.FlightFolder:
        """Create the flight folder and its side files, open flight.mcap and flight.rrd (the Rerun
        set-up is also the warm-up), and start the writer thread. t0 = clock() now."""
        if self._started:
            raise RuntimeError("Recorder.start() called twice")
        if self._closed:
            raise RuntimeError("Recorder already closed")
        # Heavy imports before t0: flight time starts when the recorder is ready.
        preload(rerun=self.config.rerun, mcap=self.config.mcap)
        self.t0 = float(self.clock())
        self.epoch_start = time.time()
        self._epoch_ns = int(self.epoch_start * 1e9)
        self._time = handlers.TimeBase(t0=self.t0, epoch_ns=self._epoch_ns)
        self._state = handlers.WriterState()
        start_utc = _dt.datetime.fromtimestamp(self.epoch_start, _dt.UTC)
        self.folder = log_folder.create_flight_folder(self.root, self.mission_name, start_utc)
        f = self.folder
        if self._mission_yaml is not None:
            log_folder.write_text_atomic(f.mission_yaml, self._mission_yaml)
        if self._checkpoint is not None:
            log_folder.write_json_atomic(f.checkpoint_json, self._checkpoint)
        version = log_folder.code_version()
        log_folder.write_json_atomic(f.version_json, version)
        if self.config.mcap:
            self._mcap = mcap_file.McapSink(f.mcap, self.config.mcap_sink)
            # beside the MCAP: Foxglove's view of it (Layouts -> Import from file)
            log_folder.write_text_atomic(f.path / foxglove_layout.FILE_NAME, foxglove_layout.layout_json())
        try:
            self._open_rest(version, start_utc)
        except BaseException as exc:
            if self._mcap is not None:
                self._mcap.close()  # leave a finished (if short) flight.mcap, not a 42-byte stub
            if isinstance(exc, live_view.LiveViewError):
                # the log book lists the folder with why it holds no flight
                self._summary = {"mission": self.mission_name, "folder": str(f.path), "started": False}
                self._summary.update(exit_status=int(exc.exit_code), reason=str(exc))
                log_folder.write_json_atomic(f.summary_json, self._summary)
                self._closed = True
            raise
        self._started = True
        self._thread = threading.Thread(target=self._run, name="flight-recorder", daemon=True)
        self._thread.start()
        atexit.register(self._atexit_close)
        self.record_event("info", "recording started", source="recorder", t=self.t0)
        if self.live is not None:
            self.record_event("info", self.live.description, source="recorder", t=self.t0)
        return self.folder

    @property
    def live(self) -> live_view.LiveView | None:
        """The open live view, or None."""
        return self._rrd.live if self._rrd is not None else None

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
            self._mcap.write_metadata(mcap_file.METADATA_NAME, meta)
            if self._mission_yaml is not None:
                self._mcap.attach("mission.yaml", "application/yaml", self._mission_yaml.encode(), self._epoch_ns)
            for topic, schema in (
                (mcap_file.TOPIC_ODOMETRY, mcap_file.ODOMETRY_SCHEMA),
                (mcap_file.TOPIC_SETPOINT, mcap_file.SETPOINT_SCHEMA),
                (mcap_file.TOPIC_TRACKING, mcap_file.TRACKING_SCHEMA),
                (mcap_file.TOPIC_PLAN, mcap_file.PLAN_SCHEMA),
                (mcap_file.TOPIC_EVENTS, mcap_file.EVENT_SCHEMA),
            ):
                self._mcap.add_json_channel(topic, schema)
            self._mcap.flush()
        if self.config.rerun:
            self._rrd = rrd_file.RrdSink(
                f.rrd,
                application_id="groundstation",
                recording_name=f.path.name,
                start_time_ns=self._epoch_ns,
                flush_tick_s=self.config.rerun_flush_tick_s,
                live=self.config.live,
            )

    def __enter__(self) -> Recorder:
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

    def close(
        self,
        exit_status: int = 0,
        reason: str = "",
        tracking: Mapping[str, float] | None = None,
        *,
        link: Mapping | None = None,
        streamer: Mapping | None = None,
        flight: Mapping | None = None,
    ) -> dict:
        """Stop accepting records, drain the queue, finish flight.mcap and flight.rrd, write
        summary.json and return its content. Idempotent: later calls return the first summary.
        ``tracking``: the caller's tracking figures (e.g. E, U, g, RMS errors), stored as given;
        ``link`` / ``streamer``: the link's and the streamer's counters (messages received and sent
        per type...), stored as given under those keys, beside the recorder's own counts;
        ``flight``: further keys of the flight's own account (e.g. its estimator resets), merged in.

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
                return self._close(exit_status, reason, tracking, link, streamer, flight)
            finally:
                self._closing = False

    def _close(self, exit_status: int, reason: str, tracking, link=None, streamer=None, flight=None) -> dict:
        if self._started and self._accepting:
            self._put(
                (
                    _EVENT,
                    float(self.clock()),
                    "info",
                    "info",
                    f"recording closed: exit status {exit_status}" + (f" ({reason})" if reason else ""),
                    "recorder",
                    None,
                    None,
                )
            )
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
        except Exception:
            pass
        summary = self._make_summary(exit_status, reason, tracking, writer_hung)
        summary["link"] = jsonio.jsonable(dict(link)) if link is not None else None
        summary["streamer"] = jsonio.jsonable(dict(streamer)) if streamer is not None else None
        for k, v in (flight or {}).items():
            summary.setdefault(k, jsonio.jsonable(v))
        log_folder.write_json_atomic(self.folder.summary_json, summary)
        self._summary = summary
        return summary

    @property
    def closed(self) -> bool:
        return self._closed

    def stats(self) -> dict:
        """Cheap counters for a status line: queued, dropped, records handled, writer errors."""
        return {
            "queued": len(self._q),
            "dropped": self._dropped,
            "writer_errors": self._writer_errors,
            "records": dict(zip(_KIND_NAMES, self._records)),
        }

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

    def record_mavlink_raw(self, datagram: bytes, t_rx: float) -> None:
        """A received message as the bytes of its datagram (``Link.record_raw``: one MAVLink
        packet, checksum verified): decoded on the writer thread, then recorded as
        ``record_mavlink_in`` records it."""
        self._put((_MAV_IN, t_rx, datagram))

    def record_mavlink_out(self, msg, t_tx: float) -> None:
        """A sent pymavlink message (commands, parameter sets...; the 100 Hz setpoints go through
        ``record_setpoint``) and its send time."""
        self._put((_MAV_OUT, t_tx, msg))

    def record_odometry(self, t_rx: float, t_vehicle: float | None, p, v, yaw: float, q_wxyz=None, w_body=None) -> None:
        """Vehicle odometry already in ENU: p, v (3,), yaw psi [rad], optional attitude
        ``q_wxyz`` (ENU-from-FLU, w first, as groundstation.wire returns it; default: level at yaw)
        and body rates ``w_body`` (FLU). t_vehicle: the message's time_usec in seconds (or None)."""
        self._put((_ODOM, t_rx, t_vehicle, p, v, yaw, q_wxyz, w_body))

    def record_setpoint(
        self,
        t_tx: float,
        t_plan: float,
        r,
        ned: Mapping[str, float] | None = None,
        seq: int = 0,
        lateness: float | None = None,
        type_mask: int | None = None,
    ) -> None:
        """One sent setpoint: r the 14-value ENU reference r_t (planner.reference order), t_plan the
        plan time it was evaluated at, ``ned`` the fields put on the wire (the dict of
        ``wire.setpoint_enu_to_ned``), seq the streamer's sequence number, lateness = send time minus
        its deadline [s]."""
        self._put((_SETPOINT, t_tx, t_plan, r, ned, seq, lateness, type_mask))

    def record_plan(
        self,
        t: float,
        times,
        refs,
        *,
        kind: str = "plan",
        name: str = "plan",
        method: str = "",
        waypoints=None,
        diagnostics=None,
    ) -> None:
        """A plan (kind 'plan') or one replanned window (kind 'window'): ``times`` (K,) plan times and
        ``refs`` (K, 14) references sampled from it (e.g. ``plan.sample(0.05)``), the waypoints (an
        object with t (W,), p (W, 3), yaw (W,), e.g. planner.polynomials.Waypoints), the method name
        and its diagnostics (dataclass or mapping)."""
        if kind not in ("plan", "window"):
            raise ValueError(f"record_plan kind must be 'plan' or 'window', not {kind!r}")
        self._put((_PLAN, t, kind, name, method, times, refs, waypoints, diagnostics))

    def record_event(
        self,
        kind: str,
        message: str,
        *,
        level: str = "info",
        source: str = "",
        data: Mapping | None = None,
        t: float | None = None,
        t_vehicle: float | None = None,
    ) -> None:
        """An event: kind one of EVENT_KINDS;
        level debug | info | warning | error | fatal; t defaults to clock() now. STATUSTEXT,
        COMMAND_ACK and vehicle mode/arming changes (HEARTBEAT) are derived from
        ``record_mavlink_in`` automatically: do not record them twice."""
        if level not in LEVELS:
            raise ValueError(f"event level must be one of {', '.join(LEVELS)}, not {level!r}")
        self._put((_EVENT, self.clock() if t is None else t, kind, level, str(message), source, data, t_vehicle))

    # ------------------------------------------------------------------------------------------
    # Writer thread
    # ------------------------------------------------------------------------------------------
    def _note_error(self, exc: BaseException) -> None:
        self._writer_errors += 1
        if self._first_error is None:
            self._first_error = f"{type(exc).__name__}: {exc}"
            _log.error(
                "flight recorder: %s (further errors are counted in summary.json)", self._first_error, exc_info=exc
            )

    def _run(self) -> None:
        """Drain every drain_period_s into MCAP (+ Rerun columns); every flush_period_s flush the
        MCAP; every rerun_batch_s send the gathered Rerun columns to the file (one chunk per
        entity: fewer, larger chunks keep the .rrd small) and flush it. While live, the viewer
        gets its own smaller batches every live_batch_s (the file's are unchanged)."""
        cpu0 = time.thread_time()
        period = self.config.drain_period_s
        last_flush = last_rrd = last_live = time.monotonic()
        cols = handlers.Columns()  # drained since the last send (to the viewer, if live)
        file_cols = handlers.Columns()  # live: sent to the viewer, not yet to the file
        while True:
            stopping = self._stop.wait(period)
            try:
                self._drain(cols)
                now = time.monotonic()
                if stopping or now - last_flush >= self.config.flush_period_s:
                    last_flush = now
                    if self._mcap is not None:
                        self._mcap.flush()
                if self.live is not None and (stopping or now - last_live >= self.config.live_batch_s):
                    last_live = now
                    batch, cols = cols, handlers.Columns()
                    self._send_to_live(batch)
                    file_cols.extend(batch)
                    self._check_live()
                if stopping or now - last_rrd >= self.config.rerun_batch_s:
                    last_rrd = now
                    if self.live is None:
                        batch, cols = cols, handlers.Columns()  # (without Rerun the columns are dropped)
                    else:
                        batch, file_cols = file_cols, handlers.Columns()
                    self._send_to_file(batch)
            except Exception as exc:
                self._note_error(exc)
            if stopping:
                break
        # A record_* racing close() may have been enqueued after the last drain.
        try:
            self._drain(cols)
            if self.live is not None:
                self._send_to_live(cols)
            self._send_to_file(cols, flush=False)
        except Exception as exc:
            self._note_error(exc)
        try:
            if self._mcap is not None:
                self._mcap.close()
        except Exception as exc:
            self._note_error(exc)
        try:
            if self._rrd is not None:
                self._rrd.close()
        except Exception as exc:
            self._note_error(exc)
        self._writer_cpu = time.thread_time() - cpu0

    def _send_to_file(self, batch: handlers.Columns, flush: bool = True) -> None:
        """One batch to the MCAP trail and flight.rrd (to the file alone: the viewer has it)."""
        handlers.write_trail(self._mcap, self._state, batch, self._time)
        if self._rrd is None:
            return
        with self._rrd.only("file"):
            self._flown_last = batch.send(self._rrd, self._flown_last)
        if flush:
            self._rrd.flush()

    def _send_to_live(self, batch: handlers.Columns) -> None:
        """One batch to the viewer alone (the file gets it in its own, larger batch)."""
        with self._rrd.only("live"):
            self._flown_live = batch.send(self._rrd, self._flown_live)

    def _check_live(self) -> None:
        """Say once, in the event log, that the live view went away (the file goes on)."""
        live = self.live
        if live is None or self._live_lost_said:
            return
        why = live.lost()
        if why is not None:
            self._live_lost_said = True
            self.record_event("info", f"live view lost: {why}; flight.rrd goes on", level="warning", source="recorder")

    def _drain(self, cols: handlers.Columns) -> None:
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

    def _process(self, items: list, cols: handlers.Columns) -> None:
        target = handlers.Target(time=self._time, mcap=self._mcap, state=self._state, cols=cols)
        table = handlers.HANDLERS
        for k, item in enumerate(items):
            try:
                table[item[0]](target, *item[1:])
                self._records[item[0]] += 1
            except Exception as exc:
                self._note_error(exc)
            if k % _YIELD_EVERY == _YIELD_EVERY - 1:
                # Hand the GIL to the event loop now rather than after the 5 ms switch interval:
                # keeps the streamer's wake-ups punctual while a batch is being encoded.
                time.sleep(0)

    # ------------------------------------------------------------------------------------------
    def _make_summary(self, exit_status: int, reason: str, tracking, writer_hung: bool) -> dict:
        f = self.folder
        recorded = self._state.tracking.summary()
        files = {
            name: (p.stat().st_size if p.exists() else None)
            for name, p in (("flight.mcap", f.mcap), ("flight.rrd", f.rrd))
        }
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
            "tracking": jsonio.jsonable(dict(tracking)) if tracking is not None else None,
            "files_bytes": files,
            "live": self.live.summary() if self.live is not None else None,
        }
