"""JSON and atomic files: the one sanitiser and the one atomic writer of the ground station.

``jsonable`` turns what the ground station produces (dataclasses, enums, mappings, numpy arrays
and scalars) into plain JSON values, with NaN and infinities as ``null`` (JSON has no NaN and
Foxglove rejects it). ``write_bytes_atomic`` / ``write_text_atomic`` / ``write_json_atomic`` write
through a temporary file in the same folder, fsync and rename, so a reader never sees half a
file and a crash leaves the old one. Errors are ``OSError`` (callers word them for their file).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path


def jsonable(obj):
    """Plain JSON values, recursively; non-finite floats -> None; unknown objects -> ``str``."""
    if isinstance(obj, enum.Enum):  # before str and int: IntEnum and str-mixin enums are both
        return jsonable(obj.value)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (str, int)) or obj is None:  # bool is an int
        return obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return jsonable(obj.tolist())
    return str(obj)


def dumps(obj, **kwargs) -> str:
    """``json.dumps`` of ``jsonable(obj)``, strict (no NaN can reach the text)."""
    return json.dumps(jsonable(obj), allow_nan=False, **kwargs)


def write_bytes_atomic(path, data: bytes, *, mode: int = 0o644) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder, fsync and rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)  # mkstemp makes 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text_atomic(path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path, obj) -> None:
    """``obj`` as indented JSON (NaN -> null), atomically."""
    write_text_atomic(path, dumps(obj, indent=2) + "\n")
