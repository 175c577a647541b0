"""``python -m ladder``: the ``ladder`` command."""

import sys

from ladder.cli import main

sys.exit(main())
