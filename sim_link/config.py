"""sim_link's configuration: one frozen ``SimConfig`` from command-line arguments and/or a YAML file.

A vehicle YAML file looks like (every key optional; unknown keys are an error naming the key)::

    sysid: 1
    preset: px4_sih          # planner.params presets: px4_sih, hummingbird, crazyflie
    policy: px4_cascade      # or se3
    seed: 0
    speed: 1.0               # simulated seconds per wall second (PX4_SIM_SPEED_FACTOR)
    home: {lat: 47.3977471, lon: 8.5455947, alt: 489.48}
    rc_present: false
    params: {COM_OF_LOSS_T: 0.5, COM_OBL_RC_ACT: 4}
    noise: {enabled: true, pos_std: 0.01, vel_std: 0.02, att_std: 0.002, rate_std: 0.005}
    estimator: {model: px4, realign_min_deg: 2, realign_max_deg: 20, air_z_std_m: 0.23}   # or {model: perfect}
    mismatch: {mass_scale: 1.1, drag_scale: 1.0, lag_scale: 1.5, latency_steps: 2}
    rates: {ATTITUDE: 50}    # stream rate overrides, Hz (0 = off)
    stats_file: vehicle_stats.json   # the counters as JSON (also --stats-file)
    truth_log: vehicle_truth.csv     # the true and estimated pose at 50 Hz (also --truth-log)
    faults:
      loss_rx: 0.05          # probability that a datagram from the GCS is dropped
      loss_tx: 0.05          # ... that a datagram to the GCS is dropped
      latency: 0.02          # one-way added latency, s (both directions)
      jitter: 0.005          # uniform +- jitter on that latency, s
      link_cut: [[20, 22]]   # sim-time intervals with no traffic at all, s since boot
      estimator_loss: [[30, 31]]   # no position telemetry in these intervals
      position_reset: [{t: 25, offset: [1.0, 0.0, 0.0]}]   # ENU jump of the estimate
      thrust_loss: [{t: 40, scale: 0.6}]                  # thrust authority from t on

(sim_link may not import ``groundstation.flight.mission_config``; this module is its own YAML reader.)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from planner.params import PRESET_NAMES
from planner.policies import QUADROTOR_POLICIES


class SimConfigError(ValueError):
    """A bad vehicle configuration (file, key and reason in the message)."""


@dataclass(frozen=True)
class NoiseConfig:
    """Seeded Gaussian noise on the telemetry (std devs; SI, rad)."""

    enabled: bool = True
    pos_std: float = 0.01
    vel_std: float = 0.02
    att_std: float = 0.002
    rate_std: float = 0.005


_EST_STDS = ("bias_xy_m", "bias_z_m", "ground_xy_std_m", "ground_z_std_m", "air_xy_std_m", "air_z_std_m")
_EST_TAUS = ("ground_xy_tau_s", "ground_z_tau_s", "air_xy_tau_s", "air_z_tau_s")


@dataclass(frozen=True)
class EstimatorConfig:
    """The estimate's error and reset counter (sim_link.estimator): ``model`` px4 (EKF2's position
    error over SIH's sensors, its heading realignment after take-off and its boot reset counter)
    or perfect (estimate = truth, counter 0). The position error's defaults are fitted to PX4
    v1.16 SITL with SIH (tests/px4_estimate_error.py); sim_link.estimator says where each comes from."""

    model: str = "px4"
    boot_reset_counter: int = 13
    realign_delay_s: float = 5.75
    realign_min_deg: float = 2.0
    realign_max_deg: float = 20.0
    realign_decay_s: float = 2.0
    # Position error per axis: a bias drawn at boot + a first-order Gauss-Markov process (std,
    # time constant) whose parameters are those of the regime (ground: boot to the first
    # lift-off; air: from then on); x and y share theirs. m, s.
    bias_xy_m: float = 0.017
    bias_z_m: float = 0.069
    ground_xy_std_m: float = 0.038
    ground_xy_tau_s: float = 1.3
    ground_z_std_m: float = 0.090
    ground_z_tau_s: float = 3.2
    air_xy_std_m: float = 0.083
    air_xy_tau_s: float = 2.9
    air_z_std_m: float = 0.23
    air_z_tau_s: float = 7.3
    # After a touchdown the height error ramps at touchdown_z_rate_mps to a step drawn at
    # touchdown (std touchdown_z_std_m), and back to 0 at the same rate after the next lift-off.
    touchdown_z_std_m: float = 0.91
    touchdown_z_rate_mps: float = 0.13

    def __post_init__(self):
        if self.model not in ("px4", "perfect"):
            raise SimConfigError(f"estimator.model must be px4 or perfect, got {self.model!r}")
        if not 0 <= self.boot_reset_counter <= 255:
            raise SimConfigError(f"estimator.boot_reset_counter must be in 0..255, got {self.boot_reset_counter}")
        if not (0.0 <= self.realign_min_deg <= self.realign_max_deg <= 90.0):
            raise SimConfigError("estimator: need 0 <= realign_min_deg <= realign_max_deg <= 90")
        if not (self.realign_delay_s >= 0.0 and self.realign_decay_s > 0.0):
            raise SimConfigError("estimator: realign_delay_s must be >= 0 and realign_decay_s > 0")
        for n in (*_EST_STDS, "touchdown_z_std_m"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 100.0):
                raise SimConfigError(f"estimator.{n} must be a std dev in [0, 100] m, got {v!r}")
        for n in _EST_TAUS:
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and 0.0 < v <= 1e6):
                raise SimConfigError(f"estimator.{n} must be a time constant in (0, 1e6] s, got {v!r}")
        v = self.touchdown_z_rate_mps
        if not (isinstance(v, (int, float)) and 0.0 < v <= 100.0):
            raise SimConfigError(f"estimator.touchdown_z_rate_mps must be a rate in (0, 100] m/s, got {v!r}")


@dataclass(frozen=True)
class PositionReset:
    t: float
    offset: tuple[float, float, float]


@dataclass(frozen=True)
class ThrustLoss:
    t: float
    scale: float


@dataclass(frozen=True)
class FaultConfig:
    """Injected faults; every random draw comes from the vehicle's seed."""

    loss_rx: float = 0.0
    loss_tx: float = 0.0
    latency: float = 0.0
    jitter: float = 0.0
    link_cut: tuple[tuple[float, float], ...] = ()
    estimator_loss: tuple[tuple[float, float], ...] = ()
    position_reset: tuple[PositionReset, ...] = ()
    thrust_loss: tuple[ThrustLoss, ...] = ()

    def __post_init__(self):
        for n in ("loss_rx", "loss_tx"):
            v = getattr(self, n)
            if not 0.0 <= v <= 1.0:
                raise SimConfigError(f"faults.{n}: probability must be in [0, 1], got {v}")
        for n in ("latency", "jitter"):
            if not (getattr(self, n) >= 0.0 and math.isfinite(getattr(self, n))):
                raise SimConfigError(f"faults.{n}: must be a finite time >= 0 s, got {getattr(self, n)}")
        if self.jitter > self.latency:
            raise SimConfigError(f"faults.jitter ({self.jitter}) must not exceed faults.latency ({self.latency})")
        for n in ("link_cut", "estimator_loss"):
            for a, b in getattr(self, n):
                if not (0 <= a < b):
                    raise SimConfigError(f"faults.{n}: interval [{a}, {b}] must have 0 <= start < end")
        for t in self.thrust_loss:
            if not 0.0 <= t.scale <= 1.5:
                raise SimConfigError(f"faults.thrust_loss: scale must be in [0, 1.5], got {t.scale}")

    @property
    def any_link_fault(self) -> bool:
        return bool(self.loss_rx or self.loss_tx or self.latency or self.link_cut)


