"""Convert between lcm-logger event logs (.lcm) and MCAP, event for event.

    python tools/lcmlog.py to-mcap IN.lcm OUT.mcap [--json] [--force]
    python tools/lcmlog.py to-lcm IN.mcap [IN2.mcap ...] OUT.lcm [--force] [--channels RE]
    python tools/lcmlog.py compare A B        (either format; exit 0 if identical event for event)

to-mcap keeps each event's utime as log_time (utime * 1000 ns), its channel and data bytes, and its
event number as the MCAP message sequence; schemas are found by fingerprint as the logger does.
to-lcm writes utime = log_time // 1000; event numbers come back from the sequence field when the
MCAP was made by to-mcap, else they count from 0 like lcm-logger. So .lcm -> MCAP -> .lcm gives the
same file byte for byte.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path

from gentlegrasp import logs

SOURCE_KEY = "converted_from"
EVENTNUM_KEY = "sequence_is_lcm_eventnum"


def _problem_printer(p: logs.LogProblem) -> None:
    print(f"lcmlog: {'warning' if not p.lost_data else 'error'}: {p}", file=sys.stderr)


def to_mcap(src: Path, dst: Path, json: bool = False, force: bool = False) -> tuple[int, bool]:
    """(events converted, whether the input was damaged)."""
    if dst.exists():
        if not force:
            raise SystemExit(f"lcmlog: error: {dst} exists (use --force to replace it)")
        dst.unlink()
    problems: list[logs.LogProblem] = []

    def report(p: logs.LogProblem) -> None:
        problems.append(p)
        _problem_printer(p)

    info = {SOURCE_KEY: src.name, EVENTNUM_KEY: "true"}
    n = 0
    try:
        w = logs.LogWriter(dst, json=json, exact_path=True, info=info)
    except logs.LogWriteError as exc:
        raise SystemExit(f"lcmlog: error: {exc}") from None
    try:
        for ev in logs.iter_lcm_log(src, on_problem=report):
            if not 0 <= ev.eventnum <= 0xFFFFFFFF:
                raise SystemExit(f"lcmlog: error: event number {ev.eventnum} does not fit MCAP's 32-bit sequence")
            w.write(ev.channel, ev.data, ev.utime * 1000, sequence=ev.eventnum)
            n += 1
    finally:
        w.close()
    return n, any(p.lost_data for p in problems)


def _mcap_events(srcs: list[Path], channels: str | None, report) -> Iterator[logs.LcmEvent]:
    use_seq = all(
        any(name == logs.META_LOG and d.get(EVENTNUM_KEY) == "true" for name, d in logs.read_metadata(p))
        for p in srcs
    )
    reader = logs.LogReader(srcs, channels=channels, decode=False, on_problem=report)
    for i, m in enumerate(reader):
        yield logs.LcmEvent(m.sequence if use_seq else i, m.log_time_ns // 1000, m.channel, m.data)


def to_lcm(srcs: list[Path], dst: Path, channels: str | None = None, force: bool = False) -> tuple[int, bool]:
    problems: list[logs.LogProblem] = []

    def report(p: logs.LogProblem) -> None:
        problems.append(p)
        _problem_printer(p)

    try:
        out = logs.LcmLogWriter(dst, overwrite=force)
    except FileExistsError:
        raise SystemExit(f"lcmlog: error: {dst} exists (use --force to replace it)") from None
    except OSError as exc:
        raise SystemExit(f"lcmlog: error: cannot write {dst}: {exc.strerror}") from None
    with out:
        for ev in _mcap_events(srcs, channels, report):
            out.write(ev.utime, ev.channel, ev.data, ev.eventnum)
    return out.count, any(p.lost_data for p in problems)


def read_events(path: Path) -> Iterator[logs.LcmEvent]:
    """Events of either format (MCAP by magic number)."""
    with open(path, "rb") as f:
        is_mcap = f.read(8) == logs.MCAP_MAGIC
    if is_mcap:
        return _mcap_events([path], None, _problem_printer)
    return logs.iter_lcm_log(path, on_problem=_problem_printer)


def compare(a: Path, b: Path) -> int:
    n = 0
    ia, ib = read_events(a), read_events(b)
    while True:
        ea, eb = next(ia, None), next(ib, None)
        if ea is None and eb is None:
            print(f"identical: {n} events")
            return 0
        if ea != eb:
            def show(e: logs.LcmEvent | None) -> str:
                if e is None:
                    return "(no more events)"
                return f"#{e.eventnum} utime {e.utime} {e.channel} {len(e.data)} bytes"
            print(f"differ at event {n}:\n  {a}: {show(ea)}\n  {b}: {show(eb)}")
            return 1
        n += 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("to-mcap", help=".lcm event log -> MCAP")
    p.add_argument("src", type=Path)
    p.add_argument("dst", type=Path)
    p.add_argument("--json", action="store_true", help="also write decoded JSON copies")
    p.add_argument("--force", action="store_true")
    p = sub.add_parser("to-lcm", help="MCAP -> .lcm event log")
    p.add_argument("paths", type=Path, nargs="+", metavar="SRC... DST")
    p.add_argument("--channels", default=None, help="regex of channels to keep")
    p.add_argument("--force", action="store_true")
    p = sub.add_parser("compare", help="event-for-event comparison of two logs (either format)")
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    args = ap.parse_args(argv)
    if args.cmd == "to-mcap":
        if not args.src.exists():
            raise SystemExit(f"lcmlog: error: no such file {args.src}")
        n, damaged = to_mcap(args.src, args.dst, json=args.json, force=args.force)
        print(f"{args.src} -> {args.dst}: {n} events", file=sys.stderr)
        return 1 if damaged else 0
    if args.cmd == "to-lcm":
        if len(args.paths) < 2:
            ap.error("to-lcm needs SRC.mcap [SRC2.mcap ...] DST.lcm")
        *srcs, dst = args.paths
        missing = [str(s) for s in srcs if not s.exists()]
        if missing:
            raise SystemExit(f"lcmlog: error: no such file {', '.join(missing)}")
        n, damaged = to_lcm(srcs, dst, channels=args.channels, force=args.force)
        print(f"{', '.join(map(str, srcs))} -> {dst}: {n} events", file=sys.stderr)
        return 1 if damaged else 0
    return compare(args.a, args.b)


if __name__ == "__main__":
    sys.exit(main())
