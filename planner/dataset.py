"""Reproducible training data for the learned tracking penalty: (x_0, r_{0:N}) -> (E, U, flown path).

The paper's Monte Carlo policy evaluation (section 'Learning the tracking penalty'): sample
references and initial states, roll the closed loop out (planner.rollout, lag and saturation of
the vehicle model on) and record the labels E and U of g_rho = rho E + U (planner.cost) and the
flown positions at the steps 0, flown_stride, ..., N (the waypoint times are among them).

Quadrotor references (paper's Lissajous recipe, planner.lissajous: x, y, z, yaw amplitudes from
[-0.65, 0.65], [-0.55, 0.55], [-0.55, 0.55], [-0.6 pi, 0.6 pi], period 3 s, 5 waypoints), easy and
hard to track. For each waypoint set, ``refs_per_set`` references: variant 0 is the minimum-jerk
spline, variant 1 the non-smooth polynomial (piecewise linear, its own derivatives as
feed-forward), both from the exact initial state; every further variant is drawn around and
between them:
  * blend c = (1 - alpha) c_mj' + alpha c_pl of the coefficients, alpha = 0 (prob p_minjerk),
    1 (prob p_poly) or ~ U(0, 1);
  * coefficient noise on the minimum-jerk part in the null space of the waypoint / C^2 /
    rest-end constraints, c_mj' = c_mj + Z xi, xi ~ N(0, sigma^2), sigma log-uniform in
    ``coef_noise`` (prob p_coef_noise): exactly the search space c_p + Z xi of the
    dynamics-aware planner, so its iterates stay inside the training distribution;
  * time scaling of the waypoint times by s ~ U(time_scale) (prob p_time_scale): faster sets
    end early and hold, slower ones are cut at N;
  * jitter of the interior waypoints, N(0, jitter_pos^2) m and N(0, jitter_yaw^2) rad (prob
    p_jitter);
  * initial-state offsets (prob p_offset): position N(0, offset_pos^2), velocity
    N(0, offset_vel^2), yaw N(0, offset_yaw^2), roll/pitch N(0, offset_tilt^2), body rates
    N(0, offset_rate^2).
Two further families (off by default, so the default data are unchanged; their draws come after
every draw above, so switching them on leaves the other samples' parameters as they were):
  * "wide" (prob p_wide of a free variant): minimum jerk plus Z xi with a wide spread in the
    planner's own null-space coordinates (planner.dynamics_aware: c = c_p + Z xi, the same
    subspace with an orthonormal basis, so |xi_j| means the same there): xi_j ~ N(0, s_j^2 I),
    s_j log-uniform in ``wide_noise`` for x, y, z and in ``wide_noise_yaw`` for yaw, drawn per
    dimension j; no blend, time scaling or jitter (the planner holds the waypoint times), the
    initial-state offsets as above. |xi_j| ~ s_j sqrt(n_null): this covers where the planner
    searches (the exact optimum lies 0.5-11 units from minimum jerk in x, y, z, up to ~20 in yaw).
  * "exact line" (the free variants of the first ``exact_sets`` waypoint sets, prob p_exact): the
    paper's easy references (iLQR for the unicycle) for the quadrotor: the exact-bound optimum
    xi* of the dynamics-aware planner (penalty="exact", hard waypoints, rho = exact_rho, no trust
    region, ``exact_maxiter`` L-BFGS iterations, solved in batches of ``exact_batch`` from hover
    at r_0; a free variant not drawn "wide" is "exact line" with prob p_exact) and points on the line xi = beta xi*, beta ~ U(exact_beta), plus the small coefficient
    noise above where that was drawn; offsets as above.
  * "planned line" (the free variants of the ``planned_sets`` waypoint sets after the exact ones,
    prob p_exact): the same line, xi = beta xi_hat, through the optimum xi_hat that the
    dynamics-aware planner reaches with a given LEARNED penalty (rho = exact_rho, trust radius
    ``planned_trust``, same solver, tracking objective), labelled, like every sample, by the true closed loop. This is
    data aggregation (DAgger-style) for the planner: the previous network's optimum is exactly where
    it is most wrong (the optimiser seeks out its under-predictions), so a retrain on these labels
    corrects the network where the planner goes. The penalty is an argument of ``generate``;
    ``planned_penalty`` holds its fingerprint (planner.penalty.fingerprint), checked there, so
    (seed, DatasetConfig) still determines the data.

Unicycle (paper's recipe, planner.unicycle): start/goal positions from [0, 2]^2 / [1, 3]^2, one
waypoint on the segment between them, start heading from [0, pi], goal heading 0. Half the
references are the easy ones of the constrained iLQR solve (planner.unicycle.easy_reference),
half the hard plain polynomials (planner.unicycle.polynomial_reference), from x_0 = r_0.

Every draw comes from ``seed`` (numpy Generator and jax PRNGKey of the same seed), so
(seed, DatasetConfig) determines the data; groundstation.storage.penalty_io saves both with it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from planner import cost as cost_mod
from planner import features as ft
from planner import geometry as geo
from planner import lissajous as liss
from planner import params as prm
from planner import polynomials as poly
from planner import quadrotor as quad
from planner import rollout as ro
from planner.policies import QUADROTOR_POLICIES, make_policy

POLICIES = {"quadrotor": ("se3", "px4_cascade"), "unicycle": ("unicycle",)}
_TUPLE_FIELDS = ("coef_noise", "time_scale", "D", "wide_noise", "wide_noise_yaw", "exact_beta")
FAMILIES = ("base", "wide", "exact_line", "planned_line")  # family["family"] codes 0, 1, 2, 3


class DatasetError(ValueError):
    """A dataset configuration or file that cannot be used."""


@dataclass(frozen=True)
class DatasetConfig:
    """What to sample (see the module docstring); the size is n_sets * refs_per_set."""

    system: str = "quadrotor"
    policy: str = "se3"
    vehicle: str = "hummingbird"
    n_sets: int = 4000
    refs_per_set: int = 8
    N: int = 300
    dt: float = 0.01
    period: float = liss.PERIOD
    n_waypoints: int = liss.N_WAYPOINTS
    p_minjerk: float = 0.3
    p_poly: float = 0.15
    p_coef_noise: float = 0.5
    coef_noise: tuple[float, float] = (0.005, 0.25)
    p_time_scale: float = 0.3
    time_scale: tuple[float, float] = (0.8, 1.25)
    p_jitter: float = 0.3
    jitter_pos: float = 0.08
    jitter_yaw: float = 0.15
    p_offset: float = 0.7
    offset_pos: float = 0.05
    offset_vel: float = 0.15
    offset_yaw: float = 0.1
    offset_tilt: float = 0.03
    offset_rate: float = 0.1
    flown_stride: int = 15
    D: tuple[float, ...] = cost_mod.CostWeights().D
    chunk: int = 1024
    p_wide: float = 0.0
    wide_noise: tuple[float, float] = (0.02, 4.0)
    wide_noise_yaw: tuple[float, float] = (0.02, 8.0)
    exact_sets: int = 0
    p_exact: float = 1.0
    exact_rho: float = 10.0
    exact_maxiter: int = 50
    exact_beta: tuple[float, float] = (0.0, 1.25)
    exact_batch: int = 32
    planned_sets: int = 0
    planned_penalty: str = ""
    planned_trust: float = math.inf

    def __post_init__(self):
        if self.system not in POLICIES:
            raise DatasetError(f"system must be one of {tuple(POLICIES)}, got {self.system!r}")
        if self.policy not in POLICIES[self.system]:
            raise DatasetError(f"policy for {self.system} must be one of {POLICIES[self.system]}, got {self.policy!r}")
        if self.system == "quadrotor" and self.vehicle not in prm.PRESETS:
            raise DatasetError(f"vehicle must be one of {tuple(prm.PRESETS)}, got {self.vehicle!r}")
        if self.n_sets < 1 or self.refs_per_set < (2 if self.system == "quadrotor" else 1):
            raise DatasetError("need n_sets >= 1 and refs_per_set >= 2 (min-jerk and polynomial)")
        if self.N % self.flown_stride:
            raise DatasetError(f"flown_stride {self.flown_stride} must divide N={self.N}")
        for n in _TUPLE_FIELDS:
            object.__setattr__(self, n, tuple(float(x) for x in getattr(self, n)))
        if not (0.0 <= self.p_wide <= 1.0 and 0.0 <= self.p_exact <= 1.0):
            raise DatasetError(f"p_wide and p_exact must lie in [0, 1], got {self.p_wide}, {self.p_exact}")
        for n in ("wide_noise", "wide_noise_yaw"):
            lo, hi = getattr(self, n)
            if not 0.0 < lo <= hi:
                raise DatasetError(f"{n} must be 0 < low <= high, got {getattr(self, n)}")
        if not 0 <= self.exact_sets <= self.n_sets:
            raise DatasetError(f"exact_sets must lie in 0..n_sets={self.n_sets}, got {self.exact_sets}")
        if self.exact_sets and self.system != "quadrotor":
            raise DatasetError("exact_sets (exact-bound references) exist for the quadrotor only")
        if not 0 <= self.planned_sets <= self.n_sets - self.exact_sets:
            raise DatasetError(
                f"planned_sets must lie in 0..n_sets - exact_sets = "
                f"{self.n_sets - self.exact_sets}, got {self.planned_sets}"
            )
        if self.planned_sets and (self.system != "quadrotor" or not self.planned_penalty):
            raise DatasetError(
                "planned_sets needs the quadrotor and planned_penalty (the fingerprint "
                "of the learned penalty that plans them, planner.penalty.fingerprint)"
            )
        object.__setattr__(self, "planned_trust", float(self.planned_trust))
        if not self.planned_trust > 0:
            raise DatasetError(f"planned_trust must be > 0, got {self.planned_trust}")
        if not (self.exact_rho > 0 and self.exact_maxiter >= 1 and self.exact_batch >= 1):
            raise DatasetError("need exact_rho > 0, exact_maxiter >= 1 and exact_batch >= 1")

    @property
    def size(self) -> int:
        return self.n_sets * self.refs_per_set

    @property
    def flown_indices(self) -> tuple[int, ...]:
        return ft.flown_indices(self.N, self.flown_stride)


@dataclass(frozen=True)
class Dataset:
    """Host arrays (numpy) of one dataset. References are stored as their piecewise polynomials
    (breaks, coefficients) for the quadrotor (``references`` re-samples them exactly) and as
    sampled windows for the unicycle; x0 leaves are the QuadState fields (or (n, 3))."""

    config: DatasetConfig
    seed: int
    x0: dict  # name -> (n, ...) array
    breaks: np.ndarray | None  # (n, S+1) or None
    coefficients: np.ndarray | None  # (n, 4, S, K) or None
    refs: np.ndarray | None  # (n, N+1, 6) unicycle, else None
    E: np.ndarray  # (n,)
    U: np.ndarray  # (n,)
    flown: np.ndarray  # (n, K, 3) flown positions at config.flown_indices (unicycle z = 0)
    family: dict  # name -> (n,) per-sample draw parameters (alpha, sigma, scale, ...)

    @property
    def size(self) -> int:
        return int(self.E.shape[0])

    def g(self, rho: float) -> np.ndarray:
        return rho * self.E + self.U


# --------------------------------------------------------------------------------------------
# Systems and policies named in configs
# --------------------------------------------------------------------------------------------


def make_system_policy(system: str, policy: str, vehicle: str):
    """(system object for planner.rollout, policy object, vehicle parameters) by name."""
    if system == "quadrotor":
        params = prm.PRESETS[vehicle]
        if policy not in QUADROTOR_POLICIES:
            raise DatasetError(f"unknown quadrotor policy {policy!r}")
        return quad.Quadrotor(params), make_policy(policy, params), params
    from planner import unicycle as uni

    return uni.Unicycle(), uni.UnicyclePolicy(), uni.Unicycle()


# --------------------------------------------------------------------------------------------
# Quadrotor: references and initial states
# --------------------------------------------------------------------------------------------


def _draws(cfg: DatasetConfig, rng: np.random.Generator, n_null: int) -> dict:
    """Per-sample random parameters (numpy; order of draws fixed => reproducible)."""
    n, W = cfg.size, cfg.n_waypoints
    variant = np.tile(np.arange(cfg.refs_per_set), cfg.n_sets)
    free = variant >= 2
    u = rng.uniform(size=n)
    alpha = np.where(u < cfg.p_minjerk, 0.0, np.where(u < cfg.p_minjerk + cfg.p_poly, 1.0, rng.uniform(size=n)))
    alpha = np.where(variant == 0, 0.0, np.where(variant == 1, 1.0, alpha))
    lo, hi = cfg.coef_noise
    sigma = np.exp(rng.uniform(math.log(lo), math.log(hi), size=n))
    sigma = np.where(free & (rng.uniform(size=n) < cfg.p_coef_noise), sigma, 0.0)
    xi = rng.standard_normal((n, 4, n_null)) * sigma[:, None, None]
    scale = rng.uniform(*cfg.time_scale, size=n)
    scale = np.where(free & (rng.uniform(size=n) < cfg.p_time_scale), scale, 1.0)
    jit_on = free & (rng.uniform(size=n) < cfg.p_jitter)
    jit_p = rng.standard_normal((n, W, 3)) * cfg.jitter_pos * jit_on[:, None, None]
    jit_y = rng.standard_normal((n, W)) * cfg.jitter_yaw * jit_on[:, None]
    jit_p[:, [0, -1]] = 0.0  # ends stay: windows chain end to start
    jit_y[:, [0, -1]] = 0.0
    off_on = free & (rng.uniform(size=n) < cfg.p_offset)
    m = off_on[:, None].astype(float)
    return dict(
        variant=variant,
        alpha=alpha,
        sigma=sigma,
        xi=xi,
        scale=scale,
        jitter_on=jit_on.astype(float),
        jit_p=jit_p,
        jit_y=jit_y,
        offset_on=off_on.astype(float),
        dp=rng.standard_normal((n, 3)) * cfg.offset_pos * m,
        dv=rng.standard_normal((n, 3)) * cfg.offset_vel * m,
        dyaw=rng.standard_normal(n) * cfg.offset_yaw * off_on,
        dtilt=rng.standard_normal((n, 2)) * cfg.offset_tilt * m,
        dw=rng.standard_normal((n, 3)) * cfg.offset_rate * m,
    )


def _extend_draws(cfg: DatasetConfig, rng: np.random.Generator, d: dict, xi_star, xi_hat=None) -> dict:
    """Overwrite the draws of the "wide", "exact line" and "planned line" samples (module
    docstring); every random number here is drawn after those of ``_draws``. xi_star
    (exact_sets, 4, n_null): the exact-bound optima in the dataset's basis Z (None when
    exact_sets = 0); xi_hat (planned_sets, 4, n_null): the learned planner's optima (or None)."""
    n = cfg.size
    n_null = d["xi"].shape[-1]
    free = d["variant"] >= 2
    u = rng.uniform(size=n)
    set_idx = np.repeat(np.arange(cfg.n_sets), cfg.refs_per_set)
    wide = free & (u < cfg.p_wide)
    on_line = free & ~wide & (u < cfg.p_wide + cfg.p_exact)
    exact = on_line & (set_idx < cfg.exact_sets)
    planned = on_line & (set_idx >= cfg.exact_sets) & (set_idx < cfg.exact_sets + cfg.planned_sets)
    lo = np.log(np.array([cfg.wide_noise[0]] * 3 + [cfg.wide_noise_yaw[0]]))
    hi = np.log(np.array([cfg.wide_noise[1]] * 3 + [cfg.wide_noise_yaw[1]]))
    s = np.exp(lo + (hi - lo) * rng.uniform(size=(n, 4)))
    xi_wide = rng.standard_normal((n, 4, n_null)) * s[:, :, None]
    beta = rng.uniform(*cfg.exact_beta, size=n)
    out = dict(d)
    xs = np.zeros_like(d["xi"])
    if cfg.exact_sets:
        xs = np.where(exact[:, None, None], xi_star[np.clip(set_idx, 0, cfg.exact_sets - 1)], xs)
    if cfg.planned_sets:
        xs = np.where(planned[:, None, None], xi_hat[np.clip(set_idx - cfg.exact_sets, 0, cfg.planned_sets - 1)], xs)
    exact = exact | planned  # one line recipe for both; "family" tells them apart
    both = wide | exact
    out["xi"] = np.where(
        wide[:, None, None], xi_wide, np.where(exact[:, None, None], beta[:, None, None] * xs + d["xi"], d["xi"])
    )
    out["alpha"] = np.where(both, 0.0, d["alpha"])
    out["scale"] = np.where(both, 1.0, d["scale"])
    for k in ("jit_p", "jit_y"):
        out[k] = np.where(both.reshape((-1,) + (1,) * (d[k].ndim - 1)), 0.0, d[k])
    out["jitter_on"] = np.where(both, 0.0, d["jitter_on"])
    out["sigma"] = np.where(wide, np.sqrt(np.mean(s[:, :3] ** 2, axis=1)), d["sigma"])
    out["family"] = np.where(wide, 1, np.where(planned, 3, np.where(exact, 2, 0))).astype(np.int64)
    out["beta"] = np.where(exact, beta, np.nan)
    out["wide_scale"] = np.where(wide[:, None], s, 0.0)
    return out


