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


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, owner):
        self.owner = owner

    def datagram_received(self, data, addr):
        self.owner._rx(data, addr)


class MavClient:
    def __init__(self, sysid: int = 42, compid: int = 191, target: tuple[int, int] = (1, 1), clock=time.monotonic):
        self.clock = clock  # receive timestamps (e.g. a vehicle's simulated clock)
        self.codec = wire.make_codec(sysid, compid)
        self.rx_codec = wire.make_codec(sysid, compid)
        self.sysid, self.compid = sysid, compid
        self.target = target
        self.msgs: list[tuple[float, object]] = []
        self.datagrams = 0
        self.transport = None
        self.dest = None
        self._waiters: list = []
        self._hb_task = None

    async def open(self, dest: tuple[str, int] | None = None, port: int = 0) -> MavClient:
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        sock.bind(("127.0.0.1", port))
        self.transport, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), sock=sock)
        self.dest = dest
        return self

    @property
    def port(self) -> int:
        return self.transport.get_extra_info("sockname")[1]

    def close(self) -> None:
        if self._hb_task is not None:
            self._hb_task.cancel()
        if self.transport is not None:
            self.transport.close()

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

    async def wait_for(self, pred, timeout: float = 5.0):
        fut = asyncio.get_running_loop().create_future()
        self._waiters.append((pred, fut))
        try:
            return await asyncio.wait_for(fut, timeout)
        finally:
            if (pred, fut) in self._waiters:
                self._waiters.remove((pred, fut))

    async def wait_type(self, name: str, timeout: float = 5.0, cond=None):
        return await self.wait_for(lambda m: m.get_type() == name and (cond is None or cond(m)), timeout)

    # ------------------------------------------------------------------ send
    def send(self, msg) -> None:
        self.transport.sendto(msg.pack(self.codec), self.dest)
        self.codec.seq = (self.codec.seq + 1) % 256

    def send_raw(self, data: bytes) -> None:
        self.transport.sendto(data, self.dest)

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
        deadline = time.monotonic() + timeout

        def acks():
            return [m for _, m in self.msgs[n0:] if m.get_type() == "COMMAND_ACK" and m.command == command]

        while len(acks()) < n_acks and time.monotonic() < deadline:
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
