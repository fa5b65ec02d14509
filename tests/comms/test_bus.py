"""The bus layer: typed pub/sub, decode failures counted not raised, URL resolution, utime."""

from __future__ import annotations

import os
import re
import time

import lcm
import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import Bus, BusError, Latest, age_s, decode, group_url, now_utime, resolve_url
from gentlegrasp.comms.channels import (
    CHANNELS,
    ESTOP,
    GRASP_SLIP_GROUP,
    GRASP_STATE_GROUP,
    GROUPS,
    HAND_COMMAND,
    HAND_COMMAND_GROUP,
    HAND_STATE,
    HAND_STATE_GROUP,
    HEARTBEAT,
    MAIN,
    SAFETY,
    VIEWS_GROUP,
    channel,
    groups_for_pattern,
    tactile_channel,
    type_for_data,
)


def test_typed_roundtrip_and_undecodable_counted(lcm_url: str) -> None:
    bus = Bus(lcm_url)
    got: list[int] = []
    bus.subscribe(HAND_COMMAND, msgs.hand_command_t, lambda m, c, t: got.append(m.reference))
    cmd = msgs.hand_command_t()
    cmd.reference = 1234
    bus.publish(HAND_COMMAND, cmd)
    bus.publish_raw(HAND_COMMAND, msgs.hand_state_t().encode())  # wrong fingerprint
    bus.publish_raw(HAND_COMMAND, cmd.encode()[:10])  # truncated
    bus.publish(HAND_COMMAND, cmd)
    end = time.monotonic() + 2
    while time.monotonic() < end and bus.stats.get(HAND_COMMAND, None) is None or bus.stats[HAND_COMMAND].received < 4:
        bus.handle(0.05)
    assert got == [1234, 1234]
    assert bus.stats[HAND_COMMAND].undecodable == 2
    assert bus.undecodable == 2


def test_handler_exception_does_not_escape(lcm_url: str) -> None:
    bus = Bus(lcm_url)
    bus.subscribe(HAND_COMMAND, msgs.hand_command_t, lambda m, c, t: 1 / 0)
    bus.publish(HAND_COMMAND, msgs.hand_command_t())
    assert bus.handle(1.0)


def test_latest_keeps_newest(lcm_url: str) -> None:
    bus = Bus(lcm_url)
    latest = Latest(bus).track(HAND_COMMAND, msgs.hand_command_t)
    for r in (1, 2, 3):
        c = msgs.hand_command_t()
        c.reference = r
        bus.publish(HAND_COMMAND, c)
    end = time.monotonic() + 2
    while latest.counts.get(HAND_COMMAND, 0) < 3 and time.monotonic() < end:
        bus.handle(0.05)
    msg, recv = latest.get(HAND_COMMAND)
    assert msg.reference == 3 and abs(age_s(recv)) < 5