def exact_optima(cfg: DatasetConfig, wps: poly.Waypoints, Z: np.ndarray, progress=None) -> np.ndarray:
    """xi* (exact_sets, 4, n_null) in the dataset's basis Z: the exact-bound optimum of the
    dynamics-aware planner (penalty="exact", hard waypoints, rho = cfg.exact_rho, no trust region)
    for the first cfg.exact_sets waypoint sets (``line_optima``)."""
    return line_optima(cfg, wps, Z, range(cfg.exact_sets), progress=progress)


def planned_optima(cfg: DatasetConfig, wps: poly.Waypoints, Z: np.ndarray, penalty, progress=None) -> np.ndarray:
    """xi_hat (planned_sets, 4, n_null): the learned planner's optima (penalty="learned",
    ``penalty``, rho = cfg.exact_rho, trust radius cfg.planned_trust) for the planned_sets waypoint
    sets after the exact ones (``line_optima``)."""
    from planner import penalty as pen_mod

    got = pen_mod.fingerprint(penalty)
    if got != cfg.planned_penalty:
        raise DatasetError(
            f"planned_penalty is {cfg.planned_penalty[:12]}..., but the penalty given has fingerprint {got[:12]}..."
        )
    sets = range(cfg.exact_sets, cfg.exact_sets + cfg.planned_sets)
    return line_optima(cfg, wps, Z, sets, penalty=penalty, progress=progress)


