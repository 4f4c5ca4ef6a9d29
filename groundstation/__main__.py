"""``python -m groundstation`` = the ``groundstation`` command."""

from groundstation.cli import main

raise SystemExit(main())
