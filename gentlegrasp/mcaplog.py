"""MCAP logs of LCM traffic: what the logger writes and what replay, analysis and tests read.

Layout of a gentlegrasp MCAP file (docs/logging.md has the full description):
- one MCAP channel per (LCM channel, fingerprint): topic = LCM channel name, message encoding "lcm",
  payload = the LCM bytes exactly as received; schema name = full LCM type name
  (gentlegrasp_msgs.hand_state_t), schema encoding "lcm", schema data = the .lcm source of the struct
  and of every struct it uses; channel metadata carries the fingerprint (hex) and the schema's origin.
  A message whose fingerprint is unknown is kept raw under a schema named "unknown".
- optional decoded JSON copies, topic "<CHANNEL>/json", message encoding "json", schema encoding
  "jsonschema" (generated from the LCM type), so that Foxglove and `mcap cat --json` show the data.
- log_time = receive time (ns), publish_time = the message's own utime (ns) where it has one.
- a metadata record "gentlegrasp.log" at the start of each file (why it was opened, previous file),
  and a "LOG_GAP" metadata record when recording resumed after an interruption (logger restart or
  write error), naming the previous file and when its last message was logged.

Everything here works on files only (no bus), so logs can be analysed and replayed offline. The
reader tolerates unfinished (killed), truncated and corrupt files: it reports each problem and yields
every message that is intact.
"""

from __future__ import annotations

import base64
import errno
import heapq
import json
import logging
import math
import os
import re
import struct
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.records import Channel as McapChannel
from mcap.records import Message as McapMessage
from mcap.records import Metadata, Schema
from mcap.writer import CompressionType, Writer

from .bus import decode as lcm_decode
from .channels import TYPES_BY_FINGERPRINT, TYPES_BY_NAME

log = logging.getLogger("gentlegrasp.mcaplog")

LCM_ENCODING = "lcm"  # message encoding of raw LCM channels and schema encoding of .lcm source text
JSON_ENCODING = "json"
JSONSCHEMA_ENCODING = "jsonschema"
JSON_SUFFIX = "/json"  # topic of the decoded copy of channel X is X + JSON_SUFFIX
UNKNOWN_TYPE = "unknown"
META_LOG = "gentlegrasp.log"  # metadata at the start of every file
META_GAP = "LOG_GAP"  # metadata when recording resumed after an interruption
LIBRARY = "gentlegrasp logger"
MCAP_MAGIC = b"\x89MCAP0\r\n"

# =============================================================================================
# LCM schema text: extracted from lcmtypes/*.lcm, or rebuilt from the generated classes
# =============================================================================================

PRIMITIVES = frozenset(
    {"int8_t", "int16_t", "int32_t", "int64_t", "byte", "float", "double", "string", "boolean"}
)
_INT_TYPES = frozenset({"int8_t", "int16_t", "int32_t", "int64_t", "byte"})


@dataclass(frozen=True)
class LcmMember:
    name: str
    type: str  # primitive, or the full package.type name
    dims: tuple[int | str, ...] = ()  # int = fixed size, str = name of the length member


@dataclass(frozen=True)
class LcmStruct:
    package: str
    name: str
    members: tuple[LcmMember, ...]
    text: str  # the struct's source, with the comment lines just above it
    source: str = ""  # file it came from

    @property
    def full_name(self) -> str:
        return f"{self.package}.{self.name}" if self.package else self.name

    def dependencies(self) -> list[str]:
        out: list[str] = []
        for m in self.members:
            if m.type not in PRIMITIVES and m.type not in out:
                out.append(m.type)
        return out


_TOKEN = re.compile(
    r"(?P<ws>\s+)|(?P<lcomment>//[^\n]*)|(?P<bcomment>/\*.*?\*/)"
    r"|(?P<num>[-+]?(?:0[xX][0-9a-fA-F]+|\d+(?:\.\d*)?(?:[eE][-+]?\d+)?))"
    r"|(?P<id>[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*)|(?P<sym>[{}\[\];,=])",
    re.S,
)


class LcmParseError(ValueError):
    pass


def _tokens(text: str) -> list[tuple[str, str, int]]:
    out = []
    pos = 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if not m:
            line = text.count("\n", 0, pos) + 1
            raise LcmParseError(f"line {line}: unexpected {text[pos:pos + 20]!r}")
        kind = m.lastgroup or ""
        if kind not in ("ws", "lcomment", "bcomment"):
            out.append((kind, m.group(), m.start()))
        pos = m.end()
    return out


def _leading_comment_start(text: str, pos: int) -> int:
    """Start of the block of // comment lines directly above pos (pos itself if none)."""
    line_start = text.rfind("\n", 0, pos) + 1
    start = line_start
    while start > 0:
        prev_start = text.rfind("\n", 0, start - 1) + 1
        if text[prev_start:start].strip().startswith("//"):
            start = prev_start
        else:
            break
    return start


