"""The setpoint sender: a process of its own that puts prepared setpoints on the wire at their deadlines.

Why a process. The streamer thread shares the ground station's interpreter: woken at its deadline
while the event loop (parsing MAVLink), the recorder's writer or a garbage collection holds the
GIL, it waits for them before it can send (bench/stream.py: its p99 period deviation at the
receiver 1.0-2.75 x a bare sender process's under the same load, its own wake-up 0.1-0.3 ms later
at p99). Here the streamer thread PREPARES the ticks ``BATCH`` at a time, the first of them ``LEAD_PERIODS``
periods before its deadline: the setpoint of each deadline's time, packed (sequence number,
signature) into the bytes of its MAVLink messages;
this process, single-threaded and importing nothing but the standard library, holds them and sends
them at their deadlines from the link's own UDP socket (the same source port: the vehicle sees one
ground station), each packet numbered as it leaves from the MAVLink sequence counter it shares with
the ground station (``groundstation/wire/sequence.py``, loaded by path): one sequence on the wire,
as PX4 counts it. Nothing the ground station does can hold this process's interpreter.

Safety, the same as the thread's. It sends only what it was given, each tick at most once, and
nothing when its queue runs dry: a stalled or dead ground station stops the stream within
``HORIZON_PERIODS`` periods and PX4's offboard-loss failsafe (COM_OF_LOSS_T) takes over, as with the thread. It
discards its queue and exits on a STOP record, when the pipe from the ground station closes (the
ground station ended, even killed: what it holds then, at most ``HORIZON_PERIODS`` of ticks, may go out
while the kernel tears the dead process down) or when its parent process changes. Woken more
than half a period late, it sends the next tick in the late one's slot and drops the late one
(counted): never a burst of two; a tick more than half a period past its deadline with no newer
one (handed over late by a stalled ground station) is dropped, never sent stale.

Replacement. A tick record for a slot k it still holds replaces that tick (the old one reported
SUPERSEDED): when the program changes (a hold, a spliced re-plan), the streamer hands over again
every slot from the first it can still reach, so that the change reaches the wire within a few
milliseconds, not a batch later. A replacement for a slot already sent or dropped is reported
TOO_LATE and not sent: each slot goes out at most once.

Pipes (both little-endian, each record far below PIPE_BUF, so that every write is atomic):
- ground station -> sender: records ``<B d I I H`` (kind 1 = tick, 2 = stop; deadline on
  ``time.monotonic``, CLOCK_MONOTONIC, which both processes share; the slot k (tick index); the
  hand-over id h, one per record; payload length), then the payload: ``<H`` length + bytes, per
  MAVLink message (one datagram each).
- sender -> ground station: reports ``<I d B B`` (hand-over id h, the monotonic time it sent at,
  status SENT / DROPPED / READY / SUPERSEDED / TOO_LATE, messages the socket refused). READY
  (h = 0xFFFFFFFF) once at start-up.

The child runs this file by path (``python -I``), not the package: it must start in tens of
milliseconds and owe nothing to JAX or NumPy.
"""

from __future__ import annotations

import os
import select
import socket
import struct
import sys
import time
from collections import deque

#: How far ahead of its deadline the streamer thread hands a tick over, in periods (25 ms at
#: 100 Hz): a stall of the ground station's interpreter shorter than this does not reach the wire
#: at all. A program swap (a hold, a spliced re-plan) reaches the wire this much later than with
#: the thread. The half period puts the thread's wake-ups (and its work: the plan's evaluation,
#: the packing) midway between two sends, not on the sender's deadlines, where they competed with
#: the sender process for a core.
LEAD_PERIODS = 2.5
#: Ticks prepared and handed over per wake-up of the streamer thread. Its cost is per wake-up far
#: more than per tick (caches gone cold after each sleep: the same tick cost 8-20 x as much at
#: 100 Hz as in a tight loop), and a program change does not wait for the batch (replacement).
BATCH = 5
#: The most this process holds: the ticks of the next batch are handed over up to this many
#: periods ahead of their deadlines (what a dead ground station may still send).
HORIZON_PERIODS = LEAD_PERIODS + BATCH - 1
#: A tick handed over later than this before its deadline is skipped (the sender could not be
#: woken for it in time); the streamer then hands over the first deadline far enough ahead.
MIN_HANDOVER_S = 0.002

