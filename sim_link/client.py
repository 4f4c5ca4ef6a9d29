"""A minimal asyncio pymavlink client for sim_link's tests and benchmarks (plays a GCS).

It records every message it receives with the monotonic receive time, sends GCS heartbeats
on request, and offers ``command`` (COMMAND_LONG, collecting the ACKs that follow) and
``wait_for``. Real UDP on 127.0.0.1; its port is chosen by binding 0.
"""

from __future__ import annotations

import asyncio
import socket
import time

from groundstation import wire

# A wait measured on a vehicle's simulated clock still gives up after this many times its
# nominal wall duration (a vehicle that has stopped altogether).
WALL_CAP = 6.0


class MavClient:
    """``clock``: receive timestamps (e.g. a vehicle's simulated clock). With ``sim_speed`` (that
    vehicle's speed factor) the timeouts of ``wait_for`` and ``command`` are the wall seconds they
    name at that nominal speed, counted on the vehicle's clock: a host too busy to run the vehicle
    at its speed stretches the wait instead of failing it (up to WALL_CAP times)."""

    def __init__(
        self,
        sysid: int = 42,
        compid: int = 191,
        target: tuple[int, int] = (1, 1),
        clock=time.monotonic,
        sim_speed: float | None = None,
    ):
        self.clock = clock
        self.sim_speed = sim_speed
        self.codec = wire.make_codec(sysid, compid)
        self.rx_codec = wire.make_codec(sysid, compid)
        self.sysid, self.compid = sysid, compid
        self.target = target
        self.msgs: list[tuple[float, object]] = []
        self.datagrams = 0
        self.sock: socket.socket | None = None
        self.send_errors = 0
        self.recv_errors = 0
        self._loop = None
        self.dest = None
        self._waiters: list = []
        self._hb_task = None

    async def open(self, dest: tuple[str, int] | None = None, port: int = 0) -> MavClient:
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        sock.bind(("127.0.0.1", port))
        sock.setblocking(False)
        # Every datagram waiting is read when the socket is readable (asyncio's datagram transport
        # reads one per loop iteration: with a vehicle in the same busy loop, an ACK then queued
        # behind seconds of telemetry).
        loop.add_reader(sock.fileno(), self._on_readable)
        self.sock, self._loop = sock, loop
        self.dest = dest
        return self

    def _on_readable(self) -> None:
        for _ in range(10000):
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable from a vehicle that has gone
                self.recv_errors += 1
                return
            self._rx(data, addr)

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def close(self) -> None:
        if self._hb_task is not None:
            self._hb_task.cancel()
        if self.sock is not None:
            try:
                self._loop.remove_reader(self.sock.fileno())
            except (ValueError, RuntimeError):  # the loop has closed already
                pass
            self.sock.close()
            self.sock = None

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ receive
    def _rx(self, data, addr):
        self.datagrams += 1
        if self.dest is None:
            self.dest = addr
        now = self.clock()
        for m in wire.parse_datagram(self.rx_codec, data):
            self.msgs.append((now, m))
            for w in list(self._waiters):
                pred, fut = w
                if not fut.done() and pred(m):
                    fut.set_result(m)
                    self._waiters.remove(w)

    def of_type(self, name: str, since: float = 0.0) -> list:
        return [m for t, m in self.msgs if t >= since and m.get_type() == name]

    def timed(self, name: str, since: float = 0.0) -> list[tuple[float, object]]:
        return [(t, m) for t, m in self.msgs if t >= since and m.get_type() == name]

    def _budget(self, timeout: float):
        """A predicate: has the wait of ``timeout`` (see the class docstring) run out?"""
        w0 = time.monotonic()
        if self.sim_speed is None:
            return lambda: time.monotonic() - w0 >= timeout
        s0 = self.clock()
        sim_budget = timeout * self.sim_speed
        return lambda: self.clock() - s0 >= sim_budget or time.monotonic() - w0 >= WALL_CAP * timeout

    async def wait_for(self, pred, timeout: float = 5.0):
        fut = asyncio.get_running_loop().create_future()
        self._waiters.append((pred, fut))
        try:
            if self.sim_speed is None:
                return await asyncio.wait_for(fut, timeout)
            out = self._budget(timeout)
            while not fut.done():
                if out():
                    raise TimeoutError(f"no matching message in {timeout} s (at the vehicle's speed)")
                await asyncio.wait({fut}, timeout=0.02)
            return fut.result()
        finally:
            if (pred, fut) in self._waiters:
                self._waiters.remove((pred, fut))

    async def wait_type(self, name: str, timeout: float = 5.0, cond=None):
        return await self.wait_for(lambda m: m.get_type() == name and (cond is None or cond(m)), timeout)

    # ------------------------------------------------------------------ send
    def send(self, msg) -> None:
        self._sendto(msg.pack(self.codec))
        self.codec.seq = (self.codec.seq + 1) % 256

    def send_raw(self, data: bytes) -> None:
        self._sendto(data)

    def _sendto(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.dest)
        except OSError:  # a full send buffer, or the vehicle's port gone (ICMP unreachable)
            self.send_errors += 1

    def heartbeat(self) -> None:
        self.send(self.codec.heartbeat_encode(wire.MAV_TYPE_GCS, wire.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))

    def start_heartbeats(self, interval: float = 1.0) -> None:
        async def beat():
            while True:
                self.heartbeat()
                await asyncio.sleep(interval)

        self._hb_task = asyncio.get_running_loop().create_task(beat())

    def command_long_msg(self, command: int, params, confirmation: int = 0):
        p = list(params) + [0.0] * (7 - len(params))
        return self.codec.command_long_encode(self.target[0], self.target[1], command, confirmation, *p)

    async def command(self, command: int, params, n_acks: int = 1, timeout: float = 2.0) -> list:
        """Send COMMAND_LONG and return the first n_acks COMMAND_ACKs for it."""
        n0 = len(self.msgs)
        self.send(self.command_long_msg(command, params))
        out = self._budget(timeout)

        def acks():
            return [m for _, m in self.msgs[n0:] if m.get_type() == "COMMAND_ACK" and m.command == command]

        while len(acks()) < n_acks and not out():
            await asyncio.sleep(0.005)
        if n_acks > 1:
            await asyncio.sleep(0.01)  # a further, unexpected ACK would show here
        return acks()

    def setpoint_msg(
        self,
        ned_pos=(0.0, 0.0, -2.0),
        type_mask: int = 0,
        frame: int = wire.MAV_FRAME_LOCAL_NED,
        vel=(0.0, 0.0, 0.0),
        acc=(0.0, 0.0, 0.0),
        yaw: float = 0.0,
        yaw_rate: float = 0.0,
        time_boot_ms: int = 0,
    ):
        return self.codec.set_position_target_local_ned_encode(
            time_boot_ms, self.target[0], self.target[1], frame, type_mask, *ned_pos, *vel, *acc, yaw, yaw_rate
        )
