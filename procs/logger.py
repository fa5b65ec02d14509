"""MCAP logger: records every LCM channel (raw bytes, receive time, sender utime) to a rotating MCAP series.

    python -m procs.logger --out logs/run.mcap [--json] [--foxglove] [--copies-after] [--rotate-mb N]
                           [--rotate-s S] [--chunk-kb K] [--flush-s S] [--channels REGEX] [--exclude REGEX]

Receive thread -> in-memory queue -> writer thread: the receive path never waits on the disk; if the
writer falls behind, JSON copies are skipped first, then whole messages are dropped and counted.
A clean stop (SIGINT/SIGTERM) writes the MCAP summary; after SIGKILL the file is still readable and
loses at most the last flush interval (docs/logging.md). An existing file is never overwritten: a
restarted logger continues in the next numbered file with a LOG_GAP note.
"""

from __future__ import annotations

import argparse
import logging
import re
import shlex
import signal
import sys
import time
from pathlib import Path

import gentlegrasp_msgs as msgs
from gentlegrasp import logs
from gentlegrasp.comms.bus import Bus, BusError, resolve_url, with_recv_buffer
from gentlegrasp.logs.copies import CopyPolicy, add_copies_to_series, add_copy_flags
from gentlegrasp.logs.recorder import SILENT_S, Recorder
from gentlegrasp.node.runtime import Heartbeat, StopFlag, base_parser, setup_logging

log = logging.getLogger("logger")


def build_parser() -> argparse.ArgumentParser:
    ap = base_parser(__doc__.splitlines()[0], "logger")
    ap.add_argument("--out", required=True, type=Path,
                    help="MCAP file (or directory) to write; never overwritten: a taken name continues "
                         "in NAME.001.mcap, NAME.002.mcap ...")
    ap.add_argument("--json", action=argparse.BooleanOptionalAction, default=False,
                    help="also write decoded JSON copies (<CHANNEL>/json) for Foxglove (default off; "
                         "the supervisor turns it on in simulation)")
    ap.add_argument("--foxglove", action=argparse.BooleanOptionalAction, default=False,
                    help="also write the Foxglove views (/viz/*: scene, transforms, fingertip images, plots, "
                         "health; gentlegrasp/viz/views.py, docs/foxglove.md), so that Foxglove shows the cell "
                         "from the log alone (default off; the profiles turn it on)")
    ap.add_argument("--copies-after", action="store_true",
                    help="record only the raw messages while running and add the --json copies and --foxglove views "
                         "when the recording stops (each file rewritten, its raw messages unchanged): the run's CPU "
                         "goes to the system, the copies cost a few seconds at the end (the simulated profiles)")
    ap.add_argument("--copies-after-max", type=int, default=500_000, metavar="MESSAGES",
                    help="--copies-after: a recording of more messages is left raw at the stop and the logger "
                         "prints the tools/add_copies.py command that adds them; the rewrite takes ~60,000 "
                         "messages a second on a 2-core VM, and a stop far longer would outlast the supervisor's "
                         "stop timeout (default %(default)s)")
    add_copy_flags(ap, chunk_note=": a chunk also ends at every flush (--flush-s), so at the system's rates "
                                  "this limit is rarely reached")
    ap.add_argument("--rotate-mb", type=float, default=None, help="start a new file after N MB")
    ap.add_argument("--rotate-s", type=float, default=None, help="start a new file after S seconds")
    ap.add_argument("--flush-s", type=float, default=0.25,
                    help="hand the open chunk to the OS at least this often (bounds SIGKILL loss)")
    ap.add_argument("--fsync", action="store_true", help="fsync at every flush (power-loss safety)")
    ap.add_argument("--channels", default=".*", help="LCM channel regex to record (default all)")
    ap.add_argument("--exclude", default=None, help="regex of channels not to record")
    ap.add_argument("--max-queue-mb", type=float, default=256,
                    help="received but unwritten data kept in memory before messages are dropped")
    ap.add_argument("--recv-buf-mb", type=float, default=16,
                    help="socket receive buffer per channel group (udpm), MB: what a busy machine's backlog may "
                         "reach before messages are lost")
    ap.add_argument("--retry-s", type=float, default=5.0, help="after a write error, retry a new file this often")
    return ap


