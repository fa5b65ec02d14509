"""SoftHand firmware emulator: the pure Firmware, the pty server, and the standalone process over pyserial."""

from __future__ import annotations

import os
import random
import signal
import time
from pathlib import Path

import pytest
import serial

from gentlegrasp.hand import qbproto as qb
from gentlegrasp.hand.qbproto import Cmd, Frame, FrameParser
from gentlegrasp.sim.plant import SoftHandPlant
from gentlegrasp.sim.softhand_emulator import Firmware, FirmwareRx, PtyServer, make_contact


def frames(data: bytes) -> list[Frame]:
    return FrameParser().feed(data)


@pytest.fixture
def fw() -> Firmware:
    return Firmware(SoftHandPlant(), device_id=1)


# -- pure firmware ---------------------------------------------------------------------------------


def test_ping_own_id_and_broadcast_reply_with_own_id(fw: Firmware) -> None:
    assert fw.feed(qb.ping(1)) == bytes.fromhex("3A3A01020000")
    assert fw.feed(qb.ping(0)) == bytes.fromhex("3A3A01020000")  # broadcast: reply carries id 1
    assert fw.feed(qb.ping(2)) == b""
    assert fw.other_id == 1


def test_bad_checksum_is_silent(fw: Firmware) -> None:
    bad = bytearray(qb.get_curr_and_meas(1))
    bad[-1] ^= 0xFF
    assert fw.feed(bytes(bad)) == b""
    assert fw.bad_checksum == 1
    assert fw.feed(qb.ping(1)) != b""  # and it still listens


def test_garbage_and_split_frames(fw: Firmware) -> None:
    data = b"\x00\x13garbage." + qb.get_measurements(1)
    out = b"".join(fw.feed(data[i : i + 1]) for i in range(len(data)))
    (f,) = frames(out)
    assert f.command == Cmd.GET_MEASUREMENTS and len(f.payload) == 6 and out[3] == 8


def test_colon_or_bad_length_before_a_frame_swallows_it(fw: Firmware) -> None:
    """The firmware takes the byte after '::' as the id and the next as LEN whatever they are, and a packet
    is LEN bytes long: a stray ':' or a corrupted LEN eats the frame behind it (only a retry is answered)."""
    assert fw.feed(b":" + qb.ping(1)) == b""  # ':' + ':' is a header, ':' the id, 01 an invalid LEN
    assert fw.bad_length == 1
    assert fw.feed(qb.ping(1)) == qb.ping_reply(1)
    bad = bytearray(qb.get_measurements(1))
    bad[3] = 20  # LEN 20: the next frames are read as its body
    assert fw.feed(bytes(bad) + qb.ping(1)) == b""
    assert fw.feed(qb.ping(1) * 2) == b""  # the rest of the 20-byte "packet", which fails its checksum
    assert fw.bad_checksum == 1
    assert fw.feed(qb.ping(1)) == qb.ping_reply(1)
    assert fw.feed(qb.ping(7)) == b"" and fw.other_id == 1  # another device's packet is skipped by its LEN


def test_receiver_takes_whole_packets_as_the_byte_loop_does() -> None:
    """A whole packet at the head of the input is taken in one slice: on any stream (packets for this and
    other devices, garbage, stray ':', bad LEN, "?\\r\\n", any split) it gives the packets, counters and
    state that the firmware's byte-by-byte receive loop gives."""
    rng = random.Random(7)
    pieces = [qb.ping(1), qb.ping(0), qb.ping(9), qb.get_curr_and_meas(1), qb.set_inputs(1, 9000, 0), b":",
              b"::", b"::\x01\x01", b"::\x01\xff", b"?\r\n", b"\x00\x13", bytes([0x3A, 0x3A, 1, 128]) + bytes(128)]
    for _ in range(300):
        stream = b"".join(rng.choice(pieces) if rng.random() < 0.8 else bytes([rng.randrange(256)])
                          for _ in range(rng.randrange(1, 30)))
        fast, ref = FirmwareRx(1), FirmwareRx(1)
        got, want = [], []
        i = 0
        while i < len(stream):
            n = rng.randrange(1, 24)
            fast.push(stream[i:i + n])
            ref.push(stream[i:i + n])
            i += n
            while (p := fast.next_packet()) is not None:
                got.append(p)
            while (p := ref._next_bytewise()) is not None:
                want.append(p)
        assert got == want
        assert (fast.other_id, fast.bad_length, fast._state, fast._queue, fast.pending) == \
            (ref.other_id, ref.bad_length, ref._state, ref._queue, ref.pending)


