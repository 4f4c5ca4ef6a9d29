"""``python -m groundstation.research.evaluate`` = ``groundstation evaluate``."""

import sys

from groundstation.research.evaluate.command import main

sys.exit(main())
