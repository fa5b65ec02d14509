#!/usr/bin/env python3
"""Regenerate the grasp controller's replay fixtures (tests/fixtures/*.mcap, < 1 MB each).

    tools/netns.sh python tools/make_fixtures.py                 # the three grasp fixtures below
    tools/netns.sh python tools/make_fixtures.py --only node     # grasp_node.mcap alone
    python tools/make_fixtures.py --only offline                 # no bus needed
    tools/netns.sh python tools/make_fixtures.py --record-bus --seconds 5 --out tests/fixtures/grasp_system.mcap
    python tools/make_fixtures.py --scene-from logs/sim-RUN.mcap --start 8.5 --seconds 2

Fixtures:
- grasp_offline.mcap: the pure controller closed around the SoftHand plant in simulated time (1 kHz
  controller, five 30 Hz tactile sensors with capture latency). Regenerates bit for bit.
- grasp_process.mcap: procs/grasp_controller.py running on the bus against BusRig (this script plays
  the hand driver from the plant model and the five tactile sensors), recorded off the bus. The
  scenario exercises every mode, a contact, a stale sensor, an e-stop.
- handover_scene.mcap (--scene-from LOG): a window of a recorded simulated run (default from 8.5 s
  after its first message, 2 s: the grasp, with the operator's hand, markers, object, fingertip
  previews, plots and process health), every message byte for byte except the channels the
  Foxglove views do not read (HAND_COMMAND, SIM_CONTACT), for the Foxglove bridge's and views' tests
  and tools/render_scene.py.
- grasp_node.mcap: the same process against BusRig with every input channel recorded too (TACTILE_*,
  HAND_STATE, GRASP_REQUEST, ESTOP), through a scenario of bad inputs for the controller's input rules:
  frames and a hand state from the future, an old frame arriving late, a frame claiming another finger, a
  NaN deformation, an unknown mode and an out-of-range setpoint, a sensor re-referenced during the grasp,
  an ESTOP; then a new grasp. tests/grasp/test_node_replay.py drives the controller node with it.
- grasp_slip_offline.mcap: the slip-aware controller (gentlegrasp.grasp.slip) closed around the same
  plant, with scripted shear readings: a load that comes onto the tips (and presses their Δ up), an
  incipient-slip flag, a finger whose shear goes stale; GRASP_STATE and GRASP_SLIP_STATE of every cycle.
  Regenerates bit for bit.
- --record-bus: record GRASP_STATE (and GRASP_SLIP_STATE, HAND_COMMAND, GRASP_REQUEST, ESTOP) of a system that is
  already running (e.g. the full simulated system under launch.py), for N seconds. Start it before the
  grasp so the recording contains a cycle to resume from (an OPEN/RELEASE cycle).

The controller settings used are stored in the file's metadata (grasp_controller_config) so that
tools/replay_check.py replays with the same ones.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.grasp.control import (
    GRASP,
    HOLD,
    OPEN,
    RELEASE,
    ControlInputs,
    ControllerConfig,
    GraspController,
    state_message,
)
from gentlegrasp.grasp.slip import ShearInput, SlipConfig, SlipController, slip_state_message
from gentlegrasp.logs import LogWriter
from gentlegrasp.sim.plant import ScriptedObject, SoftHandPlant

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = ROOT / "tests" / "fixtures"
META_CONFIG_KEY = "grasp_controller_config"
RECORDED = (channels.GRASP_STATE, channels.GRASP_SLIP_STATE, channels.HAND_COMMAND, channels.GRASP_REQUEST,
            channels.ESTOP)
SLIP_META_KEY = "slip_controller_config"
FRAME_US = 33_333  # 30 Hz tactile frames
CAPTURE_LATENCY_US = 15_000  # capture to publish (camera + SSIM), as the sensors report it

# The scenario: (seconds from start, action, argument)
SCENARIO: tuple[tuple[float, str, object], ...] = (
    (0.30, "mode", GRASP),
    (2.40, "drop_finger", 2),  # the middle finger's sensor goes silent: stale -> hold
    (2.65, "restore_finger", 2),
    (2.90, "estop", True),
    (3.05, "estop", False),
    (3.30, "mode", HOLD),
    (3.60, "mode", RELEASE),
)
DURATION_S = 4.2

# The input rules' scenario (grasp_node.mcap): (seconds from start, action, argument)
NODE_SCENARIO: tuple[tuple[float, str, object], ...] = (
    (0.30, "mode", GRASP),  # inside the controller's request wait
    (0.70, "future_frame", 4),  # a frame 60 s ahead (a host clock ahead): never stored
    (0.80, "future_hand", 0),  # a hand state 5 s ahead
    (0.90, "late_frame", 0),  # an older frame arriving after a newer one
    (1.00, "wrong_finger", 2),  # on TACTILE_MIDDLE, claiming to be the index finger
    (1.10, "nan_frame", 3),
    (1.20, "bad_mode", 9),
    (1.30, "bad_setpoint", 1.7),
    (1.50, "rereference", 1),  # the index sensor retakes its reference mid-grasp: held as missing
    (2.20, "estop", True),
    (2.35, "estop", False),
    (2.60, "mode", RELEASE),  # the grasp ends: the new reference counts again
    (2.90, "mode", GRASP),
)
NODE_DURATION_S = 3.4
NODE_RATE_HZ = 500.0
NODE_RECORDED = (*channels.TACTILE_CHANNELS, channels.HAND_STATE, channels.GRASP_REQUEST, channels.ESTOP,
                 channels.GRASP_STATE, channels.HAND_COMMAND)


def default_object() -> ScriptedObject:
    return ScriptedObject((0.45, 0.5, 0.5, 0.52, 0.55), stiffness_n_per_mm=2.0)


def force_to_deformation(force_n: float, f0: float = 3.0) -> float:
    """Monotone stand-in for the TacTip's SSIM deformation: Delta = 1 - exp(-F / f0)."""
    return 1.0 - math.exp(-max(float(force_n), 0.0) / f0)


