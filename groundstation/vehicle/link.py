"""The MAVLink link: pymavlink's codec (``wire.make_codec``) on asyncio, UDP or serial.

URLs (``parse_url``):
  ``udpin://HOST:PORT``  bind HOST:PORT and learn the peer from the first packet (PX4's offboard
                         link sends to 14540+i; ``udp://`` is the same, as in MAVSDK)
  ``udpout://HOST:PORT`` send to a known address (from an ephemeral local port)
  ``serial://DEVICE[:BAUD]`` a radio or USB (termios, no extra dependency; default 57600 baud)

The link speaks MAVLink 2 with a stable ground-station identity (not 255/190, which MAVSDK and PX4
treat as QGroundControl), sends its own 1 Hz HEARTBEAT (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID), answers
and sends TIMESYNC (clock offset and round-trip estimate), keeps ``VehicleState`` up to date from
the autopilot's messages and hands every message to its subscribers. Unknown message ids are
skipped quietly (``wire.parse_datagram``); nothing here blocks the event loop. ``send_threadsafe``
is the streamer thread's path: it packs and writes the datagram directly to the socket under the
lock that every send holds (the codec's sequence number and signing timestamp reach the wire in
order). With ``signing`` (``wire.signing.SigningConfig``, from ``--signing-key``) every message sent
is signed, and the vehicle's signed messages are checked (wrong key, replay, stale: dropped and
counted in ``signing_verdicts``); unsigned ones are taken, since PX4 v1.16 cannot sign.
"""

from __future__ import annotations

import asyncio
import math
import os
import re
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from groundstation import wire
from groundstation.vehicle.state import HANDLED_TYPES, StatusText, VehicleState
from groundstation.wire import signing as mavsign
from groundstation.wire.sequence import SharedSequence

RCVBUF_BYTES = 4 << 20

# Receive times are the kernel's, not the moment Python reads the datagram: a busy ground station
# reads a backlog late (16 ODOMETRY of a rehearsal's first second were read 0.4-0.66 s after they
# arrived, which the report called transport), and everything timed from a receive time (the
# vehicle's clock rate, TIMESYNC's round trip, the odometry age, the watchdogs) would carry that.
# Linux stamps each datagram on arrival (SO_TIMESTAMPNS, CLOCK_REALTIME; Python's socket module does
# not name the option: 35 is its value in asm-generic, which x86_64 and arm64 use).
SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@ll")  # struct timespec: tv_sec, tv_nsec (native longs)
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0
RECV_BATCH = 64  # datagrams read per readiness callback: a backlog never holds the loop for long
#: a kernel stamp older than this (a wall-clock step between arrival and read) is not believed
ARRIVAL_MAX_AGE_S = 30.0


class LinkError(Exception):
    """The link cannot be opened or used (bad URL, port in use, device missing)."""


# --------------------------------------------------------------------------------------------
# URLs and identity
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinkURL:
    kind: str  # "udpin" | "udpout" | "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 57600

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.kind}://{self.host}:{self.port}"


_UDP_RE = re.compile(r"^(udp|udpin|udpout)://(\[[^\]]*\]|[^:/]*):(\d+)$")
_SERIAL_RE = re.compile(r"^serial://(/[^:?]+)(?::(\d+)|\?baud=(\d+))?$")


def parse_url(url: str) -> LinkURL:
    """Parse a connection URL; raises ``LinkError`` with a one-line reason."""
    if not isinstance(url, str) or not url:
        raise LinkError("empty connection URL")
    m = _UDP_RE.match(url.strip())
    if m:
        scheme, host, port_s = m.groups()
        port = int(port_s)
        host = host.strip("[]")
        if not 0 <= port <= 65535:
            raise LinkError(f"{url!r}: port {port} out of range 0..65535")
        if scheme == "udpout":
            if not host:
                raise LinkError(f"{url!r}: udpout needs a host (udpout://HOST:PORT)")
            if port == 0:
                raise LinkError(f"{url!r}: udpout needs a non-zero port")
            return LinkURL("udpout", host, port)
        return LinkURL("udpin", host or "0.0.0.0", port)
    m = _SERIAL_RE.match(url.strip())
    if m:
        device, baud_a, baud_b = m.groups()
        baud_s = baud_a or baud_b
        baud = int(baud_s) if baud_s else 57600
        if baud not in wire.SERIAL_BAUDS:
            raise LinkError(f"{url!r}: unsupported baud rate {baud} (one of {', '.join(map(str, wire.SERIAL_BAUDS))})")
        return LinkURL("serial", device=device, baud=baud)
    raise LinkError(
        f"{url!r}: expected udp://HOST:PORT, udpin://HOST:PORT, udpout://HOST:PORT or serial:///dev/DEVICE[:BAUD | ?baud=BAUD]"
    )