def buffer_shortfall(bus: object) -> str:
    """A warning when the kernel gave the logger's sockets less receive buffer than asked ('' if not):
    each socket then holds that much less of a busy moment, and what overflows is lost."""
    sizes = getattr(bus, "receive_buffers", lambda: [])()
    short = [(g, asked, got) for g, asked, got in sizes if 0 < got < asked]
    if not short:
        return ""
    asked = max(a for _, a, _ in short)
    got = min(g for _, _, g in short)
    return (f"socket receive buffers of {got // 1024} KiB, not the {asked // 1024} KiB asked "
            f"({len(short)} of {len(sizes)} groups): net.core.rmem_max caps them, so a busy moment of "
            f"the machine loses messages sooner; raise it: sudo sysctl -w net.core.rmem_max={asked}")


def main(argv: list[str] | None = None, bus: Bus | None = None) -> int:
    """Run the logger; bus: the bus to record (a test's), else one on --lcm-url."""
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level, args.name)
    # a file-size limit must give an error we can report, not kill the process
    if hasattr(signal, "SIGXFSZ"):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    stop = StopFlag().install()
    for opt, rx in (("--channels", args.channels), ("--exclude", args.exclude), ("--json-exclude", args.json_exclude)):
        try:
            re.compile(rx or "")
        except re.error as exc:
            print(f"{args.name}: error: bad {opt} regex {rx!r}: {exc}", file=sys.stderr)
            return 2
    url = with_recv_buffer(resolve_url(args.lcm_url), int(args.recv_buf_mb * 1024 * 1024))
    if bus is None:
        try:
            bus = Bus(url, name=args.name, arrival_times=True)
        except BusError as exc:
            print(f"{args.name}: {exc}", file=sys.stderr)
            return 2
    hb = Heartbeat(bus, args.name)
    info = {"logger": args.name, "lcm_url": url, "channels": args.channels, "exclude": args.exclude or ""}
    try:
        writer = logs.LogWriter(
            args.out, json=args.json and not args.copies_after, views=args.foxglove and not args.copies_after,
            chunk_kb=args.chunk_kb, compression=args.compression,
            rotate_mb=args.rotate_mb, rotate_s=args.rotate_s, fsync=args.fsync, info=info,
        )
    except logs.LogWriteError as exc:
        print(f"{args.name}: error: {exc}", file=sys.stderr)
        hb.set(msgs.heartbeat_t.FAULT, str(exc))
        time.sleep(0.3)  # a second heartbeat, so a monitor that missed the first still sees the fault
        hb.send()
        return 2
    except ValueError as exc:
        print(f"{args.name}: error: {exc}", file=sys.stderr)
        return 2
    try:
        rec = Recorder(bus, writer, channels=args.channels, exclude=args.exclude, flush_s=args.flush_s,
                       max_queue_bytes=int(args.max_queue_mb * 1e6), retry_s=args.retry_s,
                       json_exclude=args.json_exclude, json_max_hz=args.json_max_hz)
    except re.error as exc:
        print(f"{args.name}: error: bad --channels/--exclude regex: {exc}", file=sys.stderr)
        writer.close()
        return 2
    rec.start()
    log.info("recording %s to %s%s", args.channels, writer.path, " (+ JSON copies)" if args.json else "")
    short = buffer_shortfall(bus)
    if short:
        log.warning(short)
    hb.set(msgs.heartbeat_t.OK, str(writer.path))
    last_dropped = 0
    last_kernel = 0
    degraded_until = 0.0
    silent_logged = False
    rx_failed = False
    while not stop:
        stop.wait(0.05)
        if not rec.writing:
            log.error("the writer thread has stopped; exiting so that the supervisor restarts the logger")
            hb.set(msgs.heartbeat_t.FAULT, "writer thread stopped")
            return 1
        if not rec.receiving:  # the writer still works: finish the file as at a stop, then exit 1
            log.error("the receive thread has stopped; exiting so that the supervisor restarts the logger")
            hb.set(msgs.heartbeat_t.FAULT, "receive thread stopped")
            hb.send()
            rx_failed = True
            break
        hb.counters.update(rec.counters())
        now = time.monotonic()
        if rec.dropped != last_dropped:
            log.warning("queue full: %d messages dropped so far", rec.dropped)
            last_dropped = rec.dropped
            degraded_until = now + 10.0
        kernel = rec.kernel_dropped() or 0
        if kernel != last_kernel:
            log.warning("%d datagrams lost before the logger read them (%d so far): its socket buffers "
                        "overflowed, the machine is too busy for the logger", kernel - last_kernel, kernel)
            last_kernel = kernel
            degraded_until = now + 10.0
        silent = rec.silent_s(now)
        if (silent > SILENT_S) != silent_logged:
            silent_logged = not silent_logged
            if silent_logged:
                log.warning("nothing received for %.0f s, not even this logger's own heartbeat: the bus or the "
                            "receive thread is stuck", silent)
            else:
                log.info("receiving again")
        if rec.error:
            hb.set(msgs.heartbeat_t.FAULT, rec.error)
        elif silent > SILENT_S:
            hb.set(msgs.heartbeat_t.DEGRADED, f"nothing received for {silent:.0f} s")
        elif now < degraded_until:
            hb.set(msgs.heartbeat_t.DEGRADED, f"lost {rec.dropped} messages (queue full) and {last_kernel} "
                                              f"datagrams (socket buffers full)")
        else:
            hb.set(msgs.heartbeat_t.OK, str(writer.path))
        hb.poll()
    if not rx_failed:  # a failed receive thread's FAULT stays the last word
        hb.set(msgs.heartbeat_t.STOPPING, "finishing log")
    rec.stop()
    code = 0
    try:
        writer.close()
    except logs.LogWriteError as exc:
        print(f"{args.name}: error: {exc}", file=sys.stderr)
        code = 1
    c = rec.counters()
    if args.copies_after and (args.json or args.foxglove) and not code:
        if c["written"] > args.copies_after_max:
            print(f"{args.name}: {c['written']} messages, more than --copies-after-max {args.copies_after_max}: "
                  f"the JSON copies and Foxglove views are not added at the stop (the raw recording is complete); "
                  f"add them with: {add_copies_command(args, writer.files)}", file=sys.stderr)
        else:
            code = _add_copies(args, writer.files, c)
    print(
        f"{args.name}: wrote {c['written']} messages ({c['json_written']} JSON copies, {c['views_written']} "
        f"Foxglove view messages) to "
        f"{', '.join(str(p) for p in writer.files)}; received {c['received']}, dropped {c['dropped']}, "
        f"lost in full socket buffers {c.get('kernel_dropped', 'unknown')}, "
        f"lost to write errors {c['lost_to_errors']}, JSON skipped {c['json_skipped']}, "
        f"unknown-type messages dropped {c['unknown_dropped']}",
        file=sys.stderr,
    )
    hb.counters.update(c)
    hb.send()
    return 1 if (code or rec.error_count or rx_failed) else 0


