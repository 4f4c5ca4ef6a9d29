"""The read-only vehicle check: is this vehicle ready for a take-off, and what does it say about itself.

``readiness_reasons`` is the one definition of "ready" (heartbeat, not armed, system status
STANDBY, fresh odometry, landed ON_GROUND, a home position, battery >= ``MIN_BATTERY_FRACTION``);
the flight's CHECK phase waits on it, ``native_check`` (``groundstation check URL``) reports it.
``groundstation.vehicle.mavsdk_check`` asks the same questions through MAVSDK and answers with the
same ``CheckReport``. Nothing here changes the vehicle: requests, parameter reads, heartbeats.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass

from groundstation import wire
from groundstation.storage import jsonio
from groundstation.vehicle.commands import Commands, ParamError
from groundstation.vehicle.link import GCSIdentity, Link, LinkError
from groundstation.vehicle.state import VehicleState

MIN_BATTERY_FRACTION = 0.3  # refuse a take-off below 30 % (when the vehicle reports it)

#: The read-only INT32 parameter a vehicle that reads GS_SETPOINT_JERK / GS_SETPOINT_SEQ announces.
DIALECT_PARAM = "GS_DIALECT"

#: AUTOPILOT_VERSION and HOME_POSITION, requested once before the readiness wait.
INFO_MESSAGES = (148, 242)

#: The failsafe parameters a mission pins, reported by the check.
FAILSAFE_PARAM_NAMES = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_RCL_ACT")


def readiness_reasons(
    st: VehicleState, now: float, heartbeat_timeout_s: float = 3.0, odometry_max_age_s: float = 0.3
) -> list[str]:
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
        return {
            "backend": self.backend,
            "url": self.url,
            "ok": self.ok,
            "reasons": list(self.reasons),
            **{k: jsonio.jsonable(v) for k, v in self.facts},
        }

    def text(self) -> str:
        lines = [f"{self.backend} check of {self.url}: {'READY' if self.ok else 'NOT READY'}"]
        lines += [f"  {k:<22} {v}" for k, v in self.facts]
        lines += [f"  not ready: {r}" for r in self.reasons]
        return "\n".join(lines)


async def native_check(
    url: str,
    *,
    timeout_s: float = 20.0,
    identity: GCSIdentity = GCSIdentity(),
    heartbeat_timeout_s: float = 3.0,
    odometry_max_age_s: float = 0.3,
    signing=None,
) -> CheckReport:
    """Preflight checks over our own link, read-only (requests, parameter reads, heartbeats)."""
    facts: list = []
    try:
        async with Link(url, identity, signing=signing) as link:
            cmd = Commands(link)
            if not await link.wait_heartbeat(timeout_s):
                return CheckReport("native", url, False, (f"no heartbeat within {timeout_s:g} s",), ())
            for msg_id in INFO_MESSAGES:
                await cmd.request_message(msg_id)
            t_end = time.monotonic() + timeout_s
            while True:
                reasons = readiness_reasons(link.state, time.monotonic(), heartbeat_timeout_s, odometry_max_age_s)
                if not reasons or time.monotonic() > t_end:
                    break
                await asyncio.sleep(0.25)
            st = link.state
            hb = st.heartbeat
            facts += [
                ("sysid/compid", f"{link.target_system}/{link.target_component}"),
                ("mode", hb.mode_label),
                ("armed", hb.armed),
                ("system_status", _status_name(hb.system_status)),
                ("landed_state", _landed_name(st.landed_state)),
            ]
            if st.odometry is not None:
                facts.append(("position_enu_m", [round(float(x), 3) for x in st.odometry.p]))
            if st.battery is not None:
                facts.append(("battery", f"{st.battery.voltage_v:.2f} V, {st.battery.remaining * 100:.0f} %"))
            if st.home is not None:
                facts.append(("home", f"{st.home.lat_deg:.7f}, {st.home.lon_deg:.7f}, {st.home.alt_m:.2f} m"))
            if st.autopilot_version is not None:
                facts.append(("autopilot_version", st.autopilot_version.version_str))
            for name in FAILSAFE_PARAM_NAMES:
                try:
                    facts.append((name, (await cmd.read_param(name)).value))
                except ParamError as exc:
                    reasons.append(str(exc))
            if link.timesync.rtt_s is not None:
                facts.append(("timesync_rtt_ms", round(link.timesync.rtt_s * 1e3, 3)))
            return CheckReport("native", url, not reasons, tuple(reasons), tuple(facts))
    except LinkError as exc:
        return CheckReport("native", url, False, (str(exc),), ())


async def vehicle_understands_private_dialect(cmd: Commands) -> bool:
    """Whether the vehicle reads GS_SETPOINT_JERK / GS_SETPOINT_SEQ: it announces it with the
    read-only INT32 parameter ``GS_DIALECT`` = 1 (PX4 has no such parameter and does not answer)."""
    try:
        p = await cmd.read_param(DIALECT_PARAM, timeout=0.3, retries=3)
    except ParamError:
        return False
    return p.value == 1


def _landed_name(v: int) -> str:
    try:
        return wire.LandedState(v).name
    except ValueError:
        return str(v)


def _status_name(s: int) -> str:
    try:
        return wire.SystemStatus(s).name
    except ValueError:
        return str(s)