def parse_lcm(text: str, source: str = "") -> list[LcmStruct]:
    """The structs of one .lcm file, with member lists (to check them against the bindings) and the
    exact source text of each (the schema data)."""
    toks = _tokens(text)
    i = 0
    package = ""
    structs: list[LcmStruct] = []

    def expect(value: str) -> None:
        nonlocal i
        if i >= len(toks) or toks[i][1] != value:
            got = toks[i][1] if i < len(toks) else "end of file"
            raise LcmParseError(f"{source}: expected {value!r}, got {got!r}")
        i += 1

    def full(t: str) -> str:
        if t in PRIMITIVES or "." in t or not package:
            return t
        return f"{package}.{t}"

    while i < len(toks):
        kind, val, pos = toks[i]
        if val == "package":
            package = toks[i + 1][1]
            i += 2
            expect(";")
        elif val == "struct":
            name = toks[i + 1][1]
            start = _leading_comment_start(text, pos)
            i += 2
            expect("{")
            members: list[LcmMember] = []
            while toks[i][1] != "}":
                if toks[i][1] == "const":
                    while toks[i][1] != ";":
                        i += 1
                    i += 1
                    continue
                mtype = full(toks[i][1])
                i += 1
                while True:
                    mname = toks[i][1]
                    i += 1
                    dims: list[int | str] = []
                    while toks[i][1] == "[":
                        d = toks[i + 1][1]
                        dims.append(int(d, 0) if toks[i + 1][0] == "num" else d)
                        i += 2
                        expect("]")
                    members.append(LcmMember(mname, mtype, tuple(dims)))
                    if toks[i][1] == ",":
                        i += 1
                        continue
                    expect(";")
                    break
            end = toks[i][2] + 1
            i += 1
            structs.append(LcmStruct(package, name, tuple(members), text[start:end].strip("\n"), source))
        else:
            raise LcmParseError(f"{source}: unexpected {val!r} (only package and struct are supported)")
    return structs


def class_members(cls: type) -> tuple[LcmMember, ...]:
    """The members of a generated LCM class, from the __slots__/__typenames__/__dimensions__ lcm-gen emits."""
    out = []
    for name, tn, dims in zip(cls.__slots__, cls.__typenames__, cls.__dimensions__, strict=True):
        out.append(LcmMember(name, tn, tuple(dims or ())))
    return tuple(out)


def _class_constants(cls: type) -> list[tuple[str, Any]]:
    skip = set(cls.__slots__)
    return [
        (k, v) for k, v in vars(cls).items()
        if k.isupper() and not k.startswith("_") and k not in skip and isinstance(v, int | float)
    ]


def reconstruct_struct(cls: type) -> str:
    """.lcm source for a generated class, rebuilt from the bindings (same fingerprint; comments and the
    declared types of constants are lost, constants get the smallest integer type that holds them)."""
    lines = []
    doc = (cls.__doc__ or "").strip()
    for d in doc.splitlines():
        lines.append(f"// {d.strip()}".rstrip())
    lines += [f"struct {cls.__name__}", "{"]
    for k, v in _class_constants(cls):
        if isinstance(v, float):
            ctype = "double"
        else:
            ctype = next(
                (t for t, b in (("int8_t", 7), ("int16_t", 15), ("int32_t", 31)) if -(2**b) <= v < 2**b),
                "int64_t",
            )
        lines.append(f"    const {ctype} {k} = {v!r};")
    pkg = cls.__module__.split(".")[0]
    for m in class_members(cls):
        t = m.type[len(pkg) + 1:] if m.type.startswith(pkg + ".") else m.type
        dims = "".join(f"[{d}]" for d in m.dims)
        lines.append(f"    {t} {m.name}{dims};")
    lines.append("}")
    return "\n".join(lines)


@dataclass(frozen=True)
class SchemaText:
    type_name: str
    text: str  # schema data: package line, the struct, then every struct it uses
    origin: str  # "lcmtypes/core.lcm", or "reconstructed from gentlegrasp_msgs (...)"


def default_lcmtypes_dir() -> Path:
    """lcmtypes/ of the repository this package is installed from (editable install), or
    $GENTLEGRASP_LCMTYPES."""
    env = os.environ.get("GENTLEGRASP_LCMTYPES")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "lcmtypes"


