"""A flight folder as arrays, and flight folders as training data for the learned penalty.

Reading (``load_flight``): flight.mcap is the source of truth (groundstation.mcaplog). A truncated
file (no footer: the recorder was killed) is first rewritten by ``mcaplog.recover_mcap`` into
``flight.recovered.mcap`` beside it (the original is never modified) and the log says so
(``FlightLog.recovery``). mission.yaml (the resolved mission; or the copy attached to the MCAP) gives
the Mission. Everything is returned as numpy arrays on the ground station's clock in flight time
(seconds since the recorder started, the ``t`` of every record); vehicle stamps stay in vehicle
seconds (``t_vehicle``) until ``groundstation.timealign`` maps them.

Frames: /setpoint and /vehicle/odometry are in PX4's local frame expressed in ENU (the recorder's
convention); ATTITUDE_TARGET body rates are converted from FRD to FLU here (groundstation.wire).
The mission frame (origin and heading, from the mission's ``frame`` event) maps them to the
planner's mission coordinates (``to_mission_reference``, ``to_mission_state``).

Training data (``build_dataset``, ``groundstation dataset FOLDERS... --out FILE``): one sample per
complete replanning window: the initial state x_0 (QuadState fields, from the odometry at the
window start), the reference r_{0:N} (N+1, 14) in mission coordinates, the measured E and U of
g = rho E + U (or E only, flagged ``family_has_U = 0`` and U = NaN, when the vehicle sent no
ATTITUDE_TARGET), the flown positions at planner.dataset's flown indices, and the policy that flew
it. Written in planner.dataset's layout (``groundstation.penalty_io.load_dataset`` reads it: refs
sampled rather than polynomials, as its unicycle data) plus ``meta_json`` (source folders, policy,
vehicle, per-sample origin). Flights of PX4's controller and of the SE(3) one are never mixed.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from groundstation import logfolder, mcaplog, wire

RECOVERED_NAME = "flight.recovered.mcap"
_TOPICS = ("/setpoint", mcaplog.TOPIC_ODOMETRY, mcaplog.TOPIC_EVENTS, mcaplog.TOPIC_PLAN,
           "/mavlink/in/TIMESYNC", "/mavlink/out/TIMESYNC", "/mavlink/in/ATTITUDE_TARGET",
           "/mavlink/in/PARAM_VALUE")


class FlightLogError(Exception):
    """A flight folder that cannot be read: missing, not a flight folder, corrupt file (exit 8)."""

    exit_code = 8


# --------------------------------------------------------------------------------------------
# The arrays
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Setpoints:
    """Setpoints as sent: t [s, ground flight time], t_plan [s, plan time], seq, lateness [s],
    r (n, 14) ENU local frame."""

    t: np.ndarray
    t_plan: np.ndarray
    seq: np.ndarray
    lateness: np.ndarray
    r: np.ndarray


@dataclass(frozen=True)
class Odometry:
    """t_rx [s, ground flight time], t_vehicle [s, vehicle clock; NaN if none], p, v (n, 3) ENU,
    yaw (n,) rad, q (n, 4) ENU-from-FLU (w, x, y, z), w (n, 3) body rates FLU (NaN if absent)."""

    t_rx: np.ndarray
    t_vehicle: np.ndarray
    p: np.ndarray
    v: np.ndarray
    yaw: np.ndarray
    q: np.ndarray
    w: np.ndarray


@dataclass(frozen=True)
class AttitudeTarget:
    """PX4's controller output as reported in ATTITUDE_TARGET: t_rx, t_vehicle [s], thrust (n,)
    normalised [0, 1] as PX4 sends it, rates (n, 3) body-rate command FLU [rad/s]."""

    t_rx: np.ndarray
    t_vehicle: np.ndarray
    thrust: np.ndarray
    rates: np.ndarray

    @property
    def n(self) -> int:
        return int(self.t_rx.shape[0])


@dataclass(frozen=True)
class Event:
    t: float
    kind: str
    level: str
    message: str
    data: dict


@dataclass(frozen=True)
class Window:
    """One replanning window mission[k]: plan times t0..t1 [s] and its waypoints (mission frame)."""

    name: str
    t0: float
    t1: float
    waypoints: tuple


@dataclass(frozen=True)
class MissionFrameLog:
    """The mission frame as the flight used it: p_local = origin + Rz(heading) p_mission."""

    origin: tuple[float, float, float]
    heading: float


@dataclass(frozen=True)
class FlightLog:
    folder: Path
    mcap_path: Path
    recovery: mcaplog.RecoveryReport | None
    metadata: dict
    mission: object                # groundstation.config.Mission
    mission_yaml: str
    setpoints: Setpoints
    odometry: Odometry
    attitude_target: AttitudeTarget
    round_trips: object            # timealign.RoundTrips
    one_way: object                # timealign.OneWay
    params: dict
    events: tuple[Event, ...]
    windows: tuple[Window, ...]
    plan_span: tuple[float, float] | None
    frame: MissionFrameLog | None
    checkpoint: dict | None
    summary: dict | None
    notes: tuple[str, ...] = field(default=())

    def transitions(self) -> list[tuple[float, str, str]]:
        """(t, from, to) of the mission's state transitions."""
        return [(e.t, str(e.data.get("from", "")), str(e.data.get("to", ""))) for e in self.events
                if e.kind == "transition"]


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

