"""The report of a post-flight analysis and the ``groundstation analyze FLIGHT_FOLDER`` command.

``run_analyze`` reads the flight folder (groundstation.postflight.flight_log), computes the figures
(groundstation.postflight.analysis: the true tracking cost g = rho E + U per replanning window and
the rest) and writes ``report.md``, ``analysis.json`` and the PNG plots
(groundstation.postflight.plots) into the folder.

Exit codes of ``run_analyze``: 0 analysed (also when the flight never reached a mission window:
the report says what is missing), 8 missing / corrupt flight folder or file.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from groundstation.postflight import flight_log
from groundstation.postflight.analysis import Analysis, AnalysisOptions, analyze
from groundstation.postflight.plots import write_plots
from groundstation.recording import log_folder
from groundstation.storage import jsonio

REPORT_NAME = "report.md"
JSON_NAME = "analysis.json"


def _fmt(x, spec=".4g", none="-") -> str:
    """A figure for the report: ``none`` for None, yes/no for a bool, an integer as is, else ``spec``."""
    if x is None:
        return none
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return format(float(x), spec)


def _truth_section(tr: dict) -> list[str]:
    """Which error the report shows: the tracking error above is the ESTIMATE's (the odometry the
    vehicle sent) against the reference; where the folder has the ground truth, the truth's too."""
    L = ["## Estimate and ground truth", ""]
    if not tr.get("available"):
        return L + [
            "The errors above are the vehicle's estimate (its ODOMETRY) against the reference; "
            f"the ground truth is not known here ({tr.get('reason', 'no truth')}).",
            "",
        ]
    L += [f"The errors above are the vehicle's estimate against the reference. Ground truth: {tr['source']}.", ""]
    fl = tr.get("in_flight")
    if fl:
        e, te, tt = fl["estimate_error"], fl["tracking_estimate_vs_reference"], fl["tracking_truth_vs_reference"]
        L += [
            "| in flight under the plan | RMS [m] | max [m] | RMS x, y, z [m] |",
            "|---|---:|---:|---|",
            f"| estimate - truth | {e['rms_m']:.3f} | {e['max_m']:.3f} | {', '.join(f'{x:.3f}' for x in e['rms_xyz_m'])} |",
            f"| estimate - reference (logged) | {te['rms_m']:.3f} | {te['max_m']:.3f} | "
            f"{', '.join(f'{x:.3f}' for x in te['rms_xyz_m'])} |",
            f"| truth - reference (flown) | {tt['rms_m']:.3f} | {tt['max_m']:.3f} | "
            f"{', '.join(f'{x:.3f}' for x in tt['rms_xyz_m'])} |",
            "",
        ]
    g = tr.get("on_ground_before")
    if g:
        e = g["estimate_error"]
        L += [
            f"On the ground before take-off the estimate was {e['rms_m']:.3f} m RMS (max {e['max_m']:.3f} m) off the truth.",
            "",
        ]
    return L


