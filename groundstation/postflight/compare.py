"""``groundstation compare A B [...]``: two or more flights of one mission side by side.

Each folder is analysed exactly as ``groundstation analyze`` does it (``analysis.analyze`` on the
folder's own log: the same windows, the same E, U and g), so the table's figures are each
flight's own. Written to ``--out`` (default ``compare_<UTC stamp>/`` in the current folder):

- ``compare.md`` and ``compare.json``: per window and per flight g, E, U, the RMS and largest
  position error, the RMS error at the waypoint times, and g as a ratio to the first flight's;
  then the same over the whole mission;
- ``compare.png``: the reference and each flown path seen from above (mission frame), the
  position error over plan time, the per-window g of each flight;
- ``compare.rrd``: the same in one Rerun recording (one entity per flight, timeline
  ``plan_time``), for ``rerun compare.rrd``.

Flights of different missions (waypoints that differ by more than 1 mm or 0.1 deg, or a different
number of windows) are refused with the first difference named (exit 2), unless
``--allow-different-missions``: a ratio of costs of two different problems means nothing.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundstation.exit_codes import ExitCode
from groundstation.postflight import analysis, flight_log
from groundstation.storage import jsonio

__all__ = ["FlightFigures", "compare", "mission_difference", "add_compare_arguments", "run_compare"]

WAYPOINT_TOL_M = 1e-3
WAYPOINT_TOL_RAD = math.radians(0.1)


@dataclass(frozen=True)
class FlightFigures:
    """One flight's row of the comparison: per window (name -> figures) and overall."""

    label: str
    folder: str
    windows: dict
    overall: dict


def mission_difference(a: flight_log.FlightLog, b: flight_log.FlightLog) -> str | None:
    """Why two flights are not flights of the same mission (None: same windows and waypoints)."""
    if len(a.windows) != len(b.windows):
        return f"{len(a.windows)} windows against {len(b.windows)}"
    for wa, wb in zip(a.windows, b.windows):
        if len(wa.waypoints) != len(wb.waypoints):
            return f"{wa.name}: {len(wa.waypoints)} waypoints against {len(wb.waypoints)}"
        for k, (pa, pb) in enumerate(zip(wa.waypoints, wb.waypoints)):
            dp = max(abs(float(pa[c]) - float(pb[c])) for c in "xyz")
            dy = abs(math.remainder(float(pa["yaw"]) - float(pb["yaw"]), 2 * math.pi))
            if abs(float(pa["t"]) - float(pb["t"])) > 1e-6 or dp > WAYPOINT_TOL_M or dy > WAYPOINT_TOL_RAD:
                return f"{wa.name} waypoint {k}: {_wp(pa)} against {_wp(pb)}"
    return None


def _wp(w: dict) -> str:
    """One logged waypoint {t, x, y, z, yaw} (mission frame) as text."""
    return (
        f"t={float(w['t']):g} s ({float(w['x']):.3f}, {float(w['y']):.3f}, {float(w['z']):.3f}) m "
        f"yaw {math.degrees(float(w['yaw'])):.1f} deg"
    )


def _waypoint_rms(log: flight_log.FlightLog, a: analysis.Analysis, name: str) -> float | None:
    """RMS distance between the flown position and each waypoint at its time (mission frame)."""
    sample = next((s for s in a.samples if s.name == name), None)
    win = next((w for w in log.windows if w.name == name), None)
    res = next((w for w in a.windows if w.name == name), None)
    if sample is None or win is None or res is None or not win.waypoints or res.N <= 0:
        return None
    dt = (res.t_plan1 - res.t_plan0) / res.N
    p = analysis.to_mission_frame(log.frame, np.asarray(sample.p, float))
    d = []
    for w in win.waypoints:
        i = int(round((float(w["t"]) - res.t_plan0) / dt))
        if 0 <= i < len(p):
            d.append(float(np.sum((p[i] - np.asarray([w["x"], w["y"], w["z"]], float)) ** 2)))
    return math.sqrt(sum(d) / len(d)) if d else None


