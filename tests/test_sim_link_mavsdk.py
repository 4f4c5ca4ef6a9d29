"""An independent client flies sim_link: MAVSDK 4.1 (the native C++ library through its asyncio
binding) connects, reads telemetry, is refused arming before the health checks pass, arms, takes
off, starts offboard with its own setpoints, stops it, lands and sees the disarm."""

from __future__ import annotations

import asyncio
import math
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

from sim_link.config import SimConfig
from sim_link.server import SimVehicle

SPEED = 2.0


async def _until(fn, timeout: float, step: float = 0.1):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        value = await fn()
        if value:
            return value
        await asyncio.sleep(step)
    return await fn()


async def test_mavsdk_connects_arms_takes_off_flies_offboard_lands_and_sees_disarm():
    cfg = SimConfig(port=0, speed=SPEED, ready_time=6.0, params=(("MIS_TAKEOFF_ALT", 2.0),))
    async with SimVehicle(cfg) as v:
        conf = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(conf) as mav:
            await mav.add_any_connection(f"udpout://127.0.0.1:{v.port}")
            system = await mav.first_autopilot(timeout_s=10.0)
            assert system is not None and await system.get_system_id() == 1
            tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

            async def position_valid():
                p = await tel.position()
                return p if not math.isnan(p.latitude_deg) else None

            pos = await _until(position_valid, 5.0)
            assert abs(pos.latitude_deg - cfg.home_lat) < 1e-5 and abs(pos.longitude_deg - cfg.home_lon) < 1e-5
            # The estimate carries EKF2's error on the ground (sim_link.estimator: bias and wander,
            # 0.1-0.3 m in height, as PX4 SITL's over SIH's sensors); home is the ground itself.
            assert abs(pos.relative_altitude_m) < 0.5
            assert await tel.flight_mode() == FlightMode.HOLD and not await tel.armed()
            # Before the health checks pass (6 s of simulated time here) arming is refused.
            assert v.clock() < cfg.ready_time - 0.5
            try:
                await act.arm()
                refused = False
            except ActionError:
                refused = True
            assert refused and not await tel.armed()
            # Wait on the vehicle's own clock, not on ours: under load the simulated clock runs
            # behind the wall (sim_link never catches up late steps), and a wall-time sleep then
            # ends before the health checks pass (CI: "Arming denied: Resolve system health failures").

            async def ready():
                return v.clock() >= cfg.ready_time + 0.2

            assert await _until(ready, 60.0, step=0.05)

            await act.arm()
            assert await _until(tel.armed, 3.0)
            await act.takeoff()
            assert await _until(tel.in_air, 8.0)

            async def near_takeoff_alt():
                return abs((await tel.position()).relative_altitude_m - 2.0) < 0.3

            assert await _until(near_takeoff_alt, 15.0)
            assert await _until(lambda: _eq(tel.flight_mode(), FlightMode.HOLD), 5.0)

            # Offboard with MAVSDK's own setpoints (it re-sends them at 20 Hz).
            await off.set_position_ned(PositionNedYaw(1.0, 0.5, -2.5, 0.0))
            await off.start()
            assert await _until(lambda: _eq(tel.flight_mode(), FlightMode.OFFBOARD), 3.0)

            async def at_target():
                pv = await tel.position_velocity_ned()
                p = pv.position
                return math.dist((p.north_m, p.east_m, p.down_m), (1.0, 0.5, -2.5)) < 0.3

            assert await _until(at_target, 20.0)
            # Hold there for 1.5 s of wall time: MAVSDK re-sends at 20 Hz, so >= 30 more setpoints
            # whatever the replay speed or the machine's load (reaching the target alone can take
            # under a second of wall time at speed 2).
            await asyncio.sleep(1.5)
            await off.stop()
            assert await _until(lambda: _eq(tel.flight_mode(), FlightMode.HOLD), 3.0)

            await act.land()
            assert await _until(lambda: _eq(tel.landed_state(), LandedState.ON_GROUND), 25.0)

            async def disarmed():
                return not await tel.armed()

            assert await _until(disarmed, 8.0)

    st = v.stats()
    assert st.setpoints_valid > 20 and st.setpoints_invalid == 0
    for key in ("COMMAND_LONG:400", "COMMAND_LONG:22", "COMMAND_LONG:176", "COMMAND_LONG:21"):
        assert st.state_changing.get(key, 0) >= 1, key
    assert [why for _, armed, why in st.arm_events] == ["external command", "landing"]
    assert [m.to_mode for m in st.mode_transitions][:4] == ["AUTO.TAKEOFF", "AUTO.LOITER", "OFFBOARD", "AUTO.LOITER"]
    assert st.bad.get("wrong_target", 0) == 0 and st.bad.get("handler_error", 0) == 0


async def _eq(coro, want):
    return (await coro) == want
