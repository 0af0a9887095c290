"""Benchmarks (``make bench``): each ``bench/bench_<area>.py`` measures one area side by side."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from typing import Any


def script_main(run: Callable[[bool], dict[str, Any]], table: Callable[[dict[str, Any]], list[str]]) -> None:
    """``python -m bench.bench_<area> [--quick] [--json]``: one area's table (and its JSON)."""
    res = run("--quick" in sys.argv)
    print("\n".join(table(res)))
    if "--json" in sys.argv:
        print(json.dumps(res, indent=1))


def end_child(proc: subprocess.Popen[Any], timeout_s: float = 5.0) -> None:
    """Wait for a reference child told to end (EOF on its stdin, SIGTERM), kill it after
    ``timeout_s``, close its stdout."""
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()