def add_copies_command(args: argparse.Namespace, files: list[Path]) -> str:
    """The tools/add_copies.py command line that adds what --copies-after would have added to these files."""
    cmd = ["python", "tools/add_copies.py", *([] if args.json else ["--no-json"]),
           *([] if args.foxglove else ["--no-foxglove"]),
           *(["--json-exclude", args.json_exclude] if args.json_exclude else []),
           "--json-max-hz", f"{args.json_max_hz:g}", "--compression", args.compression,
           "--chunk-kb", f"{args.chunk_kb:g}", *map(str, files)]
    return shlex.join(cmd)


def _add_copies(args: argparse.Namespace, files: list[Path], counters: dict) -> int:
    """--copies-after: the JSON copies and Foxglove views, file by file, once the recording has stopped."""
    t0 = time.monotonic()
    code = 0
    for r in add_copies_to_series(files, json=args.json, views=args.foxglove,
                                  policy=CopyPolicy(args.json_exclude, args.json_max_hz),
                                  compression=args.compression, chunk_kb=args.chunk_kb):
        if r.error:
            print(f"{args.name}: error: cannot add the copies to {r.path} (the raw recording is kept): {r.error}",
                  file=sys.stderr)
            code = 1
            continue
        counters["json_written"] += r.json
        counters["views_written"] += r.views
    log.info("JSON copies and Foxglove views added in %.1f s", time.monotonic() - t0)
    return code

if __name__ == "__main__":
    sys.exit(main())