def _complete(path: Path) -> bool:
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(len(mcaplog.MCAP_MAGIC))
            if size < 2 * len(mcaplog.MCAP_MAGIC) + 29:
                return False
            f.seek(-len(mcaplog.MCAP_MAGIC), os.SEEK_END)
            return head == mcaplog.MCAP_MAGIC and f.read() == mcaplog.MCAP_MAGIC
    except OSError:
        return False


def _vec(d) -> list[float]:
    if not isinstance(d, dict):
        return [math.nan] * 3
    return [_f(d.get("x")), _f(d.get("y")), _f(d.get("z"))]


def _f(x) -> float:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else math.nan


def resolve_mcap(folder: Path) -> tuple[Path, mcaplog.RecoveryReport | None]:
    """The readable MCAP of a folder: flight.mcap if complete, else a recovered copy (made now, or
    an earlier one that is newer than the source)."""
    src = folder / logfolder.MCAP_NAME
    if not src.exists():
        raise FlightLogError(f"{folder}: no {logfolder.MCAP_NAME} (not a flight folder, or the "
                             f"recording never started)")
    if src.is_dir():
        raise FlightLogError(f"{src}: is a directory, not an MCAP file")
    if _complete(src):
        return src, None
    dst = folder / RECOVERED_NAME
    try:
        rep = mcaplog.recover_mcap(src, dst)
    except mcaplog.McapFileError as exc:
        raise FlightLogError(str(exc)) from None
    if rep.messages == 0:
        raise FlightLogError(f"{src}: truncated MCAP with nothing recoverable ({rep.error})")
    return dst, rep


