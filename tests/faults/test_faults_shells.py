"""Regression tests for the process-shell bugs the fault suite found (each fix has its test here).

Small: one or two real processes on a private bus, no full system.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import rtde_control
import rtde_receive
from fakes import ControllerRig

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels as C
from gentlegrasp.comms.bus import Bus, now_utime

S = msgs.handover_status_t


def _status(phase: int, trial: int = 1) -> msgs.handover_status_t:
    m = msgs.handover_status_t()
    m.utime, m.trial, m.phase, m.phase_name = now_utime(), trial, phase, "x"
    return m


@pytest.mark.timeout(90)
def test_sim_world_keeps_publishing_truth_after_offering_the_next_object(tmp_path: Path, lcm_url: str, procs) -> None:
    """A new trial's world starts at time 0: the SIM_* publishing ticks must start again with it (they
    kept the old world's schedule, so markers, contacts and object truth stopped for as long as the
    previous trial had run; the tracker then saw no frames and the next approach waited for a target)."""
    bus = Bus(lcm_url)
    arrivals: dict[str, list[float]] = {C.SIM_MARKERS: [], C.SIM_CONTACT: [], C.SIM_OBJECT: []}
    for ch, t in ((C.SIM_MARKERS, msgs.sim_markers_t), (C.SIM_CONTACT, msgs.sim_contact_t),
                  (C.SIM_OBJECT, msgs.sim_object_t)):
        bus.subscribe(ch, t, lambda m, c, r: arrivals[c].append(time.monotonic()), queue=1000)
    p = procs.start("-m", "procs.sim_world", "--pty-link", str(tmp_path / "softhand"), "--next-trial-s", "0.2")
    end = time.monotonic() + 60
    while len(arrivals[C.SIM_MARKERS]) < 200 and time.monotonic() < end:  # >= 3.3 s of world time at 60 Hz
        bus.handle(0.05)
        assert p.poll() is None, p.stdout.read().decode()
    assert len(arrivals[C.SIM_MARKERS]) >= 200
    done_at = time.monotonic()
    bus.publish(C.HANDOVER_STATUS, _status(S.DONE))
    while time.monotonic() < done_at + 3.0:
        bus.handle(0.05)
    for ch, ts in arrivals.items():
        after = [t for t in ts if t >= done_at - 0.5]
        gaps = [b - a for a, b in zip(after, after[1:], strict=False)] + [done_at + 3.0 - after[-1]]
        assert max(gaps) < 1.5, f"{ch}: silent for {max(gaps):.2f} s after the next object was offered"


@pytest.mark.timeout(60)
def test_restarted_controller_holds_until_the_request_instead_of_opening(lcm_url: str, procs) -> None:
    """A controller (re)started while the hand holds an object at 8000 ticks must not open it before the
    executive's next repeated request (every 0.1 s): it holds where the hand is, then takes the request."""
    rig = ControllerRig(lcm_url, position=8000, deformation=0.4)
    procs.start("-m", "procs.grasp_controller", "--rate", "500", "--log-level", "WARNING")
    rig.wait_first_state()
    rig.pump(0.15)  # the executive's request comes within its 0.1 s repeat period
    rig.request(msgs.grasp_request_t.GRASP)
    rig.pump(0.3)
    before = [s for s in rig.states if s.hand_utime and s.mode != msgs.grasp_request_t.GRASP]
    assert before and all(s.mode == msgs.grasp_request_t.HOLD for s in before), {s.mode for s in before}
    assert min(s.command for s in before) >= 8000 - 1, "the hand was opened before the request arrived"
    assert rig.states[-1].mode == msgs.grasp_request_t.GRASP


@pytest.mark.timeout(60)
def test_controller_without_any_request_opens_after_the_wait(lcm_url: str, procs) -> None:
    rig = ControllerRig(lcm_url, position=8000, deformation=0.4)
    procs.start("-m", "procs.grasp_controller", "--rate", "500", "--request-wait-s", "0.3", "--log-level", "WARNING")
    rig.wait_first_state()
    end = time.monotonic() + 10
    while not (rig.states[-1].mode == msgs.grasp_request_t.OPEN and rig.states[-1].command == 0.0):
        assert time.monotonic() < end, rig.states[-1]
        rig.pump(0.05)
    held = [s for s in rig.states if s.mode == msgs.grasp_request_t.HOLD]
    assert held, "it should have held first"


