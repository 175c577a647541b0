"""``python -m ladder``: the ``ladder`` command."""

import sys

from ladder.cli import main

if __name__ == "__main__":  # not when a worker process (ladder.offload) imports the main module
    sys.exit(main())
