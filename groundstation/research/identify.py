"""The PX4 emulation against SIH's ground truth: ``groundstation identify``.

The question: given exactly what PX4's controller received and saw, does the emulation (the
planner's closed loop: planner.px4_cascade on planner.quadrotor, the code sim_link flies) fly where
PX4's SIH vehicle flew? For each flight folder with ``flight.mcap`` and PX4's ``px4.ulg``:

- the setpoints as sent (flight.mcap) go onto PX4's clock through the flight's TIMESYNC alignment
  (postflight.timealign; PX4 SITL's clock runs ~0.7 % slow, so ground and vehicle time part by
  20 ms over a window); at each step t_k = t_0 + k dt of PX4's clock the controller holds the
  latest setpoint received;
- SIH's truth and EKF2's estimate from the ULog (postflight.px4_ulog, ENU/FLU, EKF2's local frame):
  position, velocity, attitude and body rates;
- per mission window [t_0, t_0 + N dt] the replay starts at t_0 (or ``warmup`` before it) from
  the true state x_0 = (p, v, R, c = g, w) of SIH, with the velocity integrator at zero as
  planner.rollout starts it, and runs PX4's parameters from the ULog (PX4CascadeParams.from_mapping).

Measured on the 12 fit flights of 2026-12-24 with the heading error alone in the seen replay
(before the whole attitude error, below; 48 windows; median position RMS difference, the first
identified vehicle): from t_0, 4.9 cm (50 % of windows within 5 cm); with a warm-up of
0.3 / 1 / 3 s, 5.6 / 7.0 / 7.8 cm: the model drifts from the truth the longer it runs, so a warm-up
does not settle anything and the window starts where the planner's rollout starts. PX4's own
velocity integrator, reconstructed from its logged controller output (vehicle_local_position_setpoint:
I = a_sp - a_ff - Kv (v_sp - v) + Kd v_dot; the code is in commit 6fdcf4b, removed since as no
figure uses it), made it worse (5.7 cm from t_0). A delay of 10-40 ms on the setpoints or on the
estimate made it worse too.

Two replays per window:

- **seen** (identification): the controller sees truth + (estimate - truth) of the log: position
  and velocity, and the whole attitude, R_seen = E R with E = R_est R_true^T of the log at each
  step: what PX4's controller saw. The difference to the truth is then the model's alone (rate
  loop, allocation, motors, drag), and this is what the fit minimises. The estimate's tilt error
  matters as much as its position error: PX4 levels the attitude it estimates, so a tilt error of
  e rad is a horizontal acceleration of g e (0.5 deg: 0.09 m/s^2) that the position loop only
  slowly takes out. Measured on the 12 held-out flights of seeds 107-112 (48 windows, the
  vehicle first identified with the heading error alone): with the heading error alone, median
  position RMS difference 5.4 cm (42 % of windows within 5 cm, max 10.5 cm); with the whole
  attitude error 3.7 cm (79 %, max 8.1 cm); yaw 0.9 deg either way. Fitted again with the whole
  attitude error, the identified vehicle (planner.params.PX4_SIH_IDENTIFIED) gives 2.8 cm
  (93 %) on all 60 held-out windows (results/px4_sitl/identification.md).
- **blind** (prediction): the controller sees the truth. That is what the planner and its penalty
  can predict: they cannot know the estimate's error to come. The gap between the blind E and the
  true E is what EKF2's error costs.

And one per flight for the paired table (``ideal_E``): **ideal**, the flight's setpoints, window
after window, flown by the emulation with a perfect estimate from a perfect start (hover on the
first setpoint): what the plan alone costs PX4's loop. On the paired campaigns of 2026-12-24 it was
2-3 % of minimum jerk's true g: the rest is EKF2's error, which SIH's noise (seeded once at start,
srand(1234): the same at the same boot time in every fresh PX4) makes a function of PX4's boot
clock. Pairs are therefore flown at the same boot time (tests/px4_paired.py, ``fly
--arm-at-boot-s``); unaligned, the two arms met different noise and the ratio of the true g was
the noise's (s26: 0.81, s27: 1.45; aligned s28: 1.01).

Figures per window: RMS position and yaw difference model - truth, lag of the truth behind the model
(the shift of the truth that best matches the model), E = sum_k |p_k - p_ref,k|^2 +
wrap(psi_k - psi_ref,k)^2 over the N + 1 steps (planner.cost.tracking_error) of the truth, of the
estimate (what the ground station logs) and of both replays; U of the replays (planner.cost.input_cost
with the mission's D); g = rho E + U with the model's U on both sides (the vehicle's own commands
are logged at a few Hz only; U is under 1 % of g in these flights).

The fit (``fit``): Nelder-Mead over the logarithms of what is not a PX4 parameter: the body-rate lag
per axis (roll = pitch, yaw: a quadrotor's yaw torque is a small fraction of its roll torque, so the
yaw rate follows far more slowly), the thrust lag and the linear drag; objective the mean over the
fit windows of (position RMS / 5 cm)^2 + (yaw RMS / 3 deg)^2 of the seen replay, the issue's
tolerances. Every evaluation compiles the replay again (the vehicle's parameters are static in
planner.quadrotor), about a second each.

Exit codes of ``run_identify``: 0 written, 2 usage (nothing usable), 8 unreadable flight folder.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundstation.exit_codes import ExitCode
from groundstation.postflight import analysis, flight_log, timealign
from groundstation.wire import frames

__all__ = [
    "FIT_TOLERANCES",
    "IdentifyError",
    "ReplayWindow",
    "fit",
    "load_windows",
    "replay",
    "window_figures",
]

#: the issue's tolerances, which also weigh the fit's objective: position 5 cm, yaw 3 deg per window
FIT_TOLERANCES = (0.05, math.radians(3.0))
#: what the fit varies (QuadParams fields; tau_rate as (roll = pitch, yaw))
FIT_NAMES = ("tau_rate_xy", "tau_rate_z", "tau_thrust", "drag")


class IdentifyError(Exception):
    """Flights that cannot be identified against (no ULog, no truth, no usable window): exit 2, or
    8 (``exit_code``) for a folder that cannot be read."""

    exit_code = ExitCode.USAGE


@dataclass(frozen=True)
class ReplayWindow:
    """One mission window of one flight on PX4's clock, steps k = -W .. N (W warm-up steps).

    r (W+N+1, 14) the setpoint PX4 held at each step (ENU local, planner.reference layout);
    p_true, v_true (W+N+1, 3), yaw_true (W+N+1,) SIH's truth; R0, w0 the true attitude and body
    rates at k = -W; e_p, e_v (W+N+1, 3), e_yaw (W+N+1,) the estimate's error (estimate - truth);
    e_R (W+N+1, 3, 3) the attitude's, R_est R_true^T (world frame: R_est = e_R R_true);
    p_est (W+N+1, 3), yaw_est the estimate itself; px4 the flight's PX4CascadeParams (from its
    ULog)."""

    folder: str
    name: str
    mission: str
    planner: str
    preset: str
    seed: int | None
    t0_vehicle: float
    warmup: int
    N: int
    dt: float
    rho: float
    D: tuple[float, ...]
    r: np.ndarray
    p_true: np.ndarray
    v_true: np.ndarray
    yaw_true: np.ndarray
    R0: np.ndarray
    w0: np.ndarray
    e_p: np.ndarray
    e_v: np.ndarray
    e_yaw: np.ndarray
    e_R: np.ndarray
    p_est: np.ndarray
    yaw_est: np.ndarray
    px4: object


def _interp(t, ts, y):
    return np.stack([np.interp(t, ts, y[:, k]) for k in range(y.shape[1])], axis=1)


def _slerp_R(t, att) -> np.ndarray:
    """The attitude at times t (inside the log), slerped between its samples: (len(t), 3, 3)."""
    from scipy.spatial.transform import Rotation, Slerp

    ts, keep = np.unique(np.asarray(att.t, float), return_index=True)
    return Slerp(ts, Rotation.from_matrix(np.asarray(att.R, float)[keep]))(np.asarray(t, float)).as_matrix()


def load_windows(folder: str | os.PathLike, warmup_s: float = 0.0) -> tuple[list[ReplayWindow], list[str]]:
    """The usable mission windows of a flight folder and a note per window left out. Raises
    ``flight_log.FlightLogError`` (exit 8) for an unreadable folder, ``IdentifyError`` for one
    without PX4's ULog and SIH's truth."""
    from groundstation.postflight.px4_ulog import UlogError, read_px4_ulog

    folder = Path(folder)
    log = flight_log.load_flight(folder)
    ulg = folder / "px4.ulg"
    if not ulg.is_file():
        raise IdentifyError(f"{folder}: no px4.ulg (PX4's log with SIH's truth): tests/px4_missions.py copies it")
    try:
        u = read_px4_ulog(ulg)
    except UlogError as exc:
        raise IdentifyError(str(exc)) from None
    if u.truth is None or u.truth_attitude is None or u.attitude is None or u.truth_attitude.w is None:
        raise IdentifyError(f"{ulg}: no ground truth ({u.truth_reason or 'no true attitude or body rates'})")
    try:
        clock = timealign.estimate(log.round_trips, log.one_way)
    except timealign.AlignmentError as exc:
        raise IdentifyError(f"{folder}: clocks not aligned ({exc})") from None
    m = log.mission
    N, dt = m.trajectory.window_steps, m.trajectory.dt_s
    W = int(round(warmup_s / dt))
    sp = log.setpoints
    sent = analysis.sent_reference(sp)
    notes: list[str] = []
    if sent.offset is None:
        raise IdentifyError(f"{folder}: the plan clock never ran")
    tv_sp = sp.t + clock.theta(sp.t)  # vehicle time of each setpoint's sending (latency ~0.02 ms)
    weights = analysis.mission_cost_weights(m)
    liss = m.trajectory.lissajous
    tr, est, att_t, att_e = u.truth, u.estimate, u.truth_attitude, u.attitude
    from planner.params import PX4CascadeParams

    try:
        px4 = PX4CascadeParams.from_mapping(u.params)
    except ValueError as exc:
        raise IdentifyError(f"{ulg}: PX4's parameters do not make an emulation ({exc})") from None
    # what every log covers: the windows (and their warm-up) must lie inside
    lo = max(tr.t[0], est.t[0], att_t.t[0], att_e.t[0], tv_sp[0])
    hi = min(tr.t[-1], est.t[-1], att_t.t[-1], att_e.t[-1], tv_sp[-1] + 0.05)
    out = []
    for w in log.windows:
        n_win = int(round((w.t1 - w.t0) / dt))
        if n_win != N:
            notes.append(f"{folder.name} {w.name}: spans {n_win} steps, not N = {N}")
            continue
        tg0 = w.t0 + sent.offset
        tv0 = float(tg0 + clock.theta(np.array([tg0]))[0])
        tv = tv0 + dt * np.arange(-W, N + 1)
        if tv[0] < lo or tv[-1] > hi:
            notes.append(f"{folder.name} {w.name}: the logs do not cover the window and its warm-up")
            continue
        idx = np.searchsorted(tv_sp, tv, side="right") - 1
        p_true, v_true = tr.at(tv), _interp(tv, tr.t, tr.v)
        p_est, v_est = est.at(tv), _interp(tv, est.t, est.v)
        if not (np.isfinite(p_true).all() and np.isfinite(v_true).all() and np.isfinite(v_est).all()):
            notes.append(f"{folder.name} {w.name}: NaN in the truth or the estimate")
            continue
        r = np.asarray(sp.r[idx], float)
        yaw_true = frames.interp_angle(tv, att_t.t, att_t.yaw())
        yaw_est = frames.interp_angle(tv, att_e.t, att_e.yaw())
        out.append(
            ReplayWindow(
                folder=str(folder),
                name=w.name,
                mission=m.name,
                planner=m.trajectory.planner,
                preset=m.vehicle.preset,
                seed=getattr(liss, "seed", None) if liss is not None else None,
                t0_vehicle=tv0,
                warmup=W,
                N=N,
                dt=dt,
                rho=float(m.penalty.rho),
                D=tuple(float(x) for x in weights.D),
                r=r,
                p_true=p_true,
                v_true=v_true,
                yaw_true=yaw_true,
                R0=_slerp_R(tv[:1], att_t)[0],
                w0=_interp(tv[:1], att_t.t, att_t.w)[0],
                e_p=p_est - p_true,
                e_v=v_est - v_true,
                e_yaw=frames.wrap_pi(yaw_est - yaw_true),
                e_R=np.einsum("nij,nkj->nik", _slerp_R(tv, att_e), _slerp_R(tv, att_t)),
                p_est=p_est,
                yaw_est=yaw_est,
                px4=px4,
            )
        )
    return out, notes


# --------------------------------------------------------------------------------------------
# The replay (JAX: the planner's own closed loop with what PX4's controller saw)
# --------------------------------------------------------------------------------------------

_REPLAY_CACHE: dict = {}


def _replay_fn(qp, px4, dt: float):
    """jit(vmap(one window)) for one vehicle and PX4 parameter set (both static)."""
    key = (qp, px4, dt)
    if key in _REPLAY_CACHE:
        return _REPLAY_CACHE[key]
    import jax
    import jax.numpy as jnp

    from planner.px4_cascade import PX4CascadePolicy
    from planner.quadrotor import Quadrotor, QuadState

    system = Quadrotor(qp)
    policy = PX4CascadePolicy(params=qp, px4=px4, dt=dt)

    def seen(x, e_p, e_v, e_R):
        return x._replace(p=x.p + e_p, v=x.v + e_v, R=e_R @ x.R)

    def one(p0, v0, R0, w0, r, e_p, e_v, e_R):
        x0 = QuadState(p=p0, v=v0, R=R0, c=jnp.asarray(qp.gravity, p0.dtype), w=w0)

        def body(carry, inp):
            x, cs = carry
            r_t, a, b, c = inp
            u, cs = policy.act(cs, seen(x, a, b, c), r_t)
            x = system.step(x, u, dt)
            return (x, cs), (system.position(x), system.yaw(x), u)

        cs0 = policy.init(seen(x0, e_p[0], e_v[0], e_R[0]))
        _, (ps, ys, us) = jax.lax.scan(body, (x0, cs0), (r[:-1], e_p[:-1], e_v[:-1], e_R[:-1]))
        return (
            jnp.concatenate([p0[None], ps], axis=0),
            jnp.concatenate([system.yaw(x0)[None], ys], axis=0),
            us,
        )

    fn = jax.jit(jax.vmap(one))
    if len(_REPLAY_CACHE) > 64:
        _REPLAY_CACHE.clear()
    _REPLAY_CACHE[key] = fn
    return fn


def replay(windows: list[ReplayWindow], qp, px4=None, seen: bool = True):
    """The emulation's flight of each window: positions (B, W+N+1, 3), yaws (B, W+N+1), inputs
    (B, W+N, 4). seen: the controller sees the logged estimate's error; else the truth.
    The controller's state starts from zero, as planner.rollout starts it.
    px4: PX4's parameters (default: the windows' own, which must agree)."""
    if px4 is None:
        mine = {w.px4 for w in windows}
        if len(mine) != 1:
            raise IdentifyError("the flights ran with different PX4 parameters: replay them apart")
        px4 = mine.pop()
    dts = {w.dt for w in windows}
    if len(dts) != 1 or len({w.warmup + w.N for w in windows}) != 1:
        raise IdentifyError("windows of different dt, N or warm-up cannot be replayed together")
    f = np.float32

    def stack(name):
        return np.stack([np.asarray(getattr(w, name), f) for w in windows])

    errors = (stack("e_p"), stack("e_v"), stack("e_R")) if seen else None
    return _replay_from(
        qp, px4, dts.pop(), stack("p_true")[:, 0], stack("v_true")[:, 0], stack("R0"), stack("w0"), stack("r"), errors
    )


def _replay_from(qp, px4, dt: float, p0, v0, R0, w0, r, errors=None):
    """The emulation's flight of a batch from start states (B, 3) / (B, 3, 3) along setpoints r
    (B, n, 14): positions (B, n, 3), yaws (B, n), inputs (B, n-1, 4). errors = (e_p, e_v, e_R), the
    estimate's error the controller sees at each step, or None: it sees the truth."""
    f = np.float32
    if errors is None:
        B, n = r.shape[:2]
        zeros = np.zeros((B, n, 3), f)
        errors = (zeros, zeros, np.broadcast_to(np.eye(3, dtype=f), (B, n, 3, 3)))
    p, y, u = _replay_fn(qp, px4, dt)(*(np.asarray(a, f) for a in (p0, v0, R0, w0, r, *errors)))
    return np.asarray(p, float), np.asarray(y, float), np.asarray(u, float)


