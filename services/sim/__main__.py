"""``python -m services.sim``: the simulator service (same as ``tagvio run sim``)."""

import sys

from services.sim.service import main

sys.exit(main(sys.argv[1:]))
