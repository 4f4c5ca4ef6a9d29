"""The exit codes of every ``groundstation`` command, in one place (README, "Exit codes").

Each code also says where the vehicle is when the command ends (the safe state a failure leaves).
Nothing here imports anything heavy: the CLI reads it before it decides what to load.
"""

from __future__ import annotations

import enum


class ExitCode(enum.IntEnum):
    OK = 0
    #: a bug in the ground station (its traceback on stderr, "internal error" in summary.json); a
    #: flight is made safe first (held, then landed and disarmed) and its logs are closed
    INTERNAL = 1
    #: bad command-line usage (argparse's own code), or a review that could not be shown
    USAGE = 2
    #: the mission config is invalid (the message names file, key and reason); nothing was sent
    CONFIG = 3
    #: the plan is infeasible for the vehicle's limits, or the penalty is outside its training
    #: domain, or in-flight replanning cannot be set up (``trust``: no trust radius beats minimum
    #: jerk); nothing was sent
    INFEASIBLE = 4
    #: the vehicle check failed (link, preflight, parameters); the vehicle was not armed
    VEHICLE_CHECK = 5
    #: a safety watchdog aborted the mission; the vehicle is landed (disarmed) or holding
    ABORTED = 6
    #: the pilot or another GCS took the vehicle out of OFFBOARD; it flies in their mode
    PILOT = 7
    #: a bad or missing file (log folder, checkpoint, dataset, signing key)
    BAD_FILE = 8
    #: a verification command (``faults``: the fault matrix) ran, and a case did not pass
    CHECK_FAILED = 9
    #: the vehicle's telemetry was lost in flight and not regained: streaming was stopped so that
    #: its offboard-loss failsafe (COM_OBL_RC_ACT, pinned by the mission) lands it; the landing was
    #: not seen. (Regained and seen landed: exit 6.)
    LINK_LOST = 10
    #: the live view asked for (``--live``, ``logging.live``) could not be set up: no display for a
    #: viewer, the viewer exited, nobody answers at the URL, the port is taken; nothing was sent
    LIVE_VIEW = 11
    #: Ctrl-C; the vehicle was landed and disarmed first
    SIGINT = 130