def line_optima(
    cfg: DatasetConfig, wps: poly.Waypoints, Z: np.ndarray, sets, *, penalty=None, progress=None
) -> np.ndarray:
    """The dynamics-aware planner's optimum xi (len(sets), 4, n_null) in the dataset's basis Z for
    the waypoint sets ``sets``: hard waypoints, rho = cfg.exact_rho, cfg.exact_maxiter L-BFGS
    iterations, from hover at the first waypoint, solved in batches of cfg.exact_batch
    (planner.dynamics_aware.solve_batch); exact rollout penalty without a trust region when
    ``penalty`` is None, else that learned penalty with trust radius cfg.planned_trust. Tracking
    objective only: the flown-path objective frees the reference's waypoints, so its optima leave
    the null space Z that the dataset's references are drawn in. The
    planner's basis differs from Z by a rotation of the same null space: the coefficient change
    c - c_p is projected on Z (checked: the residual must vanish)."""
    from planner import dynamics_aware as da
    from planner.solvers import SolverConfig

    system, policy, params = make_system_policy("quadrotor", cfg.policy, cfg.vehicle)
    kind = "exact" if penalty is None else "learned"
    dcfg = da.DynamicsAwareConfig(
        penalty=kind,
        rho=float(cfg.exact_rho),
        trust_radius=math.inf if penalty is None else cfg.planned_trust,
        dt=cfg.dt,
        solver=SolverConfig(maxiter=int(cfg.exact_maxiter)),
    )
    sets = list(sets)
    n, B = len(sets), cfg.exact_batch
    Z64 = np.asarray(Z, np.float64)
    wt, wp, wy = (np.asarray(a, np.float64) for a in (wps.t, wps.p, wps.yaw))  # to the host once
    out = np.zeros((n, 4, Z64.shape[1]))
    for s in range(0, n, B):
        idx = list(range(s, min(n, s + B)))
        pad = B - len(idx)  # one compiled batch shape: repeat the last set
        rows = [sets[i] for i in idx] + [sets[idx[-1]]] * pad
        wins = [
            da.build_window(poly.Waypoints(t=wt[i], p=wp[i], yaw=wy[i]), dcfg, n_steps=cfg.N) for i in rows[: len(idx)]
        ]
        win = da.stack_windows(wins + wins[-1:] * pad)
        x0s = jax.vmap(lambda p, y: quad.hover_state(params, p, y))(
            jnp.asarray(wp[rows, 0], jnp.float32), jnp.asarray(wy[rows, 0], jnp.float32)
        )
        sol = da.solve_batch(win, x0s, dcfg, penalty=penalty, system=system, policy=policy)
        for k, i in enumerate(idx):
            c = da.host_coefficients(
                win._replace(c_p64=win.c_p64[k]), (np.asarray(sol.xi[0][k]), np.asarray(sol.xi[1][k]))
            )
            dc = c - win.c_p64[k]  # (4, S K)
            xi = dc @ Z64
            resid = np.max(np.abs(dc - xi @ Z64.T))
            if resid > 1e-3 * max(1.0, np.max(np.abs(dc))):
                raise DatasetError(f"the planner's null space differs from the dataset's (residual {resid:.2e})")
            out[i] = xi
        if progress is not None:
            progress(len(idx))
    return out