def _start_emulator(procs, tmp_path: Path, host: str, *extra: str):  # noqa: ANN001, ANN202
    return procs.ur_emulator(host, tmp_path / f"emu-{host}.log", "--unlock-delay", "0", *extra)


@pytest.mark.timeout(60)
def test_ur_emulator_ignore_estop_leaves_stopping_to_the_client(tmp_path: Path, lcm_url: str, procs) -> None:
    """--ignore-estop: like a real UR, the emulator does not hear LCM; an ESTOP stops the arm only through
    the client's stopL (the path the E-stop latency test measures)."""
    import os

    import numpy as np

    host = f"127.0.{10 + os.getpid() % 200}.250"
    _start_emulator(procs, tmp_path, host, "--ignore-estop", "--publish-sim")
    r, c = rtde_receive.RTDEReceiveInterface(host), rtde_control.RTDEControlInterface(host)
    try:
        bus = Bus(lcm_url)
        start = np.array(r.getActualTCPPose())
        target = start.copy()
        target[0] += 0.15
        assert c.moveL(target.tolist(), 0.25, 1.0, True)
        time.sleep(0.2)
        e = msgs.estop_t()
        e.utime, e.engaged, e.source, e.reason = now_utime(), True, "test", "button"
        bus.publish(C.ESTOP, e)
        time.sleep(0.15)
        assert not r.isEmergencyStopped()
        assert np.linalg.norm(r.getActualTCPSpeed()[:3]) > 0.1  # still moving: nobody told it to stop
        c.stopL(10.0, False)
        time.sleep(0.1)
        assert np.linalg.norm(r.getActualTCPSpeed()[:3]) < 1e-9
    finally:
        c.disconnect()
        r.disconnect()


def test_executive_late_loop_still_takes_waiting_messages() -> None:
    """After a stall longer than its period the executive must read what is waiting before it judges ages
    (it took the period as over, handled nothing, and aborted with 'grasp controller silent' while the
    controller ran at 1 kHz)."""
    from gentlegrasp.comms.bus import Latest
    from gentlegrasp.handover import executive_node as exe

    bus = Bus("memq://")  # in-process: no network
    latest = Latest(bus).track(C.GRASP_STATE, msgs.grasp_state_t)
    rk = exe.executive_rate_keeper(bus, 100.0)
    gs = msgs.grasp_state_t()
    gs.utime = now_utime()
    bus.publish(C.GRASP_STATE, gs)
    time.sleep(0.05)  # a stall: the cycle is due long before the loop gets there
    exe.wait_cycle(bus, rk)
    msg, recv = latest.get(C.GRASP_STATE)
    assert msg is not None and msg.utime == gs.utime and abs(recv - now_utime()) < 1_000_000
    # a long stall: the whole bus's traffic waits (3,000 datagrams), the newest GRASP_STATE last
    other = msgs.hand_command_t()
    bus.subscribe(C.HAND_COMMAND, msgs.hand_command_t, lambda *_: None)  # on udpm every datagram is read
    for _ in range(3000):
        bus.publish(C.HAND_COMMAND, other)
    gs.utime += 1
    bus.publish(C.GRASP_STATE, gs)
    time.sleep(0.05)
    exe.wait_cycle(bus, rk)
    assert latest.get(C.GRASP_STATE)[0].utime == gs.utime, "the newest GRASP_STATE was left unread"


