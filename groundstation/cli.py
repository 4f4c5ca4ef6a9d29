"""``groundstation``: the one entry point (argparse subcommands; ``groundstation SUBCOMMAND --help``).

Flight:
  plan MISSION            plan and check only, no vehicle: the plan summary and its feasibility
  rehearse MISSION        start sim_link as a separate process on ephemeral ports and fly the
                          mission against it, logging to logs/<UTC>_<mission>/ (``make run``)
  fly MISSION [--url URL] fly a real vehicle over the mission's link.url (or --url; typed
                          confirmation before arming unless --yes, which never skips a check),
                          then write the same report as rehearse
  check URL               connect and run the preflight checks (read-only), natively or with
                          MAVSDK (--backend mavsdk)
  kill URL                forced disarm (motors stop, the vehicle falls): typed confirmation
Penalty, evaluation and logs:
  train                   train the learned tracking penalty (groundstation.research.train)
  evaluate                the paper's evaluation with closed-loop rollouts (groundstation.research.evaluate)
  analyze FOLDER          post-flight tracking cost from a flight folder (groundstation.postflight.report)
  review FOLDER           open a flight in the Rerun viewer (groundstation.postflight.review)
  dataset FOLDERS --out   flight folders -> penalty training samples (groundstation.research.flight_data)
  identify --fit --held-out  the PX4 emulation against SIH's truth (groundstation.research.identify)
  correct --fit --held-out   the penalty corrected by flights (groundstation.research.flight_correction)

Exit codes: 0 ok, 2 usage, 3 config invalid, 4 plan infeasible / penalty out of domain, 5 vehicle
check failed, 6 aborted by safety, 7 ended by pilot / other GCS, 8 bad or missing file, 130 Ctrl-C.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import importlib
import json
import signal
import sys
import time
from pathlib import Path

from groundstation.exit_codes import ExitCode
from groundstation.flight import interrupts
from groundstation.flight.console import Console
from groundstation.flight.phases import MissionFailure
from groundstation.flight.runner import FlightOptions

# Subcommands provided by other modules: name -> (help, module, add-arguments fn, run fn).
SUBCOMMANDS = {
    "train": (
        "train the learned tracking penalty g_hat on closed-loop rollouts",
        "groundstation.research.train",
        "add_train_arguments",
        "run_train",
    ),
    "trust": (
        "select a learned penalty's trust radius on validation sets by the true closed-loop cost",
        "groundstation.research.trust",
        "add_trust_arguments",
        "run_trust",
    ),
    "evaluate": (
        "the paper's evaluation: planners compared by their true closed-loop cost",
        "groundstation.research.evaluate.command",
        "add_evaluate_arguments",
        "run_evaluate",
    ),
    "analyze": (
        "post-flight analysis of a flight folder (tracking cost from the log)",
        "groundstation.postflight.report",
        "add_analyze_arguments",
        "run_analyze",
    ),
    "review": (
        "open a flight folder in the Rerun viewer (or say what to run without a display)",
        "groundstation.postflight.review",
        "add_review_arguments",
        "run_review",
    ),
    "logs": (
        "the log book: every flight folder under ROOT as a table, newest first (--json)",
        "groundstation.postflight.logbook",
        "add_logs_arguments",
        "run_logs",
    ),
    "compare": (
        "two or more flights of one mission side by side (table, PNG, Rerun recording)",
        "groundstation.postflight.compare",
        "add_compare_arguments",
        "run_compare",
    ),
    "faults": (
        "the fault matrix: seeded flights against sim_link with link, vehicle and ground-station faults",
        "groundstation.fault_matrix.command",
        "add_faults_arguments",
        "run_faults",
    ),
    "identify": (
        "the PX4 emulation against SIH's ground truth: replay, fit, held-out figures, paired flights",
        "groundstation.research.identify",
        "add_identify_arguments",
        "run_identify",
    ),
    "correct": (
        "correct the learned penalty with flights (a residual model) and report its error on held-out flights",
        "groundstation.research.flight_correction",
        "add_correct_arguments",
        "run_correct",
    ),
    "dataset": (
        "turn flight folders into training samples for the penalty",
        "groundstation.research.flight_data",
        "add_dataset_arguments",
        "run_dataset",
    ),
}


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error and exit code 2 (never a traceback)."""

    def error(self, message):
        raise UsageError(f"{self.prog}: error: {message}")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="groundstation",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Exit codes: 0 ok, 2 usage, 3 config invalid, 4 plan infeasible, 5 vehicle check "
        "failed, 6 aborted by safety, 7 ended by pilot/other GCS, 8 bad/missing file, 130 Ctrl-C.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    sp = sub.add_parser(
        "plan",
        help="plan and check a mission, no vehicle",
        description="Load MISSION, plan the whole flight (take-off, mission windows, "
        "landing) offline and check it against the mission's limits and "
        "PX4's v1.16 defaults. Prints the plan summary and feasibility; "
        "exit 3 for an invalid file, 4 for an infeasible plan.",
    )
    sp.add_argument("mission", help="mission YAML (flight_configs/*.yaml)")
    sp.add_argument("--json", action="store_true", help="print one JSON object instead of text")

    sp = sub.add_parser(
        "rehearse",
        help="fly a mission against sim_link (the README's main job)",
        description="Start sim_link (a PX4-like vehicle) as a separate process on "
        "ephemeral UDP ports on 127.0.0.1, fly MISSION against it exactly "
        "as `fly` would fly a real PX4, write the log folder and print a "
        "summary with its path. The vehicle process is stopped at the end.",
    )
    sp.add_argument("mission", help="mission YAML")
    sp.add_argument("--log-root", help="folder for the flight folder (default: the mission's logging.root)")
    sp.add_argument("--vehicle-config", help="sim_link vehicle YAML (faults, noise, parameters)")
    sp.add_argument(
        "--sim-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="extra argument passed to `python -m sim_link` (repeatable)",
    )
    sp.add_argument("--stats-file", help="where sim_link writes its JSON counters (default: in the log folder)")
    _add_signing_argument(sp, " (the rehearsal's vehicle is given the same key and requires it)")
    _add_live_arguments(sp)
    sp.add_argument("--quiet", action="store_true", help="no progress lines, only the summary")
    sp.add_argument(
        "--no-report",
        action="store_true",
        help="skip the post-flight analysis (report.md, analysis.json, plots) of the log",
    )

    sp = sub.add_parser(
        "fly",
        help="fly a mission on a real vehicle",
        description="Connect to the vehicle at the mission's link.url (or --url), run the read-only checks, plan "
        "completely, then ask for a typed confirmation (unless --yes) before "
        "anything changes on the vehicle. First Ctrl-C: hold then land; "
        "second: land at once.",
    )
    sp.add_argument("mission", help="mission YAML")
    sp.add_argument(
        "--url",
        help="overrides the mission's link.url: udp://HOST:PORT (bind; PX4 SITL offboard link: "
        "udp://127.0.0.1:14540), udpout://HOST:PORT, serial:///dev/ttyUSB0:57600",
    )
    sp.add_argument("--yes", action="store_true", help="do not ask for the typed confirmation (never skips a check)")
    sp.add_argument("--log-root", help="folder for the flight folder (default: the mission's logging.root)")
    _add_signing_argument(sp, "")
    _add_live_arguments(sp)
    sp.add_argument("--quiet", action="store_true")
    sp.add_argument(
        "--drill",
        metavar="loop_stall=SECONDS|planner_raise",
        type=_drill,
        help="fault-matrix drill, fired by SIGUSR1: loop_stall=SECONDS (0 < SECONDS <= 5) blocks the event "
        "loop for SECONDS (a blocking call on it); planner_raise makes the in-flight planning process raise "
        "an exception (PlannerDrillError) in its next window's solve, so that window is kept as pre-planned "
        "(a mission that replans in flight)",
    )
    sp.add_argument(
        "--no-report",
        action="store_true",
        help="skip the post-flight analysis (report.md, analysis.json, plots) of the log",
    )
    sp.add_argument(
        "--arm-at-boot-s",
        type=_boot_seconds,
        metavar="SECONDS",
        help="paired experiments on PX4 SITL (SIH repeats its sensor noise with its boot clock): after "
        "planning, hold until the vehicle's boot clock reads SECONDS, then stream and arm; a vehicle "
        "already past it stops the flight before anything is streamed (exit 2)",
    )

    sp = sub.add_parser(
        "check",
        help="preflight checks of a vehicle (read-only)",
        description="Connect to URL, wait for the vehicle and report heartbeat, mode, "
        "system status, odometry, battery, landed state, home and the "
        "failsafe parameters. Sends nothing that changes the vehicle. "
        "--backend mavsdk does the same through MAVSDK (an independent "
        "implementation). Exit 0 ready, 5 not ready.",
    )
    sp.add_argument("url", help="udp://HOST:PORT | udpout://HOST:PORT | serial:///dev/DEVICE:BAUD")
    sp.add_argument("--backend", choices=("native", "mavsdk"), default="native")
    sp.add_argument("--timeout", type=float, default=20.0, help="seconds to wait for readiness (default 20)")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    _add_signing_argument(sp, " (native backend: MAVSDK cannot sign)")

    sp = sub.add_parser(
        "kill",
        help="forced disarm (motors stop at once)",
        description="Send MAV_CMD_COMPONENT_ARM_DISARM with the force magic 21196: the "
        "motors stop even in the air. Asks for the typed word KILL.",
    )
    sp.add_argument("url")
    sp.add_argument("--confirm", metavar="WORD", help="give the confirmation word (KILL) non-interactively")
    _add_signing_argument(sp, "")

    for name, (text, module, add_fn, _) in SUBCOMMANDS.items():
        hp = sub.add_parser(name, help=text, description=text)
        getattr(importlib.import_module(module), add_fn)(hp)
    return p


