"""``python -m flockctl`` = the ``flockctl`` command."""

import sys

from flockctl.cli import main

sys.exit(main())