def _E(p, yaw, r):
    return float(np.sum((p - r[:, 0:3]) ** 2) + np.sum(frames.wrap_pi(yaw - r[:, 12]) ** 2))


def _U(us, D, g0):
    du = us - np.array([g0, 0.0, 0.0, 0.0])
    return float(np.sum(np.asarray(D) * du * du))


def _lag(p_model, p_true, W: int, dt: float, max_steps: int = 30) -> float:
    """The shift s (s) with truth(t + s) closest to model(t) over the window (the overlap of the
    shifted pair): positive when the truth is behind the model."""
    best, best_s = math.inf, 0
    n = p_model.shape[0]
    for s in range(-max_steps, max_steps + 1):
        lo, hi = W + max(0, -s), n - max(0, s)
        if hi - lo < (n - W) // 2:
            continue
        c = float(np.mean(np.sum((p_true[lo + s : hi + s] - p_model[lo:hi]) ** 2, axis=1)))
        if c < best:
            best, best_s = c, s
    return best_s * dt


def _differences(P, Y, windows: list[ReplayWindow]) -> tuple[np.ndarray, np.ndarray]:
    """Per window, over the window (not its warm-up): the RMS position (m) and yaw (rad) difference
    of the replayed P, Y to the truth."""
    pos, yaw = [], []
    for i, w in enumerate(windows):
        a = w.warmup
        pos.append(np.sqrt(np.mean(np.sum((P[i, a:] - w.p_true[a:]) ** 2, axis=1))))
        yaw.append(np.sqrt(np.mean(frames.wrap_pi(Y[i, a:] - w.yaw_true[a:]) ** 2)))
    return np.asarray(pos), np.asarray(yaw)