# --------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        try:
            args = build_parser().parse_args(argv)
        except UsageError as exc:
            print(str(exc), file=sys.stderr)
            return ExitCode.USAGE
        except SystemExit as exc:  # --help
            return int(exc.code or 0)
        handler = _COMMANDS.get(args.command)
        if handler is None:
            _, module, _, run_fn = SUBCOMMANDS[args.command]
            return int(getattr(importlib.import_module(module), run_fn)(args))
        return int(handler(args))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return ExitCode.SIGINT
    except BrokenPipeError:
        return ExitCode.OK


def _enable_compile_cache() -> None:
    """JAX's persistent compilation cache (planner.compile_cache): plans compile once per shape."""
    from planner import compile_cache

    compile_cache.enable()


def _load(path: str):
    from groundstation.flight.mission_config import ConfigError, load_mission

    try:
        return load_mission(path)
    except ConfigError as exc:
        print(f"config invalid: {exc}", file=sys.stderr)
        raise SystemExitCode(ExitCode.CONFIG) from None


class SystemExitCode(Exception):
    def __init__(self, code: int):
        super().__init__(code)
        self.code = int(code)


def _guard(fn):
    def wrapper(args):
        try:
            return fn(args)
        except SystemExitCode as exc:
            return exc.code
        except MissionFailure as exc:
            print(f"{exc}", file=sys.stderr)
            return exc.exit_code

    return wrapper