def _quad_sample(Z, w: poly.Waypoints, alpha, xi, scale, jit_p, jit_y):
    """(breaks, coefficients) of one reference (vmapped)."""
    wj = poly.Waypoints(t=w.t * scale, p=w.p + jit_p, yaw=w.yaw + jit_y)
    mj = poly.min_jerk(wj)
    pl = poly.piecewise_linear(wj)
    S, K = mj.coefficients.shape[1:]
    noise = (xi @ Z.T).reshape(4, S, K)
    coef = (1.0 - alpha) * (mj.coefficients + noise) + alpha * pl.coefficients
    return wj.t, coef


def _quad_x0(params: prm.QuadParams, r0, dp, dv, dyaw, dtilt, dw):
    """The initial state: at the reference start plus offsets, nearly at rest."""
    R = geo.rot_z(r0[12] + dyaw) @ geo.expm_so3(jnp.array([dtilt[0], dtilt[1], 0.0]))
    return quad.QuadState(p=r0[:3] + dp, v=dv, R=R, c=jnp.asarray(params.gravity, r0.dtype), w=dw)


def sample_references(breaks, coefficients, dt: float, N: int):
    """r_{0:N} (n, N+1, 14) of stored polynomials (jnp, exact re-sampling)."""
    t = dt * jnp.arange(N + 1, dtype=jnp.float32)
    return jax.vmap(lambda b, c: poly.evaluate(poly.PiecewisePoly(b, c), b[0] + t))(
        jnp.asarray(breaks, jnp.float32), jnp.asarray(coefficients, jnp.float32)
    )