def window_figures(windows: list[ReplayWindow], qp, px4=None) -> list[dict]:
    """Per window: the truth's E and g, the estimate's E, and for the seen and the blind replay the
    position / yaw RMS difference to the truth, the lag, E, U and g (module docstring)."""
    out = [
        {
            "folder": Path(w.folder).name,
            "window": w.name,
            "planner": w.planner,
            "seed": w.seed,
            "E_truth": _E(w.p_true[w.warmup :], w.yaw_true[w.warmup :], w.r[w.warmup :]),
            "E_estimate": _E(w.p_est[w.warmup :], w.yaw_est[w.warmup :], w.r[w.warmup :]),
            "estimate_error_rms_m": float(np.sqrt(np.mean(np.sum(w.e_p[w.warmup :] ** 2, axis=1)))),
        }
        for w in windows
    ]
    for mode in ("seen", "blind"):
        P, Y, Us = replay(windows, qp, px4, seen=mode == "seen")
        pos, yaw = _differences(P, Y, windows)
        for i, w in enumerate(windows):
            a = w.warmup
            E = _E(P[i, a:], Y[i, a:], w.r[a:])
            U = _U(Us[i, a:], w.D, qp.gravity)
            o = out[i]
            o.setdefault("U_model", U)
            o[mode] = {
                "position_rms_m": float(pos[i]),
                "yaw_rms_deg": float(np.degrees(yaw[i])),
                "lag_s": _lag(P[i], w.p_true, a, w.dt),
                "E": E,
                "U": U,
                "g": w.rho * E + U,
            }
    for o, w in zip(out, windows):
        o["g_truth"] = w.rho * o["E_truth"] + o["U_model"]
        for mode in ("seen", "blind"):
            o[mode]["g_ratio"] = o[mode]["g"] / o["g_truth"]
    return out


