"""PX4 v1.16 EKF2's position error against SIH's ground truth, measured from real ULogs, and the
parameters of sim_link's estimate-error model (``sim_link.estimator``) fitted to it.

    .venv/bin/python tests/px4_estimate_error.py [ULOG ...]

Without arguments it reads the two flights of ``../shared/px4-flights`` (``abort_reset``,
``full_flight``). Not a pytest test (no PX4 data in CI); it prints the table and the fit.

What is compared, and in which frame (all NED, metres: x north, y east, z down):

- the estimate: ``vehicle_local_position`` x, y, z (EKF2, in EKF2's local frame, whose origin is
  ``ref_lat/ref_lon/ref_alt``, set once when GNSS is first fused);
- the truth: ``vehicle_local_position_groundtruth`` x, y, z (SIH), in SIH's own local frame, whose
  origin (its ``ref_lat/ref_lon/ref_alt``) is not EKF2's (0.33 m north and 0.53 m in altitude apart
  in ``full_flight``). The truth is taken to geodetic about SIH's origin and back to NED about
  EKF2's (``groundstation.wire.frames``, PX4's azimuthal equidistant projection): the truth in the
  estimate's own frame, as sim_link's truth log has it (one frame there). The error is
  e = estimate - truth, interpolated (linearly) onto the truth's 50 Hz samples, each topic at its
  ``timestamp_sample``. The raw difference of the two topics' x, y, z (two origins) is printed too.

Phases, from PX4's own messages and SIH's truth:

- ``ground``: "Ready for takeoff!" (EKF2 initialised, its boot resets done) -> lift-off (the truth
  3 cm above the floor; PX4's "Takeoff detected" comes 1.1-1.2 s earlier, while the motors spool up);
- ``air``: lift-off -> touchdown (the truth back within 3 cm of its resting height);
- ``touchdown``: touchdown -> "Landing detected" (on the floor, PX4's land detector not yet sure);
- ``landed``: "Landing detected" -> the end of the log (PX4 stops logging at disarm + ~1 s).

Statistics per flight, phase and axis: mean (the bias over the phase), std, RMS, max |e|, drift (the
slope of a straight-line fit, m/s), and the autocorrelation time tau_ac (the first lag at which the
autocorrelation of the de-meaned error falls below 1/e; an estimate over a phase of a few tens of
seconds, biased short when tau_ac is not much shorter than the phase).

Then ``fit`` (each number's rule is in sim_link.estimator's docstring, with the values it gives),
the fitted values beside ``EstimatorConfig``'s defaults, and ``validate``: the same statistics of
sim_link's own model (``EstimatorErrors``) run through each flight's timeline, median and 10-90 %
over ``--seeds`` seeds, beside PX4's. A default that no longer matches the fit shows there.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from groundstation.wire.frames import geodetic_to_ned, ned_to_geodetic

FLIGHTS = Path(__file__).resolve().parents[2] / "shared" / "px4-flights"
DEFAULT_LOGS = [FLIGHTS / "abort_reset" / "px4.ulg", FLIGHTS / "full_flight" / "px4.ulg"]
PHASES = ("ground", "air", "touchdown", "landed")
AXES = ("N", "E", "D")
TOUCHDOWN_TOL_M = 0.03


def _message_time(ulog, text: str) -> float | None:
    for m in ulog.logged_messages:
        if text in m.message:
            return m.timestamp * 1e-6
    return None


def load(path: Path) -> dict:
    """One ULog -> time base (s since boot), error e (n, 3) NED m, raw difference, phase bounds."""
    from pyulog import ULog

    u = ULog(str(path), ["vehicle_local_position", "vehicle_local_position_groundtruth"])
    est = u.get_dataset("vehicle_local_position").data
    gt = u.get_dataset("vehicle_local_position_groundtruth").data
    t_est = est["timestamp_sample"] * 1e-6
    t_gt = gt["timestamp_sample"] * 1e-6
    ref_ok = np.isfinite(est["ref_lat"]) & (est["xy_global"] > 0) & (est["z_global"] > 0)
    refs = {(est["ref_lat"][i], est["ref_lon"][i], est["ref_alt"][i]) for i in np.nonzero(ref_ok)[0]}
    if len(refs) != 1:
        raise SystemExit(f"{path}: EKF2's origin moved ({len(refs)} origins); the comparison assumes one")
    (e_lat, e_lon, e_alt) = refs.pop()
    g_ref = (float(gt["ref_lat"][0]), float(gt["ref_lon"][0]), float(gt["ref_alt"][0]))
    truth_sih = np.column_stack([gt["x"], gt["y"], gt["z"]]).astype(float)
    truth = np.array([geodetic_to_ned(*ned_to_geodetic(p, *g_ref), e_lat, e_lon, e_alt) for p in truth_sih])
    t0 = t_est[np.argmax(ref_ok)]
    keep = (t_gt >= t0) & (t_gt <= t_est[-1])
    t = t_gt[keep]
    p_est = np.column_stack([np.interp(t, t_est, est[k].astype(float)) for k in ("x", "y", "z")])
    e = p_est - truth[keep]
    raw = p_est - truth_sih[keep]

    full = ULog(str(path), [])
    t_ready = _message_time(full, "Ready for takeoff")
    t_takeoff = _message_time(full, "Takeoff detected")
    t_landed = _message_time(full, "Landing detected")
    tt = truth[keep]
    z_floor = tt[t <= t_takeoff, 2].mean() if t_takeoff is not None else tt[0, 2]  # on the floor before
    z_rest = tt[-1, 2]  # the truth at rest at the end (after landing)
    t_lift = t_touch = None
    if t_takeoff is not None:
        up = (t >= t_takeoff) & (tt[:, 2] < z_floor - TOUCHDOWN_TOL_M)
        if up.any():
            t_lift = float(t[np.argmax(up)])
            down = (t > t_lift + 1.0) & (tt[:, 2] > z_rest - TOUCHDOWN_TOL_M)
            if down.any():
                t_touch = float(t[np.argmax(down)])
    bounds = {
        "ground": (t_ready, t_lift),
        "air": (t_lift, t_touch),
        "touchdown": (t_touch, t_landed),
        "landed": (t_landed, float(t[-1])),
    }
    return {
        "name": path.parent.name,
        "t": t,
        "e": e,
        "raw": raw,
        "origin_offset": geodetic_to_ned(*g_ref, e_lat, e_lon, e_alt),
        "bounds": bounds,
        "dt": float(np.median(np.diff(t))),
        "events": {
            "ready": t_ready,
            "takeoff_detected": t_takeoff,
            "liftoff": t_lift,
            "touchdown": t_touch,
            "landing_detected": t_landed,
        },
    }


def autocorr_time(x: np.ndarray, dt: float) -> float:
    """First lag (s) where the autocorrelation of de-meaned x falls below 1/e (nan if it never does)."""
    x = x - x.mean()
    n = len(x)
    if n < 4 or not np.any(x):
        return float("nan")
    f = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n]
    ac = ac / ac[0]
    below = np.nonzero(ac < 1.0 / math.e)[0]
    if not len(below):
        return float("nan")
    k = below[0]  # interpolate between k-1 and k
    a0, a1 = ac[k - 1], ac[k]
    return float((k - 1 + (a0 - 1.0 / math.e) / (a0 - a1)) * dt)


def phase_stats(flight: dict, phase: str, series: str = "e") -> dict | None:
    a, b = flight["bounds"][phase]
    if a is None or b is None or b - a < 1.0:
        return None
    t = flight["t"]
    m = (t >= a) & (t < b)
    e = flight[series][m]
    tm = t[m]
    out = {"t0": a, "t1": b, "n": int(m.sum())}
    for i, ax in enumerate(AXES):
        x = e[:, i]
        slope = float(np.polyfit(tm - tm[0], x, 1)[0])
        out[ax] = {
            "mean": float(x.mean()),
            "std": float(x.std()),
            "rms": float(np.sqrt(np.mean(x**2))),
            "max": float(np.max(np.abs(x))),
            "drift": slope,
            "tau": autocorr_time(x, flight["dt"]),
            "first": float(x[0]),
            "last": float(x[-1]),
        }
    return out


def table(flights: list[dict], series: str = "e") -> list[str]:
    lines = [
        f"{'flight':12s} {'phase':9s} {'span s':>13s} {'ax':2s} {'mean':>7s} {'std':>6s} {'rms':>6s}"
        f" {'max':>6s} {'drift m/s':>9s} {'tau_ac s':>8s} {'first':>7s} {'last':>7s}"
    ]
    for f in flights:
        for ph in PHASES:
            s = phase_stats(f, ph, series)
            if s is None:
                continue
            for ax in AXES:
                a = s[ax]
                lines.append(
                    f"{f['name']:12s} {ph:9s} {s['t0']:6.2f}-{s['t1']:6.2f} {ax:2s} {a['mean']:+7.3f} {a['std']:6.3f}"
                    f" {a['rms']:6.3f} {a['max']:6.3f} {a['drift']:+9.4f} {a['tau']:8.2f} {a['first']:+7.3f}"
                    f" {a['last']:+7.3f}"
                )
    return lines


# ------------------------------------------------------------------------------------- the fit
# sim_link's model per axis (sim_link.estimator): e = b + x + s, b ~ N(0, sigma_b^2) drawn at boot,
# x a first-order Gauss-Markov process (tau, sigma) whose parameters are those of the regime
# (``ground``: from boot to the first lift-off; ``air``: from then on), s the vertical excursion
# after a touchdown. The horizontal axes N and E share one set of parameters, D has its own.
VARIOGRAM_LAGS_S = (0.3, 6.0)  # the lags of the semivariogram fit (when the crossing cannot be met)
TAU_MAX_S = 100.0
GROUPS = {"xy": (0, 1), "z": (2,)}


def _segments(flights: list[dict], phase: str, axes) -> list[np.ndarray]:
    out = []
    for f in flights:
        a, b = f["bounds"][phase]
        if a is None or b is None:
            continue
        m = (f["t"] >= a) & (f["t"] < b)
        out += [f["e"][m, i] for i in axes]
    return out


def _variogram(segs: list[np.ndarray], dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The pooled semivariogram V(L) = E[(e(t+L) - e(t))^2] / 2 at lags L (s): it needs no mean,
    so the bias b drops out, and a window of finite length does not bias it."""
    t_max = min(VARIOGRAM_LAGS_S[1], min(len(x) for x in segs) * dt / 2)
    lags = np.arange(VARIOGRAM_LAGS_S[0], t_max + 1e-9, 0.1)
    v = []
    for lag in lags:
        k = int(round(lag / dt))
        num = sum(0.5 * float(np.sum((x[k:] - x[:-k]) ** 2)) for x in segs)
        v.append(num / sum(len(x) - k for x in segs))
    return lags, np.array(v)


