"""``tagvio run SERVICE``: start one service in this process.

Each service is a package ``services/<name>/`` whose ``service.py`` has ``main(argv) -> int``
(``python -m services.<name>`` does the same). ``router`` is built in: a Zenoh router;
``group`` runs several services in one process (apps/group.py).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from types import ModuleType

SERVICES: tuple[str, ...] = (
    "router",
    "group",
    "camera",
    "detector",
    "estimator",
    "px4bridge",
    "viz",
    "sim",
    "offboard",
    "recorder",
)


def import_built(module_name: str) -> ModuleType | None:
    """Import a command or service module; None when that module itself is not built yet.

    A missing dependency *inside* a built module still raises: it is a bug, not a plan.
    """
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name and module_name.startswith(err.name):
            return None
        raise


def _router(argv: Sequence[str]) -> int:
    from tagvio.bus import DEFAULT_ROUTER, run_router

    ap = argparse.ArgumentParser(prog="tagvio run router", description="a Zenoh router (no zenohd needed)")
    ap.add_argument("--listen", action="append", help=f"endpoint to listen on (default {DEFAULT_ROUTER})")
    ap.add_argument("--config", help="Zenoh JSON5 config file (TLS, auth, ACL)")
    a = ap.parse_args(list(argv))
    run_router(a.listen or [DEFAULT_ROUTER], config_file=a.config)
    return 0


def main(argv: Sequence[str]) -> int:
    """Run the named service with the remaining arguments."""
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: tagvio run SERVICE [--config FILE] [options]\n\nservices: " + ", ".join(SERVICES))
        return 0 if argv else 2
    name, rest = argv[0], list(argv[1:])
    if name not in SERVICES:
        print(f"tagvio run: unknown service {name!r}; services: {', '.join(SERVICES)}", file=sys.stderr)
        return 2
    if name == "router":
        return _router(rest)
    if name == "group":
        from apps.group import main as group_main

        return group_main(rest)
    module = import_built(f"services.{name}.service")
    if module is None:
        print(f"tagvio run {name}: service not built yet in this version", file=sys.stderr)
        return 2
    return int(module.main(rest) or 0)
