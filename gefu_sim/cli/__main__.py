"""`python -m gefu_sim.cli` (also what torchrun runs)."""

import sys

from gefu_sim.cli import main

sys.exit(main())
