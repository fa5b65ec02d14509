"""One-call LCM codecs for the fixed-size messages of the 1 kHz hand loop.

lcm-gen's Python encodes and decodes field by field (a struct call and an attribute per field), ~10-15 us
a message here; at three messages a millisecond across the controller and the driver that is several
per cent of a core. A message whose fields are all fixed-size primitives is one struct layout: its
8-byte fingerprint, then each field big-endian, arrays expanded. FixedCodec builds that layout from the
generated class's own field tables (__slots__, __typenames__, __dimensions__), so it cannot drift from
the .lcm definition, and produces exactly lcm-gen's bytes (tests/comms/test_fastcodec.py checks both ways).
"""

from __future__ import annotations

import struct
from typing import Any

_PRIMITIVES = {"int8_t": "b", "int16_t": "h", "int32_t": "i", "int64_t": "q", "float": "f", "double": "d",
               "byte": "B", "boolean": "b"}


class FixedCodec:
    """encode(msg) -> bytes and decode(bytes) -> msg for a generated LCM type of fixed-size fields."""

    def __init__(self, msg_type: type) -> None:
        self.type = msg_type
        self.__name__ = msg_type.__name__  # read as a message type by gentlegrasp.comms.bus.decode
        fmt = [">8s"]
        self._fields: list[tuple[str, int, bool]] = []  # (name, array length or 0, boolean)
        for name, tn, dims in zip(msg_type.__slots__, msg_type.__typenames__, msg_type.__dimensions__,
                                  strict=True):
            code = _PRIMITIVES.get(tn)
            if code is None or (dims is not None and (len(dims) != 1 or not isinstance(dims[0], int))):
                raise ValueError(f"{msg_type.__name__}.{name} ({tn}{dims or ''}) is not a fixed-size primitive")
            n = dims[0] if dims else 0
            fmt.append(f"{n}{code}" if n else code)
            self._fields.append((name, n, tn == "boolean"))
        self.struct = struct.Struct("".join(fmt))
        self.fingerprint = msg_type._get_packed_fingerprint()
        self.size = self.struct.size

    def pack(self, *values: Any) -> bytes:
        """The encoded message from its field values in declaration order, arrays expanded in place."""
        return self.struct.pack(self.fingerprint, *values)

    def encode(self, msg: Any) -> bytes:
        values: list[Any] = []
        for name, n, _b in self._fields:
            v = getattr(msg, name)
            if n:
                if len(v) != n:
                    raise ValueError(f"{self.type.__name__}.{name} needs {n} values, got {len(v)}")
                values.extend(v)
            else:
                values.append(v)
        return self.struct.pack(self.fingerprint, *values)

    def decode(self, data: bytes) -> Any:
        """The message, as lcm-gen's decode gives it; ValueError for another type or a wrong length."""
        if len(data) != self.size or data[:8] != self.fingerprint:
            raise ValueError(f"not a {self.type.__name__} ({len(data)} bytes, fingerprint {bytes(data[:8]).hex()})")
        vals = self.struct.unpack(data)
        msg = self.type.__new__(self.type)
        i = 1
        for name, n, boolean in self._fields:
            if n:
                v = vals[i:i + n]  # a tuple, as lcm-gen's decode gives
                i += n
                if boolean:
                    v = tuple(bool(b) for b in v)
            else:
                v = vals[i]
                i += 1
                if boolean:
                    v = bool(v)
            setattr(msg, name, v)
        return msg
