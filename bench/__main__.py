"""``python -m bench``: the bench's child process and its ``keys`` command (:mod:`bench.child`)."""

import sys

from bench.child import main

sys.exit(main())