# --------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------


def params_from(base, theta: dict):
    """base with the fitted values (FIT_NAMES) set."""
    return dataclasses.replace(
        base,
        tau_rate=(theta["tau_rate_xy"], theta["tau_rate_xy"], theta["tau_rate_z"]),
        tau_thrust=theta["tau_thrust"],
        drag=theta["drag"],
    )


def theta_of(qp) -> dict:
    t = qp.tau_rates
    return {"tau_rate_xy": t[0], "tau_rate_z": t[2], "tau_thrust": qp.tau_thrust, "drag": qp.drag}


def objective(windows: list[ReplayWindow], qp, px4=None) -> float:
    """Mean over windows of (position RMS / 5 cm)^2 + (yaw RMS / 3 deg)^2, seen replay."""
    P, Y, _ = replay(windows, qp, px4, seen=True)
    pos, yaw = _differences(P, Y, windows)
    tp, ty = FIT_TOLERANCES
    return float(np.mean((pos / tp) ** 2 + (yaw / ty) ** 2))


def fit(windows: list[ReplayWindow], base, px4=None, maxfev: int = 80, names: tuple[str, ...] = FIT_NAMES):
    """Nelder-Mead on the logarithms of the parameters ``names`` (a subset of FIT_NAMES; the others
    keep base's values) from base's values (a zero drag or lag starts at 1e-3): the fitted QuadParams
    and a record (start, end, objective before / after, evaluations, seconds)."""
    from scipy.optimize import minimize

    bad = [n for n in names if n not in FIT_NAMES]
    if bad or not names:
        raise IdentifyError(f"cannot fit {bad or 'nothing'}: the parameters are {', '.join(FIT_NAMES)}")
    start = theta_of(base)
    x0 = np.log([max(start[n], 1e-3) for n in names])
    history: list[float] = []

    def theta_at(x):
        return {**start, **dict(zip(names, (float(v) for v in np.exp(np.clip(x, -9.0, 3.0)))))}

    def f(x):
        v = objective(windows, params_from(base, theta_at(x)), px4)
        history.append(v)
        return v

    t0 = time.perf_counter()
    f0 = f(x0)
    # the first simplex steps 0.4 in every log parameter (x 1.5): scipy's default steps 5 % of x0,
    # nothing at all for a parameter at 1 (log 0)
    simplex = np.vstack([x0] + [x0 + 0.4 * e for e in np.eye(len(x0))])
    res = minimize(
        f,
        x0,
        method="Nelder-Mead",
        options={"maxfev": int(maxfev), "xatol": 0.01, "fatol": 1e-3, "initial_simplex": simplex},
    )
    theta = theta_at(res.x)
    qp = dataclasses.replace(params_from(base, theta), name=f"{base.name}_identified")
    return qp, {
        "start": start,
        "fitted": theta,
        "fitted_names": list(names),
        "objective_start": f0,
        "objective_fitted": float(res.fun),
        "evaluations": len(history),
        "seconds": round(time.perf_counter() - t0, 1),
        "windows": len(windows),
        "converged": bool(res.success),
    }


# --------------------------------------------------------------------------------------------
# Tables and the command
# --------------------------------------------------------------------------------------------


def _med(x):
    x = [v for v in x if v is not None and math.isfinite(v)]
    return float(np.median(x)) if x else math.nan


def summary(figs: list[dict]) -> dict:
    """Medians and maxima over windows of the per-window figures."""
    out = {"windows": len(figs)}
    for mode in ("seen", "blind"):
        pr = [f[mode]["position_rms_m"] for f in figs]
        yr = [f[mode]["yaw_rms_deg"] for f in figs]
        gr = [f[mode]["g_ratio"] for f in figs]
        out[mode] = {
            "position_rms_m_median": _med(pr),
            "position_rms_m_max": float(np.max(pr)),
            "yaw_rms_deg_median": _med(yr),
            "yaw_rms_deg_max": float(np.max(yr)),
            "lag_s_median": _med([f[mode]["lag_s"] for f in figs]),
            "g_ratio_median": _med(gr),
            "g_within_20pct": float(np.mean([abs(g - 1) <= 0.2 for g in gr])),
            "position_within_5cm": float(np.mean([p <= 0.05 for p in pr])),
            "yaw_within_3deg": float(np.mean([y <= 3.0 for y in yr])),
        }
    return out


