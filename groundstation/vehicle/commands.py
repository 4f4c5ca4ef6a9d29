"""Commands (COMMAND_LONG with ACKs and retries) and parameters (read, set, verify) over a ``Link``.

PX4's behaviour this copes with (``shared/px4-facts.md``):
- DO_SET_MODE is answered with TWO COMMAND_ACKs: the first ACCEPTED is the receiver forwarding the
  command, the second is the real result (e.g. TEMPORARILY_REJECTED for OFFBOARD without a
  setpoint stream). ``set_mode`` waits for the second; an autopilot that sends only one is covered
  by ``second_ack_window`` and the caller's check of the HEARTBEAT.
- Arming is refused for the first seconds after boot with TEMPORARILY_REJECTED (or DENIED while
  health checks fail): ``arm`` retries until a deadline.
- Integer parameters travel "bytewise" (``wire.encode_param_value``); an unknown name gets no
  answer at all, so reads time out with a clear error.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass

from groundstation import wire
from groundstation.vehicle.link import Link

NAN = float("nan")


class CommandError(Exception):
    """A command was refused or never acknowledged."""

    def __init__(self, command: int, result: wire.Result | None, message: str):
        super().__init__(message)
        self.command = command
        self.result = result


class ParamError(Exception):
    """A parameter could not be read, or a set was not confirmed by the vehicle's echo."""


@dataclass(frozen=True)
class CommandOutcome:
    command: int
    result: wire.Result | None  # the final (real) result; None if never acknowledged
    acks: tuple  # every (dt_s, result) seen, in order
    attempts: int
    elapsed_s: float

    @property
    def accepted(self) -> bool:
        return self.result == wire.Result.ACCEPTED


@dataclass(frozen=True)
class Param:
    name: str
    value: float | int
    param_type: int


def _params7(params) -> list[float]:
    p = [float(x) for x in params]
    if len(p) > 7:
        raise ValueError("COMMAND_LONG takes at most 7 params")
    return p + [NAN] * (7 - len(p))


