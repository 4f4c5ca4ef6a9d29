"""Typed, frozen (hashable) parameters of the planner's closed loop.

- ``QuadParams``: the vehicle of the paper's model x = (p, v, R), u = (c, w_cmd), plus the
  imperfections a real vehicle has: first-order lag of the collective thrust c (tau_thrust) and of
  the body rates w (tau_rate), thrust saturation [c_min, c_max] (mass-normalised, m/s^2), body-rate
  saturation |w_i| <= rate_max_i, and linear drag -(drag / mass) v. Zero lag, infinite limits and
  zero drag switch them off (``QuadParams.ideal()`` does all of it at once).
  Presets: ``HUMMINGBIRD``, ``CRAZYFLIE``, ``PX4_SIH``.
- ``SE3Gains``: gains of the SE(3) geometric controller (planner.se3).
- ``PX4CascadeParams``: PX4 v1.16 parameters of its OFFBOARD cascade (planner.px4_cascade), with
  PX4's own names as field names, and ``PX4CascadeParams.from_mapping`` to build it from the
  parameter values read from a vehicle.

All instances are hashable so that they can be static arguments of ``jax.jit``; fields are Python
floats or tuples of floats, never arrays.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

GRAVITY = 9.81  # m/s^2, as RotorPy and the paper (g = (0, 0, -9.81) in ENU)


def _finite(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if math.isnan(v):
        raise ValueError(f"{name} must not be NaN")
    return v


def _vec3(name: str, value) -> tuple[float, float, float]:
    try:
        t = tuple(float(x) for x in value)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of 3 numbers, got {value!r}") from None
    if len(t) != 3 or any(math.isnan(x) for x in t):
        raise ValueError(f"{name} must be 3 non-NaN numbers, got {value!r}")
    return t


@dataclass(frozen=True)
class QuadParams:
    """Vehicle parameters (SI). Thrust is mass-normalised: c = T / m in m/s^2.

    Attributes:
        name: label for reports.
        mass: m, kg (used to turn the linear drag coefficient into a rate; the dynamics are
            mass-normalised).
        inertia: diagonal of J, kg m^2 (not used by the body-rate-input model; kept so that a
            rigid-body simulator and the RotorPy cross-check use the same vehicle).
        gravity: |g|, m/s^2.
        tau_thrust: time constant of the first-order lag of c, s (0: no lag).
        tau_rate: time constant of the first-order lag of the body rates w, s (0: no lag): one
            number for the three body axes, or three (x, y, z) when the axes differ (a quadrotor's
            yaw torque is a small fraction of its roll and pitch torque, so its yaw rate follows far
            more slowly). It stands in for the rate loop below the body-rate abstraction (PX4's
            250 Hz rate PID, the control allocation and the motors). ``tau_rates`` is always three.
        c_min, c_max: saturation of the commanded c, m/s^2 (-inf / inf: none).
        rate_max: saturation of the commanded body rates per axis, rad/s (inf: none).
        drag: linear drag coefficient, N/(m/s); the drag acceleration is -(drag / mass) v.
    """

    name: str = "custom"
    mass: float = 1.0
    inertia: tuple[float, float, float] = (0.01, 0.01, 0.02)
    gravity: float = GRAVITY
    tau_thrust: float = 0.0
    tau_rate: float | tuple[float, float, float] = 0.0
    c_min: float = -math.inf
    c_max: float = math.inf
    rate_max: tuple[float, float, float] = (math.inf, math.inf, math.inf)
    drag: float = 0.0

    def __post_init__(self):
        for n in ("mass", "gravity", "tau_thrust", "c_min", "c_max", "drag"):
            object.__setattr__(self, n, _finite(n, getattr(self, n)))
        if isinstance(self.tau_rate, (tuple, list)):
            t = _vec3("tau_rate", self.tau_rate)
            # one number when the axes agree: the presets and stored checkpoints keep their form
            object.__setattr__(self, "tau_rate", t[0] if t[0] == t[1] == t[2] else t)
        else:
            object.__setattr__(self, "tau_rate", _finite("tau_rate", self.tau_rate))
        object.__setattr__(self, "inertia", _vec3("inertia", self.inertia))
        object.__setattr__(self, "rate_max", _vec3("rate_max", self.rate_max))
        if self.mass <= 0:
            raise ValueError(f"mass must be > 0, got {self.mass}")
        if self.tau_thrust < 0 or min(self.tau_rates) < 0:
            raise ValueError("lag time constants must be >= 0")
        if self.drag < 0:
            raise ValueError(f"drag must be >= 0, got {self.drag}")
        if any(r <= 0 for r in self.rate_max):
            raise ValueError(f"rate_max must be > 0, got {self.rate_max}")
        if not self.c_min < self.gravity < self.c_max:
            raise ValueError(f"thrust limits [{self.c_min}, {self.c_max}] m/s^2 must contain hover g = {self.gravity}")

    @property
    def tau_rates(self) -> tuple[float, float, float]:
        """The body-rate lag time constants per body axis (x, y, z), s."""
        t = self.tau_rate
        return t if isinstance(t, tuple) else (t, t, t)

    @property
    def c_hover(self) -> float:
        """Mass-normalised hover thrust (drag-free hover): g."""
        return self.gravity

    def ideal(self) -> QuadParams:
        """The same vehicle with every imperfection off: the paper's model exactly."""
        return dataclasses.replace(
            self, tau_thrust=0.0, tau_rate=0.0, c_min=-math.inf, c_max=math.inf, rate_max=(math.inf,) * 3, drag=0.0
        )


