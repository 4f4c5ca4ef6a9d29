"""Where the checkout is: the repository root, for the shipped checkpoints, the results folders
and the code version (the package is installed editable from the checkout; ``make`` does it)."""

from __future__ import annotations

from pathlib import Path

#: The repository root: groundstation/storage/paths.py -> two folders up from groundstation/.
REPO_ROOT = Path(__file__).resolve().parents[2]
