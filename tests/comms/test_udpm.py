"""LCM's UDP wire format as gentlegrasp.comms.udpm reads it: short messages, fragments, and junk."""

from __future__ import annotations

import os
import struct
import time

import lcm
import pytest

from gentlegrasp.comms.bus import with_recv_buffer
from gentlegrasp.comms.udpm import MAGIC_LONG, MAGIC_SHORT, Reassembler, UdpmReceiver, udpm_endpoint


def short(channel: str, payload: bytes, seq: int = 1) -> bytes:
    return struct.pack(">II", MAGIC_SHORT, seq) + channel.encode() + b"\0" + payload


def fragments(channel: str, payload: bytes, seq: int = 7, size: int = 100) -> list[bytes]:
    """The message in fragments of `size` payload bytes, as the protocol document lays them out."""
    chunks = [payload[i:i + size] for i in range(0, len(payload), size)]
    out = []
    for k, chunk in enumerate(chunks):
        head = struct.pack(">IIIIHH", MAGIC_LONG, seq, len(payload), k * size, k, len(chunks))
        out.append(head + (channel.encode() + b"\0" if k == 0 else b"") + chunk)
    return out


def test_short_message() -> None:
    r = Reassembler()
    assert r.feed(short("HAND_STATE", b"abc")) == ("HAND_STATE", b"abc")
    assert r.feed(short("E", b"")) == ("E", b"")


def test_fragments_reassemble_per_sender() -> None:
    payload = bytes(range(256)) * 3
    a, b = fragments("BIG", payload, seq=1), fragments("BIG", payload[::-1], seq=1)
    r = Reassembler()
    out = []
    for fa, fb in zip(a, b, strict=True):  # two senders interleaved
        out += [m for m in (r.feed(fa, "A"), r.feed(fb, "B")) if m is not None]
    assert out == [("BIG", payload), ("BIG", payload[::-1])]


def test_lost_fragment_drops_that_message_only() -> None:
    payload = b"x" * 350
    r = Reassembler()
    frags = fragments("BIG", payload, seq=1)
    for f in frags[:-1]:  # the last one is lost
        assert r.feed(f, "A") is None
    again = fragments("BIG", payload, seq=2)
    got = [r.feed(f, "A") for f in again]
    assert got[-1] == ("BIG", payload) and r.incomplete_dropped == 1
    assert r.feed(fragments("BIG", payload, seq=3)[2], "A") is None  # no first fragment: nothing to fill


@pytest.mark.parametrize("data, why", [
    (b"LC0", "shorter than an LCM header"),
    (struct.pack(">II", 0x12345678, 1) + b"X\0", "is not LCM's"),
    (struct.pack(">II", MAGIC_SHORT, 1) + b"A" * 80, "not terminated"),
    (struct.pack(">II", MAGIC_SHORT, 1) + b"\xff\xfe\0", "not UTF-8"),
    (struct.pack(">IIIIHH", MAGIC_LONG, 1, 10, 0, 3, 2) + b"A\0", "impossible"),
    (struct.pack(">IIIIHH", MAGIC_LONG, 1, 4, 0, 0, 1) + b"A\0" + b"toolong", "does not fit"),
])
def test_malformed_datagrams_are_counted_not_raised(data: bytes, why: str) -> None:
    r = Reassembler()
    assert r.feed(data, "A") is None
    assert r.malformed == 1 and why in r.last_error
    assert r.feed(short("OK", b"1")) == ("OK", b"1")  # and the next good one still comes through


def test_endpoint_of_a_url() -> None:
    assert udpm_endpoint("udpm://239.255.76.67:7668?ttl=0&recv_buf_size=4096") == ("239.255.76.67", 7668, 4096)
    assert udpm_endpoint("udpm://") == ("239.255.76.67", 7667, 0)
    with pytest.raises(ValueError):
        udpm_endpoint("memq://")


def test_a_receiver_counts_what_its_full_buffer_dropped(lcm_url: str) -> None:
    """SO_RXQ_OVFL: datagrams the kernel had no room for are counted, so a reader that fell behind (the
    logger on a busy machine) can say what it never received."""
    rx = UdpmReceiver(with_recv_buffer(lcm_url, 4096), timestamps=True)  # room for a few datagrams only
    try:
        if not rx.counts_drops:
            pytest.skip("this kernel does not count a socket's drops (SO_RXQ_OVFL)")
        pub = lcm.LCM(lcm_url)
        sent = 500
        for i in range(sent):
            pub.publish("FLOOD", struct.pack(">I", i) * 64)
        got = []
        while batch := rx.read(1000):
            got += batch
        assert 0 < len(got) < sent
        pub.publish("FLOOD", b"next")  # the kernel reports its count with the next datagram it queues
        end = time.monotonic() + 5.0
        while not (batch := rx.read(1000)):
            assert time.monotonic() < end, "the datagram after the flood never came"
        assert batch[-1][1] == b"next"
        assert rx.kernel_dropped == sent - len(got)  # every datagram either read or counted
    finally:
        rx.close()


def rmem_max() -> int | None:
    try:
        with open("/proc/sys/net/core/rmem_max") as f:
            return int(f.read())
    except OSError:
        return None


def test_a_receiver_gets_the_buffer_it_asks_for_past_the_kernels_cap(lcm_url: str) -> None:
    """A request over net.core.rmem_max is capped by SO_RCVBUF; a process allowed to (CAP_NET_ADMIN, as
    root) gets it all through SO_RCVBUFFORCE, any other keeps the cap, and rcvbuf_bytes says which."""
    cap = rmem_max()
    if cap is None:
        pytest.skip("no /proc/sys/net/core/rmem_max (not Linux)")
    asked = 2 * cap
    rx = UdpmReceiver(with_recv_buffer(lcm_url, asked))
    try:
        assert rx.rcvbuf_asked == asked
        if os.geteuid() == 0:
            assert rx.rcvbuf_bytes >= asked
        else:
            assert cap <= rx.rcvbuf_bytes < asked
    finally:
        rx.close()
    small = UdpmReceiver(with_recv_buffer(lcm_url, 64 * 1024))  # under the cap: granted as asked
    try:
        assert small.rcvbuf_bytes == 64 * 1024
    finally:
        small.close()