def test_activate_switches_at_once_but_get_activate_answers_from_the_cycle_copy(fw: Firmware) -> None:
    p = fw.plant
    p.motor_position = 7000.0  # the hand was left half closed while the motor was off
    p.reference = 0.0
    (f,) = frames(fw.feed(qb.activate(1, True) + qb.get_activate(1)))  # one write: one firmware cycle
    assert p.active and p.reference == pytest.approx(7000.0)  # switched on, reference := position
    assert f.payload == b"\x00" and not qb.decode_activate(f)  # g_ref not yet copied: the old state
    p.step(0.001)  # one control cycle
    (f,) = frames(fw.feed(qb.get_activate(1)))
    assert f.payload == b"\x01" and qb.decode_activate(f)  # g_ref.onoff: bit 0 only on a SoftHand
    p.step(0.1)
    assert abs(p.motor_position - 7000.0) < 1.0  # no jump on activation
    fw.feed(qb.activate(1, False))
    assert not p.active
    assert frames(fw.feed(qb.get_activate(1)))[0].payload == b"\x01"  # stale again
    p.step(0.001)
    assert frames(fw.feed(qb.get_activate(1)))[0].payload == b"\x00"


@pytest.mark.parametrize("model, limit", [("generic", 19000), ("softhand-pro", 16000)])
def test_set_inputs_clamped_by_the_firmware_to_its_model_limit(model: str, limit: int) -> None:
    fw = Firmware(SoftHandPlant(), model=model)
    fw.feed(qb.activate(1))
    fw.feed(qb.set_inputs(1, 25000))
    assert fw.plant.reference == limit
    for _ in range(2):  # two control cycles (the embedding loop polls after each plant step)
        fw.plant.step(0.001)
        fw.poll()
    assert qb.decode_inputs(frames(fw.feed(qb.get_inputs(1)))[0]) == (limit, 0)  # g_refOld, two cycles on
    fw.feed(qb.set_inputs(1, -500))
    assert fw.plant.reference == 0
    # SET_INPUTS_ACK (147) is not in these firmwares' command switch: ignored, no reply, no motion
    assert fw.feed(qb.set_inputs_ack(1, 4000)) == b"" and fw.plant.reference == 0 and fw.unknown == 1


@pytest.mark.parametrize("model", ["generic", "softhand-pro"])
def test_ping_is_the_legacy_echo(model: str) -> None:
    fw = Firmware(SoftHandPlant(), device_id=3, model=model)
    out = fw.feed(qb.ping(3))
    assert out == bytes.fromhex("3A3A03020000")  # ':: id 02 00 00', no serial number
    assert qb.decode_ping(frames(out)[0]) is None


@pytest.mark.parametrize("model, firmware, device, limit",
                         [("generic", "Generic firmware (PSoC5)", "GENERIC 2 MOTORS", 19000),
                          ("softhand-pro", "SoftHand PRO firmware", "SOFTHAND PRO", 16000)])
