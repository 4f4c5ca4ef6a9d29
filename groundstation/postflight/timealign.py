"""Vehicle clock -> ground-station clock, from the TIMESYNC exchange the recorder logged.

Two clocks meet in a flight log: the ground station's monotonic clock (every record's receive or
send time) and the vehicle's boot clock (ODOMETRY ``time_usec``, ATTITUDE_TARGET ``time_boot_ms``
...). To compare the reference sent at ground time t with where the vehicle was at that same
instant, the vehicle's timestamps are mapped to ground time with the clock offset

    theta(t) = t_vehicle - t_ground          (at one physical instant; s)

estimated from MAVLink TIMESYNC (the recorder logs it both ways with receive times):

* round trips WE started: we send (tc1 = 0, ts1 = our monotonic ns at send, s); the vehicle answers
  (tc1 = its clock at reception, c; ts1 echoed); we receive it at r. Then
  c - r <= theta <= c - s, and the midpoint estimate theta = c - (s + r) / 2 is off by at most
  half the round trip RTT = r - s (exactly right when both directions take equally long).
* requests the VEHICLE started (tc1 = 0, ts1 = its clock at send, a), received by us at b: one-way,
  so only the bound theta >= a - b. They are used as a consistency check, never as the estimate.

Robustness (min-RTT filter): queueing only ever adds delay, so the round trips with the smallest
RTT carry the least error. The log is cut into bins of ``bin_s``; in each the sample of least RTT
is kept, and among those only the ones whose RTT is within ``rtt_factor`` times the flight's
smallest RTT (plus ``rtt_slack_s``). A line theta(t) = theta_0 + drift (t - t_mid) is fitted to them
with iterative rejection of outliers; if the line does not explain them to within the error bound
(a clock that stepped, e.g. a simulator falling behind real time), the bin estimates are linearly
interpolated instead (``model = "piecewise"``). The result says which model it used, the
residuals, the RTT figures and the one-way link latency estimate RTT_min / 2.

No TIMESYNC round trip in the log: ``AlignmentError`` (the caller reports it; nothing here
silently substitutes receive times).

Pure numpy; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class AlignmentError(ValueError):
    """The clocks cannot be aligned from the log (one-line reason)."""


@dataclass(frozen=True)
class RoundTrips:
    """TIMESYNC round trips we started, ground-station seconds (s send, r receive) and the
    vehicle's stamp c at its reception (vehicle seconds). Shapes (n,)."""

    s: np.ndarray
    c: np.ndarray
    r: np.ndarray

    def __post_init__(self):
        for name in ("s", "c", "r"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float).reshape(-1))
        if not (self.s.shape == self.c.shape == self.r.shape):
            raise ValueError("RoundTrips needs s, c, r of one length")

    @property
    def rtt(self) -> np.ndarray:
        return self.r - self.s

    @property
    def offset(self) -> np.ndarray:
        """Midpoint estimates theta = c - (s + r) / 2."""
        return self.c - 0.5 * (self.s + self.r)

    @property
    def t_mid(self) -> np.ndarray:
        return 0.5 * (self.s + self.r)


@dataclass(frozen=True)
class OneWay:
    """TIMESYNC requests the vehicle started: its send stamp a (vehicle s), our receive time b."""

    a: np.ndarray
    b: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "a", np.asarray(self.a, dtype=float).reshape(-1))
        object.__setattr__(self, "b", np.asarray(self.b, dtype=float).reshape(-1))
        if self.a.shape != self.b.shape:
            raise ValueError("OneWay needs a, b of one length")


@dataclass(frozen=True)
class AlignConfig:
    """bin_s: width of the min-RTT bins [s]; rtt_factor, rtt_slack_s: bins whose best RTT exceeds
    rtt_factor * min RTT + rtt_slack_s are dropped; max_rtt_s: round trips longer than this are
    not TIMESYNC answers to our requests (or hopelessly queued) and are ignored; reject_sigma:
    outlier rejection of the line fit, in robust standard deviations."""

    bin_s: float = 2.0
    rtt_factor: float = 3.0
    rtt_slack_s: float = 0.002
    max_rtt_s: float = 2.0
    reject_sigma: float = 4.0

    def __post_init__(self):
        if not (self.bin_s > 0 and self.rtt_factor >= 1 and self.rtt_slack_s >= 0 and self.max_rtt_s > 0):
            raise ValueError("AlignConfig needs bin_s > 0, rtt_factor >= 1, rtt_slack_s >= 0, max_rtt_s > 0")