def _tau_for(lags: np.ndarray, v: np.ndarray, sigma2: float) -> float:
    """The time constant whose Gauss-Markov semivariogram sigma^2 (1 - exp(-L/tau)), with the
    stationary variance sigma^2 given, fits V best (least squares over a log grid of tau)."""
    taus = np.geomspace(0.1, 100.0, 2000)
    resid = [float(np.sum((v - sigma2 * (1 - np.exp(-lags / tau))) ** 2)) for tau in taus]
    return float(taus[int(np.argmin(resid))])


def _expected_acf(n: int, tau: float, dt: float) -> np.ndarray:
    """E[autocovariance] / sigma^2 of a Gauss-Markov process (tau) sampled n times at dt, after
    removing the sample's own mean as ``autocorr_time`` does (exact, O(n))."""
    phi = math.exp(-dt / tau)
    i = np.arange(n)
    c = phi**i  # C(k) / sigma^2
    a = ((1 - phi ** (i + 1)) + (1 - phi ** (n - i))) / (1 - phi) - 1.0  # sum_l C(i - l)
    a /= n
    b = a.mean()
    ca = np.concatenate([[0.0], np.cumsum(a)])
    k = np.arange(n)
    # sum_{i < n-k} (a_i + a_{i+k}) = ca[n-k] + (ca[n] - ca[k])
    return ((n - k) * c - (ca[n - k] + ca[n] - ca[k]) + (n - k) * b) / n


