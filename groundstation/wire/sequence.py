"""One MAVLink sequence for the two processes that send from the link's socket.

MAVLink's sequence number counts a source's packets (mod 256) and PX4 counts every gap as
messages lost, per source system and component (src/modules/mavlink/mavlink_receiver.cpp,
``update_rx_stats``, into telemetry_status and ``mavlink status``). The ground station sends as one
source from two processes: the event loop (and the streamer thread) in its own, the setpoints from
the sender process (``groundstation.flight.sender_process``), packed 2.5 periods before they leave.
Two counters would interleave on the wire, and numbers handed out at packing time would reach the
wire out of order; so the number is given at the moment of sending, from one counter both
processes share: a page of memory (memfd, passed to the sender) under a POSIX record lock (lockf,
which excludes processes; the link's own thread lock orders its threads). Under the lock a packet
gets the next number, its CRC is mended (the X.25 CRC is linear: changing one byte changes the CRC
by the CRC, from zero, of that byte's change followed by the bytes after it), a signed packet is
signed again (the signature covers the header), and it is sent; the lock is held for microseconds.

Standard library only: the sender process loads this file by path.
"""

from __future__ import annotations

import fcntl
import hashlib
import mmap
import os
from functools import lru_cache

MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01
_PAGE = 64  # [0] the next sequence number, [1] key length (0: unsigned), [2:34] the signing key


def _x25(crc: int, data) -> int:
    """MAVLink's CRC (X.25 / CRC-16/MCRF4XX) accumulated over ``data`` from ``crc``."""
    for b in data:
        tmp = (b ^ crc) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


@lru_cache(maxsize=4096)
def crc_delta(change: int, tail: int) -> int:
    """How a packet's CRC changes when one byte of its input changes by ``change`` (XOR) with
    ``tail`` bytes after it: the CRC from zero of [change, 0 x tail]."""
    return _x25(0, bytes([change]) + bytes(tail))


def set_seq(pkt: bytearray, seq: int, key: bytes | None = None) -> None:
    """Give a MAVLink 2 packet the sequence number ``seq`` in place: the number, its CRC and, if
    it is signed, its signature (with ``key``; its link id and timestamp are kept)."""
    if len(pkt) < 12 or pkt[0] != MAGIC_V2:
        raise ValueError("not a MAVLink 2 packet")
    old = pkt[4]
    if old == seq:
        return
    n = pkt[1]
    pkt[4] = seq
    pos = 10 + n  # the CRC: over bytes 1..9 + payload + crc_extra; after the seq byte, n + 6 of them
    crc = (pkt[pos] | (pkt[pos + 1] << 8)) ^ crc_delta(old ^ seq, n + 6)
    pkt[pos] = crc & 0xFF
    pkt[pos + 1] = crc >> 8
    if pkt[2] & IFLAG_SIGNED:
        if key is None:
            raise ValueError("a signed packet, and no key to sign it again")
        end = pos + 2 + 7  # CRC, link id, 48-bit timestamp: the signature follows
        pkt[end : end + 6] = hashlib.sha256(key + bytes(pkt[:end])).digest()[:6]


class SharedSequence:
    """The next sequence number, shared by memfd between the ground station and its sender."""

    def __init__(self, fd: int):
        self.fd = fd
        self._mem = mmap.mmap(fd, _PAGE)
        k = self._mem[1]
        self.key: bytes | None = bytes(self._mem[2 : 2 + k]) if k else None

    @classmethod
    def create(cls, first: int, key: bytes | None = None) -> SharedSequence:
        """A new counter starting at ``first``; ``key``: the link's signing key (32 bytes) or None.
        The file descriptor is not inheritable: pass it to the sender with ``pass_fds``."""
        if key is not None and len(key) != 32:
            raise ValueError("a MAVLink signing key has 32 bytes")
        fd = os.memfd_create("mavlink-sequence")
        os.ftruncate(fd, _PAGE)
        seq = cls(fd)
        seq._mem[0] = first & 0xFF
        if key is not None:
            seq._mem[1] = len(key)
            seq._mem[2 : 2 + len(key)] = key
            seq.key = bytes(key)
        return seq

    @property
    def next(self) -> int:
        return self._mem[0]

    def send(self, sock, peer, datagrams) -> list[OSError | None]:
        """Send each packet with the next number (a packet the socket refuses takes none); returns
        per packet None or the error."""
        out: list[OSError | None] = []
        fcntl.lockf(self.fd, fcntl.LOCK_EX)
        try:
            mem = self._mem
            seq = mem[0]
            for d in datagrams:
                pkt = bytearray(d)
                try:
                    set_seq(pkt, seq, self.key)  # anything but a MAVLink 2 packet is refused
                    sock.sendto(pkt, peer)
                except (OSError, ValueError) as exc:  # also a full send buffer, an ICMP error
                    out.append(exc if isinstance(exc, OSError) else OSError(str(exc)))
                    continue
                seq = (seq + 1) & 0xFF
                out.append(None)
            mem[0] = seq
        finally:
            fcntl.lockf(self.fd, fcntl.LOCK_UN)
        return out

    def close(self) -> None:
        self._mem.close()
        os.close(self.fd)
