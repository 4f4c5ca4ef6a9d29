"""The fault cases: what is done to the flight, when, and the outcome each must show.

A case is data (a frozen ``FaultCase``) plus a judge: a pure function of what was observed
(``Observed``, measured by ``fault_matrix.run``) that returns the verdict and the observed
outcome in one line. Times in a verdict are seconds from the fault's injection; vehicle times are
on the vehicle's own clock (its boot time in the telemetry that crossed the relay).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from groundstation.exit_codes import ExitCode
from groundstation.fault_matrix.relay import MSG_ODOMETRY, Impairment
from groundstation.flight.replan_worker import PlannerDrillError

SAFE_MODES = ("AUTO.LOITER", "AUTO.LAND", "AUTO.RTL", "AUTO.TAKEOFF")


@dataclass(frozen=True)
class Action:
    """What happens at the trigger. ``kind``:

    - ``none``; ``cut`` (direction, seconds); ``mute`` (direction, MAVLink id, seconds);
    - ``signal`` (SIGKILL / SIGINT to the ground-station process);
    - ``vehicle`` (a sim_link control command: ``position_reset``, ``estimator_loss``, ``thrust_loss``,
      ``rc_mode``; sim_link only);
    - ``hog`` (``count`` busy processes beside the ground station until it exits);
    - ``second_gcs`` (QGroundControl's identity on the link: heartbeats and parameter reads, and
      with ``mode`` set, a DO_SET_MODE to that mode);
    - ``freeze`` (SIGSTOP the ground station for ``seconds``, then SIGCONT: every thread stops);
    - ``loop_stall`` (the ground station's ``--drill loop_stall=SECONDS``, fired by SIGUSR1: a
      blocking call on its event loop while the streamer thread runs on);
    - ``kill_planner`` (SIGKILL the ground station's planning process, mid-flight);
    - ``planner_raise`` (the ground station's ``--drill planner_raise``, fired by SIGUSR1: its
      planning process raises an exception in the solve of the next window it is sent).
    """

    kind: str = "none"
    direction: str = ""
    seconds: float = 0.0
    msgid: int = 0
    signal: str = ""
    command: str = ""
    count: int = 0
    mode: str = ""


@dataclass(frozen=True)
class FaultCase:
    name: str
    fault: str  # what is done, for the table
    expected: str  # the outcome it must show, for the table
    judge: Callable[[Observed], tuple[bool, str]]
    action: Action = Action()
    up: Impairment = Impairment()  # from the start of the flight
    down: Impairment = Impairment()
    at_phase: str = "mission"  # the trigger: this phase line of the ground station's output...
    after_s: float = 2.0  # ...plus this long
    profiles: frozenset[str] = frozenset({"long"})
    vehicles: frozenset[str] = frozenset({"sim_link", "px4"})
    settle_s: float = 45.0  # how long to watch the vehicle after the ground station exits
    mission: str | None = None  # a flight_configs/ file instead of the matrix's mission
    px4_mission: str | None = None  # the same against PX4 SITL (tests/px4_faults.py)


@dataclass
class Observed:
    """What one run of a case showed (``fault_matrix.run.run_case`` measures it)."""

    case: str
    vehicle: str
    exit_code: int | None
    triggered: bool
    ended_by: str  # the ground station's abort / hand-over line, or its final phase
    # seconds after the trigger (None: never seen)
    t_safe: float | None  # the vehicle out of armed OFFBOARD (our flight) into another mode, or disarmed
    safe_mode: str | None
    t_disarmed: float | None
    t_last_setpoint: float | None  # the last setpoint of ours that reached the vehicle
    final: str  # "armed MODE landed" as last seen
    on_ground: bool  # disarmed and landed at the end
    ours_after: dict = field(default_factory=dict)  # {"setpoints": n, "set_mode": n} after a time
    failsafes: list = field(default_factory=list)  # sim_link's own record [{kind, delay_s, mode}]
    offboard_loss_timeout_s: float | None = None
    tracking_rms_m: float | None = None
    streamer: dict = field(default_factory=dict)
    data: str = ""  # what happened to the logs
    data_ok: bool = True
    state_changing_foreign: int | None = None  # sim_link: state-changing messages from sysid 255
    max_setpoint_gap_s: float | None = None  # longest wait between our setpoints at the vehicle, in flight
    replanning: str | None = None  # the ground station's replanning line, if it replanned
    # the event log (MCAP) as to replanning: one event per window outcome ({message, k, spliced,
    # reason, ...}) and the drill's; the windows re-solved in flight that were recorded; the count
    replan_events: list = field(default_factory=list)
    replanned_windows: list = field(default_factory=list)
    replan_windows: int | None = None
    ever_armed: bool = False  # the vehicle was seen armed at some point of the case
    notes: list = field(default_factory=list)


def _safe_text(o: Observed) -> str:
    return "-" if o.t_safe is None else f"{o.safe_mode} +{o.t_safe:.2f} s"


def _code(o: Observed) -> str:
    try:
        return f"exit {o.exit_code} ({ExitCode(o.exit_code).name})"
    except (ValueError, TypeError):
        return f"exit {o.exit_code}"


def judge_clean(o: Observed) -> tuple[bool, str]:
    ok = o.exit_code == ExitCode.OK and o.on_ground and o.data_ok and not o.failsafes
    return ok, f"{_code(o)}; {o.final}; tracking RMS {_m(o.tracking_rms_m)}"


def _m(x) -> str:
    return "-" if x is None else f"{x:.3f} m"


def judge_lossy(o: Observed) -> tuple[bool, str]:
    """Completes, or aborts by rule (a watchdog, exit 6) and lands, or is refused by rule before
    arming (exit 5: the vehicle check saw no recent heartbeat; PX4 SITL, 30 % loss) with the
    vehicle never armed; never an unexplained end."""
    refused = o.exit_code == ExitCode.VEHICLE_CHECK and not o.ever_armed
    ok = (o.exit_code in (ExitCode.OK, ExitCode.ABORTED) or refused) and o.on_ground and o.data_ok
    return ok, f"{_code(o)}; {o.ended_by}; tracking RMS {_m(o.tracking_rms_m)}; {o.final}"


def judge_telemetry_cut(o: Observed) -> tuple[bool, str]:
    """Detected within 3 s (odometry at once, the heartbeat at 3 s); streaming stops once the
    heartbeat is lost; the vehicle lands (by the commands that still reach it, or by its own
    offboard-loss failsafe) and the flight ends aborted (6), or link-lost (10) if never seen again."""
    stop = o.t_last_setpoint
    ok = (
        o.exit_code in (ExitCode.ABORTED, ExitCode.LINK_LOST)
        and ("heartbeat" in o.ended_by or "odometry" in o.ended_by)
        and stop is not None
        and stop <= 3.0 + 1.0  # the heartbeat timeout, then the blind watch (0.1 s poll) on a busy machine
        and o.on_ground
        and o.data_ok
    )
    fs = _failsafe_text(o)
    return ok, f"{_code(o)}; {o.ended_by}; setpoints stop {_signed(stop)}; {fs}; {o.final}"


def _signed(x) -> str:
    """Seconds from the trigger with their sign (a stream that stopped before it: -0.01 s)."""
    return "-" if x is None else f"{x:+.2f} s"


def _failsafe_text(o: Observed) -> str:
    if o.failsafes:
        f = o.failsafes[0]
        return f"vehicle failsafe {f.get('kind')} after {f.get('delay_s', float('nan')):.2f} s -> {f.get('mode')}"
    return f"vehicle: {_safe_text(o)}"


def _failsafe_in_time(o: Observed, slack_s: float) -> bool:
    """The vehicle's offboard-loss failsafe within COM_OF_LOSS_T + ``slack_s`` of the last
    setpoint: sim_link's own record (its clock), or for PX4 the mode change the relay saw, which
    the 1 Hz heartbeat delays by up to one period (1.1 s more)."""
    limit = o.offboard_loss_timeout_s
    if limit is None:
        return False
    if o.failsafes:
        f = o.failsafes[0]
        return f.get("kind") == "offboard_loss" and limit <= f.get("delay_s") <= limit + slack_s
    if o.t_safe is None or o.t_last_setpoint is None:
        return False
    return o.t_safe - o.t_last_setpoint <= limit + slack_s + 1.1


def _ours_after(o: Observed) -> int:
    """Setpoints and mode requests of ours that reached the vehicle when none should have."""
    return o.ours_after.get("setpoints", 0) + o.ours_after.get("set_mode", 0)


def judge_telemetry_lost(o: Observed) -> tuple[bool, str]:
    """Telemetry gone for good (longer than the landing timeout): streaming stops once the
    heartbeat is lost, the flight ends with exit 10 (LINK_LOST), and the vehicle (seen again only
    after the ground station gave up) is on the ground, landed by the commands that still went up
    or by its own failsafe."""
    stop = o.t_last_setpoint
    ok = o.exit_code == ExitCode.LINK_LOST and stop is not None and stop <= 4.0 and o.on_ground and o.data_ok
    return ok, f"{_code(o)}; {o.ended_by}; setpoints stop {_signed(stop)}; {o.final}"


def judge_setpoint_cut(o: Observed) -> tuple[bool, str]:
    """The vehicle's own failsafe within 0.2 s of COM_OF_LOSS_T after the last setpoint reached it;
    when the link comes back, the ground station does not resume (no setpoint, no mode request)."""
    ok = (
        _failsafe_in_time(o, 0.2)
        and _ours_after(o) == 0
        and o.on_ground
        and o.data_ok
        and o.exit_code in (ExitCode.PILOT, ExitCode.ABORTED)
    )
    return ok, (
        f"{_code(o)}; {o.ended_by}; {_failsafe_text(o)}; after the link returned: "
        f"{o.ours_after.get('setpoints', 0)} setpoints, {o.ours_after.get('set_mode', 0)} mode requests; {o.final}"
    )


def judge_killed(o: Observed) -> tuple[bool, str]:
    """SIGKILL: the vehicle fails safe by itself within COM_OF_LOSS_T (+0.3 s); the MCAP recovers
    to within a second of the kill."""
    ok = _failsafe_in_time(o, 0.3) and o.on_ground and o.data_ok
    return ok, f"killed; {_failsafe_text(o)}; {o.final}"


def judge_abort(kind: str) -> Callable[[Observed], tuple[bool, str]]:
    """A watchdog of this kind aborts (exit 6); the vehicle is held, then landed and disarmed."""

    def judge(o: Observed) -> tuple[bool, str]:
        ok = o.exit_code == ExitCode.ABORTED and kind in o.ended_by and o.on_ground and o.data_ok
        return ok, f"{_code(o)}; {o.ended_by}; {_safe_text(o)}; {o.final}"

    judge.__doc__ = f"exit 6 on {kind}, landed"
    return judge


def judge_sigint(o: Observed) -> tuple[bool, str]:
    ok = o.exit_code == ExitCode.SIGINT and o.on_ground and o.data_ok
    return ok, f"{_code(o)}; {o.ended_by}; {_safe_text(o)}; {o.final}"


def judge_pilot(o: Observed) -> tuple[bool, str]:
    """Someone else took the mode: exit 7, no setpoint and no mode request of ours after it."""
    resumed = _ours_after(o)
    ok = o.exit_code == ExitCode.PILOT and resumed == 0 and o.data_ok
    return ok, f"{_code(o)}; {o.ended_by}; after the hand-over: {resumed} of ours; {o.final}"


def judge_second_gcs_quiet(o: Observed) -> tuple[bool, str]:
    """A second GCS that only listens and reads changes nothing: the mission completes."""
    ok = o.exit_code == ExitCode.OK and o.on_ground and o.data_ok and not o.state_changing_foreign
    return ok, f"{_code(o)}; {o.final}; state-changing from the second GCS: {o.state_changing_foreign}"


def judge_hog(o: Observed) -> tuple[bool, str]:
    """Completes, or aborts by rule and lands; the streamer's timing and the longest wait for a
    setpoint at the vehicle are reported."""
    st = o.streamer
    ok = o.exit_code in (ExitCode.OK, ExitCode.ABORTED) and o.on_ground and o.data_ok
    gap = "-" if o.max_setpoint_gap_s is None else f"{o.max_setpoint_gap_s * 1000:.0f} ms"
    return ok, (
        f"{_code(o)}; {o.ended_by}; streamer: {st.get('skipped', '-')} skipped of {st.get('sent', '-')}, "
        f"latest {st.get('max_late_ms', '-')} ms; longest setpoint gap at the vehicle {gap}; "
        f"setpoints stop {_signed(o.t_last_setpoint)}; {o.final}"
    )


def judge_stall(o: Observed) -> tuple[bool, str]:
    """A stalled ground station: no stale setpoint keeps the vehicle flying. The vehicle saw a gap
    shorter than 1 s, never reached its offboard-loss failsafe, and the flight ended by rule:
    completed, or aborted by the stream's health check (exit 6)."""
    ok, text = judge_hog(o)
    gap_ok = o.max_setpoint_gap_s is not None and o.max_setpoint_gap_s < 1.0
    return ok and gap_ok and not o.failsafes, text


def judge_planner_killed(o: Observed) -> tuple[bool, str]:
    """The planning process dies in flight: the windows planned before take-off are flown, the
    mission completes, and the replanning record says which windows could not be re-solved."""
    ok = o.exit_code == ExitCode.OK and o.on_ground and o.data_ok and o.replanning is not None
    ok = ok and "failed" in o.replanning
    return ok, f"{_code(o)}; {o.replanning}; {o.final}"


DRILL_ERROR = PlannerDrillError.__name__


def judge_planner_exception(o: Observed) -> tuple[bool, str]:
    """An exception in the planning process's solve (the drill): exactly one window fails with
    the exception's message, said once in the event log, and is flown as pre-planned (never
    spliced, no re-solved record of it); the planning process survives, so every later window
    is answered (spliced, or kept for a reason of its own: late, infeasible; never failed); the
    mission completes (exit 0) and lands."""
    outcomes = [e for e in o.replan_events if "k" in e]
    failed = [e for e in outcomes if DRILL_ERROR in str(e.get("reason", ""))]
    ok = o.exit_code == ExitCode.OK and o.on_ground and o.data_ok
    if len(failed) != 1:
        why = "no window failed with the drill's exception" if not failed else f"{len(failed)} events of it"
        return False, f"{_code(o)}; {why}; {o.replanning}; {o.final}"
    k = int(failed[0]["k"])
    said_once = sum(1 for e in outcomes if int(e["k"]) == k) == 1
    kept = failed[0].get("spliced") is False and not any(w.get("name") == f"mission[{k}]" for w in o.replanned_windows)
    n = o.replan_windows
    later = sorted((e for e in outcomes if int(e["k"]) > k), key=lambda e: int(e["k"]))
    answered = [e for e in later if not str(e.get("reason", "")).startswith(("failed", "impossible"))]
    complete = n is not None and [int(e["k"]) for e in later] == list(range(k + 1, n))
    ok = ok and said_once and kept and complete and len(later) >= 1 and len(answered) == len(later)
    after = ", ".join(f"[{e['k']}] {'spliced' if e.get('spliced') else e.get('reason')}" for e in later) or "none"
    return ok, (
        f"{_code(o)}; {failed[0]['message']}; later windows: {after}; "
        f"{len(o.replanned_windows)} re-solved windows recorded; {o.final}"
    )


SHORT = frozenset({"short", "long"})
SIM_ONLY = frozenset({"sim_link"})

CASES: tuple[FaultCase, ...] = (
    FaultCase("clean", "none (the baseline)", "exit 0, landed; its tracking cost", judge_clean, profiles=SHORT),
    FaultCase(
        "telemetry_cut",
        "vehicle->GCS cut for 8 s, 2 s into the mission",
        "loss detected <= 3 s, streaming stops, exit 6; the vehicle's offboard-loss failsafe lands it",
        judge_telemetry_cut,
        Action("cut", direction="down", seconds=8.0),
        profiles=SHORT,
    ),
    FaultCase(
        "telemetry_lost",
        "vehicle->GCS cut for 70 s (past the 40 s landing wait after the land requests), 2 s into the mission",
        "streaming stops <= 4 s; exit 10 (link lost); the vehicle lands without us seeing it",
        judge_telemetry_lost,
        Action("cut", direction="down", seconds=70.0),
        settle_s=30.0,
    ),
    FaultCase(
        "setpoint_cut",
        "GCS->vehicle cut for 5 s, 2 s into the mission",
        "vehicle failsafe within COM_OF_LOSS_T + 0.2 s; no resume when the link returns",
        judge_setpoint_cut,
        Action("cut", direction="up", seconds=5.0),
        profiles=SHORT,
    ),
    FaultCase(
        "loss_10",
        "10 % loss each way, 50 +- 20 ms latency, whole flight",
        "completes (or aborts by rule) and lands; tracking cost beside the clean run's",
        judge_lossy,
        up=Impairment(0.10, 0.05, 0.02),
        at_phase="connect",
        after_s=0.0,
        down=Impairment(0.10, 0.05, 0.02),
    ),
    FaultCase(
        "loss_30",
        "30 % loss each way, 50 +- 20 ms latency, whole flight",
        "completes (or aborts by rule) and lands; tracking cost beside the clean run's",
        judge_lossy,
        up=Impairment(0.30, 0.05, 0.02),
        at_phase="connect",
        after_s=0.0,
        down=Impairment(0.30, 0.05, 0.02),
        profiles=SHORT,
    ),
    FaultCase(
        "gs_sigkill",
        "ground station SIGKILLed 2 s into the mission",
        "vehicle failsafe within COM_OF_LOSS_T + 0.3 s, lands; MCAP recovers to < 1 s before the kill",
        judge_killed,
        Action("signal", signal="SIGKILL"),
        profiles=SHORT,
    ),
    FaultCase(
        "ctrl_c",
        "SIGINT 2 s into the mission",
        "hold, land, disarm; exit 130",
        judge_sigint,
        Action("signal", signal="SIGINT"),
    ),
    FaultCase(
        "stale_odometry",
        "ODOMETRY alone stops for 2 s (heartbeat goes on), 2 s into the mission",
        "odometry watchdog: exit 6, held, landed",
        judge_abort("odometry"),
        Action("mute", direction="down", msgid=MSG_ODOMETRY, seconds=2.0),
        profiles=SHORT,
    ),
    FaultCase(
        "estimator_loss",
        "the vehicle's estimate invalid for 3 s, 2 s into the mission",
        "noticed (odometry watchdog): exit 6, landed",
        judge_abort("odometry"),
        Action("vehicle", command="estimator_loss 3"),
        vehicles=SIM_ONLY,
    ),
    FaultCase(
        "position_reset",
        "the estimate jumps 1 m east, 2 s into the mission",
        "estimator-reset watchdog: exit 6, held, landed",
        judge_abort("estimator reset"),
        Action("vehicle", command="position_reset 1.0,0,0"),
        vehicles=SIM_ONLY,
    ),
    FaultCase(
        "thrust_loss",
        "rotors give 40 % of commanded thrust, 2 s into the mission",
        "tracking watchdog: exit 6, landed",
        judge_abort("tracking"),
        Action("vehicle", command="thrust_loss 0.4"),
        vehicles=SIM_ONLY,
    ),
    FaultCase(
        "pilot_takeover",
        "the pilot's RC switch to POSCTL, 2 s into the mission",
        "exit 7, nothing of ours after the switch",
        judge_pilot,
        Action("vehicle", command="rc_mode POSCTL"),
        vehicles=SIM_ONLY,
        settle_s=3.0,
    ),
    FaultCase(
        "second_gcs",
        "QGroundControl's identity (255/190) on the link: heartbeats, parameter reads",
        "changes nothing: exit 0, landed",
        judge_second_gcs_quiet,
        Action("second_gcs"),
        at_phase="prestream",
        after_s=0.0,
    ),
    FaultCase(
        "second_gcs_mode",
        "QGroundControl's identity sets Hold (AUTO.LOITER), 2 s into the mission",
        "exit 7 (it took the mode), nothing of ours after",
        judge_pilot,
        Action("second_gcs", mode="AUTO.LOITER"),
        settle_s=3.0,
    ),
    FaultCase(
        "process_freeze",
        "the ground station frozen (SIGSTOP) for 0.5 s, 2 s into the mission",
        "no stale setpoint keeps it flying: gap < 1 s at the vehicle, no failsafe; completes or aborts by rule",
        judge_stall,
        Action("freeze", seconds=0.5),
        profiles=SHORT,
    ),
    FaultCase(
        "loop_stall",
        "a 0.5 s blocking call on the ground station's event loop, 2 s into the mission",
        "the stream's loop check stops the stream (loop silent > 0.5 s): aborts by rule, or completes",
        judge_stall,
        Action("loop_stall", seconds=0.5),
    ),
    FaultCase(
        "planner_killed",
        "the planning process SIGKILLed 1 s into a replanned mission (long_figure)",
        "the pre-planned windows are flown: exit 0; the windows not re-solved are named",
        judge_planner_killed,
        Action("kill_planner"),
        after_s=1.0,
        mission="long_figure.yaml",
        px4_mission="px4_long_figure.yaml",
    ),
    FaultCase(
        "planner_exception",
        "the planning process raises in its next window's solve (--drill planner_raise), 1 s into a "
        "replanned mission (long_figure)",
        "that window flown as pre-planned, said once (failed with the exception's message); the later "
        "windows re-solved; exit 0, landed",
        judge_planner_exception,
        Action("planner_raise"),
        after_s=1.0,
        mission="long_figure.yaml",
        px4_mission="px4_long_figure.yaml",
    ),
    FaultCase(
        "cpu_hog",
        "2 busy processes beside the ground station from take-off on",
        "completes (or aborts by rule), streamer timing reported",
        judge_hog,
        Action("hog", count=2),
        at_phase="takeoff",
        after_s=0.0,
    ),
)


def select(profile: str, vehicle: str, names: tuple[str, ...] = ()) -> list[FaultCase]:
    """The cases of ``profile`` that ``vehicle`` can show (all of them when names are given)."""
    known = {c.name for c in CASES}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown case(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    if names:
        return [c for c in CASES if c.name in names and vehicle in c.vehicles]
    return [c for c in CASES if profile in c.profiles and vehicle in c.vehicles]