def _mean_ci(x):
    x = np.asarray([v for v in x if math.isfinite(v)], float)
    if len(x) < 2:
        return (float(x.mean()) if len(x) else math.nan), math.nan
    from scipy import stats

    h = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    return float(x.mean()), float(h)


def arm(w: ReplayWindow) -> str:
    """The paired comparison's arm of a flight: its planner, and the vehicle preset it planned for
    when that is not PX4 SIH's own (a penalty retrained on another emulation)."""
    return w.planner if w.planner == "min_jerk" or w.preset == "px4_sih" else f"{w.planner} ({w.preset})"


def ideal_E(windows: list[ReplayWindow], qp) -> dict[tuple[str, str], float]:
    """E per window, keyed (folder, window name), of the flight's whole mission flown by PX4's closed
    loop (the emulation of ``qp``) with a perfect estimate from a perfect start: one replay per
    flight, from rest on the first setpoint (hover there, level, the setpoint's heading) through
    the setpoints as PX4 held them, window after window, the controller seeing the truth. It is
    what the plan alone costs: what a planner can predict and change. E of window k sums the same
    N + 1 steps as the truth's from the window's start (the windows share their boundary step; a
    warm-up is left out). A flight's windows must be consecutive (window k + 1 starts within 0.1 s
    of window k's end on PX4's clock)."""
    from planner.geometry import rot_z

    flights: dict = {}
    for w in windows:
        flights.setdefault(w.folder, []).append(w)
    groups: dict = {}
    for folder, ws in flights.items():
        ws = sorted(ws, key=lambda w: w.t0_vehicle)
        for a, b in zip(ws, ws[1:]):
            if abs(b.t0_vehicle - (a.t0_vehicle + a.N * a.dt)) > 0.1:
                raise IdentifyError(f"{Path(folder).name}: windows {a.name} and {b.name} are not consecutive")
        # from each window's start (its warm-up is the previous window's end)
        r = np.concatenate([w.r[w.warmup : -1] for w in ws] + [ws[-1].r[-1:]])
        groups.setdefault((ws[0].px4, ws[0].dt, r.shape[0]), []).append((ws, r))
    out = {}
    for (px4, dt, _), items in groups.items():
        r = np.stack([rr for _, rr in items])
        R0 = np.stack([np.asarray(rot_z(float(rr[0, 12]))) for _, rr in items])
        still = np.zeros((len(items), 3))
        P, Y, _ = _replay_from(qp, px4, dt, r[:, 0, 0:3], still, R0, still, r)
        for b, (ws, rr) in enumerate(items):
            k = 0
            for w in ws:
                sl = slice(k, k + w.N + 1)
                out[(w.folder, w.name)] = _E(P[b, sl], Y[b, sl], rr[sl])
                k += w.N
    return out