def load_lcm_structs(lcm_dir: Path | None = None) -> dict[str, LcmStruct]:
    """Every struct in lcm_dir/*.lcm by full name ({} if the directory is missing)."""
    lcm_dir = default_lcmtypes_dir() if lcm_dir is None else Path(lcm_dir)
    out: dict[str, LcmStruct] = {}
    for p in sorted(lcm_dir.glob("*.lcm")) if lcm_dir.is_dir() else []:
        try:
            rel = f"{p.parent.name}/{p.name}"
            for s in parse_lcm(p.read_text(encoding="utf-8"), rel):
                out[s.full_name] = s
        except (OSError, UnicodeDecodeError, LcmParseError, IndexError) as exc:
            log.warning("cannot read LCM types from %s: %s", p, exc)
    return out


def build_schemas(
    lcm_dir: Path | None = None, types: dict[str, type] | None = None
) -> dict[str, SchemaText]:
    """Schema text for every generated type. Uses the .lcm source when it matches the bindings
    member for member, else rebuilds the text from the bindings (and says so in the origin)."""
    types = TYPES_BY_NAME if types is None else types
    structs = load_lcm_structs(lcm_dir)
    blocks: dict[str, tuple[str, str]] = {}  # full name -> (struct text, origin)
    fallback: list[str] = []
    for name, cls in types.items():
        s = structs.get(name)
        if s is not None and s.members == class_members(cls):
            blocks[name] = (s.text, s.source)
        else:
            why = "no .lcm source found" if s is None else f"{s.source} differs from the bindings"
            blocks[name] = (reconstruct_struct(cls), f"reconstructed from gentlegrasp_msgs ({why})")
            fallback.append(name)
    if fallback:
        log.warning(
            "schema text for %d LCM type(s) rebuilt from the generated bindings (%s): %s",
            len(fallback), blocks[fallback[0]][1], ", ".join(sorted(fallback)[:4]),
        )
    out = {}
    for name in types:
        order = _dependency_order(name, types)
        pkg = ""
        parts = []
        for dep in order:
            dep_pkg = dep.rpartition(".")[0]
            if dep_pkg != pkg:
                parts.append(f"package {dep_pkg};")
                pkg = dep_pkg
            parts.append(blocks[dep][0] if dep in blocks else reconstruct_struct(types[dep]))
        out[name] = SchemaText(name, "\n\n".join(parts) + "\n", blocks[name][1])
    return out


def _dependency_order(name: str, types: dict[str, type]) -> list[str]:
    order: list[str] = []

    def visit(n: str) -> None:
        if n in order or n not in types:
            return
        order.append(n)
        for m in class_members(types[n]):
            if m.type not in PRIMITIVES:
                visit(m.type)

    visit(name)
    return order


_SCHEMAS: dict[str, SchemaText] | None = None


def schemas() -> dict[str, SchemaText]:
    """Schema text of every type, built once per process."""
    global _SCHEMAS
    if _SCHEMAS is None:
        _SCHEMAS = build_schemas()
    return _SCHEMAS


def type_name(cls: type) -> str:
    return f"{cls.__module__.split('.')[0]}.{cls.__name__}"


# =============================================================================================
# LCM -> JSON, and a JSON schema generated from the LCM type
# =============================================================================================

_JSON_PRIMITIVE = {
    "int8_t": {"type": "integer", "minimum": -128, "maximum": 127},
    "int16_t": {"type": "integer", "minimum": -32768, "maximum": 32767},
    "int32_t": {"type": "integer", "minimum": -(2**31), "maximum": 2**31 - 1},
    "int64_t": {"type": "integer"},
    "byte": {"type": "integer", "minimum": 0, "maximum": 255},
    "float": {"type": "number", "description": "NaN and infinities are written as null"},
    "double": {"type": "number", "description": "NaN and infinities are written as null"},
    "string": {"type": "string"},
    "boolean": {"type": "boolean"},
}


def json_schema(cls: type) -> dict[str, Any]:
    """A JSON Schema (2020-12) of the JSON that to_jsonable(msg) produces for this LCM type. Byte
    arrays are base64 strings (contentEncoding base64, as Foxglove expects); nested types in $defs."""
    defs: dict[str, Any] = {}

    def obj(c: type) -> dict[str, Any]:
        props = {m.name: member(m) for m in class_members(c)}
        return {"type": "object", "title": type_name(c), "properties": props, "required": list(props)}

    def member(m: LcmMember) -> dict[str, Any]:
        dims = list(m.dims)
        if m.type == "byte" and dims:
            inner: dict[str, Any] = {"type": "string", "contentEncoding": "base64"}
            dims = dims[:-1]
        elif m.type in PRIMITIVES:
            inner = dict(_JSON_PRIMITIVE[m.type])
        else:
            if m.type not in defs:
                defs[m.type] = {}  # placeholder against recursion
                defs[m.type] = obj(TYPES_BY_NAME[m.type])
            inner = {"$ref": f"#/$defs/{m.type}"}
        for d in reversed(dims):
            inner = {"type": "array", "items": inner}
            if isinstance(d, int):
                inner["minItems"] = inner["maxItems"] = d
        return inner

    schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", **obj(cls)}
    if defs:
        schema["$defs"] = defs
    return schema


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _b64(v: bytes) -> str:
    return base64.b64encode(bytes(v)).decode("ascii")


