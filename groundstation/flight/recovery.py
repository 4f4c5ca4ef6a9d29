"""The safe-state path of a flight: hold, land, disarm on the ground, stop streaming, hand over.

- hold: AUTO.LOITER for ``hold_s``, streaming a hold setpoint (the last reference r with its
  velocity, acceleration, jerk and yaw rate zeroed) until PX4 has switched;
- land and wait: AUTO.LAND (asked up to three times), then landed + disarmed within
  ``land_timeout_s`` (a disarm on the ground if PX4 does not disarm by itself within 5 s); with
  the landing unconfirmed the stream is stopped, so PX4's pinned offboard-loss failsafe
  (COM_OBL_RC_ACT) lands it;
- hand over: someone else (pilot RC, another GCS) has the mode: streaming stops, OFFBOARD is never
  asked for again, exit 7;
- make safe: whatever ended the flight, AUTO.LAND if we armed it and it is still armed, and the
  streamer stopped and joined.

``SafeState.recover`` chains these after an interruption: a safety trip or a first Ctrl-C holds
then lands (or only holds with ``abort_action: hold``), a second Ctrl-C lands at once, the pilot
may take over at any point. It needs only the commands, the vehicle state, the streamer and the
safety monitor once streaming, the journal, and the flight's task hooks (``FlightTasks``).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass

import numpy as np

from groundstation import wire
from groundstation.exit_codes import ExitCode
from groundstation.flight.phases import Journal, MissionFailure, Phase
from groundstation.flight.safety import SafetyMonitor, check_heartbeat
from groundstation.flight.streamer import Streamer
from groundstation.vehicle.commands import Commands
from groundstation.vehicle.state import VehicleState

#: An interruption: (kind, reason), kind one of "sigint", "safety", "pilot".
Interrupt = tuple[str, str]


@dataclass(frozen=True)
class FlightTasks:
    """What a recovery needs of the flight's TaskGroup: start a child task, wait for it or for the
    next interruption (None: the task finished), cancel a child and wait for it to end."""

    spawn: Callable[[Coroutine, str], asyncio.Task]
    until_interrupt: Callable[[asyncio.Task], Awaitable[Interrupt | None]]
    cancel_and_wait: Callable[[asyncio.Task], Awaitable[None]]


def hold_setpoint(r) -> np.ndarray:
    """A copy of the 14-value reference r holding its position and yaw (velocity, acceleration,
    jerk and yaw rate zero)."""
    hold = np.array(r, dtype=float)
    hold[3:12] = 0.0
    hold[13] = 0.0
    return hold


class SafeState:
    """The way back to a vehicle on the ground, disarmed, with nothing streaming.

    ``in_control``: we armed the vehicle and it is ours to land (set by the runner at ARM, cleared
    here once landed, handed over or disarmed). ``streamer`` and ``safety`` exist from PRESTREAM on
    (``attach``); before that there is nothing to stop or re-aim.
    """

    def __init__(
        self,
        cmd: Commands,
        state: VehicleState,
        journal: Journal,
        *,
        hold_s: float,
        land_timeout_s: float,
        heartbeat_timeout_s: float = 3.0,
    ):
        self.cmd = cmd
        self.state = state
        self.journal = journal
        self.hold_s = hold_s
        self.land_timeout_s = land_timeout_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.telemetry_lost = False  # set when a recovery stopped streaming because it went blind
        self.streamer: Streamer | None = None
        self.safety: SafetyMonitor | None = None
        self.in_control = False

    def attach(self, streamer: Streamer, safety: SafetyMonitor) -> None:
        self.streamer, self.safety = streamer, safety

    # ------------------------------------------------------------------------------------------
    def blind(self, now: float | None = None) -> bool:
        """No heartbeat of the vehicle for ``heartbeat_timeout_s``: we cannot see what it does."""
        hb = self.state.heartbeat
        now = time.monotonic() if now is None else now
        return check_heartbeat(None if hb is None else hb.t_recv, now, self.heartbeat_timeout_s) is not None

    async def stop_streaming_when_blind(self) -> None:
        """During a recovery: the moment the vehicle's telemetry is lost, stop streaming.

        A ground station that cannot see the vehicle must not keep it in OFFBOARD on a hold
        setpoint it cannot check; with the stream stopped PX4's pinned offboard-loss failsafe
        (COM_OF_LOSS_T, COM_OBL_RC_ACT) lands it, while the mode commands we still send may land
        it sooner if the uplink works."""
        while True:
            if self.streamer is not None and self.streamer.running and self.blind():
                self.telemetry_lost = True
                age = (
                    "never"
                    if self.state.heartbeat is None
                    else f"{time.monotonic() - self.state.heartbeat.t_recv:.1f} s"
                )
                reason = f"telemetry lost (no heartbeat for {age})"
                self.journal.console.line(
                    f"               {reason}: streaming stopped, the vehicle's offboard-loss failsafe takes over"
                )
                self.journal.event("telemetry_lost", {"reason": reason})
                await self.stop_streaming(reason)
            await asyncio.sleep(0.1)

    async def wait_mode(self, modes: set[int], timeout: float) -> bool:
        """Whether a heartbeat received from now on shows one of ``modes`` (PX4 custom modes)
        within ``timeout``. A heartbeat from before the call does not count: on a lossy link the
        last one heard may be seconds old and show the mode the vehicle left (the fault matrix's
        30 % loss case took an old AUTO.LOITER beat for a confirmed hold, then called the vehicle's
        OFFBOARD a takeover)."""
        t_start = time.monotonic()
        t_end = t_start + timeout
        while time.monotonic() < t_end:
            hb = self.state.heartbeat
            if hb is not None and hb.t_recv >= t_start and hb.custom_mode in modes:
                return True
            await asyncio.sleep(0.05)
        return False

    async def hold(self, reason: str) -> None:
        """AUTO.LOITER for ``hold_s`` (streaming a hold setpoint until PX4 has switched)."""
        self.journal.transition(Phase.HOLD, reason)
        loiter = wire.PX4Mode.AUTO_LOITER.custom_mode
        if self.safety is not None:
            self.safety.watch_fence = False
            self.safety.expected_modes = None
        if self.streamer is not None and self.streamer.running and self.streamer.last_setpoint is not None:
            _, t_plan, r = self.streamer.last_setpoint
            hold = hold_setpoint(r)
            self.streamer.set_program(lambda now: (t_plan, hold))
        try:
            out = await self.cmd.set_mode(wire.PX4Mode.AUTO_LOITER)
            ok = out.accepted and await self.wait_mode({loiter}, 3.0)
        except Exception:
            ok = False
        if ok:
            await self.stop_streaming("holding in AUTO.LOITER")
            if self.safety is not None:
                self.safety.expected_modes = frozenset({loiter})
        await asyncio.sleep(self.hold_s)

    async def land_and_wait(self, phase: Phase, reason: str) -> None:
        """AUTO.LAND, then wait for landed + disarmed (disarm on the ground if PX4 does not)."""
        if self.journal.phase != phase:
            self.journal.transition(phase, reason)
        land = wire.PX4Mode.AUTO_LAND.custom_mode
        if self.safety is not None:
            self.safety.watch_fence = False
            self.safety.expected_modes = None
            self.safety.expect_armed = False  # landing ends in a disarm
        accepted = False
        for _ in range(3):
            try:
                out = await self.cmd.land()
            except Exception:
                out = None
            if out is not None and out.accepted and await self.wait_mode({land}, 3.0):
                accepted = True
                break
            if not self.state.armed:
                break
        await self.stop_streaming("landing in AUTO.LAND" if accepted else "land not confirmed")
        if not accepted and self.state.armed:
            # No confirmation (link down?): with the stream stopped PX4's pinned offboard-loss
            # failsafe (COM_OBL_RC_ACT) lands it.
            self.journal.console.line("               AUTO.LAND not confirmed: PX4's offboard-loss failsafe takes over")
        if self.safety is not None:
            self.safety.expected_modes = frozenset({land}) if accepted else None
        t_end = time.monotonic() + self.land_timeout_s
        landed_since = None
        while time.monotonic() < t_end:
            st = self.state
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
            if self.blind():
                raise MissionFailure(
                    ExitCode.LINK_LOST,
                    f"telemetry lost: the vehicle was not seen landed and disarmed within {self.land_timeout_s:g} s;"
                    " streaming stopped, its offboard-loss failsafe has it",
                )
            raise MissionFailure(ExitCode.ABORTED, f"not landed and disarmed within {self.land_timeout_s:g} s")
        self.safety_off()
        self.in_control = False
        self.journal.transition(Phase.DONE, "landed and disarmed")

    async def disarm_on_ground(self, reason: str) -> None:
        await self.stop_streaming(reason)
        try:
            await self.cmd.disarm()
        except Exception:
            pass
        self.in_control = False

    async def stop_streaming(self, reason: str) -> None:
        s = self.streamer
        if s is not None and s.running:
            s.stop(reason)
            await s.wait()
            self.journal.event("streaming_stopped", {"reason": reason, "sent": s.stats.sent})

    async def make_safe(self) -> None:
        """Whatever happened (cancellation, a bug), leave the vehicle landing and nothing streaming."""
        try:
            if self.in_control and self.state.armed:
                self.journal.console.line("               leaving the vehicle safe: AUTO.LAND")
                try:
                    await asyncio.shield(asyncio.wait_for(self.cmd.land(), 3.0))
                except BaseException:
                    pass
        finally:
            if self.streamer is not None and self.streamer.running:
                self.streamer.stop("mission ended")
                self.streamer.join(1.0)

    def safety_off(self) -> None:
        """The watchdogs stand down: the vehicle is landing, landed, or no longer ours."""
        if self.safety is not None:
            self.safety.expect_armed = False
            self.safety.expected_modes = None
            self.safety.watch_fence = False
            self.safety.watch_link = False

    async def hand_over(self, reason: str) -> None:
        """Someone else has the vehicle: stop streaming, never ask for OFFBOARD again, exit 7."""
        await self.stop_streaming(reason)
        self.in_control = False
        self.safety_off()
        self.journal.outcome(ExitCode.PILOT, reason)
        self.journal.fault(reason)
        self.journal.transition(Phase.PILOT, reason + "; streaming stopped, OFFBOARD will not be requested again")

    # ------------------------------------------------------------------------------------------
    async def recover(
        self, kind: str, reason: str, *, tasks: FlightTasks, sigint_count: int, abort_action: str
    ) -> None:
        """Hold then land (safety trip, first Ctrl-C), land at once (second Ctrl-C), or hand over
        (pilot). The pilot may take over at any point of a recovery, and then it is theirs.
        ``abort_action`` is the mission's ``safety.abort_action`` ("land", or "hold" only)."""
        if kind == "pilot":
            await self.hand_over(reason)
            return
        code = ExitCode.SIGINT if kind == "sigint" else ExitCode.ABORTED
        self.journal.outcome(code, reason)
        if kind != "sigint":
            self.journal.fault(reason)
        watch = tasks.spawn(self.stop_streaming_when_blind(), "recover-blind-watch")
        try:
            await self._recover(kind, reason, tasks=tasks, sigint_count=sigint_count, abort_action=abort_action)
        finally:
            await tasks.cancel_and_wait(watch)

    async def _recover(
        self, kind: str, reason: str, *, tasks: FlightTasks, sigint_count: int, abort_action: str
    ) -> None:
        hold_only = kind != "sigint" and abort_action != "land"
        stage = "land" if (kind == "sigint" and sigint_count >= 2) else "hold"
        task = tasks.spawn(
            self.hold(reason) if stage == "hold" else self.land_and_wait(Phase.ABORT_LAND, reason), f"recover-{stage}"
        )
        while True:
            got = await tasks.until_interrupt(task)
            if got is None:
                task.result()  # MissionFailure propagates
                if stage == "hold" and hold_only:
                    self.in_control = False
                    self.journal.transition(Phase.DONE, "holding in AUTO.LOITER (abort_action: hold); land it manually")
                    return
                if stage == "hold":
                    stage = "land"
                    task = tasks.spawn(self.land_and_wait(Phase.ABORT_LAND, reason), "recover-land")
                    continue
                return
            k, r = got
            if k == "pilot":
                await tasks.cancel_and_wait(task)
                await self.hand_over(r)
                return
            if k == "sigint" and stage == "hold":
                await tasks.cancel_and_wait(task)
                stage = "land"
                self.journal.transition(Phase.ABORT_LAND, f"{r}: landing at once")
                task = tasks.spawn(self.land_and_wait(Phase.ABORT_LAND, r), "recover-land")
            elif k == "sigint":
                self.journal.console.line(
                    "               already landing (a forced disarm is `groundstation kill URL`)"
                )
            # other trips while recovering: the recovery in progress is the answer