def test_executive_starts_no_new_trial_while_the_estop_is_engaged() -> None:
    from gentlegrasp.handover import executive_node as exe

    assert exe.next_trial_due(S.ABORTED, 1, 3, estop_engaged=False)
    assert exe.next_trial_due(S.DONE, 2, 3, estop_engaged=False)
    assert not exe.next_trial_due(S.ABORTED, 1, 3, estop_engaged=True)
    assert not exe.next_trial_due(S.DONE, 3, 3, estop_engaged=False)
    assert not exe.next_trial_due(S.CARRY, 1, 3, estop_engaged=False)
    assert not exe.next_trial_due(S.ABORTED, 1, 3, False, "protective stop")  # left to the operator first
    # an ESTOP released 0.25 s ago (a pulse, a bounce) starts nothing; released for longer than the re-arm time does
    assert not exe.next_trial_due(S.ABORTED, 1, 3, False, clear_s=0.25, rearm_s=3.0)
    assert exe.next_trial_due(S.ABORTED, 1, 3, False, clear_s=3.5, rearm_s=3.0)
    # the gap after a handover before the next (the next operator has to come first)
    assert not exe.next_trial_due(S.DONE, 1, 3, False, since_end_s=1.0, gap_s=3.0)
    assert exe.next_trial_due(S.DONE, 1, 3, False, since_end_s=3.1, gap_s=3.0)


def test_executive_period_wait_does_not_spin() -> None:
    """The executive waits out each period on the bus; LCM's timeout is in whole ms, so a wait of less than
    1 ms returned at once and the loop spun for the rest of every period (50 % of a core at 100 Hz with
    2 ms of slack, and a starved machine if the executive runs SCHED_FIFO)."""
    from gentlegrasp.handover import executive_node as exe

    bus = Bus("memq://")
    t0, c0 = time.monotonic(), time.process_time()
    for _ in range(200):
        exe.serve_safety(bus, 0.0009)  # the tail of a period: under LCM's 1 ms
    wall, cpu = time.monotonic() - t0, time.process_time() - c0
    assert wall >= 0.15 and cpu < 0.5 * wall, (wall, cpu)


def test_executive_period_wait_never_returns_early_on_the_rate_keepers_clock(lcm_url: str) -> None:
    """RateKeeper sleeps through serve_safety with spin_s=0 and no final spin: a wait that returned before
    its time on RateKeeper's clock (time.perf_counter) would start the executive's cycle early. Both
    paths: waiting on the safety group's socket, and a plain sleep when nothing of it is subscribed."""
    from gentlegrasp.handover import executive_node as exe

    bus = Bus(lcm_url)
    bus.subscribe(C.ESTOP, msgs.estop_t, lambda m, c, r: None)
    assert bus.safety_filenos()
    for seconds in (0.0004, 0.0013, 0.004, 0.011):
        for _ in range(5):
            t0 = time.perf_counter()
            exe.serve_safety(bus, seconds)
            assert time.perf_counter() - t0 >= seconds
    bus = Bus("memq://")
    for seconds in (0.0004, 0.0013, 0.004, 0.011):
        for _ in range(5):
            t0 = time.perf_counter()
            exe.serve_safety(bus, seconds)
            assert time.perf_counter() - t0 >= seconds


@pytest.mark.timeout(90)
def test_logger_survives_garbage_of_unknown_types(tmp_path: Path, lcm_url: str, procs) -> None:
    """Random bytes carry random 'fingerprints'; the writer registered an MCAP schema and channel for each,
    and died at the 16-bit id limit (65535) while the process kept heartbeating. Now the first few
    unknown types per channel are kept, the rest counted; real messages are all recorded."""
    import os
    import signal as sig

    from mcap.reader import make_reader

    from gentlegrasp.logs import iter_messages

    out = tmp_path / "g.mcap"
    p = procs.start("-m", "procs.logger", "--out", str(out), "--flush-s", "0.1")
    bus = Bus(lcm_url)
    hb_seen = []
    bus.subscribe(C.HEARTBEAT, msgs.heartbeat_t, lambda m, c, r: hb_seen.append(m))
    end = time.monotonic() + 30
    while not any(h.name == "logger" and h.state == msgs.heartbeat_t.OK for h in hb_seen):
        assert time.monotonic() < end and p.poll() is None
        bus.handle(0.05)
    rng = __import__("random").Random(5)
    for i in range(3000):
        bus.publish_raw("JUNK", rng.randbytes(40))
        if i % 500 == 0:
            time.sleep(0.05)  # paced: this test is about types, not about the receive buffer
    good = msgs.heartbeat_t()
    for i in range(20):
        good.utime, good.name = now_utime(), f"after-{i}"
        bus.publish("GOOD", good)
    time.sleep(1.0)
    os.kill(p.pid, sig.SIGINT)
    out_text, _ = p.communicate(timeout=20)
    assert p.returncode == 0, out_text.decode()[-2000:]
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    junk = [c for c in summary.channels.values() if c.topic == "JUNK"]
    assert 1 <= len(junk) <= 16, len(junk)
    assert len(summary.schemas) <= 16 + 4
    names = [m.msg.name for m in iter_messages(out, channels={"GOOD"})]
    assert names == [f"after-{i}" for i in range(20)]
    assert b"unknown-type messages dropped" in out_text


