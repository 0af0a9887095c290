"""``tagvio map info FILE [--json]`` and ``tagvio map convert IN OUT``."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

from tagvio.tagmap import load_map, map_info, save_map


def main(argv: Sequence[str]) -> int:
    """Parse and run a map subcommand."""
    ap = argparse.ArgumentParser(prog="tagvio map", description="inspect or convert tag maps")
    sub = ap.add_subparsers(dest="cmd", required=True)
    info = sub.add_parser("info", help="count, sizes and extent of a map")
    info.add_argument("file")
    info.add_argument("--json", action="store_true", help="print JSON")
    conv = sub.add_parser("convert", help="write any readable map (seed or native) as a native map")
    conv.add_argument("src")
    conv.add_argument("dst")
    a = ap.parse_args(list(argv))
    if a.cmd == "info":
        summary = map_info(load_map(a.file))
        if a.json:
            print(json.dumps(summary))
        else:
            print(f"{a.file}: {summary['count']} tags of {summary['family']} in frame {summary['frame']}")
            for size, n in summary["by_size"].items():
                print(f"  size {size} m: {n}")
            lo, hi = summary["extent"]
            print(f"  centres x {lo[0]}..{hi[0]}  y {lo[1]}..{hi[1]}  z {lo[2]}..{hi[2]} m")
        return 0
    tag_map = load_map(a.src)
    save_map(tag_map, a.dst)
    print(f"wrote {a.dst}: {len(tag_map)} tags")
    return 0
