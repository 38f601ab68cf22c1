"""``python -m swarmq_torch ...`` is the ``swarmq`` command."""

import sys

from swarmq_torch.cli import main

sys.exit(main())
