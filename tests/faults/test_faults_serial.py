"""The SoftHand serial link under faults: corrupted bytes both ways, dropped replies, the port unplugged
and plugged back in. The hand driver runs as a process against the firmware emulator in this test (so
the test sees every reference the driver writes); the test plays the controller (HAND_COMMAND 200 Hz).

Safe, here: the driver keeps running, never writes a reference it was not asked for (or its hold),
never publishes a measurement that jumps, counts what it dropped, and resumes after the replug.
"""

from __future__ import annotations

import random
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from faultlib import report

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.comms.channels import HAND_COMMAND, HAND_STATE, HEARTBEAT
from gentlegrasp.node.runtime import heartbeat_counters
from gentlegrasp.sim.plant import SoftHandPlant
from gentlegrasp.sim.softhand_emulator import Firmware, PtyServer, SetInputsRecord, make_contact

COMMAND = 9000


class NoisyFirmware(Firmware):
    """The emulator's firmware with a noisy cable: each byte either way is flipped with probability p,
    a reply is sometimes lost, and a burst of junk is sometimes injected."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.p = 0.0
        self.rng = random.Random(11)
        self.flipped = self.lost = self.junk = 0

    def _noise(self, data: bytes) -> bytes:
        if not self.p or not data:
            return data
        b = bytearray(data)
        for i in range(len(b)):
            if self.rng.random() < self.p:
                b[i] ^= self.rng.randrange(1, 256)
                self.flipped += 1
        return bytes(b)

    def feed(self, data: bytes) -> bytes:
        reply = super().feed(self._noise(data))
        if self.p and reply:
            if self.rng.random() < self.p * 4:
                self.lost += 1
                return b""
            if self.rng.random() < self.p * 4:
                self.junk += 1
                reply = b"::" + self.rng.randbytes(6) + reply
        return self._noise(reply)


class Rig:
    def __init__(self, link: Path, url: str) -> None:
        self.link = link
        self.plant = SoftHandPlant(contact=make_contact("soft"))
        self.records: list[SetInputsRecord] = []
        self.fw = NoisyFirmware(self.plant, record=self.records.append, clock=time.monotonic)
        self.server: PtyServer | None = PtyServer(self.fw, link)
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        self.bus = Bus(url)
        self.states: list[tuple[float, msgs.hand_state_t]] = []
        self.beats: list[msgs.heartbeat_t] = []
        self.bus.subscribe(HAND_STATE, msgs.hand_state_t, lambda m, c, t: self.states.append((time.monotonic(), m)),
                           queue=5000)
        self.bus.subscribe(HEARTBEAT, msgs.heartbeat_t, lambda m, c, t: self.beats.append(m))

    def _run(self) -> None:
        dt = 0.001
        nxt = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            with self.lock:
                srv = self.server
                if now >= nxt:
                    self.plant.step(dt)
                    self.fw.poll()
                    nxt = max(nxt + dt, now - 0.05)
                if srv is not None:
                    srv.service(0.0)
            time.sleep(0.0002 if srv is not None else 0.001)

    def unplug(self) -> None:
        with self.lock:
            assert self.server is not None
            self.server.close()
            self.server = None

    def plug(self) -> None:
        with self.lock:
            self.server = PtyServer(self.fw, self.link)  # the same hand, a new device node

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        nxt = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= nxt:
                nxt = time.monotonic() + 0.005
                c = msgs.hand_command_t()
                c.utime, c.reference, c.activate, c.tactile_utime = now_utime(), COMMAND, True, now_utime()
                self.bus.publish(HAND_COMMAND, c)
            self.bus.handle(0.002)

    def counter(self, name: str) -> int:
        for hb in reversed(self.beats):
            if hb.name == "hand_driver":
                return heartbeat_counters(hb).get(name, -1)
        return -1

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)
        if self.server is not None:
            self.server.close()


def _window(states, t0: float, t1: float):  # noqa: ANN001, ANN202
    return [m for t, m in states if t0 <= t < t1]


@pytest.mark.system
@pytest.mark.timeout(180)
def test_driver_under_corruption_and_unplug(tmp_path: Path, lcm_url: str, procs) -> None:
    link = tmp_path / "softhand"
    rig = Rig(link, lcm_url)
    try:
        drv = procs.start("-m", "procs.hand_driver", "--port", str(link), "--retry-s", "0.1", "--log-level", "WARNING")
        end = time.monotonic() + 60
        while not (rig.states and abs(rig.states[-1][1].position[0] - COMMAND) < 100):
            assert time.monotonic() < end and drv.poll() is None, "the driver never closed the hand to 9000"
            rig.spin(0.05)
        t_clean = time.monotonic()
        rig.spin(1.0)
        clean = _window(rig.states, t_clean, time.monotonic())
        # 1. corrupted bytes both ways, lost replies, junk (0.1 % of bytes, a very noisy cable: ~2 % of round
        #    trips fail, each costing the 30 ms reply timeout)
        bad0, to0 = rig.counter("bad_frames"), rig.counter("timeouts")
        rig.fw.p = 0.001
        t_noise = time.monotonic()
        n_rec = len(rig.records)
        rig.spin(4.0)
        rig.fw.p = 0.0
        noisy = _window(rig.states, t_noise, time.monotonic())
        noisy_records = rig.records[n_rec:]
        rig.spin(1.0)
        assert drv.poll() is None, "the driver died on corrupted bytes"
        # 2. unplugged for 1.5 s, then the same hand on a new device node
        rig.unplug()
        t_unplug = time.monotonic()
        rig.spin(1.5)
        during = _window(rig.states, t_unplug + 0.3, time.monotonic())
        rig.plug()
        t_plug = time.monotonic()
        end = time.monotonic() + 30
        while not _window(rig.states, t_plug, time.monotonic() + 1):
            assert time.monotonic() < end and drv.poll() is None, "the driver did not come back after the replug"
            rig.spin(0.05)
        back_s = next(t for t, _m in rig.states if t >= t_plug) - t_plug
        rig.spin(1.0)
        after = _window(rig.states, t_plug, time.monotonic())
        assert drv.poll() is None
        # -- checks ------------------------------------------------------------------------------------
        pos = np.array([m.position[0] for m in noisy])
        assert len(noisy) > 0.1 * len(clean) * 4, f"HAND_STATE rate fell to {len(noisy) / 4:.0f}/s from {len(clean)}/s"
        assert np.abs(np.diff(pos)).max() < 500, "a corrupted measurement got through (the position jumped)"
        refs = [r.reference for r in noisy_records]
        assert refs and max(refs) <= COMMAND and min(refs) >= 0, (min(refs), max(refs))
        assert rig.counter("bad_frames") + rig.counter("timeouts") > bad0 + to0, "no corruption was counted"
        assert not during, "HAND_STATE kept coming with the port unplugged"
        assert rig.counter("reconnects") >= 1
        assert all(m.reference <= COMMAND for m in after)
        assert any(b.name == "hand_driver" and b.state == msgs.heartbeat_t.FAULT and "link lost" in b.detail
                   for b in rig.beats)
        report("serial", clean_hz=len(clean), noisy_hz=round(len(noisy) / 4, 1), flipped=rig.fw.flipped,
               lost_replies=rig.fw.lost, junk=rig.fw.junk, bad_frames=rig.counter("bad_frames"),
               timeouts=rig.counter("timeouts"), firmware_bad_checksum=rig.fw.bad_checksum,
               replug_to_first_state_s=round(back_s, 3),
               reconnects=rig.counter("reconnects"))
    finally:
        rig.close()
