"""``python -m services.px4bridge``: same as ``tagvio run px4bridge``."""

import sys

from services.px4bridge.service import main

sys.exit(main(sys.argv[1:]))