class Commands:
    """COMMAND_LONG and parameter services of one link (one outstanding command per id)."""

    def __init__(self, link: Link, *, on_event=None):
        self.link = link
        self._locks: dict[int, asyncio.Lock] = {}
        self._param_types: dict[str, int] = {}
        self._on_event = on_event  # fn(kind: str, payload: dict) for the recorder / console

    def _event(self, kind: str, **payload) -> None:
        if self._on_event is not None:
            self._on_event(kind, payload)

    # ------------------------------------------------------------------------------------------
    async def command_long(
        self,
        command: int,
        params=(),
        *,
        ack_timeout: float = 0.5,
        retries: int = 5,
        retry_rejected_until: float | None = None,
        retry_interval: float = 0.5,
        two_acks: bool = False,
        second_ack_window: float = 1.0,
        target: tuple[int, int] | None = None,
    ) -> CommandOutcome:
        """Send a COMMAND_LONG and return its final result.

        - No ACK within ``ack_timeout``: resend (confirmation + 1), up to ``retries`` resends.
        - IN_PROGRESS: keep waiting (the timeout restarts).
        - TEMPORARILY_REJECTED: resend every ``retry_interval`` until the monotonic time
          ``retry_rejected_until`` (None: no retry), then return the rejection.
        - ``two_acks``: the first ACCEPTED is only the receiver's; wait for the second (real) one
          for up to ``second_ack_window`` s (if none comes, the first stands).
        """
        lock = self._locks.setdefault(command, asyncio.Lock())
        async with lock:
            return await self._command_long(
                command,
                _params7(params),
                ack_timeout,
                retries,
                retry_rejected_until,
                retry_interval,
                two_acks,
                second_ack_window,
                target,
            )

    async def _command_long(
        self, command, p, ack_timeout, retries, rejected_until, retry_interval, two_acks, second_ack_window, target
    ):
        link = self.link
        queue: asyncio.Queue = asyncio.Queue()

        def sub(msg, t):
            if msg.get_type() == "COMMAND_ACK" and msg.command == command:
                queue.put_nowait((t, int(msg.result)))

        unsub = link.subscribe(sub, ("COMMAND_ACK",))
        t_start = time.monotonic()
        acks: list = []
        attempts = 0
        confirmation = 0
        ts, tc = target or link.target
        try:
            while True:
                # Drop ACKs of an earlier attempt before resending.
                while not queue.empty():
                    queue.get_nowait()
                attempts += 1
                t_sent = time.monotonic()
                link.send(link.codec.command_long_encode(ts, tc, command, confirmation & 0xFF, *p))
                self._event("command_sent", command=command, params=p, attempt=attempts)
                confirmation += 1
                result = await self._await_result(queue, t_sent, ack_timeout, two_acks, second_ack_window, acks)
                if result is None:
                    if attempts > retries:
                        self._event("command_timeout", command=command, attempts=attempts)
                        return CommandOutcome(command, None, tuple(acks), attempts, time.monotonic() - t_start)
                    continue
                if (
                    result == wire.Result.TEMPORARILY_REJECTED
                    and rejected_until is not None
                    and time.monotonic() + retry_interval < rejected_until
                ):
                    await asyncio.sleep(retry_interval)
                    confirmation = 0
                    continue
                self._event("command_result", command=command, result=int(result), attempts=attempts)
                return CommandOutcome(command, result, tuple(acks), attempts, time.monotonic() - t_start)
        finally:
            unsub()

    @staticmethod
    async def _await_result(queue, t_sent, ack_timeout, two_acks, second_ack_window, acks):
        deadline = time.monotonic() + ack_timeout
        first: wire.Result | None = None
        while True:
            wait = deadline - time.monotonic()
            if wait <= 0:
                return first
            try:
                t, res = await asyncio.wait_for(queue.get(), wait)
            except TimeoutError:
                return first
            try:
                res = wire.Result(res)
            except ValueError:
                res = wire.Result.FAILED
            acks.append((round(t - t_sent, 6), int(res)))
            if res == wire.Result.IN_PROGRESS:
                deadline = time.monotonic() + ack_timeout
                continue
            if two_acks and first is None and res == wire.Result.ACCEPTED:
                first = res
                deadline = time.monotonic() + second_ack_window
                continue
            return res

    # ------------------------------------------------------------------------------------------
    # The commands a mission uses
    # ------------------------------------------------------------------------------------------
    async def arm(self, *, deadline_s: float = 10.0) -> CommandOutcome:
        """Arm; retry TEMPORARILY_REJECTED and DENIED (health checks still settling) until the deadline."""
        until = time.monotonic() + deadline_s
        while True:
            out = await self.command_long(wire.CMD_COMPONENT_ARM_DISARM, [1.0], retry_rejected_until=until)
            if out.accepted:
                return out
            if out.result == wire.Result.DENIED and time.monotonic() + 1.0 < until:
                await asyncio.sleep(1.0)
                continue
            if out.result is None and time.monotonic() < until:
                # No ACK at all (a lossy radio, a vehicle busy booting): keep asking until the
                # deadline; arming is idempotent, and the deadline bounds the wait.
                continue
            raise CommandError(
                wire.CMD_COMPONENT_ARM_DISARM,
                out.result,
                f"arming refused: {_result_name(out.result)} after {out.attempts} attempts",
            )

    async def disarm(self, *, force: bool = False) -> CommandOutcome:
        """Disarm. ``force`` (21196) disarms in the air: a kill, only on an explicit, confirmed action."""
        params = [0.0, float(wire.ARM_FORCE_MAGIC)] if force else [0.0]
        return await self.command_long(wire.CMD_COMPONENT_ARM_DISARM, params)

    async def set_mode(self, mode: wire.PX4Mode, *, deadline_s: float = 0.0) -> CommandOutcome:
        """DO_SET_MODE (custom) with PX4's two ACKs; TEMPORARILY_REJECTED retried until the deadline."""
        until = time.monotonic() + deadline_s if deadline_s > 0 else None
        return await self.command_long(
            wire.CMD_DO_SET_MODE, [1.0, float(mode.main), float(mode.sub)], two_acks=True, retry_rejected_until=until
        )

    async def land(self) -> CommandOutcome:
        """MAV_CMD_NAV_LAND at the current position (PX4: AUTO.LAND); all params NaN as PX4 accepts."""
        return await self.command_long(wire.CMD_NAV_LAND, [NAN] * 7)

    async def request_message(self, message_id: int, *, ack_timeout: float = 0.5) -> CommandOutcome:
        return await self.command_long(wire.CMD_REQUEST_MESSAGE, [float(message_id)], ack_timeout=ack_timeout)

    # ------------------------------------------------------------------------------------------
    # Parameters
    # ------------------------------------------------------------------------------------------
    async def read_param(self, name: str, *, timeout: float = 0.7, retries: int = 6) -> Param:
        """PARAM_REQUEST_READ by name; the PARAM_VALUE decoded (bytewise ints). ParamError on no answer
        after ``retries + 1`` requests (``read_params`` of one name)."""
        return (await self.read_params([name], timeout=timeout, rounds=retries + 1))[name]

    async def read_params(self, names, *, timeout: float = 0.7, rounds: int = 10) -> dict[str, Param]:
        """Read several parameters in rounds: each round requests every name still unanswered and
        waits ``timeout`` for their PARAM_VALUEs. On a lossy radio (30 % each way: half of all
        request/answer pairs lost) a fixed per-name retry count fails somewhere in a list of 20;
        rounds give every name ``rounds`` chances for the price of ``rounds`` timeouts in all."""
        link = self.link
        names = list(dict.fromkeys(names))
        for n in names:
            if len(n) > 16:
                raise ParamError(f"parameter name {n!r} longer than 16 characters")
        got: dict[str, Param] = {}
        ts, tc = link.target

        def take(m, _t=None) -> None:
            if m.get_type() == "PARAM_VALUE":
                name = wire.param_id_str(m.param_id)
                if name in wanted and name not in got:
                    got[name] = Param(name, wire.decode_param_value(m.param_value, m.param_type), int(m.param_type))
                    answered.set()

        wanted = set(names)
        answered = asyncio.Event()
        unsubscribe = link.subscribe(take, ("PARAM_VALUE",))
        try:
            for _ in range(rounds):
                missing = [n for n in names if n not in got]
                if not missing:
                    break
                for n in missing:
                    link.send(link.codec.param_request_read_encode(ts, tc, n.encode("ascii"), -1))
                t_end = time.monotonic() + timeout
                while any(n not in got for n in missing) and (left := t_end - time.monotonic()) > 0:
                    answered.clear()
                    try:
                        await asyncio.wait_for(answered.wait(), left)
                    except TimeoutError:
                        break
        finally:
            unsubscribe()
        missing = [n for n in names if n not in got]
        if missing:
            raise ParamError(
                f"parameter {missing[0]}: no answer after {rounds} requests (unknown name?)"
                + (f"; also unanswered: {', '.join(missing[1:])}" if len(missing) > 1 else "")
            )
        for p in got.values():
            self._param_types[p.name] = p.param_type
        return {n: got[n] for n in names}

    async def set_param(
        self, name: str, value: float | int, *, param_type: int | None = None, timeout: float = 0.7, retries: int = 6
    ) -> Param:
        """PARAM_SET with PX4's encoding; confirmed only by the echoed PARAM_VALUE carrying the value."""
        link = self.link
        if param_type is None:
            param_type = self._param_types.get(name)
        if param_type is None:
            param_type = (await self.read_param(name)).param_type
        encoded = wire.encode_param_value(value, param_type)
        want = wire.decode_param_value(encoded, param_type)
        ts, tc = link.target
        last = None
        for _ in range(retries + 1):
            waiter = asyncio.ensure_future(
                link.wait_for(
                    lambda m: m.get_type() == "PARAM_VALUE" and wire.param_id_str(m.param_id) == name,
                    timeout,
                    ("PARAM_VALUE",),
                )
            )
            await asyncio.sleep(0)
            link.send(link.codec.param_set_encode(ts, tc, name.encode("ascii"), encoded, param_type))
            self._event("param_set", name=name, value=value, param_type=param_type)
            msg = await waiter
            if msg is None:
                continue
            got = wire.decode_param_value(msg.param_value, msg.param_type)
            last = got
            if _same_value(got, want):
                self._event("param_confirmed", name=name, value=got)
                return Param(name, got, int(msg.param_type))
        if last is None:
            raise ParamError(f"parameter {name}: set to {value} not acknowledged")
        raise ParamError(f"parameter {name}: set to {value} but the vehicle reports {last}")


def _same_value(a, b) -> bool:
    if isinstance(a, int) and isinstance(b, int):
        return a == b
    fa, fb = float(a), float(b)
    return fa == fb or (math.isnan(fa) and math.isnan(fb))


def _result_name(result) -> str:
    return "no ACK" if result is None else wire.Result(result).name
