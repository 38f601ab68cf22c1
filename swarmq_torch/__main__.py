"""``python -m swarmq_torch ...`` is the ``swarmq`` command."""

import sys

from .cli import main

sys.exit(main())
