"""``python -m services.px4bridge``: same as ``tagvio run px4bridge``."""

import sys

from services.px4bridge.service import main
from tagvio.logs import setup_logging

setup_logging()
sys.exit(main(sys.argv[1:]))
