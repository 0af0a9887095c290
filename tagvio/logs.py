"""One log format for every tagvio process (CLI commands and services alike)."""

from __future__ import annotations

import logging
import os
import sys


def setup_logging() -> None:
    """Log lines as '<time> <level> <logger>: message' on stderr (TAGVIO_LOG sets the level)."""
    logging.basicConfig(
        level=os.environ.get("TAGVIO_LOG", "INFO").upper(),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
