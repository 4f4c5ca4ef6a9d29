"""Mission configuration: one YAML file -> one validated, frozen :class:`Mission`.

This is the only module that reads YAML (design.md, "Configuration"). A mission file is parsed
once, every value is checked, and the result is a tree of frozen dataclasses (no dicts). Any
problem raises :class:`ConfigError` with a one-line message ``<file>: <key path>: <reason>``,
e.g. ``flight_configs/x.yaml: trajectory.waypoints[2].t: times must increase (2.0 after 2.5)``.
Unknown keys, wrong types, missing required keys, duplicated keys and out-of-range values are
all refused; nothing is guessed.

Units are SI and appear in the key names (``takeoff_height_m``, ``rate_hz``, ``max_speed_xy_m_s``)
except in the short waypoint rows ``{t, x, y, z, yaw_deg}``, where t is in seconds and x, y, z
are metres (documented here and in the schema below). Angles in the file are degrees (keys end
in ``_deg``); the dataclasses keep the file's units and offer ``*_rad`` properties.

Frames (design.md, "Where a mission sits"): mission coordinates are ENU metres relative to the
mission origin lifted to the take-off height, i.e. the mission point (0, 0, 0) is
``takeoff_height_m`` above the origin's ground point. The origin is the take-off point (where
the vehicle stands when the mission starts) or an explicit point of PX4's local frame given in
ENU. The mission frame's x axis points along the reference heading (the vehicle's heading at the
start, ``heading: keep``, or an explicit ENU heading ``heading_deg``); mission yaws are relative
to it. Geofence altitudes are heights above the origin's ground point.

Schema (``*`` = required; defaults in the dataclasses below)::

    name*: str                           # [A-Za-z0-9_-]+, used in log folder names
    vehicle*:
      preset*: hummingbird | crazyflie | px4_sih | px4_sih_identified
      policy*: se3 | px4_cascade         # the onboard tracking policy the penalty is learned for
      overrides: {<QuadParams field>: number, ...}
    limits:                              # what the plan must respect (planner.feasibility)
      max_speed_xy_m_s, max_speed_up_m_s, max_speed_down_m_s, max_accel_m_s2,
      max_tilt_deg, max_body_rate_deg_s, max_yaw_rate_deg_s, max_yaw_accel_deg_s2 (optional),
      thrust_min_m_s2, thrust_max_m_s2   # mass-normalised collective thrust; default: vehicle's
    link*:
      url*: udp://HOST:PORT (bind locally) | udpout://HOST:PORT (send to) |
            serial:///dev/ttyUSB0?baud=57600
      target_sysid, target_compid, gcs_sysid, gcs_compid
      sim_link_dialect: auto | on | off  # the private jerk message (groundstation/dialect)
    penalty:
      checkpoint: path | shipped | null  # a path is relative to the mission file; shipped:
                                         # the planner's own for this policy and preset
      rho: number > 0
    trajectory*:
      planner: min_jerk | dynamics_aware # polynomial is refused: not continuous
      window_steps: 300                  # N
      dt_s: 0.01
      waypoints: [{t, x, y, z, yaw_deg}, ...]   # exactly one of waypoints / lissajous
      lissajous:
        amplitudes*: {x_m, y_m, z_m, yaw_deg}
        draw: fixed | uniform            # uniform: each window draws A ~ U[-|A|, |A|] from seed
        seed: int                        # required with draw: uniform
        period_s: 3.0                    # one period per replanning window
        waypoints_per_period: 5          # both ends included
        windows: 1
    frame*:
      origin: takeoff_point | {x_m, y_m, z_m}   # explicit: PX4 local frame, ENU, ground point
      takeoff_height_m*: number > 0
      heading: keep   |   heading_deg: number   # exactly one; default heading: keep
    geofence*:
      shape*: cylinder | box
      max_radius_m (cylinder) | x_min_m, x_max_m, y_min_m, y_max_m (box)   # about the origin
      min_altitude_m, max_altitude_m*    # above the origin's ground; min applies to the mission
                                         # windows only (take-off and landing start/end at 0)
    failsafe:                            # pinned on the vehicle before take-off
      offboard_loss_timeout_s: 1.0       # COM_OF_LOSS_T
      offboard_loss_action: land         # COM_OBL_RC_ACT: land | hold | return | terminate | disarm
      rc_loss_action: land               # NAV_RCL_ACT: hold | return | land | terminate | disarm
    stream:
      rate_hz: 100
      sender: process | thread           # who sends each setpoint at its deadline (see streamer)
    safety:
      heartbeat_timeout_s: 3.0
      odometry_max_age_s: 0.3
      reset_position_jump_m: 0.25        # an estimator reset moving the position more than this aborts
      abort_action: land | hold
      max_tracking_error_m: 1.5          # farther from the setpoint than this in the mission...
      tracking_error_hold_s: 0.5         # ...for this long aborts (thrust authority lost)
    logging:
      root: logs                         # relative to the current directory when relative
      rerun: true
      mcap: true
      live: off                          # the recording live to a viewer too: off | spawn | serve
                                         # | serve:PORT | rerun+http://HOST:PORT/proxy (needs rerun)
      live_bind: 127.0.0.1               # where spawn and serve listen; another address is printed
    timing:
      prestream_s: 1.5                   # >= 1.0: PX4 needs a stream before OFFBOARD
      hover_before_s: 2.0
      hover_after_s: 2.0
"""

from __future__ import annotations

import ipaddress
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import yaml

from groundstation.wire import SERIAL_BAUDS
from planner.params import PRESET_NAMES

__all__ = [
    "ConfigError",
    "VehicleConfig",
    "LimitsConfig",
    "LinkConfig",
    "PenaltyConfig",
    "Waypoint",
    "LissajousConfig",
    "TrajectoryConfig",
    "FrameConfig",
    "GeofenceConfig",
    "FailsafeConfig",
    "StreamConfig",
    "SafetyConfig",
    "LoggingConfig",
    "TimingConfig",
    "LinkBudget",
    "Mission",
    "load_mission",
    "parse_mission",
    "link_budget",
    "odometry_rate_needed_hz",
    "lissajous_windows",
    "flown_minimum_jerk",
    "PRESETS",
    "POLICIES",
    "PLANNERS",
    "COM_OBL_RC_ACT",
    "NAV_RCL_ACT",
]


class ConfigError(ValueError):
    """A mission file is invalid. ``str(err)`` is one line: ``<file>: <key>: <reason>``."""

    def __init__(self, source: str, key: str, reason: str):
        self.source = str(source)
        self.key = key
        self.reason = reason
        where = f"{self.source}: {key}: " if key else f"{self.source}: "
        super().__init__((where + reason).replace("\n", " "))


# --------------------------------------------------------------------------------------------
# Vocabulary
# --------------------------------------------------------------------------------------------
PRESETS = PRESET_NAMES
POLICIES = ("se3", "px4_cascade")
#: Planners a mission may fly. ``polynomial`` (the piecewise-linear baseline) exists in the
#: planner for evaluation only and is refused here.
PLANNERS = ("min_jerk", "dynamics_aware")

#: COM_OBL_RC_ACT values (px4-facts.md). Position, Altitude and Stabilized are not offered: they
#: need RC, and without RC PX4 was seen descending without holding x/y.
COM_OBL_RC_ACT = {"return": 3, "land": 4, "hold": 5, "terminate": 6, "disarm": 7}
_COM_OBL_RC_ACT_REFUSED = {"position": 0, "altitude": 1, "stabilized": 2}
#: NAV_RCL_ACT values (px4-facts.md).
NAV_RCL_ACT = {"hold": 1, "return": 2, "land": 3, "terminate": 5, "disarm": 6}