TICK, STOP = 1, 2
SENT, DROPPED, READY, SUPERSEDED, TOO_LATE = 0, 1, 2, 3, 4
READY_K = 0xFFFFFFFF
RECORD = struct.Struct("<BdIIH")
LENGTH = struct.Struct("<H")
REPORT = struct.Struct("<IdBB")


def pack_tick(deadline: float, k: int, datagrams: list[bytes], h: int | None = None) -> bytes:
    """One tick's record: its deadline, its slot k, its hand-over id h (default k) and its
    messages' bytes."""
    payload = b"".join(LENGTH.pack(len(d)) + d for d in datagrams)
    h = k if h is None else h
    return RECORD.pack(TICK, deadline, k & 0xFFFFFFFF, h & 0xFFFFFFFF, len(payload)) + payload


STOP_RECORD = RECORD.pack(STOP, 0.0, 0, 0, 0)


def parse_records(buf: bytearray) -> list[tuple[int, float, int, int, list[bytes]]]:
    """Complete records at the front of ``buf`` (removed from it): (kind, deadline, k, h, datagrams)."""
    out = []
    pos = 0
    n = len(buf)
    while n - pos >= RECORD.size:
        kind, deadline, k, h, length = RECORD.unpack_from(buf, pos)
        end = pos + RECORD.size + length
        if end > n:
            break
        datagrams = []
        p = pos + RECORD.size
        while p < end:
            (m,) = LENGTH.unpack_from(buf, p)
            datagrams.append(bytes(buf[p + 2 : p + 2 + m]))
            p += 2 + m
        out.append((kind, deadline, k, h, datagrams))
        pos = end
    del buf[:pos]
    return out


def run(sock: socket.socket, peer: tuple, in_fd: int, out_fd: int, period: float, ppid: int, seq) -> int:
    """The sender's loop (the child process). Returns its exit status: 0 on STOP or a closed pipe."""
    os.set_blocking(in_fd, False)
    queue: deque = deque()  # (deadline, k, h, datagrams), k increasing
    last_k = -1  # the slot last sent or dropped: nothing at or before it is ever sent
    buf = bytearray()
    os.write(out_fd, REPORT.pack(READY_K, time.monotonic(), READY, 0))
    while True:
        # Everything the ground station has written, before anything is sent: a STOP discards the
        # queue even when a tick is due at this very moment.
        while True:
            try:
                chunk = os.read(in_fd, 65536)
            except BlockingIOError:
                break
            if not chunk:
                return 0  # the ground station closed the pipe or ended
            buf += chunk
        for kind, deadline, k, h, datagrams in parse_records(buf):
            if kind == STOP:
                return 0
            if k > (queue[-1][1] if queue else last_k):
                queue.append((deadline, k, h, datagrams))
            else:
                _replace(queue, (deadline, k, h, datagrams), out_fd)
        now = time.monotonic()
        while queue and queue[0][0] <= now:
            # Woken more than half a period late, the next tick is nearly due too: it takes this
            # slot and the older one is dropped, so that two sends are never less than half a
            # period apart (the streamer thread's rule for a late wake-up).
            horizon = now + 0.5 * period
            while len(queue) > 1 and queue[1][0] <= horizon:
                _, last_k, h, _ = queue.popleft()
                os.write(out_fd, REPORT.pack(h, now, DROPPED, 0))
            deadline, last_k, h, datagrams = queue.popleft()
            if now - deadline > 0.5 * period:
                # Stale (handed over late by a stalled ground station, or woken late with no
                # newer tick): never sent. The thread, too, never sends a setpoint for a time
                # more than a millisecond past; this process cannot make the one for NOW.
                os.write(out_fd, REPORT.pack(h, now, DROPPED, 0))
                now = time.monotonic()
                continue
            # each numbered at the moment it leaves, from the counter shared with the ground
            # station (groundstation/wire/sequence.py): one MAVLink sequence on the wire
            refused = sum(e is not None for e in seq.send(sock, peer, datagrams))
            os.write(out_fd, REPORT.pack(h, now, SENT, refused))
            now = time.monotonic()
        if os.getppid() != ppid:
            return 0  # orphaned: the ground station is gone
        if queue:
            # Asleep until the next deadline, not woken by the ticks handed over meanwhile (they
            # come LEAD_PERIODS ahead): one wake-up per tick. A STOP or a replacement written
            # meanwhile is read at that wake-up, before anything is sent.
            timeout = queue[0][0] - time.monotonic()
            if timeout > 0:
                time.sleep(timeout)
        else:
            select.select([in_fd], [], [], 0.1)