@dataclass(frozen=True)
class GCSIdentity:
    """Our MAVLink identity (the config's default 217/190). 255/190 is QGroundControl's, and
    MAVSDK's own 245/190: both are refused."""

    sysid: int = 217
    compid: int = 190

    def __post_init__(self):
        if not (1 <= self.sysid <= 255 and 1 <= self.compid <= 255):
            raise ValueError(f"GCS identity {self.sysid}/{self.compid} out of range 1..255")
        if (self.sysid, self.compid) in ((255, 190), (245, 190)):
            raise ValueError(f"GCS identity {self.sysid}/{self.compid} is QGroundControl's or MAVSDK's")


# --------------------------------------------------------------------------------------------
# Link statistics and time sync
# --------------------------------------------------------------------------------------------


@dataclass
class LinkStats:
    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_messages: int = 0
    rx_other_source: int = 0  # messages from other systems / components (not our vehicle)
    rx_foreign_peer: int = 0  # datagrams from an address other than the peer (learned, or udpout's)
    #: datagrams read before the peer was learned that held nothing of our vehicle (udpin): the
    #: peer is learned only from a datagram of the target system, never from whoever sends first
    rx_before_peer: int = 0
    #: messages of other systems, by sysid (a second vehicle, another GCS): never flown, never obeyed
    rx_other_systems: dict[int, int] = field(default_factory=dict)
    #: where receive times come from: "kernel" (SO_TIMESTAMPNS on arrival) or "read" (when read)
    rx_time_source: str = "read"
    rx_unstamped: int = 0  # UDP datagrams without a usable kernel stamp (timed at read instead)
    #: longest wait of a datagram between arrival and read, of those that arrived after open()
    #: (the event loop's own lateness; those that waited for open() are rx_before_open)
    rx_read_delay_max_s: float = 0.0
    rx_read_delay_max_at: float | None = None  # time.monotonic() of that read
    rx_before_open: int = 0  # datagrams that arrived before the link was opened (a start-up backlog)
    tx_messages: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0  # no peer yet, or the socket buffer was full
    #: messages of the vehicle counted in rx_messages, per MAVLink type (what the recorder's
    #: ``on_receive`` hook sees, one for one)
    rx_by_type: dict[str, int] = field(default_factory=dict)
    #: messages sent from the event loop (``send``), per type; the streamer's setpoints go through
    #: ``send_threadsafe`` and are counted by the streamer itself
    tx_by_type: dict[str, int] = field(default_factory=dict)
    #: autopilot HEARTBEATs of the target system from a component other than the pinned one
    rx_other_autopilot: int = 0
    last_rx: float = -math.inf
    seq_lost: int = 0  # gaps in the vehicle's MAVLink sequence numbers
    _last_seq: int | None = None

    def link_quality(self) -> float:
        """Fraction of the vehicle's packets received (from its sequence numbers)."""
        total = self.rx_messages + self.seq_lost
        return 1.0 if total == 0 else self.rx_messages / total


@dataclass
class TimeSync:
    """TIMESYNC estimate: offset_ns = vehicle clock - our monotonic clock; rtt_s round trip.

    Uses the sample of smallest round trip among the recent ones (the least queued).
    """

    offset_ns: float | None = None
    rtt_s: float | None = None
    samples: int = 0
    _recent: list = field(default_factory=list)

    def add(self, ts1_ns: int, tc1_ns: int, now_ns: int) -> None:
        rtt = (now_ns - ts1_ns) * 1e-9
        if rtt < 0 or rtt > 10:
            return
        offset = tc1_ns - (ts1_ns + now_ns) / 2.0
        self._recent.append((rtt, offset))
        del self._recent[:-10]
        best = min(self._recent)
        self.rtt_s, self.offset_ns = rtt, best[1]
        self.samples += 1