def config_meta(cfg: ControllerConfig) -> dict[str, str]:
    return {META_CONFIG_KEY: json.dumps(asdict(cfg), sort_keys=True)}


# -- offline: pure controller + plant in simulated time ----------------------------------------------
def simulate_offline(cfg: ControllerConfig, seconds: float = DURATION_S, t0: int = 1_700_000_000_000_000):
    """grasp_state_t of every cycle of the scenario, controller at 1 kHz in simulated time."""
    plant = SoftHandPlant(contact=default_object())
    plant.activate(True)
    ctl = GraspController(cfg)
    defs, tut = [0.0] * 5, [0] * 5
    next_frame = [t0 + i * 6_000 for i in range(5)]
    in_flight: list[tuple[int, int, float, int]] = []
    silent: set[int] = set()
    mode, estop = OPEN, False
    script = list(SCENARIO)
    out = []
    for k in range(int(seconds * 1000)):
        now = t0 + k * 1000
        while script and now - t0 >= script[0][0] * 1e6:
            _, action, arg = script.pop(0)
            if action == "mode":
                mode = int(arg)
            elif action == "estop":
                estop = bool(arg)
            elif action == "drop_finger":
                silent.add(int(arg))
            elif action == "restore_finger":
                silent.discard(int(arg))
        for i in range(5):
            if now >= next_frame[i]:
                if i not in silent:
                    d = force_to_deformation(plant.finger_force[i])
                    in_flight.append((next_frame[i] + CAPTURE_LATENCY_US, i, d, next_frame[i]))
                next_frame[i] += FRAME_US
        for item in [f for f in in_flight if f[0] <= now]:
            in_flight.remove(item)
            defs[item[1]], tut[item[1]] = item[2], item[3]
        enc, cur = plant.encoders(), plant.currents_ma()
        x = ControlInputs(now, tuple(defs), tuple(tut), float(enc[0]), now - 700, cur[0], mode, None, estop)
        y = ctl.step(x)
        if y.initialized:
            plant.set_reference(y.reference)
        plant.step(1e-3)
        out.append(state_message(x, y, seq=k, loop_period_us=1000.0))
    return out