def _replace(queue: deque, tick: tuple, out_fd: int) -> None:
    """Put ``tick`` (deadline, k, h, datagrams) in place of the queued tick of its slot k (that one
    reported SUPERSEDED); a slot no longer held (sent, dropped) is reported TOO_LATE, never sent."""
    k = tick[1]
    for i, held in enumerate(queue):
        if held[1] == k:
            queue[i] = tick
            os.write(out_fd, REPORT.pack(held[2], time.monotonic(), SUPERSEDED, 0))
            return
    os.write(out_fd, REPORT.pack(tick[2], time.monotonic(), TOO_LATE, 0))


class SenderProcess:
    """The ground station's handle on one sender process (used by the streamer thread alone, but
    ``stop`` may come from any thread)."""

    def __init__(self, sock: socket.socket, peer: tuple, period: float, seq_fd: int):
        import subprocess
        import threading

        self._lock = threading.Lock()  # the pipe's write end: the streamer thread and stop()
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        try:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-I",
                    os.path.abspath(__file__),
                    str(sock.fileno()),
                    str(to_child_r),
                    str(from_child_w),
                    str(peer[0]),
                    str(peer[1]),
                    repr(period),
                    str(os.getpid()),
                    str(seq_fd),
                ],
                pass_fds=(sock.fileno(), to_child_r, from_child_w, seq_fd),
                stdin=subprocess.DEVNULL,
            )
        finally:
            os.close(to_child_r)
            os.close(from_child_w)
        os.set_blocking(self._from_child, False)
        os.set_blocking(self._to_child, False)  # a stuck sender must never block the streamer
        self._rx = bytearray()
        self.stopped = False

    def wait_ready(self, timeout: float) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                return False
            select.select([self._from_child], [], [], 0.01)
            for k, _, status, _ in self.reports():
                if k == READY_K and status == READY:
                    return True
        return False

    def hand_over(self, record: bytes) -> str | None:
        """Queue one tick's record; None, or why it could not be (the sender is gone or stuck)."""
        with self._lock:
            if self.stopped:
                return "setpoint sender stopped"
            try:
                os.write(self._to_child, record)
            except BlockingIOError:
                return "setpoint sender stuck (its pipe is full)"
            except OSError as exc:
                return f"setpoint sender gone ({exc.strerror})"
        return None

    def reports(self) -> list[tuple[int, float, int, int]]:
        """Every report the sender has written so far: (h, t_send, status, refused)."""
        while True:
            try:
                chunk = os.read(self._from_child, 65536)
            except BlockingIOError:
                break
            self._rx += chunk
            if len(chunk) < 65536:
                break  # the pipe is empty now (or closed): no second read to learn it
        n = len(self._rx) // REPORT.size * REPORT.size
        out = [REPORT.unpack_from(self._rx, i) for i in range(0, n, REPORT.size)]
        del self._rx[:n]
        return out

    def stop(self) -> None:
        """The sender discards what it holds and exits (idempotent, any thread, never blocks)."""
        with self._lock:
            if self.stopped:
                return
            self.stopped = True
            try:
                os.write(self._to_child, STOP_RECORD)
            except OSError:
                pass  # gone already, or its pipe full: the close below ends it just the same
            os.close(self._to_child)

    def close(self, timeout: float = 1.0) -> list[tuple[int, float, int, int]]:
        """Stop, wait for the process (kill it after ``timeout``) and return its last reports."""
        self.stop()
        try:
            self.proc.wait(timeout)
        except Exception:
            self.proc.kill()
            self.proc.wait()
        last = self.reports()
        os.close(self._from_child)
        return last


def _sequence_module():
    """groundstation/wire/sequence.py, loaded by path (standard library only, like this file)."""
    import importlib.util

    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "wire", "sequence.py")
    spec = importlib.util.spec_from_file_location("_mavlink_sequence", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv: list[str]) -> int:
    sock_fd, in_fd, out_fd, host, port, period, ppid, seq_fd = argv
    sock = socket.socket(fileno=int(sock_fd))
    seq = _sequence_module().SharedSequence(int(seq_fd))
    try:
        return run(sock, (host, int(port)), int(in_fd), int(out_fd), float(period), int(ppid), seq)
    except BrokenPipeError:
        return 0  # the ground station stopped reading: it is gone
    finally:
        sock.detach()  # the socket is the link's: never close it from here


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