def _crossing(ac: np.ndarray, dt: float) -> float:
    ac = ac / ac[0]
    below = np.nonzero(ac < 1.0 / math.e)[0]
    if not len(below):
        return float("nan")
    k = below[0]
    return float((k - 1 + (ac[k - 1] - 1.0 / math.e) / (ac[k - 1] - ac[k])) * dt)


def _tau_from_crossings(segs: list[np.ndarray], dt: float) -> float | None:
    """The time constant whose expected 1/e crossing of the de-meaned autocorrelation, over windows
    as long as these, averages what the segments show (the crossing of a short window is shorter
    than tau: this undoes that). None when no tau reaches it (a trend rather than a process)."""
    want = float(np.mean([autocorr_time(x, dt) for x in segs]))

    def got(tau):
        return float(np.mean([_crossing(_expected_acf(len(x), tau, dt), dt) for x in segs]))

    lo, hi = 0.05, TAU_MAX_S
    if got(hi) < want:
        return None
    for _ in range(50):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if got(mid) < want else (lo, mid)
    return math.sqrt(lo * hi)


def _mean_fraction(n: int, tau: float, dt: float) -> float:
    """Var(window mean) / sigma^2 for a Gauss-Markov process sampled n times at dt: how much of
    the process survives in a phase's mean (which is otherwise taken for the bias)."""
    phi = math.exp(-dt / tau)
    k = np.arange(1, n)
    return float((n + 2 * np.sum((n - k) * phi**k)) / n**2)