# The slip scenario: GRASP at 0.3 s, settled by ~1.5 s; then (s, what) ...
SLIP_DURATION_S = 4.6
SLIP_LOAD = (2.7, 3.3, 0.70)  # a load comes on from 2.7 s, its shear reaching 0.7 pitch at 3.3 s, then held
SLIP_FLAG = (3.0, 3.1, 1)  # the index finger flags incipient slip
SLIP_STALE = (3.5, 3.65, 3)  # the ring finger's shear readings stop coming (the layer goes blind)
SLIP_RELEASE_S = 3.9


def simulate_offline_slip(cfg: ControllerConfig, slip: SlipConfig, seconds: float = SLIP_DURATION_S,
                          t0: int = 1_700_000_000_000_000):
    """(grasp_state_t, grasp_slip_state_t) of every cycle of the slip scenario, 1 kHz in simulated time.
    The shear readings are scripted (fingers in contact: a small no-load bias, plus the load's shear);
    the load also presses each loaded tip's Δ up, as the weight does when the hand turns."""
    plant = SoftHandPlant(contact=default_object())
    plant.activate(True)
    ctl = SlipController(cfg, slip)
    defs, tut = [0.0] * 5, [0] * 5
    shear = [ShearInput()] * 5
    next_frame = [t0 + i * 6_000 for i in range(5)]
    in_flight: list[tuple[int, int, float, int, ShearInput]] = []
    mode = OPEN
    out, out_slip = [], []
    for k in range(int(seconds * 1000)):
        now = t0 + k * 1000
        t = (now - t0) * 1e-6
        mode = RELEASE if t >= SLIP_RELEASE_S else (GRASP if t >= 0.3 else OPEN)
        a, b, top = SLIP_LOAD
        load = 0.0 if t < a else top * min(1.0, (t - a) / (b - a))
        for i in range(5):
            if now >= next_frame[i]:
                d = force_to_deformation(plant.finger_force[i])
                touching = d > cfg.contact_threshold
                if touching:
                    d = min(0.95, d + 0.25 * load)  # the load presses the tip too
                flag = SLIP_FLAG[2] == i and SLIP_FLAG[0] <= t < SLIP_FLAG[1]
                sh = ShearInput(next_frame[i], 0.03 + load if touching else 0.0, -0.01 if touching else 0.0,
                                120 if touching else 0, flag and touching)
                stale = SLIP_STALE[2] == i and SLIP_STALE[0] <= t < SLIP_STALE[1]
                in_flight.append((next_frame[i] + CAPTURE_LATENCY_US, i, d, next_frame[i], None if stale else sh))
                next_frame[i] += FRAME_US
        for item in [f for f in in_flight if f[0] <= now]:
            in_flight.remove(item)
            defs[item[1]], tut[item[1]] = item[2], item[3]
            if item[4] is not None:
                shear[item[1]] = item[4]
        enc, cur = plant.encoders(), plant.currents_ma()
        x = ControlInputs(now, tuple(defs), tuple(tut), float(enc[0]), now - 700, cur[0], mode, None, False)
        sh_in = tuple(shear)
        y = ctl.step(x, sh_in)
        if y.initialized:
            plant.set_reference(y.reference)
        plant.step(1e-3)
        out.append(state_message(x, y, seq=k, loop_period_us=1000.0))
        out_slip.append(slip_state_message(x, sh_in, ctl.last, seq=k))
    return out, out_slip


def write_slip_states(path: Path, states, slip_states, cfg: ControllerConfig, slip: SlipConfig) -> None:
    if path.exists():
        path.unlink()
    info = {**config_meta(cfg), SLIP_META_KEY: json.dumps(asdict(slip), sort_keys=True)}
    with LogWriter(path, info=info) as w:
        for m, sm in zip(states, slip_states, strict=True):
            w.write(channels.GRASP_STATE, m.encode(), m.utime * 1000)
            w.write(channels.GRASP_SLIP_STATE, sm.encode(), sm.utime * 1000)


