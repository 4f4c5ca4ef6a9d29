"""The phases of one flight, how a flight ends, and the journal that tells each step.

    CONNECT -> CHECK -> PLAN -> CONFIRM -> PIN -> PRESTREAM -> ARM -> OFFBOARD
            -> TAKEOFF -> MISSION -> LAND -> LANDING -> DONE

and off the nominal path HOLD (AUTO.LOITER), ABORT_LAND, PILOT (someone else took the vehicle) and
FAILED. The ``Journal`` is shared by the runner (``groundstation.flight.runner``) and the safe-state
path (``groundstation.flight.recovery``): every transition goes into the ``MissionResult``, the
recorder and the console, in that order, from one place.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field

from groundstation.exit_codes import ExitCode
from groundstation.flight.console import Console
from groundstation.storage import jsonio


class Phase(str, enum.Enum):  # noqa: UP042 - a StrEnum would print "connect", not "Phase.CONNECT"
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
    LANDING = "landing"  # AUTO.LAND, waiting for landed + disarmed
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
    estimator_resets: list = field(default_factory=list)  # each reset after the check, classified
    params_restored: dict = field(default_factory=dict)  # the pinned failsafe parameters put back
    vehicle_clock: dict = field(default_factory=dict)  # the vehicle's clock rate against ours
    anchor: dict = field(default_factory=dict)  # the take-off point at planning and at arming
    cpu: dict = field(default_factory=dict)  # groundstation.flight.cpu_meter report of the flight
    replanning: dict = field(default_factory=dict)  # in-flight replanning: windows spliced and kept


class Journal:
    """The flight's account of itself: the phase it is in, each transition (kept in the result,
    recorded, printed), events, faults, operator actions and the outcome (exit code, reason)."""

    def __init__(self, recorder, console: Console):
        self.rec = recorder
        self.console = console
        self.phase = Phase.CONNECT
        self.result = MissionResult(ExitCode.OK, Phase.CONNECT, "")

    def transition(self, phase: Phase, detail: str = "") -> None:
        prev = self.phase
        self.phase = phase
        t = time.monotonic()
        self.result.transitions.append({"t": t, "from": prev.value, "to": phase.value, "detail": detail})
        self.rec.record_event(
            "transition",
            f"{prev.value} -> {phase.value}" + (f": {detail}" if detail else ""),
            source="mission",
            data={"from": prev.value, "to": phase.value, "detail": detail},
            t=t,
        )
        self.console.line(f"[{phase.value:>14}] {detail}".rstrip())

    def event(self, kind: str, payload: dict) -> None:
        self.rec.record_event("info", kind, source="mission", data=jsonio.jsonable(payload))

    def fault(self, reason: str) -> None:
        self.rec.record_event("fault", reason, level="error", source="mission", data={"phase": self.phase.value})

    def operator(self, what: str) -> None:
        self.rec.record_event("operator", what, level="warning", source="operator")

    def outcome(self, code: ExitCode, reason: str) -> None:
        """The flight's exit code and one-line reason (the last one set is the answer)."""
        self.result.exit_code, self.result.reason = code, reason

    def fail(self, code: ExitCode, reason: str) -> None:
        self.outcome(code, reason)
        self.fault(reason)
        self.transition(Phase.FAILED, reason)
