#!/usr/bin/env python3
"""Add the JSON copies and the Foxglove views to recordings made raw (procs/logger.py --copies-after, or
a long run the logger left raw at its stop): each file is rewritten beside itself, its raw messages, log
times and sequences unchanged, and renamed over the original once complete.

    python tools/add_copies.py logs/sim-20261218-093001.mcap
    python tools/add_copies.py --json-exclude 'TACTILE_PREVIEW_.*' --json-max-hz 10 logs/run.mcap logs/run.001.mcap

The flags mean what the logger's do (docs/logging.md); the files of one series share one copy policy, as
they do live. Exit 0: every file done; 1: a file could not take them (it keeps its raw recording); 2: bad
arguments.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gentlegrasp.logs.copies import CopyPolicy, add_copies_to_series, add_copy_flags


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", type=Path, help="MCAP files, a series in order")
    ap.add_argument("--json", action=argparse.BooleanOptionalAction, default=True, help="the JSON copies")
    ap.add_argument("--foxglove", action=argparse.BooleanOptionalAction, default=True, help="the Foxglove views")
    add_copy_flags(ap)
    a = ap.parse_args(argv)
    if not (a.json or a.foxglove):
        ap.error("nothing to add: --no-json and --no-foxglove")
    missing = [str(f) for f in a.files if not f.is_file()]
    if missing:
        ap.error(f"no such file: {', '.join(missing)}")
    code = 0
    policy = CopyPolicy(a.json_exclude, a.json_max_hz)
    for r in add_copies_to_series(a.files, json=a.json, views=a.foxglove, policy=policy,
                                  compression=a.compression, chunk_kb=a.chunk_kb):
        if r.error:
            print(f"add_copies: {r.path}: cannot add the copies (the raw recording is kept): {r.error}",
                  file=sys.stderr)
            code = 1
            continue
        print(f"{r.path}: {r.messages} messages, {r.json} JSON copies and {r.views} Foxglove view messages added in "
              f"{r.seconds:.1f} s ({r.messages / max(r.seconds, 1e-9):,.0f} messages/s)")
    return code


if __name__ == "__main__":
    sys.exit(main())