# --------------------------------------------------------------------------------------------
@_guard
def cmd_plan(args) -> int:
    from groundstation.flight import planning
    from groundstation.flight.planning import plan_for_vehicle

    mission = _load(args.mission)
    _enable_compile_cache()
    try:
        # a line per solved window, on stderr: stdout keeps the result (one JSON object with --json)
        plan, report = plan_for_vehicle(mission, {}, progress=lambda line: print(line, file=sys.stderr, flush=True))
    except MissionFailure as exc:
        if args.json:
            print(json.dumps({"mission": mission.name, "feasible": False, "reason": str(exc)}))
        else:
            print(f"{mission.source}: {exc}", file=sys.stderr)
        return exc.exit_code
    d = plan.diagnostics
    if args.json:
        print(
            json.dumps(
                {
                    "mission": mission.name,
                    "feasible": True,
                    "duration_s": plan.duration,
                    "segments": [
                        {"name": s.name, "t0": s.t0, "t1": s.t1, "method": s.method, "note": s.note}
                        for s in plan.segments
                    ],
                    "method": d.method,
                    "solve_time_s": d.solve_time_s,
                    "converged": d.converged,
                    "waypoint_error": d.objective.waypoint_error,
                    "jerk_integral": d.objective.jerk_integral,
                    "windows": [
                        dataclasses.asdict(s.diagnostics) for s in plan.mission_segments if s.diagnostics is not None
                    ],
                },
                default=str,
            )
        )
        return ExitCode.OK
    print(
        f"mission {mission.name} ({mission.source}): {mission.trajectory.planner}, "
        f"{len(mission.trajectory.windows)} window(s) of {mission.trajectory.window_duration_s:g} s"
    )
    print(
        f"plan: {plan.duration:.2f} s, method {d.method}, solve {d.solve_time_s:.2f} s, "
        f"converged {d.converged}, waypoint error {d.objective.waypoint_error:.3g}, "
        f"jerk integral {d.objective.jerk_integral:.3g}"
    )
    if plan.segments[0].note:
        print(plan.segments[0].note)
    for s in plan.segments:
        print(f"  {s.name:<12} [{s.t0:6.2f}, {s.t1:6.2f}] s  {s.method}")
    for line in planning.plan_diagnostics_lines(plan):
        print("  " + line)
    print("feasibility (mission limits and PX4 v1.16 defaults): OK")
    print(report.summary())
    return ExitCode.OK