#: The ground station's own MAVLink identity by default. Stable and unique: not 255/190 (which
#: MAVSDK treats as QGroundControl) and not MAVSDK's own 245/190.
DEFAULT_GCS_SYSID = 217
DEFAULT_GCS_COMPID = 190

_NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

# MAVLink 2 sizes (bytes): payload + 12 of framing (10 header + 2 CRC, unsigned).
_MAVLINK2_FRAMING = 12
_SETPOINT_84_PAYLOAD = 53  # SET_POSITION_TARGET_LOCAL_NED
_GS_SETPOINT_JERK_PAYLOAD = 26  # groundstation/dialect/gs_px4.xml, message 52500
_HEARTBEAT_PAYLOAD = 9
#: The downlink telemetry the ground station needs in flight besides ODOMETRY, as (name, payload
#: bytes, rate Hz). ODOMETRY (232 bytes, full size counted: no truncation) is the bulk; its rate
#: is what the odometry watchdog needs (:func:`odometry_rate_needed_hz`), which on a serial radio
#: the ground station must request with SET_MESSAGE_INTERVAL (PX4's 30 Hz default would not fit).
_ODOMETRY_PAYLOAD = 232
_TELEMETRY_NEEDED = (
    ("HEARTBEAT", 9, 1.0),
    ("SYS_STATUS", 43, 5.0),
    ("EXTENDED_SYS_STATE", 2, 5.0),
    ("TIMESYNC", 16, 10.0),
)
#: Fraction of a serial radio's raw byte rate (baud / 10 for 8N1) usable for MAVLink: SiK-class
#: radios spend the rest on their own framing, ECC and the turn-around of their TDM scheme.
_SERIAL_USABLE_FRACTION = 0.8


# --------------------------------------------------------------------------------------------
# The dataclasses
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VehicleConfig:
    """Which vehicle model and onboard tracking policy pi the mission assumes."""

    preset: str
    policy: str
    #: ``(field, value)`` pairs overriding fields of the preset's ``planner.params.QuadParams``.
    overrides: tuple[tuple[str, float | tuple[float, float, float]], ...] = ()


@dataclass(frozen=True)
class LimitsConfig:
    """Limits the planned reference must respect. Thrust is mass-normalised (m/s^2); ``None``
    takes the vehicle preset's value."""

    max_speed_xy_m_s: float = 3.0
    max_speed_up_m_s: float = 1.5
    max_speed_down_m_s: float = 1.0
    max_accel_m_s2: float = 5.0
    max_tilt_deg: float = 35.0
    max_body_rate_deg_s: float = 180.0
    max_yaw_rate_deg_s: float = 90.0
    # None: not limited by the mission (a PX4 quadrotor's yaw authority is small: see px4_sitl.yaml)
    max_yaw_accel_deg_s2: float | None = None
    thrust_min_m_s2: float | None = None
    thrust_max_m_s2: float | None = None

    @property
    def max_tilt_rad(self) -> float:
        return math.radians(self.max_tilt_deg)

    @property
    def max_body_rate_rad_s(self) -> float:
        return math.radians(self.max_body_rate_deg_s)

    @property
    def max_yaw_rate_rad_s(self) -> float:
        return math.radians(self.max_yaw_rate_deg_s)

    @property
    def max_yaw_accel_rad_s2(self) -> float:
        return math.inf if self.max_yaw_accel_deg_s2 is None else math.radians(self.max_yaw_accel_deg_s2)


@dataclass(frozen=True)
class LinkConfig:
    """The MAVLink link. ``scheme`` is ``udp`` (bind host:port locally and answer the first
    peer), ``udpout`` (send to host:port) or ``serial`` (device at baud)."""

    url: str
    scheme: str
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None
    target_sysid: int = 1
    target_compid: int = 1
    gcs_sysid: int = DEFAULT_GCS_SYSID
    gcs_compid: int = DEFAULT_GCS_COMPID
    sim_link_dialect: str = "auto"


@dataclass(frozen=True)
class PenaltyConfig:
    """The learned tracking penalty g_hat (paper appendix) and the tracking weight rho."""

    checkpoint: Path | None = None
    #: ``checkpoint: shipped`` in the file: the checkpoint shipped with the planner for this
    #: (policy, vehicle preset) (``groundstation.storage.penalty_io.shipped_path``).
    shipped: bool = False
    rho: float = 10.0


@dataclass(frozen=True)
class Waypoint:
    """One waypoint w_tau: time t (s from the start of the mission windows), position x, y, z
    (m, mission frame) and yaw (deg, relative to the reference heading)."""

    t: float
    x: float
    y: float
    z: float
    yaw_deg: float

    @property
    def yaw_rad(self) -> float:
        return math.radians(self.yaw_deg)


@dataclass(frozen=True)
class LissajousConfig:
    """The paper's Lissajous waypoints (eq. lissajous): over one period T,
    x_n = A_x (1 - cos(2 pi n / T)), y_n = A_y sin(2 pi n / T), z_n = A_z sin(2 pi n / T),
    psi_n = A_psi sin(2 pi n / T), sampled at ``waypoints_per_period`` equally spaced times
    (both ends included); one period per replanning window."""

    amplitude_x_m: float
    amplitude_y_m: float
    amplitude_z_m: float
    amplitude_yaw_deg: float
    draw: str = "fixed"
    seed: int | None = None
    period_s: float = 3.0
    waypoints_per_period: int = 5
    windows: int = 1


@dataclass(frozen=True)
class TrajectoryConfig:
    """What to fly: explicit waypoints or a generator, the planner, and the window r_{0:N}."""

    planner: str = "min_jerk"
    window_steps: int = 300
    dt_s: float = 0.01
    waypoints: tuple[Waypoint, ...] | None = None
    lissajous: LissajousConfig | None = None
    #: The waypoints of each replanning window (resolved at load time; times are absolute
    #: from the start of the first window; window k spans [k T_w, (k+1) T_w]).
    windows: tuple[tuple[Waypoint, ...], ...] = ()

    @property
    def window_duration_s(self) -> float:
        """T_w = N dt."""
        return self.window_steps * self.dt_s

    @property
    def duration_s(self) -> float:
        return len(self.windows) * self.window_duration_s


@dataclass(frozen=True)
class FrameConfig:
    """Where the mission sits in PX4's local frame (module docstring)."""

    takeoff_height_m: float
    origin: str = "takeoff_point"  # "takeoff_point" | "local"
    origin_enu_m: tuple[float, float, float] | None = None
    heading: str = "keep"  # "keep" | "explicit"
    heading_deg: float | None = None


@dataclass(frozen=True)
class GeofenceConfig:
    """A cylinder (``max_radius_m``) or box (``x/y_min/max_m``) about the origin, and heights
    above the origin's ground point."""

    shape: str
    max_altitude_m: float
    min_altitude_m: float = 0.0
    max_radius_m: float | None = None
    x_min_m: float | None = None
    x_max_m: float | None = None
    y_min_m: float | None = None
    y_max_m: float | None = None

    def contains(self, x: float, y: float, altitude: float, *, check_min: bool = True) -> bool:
        """Whether the point (x, y) at the given height above the origin's ground is inside."""
        if altitude > self.max_altitude_m or (check_min and altitude < self.min_altitude_m):
            return False
        if self.shape == "cylinder":
            return math.hypot(x, y) <= self.max_radius_m
        return self.x_min_m <= x <= self.x_max_m and self.y_min_m <= y <= self.y_max_m


