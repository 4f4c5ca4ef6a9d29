"""The flight's MCAP file: topics, titled JSON schemas, the writer sink, a reader and recovery.

Writing goes through foxglove-sdk 0.30 (``foxglove.open_mcap`` on a private ``foxglove.Context``):
the well-known Foxglove schemas (PoseInFrame, FrameTransform, PosesInFrame, Log) are written as
protobuf by the SDK's typed channels, our own records as JSON channels with titled JSON schemas.
Measured on this machine against plain ``mcap.writer.Writer`` with the same schemas (the SDK's
``encode()`` for the protobuf messages), one flight-minute of 340 msg/s telemetry + 100 Hz
setpoints + 30 Hz poses: 0.22-0.24 s CPU with the SDK vs 0.27-0.29 s with plain mcap, file size
within 3 %; neither changed a 100 Hz asyncio loop's lateness measurably. The SDK is cheaper, knows the
well-known schemas itself and closes its file on an uncaught exception; it is therefore the writer.
Reading and recovery use the ``mcap`` package (plus ``mcap-protobuf-support`` for protobuf).

Foxglove JSON-schema rules followed: every schema has a ``title``; every object has ``properties``;
one type string per field (a missing value is ``null``, never a union type); ``integer`` only for
values that fit an unsigned 32-bit integer (signed and 64-bit MAVLink integers are ``number``);
no NaN or infinity is ever written (``allow_nan=False``; non-finite floats become ``null``).

Crash safety: small chunks (64 KiB) and ``flush()`` about every 0.5 s (done by the recorder), so a
SIGKILL loses at most the last flush period; ``recover_mcap`` rewrites such a truncated file.

Time: every message's ``log_time`` (= ``publish_time``) is ``epoch_ns_at_start + (t - t0)`` where t is
the ground station's monotonic time; the JSON body carries ``t`` (s since the flight start on that
clock) and ``t_vehicle`` (s since vehicle boot, or null).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import orjson

from groundstation.exit_codes import ExitCode
from groundstation.storage import jsonio

# ---------------------------------------------------------------------------------------------
# Topics
# ---------------------------------------------------------------------------------------------

TOPIC_MAVLINK_IN = "/mavlink/in/"  # + message type, e.g. /mavlink/in/ATTITUDE
TOPIC_MAVLINK_OUT = "/mavlink/out/"  # + message type, e.g. /mavlink/out/COMMAND_LONG
TOPIC_ODOMETRY = "/vehicle/odometry"  # JSON "Odometry" (ENU)
TOPIC_POSE = "/vehicle/pose"  # foxglove.PoseInFrame (frame "world", ENU)
TOPIC_TF = "/tf"  # foxglove.FrameTransform world -> base_link
TOPIC_SETPOINT = "/setpoint"  # JSON "Setpoint"
TOPIC_TRACKING = "/tracking/error"  # JSON "TrackingError"
TOPIC_PLAN = "/plan"  # JSON "Plan" (waypoints, method, diagnostics)
TOPIC_PLAN_PATH = "/plan/path"  # foxglove.PosesInFrame: the whole planned reference
TOPIC_PLAN_WINDOW = "/plan/window"  # foxglove.PosesInFrame: each replanned window
TOPIC_TRAIL = "/vehicle/trail"  # foxglove.PosesInFrame: the flown path of the last 30 s
TOPIC_EVENTS = "/events"  # JSON "Event"
TOPIC_LOG = "/log"  # foxglove.Log (the same events, for Foxglove's Log panel)

WORLD_FRAME = "world"
BODY_FRAME = "base_link"
METADATA_NAME = "flight"
PROFILE = "groundstation"

# foxglove.LogLevel values (Log schema): 1 debug, 2 info, 3 warning, 4 error, 5 fatal.
LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


class McapFileError(Exception):
    """A flight MCAP file is missing, not an MCAP file, or unreadable (one-line message)."""

    exit_code = ExitCode.BAD_FILE


# ---------------------------------------------------------------------------------------------
# JSON schemas (all titled; Foxglove rules above)
# ---------------------------------------------------------------------------------------------

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}


def _vec3(description: str) -> dict:
    return {"type": "object", "description": description, "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}


_TIMES = {
    "t": {"type": "number", "description": "ground-station monotonic time since flight start [s]"},
    "t_vehicle": {"type": "number", "description": "vehicle time since boot [s] (null if none)"},
}

SETPOINT_SCHEMA = {
    "title": "Setpoint",
    "description": "One 14-value ENU setpoint r_t as sent, and the NED fields put on the wire",
    "type": "object",
    "properties": {
        **_TIMES,
        "t_plan": {"type": "number", "description": "plan time the setpoint was evaluated at [s]"},
        "seq": {"type": "integer", "description": "streamer sequence number"},
        "lateness": {"type": "number", "description": "send time minus its deadline [s]"},
        "p": _vec3("reference position, ENU [m]"),
        "v": _vec3("reference velocity, ENU [m/s]"),
        "a": _vec3("reference acceleration, ENU [m/s^2]"),
        "j": _vec3("reference jerk, ENU [m/s^3]"),
        "yaw": {"type": "number", "description": "reference yaw psi, ENU [rad]"},
        "yaw_rate": {"type": "number", "description": "reference yaw rate, ENU [rad/s]"},
        "ned": {
            "type": "object",
            "description": "SET_POSITION_TARGET_LOCAL_NED fields as sent (+ jerk of the private message)",
            "properties": {
                k: _NUM
                for k in ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "jx", "jy", "jz", "yaw", "yaw_rate")
            }
            | {"type_mask": _INT},
        },
    },
}
NED_KEYS = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "jx", "jy", "jz", "yaw", "yaw_rate")

ODOMETRY_SCHEMA = {
    "title": "Odometry",
    "description": "Vehicle odometry in the project's frames: world ENU, body FLU",
    "type": "object",
    "properties": {
        **_TIMES,
        "p": _vec3("position, ENU [m]"),
        "v": _vec3("velocity, ENU [m/s]"),
        "yaw": {"type": "number", "description": "yaw psi, ENU [rad]"},
        "q": {
            "type": "object",
            "description": "attitude, ENU-from-FLU unit quaternion",
            "properties": {"w": _NUM, "x": _NUM, "y": _NUM, "z": _NUM},
        },
        "w_body": _vec3("body rates, FLU [rad/s]"),
    },
}

TRACKING_SCHEMA = {
    "title": "TrackingError",
    "description": "Flown minus reference: e = p - p_ref (ENU), |e|, wrap(psi - psi_ref), at each odometry"
    " sample against the latest setpoint sent before it",
    "type": "object",
    "properties": {
        **_TIMES,
        "e": _vec3("position error p - p_ref, ENU [m]"),
        "norm": {"type": "number", "description": "|p - p_ref| [m]"},
        "yaw_error": {"type": "number", "description": "wrap(psi - psi_ref) [rad]"},
        "setpoint_seq": {"type": "integer", "description": "sequence number of that setpoint"},
        "setpoint_age": {"type": "number", "description": "odometry time minus setpoint send time [s]"},
    },
}

PLAN_SCHEMA = {
    "title": "Plan",
    "description": "A plan or a replanned window: waypoints, method and diagnostics",
    "type": "object",
    "properties": {
        **_TIMES,
        "kind": {"type": "string", "description": "plan | window"},
        "name": {"type": "string", "description": "segment name, e.g. mission[3]"},
        "method": _STR,
        "t0": {"type": "number", "description": "plan time of the first sample [s]"},
        "t1": {"type": "number", "description": "plan time of the last sample [s]"},
        "n_samples": _INT,
        "waypoints": {
            "type": "array",
            "items": {"type": "object", "properties": {"t": _NUM, "x": _NUM, "y": _NUM, "z": _NUM, "yaw": _NUM}},
        },
        "diagnostics": {"type": "object", "description": "the method's diagnostics", "properties": {}},
    },
}

EVENT_SCHEMA = {
    "title": "Event",
    "description": "Mode changes, COMMAND_ACKs, STATUSTEXT, operator actions, state transitions, faults",
    "type": "object",
    "properties": {
        **_TIMES,
        "kind": {
            "type": "string",
            "description": "mode | command_ack | statustext | operator | transition | fault | info",
        },
        "level": {"type": "string", "description": "debug | info | warning | error | fatal"},
        "source": _STR,
        "message": _STR,
        "data": {"type": "object", "description": "kind-specific details", "properties": {}},
    },
}

_UINT32_TYPES = {"uint8_t", "uint16_t", "uint32_t", "uint8_t_mavlink_version"}


def mavlink_schema(msg_type: str, fields: Mapping, fieldtypes: Mapping[str, str] | None = None) -> dict:
    """A titled JSON schema for one MAVLink message type's record.

    ``fields`` is one decoded message as a dict (``to_dict()`` without ``mavpackettype``), used for
    the shapes (lists become arrays, str becomes string); ``fieldtypes`` maps field names to MAVLink C
    types when known (uint8/16/32 -> integer; float, double, signed and 64-bit integers -> number,
    because Foxglove reads ``integer`` as unsigned 32-bit).
    """
    fieldtypes = fieldtypes or {}

    def one(value, ctype: str | None) -> dict:
        if isinstance(value, str):
            return {"type": "string"}
        if isinstance(value, (list, tuple)):
            item = value[0] if value else 0
            return {"type": "array", "items": one(item, ctype)}
        if isinstance(value, bool):
            return {"type": "boolean"}
        if ctype is not None:
            return {"type": "integer"} if ctype in _UINT32_TYPES else {"type": "number"}
        if isinstance(value, int) and 0 <= value < 2**32:
            return {"type": "integer"}
        return {"type": "number"}

    props = {name: one(value, fieldtypes.get(name)) for name, value in fields.items()}
    return {
        "title": f"MAVLink.{msg_type}",
        "description": f"MAVLink {msg_type} as received/sent (PX4 frames: NED/FRD), with both times",
        "type": "object",
        "properties": {
            **_TIMES,
            "sysid": _INT,
            "compid": _INT,
            "msg": {"type": "object", "properties": props},
        },
    }


# ---------------------------------------------------------------------------------------------
# JSON payloads without NaN
# ---------------------------------------------------------------------------------------------


def json_payload(obj) -> bytes:
    """Compact JSON bytes with non-finite floats as null (PX4 sends NaN for unused fields), numpy
    arrays and scalars as lists and numbers (a float32 as the shortest decimal that reads back as
    it: lossless). orjson does all of it in one call; an object it cannot encode (a non-str key, an
    integer beyond 64 bits, an unknown type) goes through ``jsonio.dumps``, which makes it plain."""
    try:
        return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)
    except TypeError:  # orjson.JSONEncodeError is one
        return jsonio.dumps(obj, separators=(",", ":")).encode()


# ---------------------------------------------------------------------------------------------
# Writer sink (foxglove-sdk)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class McapSinkConfig:
    """chunk_size: target uncompressed chunk size [bytes] (small: a crash loses less and closing a
    chunk stalls the writer ~1 ms instead of 14-25 ms for 1 MiB); compression: 'zstd', 'lz4' or None;
    compression_threads 0 keeps zstd on the writer thread (the machine has 2 cores)."""

    chunk_size: int = 64 * 1024
    compression: str | None = "zstd"
    compression_threads: int = 0


class McapSink:
    """One open flight.mcap. Not thread-safe: only the recorder's writer thread calls it."""

    def __init__(self, path: str | os.PathLike, config: McapSinkConfig = McapSinkConfig()):
        import foxglove
        from foxglove import channels as fch
        from foxglove import messages as fm
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self._fm = fm
        self._foxglove = foxglove
        compression = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, None: None}
        if config.compression not in compression:
            raise ValueError(f"MCAP compression must be zstd, lz4 or None, not {config.compression!r}")
        self._ctx = foxglove.Context()
        options = MCAPWriteOptions(
            compression=compression[config.compression],
            profile=PROFILE,
            chunk_size=config.chunk_size,
            compression_threads=config.compression_threads,
        )
        self.path = Path(path)
        try:
            self._writer = foxglove.open_mcap(
                str(self.path), allow_overwrite=False, context=self._ctx, writer_options=options
            )
        except Exception as exc:  # the SDK raises its own FoxgloveError subclasses
            raise McapFileError(f"cannot create {self.path}: {exc}") from None
        self._json: dict[str, object] = {}
        self._pose = fch.PoseInFrameChannel(TOPIC_POSE, context=self._ctx)
        self._tf = fch.FrameTransformChannel(TOPIC_TF, context=self._ctx)
        self._poses: dict[str, object] = {}
        self._log = fch.LogChannel(TOPIC_LOG, context=self._ctx)
        self._fch = fch
        self._levels = {
            "debug": fm.LogLevel.Debug,
            "info": fm.LogLevel.Info,
            "warning": fm.LogLevel.Warning,
            "error": fm.LogLevel.Error,
            "fatal": fm.LogLevel.Fatal,
        }
        self.counts: dict[str, int] = {}
        self._closed = False

    # -- channels -------------------------------------------------------------------------------
    def has_json_channel(self, topic: str) -> bool:
        return topic in self._json

    def add_json_channel(self, topic: str, schema: dict) -> None:
        if "title" not in schema:
            raise ValueError(f"JSON schema for {topic} needs a title")
        self._json[topic] = self._foxglove.Channel(topic, schema=schema, message_encoding="json", context=self._ctx)

    def _count(self, topic: str) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1

    # -- messages -------------------------------------------------------------------------------
    def write_json(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        """``payload`` from ``json_payload``; the channel must exist (``add_json_channel``)."""
        self._json[topic].log(payload, log_time=log_time_ns)
        self._count(topic)

    def _stamp(self, ns: int):
        return self._fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)

    def write_pose(self, log_time_ns: int, p, q_wxyz) -> None:
        """Vehicle pose in the world frame (ENU, FLU body): PoseInFrame and FrameTransform."""
        fm = self._fm
        stamp = self._stamp(log_time_ns)
        pos = fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))
        rot = fm.Quaternion(x=float(q_wxyz[1]), y=float(q_wxyz[2]), z=float(q_wxyz[3]), w=float(q_wxyz[0]))
        self._pose.log(
            fm.PoseInFrame(timestamp=stamp, frame_id=WORLD_FRAME, pose=fm.Pose(position=pos, orientation=rot)),
            log_time=log_time_ns,
        )
        self._tf.log(
            fm.FrameTransform(
                timestamp=stamp, parent_frame_id=WORLD_FRAME, child_frame_id=BODY_FRAME, translation=pos, rotation=rot
            ),
            log_time=log_time_ns,
        )
        self._count(TOPIC_POSE)
        self._count(TOPIC_TF)

    def write_path(self, topic: str, log_time_ns: int, positions, yaws) -> None:
        """A planned path as PosesInFrame: positions (K, 3) ENU, yaw (K,) as rotations about z."""
        fm = self._fm
        if topic not in self._poses:
            self._poses[topic] = self._fch.PosesInFrameChannel(topic, context=self._ctx)
        poses = [
            fm.Pose(
                position=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * float(y)), w=math.cos(0.5 * float(y))),
            )
            for p, y in zip(positions, yaws)
        ]
        self._poses[topic].log(
            fm.PosesInFrame(timestamp=self._stamp(log_time_ns), frame_id=WORLD_FRAME, poses=poses), log_time=log_time_ns
        )
        self._count(topic)

    def write_log(self, log_time_ns: int, level: str, message: str, name: str) -> None:
        fm = self._fm
        self._log.log(
            fm.Log(timestamp=self._stamp(log_time_ns), level=self._levels[level], message=message, name=name),
            log_time=log_time_ns,
        )
        self._count(TOPIC_LOG)

    def write_metadata(self, name: str, values: Mapping[str, str]) -> None:
        self._writer.write_metadata(name, {str(k): str(v) for k, v in values.items()})

    def attach(self, name: str, media_type: str, data: bytes, time_ns: int) -> None:
        self._writer.attach(log_time=time_ns, create_time=time_ns, name=name, media_type=media_type, data=data)

    def flush(self) -> None:
        """Close the open chunk and flush the file: what is written survives a SIGKILL."""
        self._writer.flush()

    def close(self) -> None:
        """Write the summary section and footer. Idempotent."""
        if not self._closed:
            self._closed = True
            self._writer.close()


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass(frozen=True)
class McapMessage:
    """One decoded message: JSON channels give a dict, protobuf channels a protobuf message."""

    topic: str
    schema_name: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: object