_CONVERTERS: dict[type, Callable[[Any], dict[str, Any]]] = {}


def _value_converter(tname: str, ndims: int) -> Callable[[Any], Any]:
    if tname == "byte" and ndims >= 1:
        f: Callable[[Any], Any] = _b64
        ndims -= 1
    elif tname in ("double", "float"):
        f = _finite
    elif tname == "boolean":
        f = bool
    elif tname in _INT_TYPES or tname == "string":
        f = None  # type: ignore[assignment]
    else:
        f = _converter(TYPES_BY_NAME[tname])
    for _ in range(ndims):
        f = _list_of(f)
    return f


def _list_of(f: Callable[[Any], Any] | None) -> Callable[[Any], Any]:
    if f is None:
        return list
    return lambda seq: [f(x) for x in seq]


def _converter(cls: type) -> Callable[[Any], dict[str, Any]]:
    conv = _CONVERTERS.get(cls)
    if conv is None:
        fields = [(m.name, _value_converter(m.type, len(m.dims))) for m in class_members(cls)]

        def conv(msg: Any) -> dict[str, Any]:
            out = {}
            for name, f in fields:
                v = getattr(msg, name)
                out[name] = v if f is None else f(v)
            return out

        _CONVERTERS[cls] = conv
    return conv


def to_jsonable(msg: Any) -> dict[str, Any]:
    """A decoded LCM message as plain JSON data (see json_schema for the mapping)."""
    return _converter(type(msg))(msg)


def to_json(msg: Any) -> bytes:
    return json.dumps(to_jsonable(msg), separators=(",", ":"), allow_nan=False).encode()


# =============================================================================================
# Writing
# =============================================================================================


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
        sequence: int = 0, json: bool | None = None,
    ) -> None:
        """Record one LCM message (and its JSON copy if enabled and json is not False)."""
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
            if (self.json if json is None else json) and info.cls is not None:
                try:
                    payload = to_json(lcm_decode(info.cls, data))
                except (ValueError, TypeError):
                    self.json_errors += 1  # undecodable: the raw copy is what counts
                else:
                    jid = info.json_id or self._json_channel(channel, info)
                    w.add_message(jid, log_time_ns, payload, publish_time_ns, sequence & 0xFFFFFFFF)
                    self.json_messages += 1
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


# =============================================================================================
# Reading
# =============================================================================================


@dataclass(slots=True)
class LogMessage:
    channel: str  # LCM channel (for a JSON copy: its topic, e.g. HAND_STATE/json)
    log_time_ns: int  # receive time
    publish_time_ns: int  # the sender's utime where the message has one, else log_time
    data: bytes  # the LCM bytes exactly as received (JSON text for a JSON copy)
    msg: Any | None  # decoded message (None if decode=False, unknown type or undecodable)
    type_name: str = ""  # gentlegrasp_msgs.x_t or "unknown"
    encoding: str = LCM_ENCODING
    sequence: int = 0


@dataclass(frozen=True)
class LogProblem:
    """Something wrong with a log file. kind: unfinished (no summary: the writer was killed; all
    data is there), truncated (the file ends inside a record), corrupt (damaged bytes skipped),
    unreadable (cannot open / not MCAP at all)."""

    path: str
    kind: str
    offset: int
    detail: str

    @property
    def lost_data(self) -> bool:
        return self.kind in ("truncated", "corrupt", "unreadable")

    def __str__(self) -> str:
        return f"{self.path}: {self.kind} at byte {self.offset}: {self.detail}"


@dataclass(frozen=True)
class LogGap:
    """A LOG_GAP note: recording stopped after previous_file's last message and resumed in file."""

    file: str
    previous_file: str
    reason: str
    previous_end_ns: int | None
    resumed_ns: int
    previous_complete: bool

    @property
    def duration_s(self) -> float | None:
        if self.previous_end_ns is None:
            return None
        return (self.resumed_ns - self.previous_end_ns) * 1e-9


_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_METADATA = 0x0C
_KNOWN_OPS = frozenset(range(1, 0x10))
_FOOTER_LEN = 9 + 20  # opcode + length + (summary_start, summary_offset_start, crc)


class _Damaged(Exception):
    pass


def _decompress(compression: str, data: bytes, size: int, partial: bool = False) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        if partial:
            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        if partial:
            d = lz4.frame.LZ4FrameDecompressor()
            return d.decompress(data)
        return lz4.frame.decompress(data)
    raise _Damaged(f"unsupported chunk compression {compression!r}")


