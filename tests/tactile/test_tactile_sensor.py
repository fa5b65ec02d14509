"""The tactile sensor: its pure logic (reference, frame checks, faults) and the process
procs/tactile_sensor.py with a simulated TacTip fed over SIM_CONTACT."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.node.runtime import heartbeat_counters
from gentlegrasp.sim.camera import sim_preprocess_config
from gentlegrasp.sim.tactip import NO_CONTACT, Contact, TacTipRenderer
from gentlegrasp.tactile.sensor import (
    HEALTH_DEGRADED,
    HEALTH_FAULT,
    HEALTH_OK,
    HEALTH_STARTING,
    SensorConfig,
    TactileSensor,
)
from gentlegrasp.vision.camera import Preprocess

SCRIPT = ("-m", "procs.tactile_sensor")
ROOT = Path(__file__).resolve().parents[2]

# -- pure logic ----------------------------------------------------------------------------------------

R = TacTipRenderer()
PP = Preprocess(sim_preprocess_config(R.config, size=96))


class Cam:
    """Frames of the simulated tip at a chosen contact, with a clock at 30 Hz."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.t = 0.0
        self.utime = 1_000_000

    def frame(self, contact: Contact = NO_CONTACT, lights: bool = True) -> tuple[np.ndarray, int, float]:
        self.t += 1 / 30
        self.utime += 33_333
        return PP(R.render(contact, self.rng, lights=lights)), self.utime, self.t


def test_reference_from_first_frames_then_readings() -> None:
    s, cam = TactileSensor(), Cam()
    for _ in range(4):
        assert s.on_frame(*cam.frame()) is None
        assert s.health == HEALTH_STARTING
    img, ut, t = cam.frame()
    r = s.on_frame(img, ut, t)  # the fifth frame completes the reference and is measured against it
    assert r is not None and s.health == HEALTH_OK and s.reference_utime == ut
    assert 0 < r.deformation < 0.05 and not r.contact and r.utime == ut
    r = s.on_frame(*cam.frame(Contact(2.5)))
    assert r.contact and r.deformation > 0.3 and r.ssim == pytest.approx(1 - r.deformation)
    assert s.counters["references"] == 1 and s.counters["readings"] == 2


def test_moving_reference_is_retaken() -> None:
    s, cam = TactileSensor(SensorConfig(reference_tries=2)), Cam()
    for d in (0.0, 0.5, 1.0, 1.5, 2.0):  # pressing while the reference is taken
        s.on_frame(*cam.frame(Contact(d)))
    assert s.deformation is None and "not still" in s.detail
    for d in (2.0, 2.2, 2.4, 2.6, 2.8):  # still moving: the second try is kept but flagged
        r = s.on_frame(*cam.frame(Contact(d)))
    assert r is not None and s.health == HEALTH_DEGRADED and "while moving" in s.detail
    s.request_reference()
    for _ in range(5):
        r = s.on_frame(*cam.frame())
    assert s.health == HEALTH_OK and s.counters["moving_references"] == 1 and r.deformation < 0.05


def test_rereference_keeps_readings_going() -> None:
    s, cam = TactileSensor(), Cam(1)
    for _ in range(5):
        s.on_frame(*cam.frame())
    first_ref = s.reference_utime
    s.request_reference()
    readings = [s.on_frame(*cam.frame(Contact(1.5))) for _ in range(5)]
    assert all(r is not None for r in readings)  # no gap while the new reference is collected
    assert readings[0].deformation > 0.1 and readings[0].reference_utime == first_ref
    assert readings[-1].reference_utime > first_ref and readings[-1].deformation < 0.05
    assert not s.collecting and s.detail == ""


def test_identical_frames_are_stale_then_frozen() -> None:
    s, cam = TactileSensor(SensorConfig(frozen_frames=4)), Cam(2)
    for _ in range(5):
        s.on_frame(*cam.frame())
    img, ut, t = cam.frame(Contact(1.0))
    assert s.on_frame(img, ut, t) is not None
    assert s.on_frame(img.copy(), ut + 33_333, t + 0.033) is None  # never a reading from a repeated frame
    assert s.health == HEALTH_DEGRADED
    s.on_frame(img.copy(), ut + 66_666, t + 0.066)
    s.on_frame(img.copy(), ut + 99_999, t + 0.1)
    assert s.health == HEALTH_FAULT and "frozen" in s.detail
    assert s.counters["frozen"] == 1
    assert s.on_frame(*cam.frame()) is not None and s.health == HEALTH_OK  # live again