# --------------------------------------------------------------------------------------------
# Transports
# --------------------------------------------------------------------------------------------


def enable_arrival_stamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram on arrival (Linux); False where it cannot."""
    if not sys.platform.startswith("linux") or not _ANCILLARY:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def arrival_time(ancillary, now_mono: float, now_real: float) -> float | None:
    """The monotonic time at which the kernel stamped a datagram (from recvmsg's ancillary data),
    or None when it carries no plausible stamp. The stamp is CLOCK_REALTIME: it is moved to the
    monotonic clock by the two clocks' difference read now (exact unless the wall clock stepped
    between arrival and read, which the age bound catches)."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            age = now_real - (sec + nsec * 1e-9)
            if -0.001 <= age <= ARRIVAL_MAX_AGE_S:
                return now_mono - max(age, 0.0)
            return None
    return None


#: The messages the link itself reads (VehicleState's handlers, its HEARTBEAT, TIMESYNC and
#: command handling): always decoded. So are the types its subscribers asked for, and everything
#: while one subscriber asked for all. With ``Link.record_raw`` set, the vehicle's other messages
#: go to the recorder undecoded.
READ_TYPES = frozenset({*HANDLED_TYPES, "HEARTBEAT", "TIMESYNC", "COMMAND_LONG", "COMMAND_INT", "COMMAND_ACK"})


def _is_autopilot_heartbeat(msg) -> bool:
    """A vehicle's HEARTBEAT: not a GCS's, not a component's without an autopilot."""
    return (
        msg.get_type() == "HEARTBEAT" and msg.autopilot != wire.MAV_AUTOPILOT_INVALID and msg.type != wire.MAV_TYPE_GCS
    )


def _configure_tty(fd: int, baud: int) -> None:
    import termios
    import tty

    tty.setraw(fd)
    attrs = termios.tcgetattr(fd)
    speed = getattr(termios, f"B{baud}")
    attrs[4] = attrs[5] = speed
    attrs[2] |= termios.CLOCAL | termios.CREAD
    attrs[2] &= ~termios.CRTSCTS if hasattr(termios, "CRTSCTS") else ~0
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


# --------------------------------------------------------------------------------------------
# The link
# --------------------------------------------------------------------------------------------

Subscriber = Callable[[object, float], None]