@dataclass(frozen=True)
class FailsafeConfig:
    """PX4 failsafes the ground station pins on the vehicle before take-off."""

    offboard_loss_timeout_s: float = 1.0
    offboard_loss_action: str = "land"
    rc_loss_action: str = "land"

    def px4_params(self) -> tuple[tuple[str, float | int], ...]:
        """``(PX4 parameter name, value)``; ints are INT32 parameters, floats REAL32."""
        return (
            ("COM_OF_LOSS_T", float(self.offboard_loss_timeout_s)),
            ("COM_OBL_RC_ACT", COM_OBL_RC_ACT[self.offboard_loss_action]),
            ("NAV_RCL_ACT", NAV_RCL_ACT[self.rc_loss_action]),
        )


@dataclass(frozen=True)
class StreamConfig:
    rate_hz: float = 100.0
    #: "process": a sender process of its own puts each prepared setpoint on the wire at its
    #: deadline (groundstation.flight.sender_process); "thread": the streamer thread sends it.
    sender: str = "process"


@dataclass(frozen=True)
class SafetyConfig:
    heartbeat_timeout_s: float = 3.0
    odometry_max_age_s: float = 0.3
    # An estimator reset that moves the position by more than this (beyond what the velocity
    # explains) moved the local frame: abort. A heading or velocity reset alone is flown through.
    reset_position_jump_m: float = 0.25
    abort_action: str = "land"  # "land" (AUTO.LAND) | "hold" (AUTO.LOITER)
    # Farther than this from the setpoint for tracking_error_hold_s, once the mission flies (not
    # during take-off, where PX4 lags its climb by up to 1.4 m): the vehicle cannot follow the
    # plan (a loss of thrust authority, a broken motor): abort. Clean flights stay under 0.5 m.
    max_tracking_error_m: float = 1.5
    tracking_error_hold_s: float = 0.5


_LIVE_SCHEMES = ("rerun", "rerun+http", "rerun+https")
LIVE_DEFAULT_PORT = 9876
LIVE_BIND_DEFAULT = "127.0.0.1"


@dataclass(frozen=True)
class LiveViewConfig:
    """The live view (groundstation.recording.live_view): kind spawn | serve | connect; port for
    serve (spawn: 0, a free one); url for connect; bind: where spawn and serve listen."""

    kind: str
    port: int = 0
    url: str | None = None
    bind: str = LIVE_BIND_DEFAULT

    def __post_init__(self):
        check_live_bind(self.bind)

    @property
    def text(self) -> str:
        """The target as the mission file and ``--live`` spell it."""
        return {"spawn": "spawn", "serve": f"serve:{self.port}"}.get(self.kind, self.url or "")


def flown_minimum_jerk(raw: dict) -> dict:
    """A mission's raw mapping (as read from its YAML) made to fly minimum jerk without a learned
    penalty (``trajectory.planner: min_jerk``, ``penalty.checkpoint: null``), in place and returned:
    the default mission plans dynamics-aware, and what measures or drills something else (the fault
    matrix, the stream and CPU benches, tests of the limits) flies it without a planning process."""
    raw["trajectory"]["planner"] = "min_jerk"
    raw["penalty"]["checkpoint"] = None
    return raw


def check_live_bind(bind: str) -> None:
    """``logging.live_bind`` / ``--live-bind`` must be an IP address (ValueError otherwise)."""
    try:
        ipaddress.ip_address(bind)
    except ValueError:
        raise ValueError(f"live_bind {bind!r} is not an IP address") from None


def parse_live_view(text: str, bind: str = LIVE_BIND_DEFAULT) -> LiveViewConfig | None:
    """``logging.live`` / ``--live``: off | spawn | serve | serve:PORT | rerun+http://HOST:PORT/proxy
    (None for off). ValueError, with the reason, for anything else (the bind address included)."""
    text = text.strip()
    if text == "off":
        return None
    if text == "spawn":
        return LiveViewConfig("spawn", 0, None, bind)
    if text == "serve" or text.startswith("serve:"):
        port_text = text.partition(":")[2] or str(LIVE_DEFAULT_PORT)
        if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
            raise ValueError(f"{text!r}: serve:PORT needs a port in 1..65535")
        return LiveViewConfig("serve", int(port_text), None, bind)
    parts = urlsplit(text)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme in _LIVE_SCHEMES and parts.hostname and port and parts.path == "/proxy":
        return LiveViewConfig("connect", port, text, bind)
    raise ValueError(f"{text!r}: expected off, spawn, serve, serve:PORT or a viewer's URL rerun+http://HOST:PORT/proxy")


@dataclass(frozen=True)
class LoggingConfig:
    root: Path = Path("logs")
    rerun: bool = True
    mcap: bool = True
    live: LiveViewConfig | None = None

    def __post_init__(self):
        if self.live is not None and not self.rerun:
            raise ValueError("the live view streams the Rerun recording: it needs rerun: true")


@dataclass(frozen=True)
class TimingConfig:
    prestream_s: float = 1.5
    hover_before_s: float = 2.0
    hover_after_s: float = 2.0


@dataclass(frozen=True)
class LinkBudget:
    """Bytes per second a link must carry in flight versus what it can carry."""

    needed_bytes_s: float
    capacity_bytes_s: float | None  # None: a network link, not limited here
    items: tuple[tuple[str, float], ...]  # (what, bytes/s)

    @property
    def ok(self) -> bool:
        return self.capacity_bytes_s is None or self.needed_bytes_s <= self.capacity_bytes_s


@dataclass(frozen=True)
class Mission:
    """One validated mission. Build it with :func:`load_mission`."""

    name: str
    vehicle: VehicleConfig
    limits: LimitsConfig
    link: LinkConfig
    penalty: PenaltyConfig
    trajectory: TrajectoryConfig
    frame: FrameConfig
    geofence: GeofenceConfig
    failsafe: FailsafeConfig
    stream: StreamConfig
    safety: SafetyConfig
    logging: LoggingConfig
    timing: TimingConfig
    #: The file it came from (``"<string>"`` when parsed from a mapping).
    source: str = "<string>"

    def to_dict(self) -> dict:
        """The resolved mission as plain YAML-able data, in the file's schema (defaults filled
        in). ``parse_mission(m.to_dict())`` gives back an equal Mission (up to ``source``)."""
        return _mission_to_dict(self)

    def to_yaml(self) -> str:
        """:meth:`to_dict` as YAML, for the log folder (``mission.yaml``)."""
        header = f"# Resolved mission {self.name!r} (from {self.source}); all defaults filled in.\n"
        return header + yaml.dump(self.to_dict(), Dumper=_NoAliasDumper, sort_keys=False, default_flow_style=None)


# --------------------------------------------------------------------------------------------
# Reading: a YAML loader that refuses duplicate keys and aliases, and a checked view of one mapping
# --------------------------------------------------------------------------------------------
#: A mission file is a few kB; anything this large is not one (a 60 MB file took 24 s and 227 MB to
#: be refused for a missing key), and is refused before it is read.
MAX_MISSION_BYTES = 1 << 20


class _NoAliasDumper(yaml.SafeDumper):
    """Writes a value used twice twice: the reader refuses aliases."""

    def ignore_aliases(self, data) -> bool:
        return True


