"""LCM's UDP multicast wire format, received from a socket of our own that the caller polls.

LCM's own receiver runs a thread per LCM instance that wakes for every datagram of its group, queues
the subscribed ones and wakes the consumer through a pipe: ~14 us of CPU per datagram it discards and
~50 us per message it delivers on a 2-core VM (tools/bench_bus.py). Every process of this system runs
a loop of its own (a 1 kHz control cycle, a physics step, a camera frame), so it can read the socket
itself when it is ready for the messages: a recv per datagram, no thread, no wake-up. Publishing
stays with LCM.

The format (lcm-proj/lcm docs/content/udp-multicast-protocol.md): a short message is one datagram,
header "LC02" + sequence number (big-endian u32 each), the NUL-terminated channel name, the payload.
A large message is fragments, each with the 20-byte header "LC03", sequence number, payload size,
fragment offset, fragment number (u16), fragment count (u16); the first fragment carries the channel
name after the header. LCM sends anything above ~1400 bytes as fragments. Fragments are reassembled
per sender address, one message at a time per sender (as LCM does): a new sequence number from a
sender drops that sender's incomplete message.

Malformed datagrams (another protocol on the port, truncation, a fragment that does not fit) are
counted and dropped, never raised into a loop.
"""

from __future__ import annotations

import errno
import socket
import struct
import sys
from dataclasses import dataclass, field
from urllib.parse import parse_qsl, urlsplit

MAGIC_SHORT = 0x4C433032  # "LC02"
MAGIC_LONG = 0x4C433033  # "LC03"
_SHORT = struct.Struct(">II")
_LONG = struct.Struct(">IIIIHH")
MAX_CHANNEL = 63  # LCM's limit on channel names
MAX_PAYLOAD = 256 * 1024 * 1024  # a fragment header claiming more is not a message of ours
MAX_PARTIAL = 64  # senders with a message in flight at once (bounded memory under junk)
DATAGRAM_MAX = 65536


class MalformedDatagram(ValueError):
    """A datagram that is not a well-formed LCM datagram; str() says why."""


@dataclass
class _Partial:
    seq: int
    channel: str
    payload: bytearray
    have: set[int] = field(default_factory=set)
    n_fragments: int = 0


def _channel(buf: bytes | memoryview, start: int) -> tuple[str, int]:
    """The NUL-terminated channel name at start, and the offset after its NUL."""
    end = bytes(buf[start:start + MAX_CHANNEL + 1]).find(b"\0")
    if end < 0:
        raise MalformedDatagram("channel name not terminated within 63 bytes")
    try:
        return bytes(buf[start:start + end]).decode("utf-8"), start + end + 1
    except UnicodeDecodeError:
        raise MalformedDatagram("channel name is not UTF-8") from None


class Reassembler:
    """Turns datagrams into complete (channel, payload) messages. Pure: no sockets, no clock."""

    def __init__(self) -> None:
        self._partial: dict[object, _Partial] = {}
        self.malformed = 0
        self.incomplete_dropped = 0  # fragmented messages abandoned (a fragment lost, or junk)
        self.last_error = ""

    def feed(self, data: bytes | memoryview, sender: object = None) -> tuple[str, bytes] | None:
        """The message this datagram completes, or None (a fragment of one still incomplete, or junk)."""
        try:
            return self._feed(data, sender)
        except MalformedDatagram as exc:
            self.malformed += 1
            self.last_error = str(exc)
            return None

    def _feed(self, data: bytes | memoryview, sender: object) -> tuple[str, bytes] | None:
        if len(data) < _SHORT.size:
            raise MalformedDatagram(f"{len(data)}-byte datagram is shorter than an LCM header")
        magic, seq = _SHORT.unpack_from(data)
        if magic == MAGIC_SHORT:
            channel, start = _channel(data, _SHORT.size)
            return channel, bytes(data[start:])
        if magic != MAGIC_LONG:
            raise MalformedDatagram(f"magic 0x{magic:08x} is not LCM's")
        if len(data) < _LONG.size:
            raise MalformedDatagram("fragment shorter than its header")
        _, seq, size, offset, number, count = _LONG.unpack_from(data)
        if size > MAX_PAYLOAD or count == 0 or number >= count:
            raise MalformedDatagram(f"fragment {number}/{count} of a {size}-byte message is impossible")
        start = _LONG.size
        part = self._partial.get(sender)
        if part is not None and part.seq != seq:
            del self._partial[sender]  # the sender moved on: its previous message will not complete
            self.incomplete_dropped += 1
            part = None
        if number == 0:
            channel, start = _channel(data, start)
            if part is None:
                if len(self._partial) >= MAX_PARTIAL:
                    self._partial.pop(next(iter(self._partial)))
                    self.incomplete_dropped += 1
                part = self._partial[sender] = _Partial(seq, channel, bytearray(size), n_fragments=count)
        elif part is None:
            return None  # its first fragment was lost: nothing to assemble into
        chunk = data[start:]
        if part.n_fragments != count or offset + len(chunk) > len(part.payload):
            del self._partial[sender]
            raise MalformedDatagram(f"fragment {number}/{count} at {offset} does not fit its message")
        part.payload[offset:offset + len(chunk)] = chunk
        part.have.add(number)
        if len(part.have) < part.n_fragments:
            return None
        del self._partial[sender]
        return part.channel, bytes(part.payload)