class Link:
    """One MAVLink connection to one vehicle (async context manager).

    ``target_system``: the vehicle's sysid; None learns it from the first autopilot HEARTBEAT.
    ``target_component``: the autopilot's component id; None learns it from the first autopilot
    HEARTBEAT (PX4 starts streaming telemetry about 1 s before its first HEARTBEAT: with the
    component pinned, ``state`` follows those first messages too).
    Subscribers ``fn(msg, t_recv)`` see every message of the vehicle (any component) on the event
    loop, or those of the types they subscribed to, except commands and ACKs addressed to someone
    else; ``on_receive`` hooks see every message counted in ``stats.rx_messages`` /
    ``stats.rx_by_type`` (the recorder), except, once ``record_raw`` is set, those that nothing
    on the event loop reads (``READ_TYPES`` and the subscribers' types): their datagrams go to
    ``record_raw`` undecoded. Neither may block.
    ``task_group``: the asyncio.TaskGroup the link's periodic tasks (HEARTBEAT, TIMESYNC) belong
    to (the mission's flight group); None creates plain tasks. Either way ``close()`` ends them.
    """

    HEARTBEAT_PERIOD = 1.0
    TIMESYNC_PERIOD = 1.0

    def __init__(
        self,
        url: str | LinkURL,
        identity: GCSIdentity = GCSIdentity(),
        *,
        target_system: int | None = None,
        target_component: int | None = None,
        sock: socket.socket | None = None,
        task_group: asyncio.TaskGroup | None = None,
        signing: mavsign.SigningConfig | None = None,
    ):
        self.url = parse_url(url) if isinstance(url, str) else url
        self.identity = identity
        self.target_system = target_system
        self.target_component: int | None = target_component
        self.codec = wire.make_codec(identity.sysid, identity.compid)  # what we send
        # What we receive is parsed by a codec of its own that holds no key: signatures are checked
        # by mavsign.Verifier (pymavlink's own check moves a stream's timestamp before it has
        # compared the signature).
        self._rx_codec = wire.make_codec(identity.sysid, identity.compid)
        self.signing = signing
        self._verifier: mavsign.Verifier | None = None
        if signing is not None:
            mavsign.enable(self.codec, signing.key, signing.link_id)
            self._verifier = mavsign.Verifier(signing.key)
        self.dialect = wire.dialect()
        self.state = VehicleState()
        self.stats = LinkStats()
        self.timesync = TimeSync()
        self.last_error: str | None = None
        self.t_open = time.monotonic()
        self._pack_lock = threading.Lock()
        # From the first sender process on, every packet gets its sequence number from the
        # counter it shares with it, at the moment it is sent (groundstation.wire.sequence).
        self._shared_seq: SharedSequence | None = None
        self._subs: list[tuple[Subscriber, frozenset[str] | None]] = []  # (fn, its types; None: all)
        self._read: frozenset[str] | None = READ_TYPES  # what is decoded here (None: everything)
        self._text_subs: list[Callable[[StatusText], None]] = []
        self._sock: socket.socket | None = None
        self._serial_fd: int | None = None
        self._serial_out = bytearray()
        self.peer: tuple | None = None
        self._tasks: list[asyncio.Task] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._heartbeat_event: asyncio.Event | None = None
        self._closed = False
        self._adopt_sock = sock  # an already bound UDP socket (rehearse: no port race)
        self._task_group = task_group
        #: fn(msg, t_tx) for every message sent from the event loop (not the streamer's setpoints)
        self.on_send: list[Callable[[object, float], None]] = []
        #: fn(msg, t_rx) for every message of the vehicle counted in stats.rx_by_type
        self.on_receive: list[Subscriber] = []
        #: fn(datagram, t_rx): when set, a message of the vehicle that nothing here reads (not in
        #: READ_TYPES nor a subscriber's types) is not decoded on the event loop: it is counted
        #: and handed over as its bytes (the recorder decodes it on its thread), not to on_receive
        self.record_raw: Callable[[bytes, float], None] | None = None

    # ------------------------------------------------------------------------------------------
    async def __aenter__(self) -> Link:
        await self.open()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    @property
    def local_port(self) -> int | None:
        if self._sock is None:
            return None
        return self._sock.getsockname()[1]

    async def open(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._heartbeat_event = asyncio.Event()
        u = self.url
        self.t_open = time.monotonic()  # before the first read: what arrived earlier waited for us
        try:
            if u.kind in ("udpin", "udpout"):
                # Our own socket object: the streamer thread writes to it directly (asyncio's
                # TransportSocket wrapper has no sendto).
                if self._adopt_sock is not None:
                    raw = self._adopt_sock
                    stamped = enable_arrival_stamps(raw)  # its creator enabled them before bind
                else:
                    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    stamped = enable_arrival_stamps(raw)  # before bind: every datagram stamped on arrival
                    try:
                        if u.kind == "udpin":
                            raw.bind((u.host, u.port))
                        else:
                            raw.bind(("0.0.0.0", 0))
                    except OSError:
                        raw.close()
                        raise
                raw.setblocking(False)
                # A deep receive buffer: PX4 bursts (905 PARAM_VALUEs in 0.94 s, telemetry while
                # the ground station is still starting) must not overflow the kernel's default.
                raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
                if stamped:
                    self.stats.rx_time_source = "kernel"
                self._sock = raw
                if u.kind == "udpout":
                    infos = await self._loop.getaddrinfo(u.host, u.port, family=socket.AF_INET, type=socket.SOCK_DGRAM)
                    self.peer = infos[0][4]
                self._loop.add_reader(raw.fileno(), self._on_udp_readable)
            else:
                self._open_serial()
        except OSError as exc:
            raise LinkError(f"cannot open {u}: {exc.strerror or exc}") from exc
        spawn = self._task_group.create_task if self._task_group is not None else asyncio.create_task
        self._tasks = [
            spawn(self._heartbeat_loop(), name="gcs-heartbeat"),
            spawn(self._timesync_loop(), name="gcs-timesync"),
        ]

    def _open_serial(self) -> None:
        fd = os.open(self.url.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            _configure_tty(fd, self.url.baud)
        except Exception:
            os.close(fd)
            raise
        self._serial_fd = fd
        self._loop.add_reader(fd, self._on_serial_readable)

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass
        if self._sock is not None:
            try:
                self._loop.remove_reader(self._sock.fileno())
            except (ValueError, OSError):  # already closed
                pass
            self._sock.close()
        if self._shared_seq is not None:
            with self._pack_lock:  # a streamer thread's last send finishes first
                self._shared_seq.close()
                self._shared_seq = None
        if self._serial_fd is not None:
            self._loop.remove_reader(self._serial_fd)
            try:
                self._loop.remove_writer(self._serial_fd)
            except Exception:
                pass
            os.close(self._serial_fd)
            self._serial_fd = None

    # ------------------------------------------------------------------------------------------
    # Receive
    # ------------------------------------------------------------------------------------------
    def subscribe(self, fn: Subscriber, types: Iterable[str] | None = None) -> Callable[[], None]:
        """``fn(msg, t_recv)`` for each message of the vehicle, of ``types`` only when given (the
        link then need not decode the others: ``record_raw``); returns the unsubscribe."""
        entry = (fn, None if types is None else frozenset(types))
        self._subs.append(entry)
        self._update_read()

        def unsubscribe() -> None:
            if entry in self._subs:
                self._subs.remove(entry)
                self._update_read()

        return unsubscribe

    def _update_read(self) -> None:
        wanted = [types for _, types in self._subs]
        self._read = None if None in wanted else READ_TYPES.union(*wanted)

    def on_statustext(self, fn: Callable[[StatusText], None]) -> None:
        self._text_subs.append(fn)

    def _on_serial_readable(self) -> None:
        try:
            data = os.read(self._serial_fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            self.last_error = repr(exc)
            return
        if data:
            self._on_datagram(data, None, time.monotonic())

    def _on_udp_readable(self) -> None:
        """Read what has arrived (at most RECV_BATCH datagrams), each timed by its arrival."""
        sock, st = self._sock, self.stats
        stamped = st.rx_time_source == "kernel"
        for _ in range(RECV_BATCH):
            try:
                data, anc, _flags, addr = sock.recvmsg(65535, _ANCILLARY if stamped else 0)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                # ICMP port unreachable (the vehicle not up yet) surfaces here on Linux: not fatal.
                self.last_error = repr(exc)
                if self._closed:
                    return
                continue
            now = time.monotonic()
            t = arrival_time(anc, now, time.time()) if stamped else None
            if t is None:
                t = now
                if stamped:
                    st.rx_unstamped += 1
            elif t < self.t_open:
                st.rx_before_open += 1
            elif now - t > st.rx_read_delay_max_s:
                st.rx_read_delay_max_s, st.rx_read_delay_max_at = now - t, now
            self._on_datagram(data, addr, t)

    def _on_datagram(self, data: bytes, addr, t: float) -> None:
        st = self.stats
        learning = self.url.kind == "udpin" and self.peer is None
        if self.url.kind in ("udpin", "udpout") and not learning and addr != self.peer:
            # udpout: the peer is the address we send to, known from the start; anyone else on
            # our local port (a stray sender, a second vehicle) is counted and never read
            st.rx_foreign_peer += 1
            return
        st.rx_datagrams += 1
        st.rx_bytes += len(data)
        if self.record_raw is not None and not learning and self._verifier is None and self._record_only(data, t):
            return
        try:
            msgs = self._rx_codec.parse_buffer(data) or []
        except Exception:
            # A malformed packet the robust parser still chokes on: drop the datagram, count it.
            self._rx_codec.total_receive_errors += 1
            return
        if learning:
            # The peer (where every command and setpoint goes) is the address of the first
            # datagram that holds a message of our vehicle. Learnt from the first datagram of
            # anyone, a second vehicle or a stray sender that spoke first would have been sent
            # the flight, and our vehicle's own datagrams dropped as foreign.
            if any(self._from_our_vehicle(m) for m in msgs):
                self.peer = addr
            else:
                st.rx_before_peer += 1
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA" or kind.startswith("UNKNOWN"):
                # PX4's development-dialect ids (410, 411, 8, 380) and packets that fail their
                # CRC: skipped quietly, but their sequence numbers still count for the link quality.
                buf = msg.get_msgbuf()
                if len(buf) >= 7 and buf[0] == 0xFD and buf[5] == self.target_system:
                    self._count_seq_raw(buf[6], buf[4])  # pymavlink leaves its header empty
                continue
            if self._verifier is not None:
                verdict = self._verifier.check(msg.get_msgbuf(), msg.get_srcSystem(), msg.get_srcComponent())
                if verdict not in ("signed", "unsigned"):
                    continue  # a wrong key, a replay or a stale stream: never seen by anyone
            self._dispatch(msg, t)

    def _record_only(self, data: bytes, t: float) -> bool:
        """A datagram of one packet of our vehicle's autopilot that nothing on the event loop
        reads (PX4's ATTITUDE at 83 Hz, HIGHRES_IMU, GLOBAL_POSITION_INT...: about 70 % of its
        telemetry): counted as ``_dispatch`` counts it and handed to ``record_raw`` undecoded.
        Decoding it here cost the event loop about 60 us a message at PX4's rates (cold caches
        between datagrams); the recorder decodes its batch in a few. False: parse it."""
        head = wire.peek_packet(data)
        if head is None:
            return False
        kind, src_sys, src_comp, seq = head
        read = self._read
        if read is None or kind in read or src_sys != self.target_system or src_comp != self.target_component:
            return False
        self._count_received(kind, src_comp, seq, t)
        self.record_raw(data, t)
        return True

    def _count_received(self, kind: str, src_comp: int, seq: int, t: float) -> None:
        """One message of our vehicle received (``stats.rx_messages``, ``rx_by_type``, the loss
        by sequence number): decoded or not, it counts the same."""
        st = self.stats
        st.rx_messages += 1
        st.rx_by_type[kind] = st.rx_by_type.get(kind, 0) + 1
        st.last_rx = t
        self._count_seq_raw(src_comp, seq)

    @property
    def signing_verdicts(self) -> dict[str, int]:
        """With signing: the vehicle's messages by verdict (signed, unsigned, bad_signature,
        replayed, stale; the last three were dropped before anything saw them)."""
        return dict(self._verifier.counts) if self._verifier is not None else {}

    def _from_our_vehicle(self, msg) -> bool:
        kind = msg.get_type()
        if kind == "BAD_DATA" or kind.startswith("UNKNOWN"):
            return False
        if self.target_system is not None:
            comp_ok = self.target_component is None or msg.get_srcComponent() == self.target_component
            return msg.get_srcSystem() == self.target_system and comp_ok
        return _is_autopilot_heartbeat(msg)

    def _dispatch(self, msg, t: float) -> None:
        st = self.stats
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        kind = msg.get_type()
        if self.target_system is None:
            if _is_autopilot_heartbeat(msg):
                self.target_system = src_sys
            else:
                st.rx_other_source += 1
                return
        if src_sys != self.target_system:
            st.rx_other_source += 1
            st.rx_other_systems[src_sys] = st.rx_other_systems.get(src_sys, 0) + 1
            return
        if kind == "HEARTBEAT" and msg.autopilot != wire.MAV_AUTOPILOT_INVALID:
            if self.target_component is None:
                self.target_component = src_comp
            elif src_comp != self.target_component:
                st.rx_other_autopilot += 1
        self._count_received(kind, src_comp, msg.get_seq(), t)
        for fn in self.on_receive:
            fn(msg, t)
        if kind == "COMMAND_LONG" or kind == "COMMAND_INT":
            # Commands are for their target: PX4 sends gimbal commands to itself (sysid, 0).
            if msg.target_system != self.identity.sysid:
                return
        if kind == "COMMAND_ACK":
            ts, tc = getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)
            if ts not in (0, self.identity.sysid) or tc not in (0, self.identity.compid):
                return
        if kind == "TIMESYNC":
            self._on_timesync(msg, t)
        if src_comp == self.target_component:
            if kind == "HEARTBEAT" and msg.autopilot == wire.MAV_AUTOPILOT_INVALID:
                pass
            else:
                text = self.state.apply(msg, t)
                if kind == "HEARTBEAT":
                    self.state.sysid, self.state.compid = src_sys, src_comp
                    self._heartbeat_event.set()
                if text is not None:
                    for fn in list(self._text_subs):
                        fn(text)
        for fn, types in list(self._subs):
            if types is None or kind in types:
                fn(msg, t)

    def _count_seq_raw(self, compid: int, seq: int) -> None:
        """Loss from the autopilot component's MAVLink sequence numbers."""
        if compid != (self.target_component or 1):
            return
        st = self.stats
        if st._last_seq is not None:
            gap = (seq - st._last_seq - 1) % 256
            if gap >= 128:
                # A late packet (PX4's receiver-thread replies overtake its streams): it was
                # counted lost when the later ones came; keep the newest sequence number.
                st.seq_lost = max(0, st.seq_lost - 1)
                return
            st.seq_lost += gap
        st._last_seq = seq

    def _on_timesync(self, msg, t_arrival: float) -> None:
        if msg.tc1 == 0:
            # The vehicle asks: answer with our time now, at the reply (PX4 takes tc1 as the
            # midpoint of its round trip).
            self.send(self.codec.timesync_encode(time.monotonic_ns(), msg.ts1))
        else:
            # Our round trip ends when the answer arrived, not when we got round to reading it.
            self.timesync.add(int(msg.ts1), int(msg.tc1), int(t_arrival * 1e9))

    async def wait_heartbeat(self, timeout: float) -> bool:
        """Wait for the first autopilot HEARTBEAT; False on timeout."""
        if self.state.heartbeat is not None:
            return True
        try:
            await asyncio.wait_for(self._heartbeat_event.wait(), timeout)
            return True
        except TimeoutError:
            return False

    async def wait_for(self, predicate: Callable[[object], bool], timeout: float, types: Iterable[str] | None = None):
        """The first message of the vehicle (of ``types``, when given) for which
        ``predicate(msg)`` is true, or None on timeout."""
        fut = self._loop.create_future()

        def sub(msg, t):
            if not fut.done() and predicate(msg):
                fut.set_result(msg)

        unsub = self.subscribe(sub, types)
        try:
            return await asyncio.wait_for(fut, timeout)
        except TimeoutError:
            return None
        finally:
            unsub()

    # ------------------------------------------------------------------------------------------
    # Send
    # ------------------------------------------------------------------------------------------
    def _pack(self, msg) -> bytes:
        """Pack with our codec (sequence number, signature). The caller holds ``_pack_lock`` until
        the bytes are on the wire: two threads send, and a message packed first but sent second
        would reach the vehicle with an older sequence number and an older signing timestamp,
        which a vehicle that requires signing refuses as a replay (it did, once in 6720)."""
        return wire.pack_next(self.codec, msg)

    def send(self, msg) -> bool:
        """Send one message (event-loop thread). False if it could not be sent (no peer yet)."""
        with self._pack_lock:
            ok = self.send_bytes(self._pack(msg))
        if ok:
            kind = msg.get_type()
            self.stats.tx_by_type[kind] = self.stats.tx_by_type.get(kind, 0) + 1
        if ok and self.on_send:
            t = time.monotonic()
            for fn in self.on_send:
                fn(msg, t)
        return ok

    def send_bytes(self, buf: bytes, *, on_loop: bool = True) -> bool:
        """Write packed bytes (the caller holds ``_pack_lock``). A full socket buffer drops the
        datagram (counted) rather than blocking or queueing it behind fresher ones. A serial line
        queues what it cannot write at once on the event loop; off the loop (the streamer) it
        drops it instead, since only the loop may wait for the line to drain."""
        st = self.stats
        if self._serial_fd is not None:
            if on_loop:
                self._serial_write(buf)
            else:
                try:
                    os.write(self._serial_fd, buf)
                except (BlockingIOError, OSError):
                    st.tx_dropped += 1
                    return False
        elif self.peer is None or self._sock is None or self._closed:
            st.tx_dropped += 1
            return False
        else:
            try:
                if self._shared_seq is not None:
                    exc = self._shared_seq.send(self._sock, self.peer, (buf,))[0]
                    if exc is not None:
                        raise exc
                else:
                    self._sock.sendto(buf, self.peer)
            except (BlockingIOError, InterruptedError, OSError) as exc:
                # A full send buffer (or an ICMP error reported on this call).
                self.last_error = repr(exc)
                st.tx_dropped += 1
                return False
        st.tx_messages += 1
        st.tx_bytes += len(buf)
        return True

    def send_threadsafe(self, msg) -> bool:
        """Send one message from another thread (the streamer): packed and written straight to the
        socket under the link's lock, never queued."""
        with self._pack_lock:
            return self.send_bytes(self._pack(msg), on_loop=False)

    def udp_endpoint(self) -> tuple[socket.socket, tuple, SharedSequence] | None:
        """The link's UDP socket, the vehicle's address and the sequence counter shared with a
        sender process that sends from the same source port (from now on every packet of this
        link takes its number from it); None on a serial line (two writers would interleave
        bytes of their packets), before the vehicle's address is known, or without memfd."""
        if self._serial_fd is not None or self._sock is None or self.peer is None or self._closed:
            return None
        if self._shared_seq is None:
            if not hasattr(os, "memfd_create"):
                return None
            with self._pack_lock:
                self._shared_seq = SharedSequence.create(
                    self.codec.seq, self.signing.key if self.signing is not None else None
                )
        return self._sock, self.peer, self._shared_seq

    def second_stream_codec(self):
        """A codec for a second sending stream of ours (the setpoint sender's): the same system
        and component (the sequence number it packs with is replaced at the send, from the
        counter shared with the link: udp_endpoint), and with signing the next link id, so that
        its signing timestamps form a stream of their own (MAVLink signing: one per link id,
        system and component). The setpoints are packed ahead of their send, so in one stream
        with the event loop's messages a later HEARTBEAT would carry a newer timestamp than a
        setpoint sent after it, which a vehicle that requires signing refuses as a replay."""
        codec = wire.make_codec(self.identity.sysid, self.identity.compid)
        if self.signing is not None:
            mavsign.enable(codec, self.signing.key, (self.signing.link_id + 1) % 256)
        return codec

    def count_sent(self, n_messages: int, n_bytes: int, refused: int) -> None:
        """Account for messages a sender process put on the wire from this link's socket."""
        st = self.stats
        st.tx_messages += n_messages
        st.tx_bytes += n_bytes
        st.tx_dropped += refused

    def _serial_write(self, buf: bytes) -> None:
        if self._serial_out:
            self._serial_out += buf
            return
        try:
            n = os.write(self._serial_fd, buf)
        except BlockingIOError:
            n = 0
        if n < len(buf):
            self._serial_out += buf[n:]
            self._loop.add_writer(self._serial_fd, self._on_serial_writable)

    def _on_serial_writable(self) -> None:
        try:
            n = os.write(self._serial_fd, self._serial_out)
        except BlockingIOError:
            return
        del self._serial_out[:n]
        if not self._serial_out:
            self._loop.remove_writer(self._serial_fd)

    def time_boot_ms(self, t: float | None = None) -> int:
        """Our own boot clock for outgoing time_boot_ms fields (ms since the link opened) at
        monotonic time ``t`` (default: now)."""
        if t is None:
            t = time.monotonic()
        return int((t - self.t_open) * 1000) & 0xFFFFFFFF

    @property
    def target(self) -> tuple[int, int]:
        return (self.target_system or 1, self.target_component or 1)

    async def _heartbeat_loop(self) -> None:
        msg = self.codec.heartbeat_encode(wire.MAV_TYPE_GCS, wire.MAV_AUTOPILOT_INVALID, 0, 0, wire.SystemStatus.ACTIVE)
        next_t = time.monotonic()
        while True:
            self.send(msg)
            next_t += self.HEARTBEAT_PERIOD
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    async def _timesync_loop(self) -> None:
        while True:
            if self.peer is not None or self._serial_fd is not None:
                self.send(self.codec.timesync_encode(0, time.monotonic_ns()))
            await asyncio.sleep(self.TIMESYNC_PERIOD)
