"""MAVLink 2 message signing, as the MAVLink signing specification defines it.

A signed packet carries 13 more bytes after its CRC: the link id (1 byte), a 48-bit timestamp in
units of 10 microseconds since 2015-01-01T00:00:00Z, and the first 6 bytes of
SHA-256(secret key + the packet up to and including the timestamp). The packet says so with bit 0
of its incompat flags.

The sender signs with pymavlink (``MAVLink.signing``). Each packet's timestamp is the later of the
wall clock and the previous one plus 1, so it never repeats and never falls behind real time:
pymavlink adds only 1 per packet. The receiver checks here, not in pymavlink: its
``check_signature`` stores a stream's new timestamp BEFORE it compares the signature, so one
forged packet with a timestamp in the future would make every genuine packet after it "old".
Here a stream's timestamp (per link id, system and component) moves only on a valid signature. A
packet whose timestamp is not newer than its stream's last one is a replay. The first packet of a
new stream may be at most one minute behind the receiver's own clock.

The key comes from a file of its own, never from the mission YAML: 32 bytes, raw or as 64 hex
digits, readable by its owner only, as ssh insists for its private keys.
"""

from __future__ import annotations

import hashlib
import os
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path

KEY_BYTES = 32
SIGNATURE_BYTES = 13  # link id, 6-byte timestamp, 6-byte signature
IFLAG_SIGNED = 0x01
EPOCH_2015_S = 1420070400  # 2015-01-01T00:00:00Z in Unix seconds
NEW_STREAM_MAX_AGE = 60 * 100_000  # one minute, in timestamp units (10 us)
#: messages a receiver that requires signing still takes unsigned (the spec's RADIO_STATUS, which
#: radios inject and cannot sign)
UNSIGNED_ALLOWED = frozenset({"RADIO_STATUS"})


@dataclass(frozen=True)
class SigningConfig:
    """A link's signing: the shared key (never printed) and this end's link id."""

    key: bytes = field(repr=False)
    link_id: int = 0

    def __post_init__(self):
        if len(self.key) != KEY_BYTES:
            raise ValueError(f"a signing key has {KEY_BYTES} bytes, not {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"signing link id {self.link_id} outside 0..255")


class SigningKeyError(ValueError):
    """The key file is missing, unreadable, malformed or readable by others (one line)."""


def load_key(path: str | os.PathLike) -> bytes:
    """The 32-byte secret key in ``path`` (raw, or 64 hex digits with optional whitespace)."""
    p = Path(path)
    try:
        st = p.stat()
        data = p.read_bytes()
    except FileNotFoundError:
        raise SigningKeyError(f"signing key {p}: no such file") from None
    except OSError as exc:
        raise SigningKeyError(f"signing key {p}: cannot read it ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise SigningKeyError(f"signing key {p}: not a regular file")
    if st.st_mode & 0o077:
        raise SigningKeyError(
            f"signing key {p}: readable by others (mode {stat.S_IMODE(st.st_mode):04o}); chmod 600 {p}"
        )
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningKeyError(
        f"signing key {p}: expected {KEY_BYTES} bytes or {2 * KEY_BYTES} hex digits, got {len(data)} bytes"
    )


def timestamp_now(t_unix: float | None = None) -> int:
    """The signing timestamp of now: 10 us units since 2015-01-01T00:00:00Z."""
    t = time.time() if t_unix is None else t_unix
    return max(int((t - EPOCH_2015_S) * 100_000), 0)


def enable(codec, key: bytes, link_id: int) -> None:
    """Make a pymavlink codec sign everything it packs from now on."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"a signing key has {KEY_BYTES} bytes, not {len(key)}")
    if not 0 <= link_id <= 255:
        raise ValueError(f"signing link id {link_id} outside 0..255")
    codec.signing.secret_key = key
    codec.signing.link_id = link_id
    codec.signing.timestamp = timestamp_now()
    codec.signing.sign_outgoing = True


def before_pack(codec) -> None:
    """Call before packing a message with a signing codec (under the codec's lock): the timestamp
    is the later of now and the last one (pymavlink adds 1 after each packet)."""
    s = codec.signing
    if s.sign_outgoing:
        s.timestamp = max(s.timestamp, timestamp_now())


def is_signed(buf: bytes) -> bool:
    return len(buf) > 10 + SIGNATURE_BYTES and buf[0] == 0xFD and bool(buf[2] & IFLAG_SIGNED)


def signature_of(key: bytes, buf: bytes) -> bytes:
    """The 6 signature bytes of a packet (its bytes up to and including the timestamp)."""
    return hashlib.sha256(key + bytes(buf[:-6])).digest()[:6]


@dataclass
class Verifier:
    """Checks incoming packets against one key. ``check(buf, sysid, compid)`` returns "signed" (a
    valid signature, the stream's timestamp advanced), "unsigned", "bad_signature", "replayed"
    (not newer than the stream's last) or "stale" (a new stream more than a minute behind)."""

    key: bytes
    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    def check(self, buf: bytes, sysid: int, compid: int, now_ts: int | None = None) -> str:
        verdict = self._check(bytes(buf), sysid, compid, now_ts)
        self.counts[verdict] = self.counts.get(verdict, 0) + 1
        return verdict

    def _check(self, buf: bytes, sysid: int, compid: int, now_ts: int | None) -> str:
        if not is_signed(buf):
            return "unsigned"
        block = buf[-SIGNATURE_BYTES:]
        link_id = block[0]
        ts = int.from_bytes(block[1:7], "little")
        if signature_of(self.key, buf) != block[7:]:
            return "bad_signature"  # checked first: a forged packet never moves a stream
        stream = (link_id, sysid, compid)
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                return "replayed"
        elif ts + NEW_STREAM_MAX_AGE < (timestamp_now() if now_ts is None else now_ts):
            return "stale"
        self.streams[stream] = ts
        return "signed"
