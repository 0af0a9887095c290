"""The ``tagvio`` command: a registry of subcommands, each a module with ``main(argv) -> int``.

Subcommand modules are imported only when used, so ``tagvio --help`` is instant and a
command whose module is not built yet says so and exits 2. Errors from the core
(TagvioError) become one line on stderr and exit code 1.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from apps.runner import import_built
from tagvio import __version__
from tagvio.errors import TagvioError
from tagvio.logs import setup_logging

COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("apps.runner", "run one service: tagvio run SERVICE [--config F] [options]"),
    "up": ("apps.up", "start a stack of services as processes (tagvio up --profile sim)"),
    "demo": ("apps.demo", "fly the simulated square through the live stack and print the report"),
    "mapgen": ("tagvio.mapgen", "generate a seed-layout tag map: map.yaml + printable map.png/.pdf"),
    "map": ("apps.mapcli", "maps: tagvio map info|convert|check|refine|diff|misprint"),
    "render": ("apps.render_cli", "render what a camera at a pose sees of a map"),
    "detect": ("services.detector.cli", "detect AprilTags in images, print JSON"),
    "estimate": ("services.estimator.cli", "re-estimate poses from recorded detections (CSV/MCAP)"),
    "experiment": ("apps.experiment", "run a closed-loop simulated flight and analyse it"),
    "replay": ("services.recorder.replay", "republish an MCAP recording"),
    "certs": ("apps.certs", "create TLS certificates for the Zenoh profiles"),
    "px4": ("apps.px4cli", "PX4 tools: tagvio px4 params FILE --connection URL (set, read back, diff)"),
}


def _usage() -> str:
    width = max(len(c) for c in COMMANDS)
    lines = [
        f"tagvio {__version__}: AprilTag visual odometry for PX4",
        "",
        "usage: tagvio COMMAND [args]",
        "",
    ]
    lines += [f"  {name:<{width}}  {desc}" for name, (_, desc) in COMMANDS.items()]
    lines += ["", "tagvio COMMAND --help for the options of one command."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if args else 2
    if args[0] == "--version":
        print(f"tagvio {__version__}")
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"tagvio: unknown command {name!r}; run 'tagvio --help' for the list", file=sys.stderr)
        return 2
    module_name = COMMANDS[name][0]
    module = import_built(module_name)
    if module is None:
        print(f"tagvio {name}: not built yet in this version ({module_name} is missing)", file=sys.stderr)
        return 2
    setup_logging()
    try:
        return int(module.main(rest) or 0)
    except TagvioError as err:
        print(f"tagvio {name}: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
