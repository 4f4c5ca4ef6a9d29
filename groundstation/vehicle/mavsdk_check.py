"""``groundstation check URL --backend mavsdk``: the preflight check through MAVSDK.

An independent implementation of the same questions ``groundstation.vehicle.preflight.native_check``
asks (heartbeat, mode, armed, health, landed state, home, battery, position, the failsafe parameters),
through MAVSDK 4.1's NATIVE binding (``mavsdk.asyncio``: ctypes over libcmavsdk, no gRPC server).
Read-only: MAVSDK sends heartbeats, requests (AUTOPILOT_VERSION, HOME_POSITION, message intervals)
and parameter reads, nothing that changes the vehicle.

Identity: a manual configuration with our own stable GCS identity (MAVSDK's default 245/190 is
the one it and PX4 treat specially); heartbeats always on, as a GCS.

URL mapping (ours -> MAVSDK's): ``udp://H:P`` / ``udpin://H:P`` -> ``udpin://H:P``;
``udpout://H:P`` -> ``udpout://H:P``; ``serial:///dev/X:B`` -> ``serial:///dev/X:B``.
"""

from __future__ import annotations

import asyncio
import math

from groundstation.vehicle.link import GCSIdentity, LinkURL, parse_url
from groundstation.vehicle.preflight import CheckReport

FAILSAFE_PARAMS = (("COM_OF_LOSS_T", "float"), ("COM_OBL_RC_ACT", "int"), ("NAV_RCL_ACT", "int"))


def mavsdk_url(url: str | LinkURL) -> str:
    u = parse_url(url) if isinstance(url, str) else url
    if u.kind == "serial":
        return f"serial://{u.device}:{u.baud}"
    return f"{u.kind}://{u.host}:{u.port}"


async def _first(agen, timeout: float):
    """The first item of a MAVSDK subscription, or None after ``timeout``."""

    async def first():
        async for item in agen:
            return item

    try:
        return await asyncio.wait_for(first(), timeout)
    except TimeoutError:
        return None
    finally:
        await agen.aclose()


async def mavsdk_check(url: str, *, timeout_s: float = 20.0, identity: GCSIdentity = GCSIdentity()) -> CheckReport:
    from mavsdk import LogLevel, log_subscribe
    from mavsdk.asyncio import Configuration, Mavsdk, MavsdkConnectionError
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.telemetry import FlightMode, LandedState

    murl = mavsdk_url(url)
    log: list[str] = []

    def keep_quiet(level, message, file, line) -> bool:
        # MAVSDK prints its log to stdout; keep warnings and errors for the report, drop the rest.
        if level in (LogLevel.WARN, LogLevel.ERROR):
            log.append(str(message))
        return True

    log_subscribe(keep_quiet)
    cfg = Configuration.create_manual(identity.sysid, identity.compid, True)
    reasons: list[str] = []
    facts: list = [("mavsdk_url", murl)]
    async with Mavsdk(cfg) as sdk:
        try:
            await sdk.add_any_connection(murl)
        except MavsdkConnectionError as exc:
            return CheckReport("mavsdk", url, False, (f"MAVSDK cannot open {murl}: {exc}",), tuple(facts))
        system = await sdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            return CheckReport("mavsdk", url, False, (f"no autopilot within {timeout_s:g} s",), tuple(facts))
        facts.append(("sysid", await system.get_system_id()))
        tel = TelemetryAsync(system)
        param = ParamAsync(system)
        # Health settles a few seconds after boot (PX4: ~4-5 s): wait for armable until the timeout.
        loop = asyncio.get_running_loop()
        t_end = loop.time() + timeout_s
        health = None
        agen = tel.subscribe_health()
        try:
            while loop.time() < t_end:
                try:
                    health = await asyncio.wait_for(agen.__anext__(), max(0.1, t_end - loop.time()))
                except TimeoutError:
                    break
                if health.is_armable and health.is_local_position_ok and health.is_home_position_ok:
                    break
        finally:
            await agen.aclose()
        if health is None:
            reasons.append("no health report")
        else:
            facts += [
                ("armable", health.is_armable),
                ("local_position_ok", health.is_local_position_ok),
                ("home_position_ok", health.is_home_position_ok),
            ]
            if not health.is_armable:
                reasons.append("not armable (health checks not passed)")
            if not health.is_local_position_ok:
                reasons.append("no local position")
            if not health.is_home_position_ok:
                reasons.append("no home position")
        armed = await _first(tel.subscribe_armed(), 3.0)
        mode = await _first(tel.subscribe_flight_mode(), 3.0)
        landed = await _first(tel.subscribe_landed_state(), 3.0)
        battery = await _first(tel.subscribe_battery(), 5.0)
        pv = await _first(tel.subscribe_position_velocity_ned(), 3.0)
        facts += [
            ("armed", armed),
            ("mode", None if mode is None else FlightMode(mode).name),
            ("landed_state", None if landed is None else LandedState(landed).name),
        ]
        if armed is None or armed:
            reasons.append("vehicle armed" if armed else "no armed state")
        if landed is None or LandedState(landed) != LandedState.ON_GROUND:
            reasons.append(f"landed state {'unknown' if landed is None else LandedState(landed).name}")
        if battery is not None:
            rem = battery.remaining_percent
            facts.append(("battery", f"{battery.voltage_v:.2f} V, {rem:.0f} %"))
            if not math.isnan(rem) and rem < 30:
                reasons.append(f"battery {rem:.0f} % < 30 %")
        if pv is not None:
            p = pv.position
            # MAVSDK gives NED; shown in the project's ENU (east, north, up).
            facts.append(("position_enu_m", [round(p.east_m, 3), round(p.north_m, 3), round(-p.down_m, 3)]))
        else:
            reasons.append("no local position estimate")
        for name, kind in FAILSAFE_PARAMS:
            try:
                get = param.get_param_float if kind == "float" else param.get_param_int
                value = await asyncio.wait_for(get(name), 5.0)
                facts.append((name, round(value, 6) if kind == "float" else value))
            except Exception as exc:  # MAVSDK's ParamError or a timeout: reported
                reasons.append(f"parameter {name}: {type(exc).__name__}: {exc}")
    if log:
        facts.append(("mavsdk_warnings", "; ".join(log[-5:])))
    return CheckReport("mavsdk", url, not reasons, tuple(reasons), tuple(facts))
