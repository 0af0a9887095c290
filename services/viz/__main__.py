"""``python -m services.viz``: same as ``tagvio run viz``."""

import sys

from services.viz.service import main

sys.exit(main(sys.argv[1:]))