def x0_tree(ds_x0: dict, system: str):
    """QuadState (batched) or (n, 3) array from stored x0 leaves."""
    if system == "quadrotor":
        return quad.QuadState(*(jnp.asarray(ds_x0[k]) for k in quad.QuadState._fields))
    return jnp.asarray(ds_x0["x"])


@functools.lru_cache(maxsize=8)
def _quad_chunk_fn(policy_name: str, vehicle: str, D: tuple, dt: float, N: int, flown: tuple):
    """The compiled chunk of reference construction + rollouts (cached per closed loop, so
    datasets of any sampling settings, size or seed share one compilation per chunk shape)."""
    system, policy, params = make_system_policy("quadrotor", policy_name, vehicle)
    weights = cost_mod.CostWeights(D=D)
    fidx = jnp.asarray(flown)

    @jax.jit
    def chunk_fn(Z, t, p, yaw, alpha, xi, scale, jit_p, jit_y, dp, dv, dyaw, dtilt, dw):
        w = poly.Waypoints(t=t, p=p, yaw=yaw)
        brk, coef = jax.vmap(lambda *a: _quad_sample(Z, *a))(w, alpha, xi, scale, jit_p, jit_y)
        refs = sample_references(brk, coef, dt, N)
        x0 = jax.vmap(lambda r0, *a: _quad_x0(params, r0, *a))(refs[:, 0], dp, dv, dyaw, dtilt, dw)
        out = ro.rollout_batch(system, policy, x0, refs, weights)
        return brk, coef, x0, out.E, out.U, out.xs.p[:, fidx]

    return chunk_fn