def fit(flights: list[dict]) -> dict:
    """sim_link's EstimatorConfig parameters from the flights (see the module docstring of
    sim_link.estimator for the meaning of each)."""
    dt = flights[0]["dt"]
    out: dict[str, float] = {}
    for g, axes in GROUPS.items():
        ground, air = _segments(flights, "ground", axes), _segments(flights, "air", axes)
        ms_g = float(np.mean(np.concatenate(ground) ** 2))  # about the truth: bias + process
        ms_a = float(np.mean(np.concatenate(air) ** 2))
        means2 = float(np.mean([x.mean() ** 2 for x in ground]))
        lg, vg = _variogram(ground, dt)
        la, va = _variogram(air, dt)
        # E[ms] = sb2 + s2 and E[mean^2] = sb2 + frac * s2 (frac: the process's share in a phase
        # mean, from tau). tau from the autocorrelation's 1/e crossing (window-corrected), else
        # from the semivariogram given s2.
        tau_g = _tau_from_crossings(ground, dt)
        sb2 = 0.0
        for _ in range(20):
            s2 = ms_g - sb2
            tau = tau_g if tau_g is not None else _tau_for(lg, vg, s2)
            frac = float(np.mean([_mean_fraction(len(x), tau, dt) for x in ground]))
            sb2 = max(0.0, (means2 - frac * ms_g) / (1.0 - frac))
        s2 = ms_g - sb2
        s2_air = max(ms_a - sb2, 1e-12)
        tau_a = _tau_from_crossings(air, dt)
        out[f"bias_{g}_m"] = math.sqrt(sb2)
        out[f"ground_{g}_std_m"] = math.sqrt(s2)
        out[f"ground_{g}_tau_s"] = tau_g if tau_g is not None else _tau_for(lg, vg, s2)
        out[f"air_{g}_std_m"] = math.sqrt(s2_air)
        out[f"air_{g}_tau_s"] = tau_a if tau_a is not None else _tau_for(la, va, s2_air)
        out[f"_{g}_tau_from"] = (
            "crossing" if tau_g is not None else "variogram",
            "crossing" if tau_a is not None else "variogram",
        )
    td_std, td_rate, per_flight = fit_touchdown(flights)
    out["touchdown_z_std_m"] = td_std
    out["touchdown_z_rate_mps"] = td_rate
    out["_touchdown_steps_m"] = per_flight
    return out


def fit_touchdown(flights: list[dict]) -> tuple[float, float, list[tuple[float, float, bool]]]:
    """The vertical excursion after touchdown, per flight: D error = e0 + ramp, the ramp going at
    ``rate`` (m/s) to ``step`` (m) and staying there, e0 the error over the 0.5 s before the
    touchdown (least squares over a grid, from touchdown to the end of the log). A step not reached
    when the log ends is only a lower bound (``censored``), taken as the value at the end.
    Returns (RMS of the steps, mean rate, [(step, rate, censored) per flight])."""
    rates = np.linspace(0.01, 1.0, 199)
    per = []
    for f in flights:
        t_td = f["events"]["touchdown"]
        if t_td is None:
            continue
        t, z = f["t"], f["e"][:, 2]
        e0 = float(z[(t >= t_td - 0.5) & (t < t_td)].mean())
        m = t >= t_td
        tt, zz = t[m] - t_td, z[m] - e0
        sign = 1.0 if zz[-1] >= 0 else -1.0
        steps = np.linspace(0.05, 3.0, 296)
        model = np.minimum(rates[:, None, None] * tt[None, None, :], steps[None, :, None])
        r = np.sum((sign * model - zz) ** 2, axis=2)
        i, j = np.unravel_index(int(np.argmin(r)), r.shape)
        rate, step = float(rates[i]), float(steps[j])
        censored = step / rate >= tt[-1] - 0.5  # the plateau would start after the log's end
        if censored:
            step = abs(float(zz[-1]))
        per.append((sign * step, rate, bool(censored)))
    return float(np.sqrt(np.mean([s_ * s_ for s_, _, _ in per]))), float(np.mean([r_ for _, r_, _ in per])), per


