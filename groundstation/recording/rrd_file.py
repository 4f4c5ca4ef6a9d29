"""The flight's Rerun recording (flight.rrd, rerun-sdk 0.41): entity layout, default blueprint, sink.

Headless: ``rr.RecordingStream(...).save(path, default_blueprint=...)``; with a live view
(``groundstation.recording.live_view``) the same columns also go to a second stream with the same
recording id, whose sink is a viewer. Everything after
the static set-up is logged in columns (``send_columns``) by the recorder's writer thread, one call per
entity per batch; row-by-row ``rr.log`` is kept off the flight (bench/recorder_micro.py measures both).

Timelines (both durations): ``flight_time`` = ground-station monotonic time since the flight start
(every entity), ``vehicle_time`` = vehicle time since boot (entities whose record carries it).

Entities (world frame ENU, z up; series in SI units, yaw in rad, timing in ms):

    /world                      ViewCoordinates RIGHT_HAND_Z_UP (static)
    /world/plan/reference       LineStrips3D: the whole planned reference (one row per plan)
    /world/plan/windows         LineStrips3D: each replanned window (one row per window)
    /world/flown                LineStrips3D: the flown path, one strip per writer batch
    /world/vehicle              Transform3D (ENU-from-FLU pose) + TransformAxes3D (static)
    /series/{x,y,z,yaw}/reference, /series/{x,y,z,yaw}/odometry     Scalars
    /tracking/position          Scalars [e_x, e_y, e_z, |e|]  (e = p - p_ref)
    /tracking/yaw               Scalars [wrap(psi - psi_ref)]
    /timing                     Scalars [setpoint period, lateness] in ms
    /events                     TextLog

A killed writer leaves a footer-less .rrd: it reads as is (``rrd_rows``), and ``recover_rrd`` (``rerun rrd
merge``) rewrites it into one that ``rerun rrd verify`` accepts.

The 3D view shows everything from the start to the time cursor (a visible time range), so the flown
path and all windows accumulate while the vehicle's transform is the one at the cursor.
"""

from __future__ import annotations

import contextlib
import functools
import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from groundstation.exit_codes import ExitCode

FLIGHT_TIME = "flight_time"
VEHICLE_TIME = "vehicle_time"

ENT_WORLD = "/world"
ENT_PLAN = "/world/plan/reference"
ENT_WINDOWS = "/world/plan/windows"
ENT_FLOWN = "/world/flown"
ENT_VEHICLE = "/world/vehicle"
AXES = ("x", "y", "z", "yaw")
ENT_SERIES_REF = {a: f"/series/{a}/reference" for a in AXES}
ENT_SERIES_ODOM = {a: f"/series/{a}/odometry" for a in AXES}
ENT_TRACK_POS = "/tracking/position"
ENT_TRACK_YAW = "/tracking/yaw"
ENT_TIMING = "/timing"
ENT_EVENTS = "/events"

# TextLog levels Rerun knows; ours are debug | info | warning | error | fatal.
TEXT_LEVELS = {"debug": "DEBUG", "info": "INFO", "warning": "WARN", "error": "ERROR", "fatal": "CRITICAL"}

EYE_POSITION = (-3.5, -4.5, 3.5)  # ENU [m]
EYE_TARGET = (0.0, 0.0, 1.0)

_REF_COLOR = [30, 120, 255]
_ODOM_COLOR = [255, 120, 0]


class RrdFileError(Exception):
    """A flight .rrd is missing or unreadable (one-line message)."""

    exit_code = ExitCode.BAD_FILE


def preload():
    """Import rerun and build the default blueprint ahead of time (about 0.3-1.5 s on a loaded 2-core
    machine, mostly imports and Arrow set-up), so that opening the sink at the flight start is fast."""
    _warm_columns()
    return _cached_blueprint()


