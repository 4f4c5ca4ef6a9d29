"""The table of results/px4_sitl/README.md, read from flight folders (``make test-px4`` flights on
PX4 SITL, or rehearsals against sim_link): one row per folder from its summary.json and
analysis.json, then the medians (min-max) per mission and vehicle.

    python tests/px4_table.py LOG_ROOT [LOG_ROOT ...]     (folders with summary.json under them)

Not a test (pytest does not collect it); it prints Markdown on stdout.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
from pathlib import Path

COLUMNS = (
    ("vehicle", "vehicle"),
    ("exit", "exit"),
    ("skipped", "skipped"),
    ("p99_ms", "p99 period dev. [ms]"),
    ("rms", "RMS pos [m]"),
    ("takeoff_max", "take-off max [m]"),
    ("est_truth", "estimate - truth RMS [m]"),
    ("truth_ref", "truth - reference RMS [m]"),
    ("yaw_deg", "RMS yaw [deg]"),
    ("clock_min", "vehicle clock (min)"),
    ("steal", "steal [% of cores]"),
    ("replanned", "windows spliced / kept"),
)


def _load(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def row(folder: Path) -> dict:
    s, a = _load(folder / "summary.json"), _load(folder / "analysis.json")
    fl = a.get("flight") or {}
    tr = (a.get("truth") or {}).get("in_flight") or {}
    rp = s.get("replanning") or {}
    spliced = len(rp["spliced"]) if isinstance(rp.get("spliced"), list) else None
    return {
        "folder": folder.name,
        "mission": s.get("mission"),
        "vehicle": "sim_link" if (folder / "vehicle_stats.json").exists() else "PX4 SITL",
        "exit": s.get("exit_status"),
        "skipped": (s.get("streamer") or {}).get("skipped"),
        "p99_ms": ((a.get("setpoint_timing") or {}).get("period_deviation") or {}).get("p99_ms"),
        "rms": fl.get("rms_position_m"),
        "takeoff_max": ((fl.get("by_phase") or {}).get("takeoff") or {}).get("max_position_m"),
        "est_truth": (tr.get("estimate_error") or {}).get("rms_m"),
        "truth_ref": (tr.get("tracking_truth_vs_reference") or {}).get("rms_m"),
        "yaw_deg": math.degrees(fl["rms_yaw_rad"]) if fl.get("rms_yaw_rad") is not None else None,
        "clock_min": (s.get("vehicle_clock") or {}).get("min_rate"),
        "steal": (((s.get("cpu") or {}).get("host")) or {}).get("steal_pct_of_all_cores"),
        "replanned": f"{spliced} / {len(rp.get('kept') or {})}" if spliced is not None else "-",
    }


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    rows = [row(p.parent) for root in argv for p in sorted(Path(root).glob("*/summary.json"))]
    if not rows:
        print(f"px4_table: no flight folders under {', '.join(argv)}", file=sys.stderr)
        return 2
    print("| mission | folder | " + " | ".join(h for _, h in COLUMNS) + " |")
    print("|---|---|" + "---:|" * len(COLUMNS))
    for r in rows:
        print(f"| {r['mission']} | {r['folder']} | " + " | ".join(_fmt(r[k]) for k, _ in COLUMNS) + " |")
    print()
    print("Medians (min-max):")
    print()
    for key in sorted({(r["mission"], r["vehicle"]) for r in rows}, key=str):
        mine = [r for r in rows if (r["mission"], r["vehicle"]) == key]
        ok = sum(r["exit"] == 0 for r in mine)
        parts = []
        for k, h in COLUMNS[2:-1]:
            vals = [r[k] for r in mine if isinstance(r[k], int | float)]
            if vals:
                parts.append(f"{h} {_fmt(float(statistics.median(vals)))} ({_fmt(min(vals))}-{_fmt(max(vals))})")
        print(f"- {key[0]} on {key[1]}: {ok}/{len(mine)} exit 0; " + "; ".join(parts))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
