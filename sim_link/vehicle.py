"""PX4's commander and navigator as sim_link emulates them: modes, arming, take-off and landing,
offboard setpoints and their loss failsafe, and the reference r_t each mode hands to the onboard
controller pi.

No I/O and no JAX here: the server feeds in commands, setpoints and the physics read-out, and
takes out COMMAND_ACK results, STATUSTEXTs, the 14-value ENU reference r_t and the idle flag.
Everything is in the project's ENU frame; the NED <-> ENU conversions happen in groundstation.wire
at the MAVLink boundary. Behaviour follows px4-facts.md and the PX4 v1.16 capture:

- boot in AUTO.LOITER, system_status UNINIT until the health checks pass (``ready_time``), then
  STANDBY; ACTIVE armed; CRITICAL in a failsafe;
- arming refused before ready (TEMPORARILY_REJECTED + "Arming denied: Resolve system health
  failures first"); disarm in the air only with the force magic 21196; auto-disarm
  COM_DISARM_PRFLT after arming without take-off and COM_DISARM_LAND after landing;
- DO_SET_MODE answered ACCEPTED (receiver) then the real result (commander);
- OFFBOARD: zero-order hold of the last valid setpoint, loss after COM_OF_LOSS_T (+ PX4's observed
  detection margin) -> COM_OBL_RC_ACT; take-off with spool-up and the climb-rate ramp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from groundstation import wire
from groundstation.wire import LandedState, PX4Mode, Result, SystemStatus
from planner.params import GRAVITY
from sim_link import physics_out as po
from sim_link.params import ParamStore

SEV_CRITICAL = 2
SEV_WARNING = 4
SEV_INFO = 6

# Observed on PX4 v1.16 SITL (px4-capture): "Takeoff detected" 0.85 s after the take-off began;
# "Failsafe activated" 1.14-1.24 s after the last setpoint with COM_OF_LOSS_T = 1 s, i.e. a
# detection margin of about 0.14-0.24 s beyond COM_OF_LOSS_T (commander/failsafe update rates).
TAKEOFF_DETECT_DELAY = 0.85
OFFBOARD_LOSS_MARGIN = 0.15
# Landing: ground contact and |v| below LNDMC_Z_VEL_MAX for this many LNDMC_TRIG_TIME (PX4's
# ground-contact -> maybe-landed -> landed stages; observed ~3.5 s from touchdown to "Landing
# detected").
LAND_DETECT_TRIG_FACTOR = 3.0
INVALID_SETPOINT_HOLD = 0.2  # an unusable setpoint keeps the last valid one for 200 ms
TAKEOFF_ACCEPT = 0.15  # AUTO.TAKEOFF done within this of the target altitude, m

ARMING_DENIED = "Arming denied: Resolve system health failures first"

RC_MODES = (PX4Mode.POSCTL, PX4Mode.ALTCTL, PX4Mode.STABILIZED, PX4Mode.MANUAL, PX4Mode.ACRO)
SETTABLE = (PX4Mode.OFFBOARD, PX4Mode.AUTO_LOITER, PX4Mode.AUTO_LAND, PX4Mode.AUTO_RTL, PX4Mode.AUTO_TAKEOFF) + RC_MODES
AUTO_TERMINAL = (PX4Mode.AUTO_LAND, PX4Mode.AUTO_TAKEOFF, PX4Mode.AUTO_RTL)

# COM_OBL_RC_ACT -> mode entered (RC absent: the manual modes cannot run and PX4 descends).
OBL_ACTIONS = {
    0: PX4Mode.POSCTL,
    1: PX4Mode.ALTCTL,
    2: PX4Mode.STABILIZED,
    3: PX4Mode.AUTO_RTL,
    4: PX4Mode.AUTO_LAND,
    5: PX4Mode.AUTO_LOITER,
    6: None,
    7: None,
}
# NAV_RCL_ACT (RC loss) -> mode entered: 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm.
RCL_ACTIONS = {1: PX4Mode.AUTO_LOITER, 2: PX4Mode.AUTO_RTL, 3: PX4Mode.AUTO_LAND, 5: None, 6: None}


@dataclass
class Setpoint:
    """A received SET_POSITION_TARGET_LOCAL_NED, converted to ENU (NaN = field ignored)."""

    t: float  # sim time of reception, s
    r: np.ndarray  # (14,) ENU reference with NaNs for ignored fields
    usable: bool  # every non-ignored field finite
    seq: int | None = None  # GS_SETPOINT_SEQ sequence number, if any
    time_boot_ms: int = 0  # sender's timestamp (pairs the private jerk message)
    jerk: bool = False


def validate_setpoint(frame: int, type_mask: int) -> tuple[bool, str | None]:
    """PX4's checks on SET_POSITION_TARGET_LOCAL_NED: (valid, STATUSTEXT to send or None)."""
    if frame not in (wire.MAV_FRAME_LOCAL_NED, wire.MAV_FRAME_BODY_NED):
        return False, f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {frame} unsupported"
    acc_ignored = (type_mask & wire.TM_ACC) == wire.TM_ACC
    if (type_mask & wire.TM_FORCE) and not acc_ignored:
        return False, "SET_POSITION_TARGET_LOCAL_NED force not supported"
    if (type_mask & wire.TM_POS) == wire.TM_POS and (type_mask & wire.TM_VEL) == wire.TM_VEL and acc_ignored:
        return False, None
    return True, None