def test_dark_frame_is_a_fault_not_a_squeeze() -> None:
    s, cam = TactileSensor(), Cam(3)
    for _ in range(5):
        s.on_frame(*cam.frame())
    assert s.on_frame(*cam.frame(lights=False)) is None
    assert s.health == HEALTH_FAULT and "dark" in s.detail
    assert s.on_frame(*cam.frame()) is not None and s.health == HEALTH_OK


def test_lost_camera_and_recovery() -> None:
    cfg = SensorConfig(frame_timeout_s=0.5)
    s, cam = TactileSensor(cfg), Cam(4)
    for _ in range(6):
        s.on_frame(*cam.frame())
    t = cam.t
    ref_utime = s.reference_utime
    s.on_idle(t + 0.05)
    assert s.health == HEALTH_OK
    s.on_idle(t + 0.2)  # more than 3 periods
    assert s.health == HEALTH_DEGRADED and "late" in s.detail
    s.on_idle(t + 0.6)
    assert s.health == HEALTH_FAULT and "lost" in s.detail
    s.on_idle(t + 0.9)
    assert s.counters["lost"] == 1  # one loss, however long
    cam.t = t + 1.0
    assert s.on_frame(*cam.frame()) is not None and s.health == HEALTH_OK
    assert s.reference_utime == ref_utime and s.counters["references"] == 1  # the old reference is kept


def test_no_camera_at_start_is_lost() -> None:
    s = TactileSensor(SensorConfig(frame_timeout_s=0.3))
    s.on_idle(10.0)
    s.on_idle(10.4)
    assert s.health == HEALTH_FAULT


def test_bad_sensor_config() -> None:
    with pytest.raises(ValueError, match="threshold"):
        TactileSensor(SensorConfig(threshold=1.5))
    with pytest.raises(ValueError):
        TactileSensor(SensorConfig(reference_frames=0))


# -- the process ---------------------------------------------------------------------------------------