def write_states(path: Path, states, cfg: ControllerConfig) -> None:
    if path.exists():
        path.unlink()
    with LogWriter(path, info=config_meta(cfg)) as w:
        for m in states:
            w.write(channels.GRASP_STATE, m.encode(), m.utime * 1000)


# -- on the bus: the controller process against a plant-backed rig -----------------------------------
class BusRig:
    """Plays the hand driver (plant model, HAND_STATE at hand_hz, applies HAND_COMMAND) and five
    tactile sensors (30 Hz, staggered, capture utime = publish time - capture latency) on a bus."""

    def __init__(self, bus: Bus, obj=None, hand_hz: float = 500.0) -> None:
        self.bus = bus
        self.plant = SoftHandPlant(contact=obj if obj is not None else default_object())
        self.plant.activate(True)
        self.hand_period_us = int(1e6 / hand_hz)
        self.silent: set[int] = set()
        self.cmd_utime = 0
        self.cmd_tactile_utime = 0
        self.seq = 0
        self.tactile_seq = [0] * 5
        self.last_frame_utime = [0] * 5
        self.commands = 0
        self.states_seen: list = []
        self._last = time.perf_counter()
        start = now_utime()
        self.reference_utime = [start] * 5  # each sensor took its reference when the rig started
        self._next_hand = start
        self._next_frame = [start + i * 6_000 for i in range(5)]
        bus.subscribe(channels.HAND_COMMAND, msgs.hand_command_t, self._on_command, queue=1000)

    def _on_command(self, msg, _ch: str, _recv: int) -> None:
        self.plant.set_reference(msg.reference)
        self.cmd_utime, self.cmd_tactile_utime = msg.utime, msg.tactile_utime
        self.commands += 1

    def request(self, mode: int, source: str = "make_fixtures", setpoint: float | None = None) -> None:
        r = msgs.grasp_request_t()
        r.utime, r.mode, r.source = now_utime(), mode, source
        r.has_setpoint, r.setpoint = setpoint is not None, setpoint if setpoint is not None else 0.0
        self.bus.publish(channels.GRASP_REQUEST, r)

    def estop(self, engaged: bool) -> None:
        e = msgs.estop_t()
        e.utime, e.engaged, e.source, e.reason = now_utime(), engaged, "make_fixtures", "scenario"
        self.bus.publish(channels.ESTOP, e)

    def act(self, action: str, arg: object) -> None:
        if action == "mode":
            self.request(int(arg))
        elif action == "estop":
            self.estop(bool(arg))
        elif action == "drop_finger":
            self.silent.add(int(arg))
        elif action == "restore_finger":
            self.silent.discard(int(arg))
        elif action == "future_frame":
            self._publish_tactile(int(arg), now_utime() + 60_000_000 + CAPTURE_LATENCY_US)
        elif action == "future_hand":
            h = self._hand_message(now_utime() + 5_000_000)
            self.bus.publish(channels.HAND_STATE, h)
        elif action == "late_frame":
            i = int(arg)
            self._publish_tactile(i, self.last_frame_utime[i] - 50_000 + CAPTURE_LATENCY_US, deformation=0.9)
        elif action == "wrong_finger":  # stamped newer than any frame the rig still owes: taken, it would win
            self._publish_tactile(int(arg), now_utime() + CAPTURE_LATENCY_US, claim=(int(arg) + 4) % 5)
        elif action == "nan_frame":
            self._publish_tactile(int(arg), now_utime() + CAPTURE_LATENCY_US, deformation=float("nan"))
        elif action == "bad_mode":
            self.request(int(arg))
        elif action == "bad_setpoint":
            self.request(GRASP, setpoint=float(arg))
        elif action == "rereference":
            self.reference_utime[int(arg)] = now_utime()

    def pump(self, seconds: float) -> None:
        """Run the rig for `seconds` of wall time."""
        end = time.perf_counter() + seconds
        while True:
            t = time.perf_counter()
            if t >= end:
                return
            self.plant.step(min(t - self._last, 0.005))
            self._last = t
            now = now_utime()
            if now >= self._next_hand:
                self._publish_hand(now)
                self._next_hand += self.hand_period_us
                if self._next_hand < now:
                    self._next_hand = now + self.hand_period_us
            for i in range(5):
                if now >= self._next_frame[i]:
                    if i not in self.silent:
                        self._publish_tactile(i, now)
                    self._next_frame[i] += FRAME_US
            if self.bus.handle(0.0002):
                self.bus.drain()  # everything waiting, so no backlog builds up behind one message per pass

    def _publish_hand(self, now: int) -> None:
        self.bus.publish(channels.HAND_STATE, self._hand_message(now))

    def _hand_message(self, now: int) -> msgs.hand_state_t:
        h = msgs.hand_state_t()
        enc, cur = self.plant.encoders(), self.plant.currents_ma()
        h.utime, h.seq = now, self.seq
        h.position, h.current_ma, h.active = list(enc), list(cur), True
        h.reference = int(self.plant.reference)
        h.command_utime, h.tactile_utime = self.cmd_utime, self.cmd_tactile_utime
        h.command_fresh = now - self.cmd_utime < 200_000
        self.seq += 1
        return h

    def _publish_tactile(self, i: int, now: int, deformation: float | None = None, claim: int | None = None) -> None:
        d = force_to_deformation(self.plant.finger_force[i]) if deformation is None else deformation
        m = msgs.tactile_state_t()
        m.utime, m.seq, m.finger = now - CAPTURE_LATENCY_US, self.tactile_seq[i], i if claim is None else claim
        m.deformation, m.ssim, m.contact = d, 1.0 - d, d > 0.05
        m.processing_us = CAPTURE_LATENCY_US
        m.reference_utime = self.reference_utime[i]
        self.tactile_seq[i] += 1
        if deformation is None and claim is None:
            self.last_frame_utime[i] = m.utime
        self.bus.publish(channels.tactile_channel(i), m)