@functools.lru_cache(maxsize=1)
def _warm_columns() -> None:
    """Run every column type the writer sends once, into a throwaway in-memory recording: the first
    use of an archetype's converters costs up to seconds of imports and Arrow set-up on a loaded
    machine, and the writer thread would hold the GIL for all of it in the middle of a flight."""
    import tempfile

    import rerun as rr

    rec = rr.RecordingStream("groundstation-warmup")
    scratch = tempfile.NamedTemporaryFile(suffix=".rrd", delete=False)
    scratch.close()
    rec.save(scratch.name)
    t = np.array([0.0, 0.01])
    idx = [rr.TimeColumn(FLIGHT_TIME, duration=t), rr.TimeColumn(VEHICLE_TIME, duration=t)]
    rec.send_columns("/s", indexes=idx, columns=rr.Scalars.columns(scalars=np.zeros((2, 4))))
    rec.send_columns("/s1", indexes=idx, columns=rr.Scalars.columns(scalars=np.zeros(2)))
    rec.send_columns(
        "/tf",
        indexes=idx,
        columns=rr.Transform3D.columns(translation=np.zeros((2, 3)), quaternion=np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))),
    )
    rec.send_columns(
        "/l",
        indexes=idx,
        columns=rr.LineStrips3D.columns(
            strips=[np.zeros((2, 3)), np.zeros((3, 3))], colors=[[1, 2, 3]] * 2, radii=[0.1] * 2
        ),
    )
    rec.send_columns("/x", indexes=idx, columns=rr.TextLog.columns(text=["a", "b"], level=["INFO", "WARN"]))
    rec.flush(timeout_sec=5.0)
    rec.disconnect()
    os.unlink(scratch.name)


@functools.lru_cache(maxsize=1)
def _cached_blueprint():
    return default_blueprint()


def default_blueprint():
    """What an operator reads at a glance: the 3D scene on the left; reference vs odometry for x, y, z
    and yaw in the middle; tracking error, setpoint timing and the event log on the right."""
    import rerun.blueprint as rrb

    since_start = rrb.VisibleTimeRange(
        FLIGHT_TIME, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
    )
    series = [
        rrb.TimeSeriesView(
            origin=f"/series/{a}", name=f"{a}: reference vs odometry " + ("[rad]" if a == "yaw" else "[m]")
        )
        for a in AXES
    ]
    # The camera behind and above the take-off point (the mission frame's origin), looking at the
    # middle of a few-metre mission: the viewer's own fit sat inside the take-off column.
    eye = rrb.EyeControls3D(position=EYE_POSITION, look_target=EYE_TARGET, eye_up=(0.0, 0.0, 1.0))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=ENT_WORLD, name="flight (ENU)", time_ranges=since_start, eye_controls=eye),
            rrb.Vertical(*series),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/tracking", name="tracking error [m, rad]"),
                rrb.TimeSeriesView(origin=ENT_TIMING, name="setpoint timing [ms]"),
                rrb.TextLogView(origin=ENT_EVENTS, name="events"),
            ),
            column_shares=[2.0, 1.3, 1.3],
        ),
        collapse_panels=True,
    )


