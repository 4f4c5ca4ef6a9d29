"""A seeded fault relay between the ground station and a vehicle (sim_link or PX4 SITL), and an
independent witness of what crossed it.

The relay sits on the vehicle's GCS port (the port the vehicle sends to: sim_link's pre-bound
socket, or PX4's 14540) and forwards to the ground station's udpin port, so the ground station
flies exactly as it flies a vehicle directly. Link faults are applied here and not in the
vehicle, so that the same case runs against PX4, whose link cannot be impaired from inside:

- ``up`` is ground station -> vehicle (setpoints, commands), ``down`` is vehicle -> ground station
  (telemetry);
- per direction: a drop probability, a one-way latency with uniform jitter (datagrams may then be
  reordered, as on a radio), a cut for a number of seconds, and muting one MAVLink message id
  (stale odometry: ODOMETRY alone stops while the heartbeat goes on).

Every random draw comes from one ``numpy.random.Generator`` per direction seeded from the case's
seed. Times are ``time.monotonic()`` seconds in this process; the vehicle's own clock is read from
the boot times in its telemetry (``Witness.vehicle_time``).

The witness parses both directions: the vehicle's heartbeat (armed, mode), its landed state and
boot time, and what reached the vehicle (setpoints, commands, by whom). That is what a fault case is
judged on, and it is the same for sim_link and PX4.
"""

from __future__ import annotations

import asyncio
import math
import socket
import time
from dataclasses import dataclass, field

import numpy as np

from groundstation import wire

UP, DOWN = "up", "down"
MSG_ODOMETRY = wire.dialect().MAVLINK_MSG_ID_ODOMETRY  # the one id the relay mutes


@dataclass(frozen=True)
class Impairment:
    """Random impairment of one direction: drop probability, latency and its +- jitter (s)."""

    loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.loss <= 1.0:
            raise ValueError(f"loss must be in [0, 1], got {self.loss}")
        if not (0.0 <= self.jitter_s <= self.latency_s and math.isfinite(self.latency_s)):
            raise ValueError(f"need 0 <= jitter ({self.jitter_s}) <= latency ({self.latency_s})")


def split_packets(data: bytes) -> list[tuple[int | None, bytes]]:
    """The MAVLink packets of one datagram as (message id, bytes); bytes that are not a packet
    come back as one (None, rest) so that nothing is lost or invented by the splitting."""
    out: list[tuple[int | None, bytes]] = []
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == 0xFD and i + 10 <= n:
            size = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
            msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
        elif magic == 0xFE and i + 6 <= n:
            size = 8 + data[i + 1]
            msgid = data[i + 5]
        else:
            out.append((None, data[i:]))
            break
        if i + size > n:
            out.append((None, data[i:]))
            break
        out.append((msgid, data[i : i + size]))
        i += size
    return out


def _ids(*names: str) -> frozenset[int]:
    d = wire.dialect()
    return frozenset(int(getattr(d, f"MAVLINK_MSG_ID_{n}")) for n in names)


#: The messages the witness reads, each way: only these are parsed (two fault cases run in one
#: process, each relaying ~600 datagrams a second; parsing all of them stalled the relay).
_DOWN_READ = _ids("ATTITUDE", "SYSTEM_TIME", "ODOMETRY", "HEARTBEAT", "EXTENDED_SYS_STATE")
_UP_READ = _ids("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG")


def _parse_only(codec, data: bytes, ids: frozenset[int]) -> list:
    """The messages of ``data`` whose id is in ``ids``, parsed (the rest only looked at)."""
    wanted = [p for mid, p in split_packets(data) if mid in ids]
    return wire.parse_datagram(codec, b"".join(wanted)) if wanted else []


@dataclass
class VehicleEvent:
    """One change the witness saw in the vehicle's heartbeat or landed state."""

    t: float  # monotonic s (this process)
    t_vehicle: float | None  # the vehicle's boot time then, s
    armed: bool
    mode: str
    landed: str | None