def udpm_endpoint(url: str) -> tuple[str, int, int]:
    """(group address, port, receive buffer bytes or 0) of a udpm:// URL; ValueError for another URL."""
    parts = urlsplit(url)
    if parts.scheme != "udpm":
        raise ValueError(f"{url!r} is not a udpm:// URL")
    host, _, port = parts.netloc.rpartition(":")
    if not host:
        host, port = parts.netloc or "239.255.76.67", "7667"
    q = dict(parse_qsl(parts.query))
    try:
        return host, int(port), int(q.get("recv_buf_size", 0))
    except ValueError:
        raise ValueError(f"cannot read the port or recv_buf_size of {url!r}") from None


SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; Python 3.11 does not name it
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)  # Linux: the socket's count of datagrams it had no room for
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux, CAP_NET_ADMIN: a buffer past net.core.rmem_max
_TIMESPEC = struct.Struct("@qq")
_U32 = struct.Struct("@I")
ANCILLARY_BYTES = 128  # room for both control messages


def receive_buffer_bytes(s: socket.socket) -> int:
    """The socket's receive buffer, in bytes of datagrams it can hold: Linux reports twice the size set
    (the other half is its bookkeeping), so the figure to compare with a request is half of it."""
    got = s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    return got // 2 if sys.platform.startswith("linux") else got


def _set_receive_buffer(s: socket.socket, size: int) -> None:
    """SO_RCVBUF, which the kernel caps at net.core.rmem_max (208 KiB on many distributions); if it was
    capped, SO_RCVBUFFORCE, which a process with CAP_NET_ADMIN may set past the cap. Without it, the
    socket keeps the capped size, which rcvbuf_bytes shows."""
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    if receive_buffer_bytes(s) < size:
        try:
            s.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size)
        except OSError:
            pass


class UdpmReceiver:
    """A non-blocking socket joined to one udpm group, bound as LCM binds its own (any address, the
    group's port, address reuse), so that it receives what LCM's receivers on this host receive.

    timestamps=True asks the kernel for each datagram's arrival time (SO_TIMESTAMPNS, wall clock): a
    reader that takes its messages in batches still knows when each one came; and for the number of
    datagrams the socket dropped because its buffer was full (SO_RXQ_OVFL, `kernel_dropped`), which no
    reader could otherwise see. `rcvbuf_bytes` is the receive buffer the kernel granted, `rcvbuf_asked`
    the URL's recv_buf_size (0: the kernel's default)."""

    def __init__(self, url: str, timestamps: bool = False) -> None:
        group, port, rcvbuf = udpm_endpoint(url)
        self.url = url
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if rcvbuf > 0:
                _set_receive_buffer(s, rcvbuf)
            s.bind(("", port))
            mreq = struct.pack("4s4s", socket.inet_aton(group), socket.inet_aton("0.0.0.0"))
            s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            s.setblocking(False)
        except OSError:
            s.close()
            raise
        self.timestamps = False
        self.counts_drops = False
        if timestamps:
            try:
                s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self.timestamps = True
            except OSError:  # not Linux: arrival times are the reader's clock
                pass
            try:
                s.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
                self.counts_drops = self.timestamps
            except OSError:
                pass
        # datagrams lost in this socket's full buffer (if counts_drops), as of the last datagram read: the
        # kernel reports its count with the next datagram it queues after a loss
        self.kernel_dropped = 0
        self.rcvbuf_asked = rcvbuf
        self.rcvbuf_bytes = receive_buffer_bytes(s)
        self.sock = s
        self.reassembler = Reassembler()
        self.datagrams = 0

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self, limit: int) -> list[tuple[str, bytes, int]]:
        """Complete messages (channel, payload, arrival ns or 0) from what is waiting, reading at most limit
        datagrams (never blocks). A fragmented message arrives with its last fragment."""
        out: list[tuple[str, bytes, int]] = []
        feed = self.reassembler.feed
        stamped = self.timestamps
        recv = self.sock.recvmsg if stamped else self.sock.recvfrom
        for _ in range(limit):
            try:
                got = recv(DATAGRAM_MAX, ANCILLARY_BYTES) if stamped else recv(DATAGRAM_MAX)
            except BlockingIOError:
                break
            except InterruptedError:
                continue
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                raise
            self.datagrams += 1
            if stamped:
                data, anc, _flags, sender = got
                ns = 0
                for level, kind, blob in anc:
                    if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(blob) >= _TIMESPEC.size:
                        sec, nsec = _TIMESPEC.unpack_from(blob)
                        ns = sec * 1_000_000_000 + nsec
                    elif level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(blob) >= _U32.size:
                        self.kernel_dropped = _U32.unpack_from(blob)[0]  # since the socket opened
            else:
                data, sender = got
                ns = 0
            msg = feed(data, sender)
            if msg is not None:
                out.append((msg[0], msg[1], ns))
        return out

    def close(self) -> None:
        self.sock.close()