def test_get_info_is_raw_ascii_late_and_names_model_and_limits(model, firmware, device, limit) -> None:
    fw = Firmware(SoftHandPlant(), model=model, info_delay_s=0.15)
    assert fw.feed(qb.get_info(1) + qb.ping(1)) == b""  # the text is not ready yet
    out = b""
    steps = 0
    while not out:
        fw.plant.step(0.001)
        steps += 1
        fw.poll()
        out = fw.take_output()
        assert steps < 400
    assert 0.149 <= fw.plant.time_s <= 0.152  # info_delay_s after the request
    text, ping = out[:-6], out[-6:]
    assert ping == qb.ping_reply(1)  # the PING waited until the firmware had written the text
    assert b"::" not in text
    info = qb.parse_info(qb.decode_info(text))
    assert info.firmware == f"{firmware} v. 2.0.1" and info.device == device and info.device_id == 1
    assert info.position_limit_active and info.position_limits == (0, limit)
    assert info.current_limit_ma == 1500 and info.motor_enabled is False
    assert fw.feed(b"?\r\n") == b""  # qbAPI's RS485GetInfo asks the same with '?\r\n'
    for _ in range(200):
        fw.plant.step(0.001)
        fw.poll()
        out = fw.take_output()
        if out:
            break
    assert qb.parse_info(qb.decode_info(out)).position_limits == (0, limit)


def test_default_current_limit_is_the_firmwares_1500_ma() -> None:
    plant = SoftHandPlant(contact=make_contact("rigid"))
    fw = Firmware(plant)
    assert plant.params.current_limit_ma == 1500.0 and fw.current_limit_ma == 1500.0
    assert Firmware(SoftHandPlant(), current_limit_ma=900).plant.params.current_limit_ma == 900


def test_legacy_reply_delay_keeps_replies_in_order() -> None:
    fw = Firmware(SoftHandPlant(), reply_delay_s=0.12)
    assert fw.feed(qb.ping(1)) == b""
    fw.plant.step(0.05)
    assert fw.feed(qb.get_measurements(1)) == b""
    fw.plant.step(0.08)  # 130 ms: the PING reply is due, the measurement not yet
    fw.poll()
    assert fw.take_output() == qb.ping_reply(1)
    fw.plant.step(0.05)
    fw.poll()
    assert frames(fw.take_output())[0].command == Cmd.GET_MEASUREMENTS


def test_curr_and_meas_and_motion_within_speed_limit(fw: Firmware) -> None:
    p = fw.plant
    fw.feed(qb.activate(1) + qb.set_inputs(1, 9500))
    vmax = p.params.max_speed_ticks_s
    last = 0
    for _ in range(100):  # 1 s in 10 ms steps
        p.step(0.01)
        cm = qb.decode_curr_and_meas(frames(fw.feed(qb.get_curr_and_meas(1)))[0])
        pos = cm.positions[0]
        assert pos - last <= vmax * 0.01 + 1
        last = pos
    assert abs(last - 9500) <= 20
    assert cm.currents_ma[0] >= 0


def test_set_watchdog_is_ignored_the_motor_holds_when_the_host_goes_silent(fw: Firmware) -> None:
    """SET_WATCHDOG (143) is qbAPI's, not in the SoftHand firmwares' switch: nothing stops the motor."""
    p = fw.plant
    fw.feed(qb.activate(1) + qb.set_inputs(1, 6000) + qb.set_watchdog(1, 50))  # 0.5 s, were it handled
    for _ in range(300):  # 3 s of silence
        p.step(0.01)
        fw.poll()
    assert p.active and abs(p.motor_position - 6000) < 50
    assert fw.unknown == 1 and fw.commands[Cmd.SET_WATCHDOG] == 1


def test_rigid_object_stalls_at_contact() -> None:
    plant = SoftHandPlant(contact=make_contact("rigid"))
    fw = Firmware(plant)
    fw.feed(qb.activate(1) + qb.set_inputs(1, 19000))
    for _ in range(150):
        plant.step(0.01)
    cm = qb.decode_curr_and_meas(frames(fw.feed(qb.get_curr_and_meas(1)))[0])
    assert cm.positions[0] < 19000 and cm.currents_ma[0] > 500


# -- pty server ---------------------------------------------------------------------------------------


def _roundtrip(server: PtyServer, ser: serial.Serial, req: bytes, expect: int) -> Frame:
    ser.write(req)
    parser = FrameParser()
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        server.service(0.01)
        for f in parser.feed(ser.read(ser.in_waiting or 1)):
            if f.command == expect:
                return f
    raise AssertionError("no reply")


