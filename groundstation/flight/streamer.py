"""The setpoint streamer: SET_POSITION_TARGET_LOCAL_NED at the mission's rate on absolute deadlines.

Tick k is due at t_k = t_0 + k / rate on ``time.monotonic``. Who puts it on the wire
(``StreamerConfig.sender``, the mission's ``stream.sender``):

- ``process`` (the default, on a UDP link): the streamer thread prepares the ticks BATCH at a time,
  tick k of a batch at t_k - LEAD_PERIODS / rate (the setpoint for t_k, packed: one wake-up of the
  thread for BATCH ticks), and a sender process of its own sends each at t_k from the link's
  socket (``groundstation.flight.sender_process``: no GIL in common with the ground station, so
  the event loop, the recorder and the garbage collector cannot delay a send). A tick the thread
  could not hand over in time is skipped; the sender sends nothing it was not given. A new
  program (a hold, a swapped plan: ``reprogram``) wakes the thread, which replaces every tick
  the sender holds and can still send: a change reaches the wire within milliseconds.
- ``thread`` (and on a serial line, where two writers would interleave their packets' bytes):
  the thread sleeps until the deadline (``time.sleep``: an asyncio timer rounds up to the
  millisecond and waits behind whatever the event loop is doing) and sends. After a stall it sends
  the setpoint for NOW.

Either way it counts the deadlines it skipped: never a burst of stale setpoints. Each setpoint is time-indexed:
the program maps the monotonic time of the send to (t_plan, r(t_plan)), r the 14-value ENU
reference of ``planner.plan.Plan.setpoint``; ``wire.setpoint_enu_to_ned`` makes the NED fields.

type_mask 0 (position, velocity, acceleration, yaw and yaw rate all used), MAV_FRAME_LOCAL_NED; when
the vehicle understands the private dialect (sim_link), GS_SETPOINT_JERK and GS_SETPOINT_SEQ follow
each message 84 (in addition to it, never instead).

It STOPS, for good, as soon as its producer is unhealthy (a health check returns a reason, the
program raises or returns a non-finite setpoint, the sender process ends or falls silent): a stale
setpoint must never be flown, so PX4's own offboard-loss failsafe (COM_OF_LOSS_T, pinned by the
mission) takes over; ``stop`` makes the sender process discard what it holds at once. The only call
it makes per tick besides sending is ``on_sent`` (the recorder's non-blocking enqueue), with the
time the setpoint was really sent.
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
from groundstation.flight import sender_process
from groundstation.flight.cpu_meter import process_cpu_s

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


#: The sender process's real-time priority (SCHED_FIFO, 1-99). Measured (bench/stream.py, this
#: 2-core machine): at nice -10 the sender woke within 0.2 ms of its deadline at p99, but now and
#: then 1-3 ms late, whatever ran on its core finishing its time slice first (the kernel's EEVDF
#: scheduler lets the running task run to its slice's end): those few wake-ups were the stream's
#: p99 at the receiver. A SCHED_FIFO process preempts every normal task at once. It sleeps 99 %
#: of the time and uses 1-2 % of a core, so it takes nothing the others would use; PX4 SITL's own
#: real-time threads (run as root: 25 of its 27, priorities up to 99) above 10 still preempt it.
SENDER_RT_PRIORITY = 10


@dataclass(frozen=True)
class StreamerConfig:
    rate_hz: float = 100.0
    send_private: bool = False  # GS_SETPOINT_JERK + GS_SETPOINT_SEQ (sim_link dialect)
    thread_nice: int | None = STREAMER_NICE  # None: leave the thread's priority alone
    #: "process": the thread prepares each tick ahead and a sender process of its own sends it at
    #: its deadline (groundstation.flight.sender_process; UDP links); "thread": the thread sends.
    sender: str = "process"
    #: the sender process's SCHED_FIFO priority (None: only the nice above)
    sender_rt_priority: int | None = SENDER_RT_PRIORITY

    def __post_init__(self):
        if not (1.0 <= self.rate_hz <= 1000.0):
            raise ValueError(f"stream rate {self.rate_hz} Hz outside 1..1000")
        if self.sender_rt_priority is not None and not (1 <= self.sender_rt_priority <= 99):
            raise ValueError(f"sender real-time priority {self.sender_rt_priority} outside 1..99")
        if self.sender not in ("process", "thread"):
            raise ValueError(f"stream sender {self.sender!r}: 'process' or 'thread'")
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
    #: who sends: "process (pid N, nice -10)", or "thread" and why not a process
    sender: str | None = None
    sender_dropped: int = 0  # ticks the sender process woke too late for (counted in skipped too)
    replaced: int = 0  # process mode: held ticks prepared again for a new program
    replace_too_late: int = 0  # ... of which the sender had already sent (or dropped) the old one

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
        self._wake = threading.Event()  # process mode: a new program, or the stop
        self._generation = 0  # counts reprogram() calls
        self._thread: threading.Thread | None = None
        self._done: asyncio.Future | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sender: sender_process.SenderProcess | None = None
        self._sender_final_cpu_s: float | None = None

    # ------------------------------------------------------------------------------------------
    def set_program(self, program: Program) -> None:
        """Swap the program (one assignment: the thread sees the old or the new, atomically).
        In process mode the ticks already handed over are prepared again from it (``reprogram``)."""
        self._program = program
        self.reprogram()

    def reprogram(self) -> None:
        """What the program returns has changed (a new program, or a plan swapped under it):
        wake the thread, which prepares again every tick the sender process holds and can
        still send (any thread; the thread-mode streamer evaluates each tick just before its
        send and has nothing to redo)."""
        self._generation += 1
        self._wake.set()

    def sender_cpu_s(self) -> float | None:
        """The sender process's CPU so far (s; its last reading once it has ended), None without
        one (thread mode, not started) or without /proc."""
        sender = self._sender
        if sender is None:
            return None
        final = self._sender_final_cpu_s
        return final if final is not None else process_cpu_s(sender.proc.pid)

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
        self._wake.set()
        sender = self._sender
        if sender is not None:
            sender.stop()  # at once, from this thread: what it holds is never sent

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
            endpoint = self.link.udp_endpoint() if self.config.sender == "process" else None
            if endpoint is not None:
                reason = self._process_body(*endpoint)
            else:
                self.stats.sender = (
                    "thread"
                    if self.config.sender == "thread"
                    else "thread (a sender process needs a UDP link with a known vehicle address)"
                )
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
        return self._evaluate_with(self.link.codec, t, seq, time_boot_ms)

    def _evaluate_with(self, codec, t: float, seq: int, time_boot_ms: int):
        """(t_plan, r, msgs, ned) for monotonic time t, or a stop reason (str)."""
        try:
            t_plan, r = self._program(t)
            r = np.asarray(r, dtype=float)
        except Exception as exc:
            return f"unhealthy: setpoint producer failed: {exc!r}"
        if r.shape != (14,) or not np.all(np.isfinite(r)) or not math.isfinite(t_plan):
            return "unhealthy: setpoint producer returned a non-finite setpoint"
        msgs, ned = encode_setpoint(
            codec, None, self.link.target, time_boot_ms, seq, t_plan, r, self.config.send_private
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
            why = self._unhealthy(now)
            if why is not None:
                return why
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
            self._record_sent(now, t_plan, seq, r, ned, late)
            seq += 1
            k += 1
        return self.stats.stop_reason or "stopped"

    # ------------------------------------------------------------------------------------------
    def _process_body(self, sock, peer, shared_seq) -> str:
        """Process mode: the ticks are prepared ``sender_process.BATCH`` at a time, the first of a
        batch ``LEAD_PERIODS`` periods before its deadline (each the same setpoint, evaluated at
        its deadline's time, as the thread would send), and handed to the sender process, which
        sends each at its deadline. A tick that can no longer be handed over in time is skipped
        (the first deadline far enough ahead is handed over next: never a burst). A new program
        (``set_program``, ``reprogram``) wakes the thread at once: every slot the sender still
        holds and can still send is prepared again and replaces the old one there. The sender's
        reports give the real send times (and which version of a slot went out), which are what
        ``on_sent`` and the stats see."""
        period = 1.0 / self.config.rate_hz
        rate = self.config.rate_hz
        lead = max(sender_process.LEAD_PERIODS * period, 1.5 * sender_process.MIN_HANDOVER_S)
        batch = sender_process.BATCH
        min_handover = sender_process.MIN_HANDOVER_S
        link = self.link
        st = self.stats
        stop = self._stop
        wake = self._wake
        codec = link.second_stream_codec()
        sender = sender_process.SenderProcess(sock, peer, period, shared_seq.fd)
        self._sender = sender
        if stop.is_set():
            sender.stop()
        # h -> (deadline, seq, t_plan, r, ned, types, n_bytes, k): each hand-over until its report
        # (in hand-over order: the last entry of a slot is its latest version)
        pending: dict[int, tuple] = {}
        st.sender = f"process (pid {sender.proc.pid}, starting)"
        h = 0

        def prepare(j: int, seq: int) -> bytes | str:
            """Slot j's record (a new hand-over id), or why the stream must stop."""
            nonlocal h
            deadline = t0 + j * period
            prepared = self._evaluate_with(codec, deadline, seq, link.time_boot_ms(deadline))
            if isinstance(prepared, str):
                return prepared
            t_plan, r, msgs, ned = prepared
            datagrams = [wire.pack_next(codec, msg) for msg in msgs]
            h = (h + 1) % sender_process.READY_K  # never READY's id
            pending[h] = (deadline, seq, t_plan, r, ned, [m.get_type() for m in msgs], sum(map(len, datagrams)), j)
            return sender_process.pack_tick(deadline, j, datagrams, h)

        try:
            if not sender.wait_ready(5.0):
                return "unhealthy: the setpoint sender process did not start"
            # Raised once it is ready, not while its interpreter starts (20-40 ms of CPU that, at
            # SCHED_FIFO, would hold a core from everything else; the bench's baseline did
            # worse, building pymavlink's dialect at SCHED_FIFO: 0.4 s of a core).
            prio = raise_process_priority(sender.proc.pid, self.config.thread_nice, self.config.sender_rt_priority)
            st.sender = f"process (pid {sender.proc.pid}, {prio})"
            t0 = time.monotonic() + lead
            k = 0  # the next slot to prepare
            seq = 0
            generation = self._generation
            while not stop.is_set():
                wake_at = t0 + k * period - lead
                now = time.monotonic()
                if now < wake_at:
                    wake.wait(wake_at - now)
                    wake.clear()  # before the generation is read: a change after it wakes the next wait
                self._take_reports(sender.reports(), pending)
                if stop.is_set():
                    break
                now = time.monotonic()
                if self._generation != generation:
                    # A new program: every held slot the sender can still send, prepared again.
                    generation = self._generation
                    first = math.ceil((now + min_handover - t0) * rate)
                    held = {e[7]: e[1] for e in pending.values()}  # slot -> seq, not yet reported
                    records = []
                    for j in sorted(held):
                        if j >= first:
                            rec = prepare(j, held[j])
                            if isinstance(rec, str):
                                return rec
                            records.append(rec)
                    if records:
                        st.replaced += len(records)
                        why = sender.hand_over(b"".join(records))
                        if why is not None:
                            return f"unhealthy: {why}"
                    now = time.monotonic()
                if now < wake_at:
                    continue  # woken early (a new program): back to sleep until the batch is due
                if t0 + k * period - now < min_handover:
                    # Too late to hand this deadline over: skip to the first one far enough ahead.
                    due = math.ceil((now + min_handover - t0) * rate)
                    st.skipped += due - k
                    st.stalls += 1
                    k = due
                    continue
                why = self._unhealthy(now) or self._sender_health(sender, pending, now)
                if why is not None:
                    return why
                records = []
                late = 0
                for j in range(k, k + batch):
                    if self.stall_hook is not None:
                        self.stall_hook(j)
                    if t0 + j * period - time.monotonic() < min_handover:
                        late += 1  # stalled while preparing: this slot can no longer be reached
                        continue
                    rec = prepare(j, seq)
                    if isinstance(rec, str):
                        return rec
                    records.append(rec)
                    seq += 1
                if late:
                    st.skipped += late
                    st.stalls += 1
                if records:
                    why = sender.hand_over(b"".join(records))
                    if why is not None:
                        return f"unhealthy: {why}"
                k += batch
            return self.stats.stop_reason or "stopped"
        finally:
            self._sender_final_cpu_s = process_cpu_s(sender.proc.pid)
            self._take_reports(sender.close(), pending)

    def _unhealthy(self, now: float) -> str | None:
        """The stop reason of the first health check that fails, else None."""
        for check in self.health:
            why = check(now)
            if why is not None:
                return f"unhealthy: {why}"
        return None

    def _sender_health(self, sender, pending: dict, now: float) -> str | None:
        code = sender.proc.poll()
        if code is not None:
            return f"unhealthy: the setpoint sender process exited (status {code})"
        if pending:
            oldest = next(iter(pending.values()))[0]  # handed over in deadline order
            if now - oldest > 0.25:
                return f"unhealthy: the setpoint sender process silent for {now - oldest:.2f} s"
        return None

    def _take_reports(self, reports, pending: dict) -> None:
        st = self.stats
        by_type = st.sent_by_type
        for h, t_send, status, refused in reports:
            entry = pending.pop(h, None)
            if entry is None:
                continue
            deadline, seq, t_plan, r, ned, types, n_bytes, _k = entry
            if status == sender_process.SUPERSEDED:
                continue  # its slot went out (or not) as the newer hand-over, reported as that
            if status == sender_process.TOO_LATE:
                st.replace_too_late += 1  # the older version of its slot had gone out already
                continue
            if status == sender_process.DROPPED:
                st.skipped += 1
                st.stalls += 1
                st.sender_dropped += 1
                continue
            late = t_send - deadline
            if late > st.max_late_s:
                st.max_late_s = late
            st.send_failed += refused
            if refused == 0:
                for kind in types:
                    by_type[kind] = by_type.get(kind, 0) + 1
            self.link.count_sent(len(types) - refused, n_bytes, refused)
            self._record_sent(t_send, t_plan, seq, r, ned, late)

    def _record_sent(self, t: float, t_plan: float, seq: int, r: np.ndarray, ned: dict, late: float) -> None:
        """One setpoint on the wire at ``t``: the stats, ``last_setpoint`` and ``on_sent``."""
        st = self.stats
        self.last_setpoint = (t, t_plan, r)
        st.sent += 1
        if st.t_first is None:
            st.t_first = t
        st.t_last = t
        if self.on_sent is not None:
            self.on_sent(t, t_plan, seq, r, ned, late)


def raise_process_priority(pid: int, nice: int | None, rt_priority: int | None = None) -> str:
    """Make another process (the sender) SCHED_FIFO at ``rt_priority``, or where that is refused
    (it needs CAP_SYS_NICE, as a negative nice does) give it ``nice``; returns what was done, as
    raise_thread_priority does."""
    import os

    if rt_priority is not None and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(rt_priority))
            return f"SCHED_FIFO {os.sched_getparam(pid).sched_priority}"
        except PermissionError:
            pass  # no CAP_SYS_NICE: the nice below is refused too, and says so
        except OSError as exc:
            return f"priority unchanged ({exc.strerror})"
    if nice is None:
        return "priority unchanged (not asked)"
    try:
        os.setpriority(os.PRIO_PROCESS, pid, nice)
    except PermissionError:
        return f"nice {os.getpriority(os.PRIO_PROCESS, pid)} (SCHED_FIFO or nice {nice} needs CAP_SYS_NICE)"
    except OSError as exc:
        return f"priority unchanged ({exc.strerror})"
    return f"nice {os.getpriority(os.PRIO_PROCESS, pid)}"


def _set_once(fut: asyncio.Future, value) -> None:
    if not fut.done():
        fut.set_result(value)
