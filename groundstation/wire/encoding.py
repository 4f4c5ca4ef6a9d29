"""Encodings on the wire: PX4's bytewise parameter values and its STATUSTEXT chunks."""

from __future__ import annotations

import struct

import numpy as np

# --------------------------------------------------------------------------------------------
# Parameters on the wire (PX4 encodes integers "bytewise" in the float field)
# --------------------------------------------------------------------------------------------

MAV_PARAM_TYPE_UINT8 = 1
MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_UINT16 = 3
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_UINT32 = 5
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

_INT_FORMATS = {
    MAV_PARAM_TYPE_UINT8: "<B",
    MAV_PARAM_TYPE_INT8: "<b",
    MAV_PARAM_TYPE_UINT16: "<H",
    MAV_PARAM_TYPE_INT16: "<h",
    MAV_PARAM_TYPE_UINT32: "<I",
    MAV_PARAM_TYPE_INT32: "<i",
}


def encode_param_value(value: float | int, param_type: int) -> float:
    """Value -> the float that goes into PARAM_VALUE / PARAM_SET.param_value (PX4 bytewise)."""
    if param_type == MAV_PARAM_TYPE_REAL32:
        return float(np.float32(value))
    fmt = _INT_FORMATS.get(param_type)
    if fmt is None:
        raise ValueError(f"unsupported MAV_PARAM_TYPE {param_type}")
    if float(value) != int(value):
        raise ValueError(f"integer parameter cannot take {value!r}")
    raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
    return struct.unpack("<f", raw)[0]


def decode_param_value(param_value: float, param_type: int) -> float | int:
    """The float in PARAM_VALUE.param_value -> the parameter's value (int for integer types)."""
    if param_type == MAV_PARAM_TYPE_REAL32:
        return float(param_value)
    fmt = _INT_FORMATS.get(param_type)
    if fmt is None:
        raise ValueError(f"unsupported MAV_PARAM_TYPE {param_type}")
    raw = struct.pack("<f", float(param_value))
    size = struct.calcsize(fmt)
    return struct.unpack(fmt, raw[:size])[0]


def param_id_str(param_id) -> str:
    """PARAM_VALUE.param_id (bytes or str, NUL padded to 16) -> str."""
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", errors="replace")
    return param_id.split("\x00", 1)[0]


# --------------------------------------------------------------------------------------------
# STATUSTEXT as PX4 words it
# --------------------------------------------------------------------------------------------

STATUSTEXT_CHUNK = 50


def statustext_chunks(text: str) -> list[bytes]:
    """PX4 ends every text with a TAB and splits texts over 50 characters into 50-byte chunks."""
    raw = (text + "\t").encode("ascii", errors="replace")
    return [raw[i : i + STATUSTEXT_CHUNK] for i in range(0, len(raw), STATUSTEXT_CHUNK)] or [b""]


def join_statustext(chunks: list) -> str:
    text = "".join(c.decode("ascii", errors="replace") if isinstance(c, bytes) else c for c in chunks)
    return text.split("\x00", 1)[0].rstrip("\t")
