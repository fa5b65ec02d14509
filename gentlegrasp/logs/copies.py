"""Which messages get a JSON copy, and adding the copies and Foxglove views to a finished recording.

A JSON copy and a view are for looking at a log (plots, Foxglove); the raw LCM message is what replay
reads. Deriving them costs more CPU than recording the raw message, so on a busy machine (the simulated
system on two cores) the logger can record raw while the system runs and add them when it stops
(`procs/logger.py --copies-after`): :func:`add_copies` rewrites each file message for message, the raw
messages, their log times and sequences unchanged, beside it and renamed over it once complete.
"""

from __future__ import annotations

import argparse
import os
import re
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from .layout import META_LOG
from .reader import LogProblem, iter_messages, read_metadata
from .writer import LogWriter

COMPRESSIONS = ("zstd", "lz4", "none")  # the chunk compressions LogWriter writes

# META_LOG keys the new writer sets itself (what the file now holds); the source's others are kept
_OWN_KEYS = ("json", "json_topic_suffix", "foxglove_views")


def add_copy_flags(ap: argparse.ArgumentParser, chunk_note: str = "") -> None:
    """The options that say how a file's copies are made and written: the logger's and
    tools/add_copies.py's, so that a recording finished later gets the copies the logger would have made."""
    ap.add_argument("--json-exclude", default=None, metavar="REGEX",
                    help="channels recorded raw only, without a JSON copy (e.g. 'TACTILE_PREVIEW_.*')")
    ap.add_argument("--json-max-hz", type=float, default=50.0, metavar="HZ",
                    help="at most this many JSON copies per second of each channel (0 = every message); the raw "
                         "messages are always recorded at full rate")
    ap.add_argument("--compression", choices=COMPRESSIONS, default="zstd")
    ap.add_argument("--chunk-kb", type=float, default=1024,
                    help=f"MCAP chunk size limit, KB{chunk_note}. Each chunk holds ~2.5 KB of memory until the "
                         "file closes (its summary index): fewer, larger chunks hold less (docs/logging.md, Memory)")


class CopyPolicy:
    """JSON copies of the channels not matching exclude, at most max_hz a channel (0: every message)."""

    def __init__(self, exclude: str | None = None, max_hz: float = 0.0) -> None:
        self._rx = re.compile(exclude) if exclude else None
        self._ok: dict[str, bool] = {}
        self._period_ns = int(1e9 / max_hz) if max_hz > 0 else 0
        self._next: dict[str, int] = {}  # per channel: log time of the next copy due

    def wanted(self, channel: str) -> bool:
        ok = self._ok.get(channel)
        if ok is None:
            ok = self._ok[channel] = self._rx is None or self._rx.fullmatch(channel) is None
        return ok

    def due(self, channel: str, t_ns: int) -> bool:
        """At most max_hz copies a channel (decoding the 1 kHz hand loop to JSON costs more than recording
        it); no burst after a gap."""
        if not self._period_ns:
            return True
        due = self._next.get(channel, 0)
        if t_ns < due:
            return False
        period = self._period_ns
        self._next[channel] = due + period if t_ns - due < period else t_ns + period
        return True


def add_copies(path: str | Path, *, json: bool, views: bool, policy: CopyPolicy | None = None,
               compression: str = "zstd", chunk_kb: float = 1024) -> tuple[int, int, int]:
    """Rewrite a finished MCAP file with JSON copies (json) and Foxglove views (views) added.

    Returns (raw messages, JSON copies, view messages). The file is replaced only once the new one is
    complete; on any error the original stays as it was (and the partial copy is removed)."""
    path = Path(path)
    policy = policy or CopyPolicy()
    meta = read_metadata(path)
    log_meta = next((m for name, m in meta if name == META_LOG), {})
    info = {k: v for k, v in log_meta.items() if k not in _OWN_KEYS}
    tmp = path.with_name(f".{path.name}.copies")
    tmp.unlink(missing_ok=True)
    problems: list[LogProblem] = []
    try:
        w = LogWriter(tmp, json=json, views=views, info=info, exact_path=True, compression=compression,
                      chunk_kb=chunk_kb)
        for name, m in meta:
            if name != META_LOG:
                w.add_metadata(name, m)
        for m in iter_messages(path, decode=False, on_problem=problems.append):
            want = json and policy.wanted(m.channel) and policy.due(m.channel, m.log_time_ns)
            w.write(m.channel, m.data, m.log_time_ns, m.publish_time_ns, m.sequence, json=want)
        w.close()
        if any(p.lost_data for p in problems):  # keep the original: it holds what could not be read
            raise ValueError(f"{path}: {problems[0]}")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return w.messages, w.json_messages, w.view_messages


@dataclass
class CopiesAdded:
    """What add_copies_to_series did to one file: counts, or the error that left it raw."""

    path: Path
    messages: int = 0
    json: int = 0
    views: int = 0
    seconds: float = 0.0
    error: str = ""  # "" = done; else why the file keeps its raw recording


def add_copies_to_series(files: Iterable[str | Path], *, json: bool, views: bool, policy: CopyPolicy | None = None,
                         compression: str = "zstd", chunk_kb: float = 1024) -> Iterator[CopiesAdded]:
    """add_copies on each file of a series, in order, with one copy policy across them (as live). A file
    that cannot take them (unreadable, damaged) keeps its raw recording and the rest go on."""
    policy = policy or CopyPolicy()
    for path in files:
        t0 = time.monotonic()
        try:
            n, n_json, n_views = add_copies(path, json=json, views=views, policy=policy,
                                            compression=compression, chunk_kb=chunk_kb)
        except (OSError, ValueError) as exc:  # LogWriteError is an OSError
            yield CopiesAdded(Path(path), seconds=time.monotonic() - t0, error=str(exc))
            continue
        yield CopiesAdded(Path(path), n, n_json, n_views, time.monotonic() - t0)