@dataclass(frozen=True)
class ClockAlignment:
    """theta(t_ground) = t_vehicle - t_ground, as a line (``model = "line"``: theta0 at t_ref plus
    drift) or piecewise linear through ``knots_t``/``knots_theta`` (``"piecewise"``).

    rtt_*: round-trip figures of all valid round trips [s]; latency_s: one-way link latency
    estimate RTT_min / 2 [s]; residual_max_s: largest |theta_bin - model| over the kept bins;
    error_bound_s: half the largest RTT among the kept bins (the midpoint's worst case);
    one_way_violation_s: how far the model breaks the one-way bound theta >= a - b (0 when
    consistent; a positive value means the estimate is suspect by that much)."""

    model: str
    theta0: float
    t_ref: float
    drift: float
    knots_t: tuple[float, ...]
    knots_theta: tuple[float, ...]
    n_round_trips: int
    n_used: int
    rtt_min_s: float
    rtt_median_s: float
    rtt_p95_s: float
    rtt_max_s: float
    latency_s: float
    residual_max_s: float
    error_bound_s: float
    n_one_way: int
    one_way_violation_s: float

    def theta(self, t_ground) -> np.ndarray:
        """Offset t_vehicle - t_ground at ground times (array)."""
        t = np.asarray(t_ground, dtype=float)
        if self.model == "line":
            return self.theta0 + self.drift * (t - self.t_ref)
        return np.interp(t, np.asarray(self.knots_t), np.asarray(self.knots_theta))

    def to_ground(self, t_vehicle) -> np.ndarray:
        """Ground-station time of vehicle timestamps: t_g with t_g + theta(t_g) = t_vehicle.
        Solved by two fixed-point steps (theta changes by far less than 1e-3 per second)."""
        tv = np.asarray(t_vehicle, dtype=float)
        tg = tv - self.theta(tv - self.theta0)
        tg = tv - self.theta(tg)
        return tv - self.theta(tg)

    def to_dict(self) -> dict:
        return {
            "model": self.model,
            "offset_s": self.theta0,
            "offset_at_ground_time_s": self.t_ref,
            "drift_ppm": self.drift * 1e6,
            "round_trips": self.n_round_trips,
            "used": self.n_used,
            "rtt_min_ms": self.rtt_min_s * 1e3,
            "rtt_median_ms": self.rtt_median_s * 1e3,
            "rtt_p95_ms": self.rtt_p95_s * 1e3,
            "rtt_max_ms": self.rtt_max_s * 1e3,
            "latency_one_way_ms": self.latency_s * 1e3,
            "residual_max_ms": self.residual_max_s * 1e3,
            "error_bound_ms": self.error_bound_s * 1e3,
            "one_way_samples": self.n_one_way,
            "one_way_violation_ms": self.one_way_violation_s * 1e3,
            "knots": len(self.knots_t),
        }


def _min_rtt_bins(rt: RoundTrips, cfg: AlignConfig) -> np.ndarray:
    """Indices of the least-RTT round trip in each bin of cfg.bin_s, filtered by RTT."""
    tm = rt.t_mid
    rtt = rt.rtt
    bins = np.floor((tm - tm.min()) / cfg.bin_s).astype(int)
    order = np.lexsort((rtt, bins))  # by bin, then by RTT
    first = np.r_[True, bins[order][1:] != bins[order][:-1]]
    best = order[first]
    limit = cfg.rtt_factor * rtt.min() + cfg.rtt_slack_s
    return best[rtt[best] <= limit]


def _robust_line(t: np.ndarray, y: np.ndarray, sigma: float) -> tuple[float, float, float, np.ndarray]:
    """(theta0 at t_ref, drift, t_ref, kept mask): least squares with iterative rejection beyond
    sigma robust standard deviations (1.4826 MAD, floored at 50 us)."""
    keep = np.ones(t.shape, bool)
    t_ref = float(np.mean(t))
    a, b = float(np.median(y)), 0.0
    for _ in range(5):
        tk, yk = t[keep] - t_ref, y[keep]
        if keep.sum() >= 3 and np.ptp(tk) > 0:
            b, a = np.polyfit(tk, yk, 1)
        else:
            a, b = float(np.median(yk)), 0.0
        res = y - (a + b * (t - t_ref))
        scale = max(1.4826 * float(np.median(np.abs(res[keep] - np.median(res[keep])))), 5e-5)
        new = np.abs(res) <= sigma * scale
        if new.sum() < max(1, min(3, len(t))) or np.array_equal(new, keep):
            break
        keep = new
    return float(a), float(b), t_ref, keep