# --------------------------------------------------------------------------------------------
def recorder_config(mission):
    """The recorder's configuration from the mission's ``logging`` section (both switches and the
    live view, whose LiveViewConfig is the recorder's ``live_view.LiveTarget``)."""
    from groundstation.recording.recorder import RecorderConfig

    lg = mission.logging
    return RecorderConfig(mcap=lg.mcap, rerun=lg.rerun, live=lg.live)


def penalty_checkpoint_record(mission) -> dict | None:
    """The flight folder's checkpoint.json for the mission's learned penalty g_hat.

    None when the mission names no checkpoint (``penalty.checkpoint: null``: no checkpoint.json).
    For ``penalty.checkpoint: PATH`` or ``shipped``: the checkpoint's metadata (its STEM.json,
    planner.penalty.PenaltyMeta, validated with ``meta_from_json`` and stored as the file has it)
    plus ``path`` (the STEM.json that ``groundstation.storage.penalty_io.load_penalty`` and
    ``groundstation.postflight.analysis`` load), ``weights_path``, ``weights_sha256`` and ``source``. A
    checkpoint that is missing or unreadable gives ``{"penalty": null, "reason": ...}`` (and no
    ``path``): the log says why there is no penalty rather than pretending there is one."""
    pc = mission.penalty
    if pc.checkpoint is None and not pc.shipped:
        return None
    import hashlib

    from groundstation.flight.planning import mission_penalty_path
    from groundstation.storage import penalty_io

    source = "shipped" if pc.shipped else "mission.penalty.checkpoint"
    stem = mission_penalty_path(mission)  # the stem the planner itself loads
    jp, mp = penalty_io.checkpoint_paths(stem)
    missing = [str(f) for f in (jp, mp) if not f.is_file()]
    if missing:
        return {
            "penalty": None,
            "source": source,
            "expected_path": str(jp),
            "reason": f"{source} checkpoint not found: {', '.join(missing)}",
        }
    try:
        from planner.penalty import PenaltyFormatError, meta_from_json

        text = jp.read_text()
        meta_from_json(text)  # refuse a malformed file, as load_penalty does
        meta = json.loads(text)
        digest = hashlib.sha256(mp.read_bytes()).hexdigest()
    except (OSError, UnicodeDecodeError, PenaltyFormatError, json.JSONDecodeError) as exc:
        return {
            "penalty": None,
            "source": source,
            "expected_path": str(jp),
            "reason": f"{source} checkpoint {jp} unreadable: {exc}",
        }
    return {
        **meta,
        "penalty": penalty_io.checkpoint_stem(
            meta.get("system", "quadrotor"), str(meta.get("policy")), str(meta.get("vehicle"))
        ),
        "path": str(jp.resolve()),
        "weights_path": str(mp.resolve()),
        "weights_sha256": digest,
        "source": source,
    }


def _recorder_for(mission, log_root: str | None):
    from groundstation.recording.recorder import Recorder

    root = Path(log_root) if log_root else Path(mission.logging.root)
    return Recorder(
        root,
        mission.name,
        mission_yaml=mission.to_yaml(),
        config=recorder_config(mission),
        checkpoint=penalty_checkpoint_record(mission),
    )


