"""The mission state machine: one flight from disarmed on the ground to disarmed on the ground.

    CONNECT -> CHECK -> PLAN -> CONFIRM -> PIN -> PRESTREAM -> ARM -> OFFBOARD
            -> TAKEOFF -> MISSION -> LAND -> LANDING -> DONE

``MissionRunner._nominal`` is that list: one ``_phase_xxx`` method per phase (TAKEOFF, MISSION and
LAND are one method, ``_phase_fly_plan``: the phase follows the plan's segment at t_plan).

- CHECK reads only: heartbeat, fresh odometry, battery, system status, landed, home
  (``groundstation.vehicle.preflight.readiness_reasons``), the failsafe parameters (COM_OF_LOSS_T,
  COM_OBL_RC_ACT, NAV_RCL_ACT) and PX4's limits (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN,
  MPC_TILTMAX_AIR, MC_*RATE_MAX).
- PLAN is complete and offline before anything that changes the vehicle's state is sent: the plan
  (``groundstation.flight.planning.plan_for_vehicle``) is checked against the mission's limits AND
  PX4's; a plan outside them is refused (exit 4), never clamped.
- PIN sets the failsafe parameters to the mission's values, each confirmed by PX4's echo.
- PRESTREAM streams the plan's first setpoint >= ``timing.prestream_s`` (PX4 wants >= 1 s), ARM
  retries PX4's early TEMPORARILY_REJECTED, OFFBOARD waits for the real (second) ACK and the
  HEARTBEAT; the plan clock starts at the OFFBOARD acceptance, less the part of PX4's spool-up
  already run since arming (``planner.takeoff``: the take-off holds through spool-up and ramp).
- LAND flies the plan's landing segment in OFFBOARD, LANDING hands over to AUTO.LAND and waits for
  landed + disarmed.

Interruptions: a safety trip (``groundstation.flight.safety``) or a first Ctrl-C holds (AUTO.LOITER)
then lands; a second Ctrl-C lands at once; someone else taking the mode away (pilot RC, another
GCS) ends the mission: streaming stops, OFFBOARD is never asked for again, exit 7. Cancellation
always leaves the vehicle landing and the logs closed. The safe-state path itself (hold, land,
disarm, hand over, make safe) is ``groundstation.flight.recovery.SafeState``.

Structured concurrency: every task of a flight (the link's HEARTBEAT and TIMESYNC loops, the
event-loop heartbeat for the streamer, the status line, the safety monitor, the nominal flight,
each recovery stage and each wait for an interruption) is a child of ONE ``asyncio.TaskGroup``
opened by ``MissionRunner.run``. Whatever ends the flight (the plan done, an interruption, a
Ctrl-C, a MissionFailure, a bug raising in any task, the run itself being cancelled), the group's
body ends in the same ``finally``: ``SafeState.make_safe`` (AUTO.LAND commanded if we armed it and
it is still armed, the streamer stopped and joined), then every remaining child is cancelled, so
the group can only exit with nothing left running. The caller (``groundstation.cli``) closes the
recorder after ``run`` returns or raises.

Frames: the plan is in the mission frame (ENU, origin at take-off height above the origin's ground
point, x along the reference heading); ``groundstation.flight.planning.MissionFrame`` maps it to
PX4's local frame in ENU, and ``wire.setpoint_enu_to_ned`` (in the streamer) to NED.
"""

from __future__ import annotations

import asyncio
import gc
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from groundstation import wire
from groundstation.exit_codes import ExitCode
from groundstation.flight.console import Console
from groundstation.flight.cpu_meter import CpuMeter
from groundstation.flight.phases import Journal, MissionFailure, MissionResult, Phase
from groundstation.flight.recovery import FlightTasks, SafeState, hold_setpoint
from groundstation.flight.safety import SafetyLimits, SafetyMonitor, Trip
from groundstation.flight.streamer import GcPauses, LoopHealth, Streamer, StreamerConfig
from groundstation.vehicle.commands import CommandError, Commands, Param, ParamError
from groundstation.vehicle.link import GCSIdentity, Link, LinkError
from groundstation.vehicle.preflight import INFO_MESSAGES, readiness_reasons, vehicle_understands_private_dialect
from planner.takeoff import PX4_TAKEOFF_PARAMS, TakeoffRamp

# PX4 parameters read (never written) for the feasibility check and the take-off's shape.
PX4_LIMIT_PARAMS = (
    "MPC_XY_VEL_MAX",
    "MPC_Z_VEL_MAX_DN",
    "MPC_TILTMAX_AIR",
    "MC_YAWRATE_MAX",
    "MC_ROLLRATE_MAX",
    "MC_PITCHRATE_MAX",
    "MPC_THR_MIN",
    "MPC_THR_MAX",
    "MPC_THR_HOVER",
    *PX4_TAKEOFF_PARAMS,
)

HOME_POSITION = 242  # the message id re-requested while CHECK waits for a home


# --------------------------------------------------------------------------------------------
# Options and what CHECK found
# --------------------------------------------------------------------------------------------


# A vehicle clock slower than this fraction of ours is said (PX4 SITL ran at 0.44-0.99 x on a busy
# 2-core machine; transport jitter moves the 5 s figure by well under 1 %).
VEHICLE_CLOCK_SLOW = 0.95
# The take-off point may move this much between planning and arming (the estimate's wander on the
# ground: tens of centimetres on SIH); more and the flight stops before take-off.
ANCHOR_MAX_M = 0.5
# The plan's path is drawn again (3D views) when the take-off point moved this much at arming;
# less is within the odometry's noise on the ground (sim_link: 1 cm per axis, moves of 2-4 cm).
REDRAW_PLAN_M = 0.05
#: --arm-at-boot-s: the hold gives up when no ATTITUDE came for this long (PX4 sends it at 50 Hz+)
BOOT_HOLD_SILENCE_S = 1.0