# --- Presets. Numbers copied from their sources (rotorpy is a test-only dependency). -------------

# rotorpy/vehicles/hummingbird_params.py (RotorPy 3.0): mass 0.5 kg, Ixx/Iyy/Izz, k_eta 5.57e-6
# N/(rad/s)^2, rotor_speed_min 0, rotor_speed_max 1500 rad/s, tau_m 0.005 s.
# c_max = 4 k_eta w_max^2 / m = 4 * 5.57e-6 * 1500^2 / 0.5 = 100.26 m/s^2; c_min = 0.
# The rotor-speed lag tau_m is also the small-signal thrust lag (T = k w^2 => dT/T = 2 dw/w with
# the same pole). Body-rate lag: RotorPy's hummingbird has no rate loop to copy; the motor lag is
# its lower bound. No body-rate limit is given by the source (none applied). RotorPy's parasitic
# drag is quadratic and its rotor drag ~0.22 N/(m/s) in hover; the preset has drag 0 so that it
# matches RotorPy with aerodynamics off (the cross-check); switch it on with dataclasses.replace.
_HB_K_ETA, _HB_W_MAX, _HB_MASS = 5.57e-06, 1500.0, 0.500
HUMMINGBIRD = QuadParams(
    name="hummingbird",
    mass=_HB_MASS,
    inertia=(3.65e-3, 3.68e-3, 7.03e-3),
    tau_thrust=0.005,
    tau_rate=0.005,
    c_min=0.0,
    c_max=4 * _HB_K_ETA * _HB_W_MAX**2 / _HB_MASS,
    drag=0.0,
)

# rotorpy/vehicles/crazyflie_params.py: mass 0.03 kg, Ixx = Iyy = 1.43e-5, Izz = 2.89e-5,
# k_eta 2.3e-8, rotor_speed_max 2500 rad/s (c_max = 4 * 2.3e-8 * 2500^2 / 0.03 = 19.17 m/s^2),
# tau_m 0.072 s, frame drag 0.
_CF_K_ETA, _CF_W_MAX, _CF_MASS = 2.3e-08, 2500.0, 0.03
CRAZYFLIE = QuadParams(
    name="crazyflie",
    mass=_CF_MASS,
    inertia=(1.43e-5, 1.43e-5, 2.89e-5),
    tau_thrust=0.072,
    tau_rate=0.072,
    c_min=0.0,
    c_max=4 * _CF_K_ETA * _CF_W_MAX**2 / _CF_MASS,
    drag=0.0,
)