def _parse_chunk_header(body: bytes) -> tuple[int, int, str, int, int]:
    """(uncompressed_size, crc, compression, data_offset, data_length) of a chunk record body."""
    if len(body) < 40:
        raise _Damaged("chunk header cut short")
    _start, _end, usize, crc, clen = struct.unpack_from("<QQQII", body, 0)
    if clen > 16 or 32 + clen + 8 > len(body):
        raise _Damaged("implausible chunk header")
    comp = body[32:32 + clen].decode("ascii", "replace")
    (dlen,) = struct.unpack_from("<Q", body, 32 + clen)
    return usize, crc, comp, 32 + clen + 8, dlen


def _inner_records(data: bytes, complete: bool) -> Iterator[tuple[int, bytes]]:
    """(opcode, body) of the records inside chunk data; stops quietly at a cut if not complete."""
    pos, n = 0, len(data)
    while pos < n:
        if pos + 9 > n:
            if complete:
                raise _Damaged("record header cut short inside chunk")
            return
        op, length = struct.unpack_from("<BQ", data, pos)
        if pos + 9 + length > n:
            if complete:
                raise _Damaged(f"record (opcode {op}) runs past the end of its chunk")
            return
        yield op, data[pos + 9:pos + 9 + length]
        pos += 9 + length


def _rec(cls: Any, body: bytes) -> Any:
    return cls.read(ReadDataStream(BytesIO(body)))


