"""The mission state machine: one flight from disarmed on the ground to disarmed on the ground.

    CONNECT -> CHECK -> PLAN -> CONFIRM -> PIN -> PRESTREAM -> ARM -> OFFBOARD
            -> TAKEOFF -> MISSION -> LAND -> LANDING -> DONE

- CHECK reads only: heartbeat, fresh odometry, battery, system status, landed, home, the failsafe
  parameters (COM_OF_LOSS_T, COM_OBL_RC_ACT, NAV_RCL_ACT) and PX4's limits (MPC_XY_VEL_MAX,
  MPC_Z_VEL_MAX_UP/DN, MPC_TILTMAX_AIR, MC_*RATE_MAX).
- PLAN is complete and offline before anything that changes the vehicle's state is sent: the plan
  (``groundstation.missionplan``) is checked against the mission's limits AND PX4's; a plan
  outside them is refused (exit 4), never clamped.
- PIN sets the failsafe parameters to the mission's values, each confirmed by PX4's echo.
- PRESTREAM streams the plan's first setpoint >= ``timing.prestream_s`` (PX4 wants >= 1 s), ARM
  retries PX4's early TEMPORARILY_REJECTED, OFFBOARD waits for the real (second) ACK and the
  HEARTBEAT; the plan clock starts at the OFFBOARD acceptance.
- LAND flies the plan's landing segment in OFFBOARD, LANDING hands over to AUTO.LAND and waits for
  landed + disarmed.

Interruptions: a safety trip (``groundstation.safety``) or a first Ctrl-C holds (AUTO.LOITER)
then lands; a second Ctrl-C lands at once; someone else taking the mode away (pilot RC, another
GCS) ends the mission: streaming stops, OFFBOARD is never asked for again, exit 7. Cancellation
always leaves the vehicle landing and the logs closed.

Structured concurrency: every task of a flight (the link's HEARTBEAT and TIMESYNC loops, the
event-loop heartbeat for the streamer, the status line, the safety monitor, the nominal flight,
each recovery stage and each wait for an interruption) is a child of ONE ``asyncio.TaskGroup``
opened by ``MissionRunner.run``. Whatever ends the flight (the plan done, an interruption, a
Ctrl-C, a MissionFailure, a bug raising in any task, the run itself being cancelled), the group's
body ends in the same ``finally``: ``_make_safe`` (AUTO.LAND commanded if we armed it and it is
still armed, the streamer stopped and joined), then every remaining child is cancelled, so the
group can only exit with nothing left running. The caller (``groundstation.cli``) closes the
recorder after ``run`` returns or raises.

Frames: the plan is in the mission frame (ENU, origin at take-off height above the origin's ground
point, x along the reference heading); ``groundstation.missionplan.MissionFrame`` maps it to PX4's local frame in ENU, and
``wire.setpoint_enu_to_ned`` (in the streamer) to NED.
"""

from __future__ import annotations

import asyncio
import enum
import gc
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from groundstation import wire
from groundstation.commands import CommandError, Commands, ParamError
from groundstation.link import GCSIdentity, Link, LinkError
from groundstation.safety import SafetyLimits, SafetyMonitor, Trip
from groundstation.streamer import LoopHealth, Streamer, StreamerConfig


class ExitCode(enum.IntEnum):
    OK = 0
    USAGE = 2
    CONFIG = 3
    INFEASIBLE = 4
    VEHICLE_CHECK = 5
    ABORTED = 6
    PILOT = 7
    BAD_FILE = 8
    SIGINT = 130


class Phase(str, enum.Enum):
    CONNECT = "connect"
    CHECK = "check"
    PLAN = "plan"
    CONFIRM = "confirm"
    PIN = "pin_params"
    PRESTREAM = "prestream"
    ARM = "arm"
    OFFBOARD = "offboard"
    TAKEOFF = "takeoff"
    MISSION = "mission"
    LAND = "land"
    LANDING = "landing"          # AUTO.LAND, waiting for landed + disarmed
    DONE = "done"
    HOLD = "abort_hold"
    ABORT_LAND = "abort_land"
    PILOT = "ended_by_pilot"
    FAILED = "failed"


class MissionFailure(Exception):
    """The mission stops before flight, or ends, with an exit code and a one-line reason."""

    def __init__(self, exit_code: ExitCode, message: str):
        super().__init__(message)
        self.exit_code = ExitCode(exit_code)


# PX4 parameters read (never written) for the feasibility check.
PX4_LIMIT_PARAMS = ("MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN", "MPC_TILTMAX_AIR",
                    "MC_YAWRATE_MAX", "MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MPC_THR_MIN",
                    "MPC_THR_MAX", "MPC_THR_HOVER")

MIN_BATTERY_FRACTION = 0.3     # refuse a take-off below 30 % (when the vehicle reports it)


# --------------------------------------------------------------------------------------------
# Planning for this vehicle (offline, in a worker thread)
# --------------------------------------------------------------------------------------------

def plan_for_vehicle(mission, px4_params: dict, start=None, start_yaw: float = 0.0):
    """The whole flight's Plan, refused (exit 4) unless feasible for the mission's limits AND for
    the limits PX4 itself enforces (its parameters as read from the vehicle). Never clamped."""
    from groundstation.missionplan import plan_mission
    from planner.feasibility import VehicleLimits, check
    from planner.plan import PlanError

    try:
        plan, report = plan_mission(mission, start=start, start_yaw=start_yaw)
    except PlanError as exc:
        # groundstation.missionplan.PenaltyRefused carries its own code: 3 for a checkpoint that
        # does not fit the mission, 8 for a missing one, 4 for a penalty out of its domain.
        raise MissionFailure(ExitCode(getattr(exc, "exit_code", ExitCode.INFEASIBLE)), str(exc)) from None
    if not report.ok:
        raise MissionFailure(ExitCode.INFEASIBLE, f"plan infeasible: {report.first_violation()}")
    if plan.diagnostics.penalty_in_domain is False:
        raise MissionFailure(ExitCode.INFEASIBLE, "the learned penalty's input left its training domain")
    if px4_params:
        px4 = VehicleLimits.from_px4_params(px4_params)
        rep = check(plan, px4, dt=mission.trajectory.dt_s)
        if not rep.ok:
            raise MissionFailure(ExitCode.INFEASIBLE,
                                 f"plan exceeds the vehicle's own limits (PX4 parameters): {rep.first_violation()}")
    return plan, report


