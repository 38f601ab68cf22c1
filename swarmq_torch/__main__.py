"""``python -m swarmq_torch ...`` is the ``swarmq`` command."""

import sys

from swarmq_torch.cli import main

if __name__ == "__main__":  # spawned collector workers import this module too
    sys.exit(main())