def test_lazy_latest_decodes_only_what_is_read(lcm_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    bus = Bus(lcm_url)
    latest = Latest(bus).track(HAND_COMMAND, msgs.hand_command_t, lazy=True)
    decoded: list[int] = []
    real = msgs.hand_command_t.decode
    monkeypatch.setattr(msgs.hand_command_t, "decode", staticmethod(lambda d: decoded.append(1) or real(d)))

    def publish_and_wait(refs: tuple[float, ...], raw: bytes | None = None) -> None:
        want = latest.counts.get(HAND_COMMAND, 0) + len(refs) + (raw is not None)
        for r in refs:
            c = msgs.hand_command_t()
            c.reference = r
            bus.publish(HAND_COMMAND, c)
        if raw is not None:
            bus.publish_raw(HAND_COMMAND, raw)
        end = time.monotonic() + 2
        while latest.counts.get(HAND_COMMAND, 0) < want and time.monotonic() < end:
            bus.handle(0.05)
            bus.drain()

    publish_and_wait((1, 2, 3))
    assert decoded == []  # nothing decoded until read
    msg, recv = latest.get(HAND_COMMAND)
    assert msg.reference == 3 and abs(age_s(recv)) < 5 and decoded == [1]
    assert latest.get(HAND_COMMAND)[0] is msg and decoded == [1]  # read again: not decoded again
    assert bus.stats[HAND_COMMAND].received == 3
    publish_and_wait((4,), raw=msgs.hand_state_t().encode())  # the newest is undecodable
    msg2, _ = latest.get(HAND_COMMAND)
    assert msg2 is msg  # the newest that decoded stays
    assert bus.stats[HAND_COMMAND].undecodable == 1


def test_decode_errors_are_value_errors() -> None:
    with pytest.raises(ValueError):
        decode(msgs.hand_state_t, msgs.hand_command_t().encode())
    with pytest.raises(ValueError):
        decode(msgs.heartbeat_t, msgs.heartbeat_t().encode()[:9])


def test_url_resolution(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LCM_DEFAULT_URL", "memq://")
    assert resolve_url() == "memq://"
    assert resolve_url("udpm://239.255.76.67:7000?ttl=0").endswith("ttl=0")
    monkeypatch.delenv("LCM_DEFAULT_URL")
    assert resolve_url().startswith("udpm://") and "ttl=0" in resolve_url()


def test_bad_url_gives_clear_error() -> None:
    with pytest.raises(BusError) as e:
        Bus("nosuchprovider://x")
    assert "multicast" in str(e.value) and "ip route add 224.0.0.0/4 dev lo" in str(e.value)


def test_channel_table_lookups() -> None:
    assert tactile_channel("index") == "TACTILE_INDEX" and tactile_channel(4) == "TACTILE_LITTLE"
    with pytest.raises(ValueError):
        tactile_channel("pinky")
    assert channel("HAND_STATE").type is msgs.hand_state_t
    assert type_for_data(msgs.estop_t().encode()) is msgs.estop_t
    assert abs(now_utime() / 1e6 - time.time()) < 1


# -- channel groups ---------------------------------------------------------------------------------
def test_group_urls_are_the_same_address_on_consecutive_ports() -> None:
    base = "udpm://239.255.76.67:7667?ttl=1"
    assert group_url(base, MAIN) == base
    assert group_url(base, HAND_STATE_GROUP) == "udpm://239.255.76.67:7668?ttl=1"
    assert group_url(base, SAFETY) == "udpm://239.255.76.67:7669?ttl=1"
    assert group_url(base, HAND_COMMAND_GROUP) == "udpm://239.255.76.67:7670?ttl=1"
    assert group_url(base, GRASP_STATE_GROUP) == "udpm://239.255.76.67:7671?ttl=1"
    assert group_url(base, VIEWS_GROUP) == "udpm://239.255.76.67:7678?ttl=1"
    assert group_url(base, GRASP_SLIP_GROUP) == "udpm://239.255.76.67:7679?ttl=1"  # the last of thirteen
    assert group_url("udpm://?ttl=0", SAFETY) == "udpm://239.255.76.67:7669?ttl=0"  # LCM's default address
    assert group_url("memq://", SAFETY) == "memq://"  # one instance carries every group
    with pytest.raises(BusError, match="port"):
        group_url("udpm://239.255.76.67:65530?ttl=0", VIEWS_GROUP)


def test_groups_for_pattern() -> None:
    assert groups_for_pattern(ESTOP) == (SAFETY,)
    assert groups_for_pattern(re.escape(HAND_STATE)) == (HAND_STATE_GROUP,)
    assert groups_for_pattern(HAND_COMMAND) == (HAND_COMMAND_GROUP,)
    assert groups_for_pattern(HEARTBEAT) == (MAIN,)
    assert groups_for_pattern(".*") == GROUPS
    # HAND_X outside the table travels in main
    assert groups_for_pattern("HAND_.*") == (MAIN, HAND_STATE_GROUP, HAND_COMMAND_GROUP)
    assert groups_for_pattern("NOT_IN_THE_TABLE") == (MAIN,)


class _Raw:
    """A plain LCM instance on one URL, recording the channels it hears (what lcm-spy would see)."""

    def __init__(self, url: str) -> None:
        self.lc = lcm.LCM(url)
        self.seen: list[str] = []
        self.lc.subscribe(".*", lambda ch, _d: self.seen.append(ch))

    def pump(self, s: float) -> None:
        end = time.monotonic() + s
        while time.monotonic() < end:
            self.lc.handle_timeout(20)


def test_each_channel_travels_in_its_group_and_a_bus_hears_them_all(lcm_url: str) -> None:
    """Every channel of the table reaches its own group's socket and no other (what lcm-spy on that group's
    URL sees), and a Bus subscribed to everything hears them all."""
    raws = {g: _Raw(group_url(lcm_url, g)) for g in GROUPS}
    rx = Bus(lcm_url)
    heard: list[str] = []
    rx.subscribe_raw(".*", lambda ch, _d, _t: heard.append(ch))
    tx = Bus(lcm_url)
    sent = [*CHANNELS, "NOT_IN_THE_TABLE"]
    for name, c in CHANNELS.items():
        tx.publish(name, c.type())
    tx.publish_raw("NOT_IN_THE_TABLE", b"x")
    end = time.monotonic() + 3
    while len(heard) < len(sent) and time.monotonic() < end:
        if rx.handle(0.05):
            rx.drain()
    for r in raws.values():
        r.pump(0.1)
    assert sorted(heard) == sorted(sent)
    for g, r in raws.items():
        want = [n for n, c in CHANNELS.items() if c.group == g] + (["NOT_IN_THE_TABLE"] if g == MAIN else [])
        assert sorted(c for c in r.seen if c != "LCM_SELF_TEST") == sorted(want), g
    assert {c.group for c in CHANNELS.values()} == set(GROUPS)  # no group without a channel


def test_handle_serves_the_safety_group_first(lcm_url: str) -> None:
    rx = Bus(lcm_url)
    order: list[str] = []
    rx.subscribe(HEARTBEAT, msgs.heartbeat_t, lambda m, c, t: order.append(c), queue=1000)
    rx.subscribe(ESTOP, msgs.estop_t, lambda m, c, t: order.append(c))
    tx = Bus(lcm_url)
    for _ in range(200):
        tx.publish(HEARTBEAT, msgs.heartbeat_t())
    tx.publish(ESTOP, msgs.estop_t())
    time.sleep(0.3)  # all of it waits in the receive queues
    assert rx.handle(0) and order == [ESTOP]
    assert rx.drain() == 200 and order.count(HEARTBEAT) == 200


def test_polled_receiving_starts_no_thread_and_hears_every_group(lcm_url: str) -> None:
    """The default receive mode reads the groups' sockets in the caller's own loop: subscribing starts no
    thread, and a message of each group (a fragmented one too) arrives through drain()."""
    before = set(os.listdir("/proc/self/task"))
    rx = Bus(lcm_url)
    got: list[tuple[str, int]] = []
    rx.subscribe(HAND_STATE, msgs.hand_state_t, lambda m, c, t: got.append((c, m.seq)))
    rx.subscribe(ESTOP, msgs.estop_t, lambda m, c, t: got.append((c, int(m.engaged))))
    rx.subscribe(HEARTBEAT, msgs.heartbeat_t, lambda m, c, t: got.append((c, len(m.detail))))
    assert rx.polled and set(os.listdir("/proc/self/task")) == before
    tx = Bus(lcm_url)
    hs = msgs.hand_state_t()
    hs.seq = 5
    tx.publish(HAND_STATE, hs)
    e = msgs.estop_t()
    e.engaged = True
    tx.publish(ESTOP, e)
    hb = msgs.heartbeat_t()
    hb.detail = "x" * 5000  # LCM sends this in fragments
    tx.publish(HEARTBEAT, hb)
    end = time.monotonic() + 2
    while len(got) < 3 and time.monotonic() < end:
        rx.handle(0.05)
        rx.drain()
    assert sorted(got) == sorted([(HAND_STATE, 5), (ESTOP, 1), (HEARTBEAT, 5000)])
    assert rx.malformed == 0


def test_the_safety_receive_thread_alone_runs_at_real_time_priority(lcm_url: str) -> None:
    bus = Bus(lcm_url, safety_priority=7, receive="thread")
    bus.subscribe(HEARTBEAT, msgs.heartbeat_t, lambda m, c, t: None)  # main group: its own thread
    before = set(os.listdir("/proc/self/task"))
    bus.subscribe(ESTOP, msgs.estop_t, lambda m, c, t: None)
    if "no SCHED_FIFO" in bus.safety_note:
        pytest.skip(f"this machine does not allow SCHED_FIFO: {bus.safety_note}")
    new = [int(t) for t in set(os.listdir("/proc/self/task")) - before]
    assert len(new) == 1, f"expected LCM's one receive thread for the safety group, got {new}"
    assert os.sched_getscheduler(new[0]) == os.SCHED_FIFO
    assert os.sched_getparam(new[0]).sched_priority == 7
    assert f"tid {new[0]}" in bus.safety_note
    others = [int(t) for t in before]
    assert all(os.sched_getscheduler(t) == os.SCHED_OTHER for t in others), "another thread became real-time"
    got: list[bool] = []
    bus.subscribe(ESTOP, msgs.estop_t, lambda m, c, t: got.append(m.engaged))  # a second subscription
    e = msgs.estop_t()
    e.engaged = True
    Bus(lcm_url).publish(ESTOP, e)
    end = time.monotonic() + 2
    while not got and time.monotonic() < end:
        bus.handle(0.05)
    assert got == [True]
