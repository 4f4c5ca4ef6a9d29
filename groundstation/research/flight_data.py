"""Flight folders as training data for the learned penalty: ``groundstation dataset FOLDERS... --out FILE``.

One sample per complete replanning window of each flight (the windows and their figures come from
``groundstation.postflight.analysis``, the folder from ``groundstation.postflight.flight_log``): the
initial state x_0 (QuadState fields, from the odometry at the window start: what the planner
sees), the reference r_{0:N} (N+1, 14) in mission coordinates, the measured E and U of
g = rho E + U, the flown positions (the estimate's) at planner.dataset's flown indices, and the
policy that flew it.

E is the true path's where the folder has the ground truth (PX4's ULog with SIH's, or sim_link's
truth log): ``--label truth``, the default. Without the truth, or with ``--label estimate``, it is
the estimate's, as the ground station logged it; the metadata names each sample's label. U is NaN,
flagged ``family_has_U = 0``, when the vehicle sent no ATTITUDE_TARGET (g is then rho E only).

Written in planner.dataset's layout (``groundstation.storage.penalty_io.load_dataset`` reads it:
refs sampled rather than polynomials, as its unicycle data) plus ``meta_json`` (source folders,
policy, vehicle, per-sample origin and label). Flights of PX4's controller and of the SE(3) one
are never mixed: a penalty is learned for one closed loop.

Exit codes of ``run_dataset``: 0 written, 2 refused combination or nothing usable
(``FlightDatasetError``), 8 unreadable flight folder or output (``FlightLogError``).
"""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundstation.exit_codes import ExitCode
from groundstation.postflight import analysis, flight_log
from groundstation.recording import log_folder


class FlightDatasetError(Exception):
    """Flights that cannot become one training set (mixed policies or vehicles, nothing usable):
    exit 2, a usage error. Unreadable folders are ``flight_log.FlightLogError`` (exit 8); a
    malformed dataset file is planner.dataset's ``DatasetError``."""

    exit_code = ExitCode.USAGE


@dataclass(frozen=True)
class FlightSamples:
    """The usable windows of one flight, in mission coordinates (the planner's frame)."""

    folder: str
    mission: str
    policy: str
    vehicle: str
    D: tuple[float, ...]
    N: int
    dt: float
    windows: tuple[str, ...]
    x0: dict  # QuadState field -> (n, ...) arrays
    refs: np.ndarray  # (n, N+1, 14)
    flown: np.ndarray  # (n, K, 3) at planner.dataset flown indices
    E: np.ndarray  # (n,)
    U: np.ndarray  # (n,) NaN where unknown
    labels: tuple[str, ...]  # per sample: "truth" (E of the true path) or "estimate"
    frame_known: bool
    notes: tuple[str, ...]


LABELS = ("truth", "estimate")