def _drill(text: str) -> tuple[str, float | None]:
    """What SIGUSR1 does to a flight (fault matrix): ``loop_stall=SECONDS`` (0 < SECONDS <= 5)
    -> ("loop_stall", SECONDS); ``planner_raise`` -> ("planner_raise", None)."""
    if text == "planner_raise":
        return "planner_raise", None
    kind, _, value = text.partition("=")
    try:
        seconds = float(value)
    except ValueError:
        seconds = float("nan")
    if kind != "loop_stall" or not 0 < seconds <= 5:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected loop_stall=SECONDS with 0 < SECONDS <= 5, or planner_raise"
        )
    return "loop_stall", seconds


def _drill_handler(drill: tuple[str, float | None], runner, console):
    """The SIGUSR1 handler of ``fly --drill`` (runs on the event loop)."""
    kind, seconds = drill
    if kind == "loop_stall":
        # The drill blocks the loop on purpose: a blocking call where none may be.
        return lambda: time.sleep(seconds)

    def planner_raise() -> None:
        if runner.replanner is None:
            console.line(
                "drill planner_raise: no planning process in this flight (yet, or the mission does not replan)"
            )
        else:
            runner.replanner.drill_planner_raise()  # never blocks: armed from the replanning thread

    return planner_raise


def _penalty_refusal(mission):
    """The dynamics-aware mission's penalty checkpoint, loaded and checked against the mission now
    (the file, its system, policy, vehicle, rho, N, dt): the refusal (``PenaltyRefused``, with its
    exit code 3 or 8) or None. A min_jerk mission needs no checkpoint and is not checked. The
    setup is the process's cached one (``planning.dynamics_aware_setup``): the plan phase reuses
    it rather than reading the checkpoint again."""
    if mission.trajectory.planner != "dynamics_aware":
        return None
    from groundstation.flight import planning

    try:
        planning.dynamics_aware_setup(mission)
    except planning.PenaltyRefused as exc:
        return exc
    return None


def _fly(
    mission,
    options: FlightOptions,
    *,
    log_root: str | None,
    quiet: bool,
    extra_summary: dict | None = None,
    on_started=None,
    drill: tuple[str, float | None] | None = None,
) -> tuple[int, dict]:
    """Fly with a recorder and signal handling; returns (exit code, summary dict)."""
    from groundstation.flight.runner import MissionRunner
    from groundstation.recording.log_folder import FlightFolderError

    console = Console(quiet=quiet)
    _enable_compile_cache()
    refusal = _penalty_refusal(mission)
    if refusal is not None:
        # before the link opens: a mission whose penalty cannot be loaded never talks to a vehicle
        print(f"penalty refused: {refusal}", file=sys.stderr)
        return refusal.exit_code, {}
    # The streamer thread must get the GIL promptly when its deadline comes.
    from groundstation.flight.streamer import GIL_SWITCH_INTERVAL_S

    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    from groundstation.recording import live_view

    try:
        rec = _recorder_for(mission, log_root)
        folder = rec.start()
    except live_view.LiveViewError as exc:
        # the recorder starts before the link opens: nothing was sent to the vehicle
        print(f"{exc} (nothing was sent to the vehicle)", file=sys.stderr)
        return exc.exit_code, {}
    except (FlightFolderError, OSError) as exc:
        print(f"cannot create the flight folder: {exc}", file=sys.stderr)
        return ExitCode.BAD_FILE, {}
    if rec.live is not None and (not quiet or rec.live.target.bind != live_view.LOOPBACK):
        print(rec.live.description)  # another interface is always said: an explicit choice
    runner = MissionRunner(mission, options, recorder=rec, console=console)
    result = None

    async def go():
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGINT, runner.on_sigint)
        loop.add_signal_handler(signal.SIGTERM, runner.on_sigint)
        if drill is not None:
            loop.add_signal_handler(signal.SIGUSR1, _drill_handler(drill, runner, console))
        try:
            if on_started is not None:
                await on_started(runner)
            return await runner.run()
        finally:
            # The flight is over: from here to the logs' close a Ctrl-C is said, not acted on
            # (the loop's handlers go with the loop; flight.interrupts takes over after it).
            for sig in interrupts.SIGNALS:
                loop.add_signal_handler(sig, console.line, interrupts.line("closing the logs", sig))
            if drill is not None:
                loop.remove_signal_handler(signal.SIGUSR1)

    try:
        result = asyncio.run(go())
    finally:
        with interrupts.deferred("closing the logs"):
            code = int(result.exit_code) if result is not None else int(ExitCode.INTERNAL)
            reason = result.reason if result is not None else "internal error"
            tracking = result.tracking if result is not None else None
            # The link's and the streamer's counters (received / sent per message type) go into
            # summary.json beside the recorder's own counts: the log says what it should contain.
            link_stats = result.link if result is not None else (runner._link_summary() if runner.link else None)
            streamer_stats = (
                result.streamer
                if result is not None
                else (runner._streamer_summary() if runner.streamer is not None else None)
            )
            rec_summary = rec.close(
                exit_status=code,
                reason=reason,
                tracking=tracking,
                link=link_stats,
                streamer=streamer_stats,
                flight=(
                    {
                        "estimator_resets": result.estimator_resets,
                        "params_restored": result.params_restored,
                        "vehicle_clock": result.vehicle_clock,
                        "anchor": result.anchor,
                        "cpu": result.cpu,
                        "replanning": result.replanning,
                    }
                    if result is not None
                    else None
                ),
            )
    summary = {
        "mission": mission.name,
        "exit_code": code,
        "phase": result.phase.value,
        "reason": result.reason,
        "log_folder": str(folder.path),
        "streamer": result.streamer,
        "link": result.link,
        "tracking": result.tracking,
        "failsafe_params": result.failsafe_params,
        "estimator_resets": result.estimator_resets,
        "params_restored": result.params_restored,
        "vehicle_clock": result.vehicle_clock,
        "cpu": result.cpu,
        "recorder": {
            k: rec_summary.get(k) for k in ("records", "dropped_records", "writer_errors") if k in rec_summary
        },
        "live": rec_summary.get("live"),
    }
    if extra_summary:
        summary.update(extra_summary)
    return code, summary