@dataclass(frozen=True)
class FlightOptions:
    """How to reach the vehicle and how patient to be (not part of the mission file)."""

    url: str
    identity: GCSIdentity = GCSIdentity()
    target_sysid: int | None = None
    target_compid: int | None = None  # None: the mission's link.target_compid
    connect_timeout_s: float = 20.0
    ready_timeout_s: float = 30.0  # PX4: health checks pass ~4-5 s after boot
    arm_deadline_s: float = 15.0
    offboard_deadline_s: float = 3.0
    land_timeout_s: float = 40.0
    hold_s: float = 2.0  # abort: hold this long before landing
    private_dialect: str = "auto"  # auto | on | off
    confirm: Callable[[str], bool] | None = None  # typed confirmation before arming (fly)
    status_period_s: float = 0.5  # terminal status line at ~2 Hz
    sock: object = None  # an already bound UDP socket to adopt (rehearse)
    signing: object = None  # wire.signing.SigningConfig: sign all we send (--signing-key)
    #: paired experiments on a simulator whose sensor noise repeats with its boot clock (PX4 SIH
    #: seeds its noise once, srand(1234)): hold before PRESTREAM until the vehicle's boot clock
    #: reads this many seconds, so that every flight meets the same noise at the same mission
    #: time (``fly --arm-at-boot-s``; None: no hold)
    arm_at_boot_s: float | None = None


@dataclass(frozen=True)
class CheckedVehicle:
    """What the read-only CHECK found: PX4's limits (planning), the failsafe parameters as they are
    now (PIN sets only those that differ), the estimator's reset counter (a change in flight trips)."""

    px4_limits: dict[str, float]
    failsafe_now: dict[str, Param]
    odometry_resets: int  # VehicleState.odometry_resets at the check: later ones are judged


class _NoRecorder:
    """Used only when the caller passes no recorder (unit use, bench/recorder.py's flight without
    recording); the CLI always records. Every method is a no-op; its attributes are those a
    recorder has before it starts."""

    t0 = None  # read as a value (the flight-time origin), not called

    def __getattr__(self, name):
        return lambda *a, **k: None


# --------------------------------------------------------------------------------------------
# The runner
# --------------------------------------------------------------------------------------------