class _FileScan:
    """Walks one MCAP file record by record without seeking back; on damage it reports a problem and
    resynchronises on the next intact chunk."""

    def __init__(self, path: Path, report: Callable[[LogProblem], None]) -> None:
        self.path = path
        self.report = report
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, McapChannel] = {}
        self.metadata: list[Metadata] = []
        self.orphans = 0
        self.complete = False

    def problem(self, kind: str, offset: int, detail: str) -> None:
        self.report(LogProblem(str(self.path), kind, offset, detail))

    def _preload_summary(self, f: Any, size: int) -> None:
        """Channel and schema records from the summary of a finished file, so that messages whose
        channel record sits in a damaged chunk can still be read."""
        try:
            f.seek(size - 8 - _FOOTER_LEN)
            foot = f.read(_FOOTER_LEN + 8)
            if foot[-8:] != MCAP_MAGIC or foot[0] != _OP_FOOTER:
                return
            summary_start, _off, _crc = struct.unpack_from("<QQI", foot, 9)
            if not 8 < summary_start < size - 8 - _FOOTER_LEN:
                return
            f.seek(summary_start)
            blob = f.read(size - 8 - _FOOTER_LEN - summary_start)
            for op, body in _inner_records(blob, complete=False):
                if op == _OP_SCHEMA:
                    s = _rec(Schema, body)
                    self.schemas[s.id] = s
                elif op == _OP_CHANNEL:
                    c = _rec(McapChannel, body)
                    self.channels[c.id] = c
        except Exception:  # a damaged summary just means no preload
            pass
        finally:
            f.seek(0)

    def _handle(self, op: int, body: bytes) -> Iterator[McapMessage]:
        if op == _OP_MESSAGE:
            m = McapMessage.read(ReadDataStream(BytesIO(body)), len(body))
            if m.channel_id in self.channels:
                yield m
            else:
                self.orphans += 1
        elif op == _OP_SCHEMA:
            s = _rec(Schema, body)
            self.schemas[s.id] = s
        elif op == _OP_CHANNEL:
            c = _rec(McapChannel, body)
            self.channels[c.id] = c
        elif op == _OP_METADATA:
            self.metadata.append(_rec(Metadata, body))

    def _chunk(self, body: bytes, offset: int, complete: bool) -> list[McapMessage]:
        usize, crc, comp, doff, dlen = _parse_chunk_header(body)
        payload = body[doff:doff + dlen]
        if complete and len(payload) != dlen:
            raise _Damaged("chunk data length does not match its record")
        data = _decompress(comp, payload, usize, partial=not complete)
        if complete:
            if len(data) != usize:
                raise _Damaged(f"chunk decompressed to {len(data)} bytes, expected {usize}")
            if crc and zlib.crc32(data) != crc:
                raise _Damaged("chunk CRC mismatch")
        out: list[McapMessage] = []
        for op, rb in _inner_records(data, complete):
            out.extend(self._handle(op, rb))
        return out

    def _plausible_chunk(self, f: Any, pos: int, size: int) -> bool:
        f.seek(pos)
        head = f.read(9 + 40)
        if len(head) < 49 or head[0] != _OP_CHUNK:
            return False
        (length,) = struct.unpack_from("<Q", head, 1)
        if length < 40 or pos + 9 + length > size:
            return False
        try:
            usize, _crc, comp, doff, dlen = _parse_chunk_header(head[9:] + b"\0" * 32)
        except _Damaged:
            return False
        return comp in ("", "zstd", "lz4") and doff + dlen == length and usize < (1 << 32)

    def _resync(self, f: Any, start: int, size: int) -> int | None:
        window = 1 << 20
        pos = start
        while pos < size:
            f.seek(pos)
            buf = f.read(window + 64)
            if not buf:
                break
            i = buf.find(b"\x06")
            while i != -1 and i < window:
                if self._plausible_chunk(f, pos + i, size):
                    return pos + i
                i = buf.find(b"\x06", i + 1)
            pos += window
        return None

    def messages(self) -> Iterator[McapMessage]:
        try:
            f = open(self.path, "rb")  # noqa: SIM115 - closed in finally, generator
        except OSError as exc:
            self.problem("unreadable", 0, f"cannot open: {exc.strerror or exc}")
            return
        try:
            size = os.fstat(f.fileno()).st_size
            self._preload_summary(f, size)
            magic = f.read(8)
            pos = 8
            if magic != MCAP_MAGIC:
                if len(magic) < 8:
                    self.problem("unreadable", 0, "empty or too short to be an MCAP file")
                    return
                nxt = self._resync(f, 1, size)
                self.problem("corrupt" if nxt else "unreadable", 0,
                             "not an MCAP file (bad magic)" + (f"; data found from byte {nxt}" if nxt else ""))
                if nxt is None:
                    return
                pos = nxt
            f.seek(pos)
            while True:
                hdr = f.read(9)
                if not hdr:
                    self.problem("unfinished", pos, "no summary: the recording was not closed (killed or "
                                 "crashed); every record up to here is intact")
                    return
                if len(hdr) < 9:
                    self.problem("truncated", pos, f"file ends inside a record header ({len(hdr)} of 9 bytes)")
                    return
                op, length = struct.unpack("<BQ", hdr)
                # a record running past the end is a cut tail, unless intact data follows (a bad length)
                bad = op not in _KNOWN_OPS and op < 0x80
                nxt = None
                if pos + 9 + length > size and not bad:
                    nxt = self._resync(f, pos + 1, size)
                    bad = nxt is not None
                    f.seek(pos + 9)
                if bad:
                    nxt = nxt if nxt is not None else self._resync(f, pos + 1, size)
                    self.problem("corrupt", pos, f"bad record (opcode 0x{op:02x}, length {length}); "
                                 + (f"skipped {nxt - pos} bytes to the next intact chunk" if nxt
                                    else "nothing intact after it"))
                    if nxt is None:
                        return
                    pos = nxt
                    f.seek(pos)
                    continue
                body = f.read(length)
                if len(body) < length:
                    detail = f"file ends inside a record (opcode 0x{op:02x}, {len(body)} of {length} bytes)"
                    if op == _OP_CHUNK:
                        try:
                            got = self._chunk(body, pos, complete=False)
                        except Exception:
                            got = []
                        detail += f"; recovered {len(got)} message(s) from the cut chunk"
                        yield from got
                    self.problem("truncated", pos, detail)
                    return
                try:
                    if op == _OP_CHUNK:
                        msgs = self._chunk(body, pos, complete=True)
                    elif op == _OP_FOOTER:
                        self.complete = True
                        return
                    else:
                        msgs = list(self._handle(op, body))
                except Exception as exc:  # _Damaged, struct.error, zstd errors, UnicodeDecodeError
                    nxt = self._resync(f, pos + 1, size)
                    self.problem("corrupt", pos, f"damaged record (opcode 0x{op:02x}): {exc}; "
                                 + (f"skipped {nxt - pos} bytes to the next intact chunk" if nxt
                                    else "nothing intact after it"))
                    if nxt is None:
                        return
                    pos = nxt
                    f.seek(pos)
                    continue
                yield from msgs
                pos += 9 + length
        finally:
            f.close()
            if self.orphans:
                self.problem("corrupt", -1, f"{self.orphans} message(s) skipped: their channel record "
                             "was in a damaged part")


def _expand_paths(path_or_paths: str | Path | Iterable[str | Path]) -> list[Path]:
    if isinstance(path_or_paths, str | Path):
        items = [Path(path_or_paths)]
    else:
        items = [Path(p) for p in path_or_paths]
    out: list[Path] = []
    for p in items:
        out.extend(sorted(p.glob("*.mcap")) if p.is_dir() else [p])
    return out


def _warn(problem: LogProblem) -> None:
    (log.warning if problem.kind == "unfinished" else log.error)("%s", problem)


def _channel_matcher(channels: str | Iterable[str] | None) -> Callable[[str], bool]:
    if channels is None:
        return lambda _c: True
    if isinstance(channels, str):
        rx = re.compile(channels)
        return lambda c: rx.fullmatch(c) is not None
    names = frozenset(channels)
    return names.__contains__