def _tac(finger: int, utime: int, d: float, ref: int = 0) -> msgs.tactile_state_t:
    m = msgs.tactile_state_t()
    m.utime, m.finger, m.deformation, m.reference_utime = utime, finger, d, ref
    return m


def test_controller_cache_rejects_frames_from_the_future() -> None:
    """One frame from a host whose clock is 60 s ahead must not make the real frames 'older' (newest wins)."""
    from gentlegrasp.grasp.inputs import InputCache

    c = InputCache(clock_tolerance_s=0.02)
    ch = C.TACTILE_CHANNELS[4]
    now = 1_800_000_000_000_000
    c.on_tactile(_tac(4, now - 5_000, 0.3), ch, now)
    c.on_tactile(_tac(4, now + 60_000_000, 0.9), ch, now)  # 60 s ahead
    assert c.tactile_utimes[4] == now - 5_000 and c.deformation[4] == 0.3 and c.counters["rejected"] == 1
    c.on_tactile(_tac(4, now + 10_000, 0.4), ch, now)  # 10 ms ahead: within the tolerance
    assert c.deformation[4] == 0.4
    c.on_tactile(_tac(4, now + 40_000, 0.5), ch, now + 30_000)  # the next real frame is taken
    assert c.deformation[4] == 0.5
    h = msgs.hand_state_t()
    h.utime, h.position, h.current_ma = now + 5_000_000, [9000, 0, 0], [10, 0]
    c.on_hand(h, C.HAND_STATE, now)
    assert c.hand_utime == 0 and c.counters["rejected"] == 2


def test_controller_cache_holds_a_finger_re_referenced_during_the_grasp() -> None:
    """A sensor restarted mid-grasp retakes its reference on the deformed skin and then reads ~0; the PI
    would squeeze harder to make up the mean (the fault run saw the grip force double after the five
    sensor restarts). Such a finger counts as missing (hold) until the grasp ends."""
    from gentlegrasp.grasp.inputs import InputCache

    c = InputCache()
    ch = C.TACTILE_CHANNELS[1]
    ref0 = now_utime() - 60_000_000
    c.on_tactile(_tac(1, now_utime(), 0.0, ref0), ch, now_utime())
    r = msgs.grasp_request_t()
    r.mode, r.source = msgs.grasp_request_t.GRASP, "test"
    c.on_request(r, C.GRASP_REQUEST, now_utime())
    c.on_tactile(_tac(1, now_utime(), 0.5, ref0), ch, now_utime())
    assert c.deformation[1] == 0.5 and c.inputs(now_utime()).tactile_utimes[1] > 0
    time.sleep(0.002)
    c.on_tactile(_tac(1, now_utime(), 0.01, now_utime() - 1000), ch, now_utime())  # new reference, in contact
    x = c.inputs(now_utime())
    assert x.tactile_utimes[1] == 0 and x.deformation[1] == 0.5  # missing: the controller holds
    assert c.counters["rereferenced_in_grasp"] == 1
    from gentlegrasp.grasp.control import SAFE_MISSING_SENSOR, GraspController

    assert GraspController().step(x).safety == SAFE_MISSING_SENSOR
    r.mode = msgs.grasp_request_t.OPEN  # the grasp is over: the new reference is the one to use
    c.on_request(r, C.GRASP_REQUEST, now_utime())
    c.on_tactile(_tac(1, now_utime(), 0.02, now_utime() - 1000), ch, now_utime())
    assert c.inputs(now_utime()).tactile_utimes[1] > 0 and c.deformation[1] == 0.02


