"""The MCAP writer: raw LCM channels (+ JSON copies), chunks handed to the OS at every flush, rotation
into numbered files, LOG_GAP notes after an interruption, clear errors for every file failure."""

from __future__ import annotations

import errno
import json
import os
import re
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from gentlegrasp.comms.bus import decode as lcm_decode
from gentlegrasp.comms.channels import TYPES_BY_FINGERPRINT

from .jsonconv import json_schema, to_json
from .layout import (
    JSON_ENCODING,
    JSON_SUFFIX,
    JSONSCHEMA_ENCODING,
    LCM_ENCODING,
    LIBRARY,
    META_GAP,
    META_LOG,
    UNKNOWN_TYPE,
)
from .reader import file_end_time
from .schema import reconstruct_struct, schemas, type_name


def fingerprint_hex(data: bytes) -> str:
    return bytes(data[:8]).hex()


def _has_leading_utime(cls: type) -> bool:
    return bool(cls.__slots__) and cls.__slots__[0] == "utime" and cls.__typenames__[0] == "int64_t"


def embedded_utime(data: bytes, cls: type | None) -> int | None:
    """The message's own utime (first member, int64) read straight from the bytes, or None."""
    if cls is None or len(data) < 16 or not _has_leading_utime(cls):
        return None
    (u,) = struct.unpack_from(">q", data, 8)
    return u if u > 0 else None


class LogWriteError(OSError):
    """Writing the log failed (unwritable path, full disk, I/O error); the message names the file."""


def _describe_oserror(exc: OSError) -> str:
    hints = {
        errno.ENOSPC: "disk full",
        errno.EDQUOT: "disk quota exceeded",
        errno.EFBIG: "file size limit reached",
        errno.EACCES: "permission denied",
        errno.EPERM: "not permitted",
        errno.EROFS: "read-only file system",
        errno.ENOTDIR: "a parent of the path is not a directory",
        errno.ENOENT: "no such directory",
        errno.EIO: "I/O error",
    }
    return hints.get(exc.errno or 0, exc.strerror or str(exc))