def paired(windows: list[ReplayWindow], ideal: dict[tuple[str, str], float] | None = None) -> dict | None:
    """Flights of the same mission seed and campaign (the folder the flight folders sit in: one
    ``tests/px4_paired.py`` run) flown by min_jerk and by another arm (``arm``): per seed the
    true g = rho E_truth summed over the flight's windows (U, logged at a few Hz only, left out: it
    is under 1 % of g), the estimate's g (what the ground station logged), and the flown waypoint
    RMS (the truth at the waypoint steps, every N / 5 steps of each window, against the reference
    there, which passes through the waypoints); per arm the mean of each and the per-seed ratio to
    minimum jerk with its 95 % t interval, and the ratio of the mean true g; one result per campaign
    and arm, keyed "CAMPAIGN: ARM" (campaigns are never pooled). Two flights of one
    seed, arm and campaign are refused (their windows would be summed into one flight's).

    With ``ideal`` (``ideal_E``) each row also splits the true g into what the plan alone costs
    PX4's closed loop (g_ideal: the flight's setpoints flown with a perfect estimate from a perfect
    start) and the rest, what EKF2's error adds (the seen replay, which reproduces the truth within
    a few centimetres given that error, says the rest is the estimate's doing); the estimate's own
    error costs g_estimate_error = rho sum |p_est - p_true|^2 + wrap(psi_est - psi_true)^2.
    floor_ratio = (g_true - g_ideal) / g_true of minimum jerk: this arm's ratio had its plan been
    tracked perfectly and EKF2's error cost what it did, the best that planning could reach.
    """
    by: dict = {}
    seen_folder: dict = {}
    for w in windows:
        if w.seed is None:
            continue
        key = (Path(w.folder).parent.name, w.seed)
        other = seen_folder.setdefault((key, arm(w)), w.folder)
        if other != w.folder:
            raise IdentifyError(
                f"seed {w.seed} flown twice by {arm(w)} in {key[0]} ({Path(other).name}, {Path(w.folder).name})"
            )
        a = w.warmup
        E = _E(w.p_true[a:], w.yaw_true[a:], w.r[a:])
        k = np.arange(0, w.N + 1, max(1, w.N // 5)) + a
        wp = np.sum((w.p_true[k] - w.r[k, 0:3]) ** 2, axis=1)
        d = by.setdefault(key, {}).setdefault(
            arm(w),
            {
                "g": 0.0,
                "wp": [],
                "yaw": [],
                "g_est": 0.0,
                "g_ideal": 0.0,
                "g_err": 0.0,
                "t0_boot": math.inf,
                "folder": Path(w.folder).name,
            },
        )
        d["g"] += w.rho * E
        d["t0_boot"] = min(d["t0_boot"], w.t0_vehicle)
        d["wp"].extend(wp.tolist())
        d["yaw"].extend((frames.wrap_pi(w.yaw_true[a:] - w.r[a:, 12]) ** 2).tolist())
        d["g_est"] += w.rho * _E(w.p_est[a:], w.yaw_est[a:], w.r[a:])
        d["g_err"] += w.rho * float(np.sum(w.e_p[a:] ** 2) + np.sum(frames.wrap_pi(w.e_yaw[a:]) ** 2))
        if ideal is not None:
            d["g_ideal"] += w.rho * ideal[(w.folder, w.name)]
    # one table per campaign and arm: campaigns are separate experiments (flown on other days,
    # other alignments of SIH's noise), never pooled
    arms = sorted({(c, name) for (c, _), d in by.items() for name in d if name != "min_jerk"})
    out = {"arms": {}}
    for camp, a in arms:
        rows = []
        for campaign, seed in sorted(by):
            d = by[(campaign, seed)]
            if campaign != camp or "min_jerk" not in d or a not in d:
                continue
            mj, da = d["min_jerk"], d[a]
            rows.append(
                {
                    "seed": seed,
                    "campaign": campaign,
                    "g_true_min_jerk": mj["g"],
                    "g_true": da["g"],
                    "g_ratio": da["g"] / mj["g"],
                    "g_estimate_min_jerk": mj["g_est"],
                    "g_estimate": da["g_est"],
                    "waypoint_rms_min_jerk_m": math.sqrt(np.mean(mj["wp"])),
                    "waypoint_rms_m": math.sqrt(np.mean(da["wp"])),
                    "yaw_rms_min_jerk_deg": math.degrees(math.sqrt(np.mean(mj["yaw"]))),
                    "yaw_rms_deg": math.degrees(math.sqrt(np.mean(da["yaw"]))),
                    "mission_start_boot_s_min_jerk": mj["t0_boot"],
                    "mission_start_boot_s": da["t0_boot"],
                    "g_estimate_error_min_jerk": mj["g_err"],
                    "g_estimate_error": da["g_err"],
                    "folders": [mj["folder"], da["folder"]],
                }
            )
            if ideal is not None:
                rows[-1].update(
                    {
                        "g_ideal_min_jerk": mj["g_ideal"],
                        "g_ideal": da["g_ideal"],
                        "g_ideal_ratio": da["g_ideal"] / mj["g_ideal"],
                        "g_rest_min_jerk": mj["g"] - mj["g_ideal"],
                        "g_rest": da["g"] - da["g_ideal"],
                        "g_rest_ratio": (da["g"] - da["g_ideal"]) / (mj["g"] - mj["g_ideal"]),
                        "floor_ratio": (da["g"] - da["g_ideal"]) / mj["g"],
                    }
                )
        if not rows:
            continue
        for r in rows:
            r["waypoint_rms_ratio"] = r["waypoint_rms_m"] / r["waypoint_rms_min_jerk_m"]
        res = {"pairs": len(rows), "seeds": [r["seed"] for r in rows], "rows": rows}
        for key in (
            "g_true_min_jerk",
            "g_true",
            "g_ratio",
            "g_estimate_min_jerk",
            "g_estimate",
            "waypoint_rms_min_jerk_m",
            "waypoint_rms_m",
            "waypoint_rms_ratio",
            "yaw_rms_min_jerk_deg",
            "yaw_rms_deg",
            "g_estimate_error_min_jerk",
            "g_estimate_error",
        ) + (
            ("g_ideal_min_jerk", "g_ideal", "g_ideal_ratio", "g_rest_min_jerk", "g_rest", "g_rest_ratio", "floor_ratio")
            if ideal is not None
            else ()
        ):
            m, h = _mean_ci([r[key] for r in rows])
            res[key] = {"mean": m, "ci95": h}
        res["g_ratio_of_means"] = res["g_true"]["mean"] / res["g_true_min_jerk"]["mean"]
        if ideal is not None:
            res["g_ideal_ratio_of_means"] = res["g_ideal"]["mean"] / res["g_ideal_min_jerk"]["mean"]
            res["g_ideal_share_min_jerk"] = res["g_ideal_min_jerk"]["mean"] / res["g_true_min_jerk"]["mean"]
        res["campaign"], res["arm"] = camp, a
        out["arms"][f"{camp}: {a}"] = res
    return out if out["arms"] else None


def add_identify_arguments(parser) -> None:
    """``groundstation identify --fit FOLDERS... --held-out FOLDERS... --out DIR``."""
    parser.description = (
        "Replay real PX4 flights (folders with flight.mcap and PX4's px4.ulg) through the emulation "
        "from SIH's true state with what PX4's controller saw, fit what is not a PX4 parameter "
        "(body-rate lag roll/pitch and yaw, thrust lag, drag) on the --fit flights, and report "
        "before / after on the --held-out flights; with minimum-jerk and dynamics-aware flights of the "
        "same seeds, the paired table of the true cost. Writes DIR/identification.json and "
        "DIR/identification.md. Exit 0 written, 2 nothing usable, 8 unreadable folder."
    )
    parser.add_argument("--fit", nargs="+", required=True, metavar="FOLDER", help="flights to fit on")
    parser.add_argument("--held-out", nargs="+", required=True, metavar="FOLDER", help="flights to report on")
    parser.add_argument(
        "--paired-only",
        nargs="*",
        default=[],
        metavar="FOLDER",
        help="flights that enter only the paired table (e.g. a retrained penalty's flights of the fit seeds)",
    )
    parser.add_argument("--out", required=True, metavar="DIR")
    parser.add_argument("--maxfev", type=int, default=80, help="fit evaluations (default 80)")
    parser.add_argument("--warmup-s", type=float, default=0.0, help="replay warm-up before each window (default 0 s)")


def _load_all(folders, warmup_s, notes):
    ws = []
    for f in folders:
        w, n = load_windows(f, warmup_s)
        ws.extend(w)
        notes.extend(n)
    return ws


def _fmt(x, nd=3):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}g}"