def flight_samples(folder: str | os.PathLike, flown_stride: int = 15, label: str = "truth") -> FlightSamples:
    """Training samples of one flight folder (``analysis.analyze`` extracts the windows). label:
    "truth" labels E with the true path where the folder has the ground truth (else the estimate's,
    said in the notes), "estimate" always with the estimate's."""
    if label not in LABELS:
        raise FlightDatasetError(f"label must be one of {', '.join(LABELS)}, got {label!r}")
    log = flight_log.load_flight(folder)
    a = analysis.analyze(log, analysis.AnalysisOptions(rollout=False, penalty=False))
    m = log.mission
    N = m.trajectory.window_steps
    if N % flown_stride:
        raise FlightDatasetError(f"{folder}: flown stride {flown_stride} does not divide N = {N}")
    idx = np.arange(0, N + 1, flown_stride)
    xs, refs, flown, E, U, names, labels = [], [], [], [], [], [], []
    for s in a.samples:
        x0, ref = analysis.mission_state_and_ref(log.frame, s.x0, s.ref)
        p = analysis.to_mission_frame(log.frame, s.p)
        xs.append(x0)
        refs.append(ref)
        flown.append(p[idx])
        use_truth = label == "truth" and s.E_truth is not None
        E.append(s.E_truth if use_truth else s.E)
        labels.append("truth" if use_truth else "estimate")
        U.append(math.nan if s.U is None else s.U)
        names.append(s.name)
    notes = list(a.notes)
    if label == "truth" and "estimate" in labels:
        notes.append(
            f"{labels.count('estimate')} of {len(labels)} windows labelled with the estimate's E: "
            + (
                a.truth.get("reason", "the truth does not cover them")
                if not a.truth.get("available")
                else "the truth does not cover them"
            )
        )
    if log.frame is None:
        notes.append("no mission-frame event in the log: samples are in the local ENU frame")
    x0 = {
        k: np.array([x[k] for x in xs], dtype=np.float32) if xs else np.zeros((0,)) for k in ("p", "v", "R", "c", "w")
    }
    return FlightSamples(
        folder=str(log.folder),
        mission=m.name,
        policy=m.vehicle.policy,
        vehicle=a.vehicle,
        D=a.D,
        N=N,
        dt=m.trajectory.dt_s,
        windows=tuple(names),
        x0=x0,
        refs=np.array(refs, dtype=np.float32).reshape(-1, N + 1, 14),
        flown=np.array(flown, dtype=np.float32).reshape(-1, len(idx), 3),
        E=np.array(E, dtype=np.float32),
        U=np.array(U, dtype=np.float32),
        labels=tuple(labels),
        frame_known=log.frame is not None,
        notes=tuple(notes),
    )


def check_one_training_set(flights: list[FlightSamples]) -> None:
    """Refuse flights that must not share a training set: different policies (PX4's controller and
    SE(3) are never mixed), vehicles, N, dt or D."""
    for attr, what in (
        ("policy", "policies"),
        ("vehicle", "vehicles"),
        ("N", "horizons N"),
        ("dt", "control periods dt"),
        ("D", "input weights D"),
    ):
        groups: dict = {}
        for f in flights:
            groups.setdefault(getattr(f, attr), []).append(Path(f.folder).name)
        if len(groups) > 1:
            detail = "; ".join(f"{k}: {', '.join(v)}" for k, v in groups.items())
            raise FlightDatasetError(
                f"refusing to mix {what} in one training set ({detail}): a penalty is learned "
                f"for one closed loop; build one dataset per {attr}"
            )