def load_flight(folder: str | os.PathLike) -> FlightLog:
    """Read one flight folder (see the module docstring). FlightLogError (exit 8) when it cannot."""
    from groundstation.config import ConfigError, parse_mission

    folder = Path(folder)
    if not folder.exists():
        raise FlightLogError(f"{folder}: no such flight folder")
    if not folder.is_dir():
        raise FlightLogError(f"{folder}: not a folder (give the flight folder logs/<UTC>_<mission>/)")
    path, recovery = resolve_mcap(folder)
    notes = []
    if recovery is not None:
        notes.append(f"flight.mcap was truncated (the recorder did not finish it): recovered "
                     f"{recovery.messages} messages into {path.name} ({recovery.error or 'clean end'})")
    try:
        _, metadata = mcaplog.read_summary(path)
        buckets: dict[str, list] = {t: [] for t in _TOPICS}
        for m in mcaplog.read_messages(path, topics=_TOPICS):
            buckets[m.topic].append(m.data)
    except mcaplog.McapFileError as exc:
        raise FlightLogError(str(exc)) from None
    meta = metadata.get(mcaplog.METADATA_NAME, {})
    try:
        t0 = float(meta["t0_monotonic"])
    except (KeyError, ValueError):
        raise FlightLogError(f"{path}: no 'flight' metadata with t0_monotonic (not written by "
                             f"groundstation.recorder?)") from None

    # The mission: the resolved mission.yaml, else the copy attached to the MCAP.
    myaml = folder / logfolder.MISSION_NAME
    if myaml.is_file():
        text = myaml.read_text(encoding="utf-8")
        source = str(myaml)
    else:
        text = _attachment(path, "mission.yaml")
        source = f"{path}:mission.yaml"
        if text is None:
            raise FlightLogError(f"{folder}: no mission.yaml (neither the file nor the MCAP attachment)")
        notes.append("mission.yaml missing from the folder: used the copy attached to flight.mcap")
    try:
        import yaml
        mission = parse_mission(yaml.safe_load(text), source=source, base_dir=folder)
    except ConfigError as exc:
        raise FlightLogError(f"{source}: not a valid mission ({exc})") from None
    except Exception as exc:  # yaml errors
        raise FlightLogError(f"{source}: not readable YAML ({type(exc).__name__})") from None

    sp = _setpoints(buckets["/setpoint"])
    od = _odometry(buckets[mcaplog.TOPIC_ODOMETRY])
    at = _attitude_target(buckets["/mavlink/in/ATTITUDE_TARGET"])
    rt, ow = _timesync(buckets["/mavlink/in/TIMESYNC"], buckets["/mavlink/out/TIMESYNC"], t0)
    params = _params(buckets["/mavlink/in/PARAM_VALUE"])
    events = tuple(Event(float(e.get("t", math.nan)), str(e.get("kind", "")), str(e.get("level", "")),
                         str(e.get("message", "")), e.get("data") or {}) for e in buckets[mcaplog.TOPIC_EVENTS])
    windows, span = _windows(buckets[mcaplog.TOPIC_PLAN])
    frame = None
    for e in events:
        if e.message == "frame" and "origin" in e.data and "heading" in e.data:
            o = e.data["origin"]
            frame = MissionFrameLog(origin=(float(o[0]), float(o[1]), float(o[2])), heading=float(e.data["heading"]))
    checkpoint = summary = None
    if (folder / logfolder.CHECKPOINT_NAME).is_file():
        try:
            checkpoint = logfolder.read_json(folder / logfolder.CHECKPOINT_NAME)
        except logfolder.FlightFolderError as exc:
            notes.append(f"checkpoint.json unreadable: {exc}")
    if (folder / logfolder.SUMMARY_NAME).is_file():
        try:
            summary = logfolder.read_json(folder / logfolder.SUMMARY_NAME)
        except logfolder.FlightFolderError as exc:
            notes.append(f"summary.json unreadable: {exc}")
    else:
        notes.append("no summary.json: the recorder did not close normally")
    return FlightLog(folder=folder, mcap_path=path, recovery=recovery, metadata=meta, mission=mission,
                     mission_yaml=text, setpoints=sp, odometry=od, attitude_target=at,
                     round_trips=rt, one_way=ow, params=params, events=events, windows=windows,
                     plan_span=span, frame=frame, checkpoint=checkpoint, summary=summary,
                     notes=tuple(notes))


def _attachment(path: Path, name: str) -> str | None:
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            for a in make_reader(f).iter_attachments():
                if a.name == name:
                    return bytes(a.data).decode("utf-8")
    except Exception:  # noqa: BLE001 - a missing attachment is reported by the caller
        return None
    return None


def _setpoints(recs: list) -> Setpoints:
    n = len(recs)
    t = np.array([_f(r.get("t")) for r in recs])
    tp = np.array([_f(r.get("t_plan")) for r in recs])
    seq = np.array([int(r.get("seq", -1)) for r in recs], dtype=np.int64)
    late = np.array([_f(r.get("lateness")) for r in recs])
    r14 = np.full((n, 14), math.nan)
    for i, rec in enumerate(recs):
        r14[i, 0:3] = _vec(rec.get("p"))
        r14[i, 3:6] = _vec(rec.get("v"))
        r14[i, 6:9] = _vec(rec.get("a"))
        r14[i, 9:12] = _vec(rec.get("j"))
        r14[i, 12] = _f(rec.get("yaw"))
        r14[i, 13] = _f(rec.get("yaw_rate"))
    order = np.argsort(t, kind="stable")
    return Setpoints(t=t[order], t_plan=tp[order], seq=seq[order], lateness=late[order], r=r14[order])


