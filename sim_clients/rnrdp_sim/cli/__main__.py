"""``python -m rnrdp_sim.cli``: the same as ``rnrdp-client``."""

import sys

from rnrdp_sim.cli import main

sys.exit(main())