class Rig:
    """A test's side of the bus: feeds SIM_CONTACT at 100 Hz, records the sensor's output."""

    def __init__(self, url: str, finger: str = "index") -> None:
        self.bus = Bus(url)
        self.finger = finger
        self.index = channels.FINGERS.index(finger)
        self.lock = threading.RLock()
        self.states: list[tuple[float, msgs.tactile_state_t]] = []
        self.heartbeats: list[msgs.heartbeat_t] = []
        self.previews: list[msgs.tactile_preview_t] = []
        self.depth = 0.0
        self.bus.subscribe(channels.tactile_channel(finger), msgs.tactile_state_t, self._on_state, queue=300)
        self.bus.subscribe(channels.HEARTBEAT, msgs.heartbeat_t, self._on_hb, queue=100)
        self.bus.subscribe(channels.preview_channel(finger), msgs.tactile_preview_t, self._on_preview)
        self._stop = threading.Event()
        self.bus.start_thread()
        self._feeder = threading.Thread(target=self._feed, daemon=True)
        self._feeder.start()

    def _on_state(self, m, _ch, _r) -> None:
        with self.lock:
            self.states.append((time.monotonic(), m))

    def _on_hb(self, m, _ch, _r) -> None:
        if m.name == f"tactile_{self.finger}":
            with self.lock:
                self.heartbeats.append(m)

    def _on_preview(self, m, _ch, _r) -> None:
        with self.lock:
            self.previews.append(m)

    def _feed(self) -> None:
        while not self._stop.wait(0.01):
            m = msgs.sim_contact_t()
            m.utime = now_utime()
            m.fingers = [msgs.sim_finger_contact_t() for _ in range(5)]
            f = m.fingers[self.index]
            f.in_contact = self.depth > 0
            f.indentation_mm = self.depth
            self.bus.publish(channels.SIM_CONTACT, m)

    def wait_for(self, pred, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                got = pred()
            if got:
                return got
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {what}; last heartbeat: {self.last_hb_text()}")

    def last_hb_text(self) -> str:
        with self.lock:
            hb = self.heartbeats[-1] if self.heartbeats else None
        return "none" if hb is None else f"state {hb.state} {hb.detail!r}"

    def since(self, t: float) -> list[msgs.tactile_state_t]:
        with self.lock:
            return [m for (tm, m) in self.states if tm >= t]

    def publish_event(self, detail: str) -> None:
        e = msgs.sim_event_t()
        e.utime, e.kind, e.object_id, e.detail = now_utime(), "camera_fault", 0, detail
        self.bus.publish(channels.SIM_EVENT, e)

    def close(self) -> None:
        self._stop.set()
        self._feeder.join(timeout=1)
        self.bus.close()


@pytest.fixture
def rig(lcm_url):
    r = Rig(lcm_url)
    yield r
    r.close()


def start_sensor(procs, *extra: str):
    return procs.start(*SCRIPT, "--finger", "index", "--seed", "3", "--log-level", "WARNING", *extra)


def test_process_rate_and_scripted_indentation(procs, rig) -> None:
    p = start_sensor(procs)
    rig.wait_for(lambda: len(rig.states) >= 10, 30.0, "first readings")
    # rate: capture utimes over 3 s (a second window if a loaded machine stalled the first: a wrong
    # rate fails both)
    rates = []
    for _ in range(2):
        t0 = time.monotonic()
        time.sleep(3.0)
        window = rig.since(t0)
        ut = [m.utime for m in window]
        rates.append((len(ut) - 1) / ((ut[-1] - ut[0]) * 1e-6))
        if 29.0 <= rates[-1] <= 31.0:
            break
    assert 29.0 <= rates[-1] <= 31.0, rates
    seqs = [m.seq for m in window]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # +1 per published frame
    m = window[-1]
    assert m.finger == 1 and 0 < m.deformation < 0.05 and not m.contact
    assert m.reference_utime > 0 and m.reference_utime <= window[0].utime
    assert 0 < m.processing_us < 100_000 and m.ssim == pytest.approx(1 - m.deformation)
    # scripted indentation: Delta follows it up and back down
    means = {}
    for depth in (0.0, 0.4, 1.0, 2.5, 1.0, 0.0):
        rig.depth = depth
        time.sleep(0.25)  # SIM_CONTACT -> next frames
        t = time.monotonic()
        rig.wait_for(lambda t=t: len(rig.since(t)) >= 6, 3.0, f"frames at {depth} mm")
        vals = [m.deformation for m in rig.since(t)]
        means.setdefault(depth, []).append(float(np.mean(vals)))
    up = [means[d][0] for d in (0.0, 0.4, 1.0, 2.5)]
    assert np.all(np.diff(up) > 0), means
    assert means[2.5][0] > 0.4 and means[0.0][0] < 0.02
    assert means[1.0][1] == pytest.approx(means[1.0][0], abs=0.02)  # same depth, same Delta
    assert means[0.0][1] < 0.02  # back to untouched
    assert any(m.contact for m in rig.since(0)) and rig.previews  # contact flagged; previews at ~2 Hz
    pv = rig.previews[-1]
    assert pv.finger == 1 and pv.size == len(pv.data) > 0 and pv.data[:4] == b"\x89PNG"
    assert p.poll() is None


def test_process_camera_lost_and_back(procs, rig) -> None:
    p = start_sensor(procs)
    rig.wait_for(lambda: rig.heartbeats and rig.heartbeats[-1].state == msgs.heartbeat_t.OK, 30.0, "OK")
    rig.publish_event("index disconnected")
    hb = rig.wait_for(lambda: next((h for h in rig.heartbeats if h.state == msgs.heartbeat_t.FAULT), None),
                      3.0, "FAULT heartbeat")
    assert "lost" in hb.detail and "disconnected" in hb.detail
    t_fault = time.monotonic()
    time.sleep(0.6)
    assert not rig.since(t_fault + 0.1), "nothing is published while the camera is gone"
    assert p.poll() is None
    rig.publish_event("all none")  # the camera comes back
    t_back = time.monotonic()
    rig.wait_for(lambda: len(rig.since(t_back)) >= 10, 5.0, "readings after recovery")
    rig.wait_for(lambda: rig.heartbeats[-1].state == msgs.heartbeat_t.OK, 3.0, "OK again")
    counters = heartbeat_counters(rig.heartbeats[-1])
    assert counters["lost"] >= 1 and counters["reconnects"] >= 1
    assert rig.since(t_back)[-1].deformation < 0.05  # the same reference still fits
    assert p.poll() is None


def test_process_frozen_and_dark_camera(procs, rig) -> None:
    start_sensor(procs, "--sim-fault", "frozen@1.5+0.8", "--sim-fault", "dark@3+0.5")
    hb = rig.wait_for(lambda: next((h for h in rig.heartbeats if "frozen" in h.detail), None), 20.0, "frozen")
    assert hb.state == msgs.heartbeat_t.FAULT
    t = time.monotonic()
    time.sleep(0.3)
    assert not rig.since(t), "a frozen camera's frames are not published"
    hb = rig.wait_for(lambda: next((h for h in rig.heartbeats if "dark" in h.detail), None), 6.0, "dark")
    assert hb.state == msgs.heartbeat_t.FAULT
    t = time.monotonic()
    rig.wait_for(lambda: len(rig.since(t)) >= 5, 5.0, "readings after the faults")
    assert all(m.deformation < 0.05 for m in rig.since(t))


def test_process_rereference(procs, rig, lcm_url) -> None:
    start_sensor(procs)
    rig.wait_for(lambda: len(rig.states) >= 5, 30.0, "first readings")
    first_ref = rig.states[-1][1].reference_utime
    rig.depth = 1.5
    time.sleep(0.4)
    assert rig.states[-1][1].deformation > 0.2
    r = msgs.tactile_rereference_t()
    r.utime, r.finger = now_utime(), 3  # another finger: ignored
    rig.bus.publish(channels.TACTILE_REREFERENCE, r)
    time.sleep(0.5)
    assert rig.states[-1][1].reference_utime == first_ref
    r.finger = -1  # all fingers
    rig.bus.publish(channels.TACTILE_REREFERENCE, r)
    m = rig.wait_for(lambda: rig.states[-1][1] if rig.states[-1][1].reference_utime != first_ref else None,
                     3.0, "new reference")
    assert m.reference_utime > first_ref and m.deformation < 0.05  # the pressed tip is the new zero


@pytest.mark.parametrize("args,message", [
    (["--crop", "1,2,3"], "--crop"),
    (["--rate", "0"], "--rate"),
    (["--sim-fault", "melted@1"], "--sim-fault"),
    (["--source", "opencv", "--device", "/nonexistent/video9"], "no such device"),
    (["--source", "opencv", "--device", "/dev/video0", "--exposure", "-7"], "DirectShow"),
    (["--source", "opencv", "--device", "/dev/video0", "--white-balance", "20"], "white balance"),
    (["--threshold", "2"], "threshold"),
])
def test_bad_config_is_a_clear_error(procs, args, message) -> None:
    p = start_sensor(procs, *args)
    out, _ = p.communicate(timeout=60)
    text = out.decode()
    assert p.returncode == 2, text
    assert message in text and "Traceback" not in text


def test_clean_exit_on_signal(procs, rig) -> None:
    p = start_sensor(procs)
    rig.wait_for(lambda: len(rig.states) >= 3, 30.0, "readings")
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=5) == 0
    assert rig.wait_for(lambda: rig.heartbeats[-1].state == msgs.heartbeat_t.STOPPING, 2.0, "STOPPING")