def _print_summary(summary: dict) -> None:
    s = summary.get("streamer") or {}
    t = summary.get("tracking") or {}
    lk = summary.get("link") or {}
    print("-" * 72)
    print(
        f"mission {summary['mission']}: exit {summary['exit_code']} ({ExitCode(summary['exit_code']).name}), "
        f"final phase {summary['phase']}" + (f": {summary['reason']}" if summary.get("reason") else "")
    )
    if s:
        print(
            f"setpoints: {s.get('sent')} sent at {s.get('rate_hz')} Hz, {s.get('skipped')} deadlines skipped, "
            f"worst lateness {s.get('max_late_ms')} ms, longest GC pause {s.get('gc_max_pause_ms')} ms "
            f"({s.get('gc_collections')} collections), stopped: {s.get('stop_reason')}"
        )
        if s.get("thread_priority"):
            print(f"streamer thread priority: {s['thread_priority']}")
        if s.get("sender"):
            dropped = s.get("sender_dropped") or 0
            print(f"setpoint sender: {s['sender']}" + (f", {dropped} ticks it woke too late for" if dropped else ""))
    if t:
        print(f"tracking (setpoint vs odometry, 2 Hz samples): RMS {t['rms_m']:.3f} m, max {t['max_m']:.3f} m")
    if lk:
        rtt = lk.get("timesync_rtt_ms")
        print(
            f"link: {lk.get('rx_messages')} in, {lk.get('tx_messages')} out, quality "
            f"{lk.get('link_quality', 0) * 100:.1f} %, rtt {'-' if rtt is None else f'{rtt:.2f} ms'}"
            + (
                f", receive times from the kernel (longest wait to be read {lk['rx_read_delay_max_ms']:.0f} ms"
                f"{', in ' + lk['rx_read_delay_max_phase'] if lk.get('rx_read_delay_max_phase') else ''})"
                if lk.get("rx_time_source") == "kernel"
                else ", receive times taken at read"
            )
        )
    if "vehicle_stats" in summary and summary["vehicle_stats"]:
        print(f"vehicle: {summary['vehicle_stats']}")
    live = summary.get("live")
    if live:
        print(
            f"live view: {live['target']} {live['url']}, {live['errors']} errors"
            + (f", lost: {live['lost']}" if live.get("lost") else "")
        )
    print(f"log folder: {summary['log_folder']}")


