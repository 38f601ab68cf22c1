"""``python -m swarmq_torch.bench ARGS_JSON``: one benchmark point in its own process."""

import sys

from swarmq_torch.bench import point_main

if __name__ == "__main__":  # spawned collector workers import this module too
    point_main(sys.argv[1:])