def test_pty_server_link_raw_bytes_and_reopen(tmp_path: Path) -> None:
    link = tmp_path / "softhand"
    os.symlink("/dev/pts/does-not-exist", link)  # stale link from a killed emulator
    plant = SoftHandPlant()
    with PtyServer(Firmware(plant), link) as server:
        assert os.path.islink(link) and os.readlink(link) == server.slave_name
        ser = serial.Serial(str(link), 2000000, timeout=0.05)
        ser.write(qb.activate(1) + qb.set_inputs(1, 5000))
        server.service(0.2)
        while server.bytes_in < 17:
            server.service(0.05)
        assert plant.active and plant.reference == 5000
        f = _roundtrip(server, ser, qb.get_measurements(1), Cmd.GET_MEASUREMENTS)
        assert f.device_id == 1 and len(f.payload) == 6
        ser.close()  # the driver goes away ...
        server.service(0.01)
        ser = serial.Serial(str(link), 2000000, timeout=0.05)  # ... and comes back
        ser.reset_input_buffer()
        assert _roundtrip(server, ser, qb.ping(1), Cmd.PING).payload == b""
        ser.close()
    assert not os.path.lexists(link)  # removed on exit


def test_pty_server_refuses_to_replace_a_regular_file(tmp_path: Path) -> None:
    f = tmp_path / "notalink"
    f.write_text("keep me")
    with pytest.raises(FileExistsError):
        PtyServer(Firmware(SoftHandPlant()), f)
    assert f.read_text() == "keep me"


# -- standalone process ---------------------------------------------------------------------------


def _wait_link(path: Path, timeout: float = 5.0) -> None:
    end = time.monotonic() + timeout
    while not os.path.islink(path):
        assert time.monotonic() < end, "emulator did not create its pty link"
        time.sleep(0.02)


def test_standalone_emulator_fingers_follow_reference_within_speed_limit(tmp_path: Path, procs) -> None:
    link = tmp_path / "hand"
    p = procs.start("-m", "gentlegrasp.sim.softhand_emulator", "--pty-link", str(link))
    _wait_link(link)
    ser = serial.Serial(str(link), 2000000, timeout=0.1)
    parser = FrameParser()

    def positions() -> tuple[float, tuple[int, ...]]:
        ser.write(qb.get_measurements(1))
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            for f in parser.feed(ser.read(ser.in_waiting or 1)):
                if f.command == Cmd.GET_MEASUREMENTS:
                    return time.monotonic(), qb.decode_measurements(f)
        raise AssertionError("no GET_MEASUREMENTS reply")

    t_start, pos0 = positions()
    assert pos0[0] == 0
    ser.write(qb.activate(1) + qb.set_inputs(1, 9500))
    t_set = time.monotonic()
    samples = [(t_set, 0)]
    while time.monotonic() - t_set < 2.0:
        t, pos = positions()
        samples.append((t, pos[0]))
        time.sleep(0.01)
    vmax = 19000 / 1.0  # SoftHandParams: full closure in closure_time_s = 1 s
    # Never faster than the speed limit. The real-time loop may catch up at most 50 ms of lag in a burst
    # (beyond that it slips), so simulated time can run ahead of wall time by that much over a sample.
    for (t0, p0), (t1, p1) in zip(samples, samples[1:], strict=False):
        assert p1 - p0 <= vmax * (t1 - t0 + 0.05) + 30
    assert abs(samples[-1][1] - 9500) <= 20  # reached the reference
    reached = next(t for t, q in samples if q >= 9400)
    assert reached - t_set >= 9400 / vmax * 0.95  # and not by jumping there
    ser.close()
    os.killpg(p.pid, signal.SIGTERM)
    assert p.wait(timeout=5) == 0
    assert not os.path.lexists(link)


def test_standalone_bad_args_clear_error(tmp_path: Path, procs) -> None:
    regular = tmp_path / "file"
    regular.write_text("x")
    p = procs.start("-m", "gentlegrasp.sim.softhand_emulator", "--pty-link", str(regular))
    out, _ = p.communicate(timeout=10)
    assert p.returncode == 2
    assert b"not a symlink" in out and b"Traceback" not in out