class LogReader:
    """Messages of one or more MCAP files in log-time order, without a bus.

    Each file is read front to back (its own record order, which for the logger is receive order);
    several files are merged by log_time. Damage is reported to on_problem (default: the logging
    module) and collected in .problems; every intact message is still yielded. channels: None (all),
    a regex (full match on the LCM channel name), or a collection of exact names. JSON copies are
    skipped unless include_json."""

    def __init__(
        self,
        path_or_paths: str | Path | Iterable[str | Path],
        channels: str | Iterable[str] | None = None,
        decode: bool = True,
        include_json: bool = False,
        on_problem: Callable[[LogProblem], None] | None = _warn,
    ) -> None:
        self.paths = _expand_paths(path_or_paths)
        self.match = _channel_matcher(channels)
        self.decode = decode
        self.include_json = include_json
        self.on_problem = on_problem
        self.problems: list[LogProblem] = []
        self.metadata: list[tuple[str, str, dict[str, str]]] = []  # (file, name, data)

    def _report(self, p: LogProblem) -> None:
        self.problems.append(p)
        if self.on_problem:
            self.on_problem(p)

    def _file_messages(self, path: Path) -> Iterator[LogMessage]:
        scan = _FileScan(path, self._report)
        meta_seen = 0
        for m in scan.messages():
            while meta_seen < len(scan.metadata):
                md = scan.metadata[meta_seen]
                self.metadata.append((str(path), md.name, dict(md.metadata)))
                meta_seen += 1
            ch = scan.channels[m.channel_id]
            if ch.message_encoding != LCM_ENCODING and not self.include_json:
                continue
            if not self.match(ch.topic):
                continue
            msg = None
            tname = ch.metadata.get("lcm_type", "")
            if ch.message_encoding == LCM_ENCODING:
                cls = TYPES_BY_FINGERPRINT.get(bytes(m.data[:8]))
                tname = type_name(cls) if cls else UNKNOWN_TYPE
                if self.decode and cls is not None:
                    try:
                        msg = lcm_decode(cls, m.data)
                    except ValueError:
                        msg = None
            elif self.decode and ch.message_encoding == JSON_ENCODING:
                try:
                    msg = json.loads(m.data)
                except ValueError:
                    msg = None
            yield LogMessage(ch.topic, m.log_time, m.publish_time, bytes(m.data), msg, tname,
                             ch.message_encoding, m.sequence)
        for md in scan.metadata[meta_seen:]:
            self.metadata.append((str(path), md.name, dict(md.metadata)))

    def __iter__(self) -> Iterator[LogMessage]:
        gens = [self._file_messages(p) for p in self.paths]
        if len(gens) == 1:
            return gens[0]
        return heapq.merge(*gens, key=lambda m: m.log_time_ns)

    @property
    def damaged(self) -> bool:
        return any(p.lost_data for p in self.problems)


def iter_messages(
    path_or_paths: str | Path | Iterable[str | Path],
    channels: str | Iterable[str] | None = None,
    decode: bool = True,
    include_json: bool = False,
    on_problem: Callable[[LogProblem], None] | None = _warn,
) -> Iterator[LogMessage]:
    """LogMessages of one or more MCAP files in time order (see LogReader)."""
    return iter(LogReader(path_or_paths, channels, decode, include_json, on_problem))


def read_metadata(path: str | Path) -> list[tuple[str, dict[str, str]]]:
    """Every top-level metadata record of a file, walking record headers only (chunks are skipped,
    not decompressed). Stops quietly at damage: the logger writes its notes at the start."""
    out: list[tuple[str, dict[str, str]]] = []
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if f.read(8) != MCAP_MAGIC:
                return out
            pos = 8
            while pos + 9 <= size:
                f.seek(pos)
                op, length = struct.unpack("<BQ", f.read(9))
                if op == _OP_FOOTER or pos + 9 + length > size or (op not in _KNOWN_OPS and op < 0x80):
                    break
                if op == _OP_METADATA:
                    try:
                        md = _rec(Metadata, f.read(length))
                    except Exception:
                        break
                    out.append((md.name, dict(md.metadata)))
                pos += 9 + length
    except OSError:
        pass
    return out


def log_gaps(path_or_paths: str | Path | Iterable[str | Path]) -> list[LogGap]:
    """The LOG_GAP notes of a series: where recording was interrupted and resumed."""
    out = []
    for p in _expand_paths(path_or_paths):
        for name, d in read_metadata(p):
            if name == META_GAP:
                out.append(LogGap(
                    file=p.name, previous_file=d.get("previous_file", ""), reason=d.get("reason", ""),
                    previous_end_ns=int(d["previous_end_ns"]) if d.get("previous_end_ns") else None,
                    resumed_ns=int(d.get("resumed_ns", "0")),
                    previous_complete=d.get("previous_complete") == "true",
                ))
    return out