class Recorder:
    """Records raw LCM messages of some channels into an MCAP file (the logger's format)."""

    def __init__(self, bus: Bus, path: Path, names=RECORDED, info: dict[str, str] | None = None) -> None:
        if path.exists():
            path.unlink()
        self.writer = LogWriter(path, info=info)
        self.count = {n: 0 for n in names}
        for n in names:
            bus.subscribe_raw(n, self._on, queue=10_000)

    def _on(self, ch: str, data: bytes, recv_utime: int) -> None:
        self.writer.write(ch, data, recv_utime * 1000)
        self.count[ch] = self.count.get(ch, 0) + 1

    def close(self) -> None:
        self.writer.close()


def record_process(path: Path, url: str | None, rate: float = 1000.0, scenario=SCENARIO,
                   duration_s: float = DURATION_S, names=RECORDED) -> dict[str, int]:
    """Run procs/grasp_controller.py against BusRig through the scenario; record it to path."""
    cfg = ControllerConfig()
    bus = Bus(url)
    rec = Recorder(bus, path, names, info=config_meta(cfg))
    rig = BusRig(bus)
    proc = subprocess.Popen([sys.executable, "-m", "procs.grasp_controller", "--rate", str(rate),
                             "--lcm-url", bus.url, "--log-level", "WARNING"], cwd=ROOT)
    try:
        deadline = time.monotonic() + 15
        while rec.count[channels.GRASP_STATE] == 0:  # the process is up and running
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("grasp_controller.py did not start")
            rig.pump(0.01)
        t0 = time.perf_counter()
        for at, action, arg in scenario:
            rig.pump(max(0.0, at - (time.perf_counter() - t0)))
            rig.act(action, arg)
        rig.pump(max(0.0, duration_s - (time.perf_counter() - t0)))
    finally:
        proc.terminate()
        proc.wait(timeout=5)
        bus.drain()
        rec.close()
        bus.close()
    return rec.count