def _json_decoder_factory():
    from mcap.decoder import DecoderFactory
    from mcap.well_known import MessageEncoding

    class JsonDecoderFactory(DecoderFactory):
        def decoder_for(self, message_encoding, schema):
            if message_encoding == MessageEncoding.JSON:
                return lambda data: json.loads(data)
            return None

    return JsonDecoderFactory()


def _check_mcap_file(path: Path) -> None:
    """One-line McapFileError for a missing path or a file that does not start with MCAP's magic."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except FileNotFoundError:
        raise McapFileError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise McapFileError(f"{path}: is a directory, not an MCAP file") from None
    except OSError as exc:
        raise McapFileError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if head != MCAP_MAGIC:
        raise McapFileError(f"{path}: not an MCAP file (bad magic bytes)")


def _has_footer(path: Path) -> bool:
    size = path.stat().st_size
    if size < 2 * len(MCAP_MAGIC) + 29:
        return False
    with open(path, "rb") as f:
        f.seek(-len(MCAP_MAGIC), os.SEEK_END)
        return f.read() == MCAP_MAGIC


def read_messages(path: str | os.PathLike, topics: Iterable[str] | None = None) -> Iterator[McapMessage]:
    """Decoded messages of a complete flight.mcap in log-time order (JSON -> dict, protobuf -> message).

    A missing, non-MCAP or truncated file raises McapFileError (a truncated one names recover_mcap).
    """
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

    path = Path(path)
    _check_mcap_file(path)
    if not _has_footer(path):
        raise McapFileError(f"{path}: truncated MCAP (no footer; the writer did not finish): run recover_mcap on it")
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[_json_decoder_factory(), ProtobufDecoderFactory()])
            for schema, channel, message, decoded in reader.iter_decoded_messages(
                topics=list(topics) if topics is not None else None
            ):
                yield McapMessage(
                    channel.topic,
                    schema.name if schema else "",
                    message.log_time,
                    message.publish_time,
                    message.sequence,
                    decoded,
                )
    except McapFileError:
        raise
    except Exception as exc:  # mcap raises several unrelated types on damaged files
        raise McapFileError(f"{path}: damaged MCAP ({type(exc).__name__}: {exc})") from None


def read_summary(path: str | os.PathLike):
    """(counts per topic, metadata dict name -> values) of a complete flight.mcap."""
    from mcap.reader import make_reader

    path = Path(path)
    _check_mcap_file(path)
    if not _has_footer(path):
        raise McapFileError(f"{path}: truncated MCAP (no footer): run recover_mcap on it")
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                raise McapFileError(f"{path}: MCAP without a summary section")
            counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            return counts, metadata
    except McapFileError:
        raise
    except Exception as exc:
        raise McapFileError(f"{path}: damaged MCAP ({type(exc).__name__}: {exc})") from None


# ---------------------------------------------------------------------------------------------
# Recovery of a truncated file
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecoveryReport:
    """What ``recover_mcap`` salvaged. ``truncated`` is False when the source was complete."""

    src: Path
    dst: Path
    messages: int
    channels: int
    schemas: int
    metadata: int
    attachments: int
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    truncated: bool
    error: str | None


def recover_mcap(src: str | os.PathLike, dst: str | os.PathLike) -> RecoveryReport:
    """Rewrite the readable part of a (possibly truncated) MCAP as a clean, indexed file.

    Reads ``StreamReader(f).records`` (records inside chunks included) until the first error, which
    on a file cut by SIGKILL is the partial last chunk, and writes every schema, channel, message,
    metadata and attachment seen before it with ``mcap.writer.Writer`` (zstd chunks). A missing file
    or one without MCAP's magic raises McapFileError; a file whose magic is right but holds nothing
    readable yields a report with ``messages == 0``.
    """
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    src, dst = Path(src), Path(dst)
    _check_mcap_file(src)
    if src.resolve() == dst.resolve():
        raise McapFileError(f"{dst}: recovery must write a new file, not the source")
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    n_msg = n_meta = n_att = 0
    first = last = None
    error = None
    completed = False
    try:
        out = open(dst, "wb")
    except OSError as exc:
        raise McapFileError(f"{dst}: cannot create ({exc.strerror or exc})") from None
    with out, open(src, "rb") as f:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="groundstation.recording.mcap_file.recover_mcap")
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    if record.id not in schema_map:
                        schema_map[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    if record.id not in channel_map:
                        channel_map[record.id] = writer.register_channel(
                            record.topic,
                            record.message_encoding,
                            schema_map.get(record.schema_id, 0),
                            dict(record.metadata),
                        )
                elif isinstance(record, Message):
                    cid = channel_map.get(record.channel_id)
                    if cid is None:  # a message before its channel: not written by a sane writer
                        continue
                    writer.add_message(cid, record.log_time, record.data, record.publish_time, record.sequence)
                    n_msg += 1
                    first = record.log_time if first is None else min(first, record.log_time)
                    last = record.log_time if last is None else max(last, record.log_time)
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                    n_meta += 1
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time, record.log_time, record.name, record.media_type, record.data
                    )
                    n_att += 1
            completed = True
        except Exception as exc:  # EndOfFile, struct errors, zstd errors, CRC errors on the cut chunk
            error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        writer.finish()
    return RecoveryReport(
        src=src,
        dst=dst,
        messages=n_msg,
        channels=len(channel_map),
        schemas=len(schema_map),
        metadata=n_meta,
        attachments=n_att,
        first_log_time_ns=first,
        last_log_time_ns=last,
        truncated=not (completed and _has_footer(src)),
        error=error,
    )
