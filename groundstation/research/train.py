"""`groundstation train`: generate the dataset, train the learned tracking penalty, write the
checkpoint and its held-out fidelity report.

    groundstation train --system quadrotor --policy px4_cascade --vehicle px4_sih --seed 0 \
        --out planner/checkpoints/quadrotor_px4_cascade_px4_sih

Writes: the training and test datasets (``--dataset-dir``, .npz with config and seed), the
checkpoint (``--out``.json + .msgpack) and results/penalty/NAME.{md,json,png}. ``--compare`` also
fits the other mode (one network per rho vs the rho-free network) on the same data and reports
both. The CLI (groundstation/cli.py) calls ``add_train_arguments(subparser)`` and
``run_train(args)``; ``python -m groundstation.research.train`` runs it stand-alone.

Exit codes: 0 ok, 2 bad arguments, 8 unreadable / unwritable file.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from groundstation.exit_codes import ExitCode
from groundstation.research.scoring import POLICIES
from groundstation.storage.paths import REPO_ROOT
from planner.params import PRESET_NAMES

DEFAULT_SETS = 4000
DEFAULT_TEST_SETS = 250


def add_train_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the `train` options to ``parser`` (a subparser of the CLI)."""
    parser.add_argument("--system", choices=("quadrotor", "unicycle"), default="quadrotor")
    parser.add_argument(
        "--policy",
        choices=("se3", "px4_cascade", "unicycle"),
        default=None,
        help="tracking policy (default: se3 for the quadrotor, unicycle for the unicycle)",
    )
    parser.add_argument(
        "--vehicle",
        choices=PRESET_NAMES,
        default=None,
        help="vehicle preset (default: hummingbird for se3, px4_sih for px4_cascade)",
    )
    parser.add_argument("--seed", type=int, default=0, help="training-set seed")
    parser.add_argument("--test-seed", type=int, default=None, help="held-out set seed (default seed + 1000)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="checkpoint stem (writes STEM.json and STEM.msgpack; default "
        "planner/checkpoints/{system}_{policy}_{vehicle})",
    )
    parser.add_argument(
        "--n-sets",
        type=int,
        default=None,
        help=f"waypoint sets in the training set (x refs-per-set rollouts; default {DEFAULT_SETS})",
    )
    parser.add_argument(
        "--test-sets", type=int, default=None, help=f"waypoint sets in the held-out set (default {DEFAULT_TEST_SETS})"
    )
    parser.add_argument("--refs-per-set", type=int, default=8)
    parser.add_argument(
        "--mode",
        choices=("rho_free", "per_rho"),
        default="per_rho",
        help="the paper's one network per rho (default: the better held-out fidelity "
        "in results/penalty/compare) or one network for log E and log U serving "
        "every rho in [min rho, max rho]",
    )
    parser.add_argument(
        "--compare", action="store_true", help="also fit the other mode on the same data and report both"
    )
    parser.add_argument(
        "--rhos",
        type=float,
        nargs="+",
        default=None,
        help="rho values (default 1 3 10 30 100; unicycle 0.1 0.3 1 3 10)",
    )
    parser.add_argument(
        "--hidden",
        type=int,
        nargs="+",
        default=None,
        help="cost-network widths (paper: 500 400 200 quadrotor, 1000 500 200 unicycle)",
    )
    parser.add_argument("--flown-hidden", type=int, nargs="+", default=[256, 256])
    parser.add_argument("--layout", choices=("relative", "paper_raw"), default="relative")
    parser.add_argument("--stride", type=int, default=5, help="reference subsampling of the relative layout")
    parser.add_argument("--max-steps", type=int, default=None, help="SGD step budget per network")
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--batch", type=int, default=64, help="SGD mini-batch (paper: 64)")
    parser.add_argument("--patience", type=int, default=8, help="evaluations without improvement before stopping")
    parser.add_argument("--train-seed", type=int, default=0, help="network initialisation / batch order seed")
    parser.add_argument("--dataset-dir", type=Path, default=REPO_ROOT / "data" / "penalty")
    parser.add_argument("--report-dir", type=Path, default=REPO_ROOT / "results" / "penalty")
    parser.add_argument(
        "--p-wide",
        type=float,
        default=0.0,
        help="probability of a free variant being a 'wide' null-space reference "
        "(planner.dataset; 0: the original families only)",
    )
    parser.add_argument(
        "--exact-sets",
        type=int,
        default=0,
        help="training waypoint sets whose free variants lie on the line from minimum "
        "jerk to the exact-bound optimum (one exact solve each; default 0)",
    )
    parser.add_argument(
        "--test-exact-sets",
        type=int,
        default=None,
        help="the same for the held-out set (default: exact-sets scaled to its size)",
    )
    parser.add_argument("--exact-rho", type=float, default=10.0, help="rho of the exact-bound and planned solves")
    parser.add_argument(
        "--planned-from",
        type=Path,
        default=None,
        help="checkpoint stem of a learned penalty whose dynamics-aware plans label the "
        "'planned line' family (data aggregation, planner.dataset)",
    )
    parser.add_argument(
        "--planned-sets",
        type=int,
        default=0,
        help="training waypoint sets (after the exact ones) planned with --planned-from",
    )
    parser.add_argument(
        "--test-planned-sets",
        type=int,
        default=None,
        help="the same for the held-out set (default: planned-sets scaled to its size)",
    )
    parser.add_argument(
        "--planned-trust", type=float, default=float("inf"), help="trust radius of the planned solves (default: none)"
    )
    parser.add_argument(
        "--offset-vel",
        type=float,
        default=None,
        help="std of the initial-velocity offsets, m/s (planner.dataset; default 0.15)",
    )
    parser.add_argument(
        "--offset-tilt", type=float, default=None, help="std of the initial roll/pitch offsets, rad (default 0.03)"
    )
    parser.add_argument(
        "--offset-rate", type=float, default=None, help="std of the initial body-rate offsets, rad/s (default 0.1)"
    )
    parser.add_argument("--quick", action="store_true", help="tiny data and networks (smoke test)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser


def code_version() -> str:
    """The checkpoint's code version: the repository's git commit (+ '-dirty' with uncommitted
    changes to tracked files), or 'unknown' outside git (groundstation.recording.log_folder)."""
    from groundstation.recording.log_folder import code_version as tree_version

    v = tree_version(REPO_ROOT)
    if not v["git_commit"]:
        return "unknown"
    return v["git_commit"] + ("-dirty" if v["git_dirty"] else "")


def _resolve(args) -> tuple[str, str, str]:
    """(system, policy, vehicle) of the arguments: the unicycle has one policy and vehicle; a quadrotor
    policy defaults to se3 and flies its own vehicle preset (scoring.POLICIES) unless ``--vehicle``."""
    system = args.system
    if system == "unicycle":
        policy, vehicle = args.policy or "unicycle", "unicycle"
        if policy != "unicycle":
            raise ValueError(f"the unicycle has only the 'unicycle' policy, got {policy!r}")
    else:
        policy = args.policy or "se3"
        if policy == "unicycle":
            raise ValueError("the 'unicycle' policy needs --system unicycle")
        vehicle = args.vehicle or POLICIES[policy].vehicle
    return system, policy, vehicle


def _progress(enabled: bool, total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="", disable=not enabled, file=sys.stderr, dynamic_ncols=True, leave=True)


def _dataset_name(stem: str, seed: int, cfg) -> str:
    """The dataset file name; the wide / exact-line families get their own suffix, so that such a
    dataset never replaces a default one of the same size."""
    tag = ""
    if cfg.p_wide > 0 or cfg.exact_sets > 0 or cfg.planned_sets > 0:
        tag = f"_wide{cfg.p_wide:g}_exact{cfg.exact_sets}"
    if cfg.planned_sets > 0:
        tag += f"_planned{cfg.planned_sets}_{cfg.planned_penalty[:8]}"
    from planner import dataset as dsm

    base = dsm.DatasetConfig()
    if (cfg.offset_vel, cfg.offset_tilt, cfg.offset_rate) != (base.offset_vel, base.offset_tilt, base.offset_rate):
        tag += f"_off{cfg.offset_vel:g}_{cfg.offset_tilt:g}_{cfg.offset_rate:g}"
    return f"{stem}_seed{seed}_n{cfg.size}{tag}_{_vehicle_tag(cfg)}.npz"


def _vehicle_tag(cfg) -> str:
    """8 hex digits of the vehicle preset's parameters: the dataset's config names its vehicle by
    preset, and a preset whose values change (an identified vehicle fitted again) must not find
    the rollouts of its old values."""
    import hashlib
    import json

    from planner.params import PRESETS

    if cfg.system != "quadrotor":  # the unicycle has no vehicle preset
        return "v0"
    text = json.dumps(dataclasses.asdict(PRESETS[cfg.vehicle]), sort_keys=True, default=str)
    return "v" + hashlib.sha256(text.encode()).hexdigest()[:8]


def _dataset(cfg, seed, path: Path, show: bool, penalty=None):
    """Generate (or reuse an identical saved) dataset and save it."""
    from groundstation.storage import penalty_io as pio
    from planner import dataset as dsm

    if path.is_file():
        try:
            old = pio.load_dataset(path)
            if old.config == cfg and old.seed == seed:
                print(f"reusing dataset {path} ({old.size} rollouts)", file=sys.stderr)
                return old, 0.0
        except pio.CheckpointError:
            pass
    bar = _progress(show, cfg.size, f"rollouts seed {seed}")
    t = time.perf_counter()
    last = [0]

    def tick(n):
        bar.update(n - last[0])
        last[0] = n

    n_solves = cfg.exact_sets + cfg.planned_sets
    ebar = _progress(show and n_solves > 0, n_solves, f"exact/planned solves seed {seed}")
    ds = dsm.generate(
        cfg, seed, progress=tick, exact_progress=ebar.update, penalty=penalty if cfg.planned_sets else None
    )
    dt = time.perf_counter() - t
    bar.close()
    ebar.close()
    pio.save_dataset(ds, path)
    return ds, dt


def _fit(train, test, spec, tcfg, show, version):
    from planner import training as tr

    bars = {}

    def cb(name, step, tl, vl):
        b = bars.get(name)
        if b is None:
            for old in bars.values():
                old.close()
            b = bars[name] = _progress(show, tcfg.max_steps, f"train {name}")
        b.update(step - b.n)
        b.set_postfix(train=f"{tl:.4f}", val=f"{vl:.4f}")

    t = time.perf_counter()
    out = tr.fit_penalty(train, test, spec, tcfg, code_version=version, callback=cb)
    for b in bars.values():
        b.close()
    return out, time.perf_counter() - t


def run_train(args) -> int:
    """Run `groundstation train` for parsed ``args``; returns the exit code."""
    from groundstation.storage import penalty_io as pio
    from planner import dataset as dsm
    from planner import penalty as pen
    from planner import training as tr

    try:
        system, policy, vehicle = _resolve(args)
        uni = system == "unicycle"
        n_sets = args.n_sets or (12 if args.quick else (1000 if uni else DEFAULT_SETS))
        test_sets = args.test_sets or (6 if args.quick else (50 if uni else DEFAULT_TEST_SETS))
        rhos = tuple(args.rhos or ((0.1, 0.3, 1.0, 3.0, 10.0) if uni else (1.0, 3.0, 10.0, 30.0, 100.0)))
        hidden = tuple(args.hidden or ((32, 32) if args.quick else ((1000, 500, 200) if uni else (500, 400, 200))))
        flown_hidden = (16,) if args.quick and args.flown_hidden == [256, 256] else tuple(args.flown_hidden)
        max_steps = args.max_steps or (300 if args.quick else 15000)
        kw = dict(system=system, policy=policy, vehicle=vehicle)
        if uni:
            from planner import unicycle as u

            kw.update(N=u.N, dt=u.DT, flown_stride=5, refs_per_set=1, chunk=64)
        else:
            kw.update(refs_per_set=args.refs_per_set)
        if args.p_wide or args.exact_sets or args.planned_sets:
            kw.update(p_wide=args.p_wide, exact_rho=args.exact_rho)
        for name in ("offset_vel", "offset_tilt", "offset_rate"):
            if getattr(args, name) is not None:
                kw[name] = float(getattr(args, name))
        test_exact = (
            args.test_exact_sets
            if args.test_exact_sets is not None
            else int(round(args.exact_sets * test_sets / n_sets))
        )
        test_planned = (
            args.test_planned_sets
            if args.test_planned_sets is not None
            else int(round(args.planned_sets * test_sets / n_sets))
        )
        planner_pen = None
        if args.planned_sets or args.test_planned_sets:
            if args.planned_from is None:
                raise ValueError("--planned-sets needs --planned-from (the penalty that plans them)")
            # the planning penalty only proposes references (its plans); their labels are rollouts of
            # this dataset's vehicle, so a penalty of another vehicle of the same closed loop may plan
            # them (the shipped PX4 penalty for the identified PX4 vehicle)
            planner_pen = pio.load_penalty(args.planned_from, system=system, policy=policy)
            kw.update(planned_penalty=pen.fingerprint(planner_pen), planned_trust=args.planned_trust)
        cfg = dsm.DatasetConfig(n_sets=n_sets, exact_sets=args.exact_sets, planned_sets=args.planned_sets, **kw)
        tcfg_ = dsm.DatasetConfig(n_sets=test_sets, exact_sets=test_exact, planned_sets=test_planned, **kw)
        test_seed = args.seed + 1000 if args.test_seed is None else args.test_seed
        spec = tr.PenaltySpec(
            mode=args.mode,
            rhos=rhos,
            hidden=hidden,
            flown_hidden=flown_hidden,
            layout_kind=args.layout,
            stride=args.stride,
        )
        from planner import features as ft

        ft.FeatureLayout(system=system, kind=args.layout, N=cfg.N, stride=args.stride if not uni else 1)
        tcfg = tr.TrainConfig(
            lr=args.lr,
            batch=args.batch,
            max_steps=max_steps,
            patience=args.patience,
            eval_every=min(500, max_steps),
            seed=args.train_seed,
            warmup=min(200, max_steps // 10),
        )
    except pio.CheckpointError as e:
        print(f"groundstation train: {e}", file=sys.stderr)
        return ExitCode.BAD_FILE
    except (ValueError, TypeError) as e:
        print(f"groundstation train: {e}", file=sys.stderr)
        return ExitCode.USAGE

    stem = pio.checkpoint_stem(system, policy, vehicle)
    out = args.out or pio.CHECKPOINT_DIR / stem
    name = Path(out).name
    show = not args.no_progress
    try:
        train, t_data = _dataset(
            cfg, args.seed, args.dataset_dir / _dataset_name(stem, args.seed, cfg), show, planner_pen
        )
        test, t_test = _dataset(
            tcfg_, test_seed, args.dataset_dir / _dataset_name(stem, test_seed, tcfg_), show, planner_pen
        )
        version = code_version()
        fit, t_fit = _fit(train, test, spec, tcfg, show, version)
        extra = dict(
            dataset_s=round(t_data, 2),
            test_dataset_s=round(t_test, 2),
            train_s=round(t_fit, 2),
            steps=[r.steps for r in fit.results],
            best_steps=[r.best_step for r in fit.results],
        )
        if args.compare:
            other = "per_rho" if args.mode == "rho_free" else "rho_free"
            alt, t_alt = _fit(train, test, dataclasses.replace(spec, mode=other), tcfg, show, version)
            extra["compare"] = {
                m.meta.mode: dict(
                    train_s=round(t, 2),
                    weights_bytes=len(pen.weights_to_bytes(m)),
                    metrics=[dataclasses.asdict(x) for x in m.meta.metrics],
                )
                for m, t in ((fit.penalty, t_fit), (alt.penalty, t_alt))
            }
        jp, mp = pio.save_penalty(fit.penalty, out)
        # Refuse to report a checkpoint that does not read back exactly.
        back = pio.load_penalty(out, system=system, policy=policy, vehicle=vehicle)
        if back.meta != fit.penalty.meta:
            print(f"groundstation train: checkpoint {out} does not read back identically", file=sys.stderr)
            return ExitCode.BAD_FILE
        extra["weights_bytes"] = mp.stat().st_size
        md, js, png = pio.write_report(args.report_dir, name, fit.penalty, fit.test_log_true, fit.test_log_pred, extra)
    except pio.CheckpointError as e:
        print(f"groundstation train: {e}", file=sys.stderr)
        return ExitCode.BAD_FILE
    except OSError as e:
        print(f"groundstation train: cannot write: {e}", file=sys.stderr)
        return ExitCode.BAD_FILE
    for m in fit.penalty.meta.metrics:
        print(f"rho={m.rho:g}: spearman={m.spearman:.4f} r2={m.r2:.4f} (n={m.n})")
    print(f"checkpoint {jp} + {mp.name} ({mp.stat().st_size / 1e6:.2f} MB); report {md}")
    return ExitCode.OK


def main(argv=None) -> int:
    parser = add_train_arguments(
        argparse.ArgumentParser(prog="groundstation train", description=__doc__.split("\n")[0])
    )
    return run_train(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
