"""The setpoint streamer: SET_POSITION_TARGET_LOCAL_NED at the mission's rate on absolute deadlines.

Tick k is due at t_k = t_0 + k / rate on ``time.monotonic``; the streamer sleeps until the
deadline (a dedicated thread with ``time.sleep``: an asyncio timer rounds up to the millisecond and
waits behind whatever the event loop is doing). After a stall it sends the setpoint for NOW and
counts the deadlines it skipped: never a burst of stale setpoints. Each setpoint is time-indexed:
the program maps the monotonic time of the send to (t_plan, r(t_plan)), r the 14-value ENU
reference of ``planner.plan.Plan.setpoint``; ``wire.setpoint_enu_to_ned`` makes the NED fields.

type_mask 0 (position, velocity, acceleration, yaw and yaw rate all used), MAV_FRAME_LOCAL_NED; when
the vehicle understands the private dialect (sim_link), GS_SETPOINT_JERK and GS_SETPOINT_SEQ follow
each message 84 (in addition to it, never instead).

It STOPS, for good, as soon as its producer is unhealthy (a health check returns a reason, the
program raises or returns a non-finite setpoint): a stale setpoint must never be flown, so PX4's own
offboard-loss failsafe (COM_OF_LOSS_T, pinned by the mission) takes over. The only call it makes
per tick besides sending is ``on_sent`` (the recorder's non-blocking enqueue).
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from groundstation import wire

#: program(t_mono) -> (t_plan, r14 in the vehicle's local ENU frame)
Program = Callable[[float], tuple[float, np.ndarray]]
#: health(t_mono) -> None when healthy, else the reason to stop
HealthCheck = Callable[[float], "str | None"]
#: on_sent(t_mono, t_plan, seq, r14, ned_fields, lateness_s) -- must not block (the recorder's enqueue)
OnSent = Callable[[float, float, int, np.ndarray, dict, float], None]


#: A setpoint prepared for its deadline is sent as is if the thread wakes within this of the
#: deadline (at mission speeds the plan moves about a millimetre in 1 ms); later, the one for NOW is made.
PREPARED_MAX_AGE_S = 0.001


#: The streamer thread's nice value. Woken at its deadline, the thread competes for a core with
#: everything else on the laptop (the autopilot's SITL, the viewer, a browser); at nice -10 the
#: kernel's scheduler (CFS) weighs it 9.3 x a nice-0 thread, and the thread still sleeps 99 % of
#: the time, so it takes nothing from the others that they would use. Raising it needs
#: CAP_SYS_NICE (root, or ``setcap cap_sys_nice+ep`` on the interpreter): without it the thread
#: stays at nice 0 and the flight's summary says so.
STREAMER_NICE = -10

#: The interpreter's GIL switch interval while a mission flies (sys.setswitchinterval; Python's
#: default is 5 ms). Woken at its deadline while another thread holds the GIL (the event loop
#: parsing MAVLink, the recorder's writer), the streamer thread waits this long before it asks
#: for it, and then until the holder reaches its next bytecode. Measured at the receiver
#: (bench/stream.py --quick --case plain, 14 flights per setting interleaved in three sessions, the
#: deviations pooled, against a bare sender process at the streamer's nice in the same runs,
#: 2-core machine): 0.5 ms 1.92 x the bare sender's p99 (per flight median 1.85, 0.47-2.90),
#: 0.1 ms 0.98 x (median 1.18, 0.75-2.22); one session of the three (5 flights each) saw no
#: difference. 0.05 ms: 2.45 x over 4 flights (the event loop and
#: the writer then trade the GIL so often that the woken streamer loses it to them). Its cost is
#: below what bench/flight_cpu.py --quick can see here: steady flight 8.7-21.7 % of one core
#: (median 12.9, 4 flights) at 0.1 ms against 10.7-17.5 % (median 14.4, 3 flights) at 0.5 ms.
GIL_SWITCH_INTERVAL_S = 0.0001


@dataclass(frozen=True)
class StreamerConfig:
    rate_hz: float = 100.0
    send_private: bool = False  # GS_SETPOINT_JERK + GS_SETPOINT_SEQ (sim_link dialect)
    thread_nice: int | None = STREAMER_NICE  # None: leave the thread's priority alone

    def __post_init__(self):
        if not (1.0 <= self.rate_hz <= 1000.0):
            raise ValueError(f"stream rate {self.rate_hz} Hz outside 1..1000")
        if self.thread_nice is not None and not (-20 <= self.thread_nice <= 19):
            raise ValueError(f"thread nice {self.thread_nice} outside -20..19")


def raise_thread_priority(nice: int | None) -> str:
    """Set the CALLING thread's nice value (Linux: setpriority on its thread id acts on that
    thread alone). Returns what was done, for the flight's summary: "nice -10", or why not."""
    import os

    if nice is None:
        return "unchanged (not asked)"
    if not hasattr(os, "setpriority"):
        return "unchanged (no setpriority on this system)"
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except PermissionError:
        return f"nice {os.getpriority(os.PRIO_PROCESS, threading.get_native_id())} (nice {nice} needs CAP_SYS_NICE)"
    except OSError as exc:
        return f"unchanged ({exc.strerror})"
    return f"nice {os.getpriority(os.PRIO_PROCESS, threading.get_native_id())}"