def generate(
    cfg: DatasetConfig,
    seed: int,
    progress: Callable[[int], None] | None = None,
    exact_progress: Callable[[int], None] | None = None,
    *,
    penalty=None,
) -> Dataset:
    """Draw and label a dataset (deterministic in (cfg, seed)). ``progress(n_done)`` is called after
    each chunk of rollouts, ``exact_progress(n_solved)`` after each batch of exact-bound or
    planned solves. ``penalty``: the learned penalty of the "planned line" family (needed iff
    cfg.planned_sets > 0; its fingerprint must equal cfg.planned_penalty)."""
    if cfg.system == "unicycle":
        return _generate_unicycle(cfg, seed, progress)
    rng = np.random.default_rng(seed)
    wps = liss.sample_waypoints(jax.random.PRNGKey(seed), cfg.n_sets, T=cfg.period, n_waypoints=cfg.n_waypoints)
    nominal = poly.Waypoints(t=np.asarray(wps.t[0]), p=np.asarray(wps.p[0]), yaw=np.asarray(wps.yaw[0]))
    _, Z = poly.affine_parametrisation(nominal, continuity=2, rest_ends=True)
    Z = jnp.asarray(Z, jnp.float32)
    d = _draws(cfg, rng, Z.shape[1])
    if cfg.planned_sets and penalty is None:
        raise DatasetError("planned_sets > 0 needs the learned penalty that plans them (penalty=...)")
    extended = cfg.p_wide > 0 or cfg.exact_sets > 0 or cfg.planned_sets > 0
    if extended:
        xi_star = exact_optima(cfg, wps, np.asarray(Z), exact_progress) if cfg.exact_sets else None
        xi_hat = planned_optima(cfg, wps, np.asarray(Z), penalty, exact_progress) if cfg.planned_sets else None
        d = _extend_draws(cfg, rng, d, xi_star, xi_hat)
    rep = lambda a: np.repeat(np.asarray(a), cfg.refs_per_set, axis=0)
    w_all = (rep(wps.t), rep(wps.p), rep(wps.yaw))
    chunk_fn = _quad_chunk_fn(cfg.policy, cfg.vehicle, cfg.D, cfg.dt, cfg.N, cfg.flown_indices)
    keys = ("alpha", "xi", "scale", "jit_p", "jit_y", "dp", "dv", "dyaw", "dtilt", "dw")
    res = []
    n = cfg.size
    chunk = min(cfg.chunk, n)
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        pad = chunk - (e - s)  # pad the last chunk: one compiled shape

        def sl(a):
            a = np.asarray(a[s:e], np.float32)  # noqa: B023 - called within this iteration
            return np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) if pad else a  # noqa: B023 - called within this iteration

        out = chunk_fn(Z, *(sl(a) for a in w_all), *(sl(d[k]) for k in keys))
        res.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[: e - s], out))  # noqa: B023 - called within this iteration
        if progress is not None:
            progress(e)
    cat = lambda i: jax.tree_util.tree_map(lambda *a: np.concatenate(a), *[r[i] for r in res])
    x0 = cat(2)
    fam = {k: d[k] for k in ("variant", "alpha", "sigma", "scale", "jitter_on", "offset_on")}
    fam["set_index"] = np.repeat(np.arange(cfg.n_sets), cfg.refs_per_set)
    if extended:
        fam.update({k: d[k] for k in ("family", "beta", "wide_scale")})
    return Dataset(
        config=cfg,
        seed=int(seed),
        x0={k: getattr(x0, k) for k in quad.QuadState._fields},
        breaks=cat(0),
        coefficients=cat(1),
        refs=None,
        E=cat(3),
        U=cat(4),
        flown=cat(5),
        family=fam,
    )