class MissionRunner:
    """Flies one mission over one link. ``plan_fn(mission, px4_params, start, start_yaw, progress=)
    -> (plan, report)`` must be pure and offline (it runs in a worker thread, the event loop stays
    free; ``progress(line)`` is its per-window line for the console); default
    ``groundstation.flight.planning.plan_for_vehicle``."""

    def __init__(self, mission, options: FlightOptions, *, plan_fn=None, recorder=None, console: Console | None = None):
        if plan_fn is None:
            # Imported here: the planner's modules stay out of ``import groundstation.cli``.
            from groundstation.flight.planning import plan_for_vehicle as plan_fn
        self.mission = mission
        self.opt = options
        self.plan_fn = plan_fn
        self.rec = recorder if recorder is not None else _NoRecorder()
        self.console = console or Console()
        self.journal = Journal(self.rec, self.console)
        self.result: MissionResult = self.journal.result
        self.link: Link | None = None
        self.cmd: Commands | None = None
        self.safe: SafeState | None = None  # from the link's opening on
        self.streamer: Streamer | None = None
        self.safety: SafetyMonitor | None = None
        self.loop_health = LoopHealth()
        self.plan = None
        self.report = None
        self.frame = None  # groundstation.flight.planning.MissionFrame
        self.replanner = None  # groundstation.flight.replanner.FlightReplanner
        self.cpu = CpuMeter()  # from OFFBOARD to the plan's end (or the flight's end)
        self.t_plan0: float | None = None  # monotonic time of plan time t_start
        self.t_armed: float | None = None  # monotonic time of the ARM ACK
        self._private = False  # the vehicle reads the private setpoint dialect
        self._segname: str | None = None  # the plan segment being flown
        self._interrupt: asyncio.Queue = asyncio.Queue()
        self._sigint_count = 0
        self._track_sq = 0.0
        self._track_n = 0
        self._track_max = 0.0
        self.gc_pauses = GcPauses()
        self._tg: asyncio.TaskGroup | None = None
        self._children: list[asyncio.Task] = []
        self._clock_warned = False
        self._pinned: list[Param] = []  # failsafe parameters changed by PIN, with their old values

    @property
    def phase(self) -> Phase:
        return self.journal.phase

    # ------------------------------------------------------------------------------------------
    # Interruptions
    # ------------------------------------------------------------------------------------------
    def interrupt(self, kind: str, reason: str) -> None:
        """Thread-safe entry for interruptions (signals, safety, streamer)."""
        self._interrupt.put_nowait((kind, reason))

    def on_sigint(self) -> None:
        self._sigint_count += 1
        self.journal.operator(f"Ctrl-C #{self._sigint_count}")
        self.interrupt("sigint", f"Ctrl-C #{self._sigint_count}")

    # ------------------------------------------------------------------------------------------
    async def run(self) -> MissionResult:
        res = self.result
        gc.callbacks.append(self.gc_pauses)
        try:
            async with asyncio.TaskGroup() as tg:
                self._tg = tg
                compid = (
                    self.opt.target_compid if self.opt.target_compid is not None else self.mission.link.target_compid
                )
                async with Link(
                    self.opt.url,
                    self.opt.identity,
                    target_system=self.opt.target_sysid,
                    target_component=compid,
                    sock=self.opt.sock,
                    task_group=tg,
                    signing=self.opt.signing,
                ) as link:
                    self.link = link
                    self.cmd = Commands(link, on_event=self.journal.event)
                    self.safe = SafeState(
                        self.cmd,
                        link.state,
                        self.journal,
                        hold_s=self.opt.hold_s,
                        land_timeout_s=self.opt.land_timeout_s,
                        heartbeat_timeout_s=self.mission.safety.heartbeat_timeout_s,
                    )
                    # Every message the link counts (stats.rx_by_type) is recorded, one for one.
                    link.on_receive.append(self.rec.record_mavlink_in)
                    link.record_raw = self.rec.record_mavlink_raw  # what nothing here reads
                    link.subscribe(self._on_message, ("ODOMETRY",))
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
                            await self.safe.make_safe()
                            await self._restore_pinned()
                        finally:
                            if self.cpu.started and not self.result.cpu:
                                self._report_cpu("OFFBOARD to the flight's end (cut short)")
                            if self.replanner is not None:
                                self.replanner.close()
                            self._cancel_children()
        except BaseException as exc:  # unwrapped below, the rest re-raised
            failure = _find_exception(exc, MissionFailure)
            link_error = _find_exception(exc, LinkError)
            if failure is not None:
                self.journal.fail(failure.exit_code, str(failure))
            elif link_error is not None:
                self.journal.fail(ExitCode.VEHICLE_CHECK, str(link_error))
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
            res.tracking = {
                "rms_m": math.sqrt(self._track_sq / self._track_n),
                "max_m": self._track_max,
                "samples": self._track_n,
            }
        res.phase = self.phase
        return res

    async def _restore_pinned(self) -> None:
        """Put back the failsafe parameters PIN changed, once the vehicle is disarmed (an armed
        vehicle keeps the mission's failsafes: they are what protects it now). Says which, and what
        could not be restored; never changes the flight's outcome."""
        if not self._pinned:
            return
        pinned, self._pinned = self._pinned, []
        names = ", ".join(f"{p.name}={p.value:g}" for p in pinned)
        if self.link.state.armed:
            text = f"failsafe parameters left as pinned (vehicle still armed); its own values were {names}"
            self.result.params_restored = {"restored": [], "left": [p.name for p in pinned], "reason": "armed"}
            self.journal.fault(text)
            self.journal.console.line(f"               {text}")
            return
        done, failed = [], []
        for p in pinned:
            try:
                got = await asyncio.wait_for(self.cmd.set_param(p.name, p.value, param_type=p.param_type), 10.0)
                done.append(f"{got.name}={got.value:g}")
            except (ParamError, TimeoutError, LinkError, OSError) as exc:
                failed.append(f"{p.name} (wanted {p.value:g}: {exc})")
        self.result.params_restored = {"restored": done, "failed": failed}
        if done:
            self.journal.event("params_restored", {"restored": done})
            self.journal.console.line(f"               failsafe parameters restored: {', '.join(done)}")
        if failed:
            text = "failsafe parameters NOT restored: " + "; ".join(failed)
            self.journal.fault(text)
            self.journal.console.line(f"               {text}")

    def _streamer_summary(self) -> dict:
        s = self.streamer.stats
        return {
            "sent": s.sent,
            "sent_by_type": dict(sorted(s.sent_by_type.items())),
            "send_failed": s.send_failed,
            "skipped": s.skipped,
            "stalls": s.stalls,
            "max_late_ms": round(s.max_late_s * 1e3, 3),
            "rate_hz": round(s.rate(), 2),
            "stop_reason": s.stop_reason,
            "thread_priority": s.priority,
            "sender": s.sender,
            "sender_dropped": s.sender_dropped,
            "replaced": s.replaced,
            "replace_too_late": s.replace_too_late,
            "gc_max_pause_ms": round(self.gc_pauses.max_s * 1e3, 2),
            "gc_collections": self.gc_pauses.count,
        }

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

    def _tasks(self) -> FlightTasks:
        return FlightTasks(self._spawn, self._until_interrupt, self._cancel_and_wait)

    # ------------------------------------------------------------------------------------------
    async def _supervise(self) -> None:
        """Run the nominal flight; an interruption cancels it and the matching recovery runs."""
        fly = self._spawn(self._nominal(), "mission")
        while True:
            got = await self._until_interrupt(fly)
            if got is None:
                fly.result()  # re-raises MissionFailure
                return
            kind, reason = got
            if kind == "sigint" and not self.safe.in_control:
                await self._cancel_and_wait(fly)
                await self.safe.stop_streaming("operator Ctrl-C before flight")
                raise MissionFailure(ExitCode.SIGINT, f"{reason}: stopped before take-off")
            if kind == "safety" and not self.safe.in_control:
                continue  # the monitor only trips in flight; ignore strays
            await self._cancel_and_wait(fly)
            await self.safe.recover(
                kind,
                reason,
                tasks=self._tasks(),
                sigint_count=self._sigint_count,
                abort_action=self.mission.safety.abort_action,
            )
            return

    # ------------------------------------------------------------------------------------------
    # The nominal flight: one method per phase
    # ------------------------------------------------------------------------------------------
    async def _nominal(self) -> None:
        await self._phase_connect()
        checked = await self._phase_check()
        start_local = await self._phase_plan(checked)
        await self._phase_confirm()
        if self.opt.arm_at_boot_s is not None:
            self._boot_clock_reachable(self.opt.arm_at_boot_s)  # before PIN: a refusal changes nothing
        # ---- from here on the vehicle's state changes ------------------------------------------
        await self._phase_pin(checked)
        await self._phase_prestream(start_local)
        await self._phase_arm(checked)
        await self._phase_offboard()
        await self._phase_fly_plan()
        await self._phase_landing()

    async def _phase_connect(self) -> None:
        """CONNECT: the vehicle's first heartbeat within ``connect_timeout_s``."""
        link = self.link
        self.journal.transition(Phase.CONNECT, f"{link.url} as {self.opt.identity.sysid}/{self.opt.identity.compid}")
        if not await link.wait_heartbeat(self.opt.connect_timeout_s):
            others = link.stats.rx_other_systems
            heard = (
                f"; heard only system {', '.join(str(k) for k in sorted(others))}, and the mission flies "
                f"system {link.target_system} (link.target_sysid): is this the right vehicle?"
                if others and link.target_system is not None
                else ""
            )
            if link.stats.rx_foreign_peer:
                heard += (
                    f"; {link.stats.rx_foreign_peer} datagrams came from addresses other than {link.url}'s "
                    "peer and were not read"
                )
            raise MissionFailure(
                ExitCode.VEHICLE_CHECK,
                f"no heartbeat from the vehicle within {self.opt.connect_timeout_s:g} s on {link.url}{heard}",
            )
        hb = link.state.heartbeat
        self.journal.event(
            "connected",
            {
                "sysid": link.target_system,
                "compid": link.target_component,
                "mode": hb.mode_label,
                "system_status": hb.system_status,
            },
        )

    async def _phase_check(self) -> CheckedVehicle:
        """CHECK, read-only: ready for a take-off within ``ready_timeout_s``, then the failsafe
        parameters, PX4's limits and the dialect."""
        link, m = self.link, self.mission
        st = link.state
        self.journal.transition(
            Phase.CHECK, f"vehicle {link.target_system}/{link.target_component}, mode {st.heartbeat.mode_label}"
        )
        t_end = time.monotonic() + self.opt.ready_timeout_s
        # Information requests (read-only): AUTOPILOT_VERSION (dialect) and HOME_POSITION.
        for msg_id in INFO_MESSAGES:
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
                await self.cmd.request_message(HOME_POSITION)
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
        self.journal.event("params_read", {"failsafe": self.result.failsafe_params, "limits": px4_limits})
        await self._decide_dialect()
        return CheckedVehicle(px4_limits, fs, st.odometry_resets)

    async def _phase_plan(self, checked: CheckedVehicle) -> np.ndarray:
        """PLAN, offline in a worker thread, from where the vehicle stands; returns the plan's
        first setpoint in PX4's local frame (ENU), the one PRESTREAM streams."""
        from groundstation.flight.planning import mission_frame

        m, link = self.mission, self.link
        self.journal.transition(Phase.PLAN, f"planning ({m.trajectory.planner}) against the mission's and PX4's limits")
        odo = link.state.odometry
        self.frame = mission_frame(m, odo.p, odo.yaw)
        start = self.frame.position_to_mission(odo.p)
        start_yaw = self.frame.yaw_to_mission(odo.yaw)
        self.plan, self.report = await asyncio.to_thread(
            self.plan_fn, m, checked.px4_limits, start, start_yaw, progress=self._plan_progress
        )
        self._record_plan()
        note = self.plan.segments[0].note
        if note:
            self.console.line("               " + note)
            self.journal.event("takeoff_plan", {"note": note})
        if m.trajectory.planner == "dynamics_aware":
            # Windows re-solved in flight from the measured odometry (compiled now, before arming).
            self.replanner = await asyncio.to_thread(
                self._make_replanner, checked.px4_limits, asyncio.get_running_loop()
            )
        start_local = self.frame.reference_to_local(self.plan.setpoint(self.plan.t_start))
        self.journal.event("frame", {"origin": list(self.frame.origin), "heading": self.frame.heading})
        # Planning took a while: the vehicle must still be as checked.
        again = self._check_reasons(time.monotonic())
        if again:
            raise MissionFailure(ExitCode.VEHICLE_CHECK, "vehicle no longer ready: " + "; ".join(again))
        self.console.line(
            f"               plan: {self.plan.duration:.1f} s, segments {', '.join(s.name for s in self.plan.segments)}"
        )
        return start_local

    async def _phase_confirm(self) -> None:
        """CONFIRM (``fly`` without --yes): the operator's typed confirmation before anything is sent."""
        if self.opt.confirm is None:
            return
        self.journal.transition(Phase.CONFIRM, "waiting for the operator's confirmation")
        ok = await _in_daemon_thread(
            self.opt.confirm, f"ARM and fly '{self.mission.name}' ({self.plan.duration:.0f} s) on {self.link.url}?"
        )
        self.journal.operator(f"confirmation {'given' if ok else 'refused'}")
        if not ok:
            raise MissionFailure(ExitCode.VEHICLE_CHECK, "the operator did not confirm")

    async def _phase_pin(self, checked: CheckedVehicle) -> None:
        """PIN: the failsafe parameters set to the mission's values, each confirmed by PX4's echo."""
        self.journal.transition(Phase.PIN, ", ".join(f"{n}={v}" for n, v in self.mission.failsafe.px4_params()))
        for name, value in self.mission.failsafe.px4_params():
            cur = checked.failsafe_now[name]
            same = (
                (cur.value == value)
                if isinstance(value, int)
                else float(np.float32(cur.value)) == float(np.float32(value))
            )
            if same:
                continue
            try:
                p = await self.cmd.set_param(name, value, param_type=cur.param_type)
            except ParamError as exc:
                # The set may have reached the vehicle with only its echo lost (fault matrix, 30 %
                # loss: NAV_RCL_ACT was left at 3): put the vehicle's own value back all the same.
                self._pinned.append(cur)
                raise MissionFailure(ExitCode.VEHICLE_CHECK, f"cannot pin failsafe: {exc}") from None
            self.result.failsafe_params[name] = p.value
            self._pinned.append(cur)  # the vehicle's own value, put back once it is disarmed
            self.journal.event("param_pinned", {"name": name, "from": cur.value, "to": p.value})

    async def _phase_prestream(self, start_local: np.ndarray) -> None:
        """PRESTREAM: the plan's first setpoint for ``timing.prestream_s`` (PX4 wants >= 1 s of
        setpoints before it accepts OFFBOARD), after a garbage collection the flight will not feel."""
        m = self.mission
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
        self.journal.event("gc_before_flight", {"seconds": round(gc_s, 4)})
        if self.opt.arm_at_boot_s is not None:
            await self._hold_for_boot_clock(self.opt.arm_at_boot_s)
        self.gc_pauses.reset()  # count the pauses of the flight only
        self.journal.transition(Phase.PRESTREAM, f"{m.timing.prestream_s:g} s of setpoints at {m.stream.rate_hz:g} Hz")
        self._start_streamer(start_local)
        await asyncio.sleep(m.timing.prestream_s)
        if not self.streamer.running:
            raise MissionFailure(ExitCode.VEHICLE_CHECK, f"streamer stopped: {self.streamer.stats.stop_reason}")

    def _vehicle_boot_s(self) -> tuple[float, float] | None:
        """(the vehicle's boot clock now, the age of what it rests on) in s: its last ATTITUDE's
        time_boot_ms carried forward by our clock since it arrived (PX4 SITL's clock runs ~0.7 %
        slow: milliseconds here)."""
        att = self.link.state.attitude if self.link is not None else None
        if att is None:
            return None
        age = time.monotonic() - att.t_recv
        return att.time_boot_ms / 1000.0 + age, age

    def _boot_clock_reachable(self, target_s: float) -> float:
        """The vehicle's boot clock now, if it has not yet passed ``target_s``; else MissionFailure."""
        clock = self._vehicle_boot_s()
        if clock is None:
            raise MissionFailure(
                ExitCode.VEHICLE_CHECK, "--arm-at-boot-s: the vehicle sends no ATTITUDE (no boot clock)"
            )
        now = clock[0]
        if now > target_s:
            raise MissionFailure(
                ExitCode.USAGE,
                f"--arm-at-boot-s {target_s:g}: the vehicle's boot clock already reads {now:.1f} s (choose a later time)",
            )
        return now

    async def _hold_for_boot_clock(self, target_s: float) -> None:
        """Wait, sending nothing, until the vehicle's boot clock reads ``target_s`` (FlightOptions.
        arm_at_boot_s). Already past it: the flight stops before anything is streamed (a paired
        flight at another boot time would meet other sensor noise and silently bias the pair)."""
        now = self._boot_clock_reachable(target_s)
        self.console.line(f"holding until the vehicle's boot clock reads {target_s:g} s (now {now:.1f} s)")
        while True:
            now, silent = self._vehicle_boot_s()
            if silent > BOOT_HOLD_SILENCE_S:
                raise MissionFailure(
                    ExitCode.VEHICLE_CHECK, f"the vehicle fell silent ({silent:.1f} s) while holding for its boot clock"
                )
            if now >= target_s:
                break
            await asyncio.sleep(min(0.05, target_s - now))
        self.journal.event("boot_clock_hold", {"target_s": target_s, "reached_s": round(now, 3)})

    async def _phase_arm(self, checked: CheckedVehicle) -> None:
        """ARM (PX4's early TEMPORARILY_REJECTED retried until ``arm_deadline_s``); from here the
        vehicle is ours to land, and the link and estimator are watched."""
        self.journal.transition(Phase.ARM, "arming")
        self.safe.in_control = True
        try:
            out = await self.cmd.arm(deadline_s=self.opt.arm_deadline_s)
        except CommandError as exc:
            self.safe.in_control = False
            await self.safe.stop_streaming("arming refused")
            raise MissionFailure(ExitCode.VEHICLE_CHECK, str(exc)) from None
        self.t_armed = time.monotonic()
        self.journal.event("armed", {"attempts": out.attempts})
        self._anchor_at_arming(checked)
        # Watch the link and estimator from arming on.
        self.safety.watch_link = True

    def _anchor_at_arming(self, checked: CheckedVehicle) -> None:
        """The mission frame read again where the vehicle stands now that it is armed. On the
        ground PX4's estimate wanders (SIH: z -0.32 -> -0.40 m between two checks,
        ../shared/px4-sitl.md) and the frame was taken when the plan was made, seconds earlier.
        The plan is in mission coordinates, so a new origin moves the whole reference with the
        take-off point. A move beyond ANCHOR_MAX_M is not wander (the vehicle was carried, or the
        estimate reset): the flight stops on the ground. Estimator resets between the check and
        now are reported and no longer matter (the frame is read after them)."""
        from groundstation.flight.planning import mission_frame

        st = self.link.state
        odo = st.odometry
        old = self.frame
        new = mission_frame(self.mission, odo.p, old.heading) if self.mission.frame.origin == "takeoff_point" else old
        moved = float(np.linalg.norm(np.subtract(new.origin, old.origin)))
        if self.safety is not None:
            lim = self.mission.safety.reset_position_jump_m
            for r in st.resets_after(checked.odometry_resets) or []:
                self._on_estimator_reset(r, r.describe(lim) + " (on the ground, before the frame was read)")
            self.safety.resets_seen = st.odometry_resets
        self.result.anchor = {
            "moved_m": moved,
            "origin_at_plan": list(old.origin),
            "origin_at_arming": list(new.origin),
        }
        if moved > ANCHOR_MAX_M:
            raise MissionFailure(
                ExitCode.VEHICLE_CHECK,
                f"the take-off point moved {moved:.2f} m between planning and arming (limit {ANCHOR_MAX_M} m): "
                "not flying a plan made for another place",
            )
        self.frame = new
        if self.replanner is not None:
            self.replanner.frame = new
        # The flight's frame is the last "frame" event (postflight.flight_log reads it so).
        self.journal.event("frame", {"origin": list(new.origin), "heading": new.heading, "anchored_at_arming": moved})
        if moved >= 0.01:
            self.console.line(f"               take-off point read again at arming: moved {moved:.2f} m since planning")
        if moved >= REDRAW_PLAN_M:
            self._record_plan("plan (anchored at arming)")  # the path where it is now flown

    async def _phase_offboard(self) -> None:
        """OFFBOARD: the real (second) ACK, then the heartbeat showing it; the plan clock starts at
        the acceptance (less the spool-up already run) and the streamer switches from the first
        setpoint to the plan."""
        self.journal.transition(Phase.OFFBOARD, "requesting OFFBOARD")
        self.safety.expected_modes = None  # the switch itself changes the mode
        out = await self.cmd.set_mode(wire.PX4Mode.OFFBOARD, deadline_s=self.opt.offboard_deadline_s)
        if not out.accepted:
            await self.safe.disarm_on_ground("OFFBOARD refused")
            raise MissionFailure(
                ExitCode.VEHICLE_CHECK,
                f"OFFBOARD refused: {out.result.name if out.result is not None else 'no ACK'} (ACKs {list(out.acks)})",
            )
        # PX4's spool-up counts from arming: that much of the take-off's hold is already over
        # (planner.takeoff). The hold's setpoint is the one streamed since PRESTREAM: no jump.
        now = time.monotonic()
        lead = TakeoffRamp.from_px4_params(self.result.px4_limits or {}).clock_lead_s(now - self.t_armed)
        self.t_plan0 = now - lead
        self.journal.event("plan_clock", {"armed_for_s": now - self.t_armed, "lead_s": lead})
        self.streamer.set_program(self._plan_program())
        self.cpu.start(self._planner_pid(), self.streamer.sender_cpu_s())
        if not await self.safe.wait_mode({wire.PX4Mode.OFFBOARD.custom_mode}, 3.0):
            raise MissionFailure(ExitCode.ABORTED, "OFFBOARD accepted but the heartbeat never showed it")
        self.safety.expected_modes = frozenset({wire.PX4Mode.OFFBOARD.custom_mode})
        self.safety.expect_armed = self.link.state.armed  # the heartbeat showing OFFBOARD shows it armed
        self.safety.watch_fence = True

    async def _phase_fly_plan(self) -> None:
        """TAKEOFF -> MISSION -> LAND: the phase follows the plan's segment at t_plan (a transition
        per mission window) until the plan's end; the replanner is ticked meanwhile."""
        plan = self.plan
        while True:
            t_plan = self._t_plan()
            if t_plan >= plan.t_end:
                break
            name = plan.segment_at(t_plan).name
            want = Phase.TAKEOFF if name == "takeoff" else Phase.LAND if name == "land" else Phase.MISSION
            if want != self.phase or (want == Phase.MISSION and name != self._segname):
                self.journal.transition(want, name)
            self._segname = name
            if self.replanner is not None:
                self.replanner.tick()  # never blocks: the solve runs in a worker
            await asyncio.sleep(0.05)
        self._report_cpu("OFFBOARD to the plan's end")
        if self.replanner is not None:
            self.replanner.close()
            self.result.replanning = self.replanner.summary()
            self.journal.event("replanning", self.result.replanning)

    async def _phase_landing(self) -> None:
        """LANDING -> DONE: AUTO.LAND, then landed and disarmed."""
        await self.safe.land_and_wait(Phase.LANDING, "plan complete")

    # ------------------------------------------------------------------------------------------
    # Helpers of the phases
    # ------------------------------------------------------------------------------------------
    def _check_reasons(self, now: float) -> list[str]:
        m = self.mission
        return readiness_reasons(self.link.state, now, m.safety.heartbeat_timeout_s, m.safety.odometry_max_age_s)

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
        self.journal.event("dialect", {"private": self._private})

    def _start_streamer(self, start_local: np.ndarray) -> None:
        hold = hold_setpoint(start_local)
        t_start = self.plan.t_start

        def on_stop(reason: str) -> None:
            self.rec.record_event(
                "info" if not reason.startswith("unhealthy") else "fault",
                f"streamer stopped: {reason}",
                source="streamer",
                level="info" if not reason.startswith("unhealthy") else "error",
            )
            if reason.startswith("unhealthy"):
                loop.call_soon_threadsafe(self.interrupt, "safety", f"streamer stopped: {reason}")

        loop = asyncio.get_running_loop()
        self.safety = SafetyMonitor(
            self.link.state,
            SafetyLimits(
                self.mission.safety.heartbeat_timeout_s,
                self.mission.safety.odometry_max_age_s,
                self.mission.safety.reset_position_jump_m,
                self.mission.safety.max_tracking_error_m,
                self.mission.safety.tracking_error_hold_s,
            ),
            fence=self.mission.geofence,
            to_mission=self._to_mission,
            on_trip=self._on_trip,
            on_reset=self._on_estimator_reset,
        )
        self.safety.setpoint_probe = self._setpoint_probe
        self._spawn(self.safety.run(), "safety")
        self.streamer = Streamer(
            self.link,
            StreamerConfig(self.mission.stream.rate_hz, send_private=self._private, sender=self.mission.stream.sender),
            lambda now: (t_start, hold),
            health=[self.loop_health.check, self.safety.alive],
            on_sent=self._on_setpoint_sent,
            on_stop=on_stop,
        )
        self.safe.attach(self.streamer, self.safety)
        self.streamer.start()

    def _on_setpoint_sent(self, t, t_plan, seq, r, ned, lateness) -> None:
        self.rec.record_setpoint(t, t_plan, r, ned, seq=seq, lateness=lateness, type_mask=0)

    def _on_message(self, msg, t) -> None:
        if msg.get_type() == "ODOMETRY":
            o = self.link.state.odometry
            if o is not None and o.t_recv == t:
                self.rec.record_odometry(t, o.time_usec * 1e-6, o.p, o.v, o.yaw, q_wxyz=o.q, w_body=o.w)

    def _plan_progress(self, line: str) -> None:
        """A solved window, said from the planning thread (a line write: no state is shared)."""
        self.console.line("               " + line)

    def _record_plan(self, name: str = "plan") -> None:
        """The plan and its windows for the log, drawn where the vehicle flies them: in PX4's local
        frame (ENU), through the mission frame (the flown path is local too; the waypoints in
        each record stay in mission coordinates, as the analysis reads them)."""
        plan, frame = self.plan, self.frame
        times, refs = plan.sample(0.05)
        self.rec.record_plan(
            time.monotonic(),
            times,
            frame.reference_to_local(refs),
            kind="plan",
            name=name,
            method=plan.diagnostics.method,
            diagnostics=plan.diagnostics,
        )
        for seg in plan.segments:
            if seg.waypoints is not None:
                # The segment's ends are sums of durations: a sample on an end may differ from it
                # by an ulp, and the window must keep both ends (the analysis counts its steps).
                t_seg = times[(times >= seg.t0 - 1e-9) & (times <= seg.t1 + 1e-9)]
                self.rec.record_plan(
                    time.monotonic(),
                    t_seg,
                    frame.reference_to_local(plan.evaluate(t_seg)),
                    kind="window",
                    name=seg.name,
                    method=seg.method,
                    waypoints=seg.waypoints,
                    diagnostics=seg.diagnostics,
                )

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

        if live is not None and self.streamer is not None:
            # a swapped plan reaches the ticks the sender process already holds, too
            live.on_swap = self.streamer.reprogram

        def program(now: float):
            plan = live.plan if live is not None else fixed
            t_plan = plan.t_start + (now - t0)
            return t_plan, frame.reference_to_local(plan.setpoint(t_plan))

        return program

    def _make_replanner(self, px4_limits: dict, loop):
        """The flight's groundstation.flight.replanner.FlightReplanner: the offline plan's
        penalty and model (rebuilt from the mission in the planning process), the mission's
        limits AND PX4's, warmed up before arming. A planning process that cannot plan stops the
        mission here (exit 4): nothing has been sent to the vehicle."""
        from groundstation.flight.live_plan import LivePlan, ReplanError
        from groundstation.flight.planning import mission_limits
        from groundstation.flight.replanner import FlightReplanner
        from planner import compile_cache
        from planner.feasibility import VehicleLimits

        limits = mission_limits(self.mission)
        if px4_limits:
            limits = limits.intersect(VehicleLimits.from_px4_params(px4_limits))

        def notify(text: str) -> None:
            loop.call_soon_threadsafe(self.console.line, "               " + text)

        cache = compile_cache.enabled()
        rp = FlightReplanner(
            self.mission,
            LivePlan(self.plan),
            frame=self.frame,
            limits=limits,
            t_plan_fn=self._t_plan,
            odometry_fn=lambda: self.link.state.odometry,
            recorder=self.rec,
            notify=notify,
            compile_cache=str(cache) if cache is not None else None,
        )
        try:
            warm = rp.warmup()
        except ReplanError as exc:
            rp.close()
            raise MissionFailure(ExitCode.INFEASIBLE, str(exc)) from None
        self.journal.event(
            "replanner_ready",
            {"windows": rp.n_windows, "lead_s": rp.config.lead_s, "guard_s": rp.config.guard_s, **warm},
        )
        notify(
            f"in-flight replanning: planning process {warm['pid']} (nice {warm['nice']}), "
            f"ready in {warm['warmup_s']:.1f} s"
        )
        return rp

    def _phase_at(self, t: float | None) -> str | None:
        """The flight phase at time.monotonic() ``t`` (from the journal's transitions)."""
        if t is None:
            return None
        phase = Phase.CONNECT.value
        for tr in self.journal.result.transitions:
            if tr["t"] > t:
                break
            phase = tr["to"]
        return phase

    def _planner_pid(self) -> int | None:
        return self.replanner.worker.pid if self.replanner is not None else None

    def _report_cpu(self, span: str) -> None:
        """The flight's CPU (groundstation.flight.cpu_meter): in the result, the log, the console."""
        rep = self.cpu.report(span, self._planner_pid(), self.streamer.sender_cpu_s() if self.streamer else None)
        self.result.cpu = rep
        self.journal.event("cpu", rep)
        self.console.line("               " + CpuMeter.line(rep))

    def _to_mission(self, p_local):
        """(mission-frame position, height above the origin's ground) for the fence checks."""
        p = self.frame.position_to_mission(p_local)
        return p, float(p[2]) + self.mission.frame.takeoff_height_m

    def _t_plan(self) -> float:
        return self.plan.t_start + (time.monotonic() - self.t_plan0)

    def _on_estimator_reset(self, reset, text: str) -> None:
        """Every estimator reset after the check: in the log and on the terminal, whether it trips or not."""
        self.result.estimator_resets.append(
            {
                "t": reset.t_recv - (self.rec.t0 or reset.t_recv),  # flight time, as in the log
                "counter": [reset.counter_before, reset.counter_after],
                "moved": list(reset.moved(self.mission.safety.reset_position_jump_m)),
                "position_jump_m": reset.position_jump_m,
                "heading_jump_deg": math.degrees(reset.heading_jump_rad),
                "velocity_jump_mps": reset.velocity_jump_mps,
                "dt_s": reset.dt,
            }
        )
        self.rec.record_event("estimator_reset", text, source="safety", level="warning")
        self.console.line(f"               {text}")

    def _on_trip(self, trip: Trip) -> None:
        self.interrupt("pilot" if trip.is_mode_taken else "safety", trip.reason)

    def _on_statustext(self, text) -> None:
        # (the recorder derives STATUSTEXT events from the raw messages itself)
        if text.severity <= 4:
            self.console.line(f"               vehicle: {text.text}")

    # ------------------------------------------------------------------------------------------
    # The operator's terminal
    # ------------------------------------------------------------------------------------------
    async def _status_loop(self) -> None:
        while True:
            await asyncio.sleep(self.opt.status_period_s)
            self._check_vehicle_clock()
            line = self.status_line()
            if line:
                self.console.status(line)

    def _check_vehicle_clock(self) -> None:
        """Say so (once per slow spell) when the vehicle's clock runs slower than ours: the plan
        plays on the ground clock, so a vehicle at 0.6 x real time is asked to fly it 1.7 x faster."""
        if self.link is None:
            return
        meter = self.link.state.clock_rate
        r = meter.rate()
        if r is None:
            return
        vc = self.result.vehicle_clock
        vc["rate"] = round(r.rate, 4)
        vc["min_rate"] = round(meter.min_rate, 4)
        slow = r.rate < VEHICLE_CLOCK_SLOW
        if slow and not self._clock_warned:
            self._clock_warned = True
            vc["slow_spells"] = vc.get("slow_spells", 0) + 1
            text = (
                f"vehicle clock runs at {r.rate:.2f} x the ground station's (last {r.window_s:.0f} s): the plan "
                f"plays on the ground clock, so the vehicle flies it {1.0 / max(r.rate, 1e-3):.2f} x faster "
                "than planned (PX4 SITL is not lockstep: is the machine busy?)"
            )
            self.rec.record_event("fault", text, source="clock", level="warning", data={"rate": r.rate})
            self.console.line(f"               {text}")
        elif not slow and r.rate > VEHICLE_CLOCK_SLOW + 0.02:
            self._clock_warned = False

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
        return (
            f"  {self.phase.value:<10} t={t_txt}s mode={mode:<11} err={e_txt}m "
            f"sp={s.stats.rate():5.1f}Hz skip={s.stats.skipped} link={self.link.stats.link_quality() * 100:5.1f}% "
            f"hb={st.heartbeat_age(now):.1f}s rtt={'-' if rtt is None else f'{rtt * 1e3:.1f}ms'}"
        )

    def _link_summary(self) -> dict:
        ls = self.link.stats
        ts = self.link.timesync
        return {
            "rx_messages": ls.rx_messages,
            "tx_messages": ls.tx_messages,
            "tx_dropped": ls.tx_dropped,
            "rx_by_type": dict(sorted(ls.rx_by_type.items())),
            "tx_by_type": dict(sorted(ls.tx_by_type.items())),
            "rx_other_source": ls.rx_other_source,
            "rx_other_autopilot": ls.rx_other_autopilot,
            "target_component": self.link.target_component,
            "seq_lost": ls.seq_lost,
            "link_quality": ls.link_quality(),
            "timesync_rtt_ms": None if ts.rtt_s is None else ts.rtt_s * 1e3,
            "timesync_offset_ms": None if ts.offset_ns is None else ts.offset_ns * 1e-6,
            # receive times: the kernel's arrival stamps, or the read (serial, non-Linux)
            "rx_time_source": ls.rx_time_source,
            "rx_unstamped": ls.rx_unstamped,
            "rx_read_delay_max_ms": round(ls.rx_read_delay_max_s * 1e3, 3),
            "rx_read_delay_max_phase": self._phase_at(ls.rx_read_delay_max_at),
            "rx_before_open": ls.rx_before_open,
            "rx_before_peer": ls.rx_before_peer,
            "rx_other_systems": {str(k): v for k, v in sorted(ls.rx_other_systems.items())},
            # MAVLink 2 signing (--signing-key): whether we signed, and the vehicle's messages by verdict
            "signing": (
                None
                if self.link.signing is None
                else {"link_id": self.link.signing.link_id, "rx": self.link.signing_verdicts}
            ),
        }


async def _in_daemon_thread(fn, *args):
    """Run a blocking call (the operator's typed confirmation) in a daemon thread: unlike
    ``asyncio.to_thread`` a Ctrl-C does not have to wait for the operator to press Enter."""
    loop = asyncio.get_running_loop()
    fut = loop.create_future()

    def run():
        try:
            res = fn(*args)
        except BaseException as exc:  # handed to the awaiting task
            loop.call_soon_threadsafe(lambda e=exc: fut.done() or fut.set_exception(e))
        else:
            loop.call_soon_threadsafe(lambda: fut.done() or fut.set_result(res))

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