def _odometry(recs: list) -> Odometry:
    n = len(recs)
    t = np.array([_f(r.get("t")) for r in recs])
    tv = np.array([_f(r.get("t_vehicle")) for r in recs])
    p = np.array([_vec(r.get("p")) for r in recs]).reshape(n, 3)
    v = np.array([_vec(r.get("v")) for r in recs]).reshape(n, 3)
    yaw = np.array([_f(r.get("yaw")) for r in recs])
    q = np.array([[_f((r.get("q") or {}).get(k)) for k in "wxyz"] for r in recs]).reshape(n, 4)
    w = np.array([_vec(r.get("w_body")) for r in recs]).reshape(n, 3)
    order = np.argsort(t, kind="stable")
    return Odometry(t_rx=t[order], t_vehicle=tv[order], p=p[order], v=v[order], yaw=yaw[order],
                    q=q[order], w=w[order])


def _attitude_target(recs: list) -> AttitudeTarget:
    n = len(recs)
    t = np.array([_f(r.get("t")) for r in recs])
    tv = np.array([_f(r.get("t_vehicle")) for r in recs])
    thr = np.array([_f((r.get("msg") or {}).get("thrust")) for r in recs])
    frd = np.array([[_f((r.get("msg") or {}).get(k)) for k in ("body_roll_rate", "body_pitch_rate",
                                                               "body_yaw_rate")] for r in recs]).reshape(n, 3)
    rates = wire.body_rates_frd_to_flu(frd) if n else frd
    order = np.argsort(t, kind="stable")
    return AttitudeTarget(t_rx=t[order], t_vehicle=tv[order], thrust=thr[order], rates=rates[order])


def _timesync(rx: list, tx: list, t0: float):
    """Round trips we started (answers with tc1 != 0 to our requests) and the vehicle's own
    requests (tc1 == 0), on the flight-time clock (s = ts1 [our monotonic ns] - t0)."""
    from groundstation import timealign

    ours = {int(r["msg"]["ts1"]) for r in tx if (r.get("msg") or {}).get("tc1") == 0 and "ts1" in r["msg"]}
    s, c, r, a, b = [], [], [], [], []
    for rec in rx:
        m = rec.get("msg") or {}
        tc1, ts1, t = m.get("tc1"), m.get("ts1"), _f(rec.get("t"))
        if not isinstance(tc1, (int, float)) or not isinstance(ts1, (int, float)):
            continue
        if tc1 != 0:
            if ours and int(ts1) not in ours:
                continue  # not an answer to one of our requests
            s.append(int(ts1) * 1e-9 - t0)
            c.append(int(tc1) * 1e-9)
            r.append(t)
        else:
            a.append(int(ts1) * 1e-9)
            b.append(t)
    return timealign.RoundTrips(np.array(s), np.array(c), np.array(r)), timealign.OneWay(np.array(a), np.array(b))


def _params(recs: list) -> dict:
    out = {}
    for rec in recs:
        m = rec.get("msg") or {}
        name = m.get("param_id")
        if not isinstance(name, str):
            continue
        try:
            ptype = int(m["param_type"])
            value = wire.decode_param_value(float(m["param_value"]), ptype)
        except (KeyError, ValueError, TypeError):
            continue
        if ptype == wire.MAV_PARAM_TYPE_REAL32:
            # The shortest decimal of the float32 (0.12, not 0.11999999731779099): the value PX4 shows
            # and the one a checkpoint's PX4 parameters are compared with.
            value = float(str(np.float32(value)))
        out[name.rstrip("\x00")] = value
    return out


def _windows(recs: list) -> tuple[tuple[Window, ...], tuple[float, float] | None]:
    # A window re-solved in flight is recorded again under its name: one window per name (the
    # latest record), since the analysis scores the setpoints actually sent over its time span.
    wins: dict[str, Window] = {}
    span = None
    for rec in recs:
        if rec.get("kind") == "plan" and rec.get("t0") is not None:
            span = (float(rec["t0"]), float(rec["t1"]))
        elif rec.get("kind") == "window" and rec.get("t0") is not None:
            name = str(rec.get("name"))
            wins[name] = Window(name, float(rec["t0"]), float(rec["t1"]), tuple(rec.get("waypoints") or ()))
    return tuple(sorted(wins.values(), key=lambda w: w.t0)), span


# --------------------------------------------------------------------------------------------
# Flight folders -> training data for the penalty
# --------------------------------------------------------------------------------------------

