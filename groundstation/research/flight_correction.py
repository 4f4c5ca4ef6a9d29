"""The learned penalty corrected by flights: ``groundstation correct``.

The penalty g_hat(x_0, r) is learned from rollouts of the emulation; on a real vehicle the true cost
g = rho E + U of a window (E of the true path: ``groundstation dataset`` labels flights with the
ground truth) also carries what the emulation does not have. On PX4 v1.16 SITL that is mostly
EKF2's error: the true path is off the estimate by 0.2-0.4 m RMS, and the true g of a window is
3-12 x what the emulation predicts (groundstation.research.identify).

The correction is a residual model on top of the network, fitted on flights (the paper's future
work): log g = log g_hat + c . phi, with phi = (1, log g_hat, the reference's RMS speed, RMS
acceleration and RMS yaw rate, |v_0|), standardised on the fit samples, c by ridge least squares
(lambda 1e-2 on the standardised features). It is small on purpose: a few flights of four windows
each cannot carry more, and every feature is a smooth function of the plan, so the corrected
penalty stays differentiable.

Reported on flights not fitted on, before (g_hat alone) and after (corrected): the median |log
(g_hat / g)| (0.69 is a factor 2), the mean log ratio (the bias), the rank correlation (Spearman)
of prediction and truth, which is what decides between plans. A correction that only moves the
level (the bias) makes the prediction right and changes no plan; only the plan-dependent
coefficients can.

Exit codes of ``run_correct``: 0 written, 2 usage (datasets of another closed loop, too few
samples), 8 unreadable dataset or checkpoint.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundstation.exit_codes import ExitCode

FEATURES = ("1", "log g_hat", "rms speed ref", "rms accel ref", "rms yaw rate ref", "|v0|")
RIDGE = 1e-2


class CorrectionError(Exception):
    """Datasets that cannot be used (exit 2)."""

    exit_code = ExitCode.USAGE


@dataclass(frozen=True)
class FlightSet:
    """Samples of ``groundstation dataset`` files: g (n,) true cost at rho, refs (n, N+1, 14),
    x0 (QuadState fields), labels, sources."""

    g: np.ndarray
    refs: np.ndarray
    x0: dict
    labels: tuple[str, ...]
    policy: str
    vehicle: str
    files: tuple[str, ...]
    flights: tuple[str, ...] = ()  # the source flight folders by name


def load_sets(paths, rho: float) -> FlightSet:
    """Read and join dataset files (.npz of ``groundstation dataset``); g = rho E + U (U = 0 where
    unknown: it is under 1 % of g on these flights)."""
    gs, refs, labels, x0s, files, flights = [], [], [], [], [], []
    pv = set()
    for p in paths:
        p = Path(p)
        try:
            with np.load(p, allow_pickle=False) as z:
                meta = json.loads(str(z["meta_json"]))
                E, U = np.asarray(z["E"], float), np.asarray(z["U"], float)
                refs.append(np.asarray(z["refs"], np.float32))
                x0s.append({k: np.asarray(z[f"x0_{k}"], np.float32) for k in ("p", "v", "R", "c", "w")})
        except (OSError, KeyError, ValueError) as exc:
            raise OSError(f"{p}: not a flight dataset of groundstation dataset ({exc})") from None
        pv.add((meta.get("policy"), meta.get("vehicle")))
        gs.append(rho * E + np.where(np.isfinite(U), U, 0.0))
        for src in meta.get("sources", []):
            labels.extend(src.get("labels") or ["estimate"] * len(src.get("windows", [])))
            flights.append(Path(str(src.get("folder", "?"))).name)
        files.append(str(p))
    if len(pv) != 1:
        raise CorrectionError(f"datasets of different closed loops (policy, vehicle): {sorted(pv)}")
    policy, vehicle = pv.pop()
    x0 = {k: np.concatenate([d[k] for d in x0s]) for k in ("p", "v", "R", "c", "w")}
    return FlightSet(
        g=np.concatenate(gs),
        refs=np.concatenate(refs),
        x0=x0,
        labels=tuple(labels),
        policy=policy,
        vehicle=vehicle,
        files=tuple(files),
        flights=tuple(flights),
    )


def predictions(pen, fs: FlightSet, rho: float) -> np.ndarray:
    """g_hat of every sample (the network, at rho)."""
    import jax.numpy as jnp

    from planner.quadrotor import QuadState

    out = np.empty(len(fs.g))
    for i in range(len(fs.g)):
        x = QuadState(**{k: jnp.asarray(fs.x0[k][i]) for k in ("p", "v", "R", "c", "w")})
        out[i] = float(pen.g_hat(x, jnp.asarray(fs.refs[i]), rho))
    return out


def features(g_hat: np.ndarray, fs: FlightSet) -> np.ndarray:
    """phi (n, len(FEATURES)) before standardisation (module docstring)."""
    r = fs.refs.astype(float)
    speed = np.sqrt(np.mean(np.sum(r[:, :, 3:6] ** 2, axis=2), axis=1))
    acc = np.sqrt(np.mean(np.sum(r[:, :, 6:9] ** 2, axis=2), axis=1))
    yaw_rate = np.sqrt(np.mean(r[:, :, 13] ** 2, axis=1))
    v0 = np.linalg.norm(fs.x0["v"].astype(float), axis=1)
    return np.column_stack([np.ones(len(g_hat)), np.log(g_hat), speed, acc, yaw_rate, v0])


def fit(phi: np.ndarray, g_hat: np.ndarray, g: np.ndarray) -> dict:
    """Ridge least squares of log(g / g_hat) on the standardised features (the constant not
    standardised and not penalised)."""
    if len(g) < 2 * phi.shape[1]:
        raise CorrectionError(f"{len(g)} fit samples for {phi.shape[1]} coefficients: fly more")
    mu = phi.mean(axis=0)
    sd = phi.std(axis=0)
    mu[0], sd[0] = 0.0, 1.0
    sd[sd == 0] = 1.0
    Z = (phi - mu) / sd
    y = np.log(g) - np.log(g_hat)
    P = RIDGE * len(y) * np.eye(Z.shape[1])
    P[0, 0] = 0.0
    c = np.linalg.solve(Z.T @ Z + P, Z.T @ y)
    return {"features": list(FEATURES), "mean": mu.tolist(), "scale": sd.tolist(), "coef": c.tolist(), "ridge": RIDGE}


def apply(model: dict, phi: np.ndarray, g_hat: np.ndarray) -> np.ndarray:
    Z = (phi - np.asarray(model["mean"])) / np.asarray(model["scale"])
    return g_hat * np.exp(Z @ np.asarray(model["coef"]))


def errors(pred: np.ndarray, g: np.ndarray) -> dict:
    """Prediction error figures of the module docstring."""
    from planner.training import spearman

    lr = np.log(pred) - np.log(g)
    return {
        "n": int(len(g)),
        "median_abs_log_ratio": float(np.median(np.abs(lr))),
        "mean_log_ratio": float(np.mean(lr)),
        "median_ratio": float(np.exp(np.median(lr))),
        "spearman": spearman(pred, g) if len(g) > 2 else math.nan,
        "within_20pct": float(np.mean(np.abs(pred / g - 1) <= 0.2)),
    }


def add_correct_arguments(parser) -> None:
    """``groundstation correct --fit DATA... --held-out DATA... --out FILE [--checkpoint STEM]``."""
    parser.description = (
        "Correct the learned penalty with flights: fit a residual model log g = log g_hat + c.phi on "
        "the --fit datasets (groundstation dataset, labelled with the ground truth) and report the "
        "prediction error of g on the --held-out datasets before and after. Writes FILE (.json: the "
        "model and the figures). Exit 0 written, 2 usage, 8 unreadable dataset or checkpoint."
    )
    parser.add_argument("--fit", nargs="+", required=True, metavar="DATASET")
    parser.add_argument("--held-out", nargs="+", required=True, metavar="DATASET")
    parser.add_argument("--out", required=True, metavar="FILE")
    parser.add_argument(
        "--checkpoint", default=None, help="penalty stem (default: the shipped one of the data's closed loop)"
    )
    parser.add_argument("--rho", type=float, default=10.0, help="rho of g (default 10, the missions')")


def run_correct(args) -> int:
    from groundstation.storage import penalty_io as pio
    from planner.penalty import PenaltyMismatch

    if not args.rho > 0:
        print("groundstation correct: --rho must be > 0", file=sys.stderr)
        return ExitCode.USAGE
    try:
        fit_set = load_sets(args.fit, args.rho)
        test_set = load_sets(args.held_out, args.rho)
        if (fit_set.policy, fit_set.vehicle) != (test_set.policy, test_set.vehicle):
            raise CorrectionError("the --fit and --held-out datasets are of different closed loops")
        if args.checkpoint:
            pen = pio.load_penalty(args.checkpoint, system="quadrotor", policy=fit_set.policy)
        else:
            pen = pio.load_shipped("quadrotor", fit_set.policy, fit_set.vehicle)
    except CorrectionError as exc:
        print(f"groundstation correct: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    except (OSError, pio.CheckpointError, PenaltyMismatch) as exc:
        print(f"groundstation correct: {exc}", file=sys.stderr)
        return ExitCode.BAD_FILE
    gh_fit, gh_test = predictions(pen, fit_set, args.rho), predictions(pen, test_set, args.rho)
    phi_fit, phi_test = features(gh_fit, fit_set), features(gh_test, test_set)
    try:
        model = fit(phi_fit, gh_fit, fit_set.g)
    except CorrectionError as exc:
        print(f"groundstation correct: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    level = {
        "features": ["1"],
        "mean": [0.0],
        "scale": [1.0],
        "coef": [float(np.mean(np.log(fit_set.g) - np.log(gh_fit)))],
    }
    rec = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "policy": fit_set.policy,
        "vehicle": fit_set.vehicle,
        "rho": args.rho,
        "checkpoint": args.checkpoint or "shipped",
        "fit_flights": list(fit_set.flights),
        "held_out_flights": list(test_set.flights),
        "fit_labels": {k: fit_set.labels.count(k) for k in set(fit_set.labels)},
        "held_out_labels": {k: test_set.labels.count(k) for k in set(test_set.labels)},
        "model": model,
        "held_out": {
            "g_hat": errors(gh_test, test_set.g),
            "level_only": errors(apply(level, phi_test[:, :1], gh_test), test_set.g),
            "corrected": errors(apply(model, phi_test, gh_test), test_set.g),
        },
        "fit": {"g_hat": errors(gh_fit, fit_set.g), "corrected": errors(apply(model, phi_fit, gh_fit), fit_set.g)},
    }
    out = Path(args.out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(rec, indent=1))
    except OSError as exc:
        print(f"groundstation correct: cannot write {out}: {exc}", file=sys.stderr)
        return ExitCode.BAD_FILE
    h = rec["held_out"]
    for k in ("g_hat", "level_only", "corrected"):
        e = h[k]
        print(
            f"held out ({e['n']} windows), {k}: median |log ratio| {e['median_abs_log_ratio']:.3f} "
            f"(median ratio {e['median_ratio']:.3f}), Spearman {e['spearman']:.3f}, within 20 % {e['within_20pct']:.0%}"
        )
    print(f"wrote {out}")
    return ExitCode.OK