@dataclass
class StreamerStats:
    sent: int = 0
    skipped: int = 0  # deadlines passed without a send (stalls)
    stalls: int = 0  # occasions on which at least one deadline was skipped
    max_late_s: float = 0.0  # worst lateness of a send behind its deadline
    #: messages the socket accepted, per MAVLink type (SET_POSITION_TARGET_LOCAL_NED, and with the
    #: private dialect GS_SETPOINT_JERK and GS_SETPOINT_SEQ)
    sent_by_type: dict[str, int] = field(default_factory=dict)
    send_failed: int = 0  # messages the socket refused (buffer full, link closed)
    t_first: float | None = None
    t_last: float | None = None
    stop_reason: str | None = None
    priority: str | None = None  # the thread's priority as raise_thread_priority left it

    def rate(self) -> float:
        if self.t_first is None or self.t_last is None or self.t_last <= self.t_first:
            return 0.0
        return (self.sent - 1) / (self.t_last - self.t_first)


class LoopHealth:
    """Event-loop liveness for the streamer thread: ``run()`` beats every ``period`` on the loop;
    ``check`` reports the loop unhealthy when no beat came for ``max_silence`` s."""

    def __init__(self, period: float = 0.05, max_silence: float = 0.5):
        self.period = period
        self.max_silence = max_silence
        self.last = time.monotonic()

    async def run(self) -> None:
        while True:
            self.last = time.monotonic()
            await asyncio.sleep(self.period)

    def check(self, now: float) -> str | None:
        silence = now - self.last
        return None if silence <= self.max_silence else f"event loop silent for {silence:.2f} s"


class GcPauses:
    """gc callback: the longest garbage-collection pause (every thread waits for it, the streamer
    thread's deadlines too), and how many collections the flight saw."""

    def __init__(self):
        self.max_s = 0.0
        self.count = 0
        self._t = None

    def reset(self) -> None:
        self.max_s, self.count = 0.0, 0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t = time.perf_counter()
        elif self._t is not None:
            self.max_s = max(self.max_s, time.perf_counter() - self._t)
            self.count += 1
            self._t = None


def encode_setpoint(
    codec,
    dialect,
    target: tuple[int, int],
    time_boot_ms: int,
    seq: int,
    t_plan: float,
    r14: np.ndarray,
    send_private: bool,
) -> tuple[list, dict]:
    """The messages of one tick (message 84, type_mask 0, LOCAL_NED, and optionally the private
    pair) and the NED fields put on the wire."""
    f = wire.setpoint_enu_to_ned(r14)
    ts, tc = target
    msgs = [
        codec.set_position_target_local_ned_encode(
            time_boot_ms,
            ts,
            tc,
            wire.MAV_FRAME_LOCAL_NED,
            0,
            f["x"],
            f["y"],
            f["z"],
            f["vx"],
            f["vy"],
            f["vz"],
            f["afx"],
            f["afy"],
            f["afz"],
            f["yaw"],
            f["yaw_rate"],
        )
    ]
    if send_private:
        msgs.append(
            codec.gs_setpoint_jerk_encode(
                time_boot_ms, seq & 0xFFFFFFFF, float(t_plan), f["jx"], f["jy"], f["jz"], ts, tc
            )
        )
        msgs.append(codec.gs_setpoint_seq_encode(time_boot_ms, seq & 0xFFFFFFFF, float(t_plan), ts, tc))
    return msgs, f