class DatasetError(Exception):
    """Flights that cannot become one training set (mixed policies or vehicles, nothing usable):
    exit code 2 for a refused combination (usage), 8 for unreadable folders."""

    exit_code = 2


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
    x0: dict                      # QuadState field -> (n, ...) arrays
    refs: np.ndarray              # (n, N+1, 14)
    flown: np.ndarray             # (n, K, 3) at planner.dataset flown indices
    E: np.ndarray                 # (n,)
    U: np.ndarray                 # (n,) NaN where unknown
    frame_known: bool
    notes: tuple[str, ...]


def flight_samples(folder: str | os.PathLike, flown_stride: int = 15) -> FlightSamples:
    """Training samples of one flight folder (groundstation.analysis does the window extraction)."""
    from groundstation import analysis

    log = load_flight(folder)
    a = analysis.analyze(log, analysis.AnalysisOptions(rollout=False, penalty=False))
    m = log.mission
    N = m.trajectory.window_steps
    if N % flown_stride:
        raise DatasetError(f"{folder}: flown stride {flown_stride} does not divide N = {N}")
    idx = np.arange(0, N + 1, flown_stride)
    xs, refs, flown, E, U, names = [], [], [], [], [], []
    for s in a.samples:
        x0, ref = analysis.mission_state_and_ref(log.frame, s.x0, s.ref)
        p = analysis.to_mission_frame(log.frame, s.p)
        xs.append(x0)
        refs.append(ref)
        flown.append(p[idx])
        E.append(s.E)
        U.append(math.nan if s.U is None else s.U)
        names.append(s.name)
    notes = list(a.notes)
    if log.frame is None:
        notes.append("no mission-frame event in the log: samples are in the local ENU frame")
    x0 = {k: np.array([x[k] for x in xs], dtype=np.float32) if xs else np.zeros((0,)) for k in ("p", "v", "R", "c", "w")}
    return FlightSamples(folder=str(log.folder), mission=m.name, policy=m.vehicle.policy, vehicle=a.vehicle,
                         D=a.D, N=N, dt=m.trajectory.dt_s, windows=tuple(names), x0=x0,
                         refs=np.array(refs, dtype=np.float32).reshape(-1, N + 1, 14),
                         flown=np.array(flown, dtype=np.float32).reshape(-1, len(idx), 3),
                         E=np.array(E, dtype=np.float32), U=np.array(U, dtype=np.float32),
                         frame_known=log.frame is not None, notes=tuple(notes))


def check_one_training_set(flights: list[FlightSamples]) -> None:
    """Refuse flights that must not share a training set: different policies (PX4's controller and
    SE(3) are never mixed), vehicles, N, dt or D."""
    for attr, what in (("policy", "policies"), ("vehicle", "vehicles"), ("N", "horizons N"),
                       ("dt", "control periods dt"), ("D", "input weights D")):
        groups: dict = {}
        for f in flights:
            groups.setdefault(getattr(f, attr), []).append(Path(f.folder).name)
        if len(groups) > 1:
            detail = "; ".join(f"{k}: {', '.join(v)}" for k, v in groups.items())
            raise DatasetError(f"refusing to mix {what} in one training set ({detail}): a penalty is learned "
                               f"for one closed loop; build one dataset per {attr}")


