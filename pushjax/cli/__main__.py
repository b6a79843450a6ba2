"""``python -m pushjax.cli``: the ``pushjax`` command."""

import sys

from pushjax.cli import main

sys.exit(main())