@dataclass
class Witness:
    """What crossed the relay, parsed: the vehicle's state over time and what reached it."""

    target_sysid: int
    events: list[VehicleEvent] = field(default_factory=list)
    setpoint_times: list[float] = field(default_factory=list)  # up, forwarded (monotonic s)
    commands: list[tuple[float, int, int, int]] = field(default_factory=list)  # t, cmd, src sysid, compid
    _boot: tuple[float, float] | None = None  # (monotonic at receipt, vehicle boot time s)
    _armed: bool | None = None
    _mode: str | None = None
    _landed: str | None = None

    def __post_init__(self):
        self._down = wire.make_codec(255, 0)
        self._up = wire.make_codec(255, 0)

    def vehicle_time(self, t: float) -> float | None:
        """The vehicle's boot time at monotonic time t, from its latest timestamped message."""
        if self._boot is None:
            return None
        t_recv, boot = self._boot
        return boot + (t - t_recv)

    def on_down(self, data: bytes, t: float) -> None:
        for m in _parse_only(self._down, data, _DOWN_READ):
            if m.get_srcSystem() != self.target_sysid:
                continue
            kind = m.get_type()
            if kind in ("ATTITUDE", "SYSTEM_TIME"):
                self._boot = (t, m.time_boot_ms / 1000.0)
            elif kind == "ODOMETRY":
                self._boot = (t, m.time_usec / 1e6)
            elif kind == "HEARTBEAT" and m.get_srcComponent() == 1:
                self._change(t, armed=bool(m.base_mode & 0x80), mode=wire.mode_label(m.custom_mode))
            elif kind == "EXTENDED_SYS_STATE":
                try:
                    landed = wire.LandedState(m.landed_state).name
                except ValueError:
                    landed = str(m.landed_state)
                self._change(t, landed=landed)

    def on_up(self, data: bytes, t: float, *, foreign: bool = False) -> None:
        """``foreign``: injected by another system (a second GCS): its commands count, with their
        source, but no setpoint of it is taken for ours."""
        for m in _parse_only(self._up, data, _UP_READ):
            kind = m.get_type()
            if kind == "SET_POSITION_TARGET_LOCAL_NED" and not foreign:
                self.setpoint_times.append(t)
            elif kind == "COMMAND_LONG":
                self.commands.append((t, int(m.command), m.get_srcSystem(), m.get_srcComponent()))

    def _change(self, t: float, **kw) -> None:
        armed = kw.get("armed", self._armed)
        mode = kw.get("mode", self._mode)
        landed = kw.get("landed", self._landed)
        if (armed, mode, landed) == (self._armed, self._mode, self._landed):
            return
        self._armed, self._mode, self._landed = armed, mode, landed
        if armed is None or mode is None:
            return
        self.events.append(VehicleEvent(t, self.vehicle_time(t), armed, mode, landed))

    @property
    def armed(self) -> bool | None:
        return self._armed

    @property
    def landed(self) -> str | None:
        return self._landed


class _Side(asyncio.DatagramProtocol):
    def __init__(self, relay: FaultRelay, side: str):
        self.relay, self.side = relay, side

    def datagram_received(self, data, addr):
        self.relay._received(self.side, data, addr)

    def error_received(self, exc):  # the ground station not bound yet, or gone: ICMP unreachable
        self.relay.send_errors += 1


