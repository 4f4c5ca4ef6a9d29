"""``groundstation logs [ROOT]``: the log book, one line per flight folder, newest first.

Each line is read from the folder's own files, never from a vehicle: ``summary.json`` (written
when the recorder closes: mission, start, exit status, recorded time, streamer counts),
``analysis.json`` (``groundstation analyze`` or the report of ``rehearse`` / ``fly``: the true
tracking cost g and the RMS position error over the mission windows, the flown span) and
``mission.yaml`` (vehicle preset, policy, planner). A folder with a file missing or broken is
still listed, with what is missing in its ``problem`` column: a flight killed before its recorder
closed has no summary.json (its MCAP can be recovered), a flight never analysed has no g.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from groundstation.exit_codes import ExitCode

__all__ = ["LogEntry", "read_entry", "scan", "format_table", "add_logs_arguments", "run_logs"]

#: a flight folder's name: recording.log_folder.folder_name, "YYYYmmddTHHMMSSZ_<mission>"
_FOLDER_RE = re.compile(r"^(\d{8}T\d{6}Z)_(.+)$")
#: files that make a folder a flight folder
_MARKERS = ("summary.json", "flight.mcap", "mission.yaml", "flight.rrd")


@dataclass(frozen=True)
class LogEntry:
    """One flight folder as the log book shows it (None: not known from the folder's files)."""

    folder: str
    started_utc: str | None
    mission: str | None
    vehicle: str | None  # "preset/policy"
    planner: str | None
    exit_status: int | None
    exit_name: str | None
    reason: str | None
    recorded_s: float | None  # the recorder's span (summary.json duration_s)
    flown_s: float | None  # the span analysed against the reference (analysis.json flight)
    g: float | None  # true tracking cost over the usable mission windows (analysis.json overall)
    rms_m: float | None  # RMS position error over those windows
    report: bool
    problem: str | None  # what is missing or broken, one line; None: a complete folder


def _read_json(path: Path) -> tuple[dict | None, str | None]:
    if not path.is_file():
        return None, f"no {path.name}"
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        return None, f"{path.name} unreadable ({type(exc).__name__})"
    if not isinstance(data, dict):
        return None, f"{path.name} is not a JSON object"
    return data, None


def _num(x) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and x == x else None


def read_entry(folder: Path) -> LogEntry:
    """The log-book line of one flight folder. Never raises for a broken folder: what could not
    be read is in ``problem``."""
    problems: list[str] = []
    m = _FOLDER_RE.match(folder.name)
    summary, why = _read_json(folder / "summary.json")
    if why:
        problems.append(
            why
            + (
                " (the recorder never closed: `groundstation analyze` recovers the MCAP)"
                if why.startswith("no ") and (folder / "flight.mcap").is_file()
                else ""
            )
        )
    analysis, why_a = _read_json(folder / "analysis.json")
    if why_a and why_a != "no analysis.json":
        problems.append(why_a)
    mission = vehicle = planner = None
    if (folder / "mission.yaml").is_file():
        from groundstation.flight.mission_config import ConfigError, load_mission

        try:
            mc = load_mission(folder / "mission.yaml")
            mission, planner = mc.name, mc.trajectory.planner
            vehicle = f"{mc.vehicle.preset}/{mc.vehicle.policy}"
        except (ConfigError, OSError) as exc:
            problems.append(f"mission.yaml: {str(exc).splitlines()[0]}")
    else:
        problems.append("no mission.yaml")
    s = summary or {}
    a = analysis or {}
    overall = a.get("overall") if isinstance(a.get("overall"), dict) else {}
    flight = a.get("flight") if isinstance(a.get("flight"), dict) else {}
    code = s.get("exit_status") if isinstance(s.get("exit_status"), int) else None
    try:
        name = ExitCode(code).name if code is not None else None
    except ValueError:
        name = None
    flown = None
    if _num(flight.get("t0")) is not None and _num(flight.get("t1")) is not None:
        flown = float(flight["t1"]) - float(flight["t0"])
    started = _stamp(s.get("start_utc")) or (_stamp(m.group(1)) if m is not None else None)
    return LogEntry(
        folder=str(folder),
        started_utc=started,
        mission=mission
        or (s.get("mission") if isinstance(s.get("mission"), str) else None)
        or (m.group(2) if m else None),
        vehicle=vehicle,
        planner=planner,
        exit_status=code,
        exit_name=name,
        reason=s.get("reason") if isinstance(s.get("reason"), str) else None,
        recorded_s=_num(s.get("duration_s")),
        flown_s=flown,
        g=_num(overall.get("g")),
        rms_m=_num(overall.get("rms_position_m")),
        report=(folder / "report.md").is_file(),
        problem="; ".join(problems) or None,
    )


def _stamp(text) -> str | None:
    """ "YYYY-MM-DD HH:MM:SS" (UTC) from summary.json's ISO start or a folder name's stamp."""
    if not isinstance(text, str):
        return None
    d = re.sub(r"\D", "", text)[:14]
    if len(d) != 14:
        return None
    return f"{d[0:4]}-{d[4:6]}-{d[6:8]} {d[8:10]}:{d[10:12]}:{d[12:14]}"


def _sort_key(e: LogEntry) -> str:
    """Newest first, by the start stamp (then the folder name)."""
    return (e.started_utc or "") + Path(e.folder).name


def scan(root: Path) -> list[LogEntry]:
    """Every flight folder directly under ``root``, newest first."""
    folders = [d for d in root.iterdir() if d.is_dir() and any((d / f).exists() for f in _MARKERS)]
    return sorted((read_entry(d) for d in folders), key=_sort_key, reverse=True)


def _f(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def format_table(entries: list[LogEntry]) -> str:
    """A fixed-width table (one line per flight; problems on their own indented line)."""
    head = ("started (UTC)", "mission", "vehicle", "planner", "exit", "flown s", "g", "RMS m", "report")
    rows = []
    for e in entries:
        exit_ = "-" if e.exit_status is None else f"{e.exit_status} {e.exit_name or ''}".strip()
        rows.append(
            (
                e.started_utc or "-",
                e.mission or "-",
                e.vehicle or "-",
                e.planner or "-",
                exit_,
                _f(e.flown_s if e.flown_s is not None else e.recorded_s, ".1f"),
                _f(e.g, ".1f"),
                _f(e.rms_m, ".3f"),
                "yes" if e.report else "no",
            )
        )
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()
    out = [line(head), line(["-" * w for w in widths])]
    for e, r in zip(entries, rows):
        out.append(line(r))
        if e.problem:
            out.append(f"    {Path(e.folder).name}: {e.problem}")
    return "\n".join(out)


def add_logs_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", nargs="?", default="logs", help="folder of flight folders (default logs/)")
    p.add_argument("--json", action="store_true", help="one JSON array of the entries instead of the table")


def run_logs(args) -> int:
    root = Path(args.root)
    if not root.is_dir():
        print(f"logs: {root}: no such folder", file=sys.stderr)
        return ExitCode.BAD_FILE
    try:
        entries = scan(root)
    except OSError as exc:
        print(f"logs: {root}: {exc.strerror or exc}", file=sys.stderr)
        return ExitCode.BAD_FILE
    if args.json:
        print(json.dumps([dataclasses.asdict(e) for e in entries], indent=1))
    elif not entries:
        print(f"{root}: no flight folders")
    else:
        print(format_table(entries))
    return ExitCode.OK
