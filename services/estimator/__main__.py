"""``python -m services.estimator``: run the estimator service."""

import sys

from services.estimator.service import main

sys.exit(main(sys.argv[1:]))