@dataclass(frozen=True)
class MismatchConfig:
    mass_scale: float = 1.0
    drag_scale: float = 1.0
    lag_scale: float = 1.0
    latency_steps: int = 0


# Default stream rates (Hz) on the onboard link: PX4 v1.16 "onboard" mode as measured on the SIH
# SITL (px4-capture README, rates during the circle), which are below PX4's nominal 100/50/30/10/5.
DEFAULT_RATES: dict[str, float] = {
    "ATTITUDE": 83.0,
    "ATTITUDE_QUATERNION": 41.5,
    "HIGHRES_IMU": 41.5,
    "GLOBAL_POSITION_INT": 41.5,
    "LOCAL_POSITION_NED": 25.0,
    "ODOMETRY": 25.0,
    "TIMESYNC": 8.4,
    "ATTITUDE_TARGET": 8.4,
    "POSITION_TARGET_LOCAL_NED": 8.4,
    "VFR_HUD": 8.4,
    "ALTITUDE": 8.4,
    "GPS_RAW_INT": 6.6,
    "SYS_STATUS": 4.1,
    "EXTENDED_SYS_STATE": 4.1,
    "SYSTEM_TIME": 0.87,
    "ESTIMATOR_STATUS": 0.87,
    "PING": 0.87,
    "BATTERY_STATUS": 0.4,
    "HOME_POSITION": 0.4,
    "CURRENT_MODE": 0.4,
}