def test_process_publishes_the_pin_field_of_the_same_frames(procs, rig) -> None:
    """TACTILE_SHEAR_<FINGER>: one tactile_shear_t per published frame, same capture utime; pins measured
    only while the frame reads contact."""
    shear: list = []
    rig.bus.subscribe(channels.shear_channel("index"), msgs.tactile_shear_t,
                      lambda m, _c, _r: shear.append(m), queue=300)
    start_sensor(procs)
    rig.wait_for(lambda: len(rig.states) >= 10 and len(shear) >= 10, 30.0, "first readings")
    assert all(m.pressed == 0 and not m.slip for m in shear)  # untouched: nothing measured
    rig.depth = 2.5
    rig.wait_for(lambda: any(m.pressed > 50 for m in shear[-5:]), 5.0, "pins pressed at 2.5 mm")
    time.sleep(0.3)
    with rig.lock:
        states = {m.utime: m for _t, m in rig.states}
    pressed = [m for m in shear if m.pressed]
    assert len(pressed) >= 5 and all(m.utime in states and states[m.utime].contact for m in pressed)
    last = pressed[-1]
    assert last.finger == 1 and last.pins > 150 and last.reference_utime == states[last.utime].reference_utime
    assert last.shear_x ** 2 + last.shear_y ** 2 < 0.1 ** 2  # a still press: no shear
    assert not any(m.slip for m in pressed[2:])
    seqs = [m.seq for m in shear]
    assert seqs == sorted(seqs) and {m.seq for m in shear} <= {m.seq for _t, m in rig.states}