def _add_live_arguments(sp) -> None:
    sp.add_argument(
        "--live",
        nargs="?",
        const="spawn",
        metavar="TARGET",
        help="also stream the Rerun recording live (overrides the mission's logging.live): spawn (the "
        "default: a local viewer), serve[:PORT] (a gRPC server on loopback:9876 that a viewer connects "
        "to), a viewer's URL rerun+http://HOST:PORT/proxy, or off",
    )
    sp.add_argument(
        "--live-bind",
        metavar="ADDR",
        help="where spawn and serve listen (default: the mission's logging.live_bind, 127.0.0.1)",
    )


def _with_live(mission, args):
    """The mission with --live / --live-bind applied (checked as the mission's logging.live is): a
    bad target is a one-line usage error, before anything starts."""
    if args.live is None and args.live_bind is None:
        return mission
    from groundstation.flight.mission_config import LIVE_BIND_DEFAULT, check_live_bind, parse_live_view

    current = mission.logging.live
    text = args.live if args.live is not None else (current.text if current is not None else "off")
    bind = args.live_bind or (current.bind if current is not None else LIVE_BIND_DEFAULT)
    try:
        check_live_bind(bind)
        logging = dataclasses.replace(mission.logging, live=parse_live_view(text, bind))
    except ValueError as exc:  # the target's text, or a live view without the Rerun recording
        print(f"groundstation {args.command}: error: --live: {exc}", file=sys.stderr)
        raise SystemExitCode(ExitCode.USAGE) from None
    return dataclasses.replace(mission, logging=logging)


def _add_signing_argument(sp, extra: str) -> None:
    sp.add_argument(
        "--signing-key",
        metavar="FILE",
        help="sign every MAVLink message sent with this MAVLink 2 signing key (32 bytes or 64 hex "
        "digits, mode 600; never in the mission file); signed messages from the vehicle are checked" + extra,
    )


def _signing(args):
    """The link's signing from --signing-key, loaded before anything is sent; a bad key file is a
    one-line error and exit 8 (SystemExitCode), with nothing sent."""
    if not getattr(args, "signing_key", None):
        return None
    from groundstation.wire import signing

    try:
        return signing.SigningConfig(signing.load_key(args.signing_key), link_id=0)
    except signing.SigningKeyError as exc:
        print(f"groundstation {args.command}: {exc}", file=sys.stderr)
        raise SystemExitCode(ExitCode.BAD_FILE) from None


@_guard
def cmd_rehearse(args) -> int:
    from groundstation.flight.rehearsal import rehearse

    mission = _with_live(_load(args.mission), args)
    sign = _signing(args)
    code, summary = rehearse(
        mission,
        log_root=args.log_root,
        vehicle_config=args.vehicle_config,
        sim_args=args.sim_arg,
        stats_file=args.stats_file,
        quiet=args.quiet,
        fly=_fly,
        signing=sign,
        signing_key_file=args.signing_key if sign is not None else None,
    )
    if summary:
        _print_summary(summary)
        if not args.no_report and summary.get("log_folder"):
            _report(Path(summary["log_folder"]))
    return code


def _report(folder: Path) -> None:
    """The post-flight analysis of a rehearsal: the same as ``groundstation analyze FOLDER``.
    A failure here never changes the flight's exit code; it is said, with the command to retry."""
    from groundstation.postflight import analysis, flight_log, report

    try:
        a = analysis.analyze(flight_log.load_flight(folder))
        paths = report.write_outputs(a, folder)
    except Exception as exc:
        print(f"report: failed ({type(exc).__name__}: {exc}); retry: groundstation analyze {folder}", file=sys.stderr)
        return
    print(f"report: {paths['report']}")


@_guard
def cmd_fly(args) -> int:
    from groundstation.vehicle.link import GCSIdentity

    mission = _with_live(_load(args.mission), args)
    url = args.url or mission.link.url
    if not _url_ok("fly", url):
        return ExitCode.USAGE
    sign = _signing(args)
    if not args.quiet:
        print(f"link: {url}" + ("" if args.url else " (the mission's link.url)"))
    exposed = _exposed_bind(url)
    if exposed:
        print(f"link: {exposed}")  # said even with --quiet: an explicit choice, never a default
    confirm = None if args.yes else _typed_confirmation
    options = FlightOptions(
        url=url,
        identity=GCSIdentity(mission.link.gcs_sysid, mission.link.gcs_compid),
        target_sysid=mission.link.target_sysid,
        confirm=confirm,
        private_dialect=mission.link.sim_link_dialect,
        signing=sign,
        arm_at_boot_s=args.arm_at_boot_s,
    )
    code, summary = _fly(mission, options, log_root=args.log_root, quiet=args.quiet, drill=args.drill)
    if summary:
        _print_summary(summary)
        if not args.no_report and summary.get("log_folder"):
            _report(Path(summary["log_folder"]))
    return code


