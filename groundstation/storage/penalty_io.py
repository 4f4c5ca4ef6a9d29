"""Files of the learned tracking penalty: checkpoints, datasets and fidelity reports.

Checkpoint = two files with one stem: ``STEM.json`` (planner.penalty.PenaltyMeta, strict JSON)
and ``STEM.msgpack`` (flax msgpack of the weights in their storage dtype). Saving then loading
gives back the same weights bit for bit and equal metadata. ``load_penalty`` refuses a checkpoint
that does not fit the mission (planner.penalty.PenaltyMismatch names the field) and raises
``CheckpointError`` for a missing or malformed file (the CLI's exit code 8).

Shipped checkpoints live in planner/checkpoints/ (package data): ``shipped_path(system, policy,
vehicle)``.

Dataset = one ``.npz`` with every array of planner.dataset.Dataset plus its DatasetConfig (JSON)
and seed, so that the file says how to regenerate itself.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from groundstation.storage import jsonio
from groundstation.storage.paths import REPO_ROOT
from planner import penalty as pen

CHECKPOINT_DIR = REPO_ROOT / "planner" / "checkpoints"


class CheckpointError(Exception):
    """A penalty checkpoint or dataset file that is missing or cannot be read."""


def checkpoint_stem(system: str, policy: str, vehicle: str) -> str:
    """File stem of a checkpoint: ``{system}_{policy}_{vehicle}``."""
    return f"{system}_{policy}_{vehicle}"


def shipped_path(system: str, policy: str, vehicle: str) -> Path:
    """Stem path of the shipped checkpoint for (system, policy, vehicle) (may not exist)."""
    return CHECKPOINT_DIR / checkpoint_stem(system, policy, vehicle)


def checkpoint_paths(path) -> tuple[Path, Path]:
    """(json, msgpack) paths for a stem, a .json or a .msgpack path."""
    p = Path(path)
    if p.suffix in (".json", ".msgpack"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".json"), p.with_name(p.name + ".msgpack")


def save_penalty(p: pen.LearnedPenalty, path) -> tuple[Path, Path]:
    """Write STEM.json and STEM.msgpack; returns their paths."""
    meta_text, weights = pen.penalty_to_bytes(p)
    jp, mp = checkpoint_paths(path)
    jsonio.write_bytes_atomic(mp, weights)
    jsonio.write_bytes_atomic(jp, (meta_text + "\n").encode())
    return jp, mp


def load_penalty(
    path,
    *,
    system: str | None = None,
    policy=None,
    vehicle=None,
    rho: float | None = None,
    N: int | None = None,
    dt: float | None = None,
    D: Sequence[float] | None = None,
) -> pen.LearnedPenalty:
    """Read a checkpoint and check it against the mission (arguments left None are not checked).

    Raises CheckpointError (missing / unreadable / inconsistent files) or PenaltyMismatch."""
    jp, mp = checkpoint_paths(path)
    for f in (jp, mp):
        if not f.is_file():
            raise CheckpointError(f"penalty checkpoint file not found: {f}")
    try:
        p = pen.penalty_from_bytes(jp.read_text(), mp.read_bytes())
    except pen.PenaltyFormatError as e:
        raise CheckpointError(f"penalty checkpoint {jp.with_suffix('')}: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CheckpointError(f"cannot read penalty checkpoint {jp.with_suffix('')}: {e}") from None
    pen.check_compatible(p.meta, system=system, policy=policy, vehicle=vehicle, rho=rho, N=N, dt=dt, D=D)
    return p


def load_shipped(system: str, policy, vehicle, **kw) -> pen.LearnedPenalty:
    """The shipped checkpoint for (system, policy, vehicle); policy / vehicle may be objects (then
    every gain and vehicle parameter is checked too) or names."""
    pname = policy if isinstance(policy, str) else pen.describe_policy(policy)[0]
    vname = vehicle if isinstance(vehicle, str) else pen.describe_vehicle(vehicle)[0]
    return load_penalty(shipped_path(system, pname, vname), system=system, policy=policy, vehicle=vehicle, **kw)


# --------------------------------------------------------------------------------------------
# Datasets
# --------------------------------------------------------------------------------------------


def save_dataset(ds, path) -> Path:
    """One compressed .npz: arrays, ``config_json`` and ``seed``."""
    from planner import dataset as dsm

    path = Path(path)
    arrays = {"E": ds.E, "U": ds.U, "flown": ds.flown}
    for k, v in ds.x0.items():
        arrays[f"x0_{k}"] = v
    for k, v in ds.family.items():
        arrays[f"family_{k}"] = v
    for k in ("breaks", "coefficients", "refs"):
        v = getattr(ds, k)
        if v is not None:
            arrays[k] = v
    cfg = dict(dsm.config_pairs(ds.config))
    arrays["config_json"] = np.array(json.dumps(cfg))
    arrays["seed"] = np.array(ds.seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
    return path


def load_dataset(path):
    """Inverse of ``save_dataset``; CheckpointError if the file is missing or malformed."""
    from planner import dataset as dsm

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"dataset file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            cfg = dsm.config_from_pairs(json.loads(str(z["config_json"])).items())
            x0 = {k[3:]: z[k] for k in z.files if k.startswith("x0_")}
            fam = {k[7:]: z[k] for k in z.files if k.startswith("family_")}
            get = lambda k: z[k] if k in z.files else None
            return dsm.Dataset(
                config=cfg,
                seed=int(z["seed"]),
                x0=x0,
                breaks=get("breaks"),
                coefficients=get("coefficients"),
                refs=get("refs"),
                E=z["E"],
                U=z["U"],
                flown=z["flown"],
                family=fam,
            )
    except (KeyError, ValueError, OSError, TypeError) as e:
        raise CheckpointError(f"malformed dataset file {path}: {e}") from None


# --------------------------------------------------------------------------------------------
# Fidelity reports
# --------------------------------------------------------------------------------------------


def write_report(
    out_dir, name: str, p: pen.LearnedPenalty, log_true: dict, log_pred: dict, extra: dict | None = None
) -> tuple[Path, Path, Path]:
    """results/penalty/NAME.{md,json,png}: held-out Spearman and R^2 of log g per rho and a
    predicted-vs-true scatter (one subplot per rho)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    m = p.meta
    rows = [dataclasses.asdict(x) for x in m.metrics]
    doc = dict(
        name=name,
        system=m.system,
        policy=m.policy,
        vehicle=m.vehicle,
        mode=m.mode,
        layout=dataclasses.asdict(m.layout),
        hidden=list(m.hidden),
        dataset_seed=m.dataset_seed,
        dataset_size=m.dataset_size,
        test_seed=m.test_seed,
        test_size=m.test_size,
        flown_rmse_m=m.flown_rmse,
        code_version=m.code_version,
        metrics=rows,
        targets=dict(spearman=0.95, r2=0.9),
    )
    if extra:
        doc.update(extra)
    jp = out / f"{name}.json"
    jp.write_text(json.dumps(pen._json_float(doc), indent=1, allow_nan=False) + "\n")

    rhos = sorted(log_true)
    fig, axes = plt.subplots(1, len(rhos), figsize=(3.2 * len(rhos), 3.3), squeeze=False)
    for ax, r in zip(axes[0], rhos):
        t, q = np.asarray(log_true[r]), np.asarray(log_pred[r])
        ax.scatter(t, q, s=3, alpha=0.35)
        lo, hi = float(min(t.min(), q.min())), float(max(t.max(), q.max()))
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        mm = next(x for x in m.metrics if abs(x.rho - r) < 1e-9)
        ax.set_title(f"rho={r:g}: Spearman {mm.spearman:.3f}, R2 {mm.r2:.3f}", fontsize=8)
        ax.set_xlabel("true log g (rollout)")
        ax.set_ylabel("predicted log g_hat")
    fig.suptitle(f"{m.system} / {m.policy} / {m.vehicle} ({m.mode}), held-out n={m.test_size}", fontsize=9)
    fig.tight_layout()
    pp = out / f"{name}.png"
    fig.savefig(pp, dpi=90)
    plt.close(fig)

    lines = [
        f"# Learned tracking penalty: {m.system} / {m.policy} / {m.vehicle}",
        "",
        f"Mode `{m.mode}`, layout `{m.layout.kind}` (stride {m.layout.stride}, {m.layout.size} inputs), "
        f"hidden {list(m.hidden)}, weights stored as {m.storage_dtype}.",
        f"Training set: seed {m.dataset_seed}, {m.dataset_size} rollouts. Held-out test set: seed "
        f"{m.test_seed}, {m.test_size} rollouts (drawn like the training set). Code {m.code_version}.",
        "",
        "| rho | Spearman (log g) | R^2 (log g) | n |",
        "|---:|---:|---:|---:|",
    ]
    lines += [f"| {x.rho:g} | {x.spearman:.4f} | {x.r2:.4f} | {x.n} |" for x in m.metrics]
    lines += [
        "",
        f"Flown-path head: RMS position error {m.flown_rmse * 100:.2f} cm over {len(m.flown_indices)} points per path.",
        "",
        f"![scatter]({pp.name})",
        "",
    ]
    if extra:
        lines += ["## Extra", "", "```json", json.dumps(pen._json_float(extra), indent=1), "```", ""]
    mp = out / f"{name}.md"
    mp.write_text("\n".join(lines))
    return mp, jp, pp