# --------------------------------------------------------------------------------------------
# Options, results, console
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FlightOptions:
    """How to reach the vehicle and how patient to be (not part of the mission file)."""

    url: str
    identity: GCSIdentity = GCSIdentity()
    target_sysid: int | None = None
    target_compid: int | None = None      # None: the mission's link.target_compid
    connect_timeout_s: float = 20.0
    ready_timeout_s: float = 30.0         # PX4: health checks pass ~4-5 s after boot
    arm_deadline_s: float = 15.0
    offboard_deadline_s: float = 3.0
    land_timeout_s: float = 40.0
    hold_s: float = 2.0                   # abort: hold this long before landing
    private_dialect: str = "auto"         # auto | on | off
    confirm: Callable[[str], bool] | None = None   # typed confirmation before arming (fly)
    status_period_s: float = 0.5          # terminal status line at ~2 Hz
    sock: object = None                   # an already bound UDP socket to adopt (rehearse)


@dataclass
class MissionResult:
    exit_code: ExitCode
    phase: Phase
    reason: str
    transitions: list = field(default_factory=list)
    streamer: dict = field(default_factory=dict)
    link: dict = field(default_factory=dict)
    tracking: dict = field(default_factory=dict)
    failsafe_params: dict = field(default_factory=dict)
    px4_limits: dict = field(default_factory=dict)


class Console:
    """Terminal output: transitions as lines, the ~2 Hz status overwriting itself on a TTY."""

    def __init__(self, stream=None, quiet: bool = False):
        self.stream = stream or sys.stdout
        self.quiet = quiet
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._status_shown = False

    def line(self, text: str) -> None:
        if self.quiet:
            return
        if self._status_shown and self.tty:
            self.stream.write("\r\x1b[K")
        self._status_shown = False
        self.stream.write(text + "\n")
        self.stream.flush()

    def status(self, text: str) -> None:
        if self.quiet:
            return
        if self.tty:
            self.stream.write("\r\x1b[K" + text)
            self._status_shown = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


class GcPauses:
    """gc callback: the longest garbage-collection pause (every thread waits for it)."""

    def __init__(self):
        self.max_s = 0.0
        self.count = 0
        self._t = None

    def reset(self) -> None:
        self.max_s, self.count = 0.0, 0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t = time.perf_counter()
        elif self._t is not None:
            self.max_s = max(self.max_s, time.perf_counter() - self._t)
            self.count += 1
            self._t = None


class _NoRecorder:
    """Used only when the caller passes no recorder (unit use); the CLI always records."""

    def __getattr__(self, name):
        return lambda *a, **k: None


# --------------------------------------------------------------------------------------------
# The runner
# --------------------------------------------------------------------------------------------

