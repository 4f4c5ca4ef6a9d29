"""Pure training of the penalty's networks (paper appendix): minimise
sum_i (phi(mu_i; theta) - log y_i)^2 with SGD, momentum 0.9 (optax), batch 64.

The inputs are normalised (z-scores of planner.features' mu) and so are the targets (log E and
log U for the rho-free network, log g_rho per rho, or the flown-path deviations); ``fit_normalisation``
computes the statistics that the checkpoint stores. Training runs ``eval_every`` steps per
compiled chunk (lax.scan over pre-drawn mini-batch indices) and keeps the parameters of the best
validation loss; it stops at ``max_steps`` or when the validation loss has not improved for
``patience`` evaluations (a step budget with early stopping, not a fixed epoch count).

Metrics (``spearman``, ``r2``) are plain numpy so that they do not need scipy.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from planner import penalty as pen


@dataclass(frozen=True)
class TrainConfig:
    """SGD with momentum (paper: momentum 0.9, batch 64). Learning rate: cosine decay from
    ``lr`` over ``max_steps`` (after ``warmup`` linear steps)."""

    lr: float = 3e-3
    momentum: float = 0.9
    batch: int = 64
    max_steps: int = 20000
    warmup: int = 200
    eval_every: int = 500
    patience: int = 8
    seed: int = 0

    def __post_init__(self):
        if not self.lr > 0 or not 0 <= self.momentum < 1:
            raise ValueError(f"need lr > 0 and momentum in [0, 1), got {self.lr}, {self.momentum}")
        if self.batch < 1 or self.max_steps < 1 or self.eval_every < 1 or self.patience < 1:
            raise ValueError("batch, max_steps, eval_every and patience must be >= 1")


class TrainResult(NamedTuple):
    params: object  # best-validation parameters (float32)
    history: tuple  # ((step, train_loss, val_loss), ...)
    best_step: int
    best_val: float
    steps: int


def fit_normalisation(x: np.ndarray, floor: float = 1e-4):
    """(mean, std) per column; a (near) constant column gets std 1 so that it maps to 0, not to
    a huge value. The floor is well above float32 rounding of the features (SI units, magnitudes
    up to ~10): a column that only rounding moves (the reference's initial acceleration when every
    training window starts at rest: std 1e-6 in one dataset) is constant, and a flight whose window
    starts accelerating must not read as 1e5 standard deviations outside the training set."""
    x = np.asarray(x, np.float64)
    m = x.mean(axis=0)
    s = x.std(axis=0)
    s = np.where(s < floor, 1.0, s)
    return m.astype(np.float32), s.astype(np.float32)


@dataclass(frozen=True)
class GridLoss:
    """Loss of the rho-free network on the quantity the planner uses: the network outputs
    normalised (log E, log U); for every rho of the grid, log g_hat_rho =
    logaddexp(log rho + log E_hat, log U_hat) is compared with the true log g_rho in units of
    its training standard deviation, plus ``direct`` times the plain (log E, log U) error (keeps
    E_hat and U_hat individually meaningful). y holds [(log E, log U) normalised, log g_rho ...]."""

    rhos: tuple[float, ...]
    y_mean: tuple[float, float]
    y_std: tuple[float, float]
    g_mean: tuple[float, ...]
    g_std: tuple[float, ...]
    direct: float = 0.1

    def __call__(self, pred, y):
        le = pred[:, 0] * self.y_std[0] + self.y_mean[0]
        lu = pred[:, 1] * self.y_std[1] + self.y_mean[1]
        lr = jnp.log(jnp.asarray(self.rhos, jnp.float32))
        lg = jnp.logaddexp(lr[None, :] + le[:, None], lu[:, None])
        gs = jnp.asarray(self.g_std, jnp.float32)  # the mean cancels in lg - y
        grid = jnp.mean(((lg - y[:, 2:]) / gs) ** 2)
        return grid + self.direct * jnp.mean((pred - y[:, :2]) ** 2)


def _loss(loss_fn, params, hidden, out, x, y):
    pred = pen.apply_mlp(params, hidden, out, x)
    if loss_fn is None:
        return jnp.mean((pred - y) ** 2)
    return loss_fn(pred, y)


def make_optimizer(cfg: TrainConfig):
    sched = optax.warmup_cosine_decay_schedule(
        0.0, cfg.lr, max(1, min(cfg.warmup, cfg.max_steps - 1)), cfg.max_steps, end_value=cfg.lr * 1e-2
    )
    return optax.sgd(sched, momentum=cfg.momentum)


def _chunk_fn(hidden, out, opt, loss_fn):
    @jax.jit
    def run(params, opt_state, x, y, idx):
        def body(carry, b):
            p, s = carry
            loss, g = jax.value_and_grad(lambda q: _loss(loss_fn, q, hidden, out, x[b], y[b]))(p)
            upd, s = opt.update(g, s, p)
            return (optax.apply_updates(p, upd), s), loss

        (params, opt_state), losses = jax.lax.scan(body, (params, opt_state), idx)
        return params, opt_state, jnp.mean(losses)

    return run


def _eval_fn(hidden, out, loss_fn):
    return jax.jit(lambda p, a, b: _loss(loss_fn, p, hidden, out, a, b) * a.shape[0])


def _batched_loss(f, params, x, y, chunk: int = 4096) -> float:
    tot = 0.0
    for s in range(0, x.shape[0], chunk):
        tot += float(f(params, x[s : s + chunk], y[s : s + chunk]))
    return tot / x.shape[0]


def train_mlp(
    x: np.ndarray,
    y: np.ndarray,
    x_val: np.ndarray,
    y_val: np.ndarray,
    hidden: Sequence[int],
    cfg: TrainConfig = TrainConfig(),
    callback: Callable[[int, float, float], None] | None = None,
    loss_fn: Callable | None = None,
    n_out: int | None = None,
) -> TrainResult:
    """Fit MLP(hidden, n_out) to normalised (x, y) (mean squared error, or ``loss_fn(pred, y)``;
    n_out defaults to y.shape[1]); returns the best-validation parameters.

    ``callback(step, train_loss, val_loss)`` after each evaluation (progress bars)."""
    x = jnp.asarray(x, jnp.float32)
    y = jnp.asarray(y, jnp.float32)
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0]:
        raise ValueError(f"need x (n, d) and y (n, k) with the same n, got {x.shape}, {y.shape}")
    if x.shape[0] < cfg.batch:
        raise ValueError(f"training set of {x.shape[0]} samples is smaller than a batch ({cfg.batch})")
    hidden = tuple(int(h) for h in hidden)
    out = int(y.shape[1] if n_out is None else n_out)
    key = jax.random.PRNGKey(cfg.seed)
    params = pen.init_mlp(key, x.shape[1], hidden, out)
    opt = make_optimizer(cfg)
    opt_state = opt.init(params)
    run = _chunk_fn(hidden, out, opt, loss_fn)
    evaluate = _eval_fn(hidden, out, loss_fn)
    x_val, y_val = jnp.asarray(x_val, jnp.float32), jnp.asarray(y_val, jnp.float32)
    rng = np.random.default_rng(cfg.seed)
    n = x.shape[0]
    perm, pos = rng.permutation(n), 0
    best = (math.inf, params, 0)
    history = []
    bad = 0
    step = 0
    while step < cfg.max_steps:
        k = min(cfg.eval_every, cfg.max_steps - step)
        idx = np.empty((k, cfg.batch), np.int32)
        for i in range(k):  # epochs of reshuffled permutations (no sample repeats within one)
            if pos + cfg.batch > n:
                perm, pos = rng.permutation(n), 0
            idx[i] = perm[pos : pos + cfg.batch]
            pos += cfg.batch
        params, opt_state, tl = run(params, opt_state, x, y, jnp.asarray(idx))
        step += k
        vl = _batched_loss(evaluate, params, x_val, y_val)
        tl = float(tl)
        history.append((step, tl, vl))
        if callback is not None:
            callback(step, tl, vl)
        if not math.isfinite(tl):
            raise FloatingPointError(f"training diverged at step {step} (loss {tl}); lower the learning rate")
        if vl < best[0]:
            best, bad = (vl, params, step), 0
        else:
            bad += 1
            if bad >= cfg.patience:
                break
    return TrainResult(params=best[1], history=tuple(history), best_step=best[2], best_val=best[0], steps=step)


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------


def _ranks(a: np.ndarray) -> np.ndarray:
    """Ranks with ties averaged."""
    a = np.asarray(a, np.float64)
    order = np.argsort(a, kind="mergesort")
    ranks = np.empty(a.shape[0], np.float64)
    ranks[order] = np.arange(a.shape[0], dtype=np.float64)
    s = a[order]
    i = 0
    while i < len(s):  # average tied runs
        j = i
        while j + 1 < len(s) and s[j + 1] == s[i]:
            j += 1
        if j > i:
            ranks[order[i : j + 1]] = 0.5 * (i + j)
        i = j + 1
    return ranks


def spearman(pred, true) -> float:
    """Spearman rank correlation."""
    rp, rt = _ranks(pred), _ranks(true)
    rp -= rp.mean()
    rt -= rt.mean()
    den = math.sqrt(float(np.sum(rp * rp) * np.sum(rt * rt)))
    return float(np.sum(rp * rt) / den) if den > 0 else float("nan")


def r2(pred, true) -> float:
    """Coefficient of determination of pred for true: 1 - SS_res / SS_tot."""
    pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    ss_tot = float(np.sum((true - true.mean()) ** 2))
    return 1.0 - float(np.sum((pred - true) ** 2)) / ss_tot if ss_tot > 0 else float("nan")


def config_pairs(cfg: TrainConfig):
    return tuple((f.name, getattr(cfg, f.name)) for f in dataclasses.fields(cfg))


# --------------------------------------------------------------------------------------------
# From datasets to a LearnedPenalty
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PenaltySpec:
    """What to fit: ``mode`` "rho_free" (one network, outputs log E and log U) or "per_rho" (the
    paper's one network per rho); ``rhos`` the rho values measured (per rho: trained);
    ``hidden`` the cost network's widths (paper, quadrotor: 500, 400, 200); ``flown_hidden``
    the flown-path head's; ``layout`` the input layout; ``storage_dtype`` of the saved weights."""

    mode: str = "rho_free"
    rhos: tuple[float, ...] = (1.0, 3.0, 10.0, 30.0, 100.0)
    hidden: tuple[int, ...] = (500, 400, 200)
    flown_hidden: tuple[int, ...] = (256, 256)
    layout_kind: str = "relative"
    stride: int = 5
    storage_dtype: str = "float16"
    domain_margin: float = 0.05
    val_fraction_mod: int = 10  # sets with index % this == 0 are the validation split
    direct_weight: float = 0.1  # rho-free: weight of the plain (log E, log U) loss (GridLoss)

    def __post_init__(self):
        if self.mode not in pen.MODES:
            raise ValueError(f"mode must be one of {pen.MODES}, got {self.mode!r}")
        object.__setattr__(self, "rhos", tuple(float(r) for r in self.rhos))
        if not self.rhos or any(not r > 0 for r in self.rhos):
            raise ValueError(f"rhos must be positive, got {self.rhos}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "flown_hidden", tuple(int(h) for h in self.flown_hidden))
        if any(h < 1 for h in self.hidden + self.flown_hidden):
            raise ValueError(f"hidden widths must be >= 1, got {self.hidden} / {self.flown_hidden}")
        if self.stride < 1:
            raise ValueError(f"stride must be >= 1, got {self.stride}")


class FitOutput(NamedTuple):
    penalty: pen.LearnedPenalty
    test_log_true: dict  # rho -> (n_test,) log g from rollouts
    test_log_pred: dict  # rho -> (n_test,) log g_hat
    results: tuple  # TrainResult per trained network (cost networks, then the flown head)


def _layout_for(ds, spec: PenaltySpec):
    from planner import features as ft

    stride = spec.stride if ds.config.system == "quadrotor" else 1
    return ft.FeatureLayout(system=ds.config.system, kind=spec.layout_kind, N=ds.config.N, stride=stride)


def dataset_inputs(ds, layout):
    """mu for every sample of ds (numpy (n, layout.size))."""
    from planner import dataset as dsm
    from planner import features as ft

    return dsm.map_inputs(ds, lambda x0, r: ft.featurize(layout, x0, r))


def _targets(ds, spec: PenaltySpec) -> np.ndarray:
    if spec.mode == "rho_free":
        return np.stack([np.log(ds.E), np.log(ds.U)], axis=1)
    return np.stack([np.log(ds.g(r)) for r in spec.rhos], axis=1)


def fit_penalty(
    train,
    test,
    spec: PenaltySpec,
    cfg: TrainConfig = TrainConfig(),
    code_version: str = "unknown",
    callback: Callable[[str, int, float, float], None] | None = None,
) -> FitOutput:
    """Fit a LearnedPenalty on dataset ``train`` and measure it on ``test`` (planner.dataset.Dataset,
    same DatasetConfig up to size, other seed). ``callback(network_name, step, train, val)``."""
    from planner import dataset as dsm
    from planner import features as ft

    if (
        train.config.system != test.config.system
        or train.config.policy != test.config.policy
        or train.config.vehicle != test.config.vehicle
        or train.config.N != test.config.N
    ):
        raise ValueError("train and test datasets must share system, policy, vehicle and N")
    if train.seed == test.seed:
        raise ValueError("the test set must be drawn with another seed than the training set")
    layout = _layout_for(train, spec)
    sysname = train.config.system
    fidx = train.config.flown_indices
    # One pass over the training set: network inputs, domain summary, flown-path targets.
    both = dsm.map_inputs_with_flown(
        train,
        lambda x0, r, fl: jnp.concatenate(
            [
                ft.featurize(layout, x0, r),
                pen.domain_features(sysname, x0, r),
                dsm.flown_deviation(sysname, x0, r, fl, fidx),
            ]
        ),
    )
    n_dom = len(pen.domain_names(sysname))
    mu = both[:, : layout.size]
    dom = both[:, layout.size : layout.size + n_dom]
    Dv = both[:, layout.size + n_dom :]
    mu_mean, mu_std = fit_normalisation(mu)
    z = (mu - mu_mean) / mu_std
    val = (train.family["set_index"] % spec.val_fraction_mod) == 0
    tr = ~val
    Y = _targets(train, spec)
    y_mean, y_std = fit_normalisation(Y)
    Yn = (Y - y_mean) / y_std
    d_mean, d_std = fit_normalisation(Dv)
    Dn = (Dv - d_mean) / d_std

    def cb(name):
        return None if callback is None else (lambda s, a, b: callback(name, s, a, b))

    results, cost_params = [], []
    if spec.mode == "rho_free":
        G = np.stack([np.log(train.g(r)) for r in spec.rhos], axis=1)
        g_mean, g_std = fit_normalisation(G)
        loss = GridLoss(
            rhos=spec.rhos,
            y_mean=tuple(map(float, y_mean)),
            y_std=tuple(map(float, y_std)),
            g_mean=tuple(map(float, g_mean)),
            g_std=tuple(map(float, g_std)),
            direct=spec.direct_weight,
        )
        Yg = np.concatenate([Yn, G], axis=1)
        r = train_mlp(
            z[tr], Yg[tr], z[val], Yg[val], spec.hidden, cfg, cb("cost (log E, log U)"), loss_fn=loss, n_out=2
        )
        results.append(r)
        cost_params.append(r.params)
    else:
        for i, rho in enumerate(spec.rhos):
            r = train_mlp(
                z[tr], Yn[tr, i : i + 1], z[val], Yn[val, i : i + 1], spec.hidden, cfg, cb(f"cost rho={rho:g}")
            )
            results.append(r)
            cost_params.append(r.params)
    rf_ = train_mlp(z[tr], Dn[tr], z[val], Dn[val], spec.flown_hidden, cfg, cb("flown path"))
    results.append(rf_)

    # Training domain: the summary features' maxima (plus margin) and the largest input z-score.
    zmax = np.max(np.abs(z), axis=1)
    names = pen.domain_names(sysname) + ("input_zscore",)
    lim = np.concatenate([dom.max(axis=0), [zmax.max()]]) * (1.0 + spec.domain_margin)
    domain = pen.TrainingDomain(names=names, limits=tuple(float(v) for v in lim), margin=spec.domain_margin)

    _, policy, vehicle = dsm.make_system_policy(sysname, train.config.policy, train.config.vehicle)
    pname, gains = pen.describe_policy(policy)
    vname, vpars = pen.describe_vehicle(vehicle)
    f32 = lambda a: tuple(float(v) for v in np.asarray(a, np.float32))
    meta = pen.PenaltyMeta(
        system=sysname,
        policy=pname,
        policy_gains=gains,
        vehicle=vname,
        vehicle_params=vpars,
        mode=spec.mode,
        rhos=spec.rhos,
        rho_range=(min(spec.rhos), max(spec.rhos)),
        D=tuple(train.config.D),
        N=train.config.N,
        dt=train.config.dt,
        layout=layout,
        hidden=spec.hidden,
        flown_hidden=spec.flown_hidden,
        flown_indices=train.config.flown_indices,
        normalisation=pen.Normalisation(
            mu_mean=f32(mu_mean),
            mu_std=f32(mu_std),
            y_mean=f32(y_mean),
            y_std=f32(y_std),
            d_mean=f32(d_mean),
            d_std=f32(d_std),
        ),
        domain=domain,
        dataset_seed=train.seed,
        dataset_size=train.size,
        dataset_config=dsm.config_pairs(train.config),
        test_seed=test.seed,
        test_size=test.size,
        train_config=config_pairs(cfg)
        + tuple(("spec." + f.name, getattr(spec, f.name)) for f in dataclasses.fields(spec)),
        storage_dtype=spec.storage_dtype,
        code_version=code_version,
    )
    p = pen.make_penalty(meta, cost_params, rf_.params)

    # Held-out fidelity, measured on the stored (storage_dtype) weights (one pass: cost terms
    # and flown path).
    k = len(fidx)
    if p.meta.mode == "rho_free":
        terms = lambda x0, r: jnp.stack(p.log_terms(x0, r))
    else:
        terms = lambda x0, r: p.log_terms(x0, r)
    both = dsm.map_inputs(test, lambda x0, r: jnp.concatenate([terms(x0, r), p.flown_hat(x0, r).reshape(-1)]))
    lt, fl = both[:, : -3 * k], both[:, -3 * k :].reshape(-1, k, 3)
    if p.meta.mode == "rho_free":
        pred = {r: np.logaddexp(np.log(r) + lt[:, 0], lt[:, 1]) for r in spec.rhos}
    else:
        pred = {r: lt[:, i] for i, r in enumerate(spec.rhos)}
    true = {r: np.log(test.g(r)) for r in spec.rhos}
    metrics = tuple(
        pen.RhoMetrics(rho=r, spearman=spearman(pred[r], true[r]), r2=r2(pred[r], true[r]), n=test.size)
        for r in spec.rhos
    )
    flown_rmse = float(np.sqrt(np.mean(np.sum((fl - test.flown) ** 2, axis=-1))))
    meta = dataclasses.replace(meta, metrics=metrics, flown_rmse=flown_rmse)
    p = dataclasses.replace(p, meta=pen.canonical_meta(meta))
    return FitOutput(penalty=p, test_log_true=true, test_log_pred=pred, results=tuple(results))