def simulate(flight: dict, cfg, seed: int) -> dict:
    """sim_link's model (sim_link.estimator.EstimatorErrors) through one flight's timeline (on the
    floor until the lift-off, airborne until the touchdown, on the floor after), sampled at the
    flight's own truth times: a flight-like dict that ``phase_stats`` reads as it reads PX4's.
    The model is in ENU; its error is taken to NED by the project's one conversion."""
    from groundstation.wire.frames import enu_to_ned
    from sim_link.estimator import EstimatorErrors

    ev = flight["events"]
    est = EstimatorErrors(cfg, seed)
    n = int(round(flight["t"][-1] / est.dt)) + 1
    e = np.empty((n, 3))
    for k in range(n):
        t = k * est.dt
        est.update(t, False, ev["liftoff"] <= t < ev["touchdown"])
        e[k] = est.position
    tk = np.arange(n) * est.dt
    return dict(flight, e=enu_to_ned(np.column_stack([np.interp(flight["t"], tk, e[:, i]) for i in range(3)])))


def validate(flights: list[dict], cfg, seeds: int = 100) -> list[str]:
    """PX4's statistics per flight, phase and axis group next to the model's over the same windows
    (median and 10-90 % range over ``seeds`` seeds): what the defaults reproduce, and what not."""
    keys = ("mean", "std", "rms", "max", "tau")
    lines = [f"{'flight':12s} {'phase':9s} {'axes':4s} " + " ".join(f"{k + ' px4 | model':>27s}" for k in keys)]
    for f in flights:
        runs = [simulate(f, cfg, s) for s in range(seeds)]
        for ph in PHASES:
            px = phase_stats(f, ph)
            if px is None:
                continue
            ms = [phase_stats(r, ph) for r in runs]
            for g, axes in (("xy", ("N", "E")), ("z", ("D",))):
                cells = []
                for k in keys:
                    p = np.mean([abs(px[a][k]) if k == "mean" else px[a][k] for a in axes])
                    v = [np.mean([abs(m[a][k]) if k == "mean" else m[a][k] for a in axes]) for m in ms]
                    lo, med, hi = np.nanpercentile(v, [10, 50, 90])
                    cells.append(f"{p:6.3f} | {med:6.3f} [{lo:5.3f}-{hi:5.3f}]")
                lines.append(f"{f['name']:12s} {ph:9s} {g:4s} " + " ".join(f"{c:>27s}" for c in cells))
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ulog", nargs="*", type=Path, default=DEFAULT_LOGS)
    ap.add_argument("--seeds", type=int, default=100, help="seeds of the model's check against the flights")
    args = ap.parse_args(argv)
    flights = [load(p) for p in args.ulog]
    for f in flights:
        b = f["bounds"]
        print(
            f"{f['name']}: SIH's origin in EKF2's frame {np.round(f['origin_offset'], 3)} m NED;"
            + "".join(f" {k} {v[0]:.2f}-{v[1]:.2f} s" for k, v in b.items() if None not in v)
            + "; "
            + ", ".join(f"{k} {v:.2f}" for k, v in f["events"].items() if v is not None)
        )
    print("\nerror e = estimate - truth (truth in EKF2's frame), NED m; drift m/s; tau_ac s")
    print("\n".join(table(flights)))
    print("\nraw difference of the topics' x, y, z (two origins), for comparison")
    print("\n".join(table(flights, "raw")))
    from sim_link.config import EstimatorConfig

    p = fit(flights)
    d = EstimatorConfig()
    print(
        "\nfitted (sim_link.config.EstimatorConfig; ENU = NED up to the sign of z, which the model does not care about)"
    )
    print(f"{'key':20s} {'fit':>8s} {'default':>8s}")
    for k, v in p.items():
        if not k.startswith("_"):
            print(f"{k:20s} {v:8.3f} {getattr(d, k, float('nan')):8.3f}")
    print(
        "touchdown ramps per flight (D): "
        + ", ".join(
            f"{f['name']} {st:+.2f} m{' (or more: not reached when the log ends)' if c else ''} at {r:.3f} m/s"
            for f, (st, r, c) in zip(flights, p["_touchdown_steps_m"])
        )
    )
    print(
        "tau from: " + ", ".join(f"{g} ground {p[f'_{g}_tau_from'][0]}, air {p[f'_{g}_tau_from'][1]}" for g in GROUPS)
    )
    print(f"\nPX4 against sim_link's model with the defaults ({args.seeds} seeds; |mean|, xy the mean of N and E)")
    print("\n".join(validate(flights, d, args.seeds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