def estimate(rt: RoundTrips, one_way: OneWay | None = None, config: AlignConfig = AlignConfig()) -> ClockAlignment:
    """The clock alignment from logged TIMESYNC exchanges (see the module docstring)."""
    valid = np.isfinite(rt.s) & np.isfinite(rt.c) & np.isfinite(rt.r) & (rt.rtt >= 0) & (rt.rtt <= config.max_rtt_s)
    if not valid.any():
        raise AlignmentError(
            "cannot align the vehicle clock: no TIMESYNC round trip in the log "
            f"({len(rt.s)} answers, none with 0 <= RTT <= {config.max_rtt_s:g} s)"
        )
    rt = RoundTrips(rt.s[valid], rt.c[valid], rt.r[valid])
    rtt = rt.rtt
    idx = _min_rtt_bins(rt, config)
    tb, yb, eb = rt.t_mid[idx], rt.offset[idx], 0.5 * rtt[idx]
    theta0, drift, t_ref, keep = _robust_line(tb, yb, config.reject_sigma)
    res = yb - (theta0 + drift * (tb - t_ref))
    bound = float(eb.max())
    tol = max(bound, 5e-4)
    if np.all(np.abs(res[keep]) <= tol) and keep.sum() >= max(1, len(tb) // 2):
        model, kt, ky = "line", (), ()
        resid = float(np.abs(res[keep]).max())
        n_used = int(keep.sum())
    else:
        # The clock stepped or drifts non-linearly: follow the bins themselves.
        model, kt, ky = "piecewise", tuple(map(float, tb)), tuple(map(float, yb))
        resid = float(np.abs(res).max())
        n_used = len(tb)
    out = ClockAlignment(
        model=model,
        theta0=theta0,
        t_ref=t_ref,
        drift=drift,
        knots_t=kt,
        knots_theta=ky,
        n_round_trips=int(len(rtt)),
        n_used=n_used,
        rtt_min_s=float(rtt.min()),
        rtt_median_s=float(np.median(rtt)),
        rtt_p95_s=float(np.percentile(rtt, 95)),
        rtt_max_s=float(rtt.max()),
        latency_s=0.5 * float(rtt.min()),
        residual_max_s=resid,
        error_bound_s=bound,
        n_one_way=0,
        one_way_violation_s=0.0,
    )
    if one_way is not None and len(one_way.a):
        ok = np.isfinite(one_way.a) & np.isfinite(one_way.b)
        a, b = one_way.a[ok], one_way.b[ok]
        if len(a):
            # theta(b') >= a - b at the send instant b' <= b; theta varies slowly, evaluate at b.
            viol = float(np.max((a - b) - out.theta(b)))
            out = _replace(out, n_one_way=int(len(a)), one_way_violation_s=max(0.0, viol))
    return out


def _replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)


def synthetic_exchange(
    theta: float,
    n: int,
    *,
    period_s: float = 1.0,
    up_s: float = 0.002,
    down_s: float = 0.002,
    jitter_s: float = 0.0,
    drift: float = 0.0,
    t_start: float = 100.0,
    seed: int = 0,
) -> tuple[RoundTrips, OneWay]:
    """A TIMESYNC exchange between a ground clock and a vehicle clock t_v = t_g + theta + drift
    (t_g - t_start), with one-way delays up_s (ground -> vehicle) and down_s plus exponential
    queueing jitter of mean jitter_s on each leg (seeded). For tests and the bench."""
    rng = np.random.default_rng(seed)
    s = t_start + period_s * np.arange(n)
    up = up_s + rng.exponential(jitter_s, n) if jitter_s > 0 else np.full(n, up_s)
    down = down_s + rng.exponential(jitter_s, n) if jitter_s > 0 else np.full(n, down_s)
    arrive = s + up
    c = arrive + theta + drift * (arrive - t_start)
    r = arrive + down
    # The vehicle's own requests, half a period later.
    send_g = s + 0.5 * period_s
    a = send_g + theta + drift * (send_g - t_start)
    b = send_g + (down_s + (rng.exponential(jitter_s, n) if jitter_s > 0 else 0.0))
    return RoundTrips(s=s, c=c, r=r), OneWay(a=a, b=b)


def describe(al: ClockAlignment) -> str:
    """One line for the report."""
    d = al.to_dict()
    extra = "" if al.model == "line" else f", piecewise through {d['knots']} bins (clock not linear)"
    return (
        f"offset vehicle - ground {al.theta0:+.6f} s, drift {d['drift_ppm']:+.1f} ppm{extra}; "
        f"RTT min/median/p95 {d['rtt_min_ms']:.2f}/{d['rtt_median_ms']:.2f}/{d['rtt_p95_ms']:.2f} ms "
        f"over {al.n_round_trips} round trips ({al.n_used} used); "
        f"one-way latency ~{d['latency_one_way_ms']:.2f} ms; "
        f"alignment error <= {d['error_bound_ms']:.2f} ms"
        + (
            f"; WARNING: the vehicle's own TIMESYNC stamps contradict it by up to "
            f"{d['one_way_violation_ms']:.2f} ms "
            f"(its clock jitters beyond the round-trip bound: a loaded simulator?)"
            if al.one_way_violation_s > al.error_bound_s
            else ""
        )
    )