class Vehicle:
    """The state machine. ``t`` arguments are simulated seconds since boot."""

    def __init__(self, params: ParamStore, *, ready_time: float = 4.0, rc_present: bool = False, home_z: float = 0.0):
        self.params = params
        self.ready_time = ready_time
        self.rc_present = rc_present
        self.home = np.array([0.0, 0.0, home_z])
        self.mode = PX4Mode.AUTO_LOITER
        self.user_mode = PX4Mode.AUTO_LOITER
        self.armed = False
        self.arm_time = -1.0
        self.failsafe: str | None = None
        self.landed = True
        self.landing_t: float | None = None  # when landing was detected
        self.contact_since: float | None = None
        self.ramp_start: float | None = None  # take-off ramp start (None: not taking off)
        self.took_off_since_arm = False
        self.takeoff_target_z = 0.0
        self.last_sp: Setpoint | None = None  # last valid setpoint (proof of life)
        self.last_usable: Setpoint | None = None  # last setpoint the controller can fly
        self.unusable_since: float | None = None  # first unusable setpoint after a usable one
        self.hold_p = np.zeros(3)
        self.hold_yaw = 0.0
        self.yaw_hold = 0.0  # heading held when a setpoint's yaw is NaN
        self.rtl_phase = 0
        # Estimated state (ENU; what the estimator reports: true + position offset)
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.R = np.eye(3)
        self.yaw = 0.0
        self.u = np.zeros(4)
        self.contact = True
        # Outputs drained by the server
        self.texts: list[tuple[int, str]] = []
        self.transitions: list[tuple[float, str, str, str]] = []
        self.arm_events: list[tuple[float, bool, str]] = []
        self.failsafe_events: list[tuple[str, float, float | None, float | None, str, str]] = []
        # The reference last handed to the controller and its "position target" description.
        self.r = np.zeros(14)
        self.target_kind = "idle"

    # ------------------------------------------------------------------------- status
    def ready(self, t: float) -> bool:
        return t >= self.ready_time

    def mode_can_run(self, mode: PX4Mode, t: float) -> bool:
        if mode == PX4Mode.OFFBOARD:
            return self.offboard_available(t)
        if mode in RC_MODES:
            return self.rc_present
        return mode in SETTABLE

    def offboard_available(self, t: float) -> bool:
        return self.last_sp is not None and t - self.last_sp.t <= float(self.params["COM_OF_LOSS_T"])

    def system_status(self, t: float) -> int:
        if not self.ready(t):
            return SystemStatus.UNINIT
        if self.failsafe is not None and self.armed:
            return SystemStatus.CRITICAL
        if self.armed:
            return SystemStatus.ACTIVE
        return SystemStatus.STANDBY if self.mode_can_run(self.mode, t) else SystemStatus.UNINIT

    def landed_state(self) -> int:
        if self.landed:
            return LandedState.ON_GROUND
        if self.mode == PX4Mode.AUTO_TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode == PX4Mode.AUTO_LAND or (self.mode == PX4Mode.AUTO_RTL and self.rtl_phase >= 2):
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def custom_mode(self) -> int:
        return self.mode.custom_mode

    @property
    def base_mode(self) -> int:
        return wire.base_mode_for(self.custom_mode, self.armed)

    # ------------------------------------------------------------------------- helpers
    def _text(self, sev: int, text: str) -> None:
        self.texts.append((sev, text))

    def _select_mode(self, t: float, mode: PX4Mode, reason: str) -> bool:
        """A user's mode selection (GCS or RC): clears a failsafe; False if the mode cannot run."""
        if not self.mode_can_run(mode, t):
            return False
        self.failsafe = None
        self.user_mode = mode
        self._set_mode(t, mode, reason)
        return True

    def _set_mode(self, t: float, mode: PX4Mode, reason: str) -> None:
        if mode != self.mode:
            self.transitions.append((t, self.mode.label, mode.label, reason))
        self.mode = mode
        self._enter(mode)

    def _enter(self, mode: PX4Mode) -> None:
        """Latch what a mode holds on entry (position, heading)."""
        self.hold_p = self.p.copy()
        self.hold_yaw = self.yaw
        self.yaw_hold = self.yaw
        if mode == PX4Mode.AUTO_RTL:
            self.rtl_phase = 0

    def _arm(self, t: float, reason: str) -> None:
        self.armed = True
        self.arm_time = t
        self.landing_t = None
        self.took_off_since_arm = False
        self.ramp_start = None
        self.arm_events.append((t, True, reason))
        self._text(SEV_INFO, f"Armed by {reason}")

    def _disarm(self, t: float, reason: str) -> None:
        self.armed = False
        self.ramp_start = None
        self.landing_t = None
        self.failsafe = None
        self.arm_events.append((t, False, reason))
        self._text(SEV_INFO, f"Disarmed by {reason}")
        # PX4 falls back to the last user-selected mode (observed: OFFBOARD after AUTO.LAND).
        if self.mode != self.user_mode:
            back = self.user_mode if self.user_mode not in AUTO_TERMINAL else PX4Mode.AUTO_LOITER
            self._set_mode(t, back, "disarm")

    def _failsafe(self, t: float, kind: str, mode: PX4Mode | None, action_label: str) -> None:
        last = self.last_sp.t if self.last_sp is not None else None
        delay = (t - last) if (kind == "offboard_loss" and last is not None) else None
        self._text(SEV_CRITICAL, "Failsafe activated")
        if mode is None:  # Terminate / Disarm
            self.failsafe_events.append((kind, t, last, delay, action_label, self.mode.label))
            self._disarm(t, "failsafe")
            return
        self.failsafe = kind
        self.transitions.append((t, self.mode.label, mode.label, "failsafe"))
        self.mode = mode
        self._enter(mode)
        self.failsafe_events.append((kind, t, last, delay, action_label, mode.label))

    # ------------------------------------------------------------------------- commands
    def cmd_arm_disarm(self, t: float, p: list[float]) -> list[int]:
        arm = p[0]
        force = p[1] == wire.ARM_FORCE_MAGIC if math.isfinite(p[1]) else False
        if arm == 1.0:
            if self.armed:
                return [Result.ACCEPTED]
            # The force magic does not bypass the preflight checks from MAVLink (px4-facts).
            if not self.ready(t) or not self.mode_can_run(self.mode, t):
                self._text(SEV_CRITICAL, ARMING_DENIED)
                return [Result.TEMPORARILY_REJECTED]
            self._arm(t, "external command")
            return [Result.ACCEPTED]
        if arm == 0.0:
            if not self.armed:
                return [Result.ACCEPTED]
            if not self.landed and not force:
                self._text(SEV_CRITICAL, "Disarming denied: not landed")
                return [Result.TEMPORARILY_REJECTED]
            self._disarm(t, "external command")
            return [Result.ACCEPTED]
        return [Result.DENIED]

    def cmd_set_mode(self, t: float, p: list[float]) -> list[int]:
        """DO_SET_MODE: [ACCEPTED (receiver), real result (commander)]."""
        out = [Result.ACCEPTED]
        base = int(p[0]) if math.isfinite(p[0]) else 0
        if not base & wire.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return out + [Result.DENIED]
        main = int(p[1]) if math.isfinite(p[1]) else 0
        sub = int(p[2]) if math.isfinite(p[2]) else 0
        mode = PX4Mode.from_custom_mode(wire.encode_custom_mode(main, sub))
        if mode is None or mode not in SETTABLE:
            return out + [Result.DENIED]
        return out + [self.request_mode(t, mode, "command")]

    def request_mode(self, t: float, mode: PX4Mode, reason: str) -> int:
        if mode == self.mode and self.failsafe is None:
            self.user_mode = mode
            return Result.ACCEPTED
        if not self._select_mode(t, mode, reason):
            return Result.TEMPORARILY_REJECTED
        if mode == PX4Mode.AUTO_TAKEOFF:
            self._setup_takeoff(float("nan"))
        return Result.ACCEPTED

    def cmd_takeoff(self, t: float, p: list[float], home_alt_amsl: float) -> list[int]:
        self._setup_takeoff(p[6] - home_alt_amsl if math.isfinite(p[6]) else float("nan"))
        self.failsafe = None
        self._set_mode(t, PX4Mode.AUTO_TAKEOFF, "command")
        return [Result.ACCEPTED]

    def _setup_takeoff(self, rel_alt: float) -> None:
        alt = rel_alt if math.isfinite(rel_alt) else float(self.params["MIS_TAKEOFF_ALT"])
        alt = min(max(alt, 0.5), 1000.0)
        self.takeoff_target_z = max(self.home[2] + alt, self.p[2])

    def cmd_land(self, t: float) -> list[int]:
        self.failsafe = None
        self._set_mode(t, PX4Mode.AUTO_LAND, "command")
        self._text(SEV_INFO, "Landing at current position")
        return [Result.ACCEPTED]

    def cmd_rtl(self, t: float) -> list[int]:
        self.failsafe = None
        self._set_mode(t, PX4Mode.AUTO_RTL, "command")
        alt = max(float(self.params["RTL_RETURN_ALT"]), self.p[2] - self.home[2])
        self._text(SEV_INFO, f"RTL: start return at {round(alt)} m ({round(alt)} m above destination)")
        return [Result.ACCEPTED]

    def rc_mode_switch(self, t: float, mode: PX4Mode) -> bool:
        """A pilot's mode switch on the RC (the pilot has a transmitter: RC becomes present)."""
        self.rc_present = True
        return self._select_mode(t, mode, "rc")

    def rc_lost(self, t: float) -> None:
        """RC signal lost (only meaningful with RC present): NAV_RCL_ACT."""
        if not self.rc_present:
            return
        self.rc_present = False
        if self.armed and not self.landed and (self.mode in RC_MODES):
            act = int(self.params["NAV_RCL_ACT"])
            mode = RCL_ACTIONS.get(act, PX4Mode.AUTO_LOITER)
            self._failsafe(t, "rc_loss", mode, f"NAV_RCL_ACT={act}")

    # ------------------------------------------------------------------------- setpoints
    def on_setpoint(self, sp: Setpoint) -> None:
        """A valid setpoint: proof of life in any mode; flown only in OFFBOARD."""
        self.last_sp = sp
        if sp.usable:
            self.last_usable = sp
            self.unusable_since = None
        elif self.unusable_since is None:
            self.unusable_since = sp.t

    # ------------------------------------------------------------------------- estimate
    def observe(self, out: np.ndarray, p_offset: np.ndarray, yaw_offset: float) -> None:
        """The estimate from the true read-out: position error p_offset (ENU, m), heading error
        yaw_offset (rad, about world z); the velocity is GNSS-aided and taken as true."""
        self.p = out[po.P] + p_offset
        self.v = out[po.V].copy()
        R = out[po.R].reshape(3, 3)
        if yaw_offset:
            c, s_ = math.cos(yaw_offset), math.sin(yaw_offset)
            R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]) @ R
        self.R = R
        self.yaw = math.atan2(self.R[1, 0], self.R[0, 0])
        self.u = out[po.U].copy()
        self.contact = out[po.CONTACT] > 0.5

    # ------------------------------------------------------------------------- one tick
    def tick(self, t: float, dt: float) -> tuple[np.ndarray, bool]:
        """Update timers and failsafes, then return (r_t ENU (14,), idle)."""
        prm = self.params
        # Offboard loss (armed in OFFBOARD, no valid setpoint for COM_OF_LOSS_T).
        if self.armed and self.mode == PX4Mode.OFFBOARD and self.failsafe is None:
            loss_t = float(prm["COM_OF_LOSS_T"])
            last = self.last_sp.t if self.last_sp is not None else -1e9
            if t - last > loss_t + OFFBOARD_LOSS_MARGIN:
                act = int(prm["COM_OBL_RC_ACT"])
                mode = OBL_ACTIONS.get(act, PX4Mode.POSCTL)
                label = f"COM_OBL_RC_ACT={act}"
                if mode in RC_MODES and not self.rc_present:
                    label += " (no RC: descend)"
                self._failsafe(t, "offboard_loss", mode, label)

        # Auto-disarm before take-off.
        prflt = float(prm["COM_DISARM_PRFLT"])
        if (
            self.armed
            and self.landed
            and not self.took_off_since_arm
            and prflt > 0
            and self.ramp_start is None
            and t - self.arm_time > prflt
        ):
            self._disarm(t, "auto preflight disarming")

        # Landing detection and auto-disarm after landing.
        if not self.landed and self.ramp_start is None:
            slow = abs(self.v[2]) < float(prm["LNDMC_Z_VEL_MAX"]) and np.hypot(*self.v[:2]) < float(
                prm["LNDMC_XY_VEL_MAX"]
            )
            if self.contact and slow:
                if self.contact_since is None:
                    self.contact_since = t
                if t - self.contact_since >= LAND_DETECT_TRIG_FACTOR * float(prm["LNDMC_TRIG_TIME"]) or not self.armed:
                    self._landed(t)
            else:
                self.contact_since = None
        elif self.armed and self.landing_t is not None:
            dl = float(prm["COM_DISARM_LAND"])
            if dl > 0 and t - self.landing_t >= dl:
                self.landing_t = None
                self._disarm(t, "landing")

        r, kind = self._reference(t, dt)
        idle = not self.armed
        if self.armed and self.landed:
            idle = not self._takeoff_logic(t, r, kind)
        if idle:
            kind = "idle"
        elif self.ramp_start is not None:
            r = self._ramp(t, r)
        self.r, self.target_kind = r, kind
        return r, idle

    def _landed(self, t: float) -> None:
        self.landed = True
        self.contact_since = None
        self.ramp_start = None
        if self.armed:
            self.landing_t = t
            self._text(SEV_INFO, "Landing detected")

    def _takeoff_logic(self, t: float, r: np.ndarray, kind: str) -> bool:
        """Armed on the ground: start the take-off ramp when the mode wants to climb and the
        motors have spooled up; declare "Takeoff detected" TAKEOFF_DETECT_DELAY later.
        Returns True when the motors run (ramp started)."""
        if self.ramp_start is None:
            wants = False
            if kind == "offboard" or kind == "takeoff":
                # PX4 v1.16 mc_pos_control in OFFBOARD: a position setpoint above the estimate,
                # or an upward velocity or acceleration setpoint, asks for the take-off (no margin).
                wants = bool(r[2] > self.p[2] or r[5] > 0.0 or r[8] > 0.0)
            if self.landing_t is not None and t - self.landing_t < 0.5:
                wants = False  # just landed: do not bounce straight back up
            spooled = t - self.arm_time >= float(self.params["COM_SPOOLUP_TIME"])
            if wants and spooled:
                self.ramp_start = t
                self.landing_t = None
        if self.ramp_start is not None and t - self.ramp_start >= TAKEOFF_DETECT_DELAY:
            self.landed = False
            self.took_off_since_arm = True
            self.landing_t = None
            self.contact_since = None
            self._text(SEV_INFO, "Takeoff detected")
        return self.ramp_start is not None

    def _ramp(self, t: float, r: np.ndarray) -> np.ndarray:
        """PX4's take-off ramp: the upward velocity limit rises from -g / MPC_Z_VEL_P_ACC to
        MPC_Z_VEL_MAX_UP over MPC_TKO_RAMP_T."""
        prm = self.params
        T = float(prm["MPC_TKO_RAMP_T"])
        s = (t - self.ramp_start) / T if T > 0 else 1.0
        if s >= 1.0:
            if not self.landed:
                self.ramp_start = None
            return r
        up_max = float(prm["MPC_Z_VEL_MAX_UP"])
        v0 = -GRAVITY / max(float(prm["MPC_Z_VEL_P_ACC"]), 1e-3)
        limit = v0 + (up_max - v0) * min(max(s, 0.0), 1.0)
        vz_sp = r[5] + float(prm["MPC_Z_P"]) * (r[2] - self.p[2])
        if vz_sp > limit:
            r = r.copy()
            r[2] = self.p[2]
            r[5] = limit
            r[8] = 0.0
        return r

    # ------------------------------------------------------------------------- references
    def _reference(self, t: float, dt: float) -> tuple[np.ndarray, str]:
        m = self.mode
        descend_no_rc = m in RC_MODES and not self.rc_present
        if m == PX4Mode.OFFBOARD and self.failsafe is None:
            return self._offboard_ref(t, dt)
        if descend_no_rc:
            return self._descend_ref(hold_xy=False), "descend"
        if m == PX4Mode.AUTO_LAND:
            return self._descend_ref(hold_xy=True), "land"
        if m == PX4Mode.AUTO_TAKEOFF:
            return self._takeoff_ref(t, dt), "takeoff"
        if m == PX4Mode.AUTO_RTL:
            return self._rtl_ref(t, dt), "rtl"
        # AUTO.LOITER, and the RC modes with the pilot's sticks centred: hold position.
        return self._hold_ref(self.hold_p, self.hold_yaw), "hold"

    @staticmethod
    def _hold_ref(p, yaw) -> np.ndarray:
        r = np.zeros(14)
        r[0:3] = p
        r[12] = yaw
        return r

    def _descend_ref(self, hold_xy: bool) -> np.ndarray:
        """Descend at MPC_LAND_SPEED; xy held (AUTO.LAND) or not (PX4's Descend task: zero
        horizontal acceleration, as on SITL without RC)."""
        r = np.zeros(14)
        if hold_xy:
            r[0:2] = self.hold_p[0:2]
        else:
            r[0:2] = self.p[0:2]
            r[3:5] = self.v[0:2]
        r[2] = self.p[2]
        r[5] = -float(self.params["MPC_LAND_SPEED"])
        r[12] = self.hold_yaw
        return r

    def _takeoff_ref(self, t: float, dt: float) -> np.ndarray:
        target = self.takeoff_target_z
        spd = float(self.params["MPC_TKO_SPEED"])
        r = self._hold_ref(self.hold_p, self.hold_yaw)
        if self.landed:
            r[2] = target
            r[5] = spd
            return r
        # A point climbing at MPC_TKO_SPEED towards the target altitude.
        self.hold_p[2] = min(target, max(self.hold_p[2], self.p[2] - 0.5) + spd * dt)
        r[2] = self.hold_p[2]
        r[5] = spd if self.hold_p[2] < target else 0.0
        if self.p[2] >= target - TAKEOFF_ACCEPT:
            self.user_mode = PX4Mode.AUTO_LOITER
            self._set_mode(t, PX4Mode.AUTO_LOITER, "takeoff_done")
            self.hold_p[2] = target
            return self._hold_ref(self.hold_p, self.hold_yaw)
        return r

    def _rtl_ref(self, t: float, dt: float) -> np.ndarray:
        """Return: climb to RTL_RETURN_ALT (if lower), fly home at MPC_XY_CRUISE, land there."""
        prm = self.params
        if self.landed:
            return self._hold_ref(self.p, self.hold_yaw)
        ret_z = max(self.home[2] + float(prm["RTL_RETURN_ALT"]), self.hold_p[2])
        r = self._hold_ref(self.hold_p, self.hold_yaw)
        if self.rtl_phase == 0:  # climb
            self.hold_p[2] = min(ret_z, self.hold_p[2] + float(prm["MPC_Z_VEL_MAX_UP"]) * dt)
            r[2] = self.hold_p[2]
            if self.p[2] >= ret_z - 0.3:
                self.rtl_phase = 1
        elif self.rtl_phase == 1:  # cruise home
            d = self.home[0:2] - self.hold_p[0:2]
            n = float(np.hypot(*d))
            step = float(prm["MPC_XY_CRUISE"]) * dt
            if n > step:
                self.hold_p[0:2] += d / n * step
                r[3:5] = d / n * float(prm["MPC_XY_CRUISE"])
            else:
                self.hold_p[0:2] = self.home[0:2]
            r[0:2] = self.hold_p[0:2]
            if np.hypot(*(self.home[0:2] - self.p[0:2])) < 0.5:
                self.rtl_phase = 2
        else:  # land at home
            self.hold_p[0:2] = self.home[0:2]
            return self._descend_ref(hold_xy=True)
        return r

    def _offboard_ref(self, t: float, dt: float) -> tuple[np.ndarray, str]:
        sp = self.last_usable
        if self.unusable_since is not None and t - self.unusable_since > INVALID_SETPOINT_HOLD:
            # Unusable setpoints: the last valid one was kept for 200 ms; now a failsafe setpoint
            # (PX4's position-control failsafe: brake horizontally, descend at MPC_LAND_SPEED).
            r = self._descend_ref(hold_xy=False)
            r[3:5] = 0.0
            return r, "descend"
        if sp is None:
            return self._hold_ref(self.p, self.yaw), "hold"
        raw = sp.r
        r = np.empty(14)
        for i in range(3):
            p_ok = math.isfinite(raw[i])
            v_ok = math.isfinite(raw[3 + i])
            r[i] = raw[i] if p_ok else self.p[i]
            r[3 + i] = raw[3 + i] if v_ok else (0.0 if p_ok else self.v[i])
            r[6 + i] = raw[6 + i] if math.isfinite(raw[6 + i]) else 0.0
            r[9 + i] = raw[9 + i] if math.isfinite(raw[9 + i]) else 0.0
        yaw_rate = raw[13] if math.isfinite(raw[13]) else 0.0
        if math.isfinite(raw[12]):
            self.yaw_hold = float(raw[12])
        else:
            self.yaw_hold = float(wire.wrap_pi(self.yaw_hold + yaw_rate * dt))
        r[12] = self.yaw_hold
        r[13] = yaw_rate
        return r, "offboard"
