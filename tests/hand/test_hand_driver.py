"""Hand driver: the pure safety rule, and the real driver process against the firmware emulator."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.comms.channels import ESTOP, HAND_COMMAND, HAND_STATE, HEARTBEAT
from gentlegrasp.hand.qbproto import Cmd
from gentlegrasp.hand.safety import HandSafety, HandSafetyConfig, current_level
from gentlegrasp.node.runtime import heartbeat_counters
from gentlegrasp.sim.plant import SoftHandPlant
from gentlegrasp.sim.softhand_emulator import Firmware, PtyServer, SetInputsRecord, make_contact, run_realtime

CFG = HandSafetyConfig()

# -- pure safety rule ---------------------------------------------------------------------------------


def test_command_passes_clipped() -> None:
    s = HandSafety(CFG)
    assert s.decide(1000, 50, 12000, 0.01).reference == 12000
    assert s.decide(1000, 50, 25000, 0.01).reference == 19000
    assert s.decide(1000, 50, -30, 0.01).reference == 0
    d = s.decide(1000, 50, 5000, 0.01)
    assert d.source == "command" and d.fresh and d.level == 0 and not d.limited


def test_stale_command_holds_latched_position() -> None:
    s = HandSafety(CFG)
    d = s.decide(8000, 50, 15000, 0.25)  # 250 ms old > 200 ms timeout
    assert (d.reference, d.source, d.fresh) == (8000, "hold-stale", False)
    assert s.decide(7000, 50, 15000, 0.3).reference == 8000  # latched, does not follow the fingers
    assert s.decide(7000, 50, None, None).reference == 8000  # nothing at all: still holding
    assert s.decide(7000, 50, 15000, 0.01).reference == 15000  # fresh again: follows the command


def test_no_command_yet_holds_current_position() -> None:
    assert HandSafety(CFG).decide(4321, 0, None, None).reference == 4321


def test_stop_open_and_hold() -> None:
    s = HandSafety(CFG)
    assert s.decide(9000, 100, 15000, 0.01, stop="open").reference == 0
    s = HandSafety(CFG)
    d = s.decide(9000, 100, 15000, 0.01, stop="hold")
    assert (d.reference, d.source) == (9000, "hold-stop")
    assert s.decide(9500, 100, 15000, 0.01, stop="hold").reference == 9000
    with pytest.raises(ValueError):
        s.decide(9000, 100, 15000, 0.01, stop="squeeze")


def test_current_levels() -> None:
    assert [current_level(c, CFG) for c in (0, 350, 351, 500, 501, -600)] == [0, 0, 1, 1, 2, 2]
    d = HandSafety(CFG).decide(9000, 400, 15000, 0.01)
    assert d.level == 1 and d.reference == 15000  # warning: reported, not limited


def test_over_hard_limit_never_closes_beyond_position_and_backs_off() -> None:
    s = HandSafety(CFG)
    d = s.decide(9000, 600, 15000, 0.01)
    assert d.level == 2 and d.limited and d.reference == 9000 - CFG.overcurrent_backoff_ticks
    assert s.decide(9000, 600, 3000, 0.01).reference == 3000  # opening is always allowed
    # a hold latched above is lowered, so it does not re-close into the over-current later
    s = HandSafety(CFG)
    s.decide(12000, 100, None, None)  # latch 12000
    s.decide(11000, 700, None, None)
    assert s.decide(11000, 100, None, None).reference <= 11000 - CFG.overcurrent_backoff_ticks


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="firmware limit"):
        HandSafetyConfig(hard_current_ma=800, firmware_limit_ma=750).validate()
    with pytest.raises(ValueError, match="warning"):
        HandSafetyConfig(warn_current_ma=600, hard_current_ma=500).validate()
    with pytest.raises(ValueError):
        HandSafety(HandSafetyConfig(command_timeout_s=0))


@settings(max_examples=400, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(-100, 20000),  # position
            st.floats(-1000, 1000),  # current
            st.one_of(st.none(), st.floats(-50000, 50000)),  # command
            st.floats(0, 1),  # command age
            st.sampled_from([None, None, "open", "hold"]),
        ),
        min_size=1,
        max_size=30,
    )
)
def test_property_reference_in_range_and_never_closes_over_hard_limit(cycles) -> None:
    s = HandSafety(CFG)
    for pos, cur, cmd, age, stop in cycles:
        d = s.decide(pos, cur, cmd, age if cmd is not None else None, stop)
        assert CFG.min_ticks <= d.reference <= CFG.max_ticks
        if abs(cur) > CFG.hard_current_ma:
            assert d.reference <= max(pos, CFG.min_ticks)


# -- the driver process against the emulator --------------------------------------------------------


class Emulator:
    """The firmware emulator in a thread of the test, so the test can see what the driver wrote."""

    def __init__(self, link: Path, contact: str = "none", rate_hz: float = 1000.0, firmware: type = Firmware,
                 **fw_kw) -> None:
        self.plant = SoftHandPlant(contact=make_contact(contact))
        self.records: list[SetInputsRecord] = []
        fw_kw.setdefault("clock", time.monotonic)  # reply delays in real time, as a process's firmware has them
        self.fw = firmware(self.plant, record=self.records.append, **fw_kw)
        self.server = PtyServer(self.fw, link)
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=run_realtime, args=(self.server, self.plant, rate_hz, self._stop.is_set), daemon=True
        )
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.server.close()


class Listener:
    def __init__(self, url: str) -> None:
        self.bus = Bus(url)
        self.states: list[msgs.hand_state_t] = []
        self.beats: list[msgs.heartbeat_t] = []
        self.bus.subscribe(HAND_STATE, msgs.hand_state_t, lambda m, c, t: self.states.append(m))
        self.bus.subscribe(HEARTBEAT, msgs.heartbeat_t, lambda m, c, t: self.beats.append(m))

    def spin(self, seconds: float, command: int | None = None, every_s: float = 0.005) -> None:
        end = time.monotonic() + seconds
        nxt = 0.0
        while time.monotonic() < end:
            if command is not None and time.monotonic() >= nxt:
                nxt = time.monotonic() + every_s
                self.command(command)
            self.bus.handle(0.002)

    def command(self, ref: int, activate: bool = True) -> None:
        c = msgs.hand_command_t()
        c.utime = now_utime()
        c.reference = ref
        c.activate = activate
        c.tactile_utime = c.utime - 1234
        self.bus.publish(HAND_COMMAND, c)

    def estop(self, engaged: bool) -> None:
        e = msgs.estop_t()
        e.utime, e.engaged, e.source, e.reason = now_utime(), engaged, "test", "test"
        self.bus.publish(ESTOP, e)

    def wait_states(self, n: int, timeout: float, command: int | None = None) -> None:
        end = time.monotonic() + timeout
        start = len(self.states)
        while len(self.states) - start < n:
            assert time.monotonic() < end, f"only {len(self.states) - start} HAND_STATE in {timeout} s"
            self.spin(0.02, command)

    def counter(self, name: str) -> int:
        for hb in reversed(self.beats):
            if hb.name == "hand_driver":
                return heartbeat_counters(hb).get(name, -1)
        return -1


DRIVER = ("-m", "procs.hand_driver")


def spin_until(lis: Listener, pred, timeout: float, what: str, command: int | None = None) -> None:
    """Spin the bus (sending `command` at 200 Hz) until pred() holds; the emulated plant runs in real
    time only as far as a loaded 2-core machine lets it, so conditions are awaited, not timed."""
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, f"timed out after {timeout} s waiting for: {what}"
        lis.spin(0.02, command)


def test_driver_follows_commands_estop_stale_and_opens_on_shutdown(tmp_path: Path, procs, lcm_url: str) -> None:
    link = tmp_path / "hand"
    emu = Emulator(link)
    try:
        lis = Listener(lcm_url)
        drv = procs.start(*DRIVER, "--port", str(link), "--on-estop", "open", "--on-shutdown", "open")
        lis.wait_states(50, 10)
        assert emu.plant.active and lis.states[-1].active
        spin_until(lis, lambda: abs(lis.states[-1].position[0] - 9000) < 50, 5, "closing to 9000", 9000)
        s = lis.states[-1]
        assert s.command_fresh and s.reference == 9000
        assert s.tactile_utime == s.command_utime - 1234 and s.command_utime > 0
        assert s.seq > lis.states[0].seq and s.round_trip_us > 0
        # stale: no command for > 200 ms -> hold where it is
        t_last = time.monotonic()
        spin_until(lis, lambda: not lis.states[-1].command_fresh, 3, "command going stale")
        assert time.monotonic() - t_last >= 0.19
        s = lis.states[-1]
        assert s.command_utime == 0 and abs(s.reference - 9000) < 100
        # ESTOP with --on-estop open: opens although commands keep asking to close
        lis.estop(True)
        spin_until(lis, lambda: emu.plant.motor_position < 300, 5, "opening on ESTOP", 15000)
        assert lis.states[-1].reference == 0
        # the open reference went out as the ESTOP was handled, not after the reply then in flight
        spin_until(lis, lambda: lis.counter("estop_immediate_writes") == 1, 3, "the immediate stop write")
        lis.estop(False)
        spin_until(lis, lambda: lis.states[-1].reference == 6000, 3, "following commands after release", 6000)
        lis.spin(0.3, command=6000)
        assert _rate(lis.states[-200:]) > 200  # the default 1 kHz cap; tools/bench_serial.py measures it
        # shutdown: --on-shutdown open
        os.killpg(drv.pid, signal.SIGTERM)
        assert drv.wait(timeout=5) == 0
        assert emu.records[-1].reference == 0
        spin_until(lis, lambda: emu.plant.motor_position < 400, 5, "the hand opening after shutdown")
        out = drv.stdout.read().decode()
        assert "Traceback" not in out and "shutdown: hand opened" in out
    finally:
        emu.close()


def test_driver_over_its_duty_cap_rests_and_says_so(tmp_path: Path, procs, lcm_url: str) -> None:
    """A loop over its share of a core rests out the window (DutyCap) and its heartbeat counts the rests
    as `rested`; it keeps following commands at the lower rate."""
    link = tmp_path / "hand"
    emu = Emulator(link)
    try:
        lis = Listener(lcm_url)
        procs.start(*DRIVER, "--port", str(link), "--max-duty", "0.01")  # 1 % of a core: below a 1 kHz loop
        lis.wait_states(20, 10)
        spin_until(lis, lambda: lis.counter("rested") > 0, 10, "a heartbeat counting rests", 7000)
        spin_until(lis, lambda: abs(lis.states[-1].position[0] - 7000) < 100, 10, "closing to 7000", 7000)
    finally:
        emu.close()


def test_driver_hold_on_estop_and_shutdown(tmp_path: Path, procs, lcm_url: str) -> None:
    link = tmp_path / "hand"
    emu = Emulator(link)
    try:
        lis = Listener(lcm_url)
        drv = procs.start(*DRIVER, "--port", str(link), "--on-estop", "hold", "--on-shutdown", "hold")
        lis.wait_states(20, 10)
        spin_until(lis, lambda: abs(emu.plant.motor_position - 9000) < 50, 5, "closing to 9000", 9000)
        lis.estop(True)
        lis.spin(0.5, command=15000)  # commands to close further are ignored while engaged
        s = lis.states[-1]
        assert abs(s.reference - 9000) < 100 and abs(emu.plant.motor_position - 9000) < 150
        lis.estop(False)
        spin_until(lis, lambda: abs(emu.plant.motor_position - 12000) < 50, 5, "closing to 12000", 12000)
        os.killpg(drv.pid, signal.SIGTERM)
        assert drv.wait(timeout=5) == 0
        held = emu.records[-1].reference
        assert abs(held - emu.plant.motor_position) < 150 and held > 11000  # held, not opened
    finally:
        emu.close()


def _rate(states: list[msgs.hand_state_t]) -> float:
    return (len(states) - 1) / max(1e-6, (states[-1].utime - states[0].utime) * 1e-6)


def test_driver_never_closes_beyond_position_above_hard_limit(tmp_path: Path, procs, lcm_url: str) -> None:
    link = tmp_path / "hand"
    emu = Emulator(link, contact="rigid")
    try:
        lis = Listener(lcm_url)
        procs.start(*DRIVER, "--port", str(link), "--hard-current-ma", "500", "--max-rate-hz", "0")
        lis.wait_states(20, 10)

        def over() -> list[SetInputsRecord]:
            return [r for r in emu.records if r.last_sent_current_ma is not None and r.last_sent_current_ma > 500]

        # keep asking to close fully on a rigid object
        spin_until(lis, lambda: len(over()) > 20, 10, "the current passing the hard limit", 19000)
        lis.spin(0.5, command=19000)
        # what the hand received: never more closed than the position it had just reported
        bad = [r for r in over() if r.reference > r.last_sent_position]
        assert not bad, f"closing references above the hard limit: {bad[:3]}"
        # what the driver reported agrees
        lvl2 = [s for s in lis.states if s.current_level == 2]
        assert lvl2 and all(s.reference <= s.position[0] for s in lvl2)
        # and it relieved the squeeze: the current hovers near the hard limit, not at the firmware's 750 mA
        recent = sorted(s.current_ma[0] for s in lis.states[-100:])
        assert recent[len(recent) // 2] < 650
        spin_until(lis, lambda: lis.counter("overcurrent_limited") > 0, 3, "heartbeat counter", 19000)
    finally:
        emu.close()


def test_driver_survives_emulator_restart(tmp_path: Path, procs, lcm_url: str) -> None:
    link = tmp_path / "hand"
    emu_args = ("-m", "gentlegrasp.sim.softhand_emulator", "--pty-link", str(link))
    emu = procs.start(*emu_args)
    lis = Listener(lcm_url)
    drv = procs.start(*DRIVER, "--port", str(link), "--retry-s", "0.1")
    lis.wait_states(50, 10)
    os.killpg(emu.pid, signal.SIGKILL)  # no clean exit: the link stays behind, stale
    emu.wait()
    lis.spin(0.5)
    n = len(lis.states)
    lis.spin(0.3)
    assert len(lis.states) == n, "HAND_STATE kept coming with the hand gone"
    assert drv.poll() is None
    procs.start(*emu_args)
    lis.wait_states(50, 10)  # reconnected: HAND_STATE resumes
    spin_until(lis, lambda: lis.counter("reconnects") >= 1, 3, "reconnects counter in the heartbeat")
    assert drv.poll() is None


def test_driver_missing_port_keeps_retrying_then_gives_up(tmp_path: Path, procs, lcm_url: str) -> None:
    lis = Listener(lcm_url)
    drv = procs.start(*DRIVER, "--port", str(tmp_path / "nothing"), "--retry-s", "0.1", "--give-up-s", "1.0")
    lis.spin(0.6)
    faults = [hb for hb in lis.beats if hb.name == "hand_driver" and hb.state == msgs.heartbeat_t.FAULT]
    assert faults and "cannot open" in faults[-1].detail
    assert drv.wait(timeout=5) == 1
    out = drv.stdout.read().decode()
    assert "Traceback" not in out and "giving up" in out


def test_driver_bad_config_clear_error(procs) -> None:
    p = procs.start(*DRIVER, "--port", "/dev/null", "--hand-model", "generic", "--hard-current-ma", "1600")
    out, _ = p.communicate(timeout=10)
    assert p.returncode == 2
    assert b"firmware limit" in out and b"Traceback" not in out


def test_driver_refuses_a_hand_whose_current_limit_is_below_its_hard_limit(tmp_path: Path, procs, lcm_url) -> None:
    """The hand reports its own current limit (400 mA here): with the hard limit at 500 mA the firmware would
    clamp first and the driver never see an over-current, so it refuses before activating."""
    link = tmp_path / "hand"
    emu = Emulator(link, current_limit_ma=400)
    try:
        drv = procs.start(*DRIVER, "--port", str(link))
        out, _ = drv.communicate(timeout=20)
        assert drv.returncode == 2 and not emu.plant.active
        assert b"firmware limit 400 mA" in out and b"not activated" in out and b"Traceback" not in out
    finally:
        emu.close()


# -- the driver against the real firmwares' behaviour -----------------------------------------------------


def test_driver_takes_the_closure_range_from_a_softhand_pro(tmp_path: Path, procs, lcm_url: str) -> None:
    """The SoftHand PRO firmware clamps at 16000: the driver reads that from GET_INFO (180 ms late here,
    near the 200 ms qbAPI allows) and never asks for more; no firmware watchdog is set."""
    link = tmp_path / "hand"
    emu = Emulator(link, model="softhand-pro", info_delay_s=0.18)
    try:
        lis = Listener(lcm_url)
        drv = procs.start(*DRIVER, "--port", str(link))
        lis.wait_states(20, 15)
        spin_until(lis, lambda: abs(lis.states[-1].position[0] - 16000) < 100, 8, "closing to the PRO's 16000", 19000)
        assert max(r.reference for r in emu.records) <= 16000  # the driver clipped, not only the firmware
        assert max(s.reference for s in lis.states) <= 16000
        assert emu.fw.commands[Cmd.SET_WATCHDOG] == 0  # not in this firmware: nothing may rely on it
        os.killpg(drv.pid, signal.SIGTERM)
        assert drv.wait(timeout=5) == 0
        out = drv.stdout.read().decode()
        assert "SoftHand PRO firmware" in out and "0..16000" in out and "1500 mA" in out, out[-2000:]
    finally:
        emu.close()


def test_driver_caps_the_range_with_max_ticks(tmp_path: Path, procs, lcm_url: str) -> None:
    link = tmp_path / "hand"
    emu = Emulator(link)
    try:
        lis = Listener(lcm_url)
        procs.start(*DRIVER, "--port", str(link), "--max-ticks", "12000")
        lis.wait_states(20, 15)
        spin_until(lis, lambda: abs(lis.states[-1].position[0] - 12000) < 100, 8, "closing to 12000", 19000)
        assert max(r.reference for r in emu.records) <= 12000
    finally:
        emu.close()


def test_driver_connects_to_a_slow_legacy_firmware(tmp_path: Path, procs, lcm_url: str) -> None:
    """Every framed reply 120 ms late (qbrobotics' tools allow 200 ms): the driver still connects and runs."""
    link = tmp_path / "hand"
    emu = Emulator(link, reply_delay_s=0.12)
    try:
        lis = Listener(lcm_url)
        drv = procs.start(*DRIVER, "--port", str(link), "--retry-s", "0.1")
        lis.wait_states(5, 20)
        assert emu.plant.active and lis.states[-1].active
        assert drv.poll() is None
    finally:
        emu.close()


def test_driver_confirms_activation_despite_the_stale_first_reply(tmp_path: Path, procs, lcm_url: str) -> None:
    """GET_ACTIVATE answers from the reference the firmware copies once per control cycle: right after
    ACTIVATE it says 'off'. With a slow cycle (20 Hz here) the driver must wait for the copy, not give up
    or switch the motor again (each ACTIVATE resets the reference to the position)."""
    link = tmp_path / "hand"
    emu = Emulator(link, rate_hz=20.0)
    try:
        lis = Listener(lcm_url)
        procs.start(*DRIVER, "--port", str(link))
        lis.wait_states(5, 20)
        assert emu.plant.active and lis.states[-1].active
        assert emu.fw.commands[Cmd.ACTIVATE] == 1, emu.fw.commands
    finally:
        emu.close()


class SilentInfoFirmware(Firmware):
    """A firmware whose GET_INFO text says nothing about its limits (another vendor's build)."""

    def info_text(self) -> str:
        return "qbrobotics device\r\n"


def test_driver_refuses_to_run_a_hand_whose_limits_it_does_not_know(tmp_path: Path, procs, lcm_url: str) -> None:
    link = tmp_path / "hand"
    emu = Emulator(link, firmware=SilentInfoFirmware)
    try:
        lis = Listener(lcm_url)
        drv = procs.start(*DRIVER, "--port", str(link))
        end = time.monotonic() + 15
        while drv.poll() is None and time.monotonic() < end:
            lis.spin(0.1, command=9000)
        assert drv.poll() == 2, "the driver ran a hand without knowing its closure range"
        assert not emu.plant.active and not emu.records and not lis.states
        out = drv.stdout.read().decode()
        assert "--hand-model" in out and "Traceback" not in out
    finally:
        emu.close()
    # with the model named, it runs
    emu = Emulator(link, firmware=SilentInfoFirmware)
    try:
        procs.start(*DRIVER, "--port", str(link), "--hand-model", "softhand-pro")
        lis.wait_states(5, 15)
        spin_until(lis, lambda: abs(lis.states[-1].position[0] - 16000) < 100, 8, "closing to 16000", 19000)
        assert max(r.reference for r in emu.records) <= 16000
    finally:
        emu.close()