def figures_of(log: flight_log.FlightLog, a: analysis.Analysis, label: str) -> FlightFigures:
    wins = {}
    for w in a.windows:
        wins[w.name] = {
            "usable": w.usable,
            "reason": w.reason,
            "g": w.g,
            "E": w.E,
            "U": w.U,
            "rms_position_m": w.rms_position_m,
            "max_position_m": w.max_position_m,
            "waypoint_rms_m": _waypoint_rms(log, a, w.name) if w.usable else None,
        }
    o = a.overall
    overall = {k: o.get(k) for k in ("g", "E", "U", "rms_position_m", "max_position_m")}
    return FlightFigures(label, str(log.folder), wins, overall)


def compare(logs: list, analyses: list, labels: list[str]) -> dict:
    """The comparison as a JSON-ready dict: flights (each FlightFigures) and g ratios to the first."""
    flights = [figures_of(lg, a, lb) for lg, a, lb in zip(logs, analyses, labels)]
    first = flights[0]
    for f in flights:
        for name, w in f.windows.items():
            g0 = first.windows.get(name, {}).get("g")
            w["g_ratio"] = (w["g"] / g0) if (w["g"] is not None and g0) else None
        g0 = first.overall.get("g")
        f.overall["g_ratio"] = (f.overall["g"] / g0) if (f.overall.get("g") is not None and g0) else None
    return {"flights": [f.__dict__ for f in flights]}


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def markdown(result: dict) -> str:
    lines = ["# Flights compared", ""]
    lines.append("| window | flight | g | E | U | RMS m | max m | waypoint RMS m | g / first |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    flights = result["flights"]
    names = list(flights[0]["windows"])
    for name in [*names, "mission"]:
        for f in flights:
            w = f["overall"] if name == "mission" else f["windows"].get(name, {})
            lines.append(
                f"| {name} | {f['label']} | {_fmt(w.get('g'), '.2f')} | {_fmt(w.get('E'), '.3f')} | "
                f"{_fmt(w.get('U'), '.3f')} | {_fmt(w.get('rms_position_m'), '.3f')} | "
                f"{_fmt(w.get('max_position_m'), '.3f')} | {_fmt(w.get('waypoint_rms_m'), '.3f')} | "
                f"{_fmt(w.get('g_ratio'), '.3f')} |"
            )
    lines += ["", "Flights:"] + [f"- {f['label']}: {f['folder']}" for f in flights]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class FlightPaths:
    """What the PNG and the recording draw of one flight (mission frame): the reference as sent,
    the flown positions under it, and the position error over plan time."""

    ref: np.ndarray
    flown: np.ndarray
    t_err: np.ndarray | None
    e_norm: np.ndarray | None


def flight_paths(log: flight_log.FlightLog, a: analysis.Analysis) -> FlightPaths:
    sp, od = log.setpoints, log.odometry
    ref = analysis.to_mission_frame(log.frame, sp.r[:, 0:3])
    flown = analysis.to_mission_frame(log.frame, od.p)
    t_err = a.series.get("t_err")
    t_plan_err = np.interp(t_err, sp.t, sp.t_plan) if t_err is not None and len(sp.t) else None
    inside = (od.t_rx >= sp.t[0]) & (od.t_rx <= sp.t[-1]) if len(sp.t) else np.zeros(len(od.t_rx), bool)
    return FlightPaths(ref, flown[inside], t_plan_err, a.series.get("e_norm"))


def write_png(path: Path, paths: list[FlightPaths], result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(16, 5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (fp, f) in enumerate(zip(paths, result["flights"])):
        ref, flown, t_e, e = fp.ref, fp.flown, fp.t_err, fp.e_norm
        c = colors[i % len(colors)]
        if i == 0:
            ax0.plot(ref[:, 0], ref[:, 1], color="black", lw=1.2, ls="--", label="reference")
        ax0.plot(flown[:, 0], flown[:, 1], color=c, lw=1.0, label=f["label"])
        if t_e is not None and e is not None:
            ax1.plot(t_e, e, color=c, lw=0.9, label=f["label"])
    ax0.set(title="paths from above (mission frame)", xlabel="x [m]", ylabel="y [m]")
    ax0.axis("equal")
    ax0.legend(fontsize=8)
    ax1.set(title="position error |p - p_ref|", xlabel="plan time [s]", ylabel="[m]")
    ax1.legend(fontsize=8)
    names = list(result["flights"][0]["windows"])
    width = 0.8 / max(len(result["flights"]), 1)
    for i, f in enumerate(result["flights"]):
        g = [f["windows"].get(n, {}).get("g") or 0.0 for n in names]
        ax2.bar(np.arange(len(names)) + i * width, g, width, color=colors[i % len(colors)], label=f["label"])
    ax2.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names)
    ax2.set(title="true tracking cost g per window", ylabel="g")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_rrd(path: Path, paths: list[FlightPaths], result: dict) -> None:
    import rerun as rr

    rec = rr.RecordingStream("groundstation_compare")
    rec.save(str(path))
    for i, (fp, f) in enumerate(zip(paths, result["flights"])):
        ref, flown, t_e, e = fp.ref, fp.flown, fp.t_err, fp.e_norm
        if i == 0:
            rec.log("/world/reference", rr.LineStrips3D([ref], colors=[[20, 20, 20]], radii=[0.01]), static=True)
        ent = f"/flights/{i}_{f['label']}"
        rec.log(f"{ent}/flown", rr.LineStrips3D([flown], radii=[0.01]), static=True)
        if t_e is not None and e is not None and len(t_e):
            rec.send_columns(
                f"/error/{i}_{f['label']}",
                indexes=[rr.TimeColumn("plan_time", duration=np.asarray(t_e, float))],
                columns=rr.Scalars.columns(scalars=np.asarray(e, float)),
            )
    rec.flush(timeout_sec=5.0)
    rec.disconnect()


def add_compare_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("folders", nargs="+", help="two or more flight folders; the first is the baseline of the ratios")
    p.add_argument("--out", help="output folder (default: compare_<UTC stamp>/ here)")
    p.add_argument(
        "--allow-different-missions",
        action="store_true",
        help="compare flights whose windows or waypoints differ (the ratios then compare different problems)",
    )
    p.add_argument("--no-rerun", action="store_true", help="no compare.rrd")


def run_compare(args) -> int:
    folders = [Path(f) for f in args.folders]
    if len(folders) < 2:
        print("compare: needs two or more flight folders", file=sys.stderr)
        return ExitCode.USAGE
    logs, analyses = [], []
    for f in folders:
        try:
            lg = flight_log.load_flight(f)
        except flight_log.FlightLogError as exc:
            print(f"compare: {exc}", file=sys.stderr)
            return flight_log.FlightLogError.exit_code
        logs.append(lg)
    for lg in logs[1:]:
        why = mission_difference(logs[0], lg)
        if why is not None and not args.allow_different_missions:
            print(
                f"compare: {lg.folder.name} is not a flight of {logs[0].folder.name}'s mission ({why}); "
                "--allow-different-missions compares them anyway",
                file=sys.stderr,
            )
            return ExitCode.USAGE
    for lg in logs:
        analyses.append(analysis.analyze(lg, analysis.AnalysisOptions()))
    labels = [lg.folder.name for lg in logs]
    result = compare(logs, analyses, labels)
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    out = Path(args.out) if args.out else Path(f"compare_{stamp}")
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "compare.json").write_text(json.dumps(jsonio.jsonable(result), indent=1))
        (out / "compare.md").write_text(markdown(result))
        paths = [flight_paths(lg, a) for lg, a in zip(logs, analyses)]
        write_png(out / "compare.png", paths, result)
        if not args.no_rerun:
            write_rrd(out / "compare.rrd", paths, result)
    except OSError as exc:
        print(f"compare: cannot write {out}: {exc.strerror or exc}", file=sys.stderr)
        return ExitCode.BAD_FILE
    print(markdown(result))
    print(f"written: {out}")
    return ExitCode.OK