# PX4 v1.16 SIH quadx (px4-facts.md; the parameters SIH_MASS 1.0, SIH_IXX/IYY 0.025, SIH_IZZ 0.030,
# SIH_T_MAX 5 N per motor, SIH_T_TAU 0.05 s, SIH_KDV 1.0 N/(m/s) in px4-capture/main/param_list.json;
# body rates clamped to 6 pi rad/s in sih.cpp). c_max = 4 * 5 / 1.0 = 20 m/s^2.
# tau_rate: the motor lag SIH_T_TAU is its lower bound; PX4's rate PID (MC_*RATE_P 0.15,
# D 0.003) on this airframe adds roughly another 0.03 s (estimate, not identified).
PX4_SIH = QuadParams(
    name="px4_sih",
    mass=1.0,
    inertia=(0.025, 0.025, 0.030),
    tau_thrust=0.05,
    tau_rate=0.05,
    c_min=0.0,
    c_max=4 * 5.0 / 1.0,
    rate_max=(6 * math.pi,) * 3,
    drag=1.0,
)

# PX4_SIH identified against SIH's ground truth (groundstation identify, 2026-12-24): 12 PX4 v1.16
# SITL flights (paired seeds 101-106 of tests/px4_paired.py, 48 windows) replayed from the true
# state with what PX4's controller saw (EKF2's position, velocity and whole-attitude error); held
# out: 16 other flights (60 windows), on which the yaw RMS difference per window went 2.9 -> 0.94
# deg (median) and the position stayed 2.7-2.8 cm (results/px4_sitl/identification.md). The yaw
# rate follows with 0.41 s, not 0.05: SIH's yaw torque is small (SIH_Q_MAX) and PX4's yaw rate
# loop soft, so the yaw is the slow axis; roll, pitch, thrust and drag stay near PX4_SIH's.
# (A first fit that gave the controller the heading error alone, not the tilt error, found roll,
# pitch and thrust lags of 21 and 8 ms and a drag of 0.61: they stood in for the tilt error.)
PX4_SIH_IDENTIFIED = dataclasses.replace(
    PX4_SIH,
    name="px4_sih_identified",
    tau_rate=(0.0638, 0.0638, 0.413),
    tau_thrust=0.0191,
    drag=0.938,
)

PRESETS: dict[str, QuadParams] = {p.name: p for p in (HUMMINGBIRD, CRAZYFLIE, PX4_SIH, PX4_SIH_IDENTIFIED)}
#: the preset names, for parsers that do not import the rest
PRESET_NAMES: tuple[str, ...] = tuple(PRESETS)


@dataclass(frozen=True)
class SE3Gains:
    """Gains of the SE(3) controller (planner.se3), acceleration units (RotorPy's kp_pos/kd_pos,
    which RotorPy multiplies by the mass to get force gains).

    kp: position gain per axis, 1/s^2.  kd: velocity gain per axis, 1/s.
    kR: attitude gain per body axis, 1/s: w_cmd = w_ff - kR e_R, so the attitude error decays
        like exp(-kR t) with an ideal rate loop. With a first-order body-rate lag tau the attitude
        loop is tau s^2 + s + kR, damping 1 / (2 sqrt(kR tau)): kR = 10 gives 0.71 at PX4 SIH's
        tau = 0.05 s and 2.2 (no overshoot) at the hummingbird's 5 ms, while staying four times
        faster than the position loop (sqrt(15) = 3.9 rad/s).
    """

    kp: tuple[float, float, float] = (6.5, 6.5, 15.0)
    kd: tuple[float, float, float] = (4.0, 4.0, 9.0)
    kR: tuple[float, float, float] = (10.0, 10.0, 10.0)

    def __post_init__(self):
        for n in ("kp", "kd", "kR"):
            v = _vec3(n, getattr(self, n))
            if any(x < 0 for x in v):
                raise ValueError(f"{n} must be >= 0, got {v}")
            object.__setattr__(self, n, v)


