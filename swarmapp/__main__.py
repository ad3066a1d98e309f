"""``python -m swarmapp`` is the ``swarmloc`` command (the runner starts its children so)."""

import sys

from swarmapp.cli import main

sys.exit(main())