def report_markdown(a: Analysis, plots: list[str]) -> str:
    """report.md: the overall and per-window figures, clocks, timing, saturation, U, the learned
    penalty and the rollout, then the plots (file names relative to the folder)."""
    o = a.overall
    ta = a.time_alignment
    L = [
        f"# Flight analysis: {a.mission}",
        "",
        f"Folder `{a.folder}`. Vehicle `{a.vehicle}`, policy `{a.policy}`, rho = {a.rho:g}, "
        f"D = diag({', '.join(f'{d:g}' for d in a.D)}). Flight exit status {a.exit_status}"
        + (f" ({a.exit_reason})" if a.exit_reason else "")
        + ".",
        "",
    ]
    if not ta.get("aligned"):
        L += [
            f"**Clocks NOT aligned:** {ta.get('reason')}. Figures use receive times and include the link latency.",
            "",
        ]
    if a.notes:
        L += ["## Notes", ""] + [f"- {n}" for n in a.notes] + [""]
    L += ["## Overall (replanning windows)", ""]
    if o.get("usable_windows"):
        L += [
            "| quantity | value |",
            "|---|---:|",
            f"| windows used | {o['usable_windows']} of {o['windows']} |",
            f"| g = rho E + U | {_fmt(o['g'])}"
            + (" (rho E only: no ATTITUDE_TARGET)" if o["g_is_rho_E_only"] else "")
            + " |",
            f"| E (position + yaw) [m^2 + rad^2] | {_fmt(o['E'])} ({_fmt(o['E_position'])} + {_fmt(o['E_yaw'])}) |",
            f"| U | {_fmt(o['U'])} |",
        ]
        if "g_truth" in o:
            L.append(
                f"| g of the true path (ground truth: {a.truth.get('source', '?')}; {o['truth_windows']} windows) "
                f"| {_fmt(o['g_truth'])} (E {_fmt(o['E_truth'])}) |"
            )
        L += [
            f"| predicted g_hat | {_fmt(o.get('g_hat'))} |",
            f"| model rollout g | {_fmt(o.get('rollout_g'))} |",
            f"| model rollout g of minimum jerk from the same start (counterfactual) | "
            f"{_fmt(o.get('min_jerk_rollout_g'))} |",
            f"| model gain: rollout g / minimum jerk's | {_fmt(o.get('model_gain'), '.3f')} |",
            f"| RMS / max position error [m] | {_fmt(o['rms_position_m'], '.3f')} / "
            f"{_fmt(o['max_position_m'], '.3f')} |",
            f"| RMS / max yaw error [deg] | {_fmt(math.degrees(o['rms_yaw_rad']), '.2f')} / "
            f"{_fmt(math.degrees(o['max_yaw_rad']), '.2f')} |",
            f"| lag (odometry behind reference) [s] | {_fmt(o['lag_s'], '.3f')} |",
            "",
        ]
    else:
        L += ["No usable replanning window (see the table and the notes).", ""]
    L += [
        "## Per window",
        "",
        "| window | usable | g | rho E | U (samples) | g true path | g_hat | rollout g | min-jerk rollout g | RMS pos [m] "
        "| max pos [m] | RMS yaw [deg] | lag [s] | thrust sat [s] | tilt sat [s] | setpoint gaps (longest ms) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for w in a.windows:
        if not w.usable:
            L.append(f"| {w.name} | no: {w.reason} | | | | | | | | | | | | | | |")
            continue
        L.append(
            f"| {w.name} | yes | {_fmt(w.g)} | {_fmt(a.rho * w.E)} | {_fmt(w.U)} ({w.U_samples}) | {_fmt(w.g_truth)} | "
            f"{_fmt(w.g_hat)} | {_fmt(w.rollout_g)} | {_fmt(w.min_jerk_rollout_g)} | {_fmt(w.rms_position_m, '.3f')} | "
            f"{_fmt(w.max_position_m, '.3f')} | {_fmt(math.degrees(w.rms_yaw_rad), '.2f')} | "
            f"{_fmt(w.lag_s, '.3f')} | {_fmt(w.thrust_saturated_s, '.2f')} | {_fmt(w.tilt_saturated_s, '.2f')} | "
            f"{w.setpoint_gaps} ({_fmt(w.setpoint_longest_gap_ms, '.0f')}) |"
        )
    L += ["", "## Time alignment", ""]
    if ta.get("aligned"):
        L += [
            ta["summary"] + ".",
            f"Odometry transport (receive time minus aligned vehicle time): "
            f"p50 {_fmt(ta.get('odometry_transport', {}).get('p50_ms'), '.2f')} ms, "
            f"p99 {_fmt(ta.get('odometry_transport', {}).get('p99_ms'), '.2f')} ms.",
            "",
        ]
    else:
        L += [f"Not aligned: {ta.get('reason')}", ""]
    f = a.flight
    if f:
        L += [
            "## Whole flight under the plan (take-off to landing)",
            "",
            f"RMS / max position error {f['rms_position_m']:.3f} / {f['max_position_m']:.3f} m, RMS yaw error "
            f"{math.degrees(f['rms_yaw_rad']):.2f} deg over {f['samples']} odometry samples ({f['note']}).",
            "",
        ]
        if f.get("by_phase"):
            L += ["| phase | samples | RMS position [m] | max position [m] |", "|---|---:|---:|---:|"]
            L += [
                f"| {name} | {v['samples']} | {v['rms_position_m']:.3f} | {v['max_position_m']:.3f} |"
                for name, v in f["by_phase"].items()
            ]
            L += [""]
    L += _truth_section(a.truth)
    st = a.setpoint_timing
    pdv, lat = st.get("period_deviation", {}), st.get("lateness", {})
    L += [
        "## Setpoint timing (sender)",
        "",
        f"{st['count']} setpoints, nominal {st['rate_hz_nominal']:g} Hz, measured "
        f"{_fmt(st.get('rate_hz_measured'), '.2f')} Hz. "
        f"Period deviation p50 / p99 / max: {_fmt(pdv.get('p50_ms'), '.3f')} / {_fmt(pdv.get('p99_ms'), '.3f')} / "
        f"{_fmt(pdv.get('max_ms'), '.3f')} ms. Gaps (> 1.5 periods): {st.get('gaps')}, longest "
        f"{_fmt(st.get('longest_gap_ms'), '.1f')} ms. Skipped deadlines: {st.get('skipped')}. Lateness p50 / p99 / "
        f"max: {_fmt(lat.get('p50_ms'), '.3f')} / {_fmt(lat.get('p99_ms'), '.3f')} / "
        f"{_fmt(lat.get('max_ms'), '.3f')} ms.",
        "",
    ]
    sat = a.saturation
    L += [
        "## Saturation (in flight)",
        "",
        f"Thrust at MPC_THR_MAX {sat.get('MPC_THR_MAX')}: {_fmt(sat.get('thrust_at_max_s'), '.2f')} s, "
        f"at MPC_THR_MIN {_fmt(sat.get('MPC_THR_MIN'), '.3f')}: {_fmt(sat.get('thrust_at_min_s'), '.2f')} s; "
        f"tilt at MPC_TILTMAX_AIR "
        f"{_fmt(sat.get('MPC_TILTMAX_AIR_deg'), '.1f')} deg (margin {sat.get('tilt_margin_deg')} deg): "
        f"{_fmt(sat.get('tilt_at_limit_s'), '.2f')} s, max tilt {_fmt(sat.get('max_tilt_deg'), '.1f')} deg."
        + (f" {sat['thrust']}." if "thrust" in sat else ""),
        "",
    ]
    tm = a.thrust_model
    L += [
        "## Input cost U and the thrust conversion",
        "",
        f"{tm['mapping']}; MPC_THR_HOVER = {tm['MPC_THR_HOVER']:g} ({tm['MPC_THR_HOVER_source']}), g = "
        f"{tm['gravity_m_s2']:g} m/s^2; {tm['ATTITUDE_TARGET_samples']} ATTITUDE_TARGET samples"
        + (f", in-flight median thrust {tm['in_flight_median_thrust']:.3f}" if "in_flight_median_thrust" in tm else "")
        + ". U per window = N x mean over the window's samples.",
        "",
    ]
    pen = a.penalty
    L += [
        "## Learned penalty",
        "",
        (
            f"Checkpoint `{pen.get('path')}` ({pen.get('mode')})."
            if pen.get("available")
            else f"Not evaluated: {pen.get('reason')}."
        ),
        "",
    ]
    ro = a.rollout
    L += [
        "## Model rollout",
        "",
        (f"{ro.get('note')}." if ro.get("windows") else f"Not run: {ro.get('reason', 'disabled (--no-rollout)')}."),
        "",
    ]
    L += ["## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
    return "\n".join(L)


def write_outputs(a: Analysis, folder: Path) -> dict[str, Path]:
    """Write the plots, report.md and analysis.json into ``folder``; returns their paths by name."""
    plots = write_plots(a, folder)
    log_folder.write_text_atomic(folder / REPORT_NAME, report_markdown(a, plots))
    log_folder.write_json_atomic(folder / JSON_NAME, a.to_dict() | {"plots": plots})
    return {"report": folder / REPORT_NAME, "json": folder / JSON_NAME, **{p: folder / p for p in plots}}


# --------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------


def add_analyze_arguments(parser) -> None:
    """``groundstation analyze FLIGHT_FOLDER [--no-rollout] [--no-penalty] [--json] [--quiet]``."""
    parser.description = (
        "Post-flight analysis of a flight folder: the true tracking cost g = rho E + U per "
        "replanning window from the log (odometry vs reference at the same instants, clocks "
        "aligned with TIMESYNC), the learned penalty's prediction, a model rollout, errors, lag, "
        "saturation and setpoint timing. Writes report.md, analysis.json and PNG plots into the "
        "folder. Exit 0 analysed, 8 missing or corrupt flight file."
    )
    parser.add_argument("folder", metavar="FLIGHT_FOLDER", help="logs/<UTC>_<mission>/")
    parser.add_argument("--no-rollout", action="store_true", help="skip the model rollout of each window")
    parser.add_argument("--no-penalty", action="store_true", help="do not evaluate the learned penalty")
    parser.add_argument("--json", action="store_true", help="print analysis.json's content to stdout")
    parser.add_argument("--quiet", action="store_true", help="print only the report's path")


def run_analyze(args) -> int:
    try:
        log = flight_log.load_flight(args.folder)
    except flight_log.FlightLogError as exc:
        print(f"groundstation analyze: {exc}", file=sys.stderr)
        return flight_log.FlightLogError.exit_code
    if log.recovery is not None and not getattr(args, "quiet", False):
        print(f"flight.mcap was truncated: recovered {log.recovery.messages} messages into {log.mcap_path}")
    a = analyze(
        log,
        AnalysisOptions(rollout=not getattr(args, "no_rollout", False), penalty=not getattr(args, "no_penalty", False)),
    )
    try:
        paths = write_outputs(a, log.folder)
    except log_folder.FlightFolderError as exc:
        print(f"groundstation analyze: {exc}", file=sys.stderr)
        return flight_log.FlightLogError.exit_code
    if getattr(args, "json", False):
        print(jsonio.dumps(a.to_dict(), indent=1))
    elif not getattr(args, "quiet", False):
        o = a.overall
        for n in a.notes:
            print(f"note: {n}")
        if o.get("usable_windows"):
            print(
                f"{o['usable_windows']}/{o['windows']} windows: g = {o['g']:.4g}"
                + (" (rho E only)" if o["g_is_rho_E_only"] else f" (rho E {a.rho * o['E']:.4g} + U {o['U']:.4g})")
                + (f", model rollout {o['rollout_g']:.4g}" if "rollout_g" in o else "")
                + (
                    f" (minimum jerk from the same start: {o['min_jerk_rollout_g']:.4g})"
                    if "min_jerk_rollout_g" in o
                    else ""
                )
                + (f", predicted {o['g_hat']:.4g}" if "g_hat" in o else "")
                + (f", true path {o['g_truth']:.4g}" if "g_truth" in o else "")
                + f"; RMS position error {o['rms_position_m']:.3f} m, lag {_fmt(o['lag_s'], '.3f')} s"
            )
        else:
            print("no usable replanning window")
    print(f"report: {paths['report']}")
    return 0