# --------------------------------------------------------------------------------------------
# Unicycle
# --------------------------------------------------------------------------------------------


def _generate_unicycle(cfg: DatasetConfig, seed: int, progress) -> Dataset:
    from planner import unicycle as uni

    system, policy, _ = make_system_policy("unicycle", "unicycle", "unicycle")
    if cfg.N != uni.N or abs(cfg.dt - uni.DT) > 1e-12:
        raise DatasetError(f"the unicycle data use N={uni.N}, dt={uni.DT} (planner.unicycle)")
    n_tasks = cfg.size
    tasks = uni.sample_tasks(jax.random.PRNGKey(seed), n_tasks, n_waypoints=1, n_steps=cfg.N)
    easy = np.arange(n_tasks) % 2 == 0  # alternate: half easy (iLQR), half hard (polynomial)
    fidx = jnp.asarray(cfg.flown_indices)

    @jax.jit
    def chunk_fn(task, is_easy):
        hard = jax.vmap(lambda t: uni.polynomial_reference(t, cfg.dt))(task)
        ez = jax.vmap(lambda t: uni.easy_reference(t, policy).ref)(task)
        refs = jnp.where(is_easy[:, None, None], ez, hard)
        out = jax.vmap(lambda x0, r: uni.closed_loop_rollout(system, policy, x0, r))(task.x0, refs)
        return refs, out.E, out.U, out.xs[:, fidx, :2]

    res = []
    for s in range(0, n_tasks, cfg.chunk):
        e = min(n_tasks, s + cfg.chunk)
        sub = jax.tree_util.tree_map(lambda a: a[s:e], tasks)  # noqa: B023 - called within this iteration
        res.append(jax.tree_util.tree_map(np.asarray, chunk_fn(sub, jnp.asarray(easy[s:e]))))
        if progress is not None:
            progress(e)
    refs, E, U, fl = (np.concatenate([r[i] for r in res]) for i in range(4))
    flown = np.concatenate([fl, np.zeros(fl.shape[:-1] + (1,), fl.dtype)], axis=-1)
    return Dataset(
        config=cfg,
        seed=int(seed),
        x0={"x": np.asarray(tasks.x0)},
        breaks=None,
        coefficients=None,
        refs=refs,
        E=E,
        U=U,
        flown=flown,
        family={"variant": easy.astype(np.int64), "set_index": np.arange(n_tasks)},
    )


