"""Access to the real PX4 SITL recordings in ``../shared/px4-capture`` (beside the repository).

A tlog is a sequence of (8-byte big-endian epoch-microsecond timestamp, one raw MAVLink 2 packet).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
CAPTURE = SHARED / "px4-capture"


def capture_path(rel: str) -> Path:
    path = CAPTURE / rel
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: the PX4 capture must sit in ../shared/px4-capture")
    return path


def tlog_records(rel: str):
    """Yield (epoch_seconds, packet_bytes) for every packet of a capture tlog."""
    data = capture_path(rel).read_bytes()
    i = 0
    while i < len(data):
        (t_us,) = struct.unpack(">Q", data[i : i + 8])
        i += 8
        length, incompat = data[i + 1], data[i + 2]
        size = 12 + length + (13 if incompat & 1 else 0)
        yield t_us * 1e-6, data[i : i + size]
        i += size


def tlog_packets(rel: str):
    for _, pkt in tlog_records(rel):
        yield pkt


def load_json(rel: str):
    return json.loads(capture_path(rel).read_text())