@dataclass(frozen=True)
class SimConfig:
    """Everything a sim_link vehicle is started with."""

    bind: str = "127.0.0.1"
    port: int = 0
    remote: tuple[str, int] | None = None
    sysid: int = 1
    compid: int = 1
    preset: str = "px4_sih"
    policy: str = "px4_cascade"
    seed: int = 0
    speed: float = 1.0
    home_lat: float = 47.3977471
    home_lon: float = 8.5455947
    home_alt: float = 489.48
    rc_present: bool = False
    params: tuple[tuple[str, float], ...] = ()
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    faults: FaultConfig = field(default_factory=FaultConfig)
    mismatch: MismatchConfig = field(default_factory=MismatchConfig)
    rates: tuple[tuple[str, float], ...] = ()
    stats_file: str | None = None
    stats_interval: float = 1.0
    #: the ground truth and the estimate as CSV, 50 Hz (sim_link.stats.TruthLog)
    truth_log: str | None = None
    control_port: int | None = None
    #: MAVLink 2 signing (groundstation.wire.signing): with a key, the vehicle signs what it sends
    #: and takes only packets signed with that key (unsigned RADIO_STATUS excepted), as PX4 with
    #: MAV_SIGN_CFG "always" would; what it refuses is counted in stats.bad["signing_..."]
    signing_key: bytes | None = field(default=None, repr=False)
    signing_link_id: int = 1
    # Boot timeline (simulated seconds), as observed on PX4 SITL.
    stream_start: float = 0.5  # first telemetry
    first_heartbeat: float = 1.65  # first HEARTBEAT (PX4 SITL: 1.54-1.65 s)
    heartbeat_interval: float = 1.0
    ready_time: float = 4.0  # health checks pass: STANDBY, arming allowed
    gcs_heartbeat_ignore: float = 2.5
    control_rate: float = 100.0
    physics_rate: float = 500.0

    def __post_init__(self):
        if not 0 <= self.port <= 65535:
            raise SimConfigError(f"port must be in 0..65535, got {self.port}")
        if not 1 <= self.sysid <= 255 or not 0 <= self.compid <= 255:
            raise SimConfigError(f"sysid must be 1..255 and compid 0..255, got {self.sysid}/{self.compid}")
        if not (self.speed > 0 and math.isfinite(self.speed)):
            raise SimConfigError(f"speed must be a positive factor, got {self.speed}")
        if self.control_rate != 100.0:
            raise SimConfigError("control_rate must be 100 Hz (the planner's control period dt = 0.01 s)")
        if self.physics_rate < 500.0:
            raise SimConfigError(f"physics_rate must be >= 500 Hz, got {self.physics_rate}")
        if self.policy not in QUADROTOR_POLICIES:
            raise SimConfigError(f"policy must be {' or '.join(QUADROTOR_POLICIES)}, got {self.policy!r}")
        if self.preset not in PRESET_NAMES:
            raise SimConfigError(f"preset must be one of {', '.join(PRESET_NAMES)}, got {self.preset!r}")
        for name, hz in self.rates:
            if name not in DEFAULT_RATES or not hz >= 0:
                raise SimConfigError(
                    f"rates: unknown stream {name!r} or bad rate {hz!r} (streams: {', '.join(DEFAULT_RATES)})"
                )

    def stream_rates(self) -> dict[str, float]:
        out = dict(DEFAULT_RATES)
        out.update(dict(self.rates))
        return out

    def replace(self, **kw) -> SimConfig:
        return dataclasses.replace(self, **kw)


# ------------------------------------------------------------------------------------- YAML
_TOP = {f.name for f in dataclasses.fields(SimConfig)}