# --------------------------------------------------------------------------------------------
# From a dataset to network inputs
# --------------------------------------------------------------------------------------------


def references(ds: Dataset, start: int = 0, stop: int | None = None):
    """r_{0:N} of samples start:stop (jnp)."""
    stop = ds.size if stop is None else stop
    if ds.refs is not None:
        return jnp.asarray(ds.refs[start:stop])
    return sample_references(ds.breaks[start:stop], ds.coefficients[start:stop], ds.config.dt, ds.config.N)


def _x0_slice(ds: Dataset, start: int, stop: int):
    return x0_tree({k: v[start:stop] for k, v in ds.x0.items()}, ds.config.system)


def map_inputs(ds: Dataset, fn, chunk: int = 2048) -> np.ndarray:
    """np.concatenate over chunks of vmap(fn)(x0, ref) for every sample."""
    f = jax.jit(jax.vmap(fn))
    out = []
    for s in range(0, ds.size, chunk):
        e = min(ds.size, s + chunk)
        out.append(np.asarray(f(_x0_slice(ds, s, e), references(ds, s, e))))
    return np.concatenate(out)


def map_inputs_with_flown(ds: Dataset, fn, chunk: int = 2048) -> np.ndarray:
    """Like ``map_inputs`` for fn(x0, ref, flown (K, 3))."""
    f = jax.jit(jax.vmap(fn))
    out = []
    for s in range(0, ds.size, chunk):
        e = min(ds.size, s + chunk)
        out.append(np.asarray(f(_x0_slice(ds, s, e), references(ds, s, e), jnp.asarray(ds.flown[s:e]))))
    return np.concatenate(out)


def flown_deviation(system: str, x0, ref, flown, indices):
    """Flown minus reference position at ``indices`` in the invariant frame F, flattened (K*3,)
    (the flown-path head's target; unicycle: world frame)."""
    idx = jnp.asarray(indices)
    if system == "quadrotor":
        Rz = geo.rot_z(ref[0, 12])
        return ((flown - ref[idx, :3]) @ Rz).reshape(-1)
    base = jnp.concatenate([ref[idx, :2], jnp.zeros((idx.shape[0], 1), ref.dtype)], axis=1)
    return (flown - base).reshape(-1)


def config_pairs(cfg: DatasetConfig) -> tuple[tuple[str, Any], ...]:
    return tuple((f.name, getattr(cfg, f.name)) for f in dataclasses.fields(cfg))


def config_from_pairs(pairs) -> DatasetConfig:
    d = dict(pairs)
    for k in _TUPLE_FIELDS:
        if k in d:
            d[k] = tuple(d[k])
    return DatasetConfig(**d)