def build_dataset(
    folders, out: str | os.PathLike, *, flown_stride: int = 15, skip_e_only: bool = False, label: str = "truth"
) -> dict:
    """Write the samples of ``folders`` to ``out`` (.npz, planner.dataset's layout; see the module
    docstring). Returns the metadata written (``meta_json``)."""
    from planner import dataset as dsm

    flights = [flight_samples(f, flown_stride, label) for f in folders]
    check_one_training_set(flights)
    keep = []
    for f in flights:
        m = np.isfinite(f.U) | (not skip_e_only)
        keep.append(m)
    n = int(sum(k.sum() for k in keep))
    if n == 0:
        raise FlightDatasetError(
            "no usable replanning window in "
            + ", ".join(str(f) for f in folders)
            + (" (E-only windows skipped)" if skip_e_only else "")
        )
    f0 = flights[0]
    cat = lambda get: np.concatenate([get(f)[k] for f, k in zip(flights, keep)])
    x0 = {k: cat(lambda f, k=k: f.x0[k]) for k in ("p", "v", "R", "c", "w")}
    E, U = cat(lambda f: f.E), cat(lambda f: f.U)
    src = np.concatenate([np.full(int(k.sum()), i) for i, k in enumerate(keep)]).astype(np.int64)
    win = np.concatenate([np.arange(len(f.E))[k] for f, k in zip(flights, keep)]).astype(np.int64)
    cfg = dsm.DatasetConfig(
        system="quadrotor",
        policy=f0.policy,
        vehicle=f0.vehicle,
        n_sets=1,
        refs_per_set=2,
        N=f0.N,
        dt=f0.dt,
        D=f0.D,
        flown_stride=flown_stride,
    )
    meta = {
        "kind": "flights",
        "note": (
            "samples measured on flights (groundstation.research.flight_data); config_json gives the system, "
            "policy, vehicle, N, dt, D and flown stride they share, its sampling fields do not describe them; "
            "the size is len(E). U is NaN where the vehicle sent no ATTITUDE_TARGET (family_has_U = 0)."
        ),
        "policy": f0.policy,
        "vehicle": f0.vehicle,
        "N": f0.N,
        "dt": f0.dt,
        "D": list(f0.D),
        "frame": "mission coordinates (ENU, origin at the mission origin, x along the reference heading)",
        "sources": [
            {
                "folder": f.folder,
                "mission": f.mission,
                "windows": [w for w, k in zip(f.windows, kk) if k],
                "labels": [lab for lab, k in zip(f.labels, kk) if k],
                "frame_known": f.frame_known,
            }
            for f, kk in zip(flights, keep)
        ],
        "samples": n,
        "e_only_samples": int(np.sum(~np.isfinite(U))),
        "code_version": log_folder.code_version(),
    }
    arrays = {
        "E": E,
        "U": U,
        "flown": cat(lambda f: f.flown),
        "refs": cat(lambda f: f.refs),
        **{f"x0_{k}": v for k, v in x0.items()},
        "family_has_U": np.isfinite(U).astype(np.int64),
        "family_source": src,
        "family_window": win,
        "family_set_index": np.arange(n, dtype=np.int64),
        "config_json": np.array(json.dumps(dict(dsm.config_pairs(cfg)))),
        "seed": np.array(-1),
        "meta_json": np.array(json.dumps(meta)),
    }
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, out)
    except OSError as exc:
        raise flight_log.FlightLogError(f"cannot write {out}: {exc.strerror or exc}") from None
    return meta


def read_dataset_meta(path: str | os.PathLike) -> dict:
    """``meta_json`` of a dataset written by ``build_dataset``."""
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["meta_json"]))


def add_dataset_arguments(parser) -> None:
    """``groundstation dataset FOLDERS... --out FILE [--flown-stride K] [--skip-e-only]``."""
    parser.description = (
        "Turn flight folders into training samples for the learned penalty: per complete "
        "replanning window the initial state, the reference r_{0:N} in mission coordinates, "
        "the measured E and U (U = NaN and flagged where the vehicle sent no ATTITUDE_TARGET) "
        "and the flown path, as an .npz in planner.dataset's layout with the source folders, "
        "policy and vehicle. Flights of different policies (PX4 cascade vs SE(3)) or vehicles "
        "are refused. Exit 0 written, 2 refused combination / nothing usable, 8 unreadable folder."
    )
    parser.add_argument("folders", nargs="+", metavar="FLIGHT_FOLDER")
    parser.add_argument("--out", required=True, metavar="FILE", help="output .npz")
    parser.add_argument("--flown-stride", type=int, default=15, help="flown positions every K steps (default 15)")
    parser.add_argument("--skip-e-only", action="store_true", help="leave out windows without U")
    parser.add_argument(
        "--label",
        choices=LABELS,
        default="truth",
        help="E of the true path where the folder has the ground truth (default), or of the estimate",
    )


def run_dataset(args) -> int:
    if args.flown_stride < 1:
        print("groundstation dataset: --flown-stride must be >= 1", file=sys.stderr)
        return 2
    try:
        meta = build_dataset(
            args.folders, args.out, flown_stride=args.flown_stride, skip_e_only=args.skip_e_only, label=args.label
        )
    except (flight_log.FlightLogError, FlightDatasetError) as exc:
        print(f"groundstation dataset: {exc}", file=sys.stderr)
        return exc.exit_code
    print(
        f"{meta['samples']} samples ({meta['e_only_samples']} E only) from {len(meta['sources'])} flight(s), "
        f"policy {meta['policy']}, vehicle {meta['vehicle']} -> {args.out}"
    )
    return 0
