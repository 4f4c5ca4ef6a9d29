"""The learned tracking penalty g_hat(x_0, r_{0:N}) ~ g_{rho,pi}(x_0, r_{0:N}) (paper appendix).

The paper parameterises g_hat = exp(phi(mu; theta)), phi an MLP with ELU activations trained on
log g, one network per rho. For a fixed policy pi the true cost is g_rho = rho E + U exactly
(planner.cost), so one network that predicts (log E, log U) serves every rho:
g_hat_rho = rho exp(phi_E(mu)) + exp(phi_U(mu)) (``mode = "rho_free"``); ``mode = "per_rho"`` is
the paper's one network per rho. Both are trained and measured by groundstation.research.train; the
checkpoint says which it holds.

A second MLP, the flown-path head, predicts the flown positions at the steps
``meta.flown_indices`` (0, 15, ..., 300: the waypoint times 0, 0.75, ... 3 s are among them) as
the reference position plus a learned deviation expressed in the invariant frame of
planner.features: ``flown_hat(x0, ref) -> (K, 3)``, world ENU.

This module is pure (no file I/O): ``penalty_to_bytes`` / ``penalty_from_bytes`` turn a
``LearnedPenalty`` into (JSON metadata, flax msgpack weights) and back; groundstation.storage.penalty_io
writes and reads the files. Everything a flight must agree with (system, policy and its gains,
vehicle parameters, rho, D, N, dt) is in ``PenaltyMeta`` and checked by ``check_compatible``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from planner import features as ft
from planner import geometry as geo
from planner import reference as rf

FORMAT_VERSION = 1
MODES = ("rho_free", "per_rho")


class PenaltyMismatch(ValueError):
    """A checkpoint does not belong to this mission: ``field`` names what differs."""

    def __init__(self, field_name: str, expected, got):
        self.field = field_name
        self.expected = expected
        self.got = got
        super().__init__(
            f"penalty checkpoint mismatch on {field_name}: checkpoint has {expected!r}, mission has {got!r}"
        )


class PenaltyFormatError(ValueError):
    """A checkpoint file whose contents cannot be a penalty (bad JSON, wrong shapes, ...)."""


# --------------------------------------------------------------------------------------------
# The network phi
# --------------------------------------------------------------------------------------------


class MLP(nn.Module):
    """phi: Dense layers of ``hidden`` widths with ELU, then a linear output of ``out`` values."""

    hidden: tuple[int, ...]
    out: int

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.elu(nn.Dense(h)(x))
        return nn.Dense(self.out)(x)


def init_mlp(key, n_in: int, hidden: Sequence[int], out: int):
    """Parameters of MLP(hidden, out) for inputs of size n_in (float32). Jitted: one compilation
    instead of one per initialiser op."""
    model = MLP(tuple(hidden), out)
    return jax.jit(lambda k: model.init(k, jnp.zeros((n_in,), jnp.float32)))(key)


def apply_mlp(params, hidden: Sequence[int], out: int, x):
    """phi(x) for x (..., n_in); params in any float dtype (computed in float32)."""
    p32 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), params)
    return MLP(tuple(hidden), out).apply(p32, x)


# --------------------------------------------------------------------------------------------
# Metadata
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Normalisation:
    """z = (mu - mu_mean) / mu_std for the input; the cost network predicts (y - y_mean) / y_std
    with y = (log E, log U) (rho-free) or log g_rho (per rho, one entry per rho); the flown head
    predicts (d - d_mean) / d_std with d the flown-minus-reference deviation (K * 3, frame F)."""

    mu_mean: tuple[float, ...]
    mu_std: tuple[float, ...]
    y_mean: tuple[float, ...]
    y_std: tuple[float, ...]
    d_mean: tuple[float, ...] = ()
    d_std: tuple[float, ...] = ()


@dataclass(frozen=True)
class TrainingDomain:
    """Upper limits of the summary features of the training inputs (see ``domain_features``):
    ``limits[i]`` bounds ``names[i]`` (the training maximum times (1 + margin))."""

    names: tuple[str, ...]
    limits: tuple[float, ...]
    margin: float = 0.05


@dataclass(frozen=True)
class RhoMetrics:
    """Held-out fidelity at one rho: Spearman rank correlation and R^2 of log g (prediction vs the
    true rollout cost), over n test rollouts."""

    rho: float
    spearman: float
    r2: float
    n: int


@dataclass(frozen=True)
class PenaltyMeta:
    """Everything a flight must know about a checkpoint (JSON-serialisable, hashable)."""

    system: str
    policy: str
    policy_gains: tuple[tuple[str, Any], ...]
    vehicle: str
    vehicle_params: tuple[tuple[str, Any], ...]
    mode: str
    rhos: tuple[float, ...]
    rho_range: tuple[float, float]
    D: tuple[float, ...]
    N: int
    dt: float
    layout: ft.FeatureLayout
    hidden: tuple[int, ...]
    flown_hidden: tuple[int, ...]
    flown_indices: tuple[int, ...]
    normalisation: Normalisation
    domain: TrainingDomain
    dataset_seed: int
    dataset_size: int
    dataset_config: tuple[tuple[str, Any], ...] = ()
    test_seed: int = -1
    test_size: int = 0
    train_config: tuple[tuple[str, Any], ...] = ()
    metrics: tuple[RhoMetrics, ...] = ()
    flown_rmse: float = float("nan")
    storage_dtype: str = "float16"
    code_version: str = "unknown"
    trust_radius: float = 0.0  # selected on validation sets (groundstation.research.trust); 0: none
    flown_trust_radius: float = 0.0
    trust_selection: tuple[tuple[str, Any], ...] = ()
    format_version: int = FORMAT_VERSION

    def __post_init__(self):
        if self.mode not in MODES:
            raise PenaltyFormatError(f"penalty mode must be one of {MODES}, got {self.mode!r}")
        if self.layout.N != self.N:
            raise PenaltyFormatError(f"layout horizon {self.layout.N} differs from N={self.N}")
        if not self.rhos:
            raise PenaltyFormatError("a penalty needs at least one rho")

    @property
    def n_out(self) -> int:
        """Outputs of the cost network: 2 (log E, log U) rho-free, 1 per network per rho."""
        return 2 if self.mode == "rho_free" else 1


def _tuplify(x):
    if isinstance(x, list):
        return tuple(_tuplify(v) for v in x)
    return x


def _pairs(d: dict) -> tuple[tuple[str, Any], ...]:
    return tuple((str(k), _tuplify(v)) for k, v in d.items())


def meta_to_dict(meta: PenaltyMeta) -> dict:
    """Plain JSON-able dict (pairs become objects, tuples lists)."""
    d = {}
    for f in dataclasses.fields(meta):
        v = getattr(meta, f.name)
        if f.name in ("policy_gains", "vehicle_params", "dataset_config", "train_config", "trust_selection"):
            v = {k: (list(x) if isinstance(x, tuple) else x) for k, x in v}
        elif f.name == "metrics":
            v = [dataclasses.asdict(m) for m in v]
        elif dataclasses.is_dataclass(v):
            v = dataclasses.asdict(v)
        d[f.name] = v
    return d


def _json_float(x):
    # JSON has no inf/nan; keep them as strings so that the file stays strict JSON.
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    if isinstance(x, dict):
        return {k: _json_float(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_float(v) for v in x]
    return x


def _from_json_float(x):
    if isinstance(x, str) and x in ("inf", "-inf", "nan"):
        return float(x)
    if isinstance(x, dict):
        return {k: _from_json_float(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_from_json_float(v) for v in x]
    return x


def meta_to_json(meta: PenaltyMeta) -> str:
    """Strict JSON text of the metadata (floats written with repr: round-trips exactly)."""
    return json.dumps(_json_float(meta_to_dict(meta)), indent=1, sort_keys=True, allow_nan=False)


def meta_from_json(text: str) -> PenaltyMeta:
    """Inverse of ``meta_to_json``; PenaltyFormatError on anything malformed."""
    try:
        d = _from_json_float(json.loads(text))
        if d.get("format_version") != FORMAT_VERSION:
            raise PenaltyFormatError(f"checkpoint format_version {d.get('format_version')!r} is not {FORMAT_VERSION}")
        kw = dict(d)
        for k in ("policy_gains", "vehicle_params", "dataset_config", "train_config", "trust_selection"):
            kw[k] = _pairs(d.get(k, {}))
        kw["layout"] = ft.FeatureLayout(**d["layout"])
        kw["normalisation"] = Normalisation(**{k: tuple(v) for k, v in d["normalisation"].items()})
        dom = d["domain"]
        kw["domain"] = TrainingDomain(names=tuple(dom["names"]), limits=tuple(dom["limits"]), margin=dom["margin"])
        kw["metrics"] = tuple(RhoMetrics(**m) for m in d.get("metrics", []))
        for k in ("rhos", "rho_range", "D", "hidden", "flown_hidden", "flown_indices"):
            kw[k] = tuple(d[k])
        names = {f.name for f in dataclasses.fields(PenaltyMeta)}
        unknown = set(kw) - names
        if unknown:
            raise PenaltyFormatError(f"unknown checkpoint metadata keys: {sorted(unknown)}")
        return PenaltyMeta(**kw)
    except PenaltyFormatError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise PenaltyFormatError(f"malformed penalty metadata: {type(e).__name__}: {e}") from None


# --------------------------------------------------------------------------------------------
# Describing a mission's policy and vehicle (what check_compatible compares)
# --------------------------------------------------------------------------------------------


def _scalar_pairs(obj) -> tuple[tuple[str, Any], ...]:
    out = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, (int, float, str, bool)) or (
            isinstance(v, tuple) and all(isinstance(x, (int, float)) for x in v)
        ):
            out.append((f.name, v))
    return tuple(out)


def describe_policy(policy) -> tuple[str, tuple[tuple[str, Any], ...]]:
    """(name, gains) of a policy object: "se3" (SE3Gains + dt), "px4_cascade" (PX4 parameters +
    dt) or "unicycle" (K_p)."""
    cls = type(policy).__name__
    if cls == "SE3Policy":
        return "se3", _scalar_pairs(policy.gains) + (("dt", float(policy.dt)),)
    if cls == "PX4CascadePolicy":
        return "px4_cascade", _scalar_pairs(policy.px4) + (("dt", float(policy.dt)),)
    if cls == "UnicyclePolicy":
        return "unicycle", _scalar_pairs(policy)
    raise TypeError(f"no penalty description for policy type {cls}")


def describe_vehicle(vehicle) -> tuple[str, tuple[tuple[str, Any], ...]]:
    """(name, parameters) of a QuadParams or a planner.unicycle.Unicycle."""
    cls = type(vehicle).__name__
    if cls == "QuadParams":
        pairs = _scalar_pairs(vehicle)
        return vehicle.name, tuple(p for p in pairs if p[0] != "name")
    if cls == "Unicycle":
        return "unicycle", _scalar_pairs(vehicle)
    raise TypeError(f"no penalty description for vehicle type {cls}")


def _same(a, b) -> bool:
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        a, b = float(a), float(b)
        if math.isinf(a) or math.isinf(b):
            return a == b
        return abs(a - b) <= 1e-9 * max(1.0, abs(a), abs(b))
    return a == b


def _compare_pairs(prefix: str, have, want) -> None:
    have_d, want_d = dict(have), dict(want)
    for k in sorted(set(have_d) | set(want_d)):
        if k not in have_d or k not in want_d or not _same(have_d[k], want_d[k]):
            raise PenaltyMismatch(f"{prefix}.{k}", have_d.get(k, "<absent>"), want_d.get(k, "<absent>"))


def _compare_vehicle(meta: PenaltyMeta, vehicle, suffix: str = "") -> None:
    vname, vpars = describe_vehicle(vehicle)
    if vname != meta.vehicle:
        raise PenaltyMismatch("vehicle" + suffix, meta.vehicle, vname)
    _compare_pairs("vehicle_params" + suffix, meta.vehicle_params, vpars)


def check_compatible(
    meta: PenaltyMeta,
    system: str | None = None,
    policy=None,
    vehicle=None,
    rho: float | None = None,
    N: int | None = None,
    dt: float | None = None,
    D: Sequence[float] | None = None,
) -> None:
    """Raise PenaltyMismatch (naming the field) unless the checkpoint fits the mission.

    policy: a policy object (its name and every gain are compared, and its own vehicle
    parameters against the checkpoint's) or a name; vehicle: QuadParams / Unicycle or a preset
    name; rho: per-rho checkpoints hold only their trained rho values, rho-free ones every rho in
    ``rho_range`` (where fidelity was measured). Arguments left None are not checked.
    """
    if system is not None and system != meta.system:
        raise PenaltyMismatch("system", meta.system, system)
    if policy is not None:
        if isinstance(policy, str):
            if policy != meta.policy:
                raise PenaltyMismatch("policy", meta.policy, policy)
        else:
            name, gains = describe_policy(policy)
            if name != meta.policy:
                raise PenaltyMismatch("policy", meta.policy, name)
            _compare_pairs("policy_gains", meta.policy_gains, gains)
            if hasattr(policy, "params"):
                _compare_vehicle(meta, policy.params, " (of the policy)")
    if vehicle is not None:
        if isinstance(vehicle, str):
            if vehicle != meta.vehicle:
                raise PenaltyMismatch("vehicle", meta.vehicle, vehicle)
        else:
            _compare_vehicle(meta, vehicle)
    if rho is not None:
        check_rho(meta, rho)
    if N is not None and int(N) != meta.N:
        raise PenaltyMismatch("N", meta.N, int(N))
    if dt is not None and not _same(float(dt), meta.dt):
        raise PenaltyMismatch("dt", meta.dt, float(dt))
    if D is not None and not _same(tuple(float(x) for x in D), meta.D):
        raise PenaltyMismatch("D", meta.D, tuple(D))


def check_rho(meta: PenaltyMeta, rho) -> int:
    """Index of rho among the trained networks (per rho) or 0 (rho-free); PenaltyMismatch if the
    checkpoint does not serve it."""
    try:
        r = float(rho)
    except (TypeError, ValueError):
        raise PenaltyMismatch("rho", meta.rhos, rho) from None
    if meta.mode == "per_rho":
        for i, x in enumerate(meta.rhos):
            if _same(x, r):
                return i
        raise PenaltyMismatch("rho", meta.rhos, r)
    lo, hi = meta.rho_range
    if not (lo * (1 - 1e-9) <= r <= hi * (1 + 1e-9)):
        raise PenaltyMismatch("rho", f"[{lo:g}, {hi:g}]", r)
    return 0


# --------------------------------------------------------------------------------------------
# The training domain
# --------------------------------------------------------------------------------------------

QUAD_DOMAIN_NAMES = (
    "extent_x",
    "extent_y",
    "extent_z",
    "extent_yaw",
    "max_speed",
    "max_acc",
    "max_jerk",
    "max_yaw_rate",
    "pos_offset",
    "vel_offset",
    "yaw_offset",
    "tilt",
    "rate_offset",
)
UNI_DOMAIN_NAMES = (
    "extent_x1",
    "extent_x2",
    "extent_theta",
    "max_speed",
    "max_turn_rate",
    "pos_offset",
    "heading_offset",
)


def domain_names(system: str) -> tuple[str, ...]:
    return QUAD_DOMAIN_NAMES if system == "quadrotor" else UNI_DOMAIN_NAMES


def domain_features(system: str, x0, ref):
    """Summary features of one input (pure jnp, vmap-able), in the order of ``domain_names``.

    Quadrotor (frame F of planner.features): extents of the reference about its start per axis
    (the Lissajous amplitudes' footprint, m) and in yaw (rad); maximum speed, acceleration, jerk
    and yaw rate of the reference; initial offsets |p_0 - p_ref,0|, |v_0 - v_ref,0|,
    |wrap(psi_0 - psi_ref,0)|, tilt angle of R_0 and |w_0|.
    """
    if system == "quadrotor":
        Rz = geo.rot_z(ref[0, rf.YAW])
        d = (ref[:, rf.POS] - ref[0, rf.POS]) @ Rz
        ext = jnp.max(jnp.abs(d), axis=0)
        ext_yaw = jnp.max(jnp.abs(ref[:, rf.YAW] - ref[0, rf.YAW]))
        nrm = lambda a: jnp.sqrt(jnp.sum(a * a, axis=-1) + 1e-30)
        tilt = jnp.arccos(jnp.clip(x0.R[2, 2], -1.0, 1.0))
        return jnp.stack(
            [
                ext[0],
                ext[1],
                ext[2],
                ext_yaw,
                jnp.max(nrm(ref[:, rf.VEL])),
                jnp.max(nrm(ref[:, rf.ACC])),
                jnp.max(nrm(ref[:, rf.JERK])),
                jnp.max(jnp.abs(ref[:, rf.YAW_RATE])),
                nrm(x0.p - ref[0, rf.POS]),
                nrm(x0.v - ref[0, rf.VEL]),
                jnp.abs(geo.wrap_angle(geo.yaw_of(x0.R) - ref[0, rf.YAW])),
                tilt,
                nrm(x0.w),
            ]
        )
    x0 = jnp.asarray(x0)
    d = ref[:, :3] - ref[0, :3]
    ext = jnp.max(jnp.abs(d), axis=0)
    return jnp.stack(
        [
            ext[0],
            ext[1],
            ext[2],
            jnp.max(jnp.sqrt(jnp.sum(ref[:, 3:5] ** 2, axis=-1))),
            jnp.max(jnp.abs(ref[:, 5])),
            jnp.sqrt(jnp.sum((x0[:2] - ref[0, :2]) ** 2)),
            jnp.abs(geo.wrap_angle(x0[2] - ref[0, 2])),
        ]
    )


@dataclass(frozen=True)
class DomainViolation:
    feature: str
    value: float
    limit: float


@dataclass(frozen=True)
class DomainReport:
    """Whether (x_0, r) lies inside the training distribution; ``violations`` names each summary
    feature above its training limit ("input_zscore": some entry of mu lies further from the
    training mean, in standard deviations, than any training input did)."""

    in_domain: bool
    violations: tuple[DomainViolation, ...]
    values: tuple[tuple[str, float], ...]

    def message(self) -> str:
        if self.in_domain:
            return "penalty input inside the training domain"
        return "penalty input outside the training domain: " + ", ".join(
            f"{v.feature} = {v.value:.3g} > {v.limit:.3g}" for v in self.violations
        )


def zscore_max(meta: PenaltyMeta, mu):
    """max_i |mu_i - mean_i| / std_i (jnp; vmap-able)."""
    nm = meta.normalisation
    return jnp.max(jnp.abs((mu - jnp.asarray(nm.mu_mean, jnp.float32)) / jnp.asarray(nm.mu_std, jnp.float32)))


def domain_report_from_values(meta: PenaltyMeta, values: Sequence[float]) -> DomainReport:
    names = meta.domain.names
    vals = tuple(float(v) for v in values)
    bad = tuple(DomainViolation(n, v, lim) for n, v, lim in zip(names, vals, meta.domain.limits) if not v <= lim)
    return DomainReport(in_domain=not bad, violations=bad, values=tuple(zip(names, vals)))


# --------------------------------------------------------------------------------------------
# The penalty
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LearnedPenalty:
    """Weights (in their storage dtype, bit-exact as saved) plus metadata.

    cost_params: one parameter pytree (rho-free) or one per ``meta.rhos`` (per rho);
    flown_params: the flown-path head's parameters.
    """

    meta: PenaltyMeta
    cost_params: tuple
    flown_params: Any

    def __post_init__(self):
        want = 1 if self.meta.mode == "rho_free" else len(self.meta.rhos)
        if len(self.cost_params) != want:
            raise PenaltyFormatError(
                f"{self.meta.mode} penalty needs {want} cost networks, got {len(self.cost_params)}"
            )

    # -- inputs ------------------------------------------------------------------------------
    def mu(self, x0, ref):
        """The network input mu (planner.features with the checkpoint's layout)."""
        return ft.featurize(self.meta.layout, x0, ref)

    def _z(self, mu):
        nm = self.meta.normalisation
        return (mu - jnp.asarray(nm.mu_mean, jnp.float32)) / jnp.asarray(nm.mu_std, jnp.float32)

    # -- the cost ----------------------------------------------------------------------------
    def log_terms(self, x0, ref):
        """Rho-free: (log E_hat, log U_hat). Per rho: the (n_rho,) log g_hat of every network."""
        z = self._z(self.mu(x0, ref))
        nm = self.meta.normalisation
        if self.meta.mode == "rho_free":
            y = apply_mlp(self.cost_params[0], self.meta.hidden, 2, z)
            y = y * jnp.asarray(nm.y_std, jnp.float32) + jnp.asarray(nm.y_mean, jnp.float32)
            return y[0], y[1]
        ys = jnp.stack([apply_mlp(p, self.meta.hidden, 1, z)[0] for p in self.cost_params])
        return ys * jnp.asarray(nm.y_std, jnp.float32) + jnp.asarray(nm.y_mean, jnp.float32)

    def log_g_hat(self, x0, ref, rho):
        """log g_hat_rho(x_0, r)."""
        i = check_rho(self.meta, rho)
        if self.meta.mode == "rho_free":
            le, lu = self.log_terms(x0, ref)
            return jnp.logaddexp(jnp.log(jnp.float32(rho)) + le, lu) if float(rho) > 0 else lu
        z = self._z(self.mu(x0, ref))
        nm = self.meta.normalisation
        y = apply_mlp(self.cost_params[i], self.meta.hidden, 1, z)[0]
        return y * nm.y_std[i] + nm.y_mean[i]

    def g_hat(self, x0, ref, rho):
        """g_hat_rho(x_0, r) = exp(phi_rho(mu)) (per rho) or rho E_hat + U_hat (rho-free): a
        differentiable scalar (jax.grad w.r.t. ref and x0). rho is a Python float."""
        return jnp.exp(self.log_g_hat(x0, ref, rho))

    def E_hat(self, x0, ref):
        """Predicted summed tracking error E (rho-free checkpoints only)."""
        if self.meta.mode != "rho_free":
            raise PenaltyMismatch("mode", self.meta.mode, "rho_free (E_hat needs a rho-free network)")
        return jnp.exp(self.log_terms(x0, ref)[0])

    def U_hat(self, x0, ref):
        """Predicted summed input cost U (rho-free checkpoints only)."""
        if self.meta.mode != "rho_free":
            raise PenaltyMismatch("mode", self.meta.mode, "rho_free (U_hat needs a rho-free network)")
        return jnp.exp(self.log_terms(x0, ref)[1])

    # -- the flown path ----------------------------------------------------------------------
    def flown_hat(self, x0, ref):
        """Predicted flown positions (K, 3), world ENU, at the steps ``meta.flown_indices``."""
        ft.check_ref(self.meta.layout, ref)
        nm = self.meta.normalisation
        idx = jnp.asarray(self.meta.flown_indices)
        k = len(self.meta.flown_indices)
        z = self._z(self.mu(x0, ref))
        d = apply_mlp(self.flown_params, self.meta.flown_hidden, 3 * k, z)
        d = d * jnp.asarray(nm.d_std, jnp.float32) + jnp.asarray(nm.d_mean, jnp.float32)
        d = d.reshape(k, 3)
        if self.meta.system == "quadrotor":
            Rz = geo.rot_z(ref[0, rf.YAW])
            return ref[idx, rf.POS] + d @ Rz.T
        return jnp.concatenate([ref[idx, :2], jnp.zeros((k, 1), ref.dtype)], axis=1) + d

    # -- the domain --------------------------------------------------------------------------
    def domain_report(self, x0, ref) -> DomainReport:
        """Is (x_0, r) inside the training distribution? Host-side (concrete inputs)."""
        ft.check_ref(self.meta.layout, ref)
        return domain_report_from_values(self.meta, np.asarray(_domain_values_jit(self.meta, x0, ref)))

    def check_compatible(self, **kw) -> None:
        """check_compatible(self.meta, ...)."""
        check_compatible(self.meta, **kw)


@functools.partial(jax.jit, static_argnums=0)
def _domain_values_jit(meta: PenaltyMeta, x0, ref):
    mu = ft.featurize(meta.layout, x0, ref)
    return jnp.concatenate([domain_features(meta.system, x0, ref), zscore_max(meta, mu)[None]])


# --------------------------------------------------------------------------------------------
# (De)serialisation, pure: bytes in, bytes out
# --------------------------------------------------------------------------------------------


def _to_storage(tree, dtype: str):
    return jax.tree_util.tree_map(lambda a: np.asarray(a, dtype=np.dtype(dtype)), tree)


def canonical_meta(meta: PenaltyMeta) -> PenaltyMeta:
    """The metadata exactly as it reads back from its JSON (sorted pairs, Python scalars)."""
    return meta_from_json(meta_to_json(meta))


def make_penalty(meta: PenaltyMeta, cost_params: Sequence, flown_params) -> LearnedPenalty:
    """A penalty whose weights are cast to ``meta.storage_dtype`` (what a checkpoint stores, so
    that metrics measured on it are those of the saved file) and whose metadata is canonical."""
    return LearnedPenalty(
        meta=canonical_meta(meta),
        cost_params=tuple(_to_storage(p, meta.storage_dtype) for p in cost_params),
        flown_params=_to_storage(flown_params, meta.storage_dtype),
    )


def weights_to_bytes(pen: LearnedPenalty) -> bytes:
    """flax msgpack of {"cost": {"0": params, ...}, "flown": params}."""
    tree = {"cost": {str(i): p for i, p in enumerate(pen.cost_params)}, "flown": pen.flown_params}
    return serialization.msgpack_serialize(jax.tree_util.tree_map(np.asarray, _unfreeze(tree)))


def _unfreeze(tree):
    if hasattr(tree, "items"):
        return {k: _unfreeze(v) for k, v in tree.items()}
    return tree


def fingerprint(pen: LearnedPenalty) -> str:
    """sha256 (hex) of the penalty's metadata JSON and weights: names one checkpoint exactly (a
    dataset planned with it records this, planner.dataset "planned line")."""
    import hashlib

    text, weights = penalty_to_bytes(pen)
    return hashlib.sha256(text.encode() + b"\0" + weights).hexdigest()


def penalty_to_bytes(pen: LearnedPenalty) -> tuple[str, bytes]:
    """(JSON metadata text, msgpack weights)."""
    return meta_to_json(pen.meta), weights_to_bytes(pen)


def _expected_shapes(n_in: int, hidden, out: int):
    shapes = {}
    prev = n_in
    for i, h in enumerate(tuple(hidden) + (out,)):
        shapes[f"Dense_{i}"] = {"kernel": (prev, h), "bias": (h,)}
        prev = h
    return {"params": shapes}


def _check_tree(name: str, tree, want, dtype: str):
    try:
        flat_t = jax.tree_util.tree_flatten_with_path(tree)[0]
        flat_w = dict(jax.tree_util.tree_flatten_with_path(want, is_leaf=lambda x: isinstance(x, tuple))[0])
    except Exception as e:
        raise PenaltyFormatError(f"{name}: unreadable weights ({e})") from None
    got = {jax.tree_util.keystr(k): v for k, v in flat_t}
    exp = {jax.tree_util.keystr(k): v for k, v in flat_w.items()}
    if set(got) != set(exp):
        raise PenaltyFormatError(
            f"{name}: weight names {sorted(got)} do not match the metadata's network {sorted(exp)}"
        )
    for k, shape in exp.items():
        a = got[k]
        if tuple(a.shape) != tuple(shape) or str(a.dtype) != dtype:
            raise PenaltyFormatError(
                f"{name}{k}: has shape {tuple(a.shape)} {a.dtype}, metadata says {tuple(shape)} {dtype}"
            )


def penalty_from_bytes(meta_text: str, weights: bytes) -> LearnedPenalty:
    """Inverse of ``penalty_to_bytes``; PenaltyFormatError if the two do not fit together."""
    meta = meta_from_json(meta_text)
    try:
        tree = serialization.msgpack_restore(weights)
    except Exception as e:
        raise PenaltyFormatError(f"weights are not flax msgpack: {e}") from None
    if not isinstance(tree, dict) or set(tree) != {"cost", "flown"}:
        raise PenaltyFormatError("weights must hold 'cost' and 'flown' networks")
    n_in = meta.layout.size
    n_cost = 1 if meta.mode == "rho_free" else len(meta.rhos)
    if sorted(tree["cost"]) != sorted(str(i) for i in range(n_cost)):
        raise PenaltyFormatError(f"weights hold {len(tree['cost'])} cost networks, metadata needs {n_cost}")
    cost = tuple(tree["cost"][str(i)] for i in range(n_cost))
    for i, p in enumerate(cost):
        _check_tree(f"cost[{i}]", p, _expected_shapes(n_in, meta.hidden, meta.n_out), meta.storage_dtype)
    _check_tree(
        "flown",
        tree["flown"],
        _expected_shapes(n_in, meta.flown_hidden, 3 * len(meta.flown_indices)),
        meta.storage_dtype,
    )
    if len(meta.normalisation.mu_mean) != n_in or len(meta.normalisation.mu_std) != n_in:
        raise PenaltyFormatError(f"normalisation has {len(meta.normalisation.mu_mean)} entries, layout {n_in}")
    return LearnedPenalty(meta=meta, cost_params=cost, flown_params=tree["flown"])
