"""Feasibility of a Plan against a vehicle's limits, by differential flatness.

For a reference with acceleration a, jerk j and yaw rate psi_dot (ENU, g = 9.81 m/s^2 along -z),
the flat-output map of the paper's model (p'' = R e3 c + g) gives, at every sample:

- collective thrust (mass-normalised)  c = |a + g e3|                    in [thrust_min, thrust_max]
- tilt                                 angle(a + g e3, e3)               <= max_tilt
- roll/pitch body rate                 |j_perp| / c, j_perp the part of j
                                       orthogonal to n = (a + g e3) / c  <= max_body_rate
- yaw rate                             |psi_dot|                         <= max_yaw_rate
- speed (horizontal, up, down), acceleration |a|, and the geofence.

and continuity of p, v, a (and yaw) at every join between segments and at every knot inside a
segment, from the polynomials themselves (exact left and right limits, not sampled differences:
a piecewise polynomial can only jump at its knots). The drag a real vehicle adds is not modelled:
the limits should keep a margin.

Everything here is numpy on the host; ``check`` runs once per plan, before flight.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from planner.params import GRAVITY

__all__ = [
    "Geofence",
    "VehicleLimits",
    "ContinuityTolerance",
    "Violation",
    "SegmentReport",
    "FeasibilityReport",
    "check",
    "flatness_quantities",
    "Flatness",
    "GRAVITY",
]


@dataclass(frozen=True)
class Geofence:
    """A fence in the plan's coordinates (m). ``shape`` is ``cylinder`` (``max_radius`` about
    the z axis through the origin) or ``box`` (``x_min..y_max``). z in [z_min, z_max] for the
    mission windows; take-off and landing may go down to ``z_ground`` minus ``ground_slack`` (they
    start and end on the ground, and the ground under a vehicle is only known to the estimator's
    few centimetres)."""

    shape: str
    z_max: float
    z_min: float
    z_ground: float
    max_radius: float | None = None
    x_min: float | None = None
    x_max: float | None = None
    y_min: float | None = None
    y_max: float | None = None
    ground_slack: float = 0.1

    def __post_init__(self):
        if self.ground_slack < 0:
            raise ValueError(f"ground_slack must be >= 0, got {self.ground_slack}")
        if self.shape not in ("cylinder", "box"):
            raise ValueError(f"geofence shape must be cylinder or box, got {self.shape!r}")
        if self.shape == "cylinder" and not (self.max_radius and self.max_radius > 0):
            raise ValueError("a cylinder geofence needs max_radius > 0")
        if self.shape == "box" and None in (self.x_min, self.x_max, self.y_min, self.y_max):
            raise ValueError("a box geofence needs x_min, x_max, y_min, y_max")
        if not self.z_ground <= self.z_min < self.z_max:
            raise ValueError(f"need z_ground <= z_min < z_max, got {self.z_ground}, {self.z_min}, {self.z_max}")

    def horizontal_excess(self, p: np.ndarray) -> np.ndarray:
        """How far (m) each position (..., 3) is outside horizontally (<= 0 inside)."""
        if self.shape == "cylinder":
            return np.hypot(p[..., 0], p[..., 1]) - self.max_radius
        return np.max(
            np.stack([self.x_min - p[..., 0], p[..., 0] - self.x_max, self.y_min - p[..., 1], p[..., 1] - self.y_max]),
            axis=0,
        )

    def describe(self) -> str:
        h = (
            f"radius {self.max_radius:g} m"
            if self.shape == "cylinder"
            else f"x [{self.x_min:g}, {self.x_max:g}] m, y [{self.y_min:g}, {self.y_max:g}] m"
        )
        return f"{h}, z [{self.z_min:g}, {self.z_max:g}] m"


@dataclass(frozen=True)
class VehicleLimits:
    """What a reference may ask of the vehicle (SI; angles in rad; thrust mass-normalised m/s^2).

    max_speed_xy: horizontal speed. max_speed_up / max_speed_down: vertical speed (both > 0).
    max_accel: |a| of the reference. max_tilt: angle of the thrust axis from vertical.
    max_body_rate: roll/pitch rate. max_yaw_rate: |psi_dot|. max_yaw_accel: |psi_ddot| (a
    quadrotor's yaw authority is its weakest: PX4 v1.16 SIH reached 136 deg/s, and with a
    reference asking 225 deg/s^2 its yaw rate error was 26 deg/s RMS). thrust_min / thrust_max: c.
    geofence: optional :class:`Geofence` in plan coordinates.
    """

    max_speed_xy: float = math.inf
    max_speed_up: float = math.inf
    max_speed_down: float = math.inf
    max_accel: float = math.inf
    max_tilt: float = math.pi / 2
    max_body_rate: float = math.inf
    max_yaw_rate: float = math.inf
    max_yaw_accel: float = math.inf
    thrust_min: float = 0.0
    thrust_max: float = math.inf
    geofence: Geofence | None = None

    def __post_init__(self):
        for n in (
            "max_speed_xy",
            "max_speed_up",
            "max_speed_down",
            "max_accel",
            "max_tilt",
            "max_body_rate",
            "max_yaw_rate",
            "max_yaw_accel",
            "thrust_max",
        ):
            v = float(getattr(self, n))
            if math.isnan(v) or v <= 0:
                raise ValueError(f"{n} must be > 0, got {v}")
            object.__setattr__(self, n, v)
        object.__setattr__(self, "thrust_min", float(self.thrust_min))
        if not self.thrust_min < GRAVITY < self.thrust_max:
            raise ValueError(
                f"thrust limits [{self.thrust_min:g}, {self.thrust_max:g}] m/s^2 must contain hover g = {GRAVITY}"
            )
        if self.max_tilt > math.pi / 2:
            raise ValueError(f"max_tilt must be <= pi/2, got {self.max_tilt}")

    @classmethod
    def from_px4_params(cls, values: Mapping[str, float], geofence: Geofence | None = None) -> VehicleLimits:
        """From PX4 parameters (names as PX4 spells them; missing ones take v1.16 defaults via
        ``planner.params.PX4CascadeParams``): MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP,
        MPC_Z_VEL_MAX_DN (m/s), MPC_TILTMAX_AIR (deg), MC_ROLLRATE_MAX, MC_PITCHRATE_MAX,
        MC_YAWRATE_MAX (deg/s), MPC_THR_MIN, MPC_THR_MAX, MPC_THR_HOVER (normalised).

        Thrust: PX4 scales collective thrust linearly with the hover thrust, so
        c = g * MPC_THR_x / MPC_THR_HOVER. PX4 applies no acceleration limit in OFFBOARD; the
        largest |a| a reference can ask is taken as min(thrust_max - g, g tan(MPC_TILTMAX_AIR))
        (straight up, or level at full tilt)."""
        from planner.params import PX4CascadeParams

        p = PX4CascadeParams.from_mapping(values)
        tilt = math.radians(p.MPC_TILTMAX_AIR)
        c_max = GRAVITY * p.MPC_THR_MAX / p.MPC_THR_HOVER
        c_min = GRAVITY * p.MPC_THR_MIN / p.MPC_THR_HOVER
        return cls(
            max_speed_xy=p.MPC_XY_VEL_MAX,
            max_speed_up=p.MPC_Z_VEL_MAX_UP,
            max_speed_down=p.MPC_Z_VEL_MAX_DN,
            max_accel=min(c_max - GRAVITY, GRAVITY * math.tan(tilt)) if tilt < math.pi / 2 else c_max - GRAVITY,
            max_tilt=tilt,
            max_body_rate=math.radians(min(p.MC_ROLLRATE_MAX, p.MC_PITCHRATE_MAX)),
            max_yaw_rate=math.radians(p.MC_YAWRATE_MAX),
            thrust_min=c_min,
            thrust_max=c_max,
            geofence=geofence,
        )

    @classmethod
    def from_quad_params(cls, params, geofence: Geofence | None = None) -> VehicleLimits:
        """From a ``planner.params.QuadParams``: thrust [c_min, c_max], body rates rate_max
        (roll/pitch: the smaller of x, y; yaw: z), the tilt at which c_max still holds altitude
        (acos(g / c_max)) and |a| <= c_max - g. Speeds are not limited by the model (inf)."""
        c_max = float(params.c_max)
        tilt = math.acos(min(1.0, GRAVITY / c_max)) if math.isfinite(c_max) else math.pi / 2
        return cls(
            max_accel=c_max - GRAVITY if math.isfinite(c_max) else math.inf,
            max_tilt=max(tilt, 1e-6),
            max_body_rate=min(params.rate_max[0], params.rate_max[1]),
            max_yaw_rate=params.rate_max[2],
            thrust_min=max(0.0, float(params.c_min)) if math.isfinite(params.c_min) else 0.0,
            thrust_max=c_max,
            geofence=geofence,
        )

    def intersect(self, other: VehicleLimits) -> VehicleLimits:
        """The tighter of two sets of limits (the first one's geofence unless it has none)."""
        return VehicleLimits(
            max_speed_xy=min(self.max_speed_xy, other.max_speed_xy),
            max_speed_up=min(self.max_speed_up, other.max_speed_up),
            max_speed_down=min(self.max_speed_down, other.max_speed_down),
            max_accel=min(self.max_accel, other.max_accel),
            max_tilt=min(self.max_tilt, other.max_tilt),
            max_body_rate=min(self.max_body_rate, other.max_body_rate),
            max_yaw_rate=min(self.max_yaw_rate, other.max_yaw_rate),
            max_yaw_accel=min(self.max_yaw_accel, other.max_yaw_accel),
            thrust_min=max(self.thrust_min, other.thrust_min),
            thrust_max=min(self.thrust_max, other.thrust_max),
            geofence=self.geofence if self.geofence is not None else other.geofence,
        )

    def with_geofence(self, geofence: Geofence | None) -> VehicleLimits:
        return replace(self, geofence=geofence)


@dataclass(frozen=True)
class ContinuityTolerance:
    """Largest jump accepted at a knot: position m, velocity m/s, acceleration m/s^2, yaw rad.
    Loose enough for float32 plans, far below any physical step."""

    position: float = 1e-4
    velocity: float = 1e-3
    acceleration: float = 1e-2
    yaw: float = 1e-4


@dataclass(frozen=True)
class Violation:
    """One limit exceeded in one segment: first time over (s), the worst value and its time,
    and the limit, in the units named by ``unit``."""

    segment: str
    t: float
    quantity: str
    value: float
    limit: float
    unit: str
    t_worst: float

    def reason(self) -> str:
        if self.quantity.endswith("jump"):
            return (
                f"{self.segment} at t={self.t:.2f} s: {self.quantity} {self.value:.3g} "
                f"{self.unit} (plan must be continuous; tolerance {self.limit:.3g} {self.unit})"
            )
        rel = "below" if self.quantity.startswith("thrust min") else "exceeds"
        return (
            f"{self.segment} at t={self.t:.2f} s: {self.quantity} {self.value:.3g} {self.unit} "
            f"{rel} the limit {self.limit:.3g} {self.unit} (worst at t={self.t_worst:.2f} s)"
        )


@dataclass(frozen=True)
class SegmentReport:
    """Peaks over one segment (SI; angles in deg for reading)."""

    name: str
    t0: float
    t1: float
    peak_speed_xy: float
    peak_speed_up: float
    peak_speed_down: float
    peak_accel: float
    peak_tilt_deg: float
    peak_body_rate_deg_s: float
    peak_yaw_rate_deg_s: float
    thrust_min: float
    thrust_max: float
    violations: tuple[Violation, ...]

    @property
    def ok(self) -> bool:
        return not self.violations


@dataclass(frozen=True)
class FeasibilityReport:
    """Per-segment peaks and violations, and the continuity violations at joins (which carry the
    name ``a->b`` of the two segments)."""

    segments: tuple[SegmentReport, ...]
    joins: tuple[Violation, ...]
    dt: float

    @property
    def violations(self) -> tuple[Violation, ...]:
        """All violations in time order."""
        allv = [v for s in self.segments for v in s.violations] + list(self.joins)
        return tuple(sorted(allv, key=lambda v: v.t))

    @property
    def ok(self) -> bool:
        return not self.joins and all(s.ok for s in self.segments)

    def first_violation(self) -> str | None:
        """One-line reason for the earliest violation, or None if the plan is feasible."""
        v = self.violations
        return v[0].reason() if v else None

    def summary(self) -> str:
        """A few lines: one per segment with its peaks."""
        lines = []
        for s in self.segments:
            lines.append(
                f"{s.name} [{s.t0:.2f}, {s.t1:.2f}] s: speed xy {s.peak_speed_xy:.2f} up "
                f"{s.peak_speed_up:.2f} down {s.peak_speed_down:.2f} m/s, accel {s.peak_accel:.2f} "
                f"m/s^2, tilt {s.peak_tilt_deg:.1f} deg, body rate {s.peak_body_rate_deg_s:.0f} "
                f"deg/s, yaw rate {s.peak_yaw_rate_deg_s:.0f} deg/s, thrust "
                f"[{s.thrust_min:.2f}, {s.thrust_max:.2f}] m/s^2"
                + ("" if s.ok else f"  ({len(s.violations)} violation(s))")
            )
        lines += [f"join {v.reason()}" for v in self.joins]
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------
class Flatness(NamedTuple):
    """Per-sample flat-output quantities: thrust c (m/s^2), tilt (rad), roll/pitch body rate
    (rad/s) and |yaw rate| (rad/s)."""

    thrust: np.ndarray
    tilt: np.ndarray
    body_rate: np.ndarray
    yaw_rate: np.ndarray


def flatness_quantities(r: np.ndarray) -> Flatness:
    """Thrust c, tilt (rad), roll/pitch body rate (rad/s) and yaw rate of references r (n, 14)."""
    a = r[:, 6:9]
    j = r[:, 9:12]
    f = a + np.array([0.0, 0.0, GRAVITY])
    c = np.linalg.norm(f, axis=1)
    safe = np.maximum(c, 1e-9)
    n = f / safe[:, None]
    tilt = np.arccos(np.clip(n[:, 2], -1.0, 1.0))
    j_perp = j - np.sum(j * n, axis=1, keepdims=True) * n
    body_rate = np.linalg.norm(j_perp, axis=1) / safe
    return Flatness(thrust=c, tilt=tilt, body_rate=body_rate, yaw_rate=np.abs(r[:, 13]))


def _segment_times(t0: float, t1: float, dt: float) -> np.ndarray:
    n = max(1, int(math.ceil((t1 - t0) / dt - 1e-9)))
    return np.minimum(t0 + dt * np.arange(n + 1), t1)


def _over(name, times, values, limit, quantity, unit, scale=1.0, below=False) -> list[Violation]:
    bad = values < limit if below else values > limit
    if not np.any(bad):
        return []
    first = int(np.argmax(bad))
    worst = int(np.argmin(values) if below else np.argmax(values))
    return [
        Violation(
            segment=name,
            t=float(times[first]),
            quantity=quantity,
            value=float(values[worst]) * scale,
            limit=float(limit) * scale,
            unit=unit,
            t_worst=float(times[worst]),
        )
    ]


def _jumps(name: str, t: float, left: np.ndarray, right: np.ndarray, tol: ContinuityTolerance) -> list[Violation]:
    out = []
    dyaw = abs((left[12] - right[12] + math.pi) % (2 * math.pi) - math.pi)
    for quantity, value, limit, unit in (
        ("position jump", np.linalg.norm(left[0:3] - right[0:3]), tol.position, "m"),
        ("velocity jump", np.linalg.norm(left[3:6] - right[3:6]), tol.velocity, "m/s"),
        ("acceleration jump", np.linalg.norm(left[6:9] - right[6:9]), tol.acceleration, "m/s^2"),
        ("yaw jump", dyaw, tol.yaw, "rad"),
        ("yaw rate jump", abs(left[13] - right[13]), tol.velocity, "rad/s"),
    ):
        if value > limit:
            out.append(
                Violation(
                    segment=name,
                    t=float(t),
                    quantity=quantity,
                    value=float(value),
                    limit=float(limit),
                    unit=unit,
                    t_worst=float(t),
                )
            )
    return out


def _table_eval(table_rows: np.ndarray, u: float) -> np.ndarray:
    return table_rows @ (u ** np.arange(table_rows.shape[-1]))


def _yaw_accel(r: np.ndarray, times: np.ndarray) -> np.ndarray:
    """|psi_ddot| of sampled references r (n, 14) at times (n,): the yaw rate's derivative."""
    if r.shape[0] < 2:
        return np.zeros(r.shape[0])
    return np.abs(np.gradient(r[:, 13], times))


def _limit_rows(r: np.ndarray, limits: VehicleLimits, times: np.ndarray):
    """(quantity, per-sample values, limit, unit, display scale, is-a-lower-limit) for every
    vehicle limit except the geofence, of sampled references r (n, 14) at times (n,): the one list
    that both ``check`` and ``within_limits`` read."""
    q = flatness_quantities(r)
    deg = 180.0 / math.pi
    return (
        ("horizontal speed", np.hypot(r[:, 3], r[:, 4]), limits.max_speed_xy, "m/s", 1.0, False),
        ("climb speed", np.maximum(r[:, 5], 0.0), limits.max_speed_up, "m/s", 1.0, False),
        ("descent speed", np.maximum(-r[:, 5], 0.0), limits.max_speed_down, "m/s", 1.0, False),
        ("acceleration", np.linalg.norm(r[:, 6:9], axis=1), limits.max_accel, "m/s^2", 1.0, False),
        ("thrust", q.thrust, limits.thrust_max, "m/s^2", 1.0, False),
        ("thrust min", q.thrust, limits.thrust_min, "m/s^2", 1.0, True),
        ("tilt", q.tilt, limits.max_tilt, "deg", deg, False),
        ("body rate", q.body_rate, limits.max_body_rate, "deg/s", deg, False),
        ("yaw rate", q.yaw_rate, limits.max_yaw_rate, "deg/s", deg, False),
        ("yaw acceleration", _yaw_accel(r, times), limits.max_yaw_accel, "deg/s^2", deg, False),
    )


def within_limits(r: np.ndarray, limits: VehicleLimits, dt: float = 0.01) -> bool:
    """Whether every sample of the reference r (n, 14), sampled every dt s, respects every limit
    but the geofence (the same quantities as ``check``, without its report)."""
    r = np.asarray(r, np.float64)
    times = np.arange(r.shape[0]) * dt
    return all(
        bool(np.all(values >= limit if below else values <= limit))
        for _, values, limit, _, _, below in _limit_rows(r, limits, times)
    )


def check(
    plan, limits: VehicleLimits, dt: float = 0.01, tolerance: ContinuityTolerance = ContinuityTolerance()
) -> FeasibilityReport:
    """Check every segment of ``plan`` (a ``planner.plan.Plan``) against ``limits``, sampling
    each segment on its own polynomial every ``dt`` s (both ends included), and check
    continuity at every knot inside each segment and at every join between segments."""
    from planner.plan import ObjectiveTerms, Plan, PlanDiagnostics

    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    diag = PlanDiagnostics("check", 0, ObjectiveTerms(0.0, 0.0), 0.0, True)
    fence = limits.geofence
    reports = []
    ends = []  # (first row, last row) of each segment's own polynomial
    for seg in plan.segments:
        own = Plan.from_segments([seg], diag)
        times = _segment_times(seg.t0, seg.t1, dt)
        r = own.evaluate(times)
        name = seg.name
        deg = 180.0 / math.pi
        rows = _limit_rows(r, limits, times)
        v: list[Violation] = []
        for quantity, values, limit, unit, scale, below in rows:
            v += _over(name, times, values, limit, quantity, unit, scale=scale, below=below)
        q = {quantity: values for quantity, values, *_ in rows}  # the peaks' per-sample values
        if fence is not None:
            p = r[:, 0:3]
            v += _over(
                name, times, fence.horizontal_excess(p), 0.0, f"geofence horizontal excess ({fence.describe()})", "m"
            )
            v += _over(name, times, p[:, 2] - fence.z_max, 0.0, f"geofence excess above z_max {fence.z_max:g} m", "m")
            ground = name in ("takeoff", "land")
            low = fence.z_ground if ground else fence.z_min
            v += _over(
                name,
                times,
                low - p[:, 2],
                fence.ground_slack if ground else 0.0,
                f"geofence excess below z {low:g} m",
                "m",
            )
        # continuity inside the segment, at its own knots
        tab = own._table
        for k in range(1, tab.shape[0]):
            v += _jumps(name, float(own._knots[k]), _table_eval(tab[k - 1], 1.0), _table_eval(tab[k], 0.0), tolerance)
        ends.append((_table_eval(tab[0], 0.0), _table_eval(tab[-1], 1.0)))
        reports.append(
            SegmentReport(
                name=name,
                t0=seg.t0,
                t1=seg.t1,
                peak_speed_xy=float(q["horizontal speed"].max()),
                peak_speed_up=float(q["climb speed"].max()),
                peak_speed_down=float(q["descent speed"].max()),
                peak_accel=float(q["acceleration"].max()),
                peak_tilt_deg=float(q["tilt"].max() * deg),
                peak_body_rate_deg_s=float(q["body rate"].max() * deg),
                peak_yaw_rate_deg_s=float(q["yaw rate"].max() * deg),
                thrust_min=float(q["thrust"].min()),
                thrust_max=float(q["thrust"].max()),
                violations=tuple(sorted(v, key=lambda x: x.t)),
            )
        )
    joins: list[Violation] = []
    for i in range(1, len(plan.segments)):
        a, b = plan.segments[i - 1], plan.segments[i]
        joins += _jumps(f"{a.name}->{b.name}", b.t0, ends[i - 1][1], ends[i][0], tolerance)
    return FeasibilityReport(segments=tuple(reports), joins=tuple(joins), dt=dt)
