"""The pure grasp controller: each mode, the contact switch, bumpless transfer, anti-windup, safety,
stable/settle measurement, replay helpers, and a closed loop against the SoftHand plant model."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp import ConfigError
from gentlegrasp.grasp.control import (
    GRASP,
    HOLD,
    OPEN,
    RELEASE,
    SAFE_ESTOP,
    SAFE_MISSING_SENSOR,
    SAFE_OK,
    SAFE_OVER_CURRENT,
    SAFE_STALE_HAND,
    SAFE_STALE_TACTILE,
    ControlInputs,
    ControllerConfig,
    GraspController,
    command_message,
    inputs_from_state,
    state_message,
)
from gentlegrasp.sim import tactip
from gentlegrasp.sim.plant import ScriptedObject, SoftHandPlant

T0 = 1_700_000_000_000_000
DT_US = 1000  # 1 kHz


def inp(k: int, defs=(0.0,) * 5, pos: float = 5000.0, mode: int = GRASP, **kw) -> ControlInputs:
    """Inputs of cycle k with fresh data (tactile 10 ms, hand 0.5 ms old) unless overridden."""
    now = T0 + k * DT_US
    base = dict(
        now_utime=now, deformation=tuple(defs), tactile_utimes=(now - 10_000,) * 5, position=pos,
        hand_utime=now - 500, current_ma=50, mode=mode, setpoint=None, estop=False,
    )
    base.update(kw)
    return ControlInputs(**base)


def run(ctl: GraspController, k0: int, n: int, **kw):
    outs = []
    for k in range(k0, k0 + n):
        outs.append(ctl.step(inp(k, **kw)))
    return outs


def contact_defs(mu: float) -> tuple[float, ...]:
    """Five equal deformations with mean mu (all in contact when mu > 0.05)."""
    return (mu,) * 5


# -- configuration ---------------------------------------------------------------------------
def test_defaults_follow_the_paper():
    c = ControllerConfig()
    assert c.contact_threshold == 0.05 and c.setpoint == 0.5 and c.band_frac == 0.05
    assert c.current_warning_ma == 350.0


@pytest.mark.parametrize(
    "kw",
    [dict(kp_mu=0), dict(rate_close=-1), dict(setpoint=1.5), dict(ref_max=20000), dict(estop_action="boom"),
     dict(current_warning_ma=600), dict(tactile_stale_s=float("nan")), dict(close_target=-5)],
)
def test_bad_config_is_rejected(kw):
    with pytest.raises(ConfigError):
        ControllerConfig().with_overrides(**kw)


def test_unknown_override_is_named():
    with pytest.raises(ConfigError, match="kp_muu"):
        ControllerConfig().with_overrides(kp_muu=1.0)


# -- start-up --------------------------------------------------------------------------------
def test_not_initialized_until_hand_state_then_starts_where_the_hand_is():
    ctl = GraspController()
    y = ctl.step(inp(0, pos=7000, hand_utime=0))
    assert not y.initialized and not y.activate and y.safety == SAFE_STALE_HAND
    y = ctl.step(inp(1, pos=7000, mode=HOLD))
    assert y.initialized and y.activate and y.reference == 7000


# -- modes -------------------------------------------------------------------------------------
def test_open_goes_to_zero_at_the_open_rate():
    cfg = ControllerConfig()
    ctl = GraspController(cfg)
    outs = run(ctl, 0, 2000, pos=10000, mode=OPEN)
    cmds = [y.command for y in outs]
    steps = [a - b for a, b in zip(cmds, cmds[1:], strict=False)]
    assert max(steps) <= cfg.rate_open * 1e-3 + 1e-9
    assert max(steps) == pytest.approx(cfg.rate_open * 1e-3)
    assert cmds[-1] == 0.0 and outs[-1].path == "open"


def test_release_opens_at_the_release_rate():
    cfg = ControllerConfig()
    ctl = GraspController(cfg)
    outs = run(ctl, 0, 200, pos=10000, mode=RELEASE)
    assert outs[-1].command == pytest.approx(10000 - cfg.release_rate * 0.199)
    assert all(y.path == "release" for y in outs[1:])


def test_approach_closes_by_p_on_position_with_bounded_lead():
    cfg = ControllerConfig(approach_gain=2.0, rate_close=1e6, max_lead=2000.0)
    ctl = GraspController(cfg)
    ctl.step(inp(0, pos=10000))
    y = ctl.step(inp(1, pos=10000))
    assert y.path == "approach" and y.epsilon == 0
    assert y.command == pytest.approx(10000 + 2.0 * (19000 - 10000) * 1e-3)  # rate = gain x (target - u)
    outs = run(ctl, 2, 3000, pos=10000)  # fingers stuck at 10000 (e.g. slow): the lead stops growing
    assert max(o.command for o in outs) == pytest.approx(12000.0)


def test_approach_respects_the_closing_rate_limit():
    cfg = ControllerConfig(rate_close=5000.0)
    ctl = GraspController(cfg)
    outs = run(ctl, 0, 100, pos=0)
    steps = [b.command - a.command for a, b in zip(outs, outs[1:], strict=False)]
    assert max(steps) == pytest.approx(5.0)


def test_pi_on_mu_closes_below_and_opens_above_setpoint():
    cfg = ControllerConfig()
    ctl = GraspController(cfg)
    run(ctl, 0, 10, defs=contact_defs(0.2))
    a = ctl.step(inp(10, defs=contact_defs(0.2)))
    b = ctl.step(inp(11, defs=contact_defs(0.2)))
    assert a.path == b.path == "pi" and a.epsilon == 1 and a.mu == pytest.approx(0.2)
    assert b.integral - a.integral == pytest.approx(cfg.ki_mu * 0.3 * 1e-3)
    assert b.command > a.command
    assert b.command == pytest.approx(cfg.kp_mu * b.error + b.integral)
    ctl2 = GraspController(cfg)
    run(ctl2, 0, 10, defs=contact_defs(0.8))
    c = ctl2.step(inp(10, defs=contact_defs(0.8)))
    d = ctl2.step(inp(11, defs=contact_defs(0.8)))
    assert d.command < c.command


def test_contact_switch_is_any_finger_over_threshold():
    ctl = GraspController()
    assert ctl.step(inp(0, defs=(0.05, 0.05, 0.05, 0.05, 0.05))).epsilon == 0  # > threshold, not >=
    y = ctl.step(inp(1, defs=(0, 0, 0.051, 0, 0)))
    assert y.epsilon == 1 and y.mu == pytest.approx(0.051 / 5)  # mean over all five fingers


def test_request_setpoint_overrides_config():
    ctl = GraspController()
    y = ctl.step(inp(0, defs=contact_defs(0.3), setpoint=0.3))
    assert y.setpoint == 0.3 and y.error == pytest.approx(0.0)


def test_hold_freezes_command_while_integrator_tracks():
    cfg = ControllerConfig()
    ctl = GraspController(cfg)
    run(ctl, 0, 500, defs=contact_defs(0.2))  # PI closing
    outs = run(ctl, 500, 300, defs=contact_defs(0.2), mode=HOLD)
    assert len({o.command for o in outs}) == 1
    for o in outs:
        assert o.integral == pytest.approx(o.command - cfg.kp_mu * o.error)  # tracking
    resumed = ctl.step(inp(800, defs=contact_defs(0.2), mode=GRASP))
    assert abs(resumed.command - outs[-1].command) <= cfg.ki_mu * 0.3 * 1e-3 + 1e-9


# -- bumpless transfer ---------------------------------------------------------------------------
def fast_cfg() -> ControllerConfig:
    """Rate limits out of the way, so bumplessness must come from tracking, not from the limiter."""
    return ControllerConfig(rate_close=1e9, rate_open=1e9, release_rate=1e9)


def test_switch_to_pi_is_bumpless():
    cfg = fast_cfg()
    ctl = GraspController(cfg)
    before = run(ctl, 0, 800, pos=6000, defs=contact_defs(0.0))[-1]
    after = ctl.step(inp(800, pos=6000, defs=(0.06, 0, 0, 0, 0)))  # first contact
    assert before.path == "approach" and after.path == "pi"
    de = abs(after.error - before.error)
    bound = cfg.kp_mu * de + cfg.ki_mu * abs(after.error) * 1e-3 + 1e-6
    assert abs(after.command - before.command) <= bound  # ~ 22 ticks, where a fresh PI would jump
    naive = cfg.kp_mu * after.error  # a PI started from I = 0
    assert abs(naive - before.command) > 100 * bound


def test_switch_back_to_approach_is_bumpless():
    cfg = fast_cfg()
    ctl = GraspController(cfg)
    run(ctl, 0, 300, pos=6000)
    before = run(ctl, 300, 500, pos=6000, defs=contact_defs(0.45))[-1]
    after = ctl.step(inp(800, pos=6000, defs=contact_defs(0.0)))  # contact lost
    assert before.path == "pi" and after.path == "approach"
    assert abs(after.command - before.command) <= cfg.approach_gain * 13000 * 1e-3 + 1e-6


def test_every_mode_change_is_a_bounded_step():
    cfg = ControllerConfig()
    ctl = GraspController(cfg)
    bound = max(cfg.rate_close, cfg.rate_open, cfg.release_rate, cfg.backoff_rate) * 1e-3 + 1e-9
    prev = None
    seq = [OPEN, GRASP, HOLD, GRASP, RELEASE, GRASP, OPEN, HOLD, GRASP]
    k = 0
    for mode in seq:
        for j in range(150):
            mu = 0.7 if (k // 37) % 2 else 0.1  # mu jumping around the setpoint
            y = ctl.step(inp(k, pos=8000 + 10 * j, defs=contact_defs(mu), mode=mode, estop=(k % 400 < 20)))
            if prev is not None:
                assert abs(y.command - prev) <= bound
            prev = y.command
            k += 1


# -- anti-windup ------------------------------------------------------------------------------------
def test_integrator_does_not_wind_up_at_the_reference_limit():
    cfg = fast_cfg()
    ctl = GraspController(cfg)
    outs = run(ctl, 0, 10000, pos=18000, defs=(0.06, 0, 0, 0, 0))  # contact but mu far below setpoint
    top = outs[-1]
    assert top.command == cfg.ref_max
    assert cfg.kp_mu * top.error + top.integral <= cfg.ref_max + 1e-6  # clamped, not 10 s of integral
    y = ctl.step(inp(10000, pos=18000, defs=contact_defs(0.9)))  # now squeezing too hard
    assert y.command < cfg.ref_max - 500  # opens at once


def test_integration_is_frozen_while_the_rate_limit_holds_back():
    cfg = ControllerConfig(rate_close=10.0)  # very slow closing
    ctl = GraspController(cfg)
    outs = run(ctl, 0, 1000, pos=5000, defs=contact_defs(0.1))
    gap = [cfg.kp_mu * o.error + o.integral - o.command for o in outs]
    assert max(gap) < cfg.kp_mu * 0.4 + 1e-6  # unrealised demand bounded by the P part, not growing


# -- safety --------------------------------------------------------------------------------------
def test_stale_tactile_stops_closing_but_may_open():
    ctl = GraspController()
    run(ctl, 0, 10)
    k = 10
    old = T0 + k * DT_US - 150_000  # 150 ms > 100 ms
    ys = [ctl.step(inp(k + i, tactile_utimes=(old,) * 5)) for i in range(100)]
    assert all(y.safety == SAFE_STALE_TACTILE for y in ys)
    assert max(y.command for y in ys) <= ys[0].command and ys[0].path == "hold"
    assert not any(y.stable for y in ys)
    ys = [ctl.step(inp(k + 100 + i, tactile_utimes=(old,) * 5, defs=contact_defs(0.9))) for i in range(50)]
    assert ys[-1].command < ys[0].command  # opening is allowed


def test_tactile_from_the_future_is_implausible():
    cfg = ControllerConfig(clock_tolerance_s=0.02)
    ctl = GraspController(cfg)
    now = T0 + 5 * DT_US
    ok = ctl.step(inp(5, tactile_utimes=(now + 10_000,) * 5))
    assert ok.safety == SAFE_OK
    bad = ctl.step(inp(6, tactile_utimes=(now + 60_000,) * 5))
    assert bad.safety == SAFE_STALE_TACTILE and bad.path == "hold"


def test_missing_sensor_holds():
    ctl = GraspController()
    run(ctl, 0, 10)
    now = T0 + 10 * DT_US
    ys = [ctl.step(inp(10 + i, tactile_utimes=(now, now, 0, now, now))) for i in range(50)]
    assert all(y.safety == SAFE_MISSING_SENSOR for y in ys)
    assert len({y.command for y in ys}) == 1


def test_stale_hand_holds():
    ctl = GraspController()
    run(ctl, 0, 10)
    ys = [ctl.step(inp(10 + i, hand_utime=T0)) for i in range(200)]  # hand state stops updating
    fresh = [y for y in ys if y.safety == SAFE_OK]
    stale = [y for y in ys if y.safety == SAFE_STALE_HAND]
    assert fresh and stale and stale[0].path == "hold"
    assert len({y.command for y in stale}) == 1


def test_estop_hold_freezes_and_open_releases():
    ctl = GraspController(ControllerConfig(estop_action="hold"))
    run(ctl, 0, 100)
    ys = run(ctl, 100, 100, estop=True, defs=contact_defs(0.9))
    assert all(y.safety == SAFE_ESTOP for y in ys) and len({y.command for y in ys}) == 1
    cfg = ControllerConfig(estop_action="open")
    ctl = GraspController(cfg)
    run(ctl, 0, 100)
    ys = run(ctl, 100, 100, estop=True)
    assert ys[-1].command == pytest.approx(max(0.0, ys[0].command - cfg.rate_open * 0.099))
    assert ys[-1].command < ys[0].command


def test_over_current_backs_off_until_below_limit():
    cfg = ControllerConfig()
    ctl = GraspController(cfg)
    run(ctl, 0, 100, defs=contact_defs(0.2))
    ys = run(ctl, 100, 100, defs=contact_defs(0.2), current_ma=620)
    assert all(y.safety == SAFE_OVER_CURRENT and y.path == "backoff" for y in ys)
    assert ys[-1].command == pytest.approx(ys[0].command - cfg.backoff_rate * 0.099)
    y = ctl.step(inp(200, defs=contact_defs(0.2), current_ma=400))
    assert y.safety == SAFE_OK and y.current_warning and y.path == "pi"
    assert abs(y.command - ys[-1].command) < 10  # resumes from the backed-off command


# -- stable flag and settle time ------------------------------------------------------------------
def test_stable_after_hold_time_and_settle_time_from_first_contact():
    cfg = ControllerConfig(stable_hold_s=0.5)
    ctl = GraspController(cfg)
    run(ctl, 0, 1000)  # approach, no contact
    # contact at k=1000; mu ramps 0.1 -> 0.5 over 1 s; enters the band (0.475) at k=1000+937
    outs = {}
    for k in range(1000, 4000):
        mu = min(0.5, 0.1 + 0.4 * (k - 1000) / 1000)
        outs[k] = ctl.step(inp(k, defs=contact_defs(mu)))
    enter = next(k for k in range(1000, 4000) if abs(outs[k].mu - 0.5) <= 0.025)
    assert not outs[enter + 499].stable and outs[enter + 499].settle_time_s == -1
    assert outs[enter + 500].stable
    assert outs[enter + 500].settle_time_s == pytest.approx((enter - 1000) * 1e-3)
    # a disturbance drops stable, the settle time stays reported
    y = ctl.step(inp(4000, defs=contact_defs(0.3)))
    assert not y.stable and y.settle_time_s == pytest.approx((enter - 1000) * 1e-3)
    # a new grasp (from OPEN) measures again
    ctl.step(inp(4001, mode=OPEN))
    assert ctl.step(inp(4002, defs=contact_defs(0.5))).settle_time_s == -1


def _frames_every(period_ms: int, latency_ms: int):
    """tactile_utimes of cycle k when every camera delivers a frame every period_ms, latency_ms after it."""
    def utimes(k: int) -> tuple[int, ...]:
        t_cap = ((k - latency_ms) // period_ms) * period_ms  # the newest frame that has arrived, in ms
        return (T0 + t_cap * DT_US,) * 5
    return utimes


def test_late_frames_do_not_restart_the_settle_but_a_gap_does():
    """Frames at ~11 Hz (a busy machine): each frame's age crosses tactile_stale_s (0.1 s) before the next
    comes, so stale cycles (safety 1) come between fresh ones. mu in band on every fresh frame settles the
    grasp, stable reported on a fresh cycle only; a gap of more than 0.2 s without frames starts it again."""
    cfg = ControllerConfig(stable_hold_s=0.5)
    ctl = GraspController(cfg)
    utimes = _frames_every(90, 15)  # ages 15..105 ms
    outs = {}
    for k in range(200, 2000):
        outs[k] = ctl.step(inp(k, defs=contact_defs(0.5), tactile_utimes=utimes(k)))
    stale = [k for k in outs if outs[k].safety == SAFE_STALE_TACTILE]
    assert stale, "the frames must go stale between arrivals for this test to mean anything"
    first_stable = next(k for k in outs if outs[k].stable)
    assert first_stable - 200 == pytest.approx(500, abs=2)  # 0.5 s after the first fresh cycle in band
    assert all(outs[k].safety == SAFE_OK for k in outs if outs[k].stable)  # never claimed on stale data
    settle = outs[first_stable].settle_time_s
    # a 0.25 s gap without frames (older than 2 x tactile_stale_s): the settle timer starts again
    for k in range(2000, 2250):
        ctl.step(inp(k, defs=contact_defs(0.5), tactile_utimes=utimes(1990)))
    ys = {k: ctl.step(inp(k, defs=contact_defs(0.5), tactile_utimes=(T0 + (k - 10) * DT_US,) * 5))
          for k in range(2250, 2800)}
    again = next(k for k in ys if ys[k].stable)
    assert again - 2250 == pytest.approx(500, abs=2)
    assert ys[again].settle_time_s == settle  # the episode's settle time stays the first one


def test_stale_cycles_reset_the_band_timer_when_longer_than_the_stale_limit():
    """Every frame late by more than 2 x tactile_stale_s (frames 4 Hz): stable is never reported."""
    ctl = GraspController(ControllerConfig(stable_hold_s=0.5))
    utimes = _frames_every(250, 15)
    ys = [ctl.step(inp(k, defs=contact_defs(0.5), tactile_utimes=utimes(k))) for k in range(300, 3000)]
    assert not any(y.stable for y in ys)


# -- replay helpers --------------------------------------------------------------------------------
def test_state_message_round_trip_replays_exactly():
    ctl_a = GraspController()
    recorded = []
    for k in range(600):
        mu = 0.0 if k < 200 else 0.3 + 0.2 * math.sin(k / 30)
        x = inp(k, pos=8000 + k, defs=(mu, mu, 0.0, mu, mu), current_ma=100 + k % 7,
                mode=GRASP if k < 500 else HOLD, estop=400 <= k < 410)
        y = ctl_a.step(x)
        recorded.append(msgs.grasp_state_t.decode(state_message(x, y, seq=k, loop_period_us=1000.0).encode()))
    ctl_b = GraspController()
    for m in recorded:
        y = ctl_b.step(inputs_from_state(m))
        assert (y.command, y.integral, y.mu, y.epsilon, y.stable, y.safety) == (
            m.command, m.integral, m.mu, m.epsilon, m.stable, m.safety)


def test_command_message_carries_tactile_utime():
    ctl = GraspController()
    x = replace(inp(3), tactile_utimes=(T0 + 1, T0 + 5, T0 + 2, T0 + 3, T0 + 4))
    m = command_message(ctl.step(x), x.now_utime)
    assert m.tactile_utime == T0 + 5 and m.utime == x.now_utime


# -- closed loop against the SoftHand plant --------------------------------------------------------
def force_to_deformation(force_n: float, f0: float = 3.0) -> float:
    """A simple monotone stand-in for the TacTip: Delta = 1 - exp(-F / f0)."""
    return 1.0 - math.exp(-max(force_n, 0.0) / f0)


def closed_loop(cfg: ControllerConfig, obj: ScriptedObject, seconds: float, f0: float = 3.0,
                latency_us: int = 15_000, to_delta=None):
    """Controller at 1 kHz, five tactile sensors at 30 Hz (staggered, with capture-to-bus latency)."""
    to_delta = to_delta or (lambda f: force_to_deformation(f, f0))
    plant = SoftHandPlant(contact=obj)
    plant.activate(True)
    ctl = GraspController(cfg)
    defs, tut = [0.0] * 5, [0] * 5
    next_frame = [T0 + i * 6_000 for i in range(5)]
    in_flight: list[tuple[int, int, float, int]] = []
    log = []
    for k in range(int(seconds * 1000)):
        now = T0 + k * DT_US
        for i in range(5):
            if now >= next_frame[i]:  # capture now, arrives latency later
                in_flight.append((next_frame[i] + latency_us, i,
                                  to_delta(plant.finger_force[i]), next_frame[i]))
                next_frame[i] += 33_333
        for item in [f for f in in_flight if f[0] <= now]:
            in_flight.remove(item)
            defs[item[1]], tut[item[1]] = item[2], item[3]
        enc, cur = plant.encoders(), plant.currents_ma()
        y = ctl.step(ControlInputs(now, tuple(defs), tuple(tut), float(enc[0]), now - 500, cur[0], GRASP))
        if y.initialized:
            plant.set_reference(y.reference)
        plant.step(DT_US * 1e-6)
        log.append((k, y, cur[0]))
    return log


@pytest.mark.parametrize("stiffness,f0", [(2.0, 3.0), (0.5, 3.0), (10.0, 1.0)])
def test_closed_loop_reaches_setpoint_and_stable(stiffness, f0):
    obj = ScriptedObject((0.45, 0.5, 0.5, 0.52, 0.55), stiffness_n_per_mm=stiffness)
    log = closed_loop(ControllerConfig(), obj, 5.0, f0=f0)
    first = next(k for k, y, _ in log if y.epsilon)
    settled = next((k for k, y, _ in log if y.stable), None)
    assert settled is not None, "never stable"
    y_end = log[-1][1]
    assert abs(y_end.mu - 0.5) <= 0.025 and y_end.stable
    assert 0 < y_end.settle_time_s <= 3.0  # the paper: 1-3 s from first contact
    assert y_end.settle_time_s == pytest.approx((settled - 500 - first) * 1e-3, abs=0.002)
    assert max(cur for _, _, cur in log) < 350  # a gentle grasp
    # after settling mu stays in band (no oscillation)
    assert all(abs(y.mu - 0.5) <= 0.025 for k, y, _ in log if k >= settled)


def test_closed_loop_with_the_simulated_tactip_force_law():
    """Force -> indentation (the skin's Hertz law) -> Delta (the simulated sensor's curve)."""

    def to_delta(force_n: float) -> float:
        return tactip.deformation_curve(tactip.skin_indentation_mm(max(force_n, 0.0)))

    log = closed_loop(ControllerConfig(), ScriptedObject((0.45, 0.5, 0.5, 0.52, 0.55)), 5.0, to_delta=to_delta)
    y_end = log[-1][1]
    assert y_end.stable and abs(y_end.mu - 0.5) <= 0.025 and 0 < y_end.settle_time_s <= 3.0