class RrdSink:
    """One open flight.rrd. Only the recorder's writer thread sends to it (after ``__init__``)."""

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        application_id: str = "groundstation",
        recording_name: str | None = None,
        start_time_ns: int | None = None,
        flush_tick_s: float = 0.05,
        live=None,
    ):
        """``live``: a ``live_view.LiveTarget`` (the mission's LiveViewConfig) or None: the same recording also goes to a viewer
        (``live_view.LiveView``, opened here, so a viewer that cannot be had fails the start)."""
        import uuid

        import rerun as rr

        from groundstation.recording import live_view

        self._rr = rr
        self.path = Path(path)
        recording_id = str(uuid.uuid4())
        # A short batcher tick: rows logged with rr.log (only the static set-up here) reach the file
        # within 50 ms; send_columns chunks bypass the batcher and the writer calls flush() itself.
        self._rec = rr.RecordingStream(
            application_id, recording_id=recording_id, batcher_config=rr.ChunkBatcherConfig(flush_tick=flush_tick_s)
        )
        try:
            self._rec.save(str(self.path), default_blueprint=_cached_blueprint())
        except Exception as exc:
            raise RrdFileError(f"cannot create {self.path}: {exc}") from None
        self.live: live_view.LiveView | None = None
        if live is not None:
            try:
                self.live = live_view.LiveView.open(
                    live,
                    application_id=application_id,
                    recording_id=recording_id,
                    blueprint=_cached_blueprint(),
                    folder=self.path.parent,
                    rerun_executable=rerun_cli(),
                )
            except BaseException:
                self._rec.disconnect()
                raise
        self._streams = [self._rec] if self.live is None else [self._rec, self.live.stream]
        for rec in self._streams:
            if recording_name:
                rec.send_recording_name(recording_name)
            if start_time_ns is not None:
                rec.send_recording_start_time_nanos(int(start_time_ns))
        self.rows: dict[str, int] = {}  # rows sent to the file, per entity
        self._route = (True, True)  # (file, live): both, unless within ``only``
        self._closed = False
        self._log_static()

    def _log_static(self) -> None:
        """Static set-up; also the warm-up (the first log of a process costs 250-300 ms elsewhere)."""
        for rec in self._streams:
            self._log_static_to(rec)
        self._rec.flush()

    def _log_static_to(self, rec) -> None:
        rr = self._rr
        rec.log(ENT_WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(ENT_VEHICLE, rr.TransformAxes3D(0.3), static=True)
        for a in AXES:
            rec.log(
                ENT_SERIES_REF[a], rr.SeriesLines(colors=[_REF_COLOR], names=["reference"], widths=[1.5]), static=True
            )
            rec.log(
                ENT_SERIES_ODOM[a], rr.SeriesLines(colors=[_ODOM_COLOR], names=["odometry"], widths=[1.5]), static=True
            )
        rec.log(
            ENT_TRACK_POS,
            rr.SeriesLines(
                colors=[[220, 50, 50], [50, 170, 50], [50, 80, 220], [0, 0, 0]], names=["e_x", "e_y", "e_z", "|e|"]
            ),
            static=True,
        )
        rec.log(ENT_TRACK_YAW, rr.SeriesLines(colors=[[160, 60, 200]], names=["yaw error"]), static=True)
        rec.log(
            ENT_TIMING, rr.SeriesLines(colors=[[90, 90, 90], [230, 40, 40]], names=["period", "lateness"]), static=True
        )

    # -- columns --------------------------------------------------------------------------------
    def _indexes(self, t: np.ndarray, t_vehicle: np.ndarray | None):
        rr = self._rr
        idx = [rr.TimeColumn(FLIGHT_TIME, duration=t)]
        if t_vehicle is not None:
            idx.append(rr.TimeColumn(VEHICLE_TIME, duration=t_vehicle))
        return idx

    @contextlib.contextmanager
    def only(self, stream: str):
        """Within the block, sends go to ``"file"`` or to ``"live"`` alone: while live, the recorder
        sends the viewer small batches (it lags by one) and the file large ones (fewer chunks,
        each with its own Arrow schema: the file stays as small as without the viewer)."""
        if stream not in ("file", "live"):
            raise ValueError(f"stream must be 'file' or 'live', got {stream!r}")
        saved = self._route
        self._route = (stream == "file", stream == "live")
        try:
            yield self
        finally:
            self._route = saved

    def _send(self, entity: str, t, t_vehicle, columns) -> None:
        indexes = self._indexes(t, t_vehicle)
        to_file, to_live = self._route
        if to_file:
            self._rec.send_columns(entity, indexes=indexes, columns=columns)
            self.rows[entity] = self.rows.get(entity, 0) + len(t)
        live = self.live
        if to_live and live is not None and live.first_error is None:
            # The same Arrow columns, converted once; the live stream's trouble never reaches the file.
            try:
                live.stream.send_columns(entity, indexes=indexes, columns=columns)
            except Exception as exc:
                live.note_error(exc)
        # Each send holds the GIL for ~0.1-0.3 ms (Arrow conversion); release it between entities so
        # the event loop thread waits at most that long, not a whole 5 ms switch interval.
        time.sleep(0)

    def send_scalars(self, entity: str, t: np.ndarray, values: np.ndarray, t_vehicle: np.ndarray | None = None) -> None:
        """values (n,) or (n, k): one row per time, k series in the entity. NaN is a gap."""
        self._send(entity, t, t_vehicle, self._rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))

    def send_transforms(
        self,
        entity: str,
        t: np.ndarray,
        translations: np.ndarray,
        quats_wxyz: np.ndarray,
        t_vehicle: np.ndarray | None = None,
    ) -> None:
        q = np.asarray(quats_wxyz, dtype=float)
        xyzw = np.concatenate([q[:, 1:4], q[:, :1]], axis=1)  # project wxyz -> Rerun xyzw
        self._send(
            entity,
            t,
            t_vehicle,
            self._rr.Transform3D.columns(translation=np.asarray(translations, dtype=float), quaternion=xyzw),
        )

    def send_strips(
        self,
        entity: str,
        t: np.ndarray,
        strips: Sequence[np.ndarray],
        color=None,
        radius: float | None = None,
        t_vehicle: np.ndarray | None = None,
    ) -> None:
        """One line strip (m, 3) per row."""
        n = len(strips)
        kw = {}
        if color is not None:
            kw["colors"] = [color] * n
        if radius is not None:
            kw["radii"] = [radius] * n
        self._send(entity, t, t_vehicle, self._rr.LineStrips3D.columns(strips=list(strips), **kw))

    def send_text(
        self,
        entity: str,
        t: np.ndarray,
        texts: Sequence[str],
        levels: Sequence[str],
        t_vehicle: np.ndarray | None = None,
    ) -> None:
        self._send(
            entity, t, t_vehicle, self._rr.TextLog.columns(text=list(texts), level=[TEXT_LEVELS[lv] for lv in levels])
        )

    def flush(self) -> None:
        """Push everything sent so far to the file (bounded wait: never hang a shutdown)."""
        self._rec.flush(timeout_sec=2.0)

    def close(self) -> None:
        """Flush and finish the file (footer), then the live view (bounded waits). Idempotent."""
        if not self._closed:
            self._closed = True
            try:
                self._rec.flush(timeout_sec=5.0)
                self._rec.disconnect()
            finally:
                if self.live is not None:
                    self.live.close()


