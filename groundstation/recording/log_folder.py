"""The flight folder: one directory per flight, its layout, its name and its side files.

Layout (``root`` is a parameter; the CLI passes ``logs/``)::

    <root>/<UTC start YYYYmmddTHHMMSSZ>_<mission name>/
        flight.mcap       every record (Foxglove / mcap readers)            groundstation.recording.mcap_file
        flight.rrd        the same flight for the Rerun viewer             groundstation.recording.rrd_file
        mission.yaml      the resolved mission configuration (text given by the caller)
        checkpoint.json   metadata of the learned-penalty checkpoint g_hat (dict given by the caller)
        version.json      code version: git describe / commit when available, package version
        summary.json      written at close: exit status, message counts per channel, tracking figures

Side files are written atomically (temporary file + rename) so that a crash never leaves half a JSON
file behind. Only the standard library is imported here.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path

from groundstation.exit_codes import ExitCode
from groundstation.storage import jsonio
from groundstation.storage.paths import REPO_ROOT

FOLDER_TIME_FORMAT = "%Y%m%dT%H%M%SZ"
MCAP_NAME = "flight.mcap"
RRD_NAME = "flight.rrd"
MISSION_NAME = "mission.yaml"
CHECKPOINT_NAME = "checkpoint.json"
VERSION_NAME = "version.json"
SUMMARY_NAME = "summary.json"
PACKAGE_NAME = "dynaware-groundstation"

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


class FlightFolderError(Exception):
    """A flight folder cannot be created or a side file cannot be written (one-line message)."""

    exit_code = ExitCode.BAD_FILE


@dataclass(frozen=True)
class FlightFolder:
    """Where one flight's files live. ``start_utc`` is the wall-clock start (timezone-aware UTC)."""

    path: Path
    mission_name: str
    start_utc: _dt.datetime

    @property
    def mcap(self) -> Path:
        return self.path / MCAP_NAME

    @property
    def rrd(self) -> Path:
        return self.path / RRD_NAME

    @property
    def mission_yaml(self) -> Path:
        return self.path / MISSION_NAME

    @property
    def checkpoint_json(self) -> Path:
        return self.path / CHECKPOINT_NAME

    @property
    def version_json(self) -> Path:
        return self.path / VERSION_NAME

    @property
    def summary_json(self) -> Path:
        return self.path / SUMMARY_NAME


def safe_mission_name(name: str) -> str:
    """The mission name as it may appear in a folder name: runs of other characters become '-'."""
    cleaned = _SAFE.sub("-", str(name)).strip("-.")
    if not cleaned:
        raise FlightFolderError(f"mission name {name!r} has no usable characters for a folder name")
    return cleaned[:80]


def folder_name(start_utc: _dt.datetime, mission_name: str) -> str:
    """``YYYYmmddTHHMMSSZ_<mission>`` from a timezone-aware (or naive UTC) start time."""
    if start_utc.tzinfo is not None:
        start_utc = start_utc.astimezone(_dt.UTC)
    return f"{start_utc.strftime(FOLDER_TIME_FORMAT)}_{safe_mission_name(mission_name)}"


def create_flight_folder(
    root: str | os.PathLike, mission_name: str, start_utc: _dt.datetime | None = None
) -> FlightFolder:
    """Create ``root/<UTC>_<mission>/`` (and ``root``). Two flights in the same second of the same
    mission get ``_2``, ``_3`` ... suffixes rather than sharing a folder."""
    if start_utc is None:
        start_utc = _dt.datetime.now(_dt.UTC)
    elif start_utc.tzinfo is None:
        start_utc = start_utc.replace(tzinfo=_dt.UTC)
    root = Path(root)
    base = folder_name(start_utc, mission_name)
    try:
        root.mkdir(parents=True, exist_ok=True)
        for k in range(1, 1000):
            path = root / (base if k == 1 else f"{base}_{k}")
            try:
                path.mkdir()
            except FileExistsError:
                continue
            return FlightFolder(path=path, mission_name=mission_name, start_utc=start_utc)
    except OSError as exc:
        raise FlightFolderError(f"cannot create flight folder under {root}: {exc.strerror or exc}") from None
    raise FlightFolderError(f"cannot create flight folder {root / base}: 999 folders of that name exist")


def write_json_atomic(path: Path, obj) -> None:
    """``storage.jsonio.write_json_atomic`` with a one-line FlightFolderError."""
    try:
        jsonio.write_json_atomic(path, obj)
    except OSError as exc:
        raise FlightFolderError(f"cannot write {path}: {exc.strerror or exc}") from None


def write_text_atomic(path: Path, text: str) -> None:
    """``storage.jsonio.write_text_atomic`` with a one-line FlightFolderError."""
    try:
        jsonio.write_text_atomic(path, text)
    except OSError as exc:
        raise FlightFolderError(f"cannot write {path}: {exc.strerror or exc}") from None


def _git(args: list[str], cwd: Path) -> str | None:
    """stdout of a read-only git command, or None when git is absent or the command fails.
    ``--no-optional-locks`` stops status/describe from refreshing the index (they never write)."""
    try:
        out = subprocess.run(["git", "--no-optional-locks", *args], cwd=cwd, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def code_version(repo_dir: str | os.PathLike | None = None) -> dict:
    """The code version: package version (importlib.metadata) and, inside a git work tree, the commit,
    ``git describe --always --dirty`` and whether the tree is dirty. Outside git (or without git) the git
    fields are null: that is not a failure."""
    from importlib import metadata

    repo = Path(repo_dir) if repo_dir is not None else REPO_ROOT
    try:
        package_version = metadata.version(PACKAGE_NAME)
    except metadata.PackageNotFoundError:
        package_version = None
    commit = _git(["rev-parse", "--verify", "-q", "HEAD"], repo) or None
    describe = (_git(["describe", "--always", "--dirty", "--tags"], repo) or None) if commit else None
    status = _git(["status", "--porcelain", "--untracked-files=no"], repo) if commit else None
    return {
        "package": PACKAGE_NAME,
        "package_version": package_version,
        "git_commit": commit,
        "git_describe": describe,
        "git_dirty": (bool(status) if status is not None else None),
    }


def read_json(path: str | os.PathLike) -> dict:
    """Read a side file; a missing or broken file gives a one-line FlightFolderError."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise FlightFolderError(f"{path}: no such file") from None
    except (OSError, ValueError) as exc:
        raise FlightFolderError(f"{path}: not a readable JSON file ({exc})") from None