def _num(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SimConfigError(f"{where}: expected a number, got {v!r}")
    return float(v)


def _intervals(where: str, v: Any) -> tuple[tuple[float, float], ...]:
    if not isinstance(v, (list, tuple)):
        raise SimConfigError(f"{where}: expected a list of [start, end] intervals")
    out = []
    for i, item in enumerate(v):
        if not isinstance(item, (list, tuple)) or len(item) != 2:
            raise SimConfigError(f"{where}[{i}]: expected [start, end], got {item!r}")
        out.append((_num(f"{where}[{i}]", item[0]), _num(f"{where}[{i}]", item[1])))
    return tuple(out)


def _sub(where: str, cls, raw: Any, conv):
    if raw is None:
        return cls()
    if not isinstance(raw, dict):
        raise SimConfigError(f"{where}: expected a mapping, got {type(raw).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    kw = {}
    for k, v in raw.items():
        if k not in names:
            raise SimConfigError(f"{where}.{k}: unknown key (known: {', '.join(sorted(names))})")
        kw[k] = conv(f"{where}.{k}", k, v)
    try:
        return cls(**kw)
    except SimConfigError as e:  # the dataclass names the key; add the file
        raise SimConfigError(f"{where.rsplit(': ', 1)[0]}: {e}") from None
    except (TypeError, ValueError) as e:
        raise SimConfigError(f"{where}: {e}") from None


def _fault_value(where: str, k: str, v: Any):
    if k in ("link_cut", "estimator_loss"):
        return _intervals(where, v)
    if k == "position_reset":
        out = []
        for i, e in enumerate(v or []):
            if not isinstance(e, dict) or set(e) != {"t", "offset"} or len(e["offset"]) != 3:
                raise SimConfigError(f"{where}[{i}]: expected {{t: s, offset: [dx, dy, dz]}}, got {e!r}")
            out.append(PositionReset(_num(where, e["t"]), tuple(_num(where, x) for x in e["offset"])))
        return tuple(out)
    if k == "thrust_loss":
        out = []
        for i, e in enumerate(v or []):
            if not isinstance(e, dict) or set(e) != {"t", "scale"}:
                raise SimConfigError(f"{where}[{i}]: expected {{t: s, scale: factor}}, got {e!r}")
            out.append(ThrustLoss(_num(where, e["t"]), _num(where, e["scale"])))
        return tuple(out)
    return _num(where, v)


def from_mapping(raw: dict, source: str = "<config>", base: SimConfig | None = None) -> SimConfig:
    """A SimConfig from a mapping such as a parsed YAML file (keys of SimConfig, see module doc)."""
    base = base or SimConfig()
    if not isinstance(raw, dict):
        raise SimConfigError(f"{source}: the top level must be a mapping")
    kw: dict[str, Any] = {}
    for k, v in raw.items():
        where = f"{source}: {k}"
        if k == "home":
            if not isinstance(v, dict) or not set(v) <= {"lat", "lon", "alt"}:
                raise SimConfigError(f"{where}: expected {{lat, lon, alt}}")
            for kk, name in (("lat", "home_lat"), ("lon", "home_lon"), ("alt", "home_alt")):
                if kk in v:
                    kw[name] = _num(f"{where}.{kk}", v[kk])
        elif k == "params":
            if not isinstance(v, dict):
                raise SimConfigError(f"{where}: expected a mapping NAME: value")
            kw["params"] = tuple((str(n), _num(f"{where}.{n}", x)) for n, x in v.items())
        elif k == "rates":
            if not isinstance(v, dict):
                raise SimConfigError(f"{where}: expected a mapping MESSAGE: Hz")
            kw["rates"] = tuple((str(n), _num(f"{where}.{n}", x)) for n, x in v.items())
        elif k == "noise":
            kw["noise"] = _sub(where, NoiseConfig, v, lambda w, kk, x: bool(x) if kk == "enabled" else _num(w, x))
        elif k == "faults":
            kw["faults"] = _sub(where, FaultConfig, v, _fault_value)
        elif k == "estimator":

            def _est(w, kk, x):
                if kk == "model":
                    return str(x)
                return int(_num(w, x)) if kk == "boot_reset_counter" else _num(w, x)

            kw["estimator"] = _sub(where, EstimatorConfig, v, _est)
        elif k == "mismatch":
            kw["mismatch"] = _sub(
                where, MismatchConfig, v, lambda w, kk, x: int(_num(w, x)) if kk == "latency_steps" else _num(w, x)
            )
        elif k == "remote":
            kw["remote"] = parse_hostport(str(v), where)
        elif k in _TOP:
            cur = getattr(base, k)
            if isinstance(cur, bool):
                if not isinstance(v, bool):
                    raise SimConfigError(f"{where}: expected true/false, got {v!r}")
                kw[k] = v
            elif isinstance(cur, (int, float)) and not isinstance(cur, bool):
                kw[k] = type(cur)(_num(where, v)) if isinstance(cur, float) else int(_num(where, v))
            else:
                kw[k] = v if v is None else str(v)
        else:
            raise SimConfigError(f"{where}: unknown key (known: {', '.join(sorted(_TOP | {'home'}))})")
    try:
        return dataclasses.replace(base, **kw)
    except SimConfigError as e:
        raise SimConfigError(f"{source}: {e}") from None


def load_yaml(path: str | Path, base: SimConfig | None = None) -> SimConfig:
    import yaml  # only when a file is given

    p = Path(path)
    try:
        raw = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise SimConfigError(f"{p}: file not found") from None
    except yaml.YAMLError as e:
        raise SimConfigError(f"{p}: not valid YAML ({str(e).splitlines()[0]})") from None
    return from_mapping(raw or {}, str(p), base)


def parse_hostport(text: str, where: str = "remote") -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", text
    try:
        n = int(port)
    except ValueError:
        raise SimConfigError(f"{where}: expected HOST:PORT, got {text!r}") from None
    if not 1 <= n <= 65535:
        raise SimConfigError(f"{where}: port must be 1..65535, got {n}")
    return host or "127.0.0.1", n