@dataclass(frozen=True)
class PX4CascadeParams:
    """PX4 v1.16 parameters of the OFFBOARD position/attitude cascade, named as in PX4.

    Units as in PX4: gains in SI (1/s, 1/s^2 ...), speeds m/s, MPC_TILTMAX_AIR in degrees, thrusts
    normalised to [0, 1], MPC_VELD_LP in Hz, MC_*RATE_MAX in deg/s. Defaults: v1.16 (identical to
    the SIH SITL's values in px4-capture/main/param_list.json).
    """

    MPC_XY_P: float = 0.95
    MPC_Z_P: float = 1.0
    MPC_XY_VEL_P_ACC: float = 1.8
    MPC_XY_VEL_I_ACC: float = 0.4
    MPC_XY_VEL_D_ACC: float = 0.2
    MPC_Z_VEL_P_ACC: float = 4.0
    MPC_Z_VEL_I_ACC: float = 2.0
    MPC_Z_VEL_D_ACC: float = 0.0
    MPC_XY_VEL_MAX: float = 12.0
    MPC_Z_VEL_MAX_UP: float = 3.0
    MPC_Z_VEL_MAX_DN: float = 1.5
    MPC_TILTMAX_AIR: float = 45.0
    MPC_THR_HOVER: float = 0.5
    MPC_THR_MIN: float = 0.12
    MPC_THR_MAX: float = 1.0
    MPC_THR_XY_MARG: float = 0.3
    MPC_VELD_LP: float = 5.0
    MC_ROLL_P: float = 6.5
    MC_PITCH_P: float = 6.5
    MC_YAW_P: float = 2.8
    MC_YAW_WEIGHT: float = 0.4
    MC_ROLLRATE_MAX: float = 220.0
    MC_PITCHRATE_MAX: float = 220.0
    MC_YAWRATE_MAX: float = 200.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = _finite(f.name, getattr(self, f.name))
            if math.isinf(v):
                raise ValueError(f"{f.name} must be finite, got {v}")
            if v < 0:
                raise ValueError(f"{f.name} must be >= 0, got {v}")
            object.__setattr__(self, f.name, v)
        if not 0.0 < self.MPC_THR_HOVER <= 1.0:
            raise ValueError(f"MPC_THR_HOVER must be in (0, 1], got {self.MPC_THR_HOVER}")
        if not self.MPC_THR_MIN < self.MPC_THR_HOVER < self.MPC_THR_MAX <= 1.0:
            raise ValueError(
                "need MPC_THR_MIN < MPC_THR_HOVER < MPC_THR_MAX <= 1, got "
                f"{self.MPC_THR_MIN}, {self.MPC_THR_HOVER}, {self.MPC_THR_MAX}"
            )
        if not 0.0 < self.MPC_TILTMAX_AIR <= 90.0:
            raise ValueError(f"MPC_TILTMAX_AIR must be in (0, 90] deg, got {self.MPC_TILTMAX_AIR}")
        if self.MPC_THR_XY_MARG >= self.MPC_THR_MAX:
            raise ValueError("MPC_THR_XY_MARG must be below MPC_THR_MAX")
        if self.MC_YAW_WEIGHT > 1.0:
            raise ValueError(f"MC_YAW_WEIGHT must be in [0, 1], got {self.MC_YAW_WEIGHT}")
        for n in (
            "MPC_XY_VEL_MAX",
            "MPC_Z_VEL_MAX_UP",
            "MPC_Z_VEL_MAX_DN",
            "MPC_VELD_LP",
            "MC_ROLLRATE_MAX",
            "MC_PITCHRATE_MAX",
            "MC_YAWRATE_MAX",
        ):
            if getattr(self, n) <= 0:
                raise ValueError(f"{n} must be > 0, got {getattr(self, n)}")

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The PX4 parameter names this emulation reads."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_mapping(cls, values: Mapping[str, float], *, strict: bool = False) -> PX4CascadeParams:
        """Build from {PX4 name: value}, e.g. the PARAM_VALUEs read from a vehicle.

        Names this class does not use are ignored (a vehicle sends ~900). Missing names keep the
        v1.16 default, unless ``strict``, which raises ``KeyError`` naming them. A value that is
        not a number, or out of range, raises ``ValueError`` naming the parameter.
        """
        if not isinstance(values, Mapping):
            raise TypeError(f"values must be a mapping of PX4 parameter names, got {type(values).__name__}")
        names = cls.names()
        missing = [n for n in names if n not in values]
        if strict and missing:
            raise KeyError(f"PX4 parameters missing: {', '.join(missing)}")
        kw = {n: _finite(n, values[n]) for n in names if n in values}
        return cls(**kw)