def file_end_time(path: str | Path) -> tuple[int | None, bool]:
    """(log time of the file's last message or None, whether it was finished cleanly). Reads only
    the footer/statistics of a finished file, else the chunk headers (no decompression)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            from mcap.reader import make_reader

            try:
                summary = make_reader(f).get_summary()
                if summary is not None and summary.statistics is not None:
                    st = summary.statistics
                    return (st.message_end_time if st.message_count else None), True
            except Exception:
                pass
            end: int | None = None
            f.seek(8)
            pos = 8
            while pos + 9 <= size:
                f.seek(pos)
                hdr = f.read(9 + 16)
                if len(hdr) < 9:
                    break
                op, length = struct.unpack_from("<BQ", hdr)
                if op == _OP_CHUNK and len(hdr) == 25 and pos + 9 + length <= size:
                    _s, e = struct.unpack_from("<QQ", hdr, 9)
                    end = e if end is None else max(end, e)
                elif op == _OP_MESSAGE and len(hdr) >= 9 + 14 and pos + 9 + length <= size:
                    (lt,) = struct.unpack_from("<Q", hdr, 9 + 6)
                    end = lt if end is None else max(end, lt)
                if op == _OP_FOOTER or op not in _KNOWN_OPS or pos + 9 + length > size:
                    break
                pos += 9 + length
            return end, False
    except OSError:
        return None, False


# =============================================================================================
# lcm-logger event logs (.lcm)
# =============================================================================================

LCM_SYNC = 0xEDA1DA01
_LCM_HEADER = struct.Struct(">IqqII")  # sync, event number, utime, channel length, data length


@dataclass(frozen=True, slots=True)
class LcmEvent:
    eventnum: int
    utime: int
    channel: str
    data: bytes


def iter_lcm_log(
    path: str | Path, on_problem: Callable[[LogProblem], None] | None = _warn
) -> Iterator[LcmEvent]:
    """Events of an lcm-logger file in file order. A cut last event is reported (truncated); bad
    bytes are reported (corrupt) and skipped up to the next sync word."""
    path = Path(path)

    def report(kind: str, off: int, detail: str) -> None:
        if on_problem:
            on_problem(LogProblem(str(path), kind, off, detail))

    import mmap

    with open(path, "rb") as f:
        n = os.fstat(f.fileno()).st_size
        if n == 0:
            return
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            pos = 0
            sync = struct.pack(">I", LCM_SYNC)
            hs = _LCM_HEADER.size
            while pos < n:
                if n - pos < hs:
                    report("truncated", pos, f"file ends inside an event header ({n - pos} bytes)")
                    return
                s, num, utime, clen, dlen = _LCM_HEADER.unpack_from(data, pos)
                if s != LCM_SYNC or clen > 4096:
                    nxt = data.find(sync, pos + 1)
                    report("corrupt", pos, "bad event header; "
                           + (f"skipped {nxt - pos} bytes" if nxt != -1 else "no event after it"))
                    if nxt == -1:
                        return
                    pos = nxt
                    continue
                end = pos + hs + clen + dlen
                if end > n:
                    report("truncated", pos, f"file ends inside event {num}")
                    return
                ch = data[pos + hs:pos + hs + clen].decode("utf-8", "replace")
                yield LcmEvent(num, utime, ch, data[pos + hs + clen:end])
                pos = end


class LcmLogWriter:
    """Writes an lcm-logger compatible event log (never overwrites unless asked)."""

    def __init__(self, path: str | Path, overwrite: bool = False) -> None:
        self.f = open(path, "wb" if overwrite else "xb")  # noqa: SIM115
        self.count = 0

    def write(self, utime: int, channel: str, data: bytes, eventnum: int | None = None) -> None:
        ch = channel.encode("utf-8")
        num = self.count if eventnum is None else eventnum
        self.f.write(_LCM_HEADER.pack(LCM_SYNC, num, utime, len(ch), len(data)))
        self.f.write(ch)
        self.f.write(data)
        self.count += 1

    def close(self) -> None:
        self.f.close()

    def __enter__(self) -> LcmLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = [
    "JSON_SUFFIX", "LCM_ENCODING", "META_GAP", "META_LOG", "LcmEvent", "LcmLogWriter", "LogGap",
    "LogMessage", "LogProblem", "LogReader", "LogWriteError", "LogWriter", "SchemaText", "build_schemas",
    "embedded_utime", "file_end_time", "iter_lcm_log", "iter_messages", "json_schema", "log_gaps",
    "next_series_path", "parse_lcm", "read_metadata", "reconstruct_struct", "schemas", "series_paths",
    "to_json", "to_jsonable",
]