class _UniqueKeyLoader(yaml.SafeLoader):
    def compose_node(self, parent, index):
        # No aliases (*name): a mission needs none, and nine levels of nine aliases each are 43
        # million list items to whatever walks the data (a "billion laughs" file of 300 bytes).
        if self.check_event(yaml.events.AliasEvent):
            mark = self.peek_event().start_mark
            raise yaml.composer.ComposerError(None, None, "aliases (*name) are not allowed in a mission file", mark)
        return super().compose_node(parent, index)


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    seen: dict = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen[key] = True
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)

_REQUIRED = object()


def _typename(v: Any) -> str:
    if v is None:
        return "null"
    return {
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "a list",
        dict: "a mapping",
    }.get(type(v), type(v).__name__)


class _Section:
    """A mapping being read: every key taken is checked; :meth:`done` refuses the rest."""

    def __init__(self, source: str, path: str, data: Any):
        self.source = source
        self.path = path
        if not isinstance(data, dict):
            raise ConfigError(source, path or "(top level)", f"expected a mapping, got {_typename(data)}")
        for k in data:
            if not isinstance(k, str):
                raise ConfigError(source, path or "(top level)", f"keys must be strings, got {k!r}")
        self.data = data
        self.taken: set[str] = set()

    def key(self, k: str) -> str:
        return f"{self.path}.{k}" if self.path else k

    def error(self, k: str, reason: str) -> ConfigError:
        return ConfigError(self.source, self.key(k), reason)

    def has(self, k: str) -> bool:
        return k in self.data

    def raw(self, k: str, default: Any = _REQUIRED) -> Any:
        self.taken.add(k)
        if k not in self.data:
            if default is _REQUIRED:
                raise ConfigError(self.source, self.key(k), "missing required key")
            return default
        return self.data[k]

    def section(self, k: str, required: bool = True) -> _Section:
        if not required and k not in self.data:
            self.taken.add(k)
            return _Section(self.source, self.key(k), {})
        return _Section(self.source, self.key(k), self.raw(k))

    def number(
        self,
        k: str,
        default: Any = _REQUIRED,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
        hi_open: bool = False,
        allow_none: bool = False,
    ) -> float | None:
        v = self.raw(k, default)
        if v is None and allow_none:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            hint = ""
            if isinstance(v, str) and re.match(r"^\s*[-+]?[0-9.]+[eE][-+]?[0-9]+\s*$", v):
                hint = " (YAML reads 1e3 as text: write 1.0e+3)"
            elif isinstance(v, str) and re.match(r"^\s*[-+0-9.eE]+\s*[A-Za-z/%°]+", v):
                hint = " (write a plain number: the unit is in the key name)"
            raise self.error(k, f"expected a number, got {_typename(v)} {v!r}{hint}")
        v = float(v)
        if not math.isfinite(v):
            raise self.error(k, f"must be finite, got {v}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.error(k, f"must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
        if hi is not None and (v > hi or (hi_open and v == hi)):
            raise self.error(k, f"must be {'<' if hi_open else '<='} {hi:g}, got {v:g}")
        return v

    def integer(
        self,
        k: str,
        default: Any = _REQUIRED,
        *,
        lo: int | None = None,
        hi: int | None = None,
        allow_none: bool = False,
    ) -> int | None:
        v = self.raw(k, default)
        if v is None and allow_none:
            return None
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(k, f"expected an integer, got {_typename(v)} {v!r}")
        if lo is not None and v < lo:
            raise self.error(k, f"must be >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise self.error(k, f"must be <= {hi}, got {v}")
        return int(v)

    def string(self, k: str, default: Any = _REQUIRED, *, allow_none: bool = False) -> str | None:
        v = self.raw(k, default)
        if v is None and allow_none:
            return None
        if not isinstance(v, str):
            raise self.error(k, f"expected a string, got {_typename(v)} {v!r}")
        return v

    def choice(
        self, k: str, options: tuple[str, ...], default: Any = _REQUIRED, refused: Mapping[str, str] | None = None
    ) -> str:
        v = self.raw(k, default)
        if not isinstance(v, str):
            raise self.error(k, f"expected one of {', '.join(options)}; got {_typename(v)} {v!r}")
        if refused and v in refused:
            raise self.error(k, f"{v!r} is refused: {refused[v]}")
        if v not in options:
            raise self.error(k, f"expected one of {', '.join(options)}; got {v!r}")
        return v

    def boolean(self, k: str, default: Any = _REQUIRED) -> bool:
        v = self.raw(k, default)
        if not isinstance(v, bool):
            raise self.error(k, f"expected true or false, got {_typename(v)} {v!r}")
        return v

    def done(self) -> None:
        extra = [k for k in self.data if k not in self.taken]
        if extra:
            k = extra[0]
            allowed = ", ".join(sorted(self.taken))
            raise self.error(k, f"unknown key (allowed here: {allowed})")


# --------------------------------------------------------------------------------------------
# Section parsers
# --------------------------------------------------------------------------------------------
def _quad_params_class():
    """``planner.params.QuadParams`` (imported lazily: keeps ``import groundstation.flight.mission_config``
    light until a mission actually overrides vehicle parameters)."""
    from planner.params import QuadParams

    return QuadParams


def _parse_vehicle(s: _Section) -> VehicleConfig:
    preset = s.choice("preset", PRESETS)
    policy = s.choice("policy", POLICIES)
    overrides: list[tuple[str, float | tuple[float, float, float]]] = []
    if s.has("overrides"):
        o = s.section("overrides")
        if o.data:
            from planner.params import PRESETS as QUAD_PRESETS

            qp = _quad_params_class()
            base = QUAD_PRESETS[preset]
            known = {f.name: getattr(base, f.name) for f in fields(qp) if f.name != "name"}
            for k in sorted(o.data):
                if k not in known:
                    raise o.error(k, f"unknown QuadParams field (fields: {', '.join(sorted(known))})")
                if isinstance(known[k], tuple):
                    v = o.raw(k)
                    if (
                        not isinstance(v, list)
                        or len(v) != 3
                        or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)
                    ):
                        raise o.error(k, f"expected a list of 3 numbers, got {v!r}")
                    overrides.append((k, tuple(float(x) for x in v)))
                else:
                    overrides.append((k, o.number(k)))
            try:
                import dataclasses as _dc

                _dc.replace(base, **dict(overrides))
            except ValueError as e:
                raise o.error(
                    overrides[0][0] if len(overrides) == 1 else "(together)", f"invalid vehicle parameters: {e}"
                ) from None
        o.done()
    s.done()
    return VehicleConfig(preset=preset, policy=policy, overrides=tuple(overrides))


def _parse_limits(s: _Section) -> LimitsConfig:
    d = LimitsConfig()
    lim = LimitsConfig(
        max_speed_xy_m_s=s.number("max_speed_xy_m_s", d.max_speed_xy_m_s, lo=0, lo_open=True, hi=30),
        max_speed_up_m_s=s.number("max_speed_up_m_s", d.max_speed_up_m_s, lo=0, lo_open=True, hi=10),
        max_speed_down_m_s=s.number("max_speed_down_m_s", d.max_speed_down_m_s, lo=0, lo_open=True, hi=10),
        max_accel_m_s2=s.number("max_accel_m_s2", d.max_accel_m_s2, lo=0, lo_open=True, hi=50),
        max_tilt_deg=s.number("max_tilt_deg", d.max_tilt_deg, lo=0, lo_open=True, hi=89),
        max_body_rate_deg_s=s.number("max_body_rate_deg_s", d.max_body_rate_deg_s, lo=0, lo_open=True, hi=2000),
        max_yaw_rate_deg_s=s.number("max_yaw_rate_deg_s", d.max_yaw_rate_deg_s, lo=0, lo_open=True, hi=2000),
        max_yaw_accel_deg_s2=s.number("max_yaw_accel_deg_s2", None, lo=0, lo_open=True, hi=20000, allow_none=True),
        thrust_min_m_s2=s.number("thrust_min_m_s2", None, lo=0, allow_none=True),
        thrust_max_m_s2=s.number("thrust_max_m_s2", None, lo=0, lo_open=True, allow_none=True),
    )
    from planner.params import GRAVITY

    if lim.thrust_max_m_s2 is not None and lim.thrust_max_m_s2 <= GRAVITY:
        raise s.error(
            "thrust_max_m_s2", f"must exceed gravity {GRAVITY:g} m/s^2 (mass-normalised), got {lim.thrust_max_m_s2:g}"
        )
    if (
        lim.thrust_min_m_s2 is not None
        and lim.thrust_max_m_s2 is not None
        and lim.thrust_min_m_s2 >= lim.thrust_max_m_s2
    ):
        raise s.error(
            "thrust_min_m_s2", f"must be below thrust_max_m_s2 ({lim.thrust_min_m_s2:g} >= {lim.thrust_max_m_s2:g})"
        )
    if lim.thrust_min_m_s2 is not None and lim.thrust_min_m_s2 >= GRAVITY:
        raise s.error(
            "thrust_min_m_s2",
            f"must be below gravity {GRAVITY:g} m/s^2 or the vehicle cannot descend, got {lim.thrust_min_m_s2:g}",
        )
    s.done()
    return lim


_UDP_RE = re.compile(r"^(udp|udpout)://([^:/?#\s]+):(\d+)$")
_SERIAL_RE = re.compile(r"^serial://(/[^?\s]+)\?baud=(\d+)$")


def _parse_link(s: _Section) -> LinkConfig:
    url = s.string("url")
    if m := _UDP_RE.match(url):
        scheme, host, port = m.group(1), m.group(2), int(m.group(3))
        if not 1 <= port <= 65535:
            raise s.error("url", f"port must be 1-65535, got {port}")
        if scheme == "udpout" and host in ("0.0.0.0", "::"):
            raise s.error("url", "udpout needs a destination host, not a wildcard address")
        kw: dict = dict(scheme=scheme, host=host, port=port)
    elif m := _SERIAL_RE.match(url):
        baud = int(m.group(2))
        if baud not in SERIAL_BAUDS:
            raise s.error("url", f"baud {baud} is not a standard rate ({', '.join(map(str, SERIAL_BAUDS))})")
        kw = dict(scheme="serial", device=m.group(1), baud=baud)
    else:
        raise s.error(
            "url", f"expected udp://HOST:PORT, udpout://HOST:PORT or serial:///dev/DEVICE?baud=RATE; got {url!r}"
        )
    target_sysid = s.integer("target_sysid", 1, lo=1, hi=255)
    target_compid = s.integer("target_compid", 1, lo=1, hi=255)
    gcs_sysid = s.integer("gcs_sysid", DEFAULT_GCS_SYSID, lo=1, hi=255)
    gcs_compid = s.integer("gcs_compid", DEFAULT_GCS_COMPID, lo=1, hi=255)
    if (gcs_sysid, gcs_compid) in ((255, 190), (245, 190)):
        who = "QGroundControl's (MAVSDK treats it so)" if gcs_sysid == 255 else "MAVSDK's own"
        raise s.error("gcs_sysid", f"{gcs_sysid}/{gcs_compid} is {who} identity; choose a stable unique one")
    if gcs_sysid == target_sysid:
        raise s.error("gcs_sysid", f"must differ from target_sysid {target_sysid}")
    # YAML 1.1 reads bare on/off as booleans: accept them as the words they were meant to be.
    v = s.raw("sim_link_dialect", "auto")
    if isinstance(v, bool):
        v = "on" if v else "off"
    if v not in ("auto", "on", "off"):
        raise s.error("sim_link_dialect", f"expected one of auto, on, off; got {v!r}")
    s.done()
    return LinkConfig(
        url=url,
        target_sysid=target_sysid,
        target_compid=target_compid,
        gcs_sysid=gcs_sysid,
        gcs_compid=gcs_compid,
        sim_link_dialect=v,
        **kw,
    )


def _parse_penalty(s: _Section, base_dir: Path | None) -> PenaltyConfig:
    ck = s.string("checkpoint", None, allow_none=True)
    path, shipped = None, False
    if ck == "shipped":
        shipped = True
    elif ck is not None:
        if not ck.strip():
            raise s.error("checkpoint", "empty path (use null for none)")
        path = Path(ck).expanduser()
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
    rho = s.number("rho", PenaltyConfig.rho, lo=0, lo_open=True)
    s.done()
    return PenaltyConfig(checkpoint=path, shipped=shipped, rho=rho)


def _on_grid(t: float, dt: float) -> bool:
    return abs(t / dt - round(t / dt)) < 1e-6


def _parse_waypoints(s: _Section, key: str, window_s: float, dt: float) -> tuple[Waypoint, ...]:
    rows = s.raw(key)
    path = s.key(key)
    if not isinstance(rows, list) or not rows:
        raise ConfigError(
            s.source, path, f"expected a non-empty list of {{t, x, y, z, yaw_deg}}, got {_typename(rows)}"
        )
    wps: list[Waypoint] = []
    for i, row in enumerate(rows):
        r = _Section(s.source, f"{path}[{i}]", row)
        w = Waypoint(
            t=r.number("t", lo=0),
            x=r.number("x"),
            y=r.number("y"),
            z=r.number("z"),
            yaw_deg=r.number("yaw_deg", lo=-720, hi=720),
        )
        r.done()
        if i == 0 and w.t != 0.0:
            raise r.error("t", f"the first waypoint must be at t = 0, got {w.t:g}")
        if wps and w.t <= wps[-1].t:
            raise r.error("t", f"times must increase ({w.t:g} after {wps[-1].t:g})")
        if not _on_grid(w.t, dt):
            raise r.error("t", f"must be a multiple of dt_s {dt:g} s, got {w.t:g}")
        wps.append(w)
    if len(wps) < 2:
        raise ConfigError(s.source, path, "need at least two waypoints (both ends)")
    n_win = wps[-1].t / window_s
    if abs(n_win - round(n_win)) > 1e-6:
        raise ConfigError(
            s.source,
            f"{path}[{len(wps) - 1}].t",
            f"the last time must be a whole number of windows of {window_s:g} s "
            f"(window_steps x dt_s), got {wps[-1].t:g}",
        )
    # Every window boundary needs a waypoint: each window is planned on its own, from rest to rest.
    times = np.array([w.t for w in wps])
    for k in range(1, int(round(n_win))):
        tb = k * window_s
        if not np.any(np.abs(times - tb) < 1e-9):
            raise ConfigError(
                s.source,
                path,
                f"no waypoint at the window boundary t = {tb:g} s "
                f"(every window of {window_s:g} s starts and ends on a waypoint)",
            )
    return tuple(wps)


def _split_windows(wps: tuple[Waypoint, ...], window_s: float) -> tuple[tuple[Waypoint, ...], ...]:
    n_win = int(round(wps[-1].t / window_s))
    out = []
    for k in range(n_win):
        a, b = k * window_s - 1e-9, (k + 1) * window_s + 1e-9
        out.append(tuple(w for w in wps if a <= w.t <= b))
    return tuple(out)


def lissajous_windows(cfg: LissajousConfig) -> tuple[tuple[Waypoint, ...], ...]:
    """The waypoints of every window of a Lissajous mission, from ``planner.lissajous``.

    Window k spans [k T, (k + 1) T]. With ``draw: uniform`` the amplitudes of each window are
    drawn from U[-|A_j|, |A_j|] (the paper's symmetric intervals, with the mission's half-widths)
    by ``jax.random.uniform(jax.random.PRNGKey(seed), (windows, 4))``, columns x, y, z, psi.
    Computed in float64 and rounded to 1e-9 (m, deg, s).
    """
    import jax

    from planner.lissajous import lissajous_windows as _windows

    signed = np.array([cfg.amplitude_x_m, cfg.amplitude_y_m, cfg.amplitude_z_m, math.radians(cfg.amplitude_yaw_deg)])
    # float64 here (the planner's default is float32): waypoints are data, and windows must
    # meet exactly at their shared end points.
    with jax.enable_x64(True):
        if cfg.draw == "uniform":
            b = np.abs(signed)
            amps = np.asarray(
                jax.random.uniform(
                    jax.random.PRNGKey(cfg.seed), (cfg.windows, 4), dtype=np.float64, minval=-b, maxval=b
                )
            )
        else:
            amps = np.tile(signed, (cfg.windows, 1))
        # jit: one compiled program instead of dozens of eagerly dispatched ops (seconds)
        w = jax.jit(_windows, static_argnums=(1, 2))(amps, float(cfg.period_s), int(cfg.waypoints_per_period))
        t, p = np.asarray(w.t, float), np.asarray(w.p, float)
        yaw = np.degrees(np.asarray(w.yaw, float))

    def r(v: float) -> float:
        # 1e-9 (m, deg, s) removes the round-off of sin(2 pi) and cos(2 pi) at the period's ends
        return float(np.round(v, 9)) + 0.0  # + 0.0 turns -0.0 into 0.0

    return tuple(
        tuple(
            Waypoint(t=r(t[k, i]), x=r(p[k, i, 0]), y=r(p[k, i, 1]), z=r(p[k, i, 2]), yaw_deg=r(yaw[k, i]))
            for i in range(t.shape[1])
        )
        for k in range(t.shape[0])
    )


def _parse_lissajous(s: _Section, window_s: float, dt: float) -> LissajousConfig:
    a = s.section("amplitudes")
    amp = dict(
        amplitude_x_m=a.number("x_m", lo=-10, hi=10),
        amplitude_y_m=a.number("y_m", lo=-10, hi=10),
        amplitude_z_m=a.number("z_m", lo=-10, hi=10),
        amplitude_yaw_deg=a.number("yaw_deg", lo=-360, hi=360),
    )
    a.done()
    draw = s.choice("draw", ("fixed", "uniform"), "fixed")
    seed = s.integer("seed", None, lo=0, allow_none=True)
    if draw == "uniform" and seed is None:
        raise s.error("seed", "required with draw: uniform (every random draw comes from a recorded seed)")
    if draw == "fixed" and seed is not None:
        raise s.error("seed", "only meaningful with draw: uniform")
    period = s.number("period_s", 3.0, lo=0, lo_open=True)
    if abs(period - window_s) > 1e-9:
        raise s.error(
            "period_s",
            f"must equal the window length window_steps x dt_s = "
            f"{window_s:g} s (one period per replanning window), got {period:g}",
        )
    wpp = s.integer("waypoints_per_period", 5, lo=2)
    step = period / (wpp - 1)
    if not _on_grid(step, dt):
        raise s.error("waypoints_per_period", f"waypoint spacing {step:g} s is not a multiple of dt_s {dt:g} s")
    windows = s.integer("windows", 1, lo=1, hi=100)
    s.done()
    return LissajousConfig(draw=draw, seed=seed, period_s=period, waypoints_per_period=wpp, windows=windows, **amp)


def _parse_trajectory(s: _Section) -> TrajectoryConfig:
    planner = s.choice(
        "planner",
        PLANNERS,
        "min_jerk",
        refused={
            "polynomial": "the polynomial baseline is not continuous in velocity and acceleration "
            "(evaluation only, not flyable)"
        },
    )
    window_steps = s.integer("window_steps", 300, lo=10, hi=100000)
    dt = s.number("dt_s", 0.01, lo=0.001, hi=0.1)
    if planner == "dynamics_aware" and (window_steps != 300 or abs(dt - 0.01) > 1e-12):
        raise s.error(
            "window_steps",
            f"dynamics_aware needs the penalty's window: window_steps 300 at dt_s 0.01 (got {window_steps} at {dt:g})",
        )
    window_s = window_steps * dt
    has_w, has_l = s.has("waypoints"), s.has("lissajous")
    if has_w == has_l:
        raise ConfigError(s.source, s.path, "give exactly one of waypoints, lissajous")
    if has_w:
        wps = _parse_waypoints(s, "waypoints", window_s, dt)
        liss, windows = None, _split_windows(wps, window_s)
    else:
        wps = None
        liss = _parse_lissajous(s.section("lissajous"), window_s, dt)
        windows = lissajous_windows(liss)
    s.done()
    return TrajectoryConfig(
        planner=planner, window_steps=window_steps, dt_s=dt, waypoints=wps, lissajous=liss, windows=windows
    )


def _parse_frame(s: _Section) -> FrameConfig:
    h = s.number("takeoff_height_m", lo=0, lo_open=True, hi=100)
    origin_raw = s.raw("origin", "takeoff_point")
    origin, origin_enu = "takeoff_point", None
    if isinstance(origin_raw, dict):
        o = s.section("origin")
        origin, origin_enu = "local", (o.number("x_m"), o.number("y_m"), o.number("z_m"))
        o.done()
    elif origin_raw != "takeoff_point":
        raise s.error(
            "origin",
            f"expected takeoff_point or a mapping {{x_m, y_m, z_m}} (PX4 local frame, ENU), got {origin_raw!r}",
        )
    if s.has("heading") and s.has("heading_deg"):
        raise s.error("heading_deg", "give either heading: keep or heading_deg, not both")
    if s.has("heading_deg"):
        heading, heading_deg = "explicit", s.number("heading_deg", lo=-360, hi=360)
    else:
        heading, heading_deg = s.choice("heading", ("keep",), "keep"), None
    s.done()
    return FrameConfig(
        takeoff_height_m=h, origin=origin, origin_enu_m=origin_enu, heading=heading, heading_deg=heading_deg
    )


def _parse_geofence(s: _Section) -> GeofenceConfig:
    shape = s.choice("shape", ("cylinder", "box"))
    max_alt = s.number("max_altitude_m", lo=0, lo_open=True, hi=500)
    min_alt = s.number("min_altitude_m", 0.0, lo=0)
    if min_alt >= max_alt:
        raise s.error("min_altitude_m", f"must be below max_altitude_m ({min_alt:g} >= {max_alt:g})")
    if shape == "cylinder":
        g = GeofenceConfig(
            shape=shape,
            max_altitude_m=max_alt,
            min_altitude_m=min_alt,
            max_radius_m=s.number("max_radius_m", lo=0, lo_open=True),
        )
    else:
        g = GeofenceConfig(
            shape=shape,
            max_altitude_m=max_alt,
            min_altitude_m=min_alt,
            x_min_m=s.number("x_min_m"),
            x_max_m=s.number("x_max_m"),
            y_min_m=s.number("y_min_m"),
            y_max_m=s.number("y_max_m"),
        )
        for a in ("x", "y"):
            lo, hi = getattr(g, f"{a}_min_m"), getattr(g, f"{a}_max_m")
            if not lo < 0.0 < hi:
                raise s.error(
                    f"{a}_min_m",
                    f"the box must contain the origin strictly: need {a}_min_m < 0 < {a}_max_m, got [{lo:g}, {hi:g}]",
                )
    s.done()
    return g


def _parse_failsafe(s: _Section) -> FailsafeConfig:
    t = s.number("offboard_loss_timeout_s", 1.0, lo=0.1, hi=60.0)
    refused = {
        k: "needs RC: without RC PX4 descends without holding x/y (px4-facts.md); choose land or hold"
        for k in _COM_OBL_RC_ACT_REFUSED
    }
    obl = s.choice("offboard_loss_action", tuple(COM_OBL_RC_ACT), "land", refused=refused)
    rcl = s.choice("rc_loss_action", tuple(NAV_RCL_ACT), "land")
    s.done()
    return FailsafeConfig(offboard_loss_timeout_s=t, offboard_loss_action=obl, rc_loss_action=rcl)


def _parse_safety(s: _Section) -> SafetyConfig:
    hb = s.number("heartbeat_timeout_s", 3.0, lo=2.0, hi=30.0)
    odo = s.number("odometry_max_age_s", 0.3, lo=0.1, hi=5.0)
    jump = s.number("reset_position_jump_m", 0.25, lo=0.05, hi=2.0)
    abort = s.choice("abort_action", ("land", "hold"), "land")
    track = s.number("max_tracking_error_m", 1.5, lo=0.3, hi=10.0)
    track_hold = s.number("tracking_error_hold_s", 0.5, lo=0.1, hi=5.0)
    s.done()
    return SafetyConfig(
        heartbeat_timeout_s=hb,
        odometry_max_age_s=odo,
        reset_position_jump_m=jump,
        abort_action=abort,
        max_tracking_error_m=track,
        tracking_error_hold_s=track_hold,
    )


def _parse_logging(s: _Section) -> LoggingConfig:
    root = s.string("root", "logs")
    if not root.strip():
        raise s.error("root", "empty path")
    rerun, mcap = s.boolean("rerun", True), s.boolean("mcap", True)
    live_raw = s.raw("live", "off")
    if live_raw is False:  # YAML 1.1 reads a bare `off` as false
        live_raw = "off"
    if not isinstance(live_raw, str):
        raise s.error(
            "live", f"expected off, spawn, serve, serve:PORT or a URL, got {_typename(live_raw)} {live_raw!r}"
        )
    bind = s.string("live_bind", LIVE_BIND_DEFAULT)
    try:
        check_live_bind(bind)
    except ValueError as exc:
        raise s.error("live_bind", str(exc)) from None
    try:
        live = parse_live_view(live_raw, bind)
        lg = LoggingConfig(root=Path(root).expanduser(), rerun=rerun, mcap=mcap, live=live)
    except ValueError as exc:
        raise s.error("live", str(exc)) from None
    s.done()
    return lg


def _parse_timing(s: _Section) -> TimingConfig:
    t = TimingConfig(
        prestream_s=s.number("prestream_s", 1.5, lo=1.0, hi=30.0),
        hover_before_s=s.number("hover_before_s", 2.0, lo=0.0, hi=60.0),
        hover_after_s=s.number("hover_after_s", 2.0, lo=0.0, hi=60.0),
    )
    s.done()
    return t


def odometry_rate_needed_hz(odometry_max_age_s: float) -> float:
    """The ODOMETRY rate the watchdog needs: two samples per allowed age, at least 5 Hz."""
    return max(5.0, 2.0 / odometry_max_age_s)


def link_budget(link: LinkConfig, rate_hz: float, odometry_hz: float = 30.0) -> LinkBudget:
    """Bytes/s the flight needs on the link (MAVLink 2 sizes, both directions, since SiK-class
    radios share one channel) against what the link carries. UDP links are not limited here.

    Counted: setpoints (message 84, and the private GS_SETPOINT_JERK unless the dialect is off)
    at ``rate_hz``, the GCS heartbeat, ODOMETRY at ``odometry_hz`` and the small status messages
    of ``_TELEMETRY_NEEDED``."""
    items = [(f"SET_POSITION_TARGET_LOCAL_NED {rate_hz:g} Hz", rate_hz * (_SETPOINT_84_PAYLOAD + _MAVLINK2_FRAMING))]
    if link.sim_link_dialect != "off":
        # auto counts it too: the worst case of what may be sent.
        items.append((f"GS_SETPOINT_JERK {rate_hz:g} Hz", rate_hz * (_GS_SETPOINT_JERK_PAYLOAD + _MAVLINK2_FRAMING)))
    items.append(("GCS HEARTBEAT 1 Hz", 1.0 * (_HEARTBEAT_PAYLOAD + _MAVLINK2_FRAMING)))
    items.append((f"ODOMETRY {odometry_hz:.3g} Hz (downlink)", odometry_hz * (_ODOMETRY_PAYLOAD + _MAVLINK2_FRAMING)))
    for name, payload, hz in _TELEMETRY_NEEDED:
        items.append((f"{name} {hz:g} Hz (downlink)", hz * (payload + _MAVLINK2_FRAMING)))
    need = float(sum(b for _, b in items))
    cap = None
    if link.scheme == "serial":
        cap = link.baud / 10.0 * _SERIAL_USABLE_FRACTION
    return LinkBudget(needed_bytes_s=need, capacity_bytes_s=cap, items=tuple(items))


# --------------------------------------------------------------------------------------------
# The whole mission
# --------------------------------------------------------------------------------------------
def parse_mission(data: Any, source: str = "<string>", base_dir: Path | None = None) -> Mission:
    """Validate already-loaded YAML data (a mapping) into a Mission. ``source`` names it in
    errors; ``base_dir`` resolves relative paths (the mission file's folder)."""
    top = _Section(source, "", data)
    name = top.string("name")
    if not _NAME_RE.match(name):
        raise top.error("name", f"use 1-64 of A-Z a-z 0-9 _ - (it names the log folder), got {name!r}")
    vehicle = _parse_vehicle(top.section("vehicle"))
    limits = _parse_limits(top.section("limits", required=False))
    link = _parse_link(top.section("link"))
    penalty = _parse_penalty(top.section("penalty", required=False), base_dir)
    trajectory = _parse_trajectory(top.section("trajectory"))
    frame = _parse_frame(top.section("frame"))
    geofence = _parse_geofence(top.section("geofence"))
    failsafe = _parse_failsafe(top.section("failsafe", required=False))
    st = top.section("stream", required=False)
    stream = StreamConfig(
        rate_hz=st.number("rate_hz", 100.0, lo=10.0, hi=250.0),
        sender=st.choice("sender", ("process", "thread"), "process"),
    )
    st.done()
    safety = _parse_safety(top.section("safety", required=False))
    logging_ = _parse_logging(top.section("logging", required=False))
    timing = _parse_timing(top.section("timing", required=False))
    top.done()

    # ---- cross-checks (each names the key that must change) --------------------------------
    if trajectory.planner == "dynamics_aware" and penalty.checkpoint is None and not penalty.shipped:
        raise ConfigError(
            source,
            "penalty.checkpoint",
            "trajectory.planner dynamics_aware needs a learned penalty checkpoint (a path, or shipped)",
        )
    if frame.takeoff_height_m > geofence.max_altitude_m:
        raise ConfigError(
            source,
            "frame.takeoff_height_m",
            f"take-off height {frame.takeoff_height_m:g} m is above the geofence's "
            f"max_altitude_m {geofence.max_altitude_m:g}",
        )
    if frame.takeoff_height_m < geofence.min_altitude_m:
        raise ConfigError(
            source,
            "frame.takeoff_height_m",
            f"take-off height {frame.takeoff_height_m:g} m is below the geofence's "
            f"min_altitude_m {geofence.min_altitude_m:g}",
        )
    wkey = "trajectory.waypoints" if trajectory.waypoints is not None else "trajectory.lissajous"
    flat = (
        trajectory.waypoints
        if trajectory.waypoints is not None
        else tuple(w for win in trajectory.windows for w in win)
    )
    for i, w in enumerate(flat):
        alt = frame.takeoff_height_m + w.z
        if not geofence.contains(w.x, w.y, alt):
            key = (
                f"{wkey}[{i}]"
                if trajectory.waypoints is not None
                else f"{wkey} (window {int(w.t // trajectory.window_duration_s + 1e-9)}, t {w.t:g} s)"
            )
            raise ConfigError(
                source,
                key,
                f"waypoint ({w.x:g}, {w.y:g}, {w.z:g}) m, altitude "
                f"{alt:g} m, is outside the geofence ({_fence_text(geofence)})",
            )
    if failsafe.offboard_loss_timeout_s < 5.0 / stream.rate_hz:
        raise ConfigError(
            source,
            "failsafe.offboard_loss_timeout_s",
            f"{failsafe.offboard_loss_timeout_s:g} s is under 5 setpoint periods at {stream.rate_hz:g} Hz",
        )
    budget = link_budget(link, stream.rate_hz, odometry_rate_needed_hz(safety.odometry_max_age_s))
    if not budget.ok:
        detail = ", ".join(f"{what} {b:.0f}" for what, b in budget.items)
        raise ConfigError(
            source,
            "stream.rate_hz",
            f"the link cannot carry {stream.rate_hz:g} Hz: needs "
            f"{budget.needed_bytes_s:.0f} B/s but {link.url} carries "
            f"{budget.capacity_bytes_s:.0f} B/s (baud/10 x "
            f"{_SERIAL_USABLE_FRACTION:g}); needs in B/s: {detail}",
        )
    return Mission(
        name=name,
        vehicle=vehicle,
        limits=limits,
        link=link,
        penalty=penalty,
        trajectory=trajectory,
        frame=frame,
        geofence=geofence,
        failsafe=failsafe,
        stream=stream,
        safety=safety,
        logging=logging_,
        timing=timing,
        source=source,
    )


def _fence_text(g: GeofenceConfig) -> str:
    if g.shape == "cylinder":
        horiz = f"radius {g.max_radius_m:g} m"
    else:
        horiz = f"x [{g.x_min_m:g}, {g.x_max_m:g}] m, y [{g.y_min_m:g}, {g.y_max_m:g}] m"
    return f"{horiz}, altitude [{g.min_altitude_m:g}, {g.max_altitude_m:g}] m"


def load_mission(path: str | Path) -> Mission:
    """Read and validate one mission file. Raises :class:`ConfigError` (one line: file, key,
    reason) for anything wrong, including a missing or unreadable file and bad YAML."""
    path = Path(path)
    source = str(path)
    try:
        size = path.stat().st_size
        if size > MAX_MISSION_BYTES:
            raise ConfigError(source, "", f"{size} bytes: not a mission file (at most {MAX_MISSION_BYTES} bytes)")
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(source, "", "no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(source, "", f"cannot read: {e}") from None
    return parse_mission_text(text, source, base_dir=path.parent)


def parse_mission_text(text: str, source: str, base_dir: Path | None = None) -> Mission:
    """A mission from YAML text read elsewhere (a flight log's mission.yaml or the copy attached to
    its MCAP), with :func:`load_mission`'s checks. Raises :class:`ConfigError`, bad YAML included."""
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "(yaml)"
        raise ConfigError(source, where, f"invalid YAML: {getattr(e, 'problem', None) or e}") from None
    if data is None:
        raise ConfigError(source, "", "the file is empty")
    return parse_mission(data, source=source, base_dir=base_dir)


# --------------------------------------------------------------------------------------------
# Dumping (resolved, in the file's schema)
# --------------------------------------------------------------------------------------------
def _mission_to_dict(m: Mission) -> dict:
    t = m.trajectory
    traj: dict = {"planner": t.planner, "window_steps": t.window_steps, "dt_s": t.dt_s}
    if t.waypoints is not None:
        traj["waypoints"] = [{"t": w.t, "x": w.x, "y": w.y, "z": w.z, "yaw_deg": w.yaw_deg} for w in t.waypoints]
    else:
        lz = t.lissajous
        liss: dict = {
            "amplitudes": {
                "x_m": lz.amplitude_x_m,
                "y_m": lz.amplitude_y_m,
                "z_m": lz.amplitude_z_m,
                "yaw_deg": lz.amplitude_yaw_deg,
            },
            "draw": lz.draw,
        }
        if lz.seed is not None:
            liss["seed"] = lz.seed
        liss.update(period_s=lz.period_s, waypoints_per_period=lz.waypoints_per_period, windows=lz.windows)
        traj["lissajous"] = liss
    f = m.frame
    frame: dict = {
        "origin": "takeoff_point" if f.origin == "takeoff_point" else dict(zip(("x_m", "y_m", "z_m"), f.origin_enu_m)),
        "takeoff_height_m": f.takeoff_height_m,
    }
    if f.heading == "keep":
        frame["heading"] = "keep"
    else:
        frame["heading_deg"] = f.heading_deg
    g = m.geofence
    fence: dict = {"shape": g.shape, "min_altitude_m": g.min_altitude_m, "max_altitude_m": g.max_altitude_m}
    if g.shape == "cylinder":
        fence["max_radius_m"] = g.max_radius_m
    else:
        fence.update(x_min_m=g.x_min_m, x_max_m=g.x_max_m, y_min_m=g.y_min_m, y_max_m=g.y_max_m)
    lk = m.link
    return {
        "name": m.name,
        "vehicle": {
            "preset": m.vehicle.preset,
            "policy": m.vehicle.policy,
            "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in m.vehicle.overrides},
        },
        "limits": {fl.name: getattr(m.limits, fl.name) for fl in fields(LimitsConfig)},
        "link": {
            "url": lk.url,
            "target_sysid": lk.target_sysid,
            "target_compid": lk.target_compid,
            "gcs_sysid": lk.gcs_sysid,
            "gcs_compid": lk.gcs_compid,
            "sim_link_dialect": lk.sim_link_dialect,
        },
        "penalty": {
            "checkpoint": "shipped"
            if m.penalty.shipped
            else None
            if m.penalty.checkpoint is None
            else str(m.penalty.checkpoint),
            "rho": m.penalty.rho,
        },
        "trajectory": traj,
        "frame": frame,
        "geofence": fence,
        "failsafe": {fl.name: getattr(m.failsafe, fl.name) for fl in fields(FailsafeConfig)},
        "stream": {"rate_hz": m.stream.rate_hz, "sender": m.stream.sender},
        "safety": {fl.name: getattr(m.safety, fl.name) for fl in fields(SafetyConfig)},
        "logging": {
            "root": str(m.logging.root),
            "rerun": m.logging.rerun,
            "mcap": m.logging.mcap,
            "live": m.logging.live.text if m.logging.live is not None else "off",
            "live_bind": m.logging.live.bind if m.logging.live is not None else LIVE_BIND_DEFAULT,
        },
        "timing": {fl.name: getattr(m.timing, fl.name) for fl in fields(TimingConfig)},
    }
