"""``python -m sim_bridge``."""

import sys

from .cli import main

sys.exit(main())