class _RawFile:
    """The file mcap.Writer writes to: every write goes straight to the OS (so a SIGKILL loses nothing
    handed over), counts bytes for size rotation; never overwrites an existing file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
        self.pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        mv = memoryview(data)
        while mv:
            n = os.write(self.fd, mv)
            self.pos += n
            mv = mv[n:]
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        os.fsync(self.fd)

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


_NUMBERED = "{stem}.{n:03d}{suffix}"


def series_paths(base: str | Path) -> list[Path]:
    """The files of one recording series, in order: base, then base-stem.NNN.suffix by number."""
    base = Path(base)
    pat = re.compile(re.escape(base.stem) + r"\.(\d+)" + re.escape(base.suffix) + "$")
    numbered = []
    if base.parent.is_dir():
        for p in base.parent.iterdir():
            m = pat.match(p.name)
            if m:
                numbered.append((int(m.group(1)), p))
    return ([base] if base.exists() else []) + [p for _, p in sorted(numbered)]


def next_series_path(base: str | Path) -> Path:
    """base if it is free, else the next unused number (never reuses a name, never clobbers)."""
    base = Path(base)
    existing = series_paths(base)
    if not existing:
        return base
    pat = re.compile(re.escape(base.stem) + r"\.(\d+)" + re.escape(base.suffix) + "$")
    nums = [int(m.group(1)) for p in existing if (m := pat.match(p.name))]
    return base.parent / _NUMBERED.format(stem=base.stem, n=max(nums, default=0) + 1, suffix=base.suffix)


@dataclass
class _ChannelInfo:
    mcap_id: int
    json_id: int = 0  # 0 = not registered yet
    cls: type | None = None


class LogWriter:
    """One MCAP recording series: raw LCM channels (+ JSON copies), small chunks handed to the OS at
    every flush, rotation by size or duration into numbered files (each a complete MCAP), and a
    LOG_GAP note when it starts after an earlier file of the series (restart, error recovery).

    Not thread-safe: one writer thread owns it. Raises LogWriteError on any file error; what was
    written before stays readable."""

    def __init__(
        self,
        path: str | Path,
        *,
        json: bool = False,
        views: bool = False,
        chunk_kb: float = 1024,
        compression: str = "zstd",
        rotate_mb: float | None = None,
        rotate_s: float | None = None,
        fsync: bool = False,
        info: dict[str, str] | None = None,
        exact_path: bool = False,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        """exact_path: write the first file exactly at path (LogWriteError if it exists) instead of
        continuing the series after existing files; for conversions."""
        self.base = Path(path)
        self._exact = exact_path
        if self.base.is_dir():
            self.base = self.base / time.strftime("gentlegrasp-%Y%m%d-%H%M%S.mcap")
        self.json = json
        self.views = None  # Foxglove views (gentlegrasp.viz), derived while recording
        if views:
            from gentlegrasp.viz import views as viz  # only a writer with views needs the geometry behind them

            self.views = viz.Views()
        self.chunk_size = max(1024, int(chunk_kb * 1024))
        try:
            self.compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                                "none": CompressionType.NONE}[compression]
        except KeyError:
            raise ValueError(f"compression must be zstd, lz4 or none, not {compression!r}") from None
        self.rotate_bytes = int(rotate_mb * 1e6) if rotate_mb else None
        self.rotate_ns = int(rotate_s * 1e9) if rotate_s else None
        self.fsync = fsync
        self.info = dict(info or {})
        self.clock_ns = clock_ns
        self.files: list[Path] = []
        self.messages = 0  # raw LCM messages written (all files)
        self.json_messages = 0
        self.json_errors = 0
        self.view_messages = 0
        self.view_errors = 0  # messages the views could not take (the raw message is written regardless)
        self.bytes_closed = 0  # bytes of files already closed
        self.broken: LogWriteError | None = None
        self._file: _RawFile | None = None
        self._w: Writer | None = None
        self._open("start")

    # -- files ----------------------------------------------------------------------------------
    @property
    def path(self) -> Path:
        return self.files[-1]

    @property
    def bytes_written(self) -> int:
        return self.bytes_closed + (self._file.pos if self._file else 0)

    def _fail(self, exc: OSError, what: str) -> LogWriteError:
        path = self._file.path if self._file else self.base
        err = LogWriteError(exc.errno, f"cannot {what} {path}: {_describe_oserror(exc)} ({exc.strerror or exc})")
        err.filename = str(path)
        self.broken = err
        return err

    def _open(self, reason: str) -> None:
        if self._exact and not self.files:
            prev, path = None, self.base
        else:
            previous = series_paths(self.base)
            prev = previous[-1] if previous else None
            path = next_series_path(self.base)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file = _RawFile(path)
        except OSError as exc:
            self._file = None
            err = LogWriteError(exc.errno, f"cannot create log file {path}: {_describe_oserror(exc)} ({exc.strerror})")
            err.filename = str(path)
            self.broken = err
            raise err from exc
        self.files.append(path)
        self.broken = None
        self._channels: dict[tuple[str, bytes], _ChannelInfo] = {}
        self._schema_ids: dict[str, int] = {}
        self._json_schema_ids: dict[str, int] = {}
        self._view_ids: dict[str, int] = {}  # view topic -> MCAP channel id
        self._view_seq: dict[str, int] = {}
        self._first_log_time: int | None = None
        self._chunk_pending = False
        now = self.clock_ns()
        try:
            self._w = Writer(self._file, chunk_size=self.chunk_size, compression=self.compression)
            self._w.start(profile="", library=LIBRARY)
            meta = {
                "reason": reason,
                "file_index": str(len(self.files) - 1),
                "series": self.base.name,
                "previous_file": prev.name if prev else "",
                "start_time_ns": str(now),
                "json": "true" if self.json else "false",
                "json_topic_suffix": JSON_SUFFIX,
                **({"foxglove_views": "true"} if self.views is not None else {}),
                **self.info,
            }
            self._w.add_metadata(META_LOG, meta)
            if prev is not None and reason != "rotate":
                end_ns, complete = file_end_time(prev)
                self._w.add_metadata(META_GAP, {
                    "reason": "restart" if reason == "start" else reason,
                    "previous_file": prev.name,
                    "previous_complete": "true" if complete else "false",
                    "previous_end_ns": "" if end_ns is None else str(end_ns),
                    "resumed_ns": str(now),
                })
        except OSError as exc:
            raise self._fail(exc, "write") from exc

    def _close_file(self, finish: bool) -> None:
        if self._file is None:
            return
        try:
            if finish and self._w is not None and self.broken is None:
                self._w.finish()
                if self.fsync:
                    self._file.fsync()
        except OSError as exc:
            raise self._fail(exc, "finish") from exc
        finally:
            self.bytes_closed += self._file.pos
            self._file.close()
            self._file = None
            self._w = None

    def rotate(self, reason: str = "rotate") -> Path:
        """Finish the current file and continue in the next numbered one."""
        self._close_file(finish=True)
        self._open(reason)
        return self.path

    def recover(self) -> Path:
        """After a LogWriteError: abandon the broken file (what it holds stays readable) and try a new
        one, marked with a LOG_GAP note. Raises LogWriteError if that fails too."""
        try:
            self._close_file(finish=False)
        except OSError:
            pass
        self._open("after-error")
        return self.path

    # -- messages -------------------------------------------------------------------------------
    def _register(self, channel: str, data: bytes) -> _ChannelInfo:
        w = self._w
        assert w is not None
        fp = bytes(data[:8])
        cls = TYPES_BY_FINGERPRINT.get(fp)
        if cls is not None:
            tname = type_name(cls)
            sch = schemas().get(tname)
            key = tname
            if key not in self._schema_ids:
                text = sch.text if sch else reconstruct_struct(cls)
                self._schema_ids[key] = w.register_schema(tname, LCM_ENCODING, text.encode())
            meta = {"lcm_type": tname, "fingerprint": fp.hex(), "schema_origin": sch.origin if sch else ""}
        else:
            key = f"{UNKNOWN_TYPE}:{fp.hex()}"
            if key not in self._schema_ids:
                text = f"// unknown LCM type: fingerprint {fp.hex() or '(message shorter than 8 bytes)'}\n"
                self._schema_ids[key] = w.register_schema(UNKNOWN_TYPE, LCM_ENCODING, text.encode())
            meta = {"lcm_type": UNKNOWN_TYPE, "fingerprint": fp.hex()}
        cid = w.register_channel(channel, LCM_ENCODING, self._schema_ids[key], meta)
        info = _ChannelInfo(cid, cls=cls)
        self._channels[(channel, fp)] = info
        return info

    def _json_channel(self, channel: str, info: _ChannelInfo) -> int:
        w = self._w
        assert w is not None and info.cls is not None
        tname = type_name(info.cls)
        sid = self._json_schema_ids.get(tname)
        if sid is None:
            text = json.dumps(json_schema(info.cls), separators=(",", ":")).encode()
            sid = self._json_schema_ids[tname] = w.register_schema(tname, JSONSCHEMA_ENCODING, text)
        info.json_id = w.register_channel(
            channel + JSON_SUFFIX, JSON_ENCODING, sid, {"lcm_channel": channel, "lcm_type": tname}
        )
        return info.json_id

    def write(
        self, channel: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None,
        sequence: int = 0, json: bool | None = None, views: bool = True,
    ) -> None:
        """Record one LCM message, its JSON copy if enabled and json is not False, and the Foxglove
        views it produces if enabled and views is True (the logger passes False when behind)."""
        if self.broken is not None:
            raise self.broken
        if self._first_log_time is None:
            self._first_log_time = log_time_ns
        elif self.rotate_ns and log_time_ns - self._first_log_time >= self.rotate_ns:
            self.rotate()
            self._first_log_time = log_time_ns
        if self.rotate_bytes and self._file is not None and self._file.pos >= self.rotate_bytes:
            self.rotate()
            self._first_log_time = log_time_ns
        try:
            info = self._channels.get((channel, bytes(data[:8])))
            if info is None:
                info = self._register(channel, data)
            if publish_time_ns is None:
                u = embedded_utime(data, info.cls)
                publish_time_ns = log_time_ns if u is None else u * 1000
            w = self._w
            assert w is not None
            w.add_message(info.mcap_id, log_time_ns, data, publish_time_ns, sequence & 0xFFFFFFFF)
            self.messages += 1
            self._chunk_pending = True
            msg = None
            if (self.json if json is None else json) and info.cls is not None:
                try:
                    msg = lcm_decode(info.cls, data)
                    payload = to_json(msg)
                except (ValueError, TypeError):
                    self.json_errors += 1  # undecodable: the raw copy is what counts
                else:
                    jid = info.json_id or self._json_channel(channel, info)
                    w.add_message(jid, log_time_ns, payload, publish_time_ns, sequence & 0xFFFFFFFF)
                    self.json_messages += 1
            if views and self.views is not None and info.cls is not None and self.views.wants(channel, publish_time_ns):
                self._write_views(channel, info.cls, data, msg, log_time_ns, publish_time_ns)
        except OSError as exc:
            raise self._fail(exc, "write to") from exc

    def _write_views(self, channel: str, cls: type, data: bytes, msg: object, log_time_ns: int,
                     publish_time_ns: int) -> None:
        """The Foxglove views one message produces, as JSON channels with jsonschema schemas."""
        assert self.views is not None and self._w is not None
        try:
            out = self.views.feed(channel, lcm_decode(cls, data) if msg is None else msg, publish_time_ns)
            payloads = [(topic, json.dumps(obj, separators=(",", ":"), allow_nan=False).encode())
                        for topic, obj in out]
        except Exception:  # a view's bug or an odd message must never cost the raw recording
            self.view_errors += 1
            return
        for topic, payload in payloads:
            cid = self._view_ids.get(topic)
            if cid is None:
                cid = self._view_channel(topic)
            seq = self._view_seq.get(topic, 0)
            self._view_seq[topic] = seq + 1
            self._w.add_message(cid, log_time_ns, payload, publish_time_ns, seq & 0xFFFFFFFF)
            self.view_messages += 1

    def _view_channel(self, topic: str) -> int:
        from gentlegrasp.viz import views as viz

        w = self._w
        assert w is not None
        name = viz.topics()[topic]
        sid = self._json_schema_ids.get(name)
        if sid is None:
            text = json.dumps(viz.SCHEMAS[name], separators=(",", ":")).encode()
            sid = self._json_schema_ids[name] = w.register_schema(name, JSONSCHEMA_ENCODING, text)
        cid = self._view_ids[topic] = w.register_channel(topic, JSON_ENCODING, sid, {"foxglove_view": "true"})
        return cid

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """One more metadata record in the open file (a conversion copies its source's)."""
        if self.broken is not None:
            raise self.broken
        assert self._w is not None
        try:
            self._w.add_metadata(name, data)
        except OSError as exc:
            raise self._fail(exc, "write to") from exc

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS (fsync too if asked): after this a
        SIGKILL loses nothing written so far."""
        if self.broken is not None:
            raise self.broken
        if self._w is None or not self._chunk_pending:
            return
        try:
            self._w.flush()
            if self.fsync and self._file is not None:
                self._file.fsync()
        except OSError as exc:
            raise self._fail(exc, "write to") from exc
        self._chunk_pending = False

    def close(self) -> None:
        """Finish the file cleanly (summary, indexes). Raises LogWriteError if that fails; the data
        already written stays readable."""
        self._close_file(finish=True)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
