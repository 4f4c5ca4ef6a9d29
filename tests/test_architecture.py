"""The architecture holds: the import contracts of pyproject.toml, and what importing costs.

``lint-imports`` (import-linter) checks the contracts statically (``make lint`` runs it in CI);
the tests here check what only running the import shows: the CLI and the wire package start
without jax (an operator's ``groundstation --help`` and a vehicle process start fast).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("jax", "jaxlib", "flax", "jaxopt", "optax", "matplotlib", "rerun", "mavsdk")


def _imported_after(statement: str) -> set[str]:
    code = f"import sys\n{statement}\nprint(' '.join(sorted(m.split('.')[0] for m in sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(out.stdout.split())


@pytest.mark.parametrize(
    "statement",
    [
        "import groundstation.cli",
        "from groundstation import wire",
        "import groundstation.vehicle.link, groundstation.recording.recorder",
    ],
)
def test_import_pulls_nothing_heavy(statement):
    loaded = _imported_after(statement)
    assert not loaded & set(HEAVY), f"{statement} imports {sorted(loaded & set(HEAVY))}"


def test_the_heavy_packages_are_seen_when_imported():
    """The check above can fail: importing the planner's optimiser does load jax."""
    assert "jax" in _imported_after("import planner.dynamics_aware")


def test_import_contracts_hold():
    """The same contracts ``make lint`` checks, so that ``make test`` alone also catches a broken one."""
    lint = Path(sys.executable).with_name("lint-imports")
    out = subprocess.run([str(lint), "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert out.stdout.rstrip().endswith(" 0 broken."), out.stdout[-2000:]
