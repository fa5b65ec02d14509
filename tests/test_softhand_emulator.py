"""SoftHand firmware emulator: the pure Firmware, the pty server, and the standalone process over pyserial."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
import serial

from gentlegrasp import qbproto as qb
from gentlegrasp.plant import SoftHandPlant
from gentlegrasp.qbproto import Cmd, Frame, FrameParser
from gentlegrasp.sim.softhand_emulator import Firmware, PtyServer, make_contact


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
    data = b"\x00\x13garbage:" + qb.get_measurements(1)
    out = b"".join(fw.feed(data[i : i + 1]) for i in range(len(data)))
    (f,) = frames(out)
    assert f.command == Cmd.GET_MEASUREMENTS and len(f.payload) == 6 and out[3] == 8


def test_activate_sets_reference_to_position(fw: Firmware) -> None:
    p = fw.plant
    p.motor_position = 7000.0  # the hand was left half closed while the motor was off
    p.reference = 0.0
    assert fw.feed(qb.activate(1, True)) == b""  # no reply
    assert p.active and p.reference == pytest.approx(7000.0)
    (f,) = frames(fw.feed(qb.get_activate(1)))
    assert f.payload == b"\x03" and qb.decode_activate(f)
    p.step(0.1)
    assert abs(p.motor_position - 7000.0) < 1.0  # no jump on activation
    fw.feed(qb.activate(1, False))
    assert not p.active
    assert frames(fw.feed(qb.get_activate(1)))[0].payload == b"\x00"


def test_set_inputs_clipped_to_limits(fw: Firmware) -> None:
    fw.feed(qb.activate(1))
    fw.feed(qb.set_inputs(1, 25000))
    assert fw.plant.reference == 19000
    assert qb.decode_inputs(frames(fw.feed(qb.get_inputs(1)))[0]) == (19000, 0)
    fw.feed(qb.set_inputs(1, -500))
    assert fw.plant.reference == 0
    (ack,) = frames(fw.feed(qb.set_inputs_ack(1, 4000)))
    assert ack.command == Cmd.SET_INPUTS_ACK and fw.plant.reference == 4000


def test_get_info_is_raw_ascii(fw: Firmware) -> None:
    out = fw.feed(qb.get_info(1))
    assert not out.startswith(b"::") and b"::" not in out
    text = qb.decode_info(out)
    assert "SoftHand" in text and "Device ID: 1" in text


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


def test_watchdog_deactivates_on_silence_in_plant_time(fw: Firmware) -> None:
    p = fw.plant
    fw.feed(qb.activate(1) + qb.set_watchdog(1, 50))  # 0.5 s
    for _ in range(8):  # frames every 0.2 s keep it alive
        p.step(0.2)
        fw.feed(qb.ping(1))
    assert p.active
    p.step(0.6)
    fw.poll()
    assert not p.active and fw.watchdog_trips == 1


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