class Streamer:
    """One streaming session (start once; once stopped it never restarts).

    ``link`` needs ``send_threadsafe(msg)``, ``codec``, ``target`` and
    ``time_boot_ms(t)`` (``groundstation.vehicle.link.Link``). ``stall_hook(k)`` is called every tick before
    the deadline check (tests inject a blocking sleep there).
    """

    def __init__(
        self,
        link,
        config: StreamerConfig,
        program: Program,
        *,
        health: Sequence[HealthCheck] = (),
        on_sent: OnSent | None = None,
        on_stop: Callable[[str], None] | None = None,
        stall_hook: Callable[[int], None] | None = None,
    ):
        self.link = link
        self.config = config
        self._program = program
        self.health = list(health)
        self.on_sent = on_sent
        self.on_stop = on_stop
        self.stall_hook = stall_hook
        self.stats = StreamerStats()
        self.last_setpoint: tuple[float, float, np.ndarray] | None = None  # (t_mono, t_plan, r14)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._done: asyncio.Future | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    # ------------------------------------------------------------------------------------------
    def set_program(self, program: Program) -> None:
        """Swap the program (one assignment: the thread sees the old or the new, atomically)."""
        self._program = program

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("a streamer runs once; create a new one")
        try:
            self._loop = asyncio.get_running_loop()
            self._done = self._loop.create_future()
        except RuntimeError:
            self._loop = None
        self._thread = threading.Thread(target=self._run, name="setpoint-streamer", daemon=True)
        self._thread.start()

    def stop(self, reason: str = "stopped") -> None:
        if self.stats.stop_reason is None:
            self.stats.stop_reason = reason
        self._stop.set()

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    async def wait(self) -> str:
        """Wait (without blocking the loop) until the thread has ended; returns the stop reason."""
        if self._done is None:
            raise RuntimeError("streamer not started from an event loop")
        return await asyncio.shield(self._done)

    # ------------------------------------------------------------------------------------------
    def _run(self) -> None:
        reason = "stopped"
        self.stats.priority = raise_thread_priority(self.config.thread_nice)
        try:
            reason = self._loop_body()
        except BaseException as exc:  # a bug: stop streaming, say why
            reason = f"streamer error: {exc!r}"
        finally:
            if self.stats.stop_reason is None:
                self.stats.stop_reason = reason
            final = self.stats.stop_reason
            if self.on_stop is not None:
                try:
                    self.on_stop(final)
                except Exception:
                    pass
            if self._loop is not None and self._done is not None:
                try:
                    self._loop.call_soon_threadsafe(_set_once, self._done, final)
                except RuntimeError:  # loop already closed
                    pass

    def _evaluate(self, t: float, seq: int, time_boot_ms: int):
        """(t_plan, r, msgs, ned) for monotonic time t, or a stop reason (str)."""
        try:
            t_plan, r = self._program(t)
            r = np.asarray(r, dtype=float)
        except Exception as exc:
            return f"unhealthy: setpoint producer failed: {exc!r}"
        if r.shape != (14,) or not np.all(np.isfinite(r)) or not math.isfinite(t_plan):
            return "unhealthy: setpoint producer returned a non-finite setpoint"
        msgs, ned = encode_setpoint(
            self.link.codec, None, self.link.target, time_boot_ms, seq, t_plan, r, self.config.send_private
        )
        return t_plan, r, msgs, ned

    def _loop_body(self) -> str:
        period = 1.0 / self.config.rate_hz
        rate = self.config.rate_hz
        link = self.link
        st = self.stats
        by_type = st.sent_by_type
        stop = self._stop
        t0 = time.monotonic()
        k = 0
        seq = 0
        while not stop.is_set():
            if self.stall_hook is not None:
                self.stall_hook(k)
            deadline = t0 + k * period
            # The setpoint for the deadline is evaluated BEFORE sleeping, so that the send right
            # after waking is all that stands between the deadline and the wire.
            prepared = self._evaluate(deadline, seq, link.time_boot_ms(deadline))
            if isinstance(prepared, str):
                return prepared
            now = time.monotonic()
            if now < deadline:
                time.sleep(deadline - now)
                now = time.monotonic()
            # Deadlines that passed while we were late are skipped, not made up: the setpoint
            # sent is the one for NOW. A send more than half a period late takes the next
            # deadline's slot, so that two sends are never less than half a period apart.
            due = int((now - t0) * rate + 0.5)
            if due > k:
                st.skipped += due - k
                st.stalls += 1
                k = due
            if stop.is_set():
                break
            late = now - (t0 + k * period)  # negative when this send took the next slot
            if late > st.max_late_s:
                st.max_late_s = late
            for check in self.health:
                why = check(now)
                if why is not None:
                    return f"unhealthy: {why}"
            if now - deadline > PREPARED_MAX_AGE_S:
                # Woke late: the prepared setpoint is for a time already past; send NOW's.
                prepared = self._evaluate(now, seq, link.time_boot_ms(now))
                if isinstance(prepared, str):
                    return prepared
            t_plan, r, msgs, ned = prepared
            for msg in msgs:
                if link.send_threadsafe(msg):
                    kind = msg.get_type()
                    by_type[kind] = by_type.get(kind, 0) + 1
                else:
                    st.send_failed += 1
            self.last_setpoint = (now, t_plan, r)
            st.sent += 1
            if st.t_first is None:
                st.t_first = now
            st.t_last = now
            if self.on_sent is not None:
                self.on_sent(now, t_plan, seq, r, ned, late)
            seq += 1
            k += 1
        return self.stats.stop_reason or "stopped"


def _set_once(fut: asyncio.Future, value) -> None:
    if not fut.done():
        fut.set_result(value)