# ---------------------------------------------------------------------------------------------
# Reading back (tests, analysis)
# ---------------------------------------------------------------------------------------------


def rrd_rows(path: str | os.PathLike) -> dict[str, int]:
    """Rows per entity path of the first recording in an .rrd (static rows included), read with
    ``rr.chunk.RrdReader``; works on a file without its footer (a killed writer)."""
    import rerun.chunk as rrc

    path = Path(path)
    if not path.is_file():
        raise RrdFileError(f"{path}: no such file")
    try:
        rows: dict[str, int] = {}
        for chunk in rrc.RrdReader(str(path)).stream().to_chunks():
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        return rows
    except Exception as exc:
        raise RrdFileError(f"{path}: unreadable .rrd ({type(exc).__name__}: {exc})") from None


def rrd_timeline_rows(path: str | os.PathLike, timeline: str = FLIGHT_TIME) -> dict[str, int]:
    """Rows per entity that carry ``timeline`` (i.e. non-static rows on it)."""
    import rerun.chunk as rrc

    rows: dict[str, int] = {}
    for chunk in rrc.RrdReader(str(path)).stream().to_chunks():
        if timeline in chunk.timeline_names:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def rrd_column(path: str | os.PathLike, entity: str, component: str = "Scalars:scalars", timeline: str = FLIGHT_TIME):
    """(times [s], values list) of one component of an entity (e.g. ``Scalars:scalars``,
    ``LineStrips3D:strips``, ``Transform3D:translation``, ``TextLog:text``), sorted by ``timeline``."""
    import rerun.chunk as rrc

    times, values = [], []
    for chunk in rrc.RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path != entity or timeline not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if component not in names:
            continue
        tcol = batch.column(names.index(timeline)).cast("int64").to_numpy()
        times.extend((tcol * 1e-9).tolist())
        values.extend(batch.column(names.index(component)).to_pylist())
    order = np.argsort(times, kind="stable")
    return np.asarray(times)[order], [values[i] for i in order]


def rerun_cli() -> str:
    """The Rerun executable of this environment: the binary rerun-sdk ships (``rerun_cli/rerun``),
    not the ``.venv/bin/rerun`` entry point, which runs it as a child: a signal to the entry point
    would not reach the viewer (a terminated viewer kept running). Else ``rerun`` on PATH."""
    import importlib.util
    import shutil

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).with_name("rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    found = shutil.which("rerun")
    if found is None:
        raise RrdFileError("the rerun CLI is not installed (pip package rerun-sdk)")
    return found


def recover_rrd(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Rewrite a footer-less .rrd (its writer was killed) as a complete one with ``rerun rrd merge``;
    the result passes ``rerun rrd verify``. The footer-less file itself already reads (rrd_rows)."""
    import subprocess

    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise RrdFileError(f"{src}: no such file")
    if dst.exists() and dst.resolve() == src.resolve():
        raise RrdFileError(f"{dst}: recovery must write a new file, not the source")
    out = subprocess.run(
        [rerun_cli(), "rrd", "merge", str(src), "-o", str(dst)], capture_output=True, text=True, timeout=300
    )
    if out.returncode != 0 or not dst.is_file():
        last = (out.stderr.strip().splitlines() or ["no output"])[-1]
        raise RrdFileError(f"{src}: rerun rrd merge failed ({last})")
    return dst
