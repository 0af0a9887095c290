"""Benchmarks (``make bench``): each ``bench/bench_<area>.py`` measures one area side by side."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from typing import Any


def script_main(run: Callable[[bool], dict[str, Any]], table: Callable[[dict[str, Any]], list[str]]) -> None:
    """``python -m bench.bench_<area> [--quick] [--json]``: one area's table (and its JSON)."""
    res = run("--quick" in sys.argv)
    print("\n".join(table(res)))
    if "--json" in sys.argv:
        print(json.dumps(res, indent=1))
