"""The bus layer: typed pub/sub, decode failures counted not raised, URL resolution, utime."""

from __future__ import annotations

import time

import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp.bus import Bus, BusError, Latest, age_s, decode, now_utime, resolve_url
from gentlegrasp.channels import HAND_COMMAND, channel, tactile_channel, type_for_data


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