def build_dataset(folders, out: str | os.PathLike, *, flown_stride: int = 15, skip_e_only: bool = False) -> dict:
    """Write the samples of ``folders`` to ``out`` (.npz, planner.dataset's layout; see the module
    docstring). Returns the metadata written (``meta_json``)."""
    from groundstation import logfolder as lf
    from planner import dataset as dsm

    flights = [flight_samples(f, flown_stride) for f in folders]
    check_one_training_set(flights)
    keep = []
    for f in flights:
        m = np.isfinite(f.U) | (not skip_e_only)
        keep.append(m)
    n = int(sum(k.sum() for k in keep))
    if n == 0:
        raise DatasetError("no usable replanning window in " + ", ".join(str(f) for f in folders)
                           + (" (E-only windows skipped)" if skip_e_only else ""))
    f0 = flights[0]
    cat = lambda get: np.concatenate([get(f)[k] for f, k in zip(flights, keep)])
    x0 = {k: cat(lambda f, k=k: f.x0[k]) for k in ("p", "v", "R", "c", "w")}
    E, U = cat(lambda f: f.E), cat(lambda f: f.U)
    src = np.concatenate([np.full(int(k.sum()), i) for i, k in enumerate(keep)]).astype(np.int64)
    win = np.concatenate([np.arange(len(f.E))[k] for f, k in zip(flights, keep)]).astype(np.int64)
    cfg = dsm.DatasetConfig(system="quadrotor", policy=f0.policy, vehicle=f0.vehicle, n_sets=1, refs_per_set=2,
                            N=f0.N, dt=f0.dt, D=f0.D, flown_stride=flown_stride)
    meta = {
        "kind": "flights",
        "note": ("samples measured on flights (groundstation.logdata); config_json gives the system, policy, "
                 "vehicle, N, dt, D and flown stride they share, its sampling fields do not describe them; "
                 "the size is len(E). U is NaN where the vehicle sent no ATTITUDE_TARGET (family_has_U = 0)."),
        "policy": f0.policy, "vehicle": f0.vehicle, "N": f0.N, "dt": f0.dt, "D": list(f0.D),
        "frame": "mission coordinates (ENU, origin at the mission origin, x along the reference heading)",
        "sources": [{"folder": f.folder, "mission": f.mission, "windows": [w for w, k in zip(f.windows, kk) if k],
                     "frame_known": f.frame_known} for f, kk in zip(flights, keep)],
        "samples": n, "e_only_samples": int(np.sum(~np.isfinite(U))),
        "code_version": lf.code_version(),
    }
    arrays = {"E": E, "U": U, "flown": cat(lambda f: f.flown), "refs": cat(lambda f: f.refs),
              **{f"x0_{k}": v for k, v in x0.items()},
              "family_has_U": np.isfinite(U).astype(np.int64), "family_source": src,
              "family_window": win, "family_set_index": np.arange(n, dtype=np.int64),
              "config_json": np.array(json.dumps(dict(dsm.config_pairs(cfg)))), "seed": np.array(-1),
              "meta_json": np.array(json.dumps(meta))}
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, out)
    except OSError as exc:
        raise FlightLogError(f"cannot write {out}: {exc.strerror or exc}") from None
    return meta


def read_dataset_meta(path: str | os.PathLike) -> dict:
    """``meta_json`` of a dataset written by ``build_dataset``."""
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["meta_json"]))


def add_dataset_arguments(parser) -> None:
    """``groundstation dataset FOLDERS... --out FILE [--flown-stride K] [--skip-e-only]``."""
    parser.description = ("Turn flight folders into training samples for the learned penalty: per complete "
                          "replanning window the initial state, the reference r_{0:N} in mission coordinates, "
                          "the measured E and U (U = NaN and flagged where the vehicle sent no ATTITUDE_TARGET) "
                          "and the flown path, as an .npz in planner.dataset's layout with the source folders, "
                          "policy and vehicle. Flights of different policies (PX4 cascade vs SE(3)) or vehicles "
                          "are refused. Exit 0 written, 2 refused combination / nothing usable, 8 unreadable folder.")
    parser.add_argument("folders", nargs="+", metavar="FLIGHT_FOLDER")
    parser.add_argument("--out", required=True, metavar="FILE", help="output .npz")
    parser.add_argument("--flown-stride", type=int, default=15, help="flown positions every K steps (default 15)")
    parser.add_argument("--skip-e-only", action="store_true", help="leave out windows without U")


def run_dataset(args) -> int:
    import sys

    if args.flown_stride < 1:
        print("groundstation dataset: --flown-stride must be >= 1", file=sys.stderr)
        return 2
    try:
        meta = build_dataset(args.folders, args.out, flown_stride=args.flown_stride, skip_e_only=args.skip_e_only)
    except FlightLogError as exc:
        print(f"groundstation dataset: {exc}", file=sys.stderr)
        return FlightLogError.exit_code
    except DatasetError as exc:
        print(f"groundstation dataset: {exc}", file=sys.stderr)
        return DatasetError.exit_code
    print(f"{meta['samples']} samples ({meta['e_only_samples']} E only) from {len(meta['sources'])} flight(s), "
          f"policy {meta['policy']}, vehicle {meta['vehicle']} -> {args.out}")
    return 0