def _boot_seconds(text: str) -> float:
    """--arm-at-boot-s: a finite time in seconds, 0 < SECONDS <= 3600."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (0.0 < v <= 3600.0):
        raise argparse.ArgumentTypeError(f"{text} s is outside 0 < SECONDS <= 3600")
    return v


def _typed_confirmation(question: str) -> bool:
    """The operator types the word 'fly' to arm a real vehicle."""
    if not sys.stdin.isatty():
        print(f"{question} needs a typed confirmation on a terminal (or --yes)", file=sys.stderr)
        return False
    answer = input(f"{question} Type 'fly' to arm: ").strip()
    return answer == "fly"


def _exposed_bind(url: str) -> str | None:
    """What to say when the link listens on more than loopback (udpin on 0.0.0.0 or a LAN address)."""
    import ipaddress

    from groundstation.vehicle.link import parse_url

    u = parse_url(url)
    if u.kind != "udpin":
        return None
    try:
        if ipaddress.ip_address(u.host).is_loopback:
            return None
    except ValueError:  # a host name: whatever it resolves to
        if u.host == "localhost":
            return None
    where = "every interface" if u.host in ("0.0.0.0", "::") else u.host
    return f"listening on {where} (UDP {u.port}): reachable from other machines, not only this one"


def _url_ok(command: str, url: str) -> bool:
    """A connection URL checked before anything else happens; a bad one is a one-line usage error."""
    from groundstation.vehicle.link import LinkError, parse_url

    try:
        parse_url(url)
    except LinkError as exc:
        print(f"groundstation {command}: error: {exc}", file=sys.stderr)
        return False
    return True


@_guard
def cmd_check(args) -> int:
    if not _url_ok("check", args.url):
        return ExitCode.USAGE
    if args.timeout <= 0:
        print("groundstation check: error: --timeout must be > 0", file=sys.stderr)
        return ExitCode.USAGE
    sign = _signing(args)
    if args.backend == "mavsdk":
        if sign is not None:
            print(
                "groundstation check: error: --signing-key needs --backend native (MAVSDK has no signing)",
                file=sys.stderr,
            )
            return ExitCode.USAGE
        from groundstation.vehicle.mavsdk_check import mavsdk_check

        report = asyncio.run(mavsdk_check(args.url, timeout_s=args.timeout))
    else:
        from groundstation.vehicle.preflight import native_check

        report = asyncio.run(native_check(args.url, timeout_s=args.timeout, signing=sign))
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(report.text())
    return ExitCode.OK if report.ok else ExitCode.VEHICLE_CHECK


@_guard
def cmd_kill(args) -> int:
    from groundstation.vehicle.commands import Commands
    from groundstation.vehicle.link import Link

    if not _url_ok("kill", args.url):
        return ExitCode.USAGE
    word = args.confirm
    if word is None:
        if not sys.stdin.isatty():
            print("kill needs the typed word KILL (or --confirm KILL)", file=sys.stderr)
            return ExitCode.USAGE
        word = input("FORCED DISARM: the motors stop at once, in the air too. Type KILL: ").strip()
    if word != "KILL":
        print("not confirmed: nothing sent", file=sys.stderr)
        return ExitCode.USAGE
    sign = _signing(args)

    async def go() -> int:
        async with Link(args.url, signing=sign) as link:
            if not await link.wait_heartbeat(10.0):
                print("no heartbeat: nothing sent", file=sys.stderr)
                return ExitCode.VEHICLE_CHECK
            out = await Commands(link).disarm(force=True)
            print(f"forced disarm: {out.result.name if out.result is not None else 'no ACK'}")
            return ExitCode.OK if out.accepted else ExitCode.VEHICLE_CHECK

    return asyncio.run(go())


_COMMANDS = {"plan": cmd_plan, "rehearse": cmd_rehearse, "fly": cmd_fly, "check": cmd_check, "kill": cmd_kill}