def record_bus(path: Path, url: str | None, seconds: float) -> dict[str, int]:
    """Record a running system's controller traffic for `seconds`."""
    bus = Bus(url)
    rec = Recorder(bus, path)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        bus.handle(0.05)
    bus.drain()
    rec.close()
    return rec.count


SCENE_DROP = ("HAND_COMMAND", "SIM_CONTACT", "LCM_SELF_TEST")  # not read by gentlegrasp.viz: kept out for size


def cut_scene(src: Path, out: Path, start_s: float, seconds: float) -> dict[str, int]:
    """The messages of src in [first + start_s, + seconds), byte for byte with their times and sequence."""
    from gentlegrasp.logs import iter_messages

    counts: dict[str, int] = {}
    t0 = None
    info = {"cut_from": src.name, "start_s": f"{start_s:g}", "seconds": f"{seconds:g}",
            "left_out": ",".join(SCENE_DROP)}
    out.unlink(missing_ok=True)
    with LogWriter(out, exact_path=True, info=info) as w:
        for m in iter_messages(src, decode=False):
            t0 = m.log_time_ns if t0 is None else t0
            t = (m.log_time_ns - t0) * 1e-9
            if t < start_s or m.channel in SCENE_DROP:
                continue
            if t >= start_s + seconds:
                break
            w.write(m.channel, m.data, m.log_time_ns, m.publish_time_ns, m.sequence)
            counts[m.channel] = counts.get(m.channel, 0) + 1
    return counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Regenerate the grasp controller replay fixtures.")
    ap.add_argument("--only", choices=("offline", "process", "node", "slip"), default=None)
    ap.add_argument("--out-dir", type=Path, default=FIXTURES)
    ap.add_argument("--lcm-url", default=None)
    ap.add_argument("--record-bus", action="store_true", help="record a running system instead")
    ap.add_argument("--seconds", type=float, default=None, help="with --record-bus (default 5) / --scene-from (2)")
    ap.add_argument("--out", type=Path, default=None, help="with --record-bus / --scene-from: the file to write")
    ap.add_argument("--scene-from", type=Path, default=None, metavar="LOG",
                    help="write handover_scene.mcap: a window of this recorded simulated run")
    ap.add_argument("--start", type=float, default=8.5, help="with --scene-from: seconds after the first message")
    args = ap.parse_args(argv)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    if args.scene_from is not None:
        out = args.out or args.out_dir / "handover_scene.mcap"
        counts = cut_scene(args.scene_from, out, args.start, args.seconds or 2.0)
        print(f"{out}: {out.stat().st_size / 1e3:.0f} kB {counts}")
        return 0
    if args.record_bus:
        out = args.out or args.out_dir / "grasp_system.mcap"
        print(out, record_bus(out, args.lcm_url, args.seconds or 5.0))
        return 0
    if args.only in (None, "offline"):
        out = args.out_dir / "grasp_offline.mcap"
        cfg = ControllerConfig()
        write_states(out, simulate_offline(cfg), cfg)
        print(f"{out}: {out.stat().st_size / 1e3:.0f} kB")
    if args.only in (None, "slip"):
        out = args.out_dir / "grasp_slip_offline.mcap"
        cfg, slip = ControllerConfig(), SlipConfig()
        write_slip_states(out, *simulate_offline_slip(cfg, slip), cfg, slip)
        print(f"{out}: {out.stat().st_size / 1e3:.0f} kB")
    if args.only in (None, "process"):
        out = args.out_dir / "grasp_process.mcap"
        counts = record_process(out, args.lcm_url)
        print(f"{out}: {out.stat().st_size / 1e3:.0f} kB {counts}")
    if args.only in (None, "node"):
        out = args.out_dir / "grasp_node.mcap"
        counts = record_process(out, args.lcm_url, NODE_RATE_HZ, NODE_SCENARIO, NODE_DURATION_S, NODE_RECORDED)
        print(f"{out}: {out.stat().st_size / 1e3:.0f} kB {counts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
