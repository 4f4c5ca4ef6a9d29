"""One rehearsal as a user runs it, for the tests that need a real flight folder."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def rehearse(mission: Path, *args: str, timeout: float = 300) -> Path:
    """``groundstation rehearse MISSION --quiet ARGS`` (exit 0 asserted); its log folder."""
    out = subprocess.run(
        [sys.executable, "-m", "groundstation", "rehearse", str(mission), "--quiet", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    m = re.search(r"^log folder: (.+)$", out.stdout, re.M)
    assert m, out.stdout
    return Path(m.group(1))