def test_controller_restarts_from_the_hand_after_a_lost_hand_state() -> None:
    """Killing the simulated world (or power-cycling the hand) brings the hand back open while the controller
    held its grasp command: forwarding the held 11634 ticks to a hand at 0 slammed it shut at full speed."""
    from gentlegrasp.grasp.control import GRASP, SAFE_STALE_HAND, ControlInputs, GraspController

    t0 = 1_800_000_000_000_000
    ctl = GraspController()

    def x(k: int, pos: float, hand_utime: int | None = None, defs: float = 0.5) -> ControlInputs:
        now = t0 + k * 1000
        return ControlInputs(now_utime=now, deformation=(defs,) * 5, tactile_utimes=(now - 5000,) * 5,
                             position=pos, hand_utime=now - 500 if hand_utime is None else hand_utime,
                             current_ma=100, mode=GRASP)

    for k in range(200):  # settled: mu at the setpoint, the hand at 9000
        y = ctl.step(x(k, 9000.0))
    assert abs(y.command - 9000) < 5
    lost_at = t0 + 199 * 1000
    for k in range(200, 500):  # 0.3 s without a hand state
        y = ctl.step(x(k, 9000.0, hand_utime=lost_at))
    assert y.safety == SAFE_STALE_HAND and abs(y.command - 9000) < 5
    y = ctl.step(x(500, 0.0))  # the hand answers again: open
    assert y.command <= 15, y.command
    # and a brief stale spell on a steady grasp changes nothing (the position loop keeps u on the command)
    ctl2 = GraspController()
    for k in range(200):
        y = ctl2.step(x(k, 9000.0))
    before = y.command
    for k in range(200, 320):
        ctl2.step(x(k, 9000.0, hand_utime=lost_at))
    y = ctl2.step(x(320, 9000.0))
    assert abs(y.command - before) < 15


def test_hand_safety_after_reconnect_holds_until_the_commander_has_seen_the_hand() -> None:
    """The world (the hardware) restarted with the hand open at 0 while the controller still held 11652:
    the driver's first cycles after reconnecting wrote 11652. Now they hold; opening always passes."""
    from gentlegrasp.hand.safety import HandSafety, HandSafetyConfig

    s = HandSafety(HandSafetyConfig())
    assert s.decide(0, 10, 11652, 0.01).reference == 11652  # first connection: commands pass as always
    s.resync()
    d = s.decide(0, 10, 11652, 0.01)
    assert (d.reference, d.source) == (0, "hold-resync")
    assert s.decide(5, 10, 11652, 0.01).reference == 0  # latched
    assert s.decide(5, 10, 1200, 0.01).source == "command"  # the controller re-anchored: within range
    assert not s.resyncing and s.decide(900, 10, 11652, 0.01).reference == 11652  # normal again
    s.resync()
    assert s.decide(11000, 10, 0, 0.01).reference == 0  # opening always passes


def test_restarted_executive_with_an_object_in_the_hand_carries_it_to_the_bin() -> None:
    """A restarted executive began a fresh handover: it took the held object home, back to the operator and
    'grasped' it again. With the controller grasping and a fingertip in contact it now deposits it first."""
    import numpy as np

    from gentlegrasp.handover.executive import Executive, Grasp, Inputs, Move

    S_ = msgs.handover_status_t
    R = msgs.grasp_request_t
    exe = Executive()
    t = 1_800_000_000_000_000
    pose = np.array([0.5, 0.05, 0.25, 0, 0, 0])

    def x(t: int, **kw) -> Inputs:
        base = dict(now=t, tcp_pose=pose, arm_utime=t, grasp_utime=t, contact=True, grasp_mode=R.GRASP)
        base.update(kw)
        return Inputs(**base)

    acts = []
    for _ in range(80):
        t += 10_000
        acts += exe.step(x(t, motion_done=False))
    assert exe.phase == S_.CARRY, exe.detail
    moves = [a for a in acts if isinstance(a, Move)]
    assert len(moves) == 1 and np.allclose(moves[0].pose[:3], exe.cfg.bin[:3])
    assert any(isinstance(a, Grasp) and a.mode == R.GRASP for a in acts)
    # an open hand at start (no grasp mode, or no contact) starts a normal handover
    for kw in ({"contact": False}, {"grasp_mode": R.OPEN}, {"grasp_utime": t - 5_000_000}):
        e2 = Executive()
        for _ in range(80):
            t += 10_000
            e2.step(x(t, motion_done=False, **kw))
        assert e2.phase == S_.IDLE and e2.detail == "moving home first", (kw, e2.detail)