class MissionRunner:
    """Flies one mission over one link. ``plan_fn(mission, px4_params, start, start_yaw) -> (plan,
    report)`` must be pure and offline (it runs in a worker thread, the event loop stays free)."""

    def __init__(self, mission, options: FlightOptions, *, plan_fn=plan_for_vehicle, recorder=None,
                 console: Console | None = None):
        self.mission = mission
        self.opt = options
        self.plan_fn = plan_fn
        self.rec = recorder if recorder is not None else _NoRecorder()
        self.console = console or Console()
        self.phase = Phase.CONNECT
        self.result = MissionResult(ExitCode.OK, Phase.CONNECT, "")
        self.link: Link | None = None
        self.cmd: Commands | None = None
        self.streamer: Streamer | None = None
        self.safety: SafetyMonitor | None = None
        self.loop_health = LoopHealth()
        self.plan = None
        self.report = None
        self.frame = None                           # groundstation.missionplan.MissionFrame
        self.replanner = None                       # groundstation.replanning.FlightReplanner
        self.t_plan0: float | None = None           # monotonic time of plan time t_start
        self._in_control = False                    # we armed it and it is ours to land
        self._interrupt: asyncio.Queue = asyncio.Queue()
        self._sigint_count = 0
        self._track_sq = 0.0
        self._track_n = 0
        self._track_max = 0.0
        self.gc_pauses = GcPauses()
        self._tg: asyncio.TaskGroup | None = None
        self._children: list[asyncio.Task] = []

    # ------------------------------------------------------------------------------------------
    # Logging helpers
    # ------------------------------------------------------------------------------------------
    def _transition(self, phase: Phase, detail: str = "") -> None:
        prev = self.phase
        self.phase = phase
        t = time.monotonic()
        self.result.transitions.append({"t": t, "from": prev.value, "to": phase.value, "detail": detail})
        self.rec.record_event("transition", f"{prev.value} -> {phase.value}" + (f": {detail}" if detail else ""),
                              source="mission", data={"from": prev.value, "to": phase.value, "detail": detail}, t=t)
        self.console.line(f"[{phase.value:>14}] {detail}".rstrip())

    def _event(self, kind: str, payload: dict) -> None:
        self.rec.record_event("info", kind, source="mission", data=_jsonable(payload))

    def _fault(self, reason: str) -> None:
        self.rec.record_event("fault", reason, level="error", source="mission", data={"phase": self.phase.value})

    def _operator(self, what: str) -> None:
        self.rec.record_event("operator", what, level="warning", source="operator")

    def interrupt(self, kind: str, reason: str) -> None:
        """Thread-safe entry for interruptions (signals, safety, streamer)."""
        self._interrupt.put_nowait((kind, reason))

    def on_sigint(self) -> None:
        self._sigint_count += 1
        self._operator(f"Ctrl-C #{self._sigint_count}")
        self.interrupt("sigint", f"Ctrl-C #{self._sigint_count}")

    # ------------------------------------------------------------------------------------------
    async def run(self) -> MissionResult:
        res = self.result
        gc.callbacks.append(self.gc_pauses)
        try:
            async with asyncio.TaskGroup() as tg:
                self._tg = tg
                compid = self.opt.target_compid if self.opt.target_compid is not None else \
                    self.mission.link.target_compid
                async with Link(self.opt.url, self.opt.identity, target_system=self.opt.target_sysid,
                                target_component=compid, sock=self.opt.sock, task_group=tg) as link:
                    self.link = link
                    self.cmd = Commands(link, on_event=self._event)
                    # Every message the link counts (stats.rx_by_type) is recorded, one for one.
                    link.on_receive.append(self.rec.record_mavlink_in)
                    link.subscribe(self._on_message)
                    link.on_send.append(self.rec.record_mavlink_out)
                    link.on_statustext(self._on_statustext)
                    try:
                        self._spawn(self.loop_health.run(), "loop-health")
                        self._spawn(self._status_loop(), "status")
                        await self._supervise()
                    finally:
                        # Reached however the body ends, cancellation and a failing child included
                        # (the group cancels this body then): the vehicle is left safe first,
                        # then nothing of the flight is left running.
                        try:
                            await self._make_safe()
                        finally:
                            if self.replanner is not None:
                                self.replanner.close()
                            self._cancel_children()
        except BaseException as exc:        # noqa: BLE001 - unwrapped below, the rest re-raised
            failure = _find_exception(exc, MissionFailure)
            link_error = _find_exception(exc, LinkError)
            if failure is not None:
                self._fail(failure.exit_code, str(failure))
            elif link_error is not None:
                self._fail(ExitCode.VEHICLE_CHECK, str(link_error))
            else:
                raise
        finally:
            gc.callbacks.remove(self.gc_pauses)
            self._tg = None
            if self.link is not None:
                # Counted after the link has closed: every message counted is a recorded one, up
                # to the last datagram (taken earlier, the summary missed the final ones).
                res.link = self._link_summary()
        if self.streamer is not None:
            res.streamer = self._streamer_summary()
        if self._track_n:
            res.tracking = {"rms_m": math.sqrt(self._track_sq / self._track_n), "max_m": self._track_max,
                            "samples": self._track_n}
        res.phase = self.phase
        return res

    def _streamer_summary(self) -> dict:
        s = self.streamer.stats
        return {"sent": s.sent, "sent_by_type": dict(sorted(s.sent_by_type.items())),
                "send_failed": s.send_failed, "skipped": s.skipped, "stalls": s.stalls,
                "max_late_ms": round(s.max_late_s * 1e3, 3), "rate_hz": round(s.rate(), 2),
                "stop_reason": s.stop_reason, "gc_max_pause_ms": round(self.gc_pauses.max_s * 1e3, 2),
                "gc_collections": self.gc_pauses.count}

    # ------------------------------------------------------------------------------------------
    # Tasks: all children of the flight's TaskGroup
    # ------------------------------------------------------------------------------------------
    def _spawn(self, coro, name: str) -> asyncio.Task:
        """A task of this flight, in its TaskGroup (an exception in it ends the flight, safely)."""
        task = self._tg.create_task(coro, name=name)
        self._children.append(task)
        return task

    def _cancel_children(self) -> None:
        """Cancel every child still running (the helpers run forever): the group then exits."""
        for task in self._children:
            if not task.done():
                task.cancel()
        self._children.clear()

    async def _cancel_and_wait(self, task: asyncio.Task) -> None:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    async def _until_interrupt(self, task: asyncio.Task):
        """Wait for ``task`` to finish or for an interruption, whichever comes first: returns None
        when the task finished (its result is then read by the caller), else (kind, reason)."""
        get = self._spawn(self._interrupt.get(), "interrupt-wait")
        try:
            done, _ = await asyncio.wait({task, get}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            if not get.done():
                await self._cancel_and_wait(get)
        if get in done and not get.cancelled():
            item = get.result()
            if task in done:
                # Both at once: the task has ended, the interruption is not lost.
                self._interrupt.put_nowait(item)
                return None
            return item
        return None

    def _fail(self, code: ExitCode, reason: str) -> None:
        self.result.exit_code = code
        self.result.reason = reason
        self._fault(reason)
        self._transition(Phase.FAILED, reason)

    # ------------------------------------------------------------------------------------------
    async def _supervise(self) -> None:
        """Run the nominal flight; an interruption cancels it and the matching recovery runs."""
        fly = self._spawn(self._nominal(), "mission")
        while True:
            got = await self._until_interrupt(fly)
            if got is None:
                fly.result()          # re-raises MissionFailure
                return
            kind, reason = got
            if kind == "sigint" and not self._in_control:
                await self._cancel_and_wait(fly)
                await self._stop_streaming("operator Ctrl-C before flight")
                raise MissionFailure(ExitCode.SIGINT, f"{reason}: stopped before take-off")
            if kind == "safety" and not self._in_control:
                continue              # the monitor only trips in flight; ignore strays
            await self._cancel_and_wait(fly)
            await self._recover(kind, reason)
            return

    async def _recover(self, kind: str, reason: str) -> None:
        """Hold then land (safety trip, first Ctrl-C), land at once (second Ctrl-C), or hand over
        (pilot). The pilot may take over at any point of a recovery, and then it is theirs."""
        res = self.result
        if kind == "pilot":
            await self._hand_over(reason)
            return
        code = ExitCode.SIGINT if kind == "sigint" else ExitCode.ABORTED
        res.exit_code, res.reason = code, reason
        if kind != "sigint":
            self._fault(reason)
        hold_only = kind != "sigint" and self.mission.safety.abort_action != "land"
        stage = "land" if (kind == "sigint" and self._sigint_count >= 2) else "hold"
        task = self._spawn(self._hold(reason) if stage == "hold" else
                           self._land_and_wait(Phase.ABORT_LAND, reason), f"recover-{stage}")
        while True:
            got = await self._until_interrupt(task)
            if got is None:
                task.result()                 # MissionFailure propagates
                if stage == "hold" and hold_only:
                    self._in_control = False
                    self._transition(Phase.DONE, "holding in AUTO.LOITER (abort_action: hold); land it manually")
                    return
                if stage == "hold":
                    stage = "land"
                    task = self._spawn(self._land_and_wait(Phase.ABORT_LAND, reason), "recover-land")
                    continue
                return
            k, r = got
            if k == "pilot":
                await self._cancel_and_wait(task)
                await self._hand_over(r)
                return
            if k == "sigint" and stage == "hold":
                await self._cancel_and_wait(task)
                stage = "land"
                self._transition(Phase.ABORT_LAND, f"{r}: landing at once")
                task = self._spawn(self._land_and_wait(Phase.ABORT_LAND, r), "recover-land")
            elif k == "sigint":
                self.console.line("               already landing (a forced disarm is `groundstation kill URL`)")
            # other trips while recovering: the recovery in progress is the answer

    async def _hand_over(self, reason: str) -> None:
        """Someone else has the vehicle: stop streaming, never ask for OFFBOARD again, exit 7."""
        await self._stop_streaming(reason)
        self._in_control = False
        self.safety_off()
        self.result.exit_code, self.result.reason = ExitCode.PILOT, reason
        self._fault(reason)
        self._transition(Phase.PILOT, reason + "; streaming stopped, OFFBOARD will not be requested again")

    # ------------------------------------------------------------------------------------------
    # Nominal flight
    # ------------------------------------------------------------------------------------------
    async def _nominal(self) -> None:
        m = self.mission
        link = self.link
        self._transition(Phase.CONNECT, f"{link.url} as {self.opt.identity.sysid}/{self.opt.identity.compid}")
        if not await link.wait_heartbeat(self.opt.connect_timeout_s):
            raise MissionFailure(ExitCode.VEHICLE_CHECK,
                                 f"no heartbeat from the vehicle within {self.opt.connect_timeout_s:g} s on {link.url}")
        hb = link.state.heartbeat
        self._event("connected", {"sysid": link.target_system, "compid": link.target_component,
                                  "mode": hb.mode_label, "system_status": hb.system_status})

        self._transition(Phase.CHECK, f"vehicle {link.target_system}/{link.target_component}, "
                                      f"mode {hb.mode_label}")
        px4_limits, failsafe_now, reset0 = await self._check()

        self._transition(Phase.PLAN, f"planning ({m.trajectory.planner}) against the mission's and PX4's limits")
        from groundstation.missionplan import mission_frame
        odo = link.state.odometry
        self.frame = mission_frame(m, odo.p, odo.yaw)
        start = self.frame.position_to_mission(odo.p)
        start_yaw = self.frame.yaw_to_mission(odo.yaw)
        self.plan, self.report = await asyncio.to_thread(self.plan_fn, m, px4_limits, start, start_yaw)
        self._record_plan()
        if m.trajectory.planner == "dynamics_aware":
            # Windows re-solved in flight from the measured odometry (compiled now, before arming).
            self.replanner = await asyncio.to_thread(self._make_replanner, px4_limits,
                                                     asyncio.get_running_loop())
        start_local = self.frame.reference_to_local(self.plan.setpoint(self.plan.t_start))
        self._event("frame", {"origin": list(self.frame.origin), "heading": self.frame.heading})
        # Planning took a while: the vehicle must still be as checked.
        again = self._check_reasons(time.monotonic())
        if again:
            raise MissionFailure(ExitCode.VEHICLE_CHECK, "vehicle no longer ready: " + "; ".join(again))
        self.console.line(f"               plan: {self.plan.duration:.1f} s, segments "
                          f"{', '.join(s.name for s in self.plan.segments)}")

        if self.opt.confirm is not None:
            self._transition(Phase.CONFIRM, "waiting for the operator's confirmation")
            ok = await _in_daemon_thread(self.opt.confirm,
                                         f"ARM and fly '{m.name}' ({self.plan.duration:.0f} s) on {link.url}?")
            self._operator(f"confirmation {'given' if ok else 'refused'}")
            if not ok:
                raise MissionFailure(ExitCode.VEHICLE_CHECK, "the operator did not confirm")

        # ---- from here on the vehicle's state changes ------------------------------------------
        self._transition(Phase.PIN, ", ".join(f"{n}={v}" for n, v in m.failsafe.px4_params()))
        await self._pin_params(failsafe_now)

        # Everything allocated so far (planner, JAX, codecs) goes to the permanent generation: a
        # full collection in flight then walks only what the flight allocates, not the whole
        # heap (a stop-the-world pause the streamer thread would feel).
        t_gc = time.monotonic()
        gc.collect()
        gc.freeze()
        gc_s = time.monotonic() - t_gc
        # That collection held the event loop (a heap full of freshly compiled planner programs:
        # seen past the streamer's 0.5 s loop-silence limit with a cold compile cache on a loaded
        # machine): let the loop beat again before the streamer starts, or its first health check
        # reads this deliberate pause as a dead loop and stops the stream for good.
        await asyncio.sleep(2 * self.loop_health.period)
        self._event("gc_before_flight", {"seconds": round(gc_s, 4)})
        self.gc_pauses.reset()          # count the pauses of the flight only
        self._transition(Phase.PRESTREAM, f"{m.timing.prestream_s:g} s of setpoints at {m.stream.rate_hz:g} Hz")
        self._start_streamer(start_local)
        await asyncio.sleep(m.timing.prestream_s)
        if not self.streamer.running:
            raise MissionFailure(ExitCode.VEHICLE_CHECK, f"streamer stopped: {self.streamer.stats.stop_reason}")

        self._transition(Phase.ARM, "arming")
        self._in_control = True
        try:
            out = await self.cmd.arm(deadline_s=self.opt.arm_deadline_s)
        except CommandError as exc:
            self._in_control = False
            await self._stop_streaming("arming refused")
            raise MissionFailure(ExitCode.VEHICLE_CHECK, str(exc)) from None
        self._event("armed", {"attempts": out.attempts})
        # Watch the link and estimator from arming on.
        self.safety.reset_at_check = reset0
        self.safety.watch_link = True

        self._transition(Phase.OFFBOARD, "requesting OFFBOARD")
        self.safety.expected_modes = None    # the switch itself changes the mode
        out = await self.cmd.set_mode(wire.PX4Mode.OFFBOARD, deadline_s=self.opt.offboard_deadline_s)
        if not out.accepted:
            await self._disarm_on_ground("OFFBOARD refused")
            raise MissionFailure(ExitCode.VEHICLE_CHECK,
                                 f"OFFBOARD refused: {out.result.name if out.result is not None else 'no ACK'}"
                                 f" (ACKs {list(out.acks)})")
        self.t_plan0 = time.monotonic()
        self.streamer.set_program(self._plan_program())
        if not await self._wait_mode({wire.PX4Mode.OFFBOARD.custom_mode}, 3.0):
            raise MissionFailure(ExitCode.ABORTED, "OFFBOARD accepted but the heartbeat never showed it")
        self.safety.expected_modes = frozenset({wire.PX4Mode.OFFBOARD.custom_mode})
        self.safety.expect_armed = self.link.state.armed     # the heartbeat showing OFFBOARD shows it armed
        self.safety.watch_fence = True

        # ---- fly the plan: phases follow the plan's segments ------------------------------------
        plan = self.plan
        while True:
            t_plan = self._t_plan()
            if t_plan >= plan.t_end:
                break
            name = plan.segment_at(t_plan).name
            want = Phase.TAKEOFF if name == "takeoff" else Phase.LAND if name == "land" else Phase.MISSION
            if want != self.phase or (want == Phase.MISSION and name != getattr(self, "_segname", None)):
                self._transition(want, name)
            self._segname = name
            if self.replanner is not None:
                self.replanner.tick()           # never blocks: the solve runs in a worker
            await asyncio.sleep(0.05)
        if self.replanner is not None:
            self.replanner.close()
            self._event("replanning", self.replanner.summary())
        await self._land_and_wait(Phase.LANDING, "plan complete")

    # ------------------------------------------------------------------------------------------
    async def _check(self):
        """Read-only checks; returns (px4 limits dict, failsafe params now, odometry reset counter)."""
        link, m, opt = self.link, self.mission, self.opt
        st = link.state
        t_end = time.monotonic() + opt.ready_timeout_s
        # Information requests (read-only): AUTOPILOT_VERSION (dialect) and HOME_POSITION.
        for msg_id in (148, 242):
            await self.cmd.request_message(msg_id)
        reasons: list[str] = []
        while True:
            now = time.monotonic()
            reasons = self._check_reasons(now)
            if not reasons:
                break
            if now > t_end:
                raise MissionFailure(ExitCode.VEHICLE_CHECK, "vehicle not ready: " + "; ".join(reasons))
            if st.home is None and int(now * 2) % 4 == 0:
                await self.cmd.request_message(242)
            await asyncio.sleep(0.25)
        try:
            names = [n for n, _ in m.failsafe.px4_params()]
            fs = await self.cmd.read_params(names)
            lim = await self.cmd.read_params(PX4_LIMIT_PARAMS)
        except ParamError as exc:
            raise MissionFailure(ExitCode.VEHICLE_CHECK, str(exc)) from None
        px4_limits = {n: p.value for n, p in lim.items()}
        self.result.px4_limits = dict(px4_limits)
        self.result.failsafe_params = {n: p.value for n, p in fs.items()}
        self._event("params_read", {"failsafe": self.result.failsafe_params, "limits": px4_limits})
        await self._decide_dialect()
        return px4_limits, fs, st.odometry.reset_counter

    def _check_reasons(self, now: float) -> list[str]:
        m = self.mission
        return readiness_reasons(self.link.state, now, m.safety.heartbeat_timeout_s,
                                 m.safety.odometry_max_age_s)

    async def _decide_dialect(self) -> None:
        pref = self.opt.private_dialect
        if pref == "auto":
            pref = self.mission.link.sim_link_dialect
        if pref == "on":
            self._private = True
        elif pref == "off":
            self._private = False
        else:
            self._private = await vehicle_understands_private_dialect(self.cmd)
        self._event("dialect", {"private": self._private})

    async def _pin_params(self, now_values) -> None:
        for name, value in self.mission.failsafe.px4_params():
            cur = now_values[name]
            same = (cur.value == value) if isinstance(value, int) else \
                float(np.float32(cur.value)) == float(np.float32(value))
            if same:
                continue
            try:
                p = await self.cmd.set_param(name, value, param_type=cur.param_type)
            except ParamError as exc:
                raise MissionFailure(ExitCode.VEHICLE_CHECK, f"cannot pin failsafe: {exc}") from None
            self.result.failsafe_params[name] = p.value
            self._event("param_pinned", {"name": name, "from": cur.value, "to": p.value})

    def _start_streamer(self, start_local: np.ndarray) -> None:
        hold = _hold_setpoint(start_local)
        t_start = self.plan.t_start

        def on_stop(reason: str) -> None:
            self.rec.record_event("info" if not reason.startswith("unhealthy") else "fault",
                                  f"streamer stopped: {reason}", source="streamer",
                                  level="info" if not reason.startswith("unhealthy") else "error")
            if reason.startswith("unhealthy"):
                loop.call_soon_threadsafe(self.interrupt, "safety", f"streamer stopped: {reason}")

        loop = asyncio.get_running_loop()
        self.safety = SafetyMonitor(
            self.link.state, SafetyLimits(self.mission.safety.heartbeat_timeout_s,
                                          self.mission.safety.odometry_max_age_s),
            fence=self.mission.geofence, to_mission=self._to_mission, on_trip=self._on_trip)
        self.safety.setpoint_probe = self._setpoint_probe
        self._spawn(self.safety.run(), "safety")
        self.streamer = Streamer(
            self.link, StreamerConfig(self.mission.stream.rate_hz, send_private=self._private),
            lambda now: (t_start, hold),
            health=[self.loop_health.check, self.safety.alive],
            on_sent=self._on_setpoint_sent, on_stop=on_stop)
        self.streamer.start()

    def _on_setpoint_sent(self, t, t_plan, seq, r, ned, lateness) -> None:
        self.rec.record_setpoint(t, t_plan, r, ned, seq=seq, lateness=lateness, type_mask=0)

    def _on_message(self, msg, t) -> None:
        if msg.get_type() == "ODOMETRY":
            o = self.link.state.odometry
            if o is not None and o.t_recv == t:
                self.rec.record_odometry(t, o.time_usec * 1e-6, o.p, o.v, o.yaw, q_wxyz=o.q, w_body=o.w)

    def _record_plan(self) -> None:
        plan = self.plan
        times, refs = plan.sample(0.05)
        self.rec.record_plan(time.monotonic(), times, refs, kind="plan", name="plan",
                             method=plan.diagnostics.method, diagnostics=plan.diagnostics)
        for seg in plan.segments:
            if seg.waypoints is not None:
                t_seg = times[(times >= seg.t0) & (times <= seg.t1)]
                self.rec.record_plan(time.monotonic(), t_seg, plan.evaluate(t_seg), kind="window",
                                     name=seg.name, method=seg.method, waypoints=seg.waypoints,
                                     diagnostics=seg.diagnostics)

    def _setpoint_probe(self):
        last = self.streamer.last_setpoint if self.streamer is not None else None
        if last is None or self.t_plan0 is None:
            return None
        _, t_plan, r = last
        seg = self.plan.segment_at(t_plan).name
        return r[0:3], seg.startswith("mission")

    def _plan_program(self):
        fixed, frame, t0 = self.plan, self.frame, self.t_plan0
        # With in-flight replanning the plan is read from the LivePlan at every setpoint (one
        # attribute read: the old or the new Plan, never a mixture; a swap only ever replaces a
        # window that starts in the future).
        live = self.replanner.live if self.replanner is not None else None

        def program(now: float):
            plan = live.plan if live is not None else fixed
            t_plan = plan.t_start + (now - t0)
            return t_plan, frame.reference_to_local(plan.setpoint(t_plan))
        return program

    def _make_replanner(self, px4_limits: dict, loop):
        """The flight's groundstation.replanning.FlightReplanner (runs in a worker thread): the
        offline plan's penalty and model, the mission's limits AND PX4's, warmed up."""
        from groundstation.missionplan import dynamics_aware_setup, mission_limits
        from groundstation.replanning import FlightReplanner, LivePlan
        from planner.feasibility import VehicleLimits

        limits = mission_limits(self.mission)
        if px4_limits:
            limits = limits.intersect(VehicleLimits.from_px4_params(px4_limits))

        def notify(text: str) -> None:
            loop.call_soon_threadsafe(self.console.line, "               " + text)

        rp = FlightReplanner(self.mission, dynamics_aware_setup(self.mission), LivePlan(self.plan),
                             frame=self.frame, limits=limits, t_plan_fn=self._t_plan,
                             odometry_fn=lambda: self.link.state.odometry, recorder=self.rec,
                             notify=notify)
        self._event("replanner_ready", {"windows": rp.n_windows, "warmup_s": rp.warmup(),
                                        "lead_s": rp.config.lead_s, "guard_s": rp.config.guard_s})
        return rp

    def _to_mission(self, p_local):
        """(mission-frame position, height above the origin's ground) for the fence checks."""
        p = self.frame.position_to_mission(p_local)
        return p, float(p[2]) + self.mission.frame.takeoff_height_m

    def _t_plan(self) -> float:
        return self.plan.t_start + (time.monotonic() - self.t_plan0)

    def _on_trip(self, trip: Trip) -> None:
        self.interrupt("pilot" if trip.is_mode_taken else "safety", trip.reason)

    def safety_off(self) -> None:
        if self.safety is not None:
            self.safety.expect_armed = False
            self.safety.expected_modes = None
            self.safety.watch_fence = False
            self.safety.watch_link = False

    def _on_statustext(self, text) -> None:
        # (the recorder derives STATUSTEXT events from the raw messages itself)
        if text.severity <= 4:
            self.console.line(f"               vehicle: {text.text}")

    # ------------------------------------------------------------------------------------------
    # Recovery pieces
    # ------------------------------------------------------------------------------------------
    async def _wait_mode(self, modes: set[int], timeout: float) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            hb = self.link.state.heartbeat
            if hb is not None and hb.custom_mode in modes:
                return True
            await asyncio.sleep(0.05)
        return False

    async def _hold(self, reason: str) -> None:
        """AUTO.LOITER for ``hold_s`` (streaming a hold setpoint until PX4 has switched)."""
        self._transition(Phase.HOLD, reason)
        loiter = wire.PX4Mode.AUTO_LOITER.custom_mode
        if self.safety is not None:
            self.safety.watch_fence = False
            self.safety.expected_modes = None
        if self.streamer is not None and self.streamer.running and self.streamer.last_setpoint is not None:
            _, t_plan, r = self.streamer.last_setpoint
            hold = _hold_setpoint(r)
            self.streamer.set_program(lambda now: (t_plan, hold))
        try:
            out = await self.cmd.set_mode(wire.PX4Mode.AUTO_LOITER)
            ok = out.accepted and await self._wait_mode({loiter}, 3.0)
        except Exception:
            ok = False
        if ok:
            await self._stop_streaming("holding in AUTO.LOITER")
            if self.safety is not None:
                self.safety.expected_modes = frozenset({loiter})
        await asyncio.sleep(self.opt.hold_s)

    async def _land_and_wait(self, phase: Phase, reason: str) -> None:
        """AUTO.LAND, then wait for landed + disarmed (disarm on the ground if PX4 does not)."""
        if self.phase != phase:
            self._transition(phase, reason)
        land = wire.PX4Mode.AUTO_LAND.custom_mode
        if self.safety is not None:
            self.safety.watch_fence = False
            self.safety.expected_modes = None
            self.safety.expect_armed = False      # landing ends in a disarm
        accepted = False
        for _ in range(3):
            try:
                out = await self.cmd.land()
            except Exception:
                out = None
            if out is not None and out.accepted and await self._wait_mode({land}, 3.0):
                accepted = True
                break
            if not self.link.state.armed:
                break
        await self._stop_streaming("landing in AUTO.LAND" if accepted else "land not confirmed")
        if not accepted and self.link.state.armed:
            # No confirmation (link down?): with the stream stopped PX4's pinned offboard-loss
            # failsafe (COM_OBL_RC_ACT) lands it.
            self.console.line("               AUTO.LAND not confirmed: PX4's offboard-loss failsafe takes over")
        if self.safety is not None:
            self.safety.expected_modes = frozenset({land}) if accepted else None
        t_end = time.monotonic() + self.opt.land_timeout_s
        landed_since = None
        while time.monotonic() < t_end:
            st = self.link.state
            if not st.armed and st.heartbeat is not None and time.monotonic() - st.heartbeat.t_recv < 2.0:
                if st.landed_state in (wire.LandedState.ON_GROUND, wire.LandedState.UNDEFINED):
                    break
            if st.landed_state == wire.LandedState.ON_GROUND:
                landed_since = landed_since or time.monotonic()
                if time.monotonic() - landed_since > 5.0 and st.armed:
                    await self.cmd.disarm()
            await asyncio.sleep(0.1)
        else:
            self.safety_off()
            raise MissionFailure(ExitCode.ABORTED, f"not landed and disarmed within {self.opt.land_timeout_s:g} s")
        self.safety_off()
        self._in_control = False
        self._transition(Phase.DONE, "landed and disarmed")

    async def _disarm_on_ground(self, reason: str) -> None:
        await self._stop_streaming(reason)
        try:
            await self.cmd.disarm()
        except Exception:
            pass
        self._in_control = False

    async def _stop_streaming(self, reason: str) -> None:
        s = self.streamer
        if s is not None and s.running:
            s.stop(reason)
            await s.wait()
            self._event("streaming_stopped", {"reason": reason, "sent": s.stats.sent})

    async def _make_safe(self) -> None:
        """Whatever happened (cancellation, a bug), leave the vehicle landing and nothing streaming."""
        try:
            if self._in_control and self.link is not None and self.link.state.armed:
                self.console.line("               leaving the vehicle safe: AUTO.LAND")
                try:
                    await asyncio.shield(asyncio.wait_for(self.cmd.land(), 3.0))
                except BaseException:
                    pass
        finally:
            if self.streamer is not None and self.streamer.running:
                self.streamer.stop("mission ended")
                self.streamer.join(1.0)

    # ------------------------------------------------------------------------------------------
    async def _status_loop(self) -> None:
        while True:
            await asyncio.sleep(self.opt.status_period_s)
            line = self.status_line()
            if line:
                self.console.status(line)

    def status_line(self) -> str | None:
        if self.link is None or self.streamer is None:
            return None
        st = self.link.state
        now = time.monotonic()
        s = self.streamer
        err = float("nan")
        if s.last_setpoint is not None and st.odometry is not None and self.t_plan0 is not None:
            err = float(np.linalg.norm(s.last_setpoint[2][0:3] - st.odometry.p))
            if math.isfinite(err):
                self._track_sq += err * err
                self._track_n += 1
                self._track_max = max(self._track_max, err)
        tp = self._t_plan() if self.t_plan0 is not None else None
        mode = st.heartbeat.mode_label if st.heartbeat else "?"
        rtt = self.link.timesync.rtt_s
        t_txt = "     -" if tp is None else f"{tp:6.2f}"
        e_txt = "    -" if not math.isfinite(err) else f"{err:5.2f}"
        return (f"  {self.phase.value:<10} t={t_txt}s mode={mode:<11} err={e_txt}m "
                f"sp={s.stats.rate():5.1f}Hz skip={s.stats.skipped} link={self.link.stats.link_quality() * 100:5.1f}% "
                f"hb={st.heartbeat_age(now):.1f}s rtt={'-' if rtt is None else f'{rtt * 1e3:.1f}ms'}")

    def _link_summary(self) -> dict:
        ls = self.link.stats
        ts = self.link.timesync
        return {"rx_messages": ls.rx_messages, "tx_messages": ls.tx_messages, "tx_dropped": ls.tx_dropped,
                "rx_by_type": dict(sorted(ls.rx_by_type.items())),
                "tx_by_type": dict(sorted(ls.tx_by_type.items())),
                "rx_other_source": ls.rx_other_source, "rx_other_autopilot": ls.rx_other_autopilot,
                "target_component": self.link.target_component,
                "seq_lost": ls.seq_lost, "link_quality": ls.link_quality(),
                "timesync_rtt_ms": None if ts.rtt_s is None else ts.rtt_s * 1e3,
                "timesync_offset_ms": None if ts.offset_ns is None else ts.offset_ns * 1e-6}


def readiness_reasons(st, now: float, heartbeat_timeout_s: float = 3.0,
                      odometry_max_age_s: float = 0.3) -> list[str]:
    """Why the vehicle is not ready for a take-off (empty: ready). Pure, on a VehicleState."""
    r = []
    hb = st.heartbeat
    if hb is None or now - hb.t_recv > heartbeat_timeout_s:
        r.append("no recent heartbeat")
    else:
        if hb.armed:
            r.append("vehicle already armed")
        if hb.system_status in (wire.SystemStatus.CRITICAL, wire.SystemStatus.EMERGENCY):
            r.append(f"system status {wire.SystemStatus(hb.system_status).name}")
        elif hb.system_status != wire.SystemStatus.STANDBY:
            r.append(f"system status {_status_name(hb.system_status)} (health checks not passed)")
    if st.odometry is None:
        r.append("no odometry")
    elif now - st.odometry.t_recv > odometry_max_age_s:
        r.append(f"odometry {now - st.odometry.t_recv:.2f} s old")
    if st.landed_state != wire.LandedState.ON_GROUND:
        r.append(f"landed state {_landed_name(st.landed_state)} (must be ON_GROUND)")
    if st.home is None:
        r.append("no home position")
    b = st.battery
    if b is not None and not math.isnan(b.remaining) and b.remaining < MIN_BATTERY_FRACTION:
        r.append(f"battery {b.remaining * 100:.0f} % < {MIN_BATTERY_FRACTION * 100:.0f} %")
    return r


@dataclass(frozen=True)
class CheckReport:
    """The result of ``groundstation check`` (either backend)."""

    backend: str
    url: str
    ok: bool
    reasons: tuple[str, ...]
    facts: tuple[tuple[str, object], ...]

    def to_dict(self) -> dict:
        return {"backend": self.backend, "url": self.url, "ok": self.ok, "reasons": list(self.reasons),
                **{k: _jsonable(v) for k, v in self.facts}}

    def text(self) -> str:
        lines = [f"{self.backend} check of {self.url}: {'READY' if self.ok else 'NOT READY'}"]
        lines += [f"  {k:<22} {v}" for k, v in self.facts]
        lines += [f"  not ready: {r}" for r in self.reasons]
        return "\n".join(lines)


async def native_check(url: str, *, timeout_s: float = 20.0, identity: GCSIdentity = GCSIdentity(),
                       heartbeat_timeout_s: float = 3.0, odometry_max_age_s: float = 0.3) -> CheckReport:
    """Preflight checks over our own link, read-only (requests, parameter reads, heartbeats)."""
    facts: list = []
    try:
        async with Link(url, identity) as link:
            cmd = Commands(link)
            if not await link.wait_heartbeat(timeout_s):
                return CheckReport("native", url, False, (f"no heartbeat within {timeout_s:g} s",), ())
            for msg_id in (148, 242):
                await cmd.request_message(msg_id)
            t_end = time.monotonic() + timeout_s
            while True:
                reasons = readiness_reasons(link.state, time.monotonic(), heartbeat_timeout_s, odometry_max_age_s)
                if not reasons or time.monotonic() > t_end:
                    break
                await asyncio.sleep(0.25)
            st = link.state
            hb = st.heartbeat
            facts += [("sysid/compid", f"{link.target_system}/{link.target_component}"),
                      ("mode", hb.mode_label), ("armed", hb.armed),
                      ("system_status", _status_name(hb.system_status)),
                      ("landed_state", _landed_name(st.landed_state))]
            if st.odometry is not None:
                facts.append(("position_enu_m", [round(float(x), 3) for x in st.odometry.p]))
            if st.battery is not None:
                facts.append(("battery", f"{st.battery.voltage_v:.2f} V, {st.battery.remaining * 100:.0f} %"))
            if st.home is not None:
                facts.append(("home", f"{st.home.lat_deg:.7f}, {st.home.lon_deg:.7f}, {st.home.alt_m:.2f} m"))
            if st.autopilot_version is not None:
                facts.append(("autopilot_version", st.autopilot_version.version_str))
            for name in ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_RCL_ACT"):
                try:
                    facts.append((name, (await cmd.read_param(name)).value))
                except ParamError as exc:
                    reasons.append(str(exc))
            if link.timesync.rtt_s is not None:
                facts.append(("timesync_rtt_ms", round(link.timesync.rtt_s * 1e3, 3)))
            return CheckReport("native", url, not reasons, tuple(reasons), tuple(facts))
    except LinkError as exc:
        return CheckReport("native", url, False, (str(exc),), ())


def _hold_setpoint(r) -> np.ndarray:
    """A copy of the 14-value reference r holding its position and yaw (velocity, acceleration,
    jerk and yaw rate zero)."""
    hold = np.array(r, dtype=float)
    hold[3:12] = 0.0
    hold[13] = 0.0
    return hold


def _landed_name(v: int) -> str:
    try:
        return wire.LandedState(v).name
    except ValueError:
        return str(v)


async def vehicle_understands_private_dialect(cmd: Commands) -> bool:
    """Whether the vehicle reads GS_SETPOINT_JERK / GS_SETPOINT_SEQ: it announces it with the
    read-only INT32 parameter ``GS_DIALECT`` = 1 (PX4 has no such parameter and does not answer)."""
    try:
        p = await cmd.read_param(DIALECT_PARAM, timeout=0.3, retries=1)
    except ParamError:
        return False
    return p.value == 1


DIALECT_PARAM = "GS_DIALECT"


async def _in_daemon_thread(fn, *args):
    """Run a blocking call (the operator's typed confirmation) in a daemon thread: unlike
    ``asyncio.to_thread`` a Ctrl-C does not have to wait for the operator to press Enter."""
    loop = asyncio.get_running_loop()
    fut = loop.create_future()

    def run():
        try:
            res = fn(*args)
        except BaseException as exc:       # noqa: BLE001 - handed to the awaiting task
            loop.call_soon_threadsafe(lambda: fut.done() or fut.set_exception(exc))
        else:
            loop.call_soon_threadsafe(lambda: fut.done() or fut.set_result(res))

    import threading
    threading.Thread(target=run, daemon=True, name="confirm").start()
    return await fut


def _find_exception(exc: BaseException, kind: type):
    """The first exception of ``kind`` in ``exc`` or, for a TaskGroup's ExceptionGroup, inside it."""
    if isinstance(exc, kind):
        return exc
    if isinstance(exc, BaseExceptionGroup):
        for sub in exc.exceptions:
            found = _find_exception(sub, kind)
            if found is not None:
                return found
    return None


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, enum.Enum):
        return obj.value
    return obj


def _status_name(s: int) -> str:
    try:
        return wire.SystemStatus(s).name
    except ValueError:
        return str(s)