class FaultRelay:
    """Forwards datagrams between ``vehicle_sock`` (bound where the vehicle sends) and the ground
    station's udpin port ``gs_port`` on 127.0.0.1, impairing each direction as told.

    ``start`` on the running loop; ``close`` at the end. The ground-station side sends from its own
    ephemeral socket, so the ground station learns that address as its vehicle's.
    """

    def __init__(self, vehicle_sock: socket.socket, gs_port: int, *, seed: int, target_sysid: int = 1):
        self.vehicle_sock = vehicle_sock
        self.gs_addr = ("127.0.0.1", int(gs_port))
        self.vehicle_addr: tuple[str, int] | None = None
        ss = np.random.SeedSequence([int(seed), 0xFA17])
        r_up, r_down = ss.spawn(2)
        self._rng = {UP: np.random.default_rng(r_up), DOWN: np.random.default_rng(r_down)}
        self.impairment = {UP: Impairment(), DOWN: Impairment()}
        self._cut_until = {UP: -math.inf, DOWN: -math.inf}
        self._muted: dict[tuple[str, int], float] = {}
        self.witness = Witness(target_sysid)
        self.forwarded = {UP: 0, DOWN: 0}
        self.dropped = {UP: 0, DOWN: 0}
        self.send_errors = 0
        self._t: dict[str, asyncio.DatagramTransport] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        # The ground-station side first: the vehicle may be sending already.
        gs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gs_sock.bind(("127.0.0.1", 0))
        gs_sock.setblocking(False)
        t_g, _ = await self._loop.create_datagram_endpoint(lambda: _Side(self, UP), sock=gs_sock)
        self._t[UP] = t_g
        self.vehicle_sock.setblocking(False)
        t_v, _ = await self._loop.create_datagram_endpoint(lambda: _Side(self, DOWN), sock=self.vehicle_sock)
        self._t[DOWN] = t_v

    def close(self) -> None:
        self._closed = True  # datagrams still in their latency are dropped with the relay
        for tr in self._t.values():
            tr.close()

    # --- the faults ------------------------------------------------------------------------
    def impair(self, direction: str, imp: Impairment) -> None:
        self.impairment[direction] = imp

    def cut(self, direction: str, seconds: float) -> None:
        """Nothing passes ``direction`` for ``seconds`` from now."""
        self._cut_until[direction] = time.monotonic() + seconds

    def mute(self, direction: str, msgid: int, seconds: float) -> None:
        """Message id ``msgid`` does not pass ``direction`` for ``seconds``; the rest does."""
        self._muted[(direction, msgid)] = time.monotonic() + seconds

    def inject_up(self, data: bytes) -> None:
        """A datagram from another system on the link (a second GCS), sent to the vehicle as-is."""
        if self.vehicle_addr is not None:
            self.witness.on_up(data, time.monotonic(), foreign=True)
            self._t[DOWN].sendto(data, self.vehicle_addr)

    # --- forwarding ------------------------------------------------------------------------
    def _received(self, side: str, data: bytes, addr) -> None:
        # Datagrams arriving on the vehicle's socket travel down, those on the GS socket up.
        t = time.monotonic()
        if side == DOWN:
            if self.vehicle_addr is None:
                self.vehicle_addr = addr
            elif addr != self.vehicle_addr:
                return  # not our vehicle: nothing of it goes on
            direction, out, dest = DOWN, self._t[UP], self.gs_addr
        else:
            if self.vehicle_addr is None:
                return
            direction, out, dest = UP, self._t[DOWN], self.vehicle_addr
        if t < self._cut_until[direction]:
            self.dropped[direction] += 1
            return
        muted = [mid for (d, mid), until in self._muted.items() if d == direction and t < until]
        if muted:
            parts = split_packets(data)
            kept = b"".join(p for mid, p in parts if mid not in muted)
            self.dropped[direction] += len(parts) - sum(1 for mid, _ in parts if mid not in muted)
            if not kept:
                return
            data = kept
        imp = self.impairment[direction]
        rng = self._rng[direction]
        if imp.loss > 0 and rng.random() < imp.loss:
            self.dropped[direction] += 1
            return
        delay = imp.latency_s + (rng.uniform(-imp.jitter_s, imp.jitter_s) if imp.jitter_s > 0 else 0.0)
        if delay > 0:
            self._loop.call_later(delay, self._deliver, direction, out, data, dest)
        else:
            self._deliver(direction, out, data, dest)

    def _deliver(self, direction: str, out, data: bytes, dest) -> None:
        if self._closed:
            return
        t = time.monotonic()
        self.forwarded[direction] += 1
        try:
            out.sendto(data, dest)
        except OSError:
            self.send_errors += 1
        # The witness sees what reached the far side, at the time it reached it (read after the
        # send: its parsing never delays the datagram).
        (self.witness.on_down if direction == DOWN else self.witness.on_up)(data, t)