@pytest.mark.timeout(90)
def test_executive_restarts_the_control_script_and_survives_a_lost_controller(tmp_path: Path, lcm_url: str,
                                                                              procs) -> None:
    """After a refused move (program fault) every later handover was refused too: the executive now uploads
    the control script again before the next one. With the controller gone, stopping must not raise (the
    executive died in its Stop action and the supervisor restarted it)."""
    import os

    import numpy as np
    from faultlib import faults

    from gentlegrasp.arm import rtde_client as exe

    host = f"127.0.{10 + os.getpid() % 200}.251"
    emu = _start_emulator(procs, tmp_path, host, "--no-lcm")
    r, c = rtde_receive.RTDEReceiveInterface(host), rtde_control.RTDEControlInterface(host)
    try:
        target = np.array(r.getActualTCPPose())
        target[0] += 0.03
        assert faults.dashboard("sim refuse next move", host) == "Next move will be refused"
        assert not c.moveL(target.tolist(), 0.25, 1.0, False)
        assert not c.isProgramRunning()
        exe.restart_program(c, r)
        assert c.isProgramRunning() and c.moveL(target.tolist(), 0.25, 1.0, False)
        faults.dashboard("sim protective stop", host)
        time.sleep(0.1)
        exe.restart_program(c, r)  # left for the operator: no upload while protective-stopped
        assert r.isProtectiveStopped() and not c.isProgramRunning()
        emu.kill()
        emu.wait()
        time.sleep(0.3)
        t0 = time.monotonic()
        exe.arm_stop(c, 2.0)  # must neither raise nor block (a stopL on a lost link blocked for good)
        exe.restart_program(c, r)
        assert exe.rtde_lost(r, c)
        assert time.monotonic() - t0 < 5.0
        _start_emulator(procs, tmp_path, host, "--no-lcm")  # the controller is back
        assert exe.rtde_lost(r, c) == ""
        assert c.isProgramRunning() and c.moveL(target.tolist(), 0.25, 1.0, False)
    finally:
        for i in (c, r):
            try:
                i.disconnect()
            except RuntimeError:
                pass


def test_hand_driver_gives_up_at_once_on_a_corrupted_reply() -> None:
    """A reply with a bad checksum will not be followed by a good one: waiting out the 30 ms timeout for
    each corrupted byte cut the driver's rate fivefold on a noisy cable."""
    import os
    import tty

    from gentlegrasp.hand import driver_node as hd
    from gentlegrasp.hand import qbproto as qb
    master, slave = os.openpty()
    tty.setraw(slave)
    counters = {k: 0 for k in ("stale_replies", "unexpected_frames", "corrupt_replies", "timeouts")}
    link = hd.Link("pty", 2_000_000, 1, Bus("memq://"), counters)
    link.fd = slave
    try:
        good = qb.curr_and_meas_reply(1, (100, 0), (9000, 9000, 0))
        bad = bytearray(good)
        bad[6] ^= 0x5A  # a payload byte: the checksum no longer matches
        os.write(master, bytes(bad))
        t0 = time.perf_counter()
        assert link.wait_reply(qb.Cmd.GET_CURR_AND_MEAS, 1.0) is None
        assert time.perf_counter() - t0 < 0.3 and counters["corrupt_replies"] == 1
        os.write(master, good)  # and a good reply is still taken
        f = link.wait_reply(qb.Cmd.GET_CURR_AND_MEAS, 1.0)
        assert f is not None and qb.decode_curr_and_meas(f).positions[0] == 9000
    finally:
        os.close(master)
        os.close(slave)
