"""``python -m swarmq_torch.bench ARGS_JSON``: one benchmark point in its own process."""

import sys

from swarmq_torch.bench import point_main

point_main(sys.argv[1:])