def held_out_table(held_out: dict) -> list[str]:
    """The held-out summary (``summary`` per model) as markdown rows: medians (max) over windows."""
    L = [
        "| model | replay | position RMS [m] | yaw RMS [deg] | lag [s] | g / g_truth | within 5 cm | within 3 deg | g within 20 % |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for model, s in held_out.items():
        for mode in ("seen", "blind"):
            t = s[mode]
            L.append(
                f"| {model} | {mode} | {_fmt(t['position_rms_m_median'])} ({_fmt(t['position_rms_m_max'])}) | "
                f"{_fmt(t['yaw_rms_deg_median'])} ({_fmt(t['yaw_rms_deg_max'])}) | {_fmt(t['lag_s_median'])} | "
                f"{_fmt(t['g_ratio_median'])} | {t['position_within_5cm']:.0%} | {t['yaw_within_3deg']:.0%} | "
                f"{t['g_within_20pct']:.0%} |"
            )
    return L


def _fmt_ci(res: dict, k: str) -> str:
    """'mean ± half-width' of a paired figure (``_mean_ci``'s pair)."""
    return f"{_fmt(res[k]['mean'], 4)} ± {_fmt(res[k]['ci95'], 2)}"


def _split_table(res: dict) -> list[str]:
    """The paired true g split into the plan's part and EKF2's (``paired`` with ``ideal``)."""
    L = [
        "",
        "What the plan can change: the true g split into g_ideal, the flight's setpoints flown by PX4's "
        "closed loop (the identified emulation) with a perfect estimate from a perfect start, and the "
        "rest, what EKF2's error adds; g of the estimate's own error (rho sum |p_est - p_true|^2 + yaw); "
        "the mission's start on PX4's boot clock (SIH's sensor noise repeats with it); "
        "floor = (g_true - g_ideal) / g_true of minimum jerk: this arm's ratio had its plan been "
        "tracked perfectly.",
        "",
        "| campaign | seed | start [boot s] MJ / DA | g_ideal MJ | g_ideal | ratio | rest MJ | rest | ratio | "
        "estimate error g MJ | estimate error g | floor |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["rows"]:
        L.append(
            f"| {r.get('campaign', '')} | {r['seed']} | {r['mission_start_boot_s_min_jerk']:.1f} / {r['mission_start_boot_s']:.1f} | "
            f"{_fmt(r['g_ideal_min_jerk'], 4)} | {_fmt(r['g_ideal'], 4)} | {_fmt(r['g_ideal_ratio'])} | "
            f"{_fmt(r['g_rest_min_jerk'], 4)} | {_fmt(r['g_rest'], 4)} | {_fmt(r['g_rest_ratio'])} | "
            f"{_fmt(r['g_estimate_error_min_jerk'], 4)} | {_fmt(r['g_estimate_error'], 4)} | {_fmt(r['floor_ratio'])} |"
        )

    def ci(k):
        return _fmt_ci(res, k)

    L.append(
        f"| **mean ± 95 %** | | | {ci('g_ideal_min_jerk')} | {ci('g_ideal')} | {ci('g_ideal_ratio')} | "
        f"{ci('g_rest_min_jerk')} | {ci('g_rest')} | {ci('g_rest_ratio')} | {ci('g_estimate_error_min_jerk')} | "
        f"{ci('g_estimate_error')} | {ci('floor_ratio')} |"
    )
    L.append("")
    L.append(
        f"g_ideal is {_fmt(100 * res['g_ideal_share_min_jerk'], 3)} % of minimum jerk's true g; ratio of the mean g_ideal "
        f"{_fmt(res['g_ideal_ratio_of_means'])}."
    )
    return L


def markdown(rec: dict) -> str:
    """The identification's tables (identification.md)."""
    L = ["# The PX4 emulation against SIH's ground truth", ""]
    L.append(f"Written by `{rec['command']}` on {rec['date']}. Do not edit by hand.")
    L.append("")
    L.append(
        "Replay of each mission window through planner.px4_cascade on planner.quadrotor from SIH's "
        f"true state {rec['warmup_s']} s before the window start (integrator from zero, PX4's parameters from its ULog), the setpoints as PX4 held them on its own clock "
        "(groundstation.research.identify). *seen*: the controller sees the logged estimate's error "
        "(what PX4's controller saw; identifies the model). *blind*: it sees the truth (what a planner "
        "can predict). g = rho E + U (rho 10) against the truth's g over the same window."
    )
    L.append("")
    fr = rec["fit"]
    L.append(
        f"## Fit ({fr['windows']} windows of {len(rec['fit_folders'])} flights, {fr['evaluations']} evaluations, {fr['seconds']} s)"
    )
    L.append("")
    L.append("| parameter | before (px4_sih) | identified |")
    L.append("|---|---:|---:|")
    for n in FIT_NAMES:
        L.append(f"| {n} | {_fmt(fr['start'][n], 4)} | {_fmt(fr['fitted'][n], 4)} |")
    L.append(
        f"| objective (mean (pos/5cm)^2 + (yaw/3deg)^2) | {_fmt(fr['objective_start'])} | {_fmt(fr['objective_fitted'])} |"
    )
    L.append("")
    L.append(
        f"## Held-out flights ({len(rec['held_out_folders'])} flights, {rec['held_out']['identified']['windows']} windows): medians (max) over windows"
    )
    L.append("")
    L.extend(held_out_table(rec["held_out"]))
    L.append("")
    L.append("Per held-out window (identified model):")
    L.append("")
    L.append(
        "| flight | window | estimate - truth RMS [m] | E truth | E estimate | seen pos [m] / yaw [deg] / g ratio | blind pos [m] / yaw [deg] / g ratio |"
    )
    L.append("|---|---|---:|---:|---:|---|---|")
    for f in rec["held_out_windows"]:
        s, b = f["seen"], f["blind"]
        L.append(
            f"| {f['folder']} | {f['window']} | {_fmt(f['estimate_error_rms_m'])} | {_fmt(f['E_truth'])} | {_fmt(f['E_estimate'])} | "
            f"{_fmt(s['position_rms_m'])} / {_fmt(s['yaw_rms_deg'])} / {_fmt(s['g_ratio'])} | "
            f"{_fmt(b['position_rms_m'])} / {_fmt(b['yaw_rms_deg'])} / {_fmt(b['g_ratio'])} |"
        )
    pr = rec.get("paired")
    for name, res in (pr or {}).get("arms", {}).items():
        L.append("")
        L.append(
            f"## Paired flights of {res.get('campaign', '')}: minimum jerk and {res.get('arm', name)} on the same "
            f"waypoints ({res['pairs']} seeds: {res['seeds']})"
        )
        L.append("")
        L.append(
            "True g = rho E of SIH's true path against the reference as sent, summed over the flight's windows; "
            "the estimate's g is what the ground station logged (EKF2's estimate against the same reference); "
            "waypoint RMS of the truth at every N/5-th step of each window (the waypoint times). "
            "Means with 95 % t intervals over seeds; the ratios are per seed (this arm / minimum jerk)."
        )
        L.append("")
        L.append(
            "| campaign | seed | g true, min jerk | g true | ratio | g estimate, min jerk | g estimate | "
            "waypoint RMS, min jerk [m] | waypoint RMS [m] | ratio | yaw RMS, min jerk [deg] | yaw RMS [deg] |"
        )
        L.append("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in res["rows"]:
            L.append(
                f"| {r.get('campaign', '')} | {r['seed']} | {_fmt(r['g_true_min_jerk'], 4)} | {_fmt(r['g_true'], 4)} | {_fmt(r['g_ratio'])} | "
                f"{_fmt(r['g_estimate_min_jerk'], 4)} | {_fmt(r['g_estimate'], 4)} | "
                f"{_fmt(r['waypoint_rms_min_jerk_m'])} | {_fmt(r['waypoint_rms_m'])} | {_fmt(r['waypoint_rms_ratio'])} | "
                f"{_fmt(r['yaw_rms_min_jerk_deg'])} | {_fmt(r['yaw_rms_deg'])} |"
            )

        def ci(k, res=res):
            return _fmt_ci(res, k)

        L.append(
            f"| **mean ± 95 %** | | {ci('g_true_min_jerk')} | {ci('g_true')} | {ci('g_ratio')} | "
            f"{ci('g_estimate_min_jerk')} | {ci('g_estimate')} | {ci('waypoint_rms_min_jerk_m')} | "
            f"{ci('waypoint_rms_m')} | {ci('waypoint_rms_ratio')} | {ci('yaw_rms_min_jerk_deg')} | {ci('yaw_rms_deg')} |"
        )
        L.append("")
        L.append(f"Ratio of the mean true g: {_fmt(res['g_ratio_of_means'])}.")
        if "g_ideal" in res:
            L.extend(_split_table(res))
    if rec.get("notes"):
        L.append("")
        L.append("## Notes")
        L.append("")
        L.extend(f"- {n}" for n in rec["notes"])
    return "\n".join(L) + "\n"


def run_identify(args) -> int:
    from planner.params import PX4_SIH

    if args.maxfev < 1 or not args.warmup_s >= 0:
        print("groundstation identify: --maxfev must be >= 1 and --warmup-s >= 0", file=sys.stderr)
        return ExitCode.USAGE
    overlap = {Path(f).resolve() for f in args.fit} & {Path(f).resolve() for f in args.held_out}
    if overlap:
        print(
            f"groundstation identify: a flight is both fitted on and held out: {sorted(map(str, overlap))[0]}",
            file=sys.stderr,
        )
        return ExitCode.USAGE
    notes: list[str] = []
    try:
        fit_w = _load_all(args.fit, args.warmup_s, notes)
        test_w = _load_all(args.held_out, args.warmup_s, notes)
        extra_w = _load_all(args.paired_only, args.warmup_s, notes)
        pairs = paired(fit_w + test_w + extra_w)  # before the fit: a refusal costs no minutes
    except (flight_log.FlightLogError, IdentifyError) as exc:
        print(f"groundstation identify: {exc}", file=sys.stderr)
        return exc.exit_code
    if not fit_w or not test_w:
        print(
            "groundstation identify: no usable window in the " + ("--fit" if not fit_w else "--held-out") + " flights",
            file=sys.stderr,
        )
        return ExitCode.USAGE
    qp_id, fit_rec = fit(fit_w, PX4_SIH, maxfev=args.maxfev)
    print(
        f"fit: {fit_rec['fitted']} (objective {fit_rec['objective_start']:.3g} -> {fit_rec['objective_fitted']:.3g}, "
        f"{fit_rec['evaluations']} evaluations, {fit_rec['seconds']} s)",
        flush=True,
    )
    held = {"px4_sih": window_figures(test_w, PX4_SIH), "identified": window_figures(test_w, qp_id)}
    if pairs is not None:  # again, with the ideal replay of the flights it pairs (seeded ones)
        seeded = [w for w in fit_w + test_w + extra_w if w.seed is not None]
        pairs = paired(seeded, ideal_E(seeded, qp_id))
    rec = {
        # the flights by name (fit_folders, held_out_folders): their folders stay on the machine that flew them
        "command": f"groundstation identify --fit <{len(args.fit)} flights> --held-out <{len(args.held_out)} flights>"
        + (f" --paired-only <{len(args.paired_only)} flights>" if args.paired_only else "")
        + f" --out {Path(args.out).name} --maxfev {args.maxfev} --warmup-s {args.warmup_s:g}",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "warmup_s": args.warmup_s,
        "fit_folders": [Path(f).name for f in args.fit],
        "held_out_folders": [Path(f).name for f in args.held_out],
        "fit": fit_rec,
        "identified_params": dataclasses.asdict(qp_id),
        "held_out": {k: summary(v) for k, v in held.items()},
        "held_out_windows": held["identified"],
        "held_out_windows_px4_sih": held["px4_sih"],
        "fit_windows_identified": summary(window_figures(fit_w, qp_id)),
        "paired_only_folders": [Path(f).name for f in args.paired_only],
        "paired": pairs,
        "notes": notes,
    }
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "identification.json").write_text(json.dumps(rec, indent=1, default=float))
        (out / "identification.md").write_text(markdown(rec))
    except OSError as exc:
        print(f"groundstation identify: cannot write {out}: {exc}", file=sys.stderr)
        return ExitCode.BAD_FILE
    s = rec["held_out"]["identified"]["seen"]
    print(
        f"held out ({s and rec['held_out']['identified']['windows']} windows), identified, seen: position RMS median "
        f"{s['position_rms_m_median']:.3f} m, yaw {s['yaw_rms_deg_median']:.2f} deg, g ratio {s['g_ratio_median']:.3f}"
    )
    print(f"wrote {out / 'identification.md'}")
    return ExitCode.OK
