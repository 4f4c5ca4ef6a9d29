"""The project's MAVLink dialect and codec set-up (MAVLink 2).

The dialect is PX4's development.xml plus the private setpoint messages, defined once in
``dialect/gs_px4.xml`` beside this file and generated with pymavlink's mavgen on first use (cached
on disk by the XML's hash and pymavlink's version).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import os
import shutil
import sys
import tempfile
from functools import lru_cache
from pathlib import Path
from types import ModuleType

DIALECT_XML = Path(__file__).with_name("dialect") / "gs_px4.xml"
DIALECT_NAME = "gs_px4"


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dynaware-groundstation" / "mavlink"


@lru_cache(maxsize=1)
def dialect() -> ModuleType:
    """The generated dialect module (cached on disk by the XML's hash and pymavlink's version).

    The dialect is defined once, in ``dialect/gs_px4.xml``; generating it takes a fraction of a
    second, so it is generated on first use rather than committed as 1.8 MB of generated code.
    """
    import pymavlink
    from pymavlink.generator import mavgen

    xml = DIALECT_XML.read_bytes()
    version = getattr(pymavlink, "__version__", "") or _pymavlink_version()
    key = hashlib.sha256(xml + version.encode()).hexdigest()[:16]
    out_dir = _cache_dir() / key
    out_py = out_dir / f"{DIALECT_NAME}.py"
    if not out_py.exists():
        src = Path(pymavlink.__file__).parent / "dialects" / "v20"
        with tempfile.TemporaryDirectory() as tmp:
            for name in ("development.xml", "common.xml", "standard.xml", "minimal.xml"):
                shutil.copy(src / name, tmp)
            shutil.copy(DIALECT_XML, tmp)
            opts = mavgen.Opts(os.path.join(tmp, DIALECT_NAME), wire_protocol="2.0", language="Python3", validate=False)
            # mavgen prints its progress; keep the operator's terminal clean.
            with contextlib.redirect_stdout(io.StringIO()):
                ok = mavgen.mavgen(opts, [os.path.join(tmp, DIALECT_XML.name)])
            if not ok:
                raise RuntimeError(f"mavgen failed to generate the dialect from {DIALECT_XML}")
            out_dir.mkdir(parents=True, exist_ok=True)
            # Atomic publish: parallel processes may generate at the same time.
            fd, tmp_py = tempfile.mkstemp(dir=out_dir, suffix=".py")
            os.close(fd)
            shutil.copy(os.path.join(tmp, f"{DIALECT_NAME}.py"), tmp_py)
            os.replace(tmp_py, out_py)
    spec = importlib.util.spec_from_file_location(f"_{DIALECT_NAME}_{key}", out_py)
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _pymavlink_version() -> str:
    try:
        from importlib.metadata import version

        return version("pymavlink")
    except Exception:  # pragma: no cover - metadata missing only in odd installs
        return "unknown"


def make_codec(src_system: int, src_component: int):
    """A MAVLink 2 codec (pymavlink ``MAVLink`` object) with our dialect and identity.

    ``robust_parsing`` makes the parser skip garbage instead of raising: bad bytes are counted by
    the caller (``codec.total_receive_errors``) and dropped.
    """
    d = dialect()
    codec = d.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
    codec.robust_parsing = True
    return codec


def pack_next(codec, msg) -> bytes:
    """Pack ``msg`` with the codec's sequence number and signature, then advance the sequence.

    MAVLink's sequence counts each sender's packets (mod 256), and PX4 counts a gap as messages
    lost (mavlink_receiver.cpp, ``update_rx_stats``, per source system and component): pymavlink
    advances it only in ``MAVLink.send``, not in ``pack``, and every packet of ours once carried 0,
    which PX4 v1.16 SITL logged as 254 messages lost for each one received (telemetry_status
    rx_message_lost_rate 253.9 in a flight of px4_long_figure.yaml)."""
    from groundstation.wire import signing

    signing.before_pack(codec)
    buf = msg.pack(codec)
    codec.seq = (codec.seq + 1) % 256
    return buf


def parse_datagram(codec, data: bytes) -> list:
    """All complete messages in one datagram; unknown ids and bad bytes are skipped quietly.

    PX4 sends ids from its development dialect (410, 411, 8, 380) that pymavlink's common set
    lacks; they come back as ``MAVLink_unknown`` / bad data and are dropped here.
    """
    out = []
    try:
        msgs = codec.parse_buffer(data) or []
    except Exception:
        # A malformed packet that the robust parser still chokes on: drop the datagram.
        codec.total_receive_errors += 1
        return out
    for m in msgs:
        if m.get_type() in ("BAD_DATA",) or m.get_type().startswith("UNKNOWN"):
            continue
        out.append(m)
    return out


@lru_cache(maxsize=1)
def _packet_table() -> tuple[dict[int, tuple[str, bytes]], object]:
    """Message id -> (type name, CRC_EXTRA as one byte), and the dialect's CRC-16/MCRF4XX
    (fastcrc's; None without it)."""
    d = dialect()
    table = {mid: (cls.msgname, bytes((cls.crc_extra,))) for mid, cls in d.mavlink_map.items()}
    return table, getattr(d, "mcrf4xx", None)


def peek_packet(data: bytes) -> tuple[str, int, int, int] | None:
    """(type name, source system, source component, sequence) of a datagram that is exactly one
    unsigned MAVLink 2 packet of a message the dialect knows, its checksum (with the message's
    CRC_EXTRA) verified; None for anything else (signed, MAVLink 1, two packets, a bad checksum,
    an unknown id), which is the full parser's to judge. PX4 sends one packet per datagram
    (px4-capture): its telemetry is read this way without being decoded."""
    n = len(data)
    if n < 12 or data[0] != 0xFD or data[2] != 0 or n != data[1] + 12:
        return None
    table, crc16 = _packet_table()
    entry = table.get(data[7] | data[8] << 8 | data[9] << 16)
    if entry is None or crc16 is None:
        return None
    name, extra = entry
    if crc16(extra, crc16(data[1 : n - 2], 0xFFFF)) != data[n - 2] | data[n - 1] << 8:
        return None
    return name, data[5], data[6], data[4]


# The serial rates a link may use (the mission config and the link check the same list).
SERIAL_BAUDS = (
    9600,
    19200,
    38400,
    57600,
    115200,
    230400,
    460800,
    500000,
    576000,
    921600,
    1000000,
    1152000,
    1500000,
    2000000,
    3000000,
)
