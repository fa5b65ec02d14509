"""gentlegrasp.grasp.slip: the slip-aware controller is the paper's while nothing slips, tightens (never
opens) on load and incipient slip, keeps its own bounds, and replays exactly."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from gentlegrasp.grasp.control import (
    GRASP,
    OPEN,
    RELEASE,
    ConfigError,
    ControlInputs,
    ControllerConfig,
    GraspController,
)
from gentlegrasp.grasp.replaycheck import replay_slip
from gentlegrasp.grasp.slip import (
    GUARD_CURRENT_CAP,
    GUARD_STALE_SHEAR,
    GUARD_TIGHTEN_CAP,
    ShearInput,
    SlipConfig,
    SlipController,
    shear_inputs_from_state,
    slip_state_message,
)
from tools import make_fixtures

ROOT = Path(__file__).resolve().parents[2]

T0 = 1_700_000_000_000_000


def inputs(k: int, defs=(0.5,) * 5, mode=GRASP, position=10000.0, current=120, tactile_age_us=20_000):
    now = T0 + k * 1000
    return ControlInputs(now_utime=now, deformation=tuple(defs), tactile_utimes=(now - tactile_age_us,) * 5,
                         position=position, hand_utime=now - 500, current_ma=current, mode=mode)


def shear(k: int, sx=0.02, slip=False, age_us=20_000, pressed=120):
    now = T0 + k * 1000
    return tuple(ShearInput(now - age_us, sx, 0.0, pressed, slip) for _ in range(5))


def settle(ctl, n=800):
    """OPEN then GRASP at the setpoint until stable (mu = 0.5 exactly)."""
    def step(x, sh):
        return ctl.step(x, sh) if isinstance(ctl, SlipController) else ctl.step(x)

    for k in range(50):
        step(inputs(k, defs=(0.0,) * 5, mode=OPEN), shear(k, pressed=0))
    for k in range(50, n):
        y = step(inputs(k), shear(k))
    assert y.stable
    return n


def test_without_load_or_slip_it_is_the_paper_controller_bit_for_bit():
    from gentlegrasp.grasp.control import inputs_from_state

    states = make_fixtures.simulate_offline(ControllerConfig(), seconds=2.5)  # the paper controller's own run
    slip = SlipController()
    for m in states:
        x = inputs_from_state(m)
        y = slip.step(x, tuple(ShearInput(u, 0.03, -0.01, 100 if d > 0.05 else 0, False)
                               for u, d in zip(x.tactile_utimes, x.deformation, strict=True)))
        assert (y.command, y.integral, y.stable, y.safety) == (m.command, m.integral, m.stable, m.safety)
        assert slip.last.floor == -1.0


def test_a_load_raises_a_floor_and_the_grip_never_opens():
    c = SlipConfig()
    ctl, paper = SlipController(slip=c), GraspController()
    k0 = settle(ctl)
    settle(paper)
    cmd0 = ctl.inner.command
    # the weight comes onto the tips: Delta up (what makes the paper's PI open) and shear moving 0.3 pitch
    for k in range(k0, k0 + 600):
        y = ctl.step(inputs(k, defs=(0.56,) * 5), shear(k, sx=0.02 + 0.3))
        yp = paper.step(inputs(k, defs=(0.56,) * 5))
    load = 0.3 - c.load_deadband
    assert ctl.last.load == pytest.approx(load)
    assert ctl.last.floor == pytest.approx(cmd0 + c.load_ticks_per_pitch * load)
    assert y.command == pytest.approx(ctl.last.floor)  # tightened to the floor, at the closing rate
    assert yp.command < cmd0 - 100  # the paper's controller opened
    for k in range(k0 + 600, k0 + 1600):  # the load goes: the floor comes down slowly
        ctl.step(inputs(k), shear(k))
    assert ctl.last.load == 0.0 and ctl.last.load_ticks == pytest.approx(
        max(0.0, c.load_ticks_per_pitch * load - c.floor_fall_per_s * 1.0), abs=1.0)


def test_it_waits_for_the_stable_grasp():
    ctl = SlipController()
    for k in range(50):
        ctl.step(inputs(k, defs=(0.0,) * 5, mode=OPEN), shear(k, pressed=0))
    for k in range(50, 300):  # closing, not yet stable: a flag and a shear change do nothing
        ctl.step(inputs(k, defs=(0.3,) * 5), shear(k, sx=0.5, slip=True))
    assert ctl.last.floor == -1.0 and ctl.last.slip_ticks == 0.0


def test_incipient_slip_ratchets_the_floor_up():
    c = SlipConfig()
    ctl = SlipController(slip=c)
    k0 = settle(ctl)
    cmd0 = ctl.inner.command
    ctl.step(inputs(k0), shear(k0, slip=True))
    assert ctl.last.slip and ctl.last.slip_ticks == c.slip_ticks
    assert ctl.last.floor == pytest.approx(cmd0 + c.slip_ticks)
    for k in range(k0 + 1, k0 + 100):  # the flag stays up: one onset, one step
        ctl.step(inputs(k), shear(k, slip=True))
    for k in range(k0 + 100, k0 + 2000):  # it goes: the ratchet stays while the grip is in the band
        y = ctl.step(inputs(k), shear(k))
    assert ctl.last.slip_ticks == c.slip_ticks and y.command == pytest.approx(cmd0 + c.slip_ticks)
    k = k0 + 2000
    ctl.step(inputs(k, mode=RELEASE), shear(k))
    ctl.step(inputs(k + 1, mode=GRASP), shear(k + 1))
    assert ctl.last.floor == -1.0 and ctl.last.slip_ticks == 0.0  # a new grasp starts gentle again


def test_a_flag_with_no_load_and_mu_over_the_band_eases_back_to_gentle():
    """A slip flag that nothing bears out (no load on the pins, no further flag, mu over the band because of
    the raise itself): a false alarm, the raise eases at floor_fall_per_s once closure_stable_s has passed."""
    c = SlipConfig()
    ctl = SlipController(slip=c)
    k0 = settle(ctl)
    ctl.step(inputs(k0), shear(k0, slip=True))
    assert ctl.last.slip_ticks == c.slip_ticks
    quiet_ms = int(c.closure_stable_s * 1000)
    for k in range(k0 + 1, k0 + quiet_ms):  # not yet: the flag has not been quiet for closure_stable_s
        ctl.step(inputs(k, defs=(0.55,) * 5), shear(k))
    assert ctl.last.slip_ticks == c.slip_ticks
    ease_ms = int(c.slip_ticks / c.floor_fall_per_s * 1000) + 5
    for k in range(k0 + quiet_ms, k0 + quiet_ms + ease_ms):
        ctl.step(inputs(k, defs=(0.55,) * 5), shear(k))
    assert ctl.last.slip_ticks == 0.0
    k1 = k0 + quiet_ms + ease_ms  # load on the pins (the shear moved past the dead band): the raise holds
    ctl.step(inputs(k1), shear(k1, slip=True))
    for k in range(k1 + 1, k1 + 2000):
        ctl.step(inputs(k, defs=(0.55,) * 5), shear(k, sx=0.5))
    assert ctl.last.slip_ticks == c.slip_ticks and ctl.last.load > 0


def test_stale_shear_leaves_it_blind_and_the_paper_behaviour_back():
    ctl = SlipController()
    k0 = settle(ctl)
    for k in range(k0, k0 + 50):
        ctl.step(inputs(k, defs=(0.56,) * 5), shear(k, sx=0.4, age_us=150_000))  # older than 100 ms
    assert ctl.last.guard == GUARD_STALE_SHEAR and ctl.last.floor == -1.0
    cmd = ctl.inner.command
    ctl.step(inputs(k0 + 50, defs=(0.56,) * 5), shear(k0 + 50, sx=0.4, age_us=150_000))
    assert ctl.inner.command < cmd  # mu above the setpoint and nothing to say it is load: the PI opens


def test_bounds_current_and_tightening():
    ctl = SlipController()
    k0 = settle(ctl)
    cmd = ctl.inner.command
    for k in range(k0, k0 + 300):  # load on, but the current is at the cap: no closing
        ctl.step(inputs(k, current=340), shear(k, sx=0.5))
    assert ctl.last.guard == GUARD_CURRENT_CAP and ctl.last.no_close and ctl.inner.command <= cmd + 1e-9
    small = SlipController(slip=SlipConfig(max_tighten_ticks=50.0))
    k0 = settle(small)
    cmd = small.inner.command
    for k in range(k0, k0 + 2000):
        small.step(inputs(k), shear(k, sx=0.5))
    assert small.last.guard == GUARD_TIGHTEN_CAP and small.last.floor == pytest.approx(cmd + 50.0)
    assert small.inner.command <= cmd + 50.0 + 1e-9


def test_safety_of_the_paper_controller_stays_in_force():
    ctl = SlipController()
    k0 = settle(ctl)
    y = ctl.step(inputs(k0, current=600), shear(k0, sx=0.5))  # over the hard limit: the PI backs off
    assert y.path == "backoff"
    y = ctl.step(replace(inputs(k0 + 1), estop=True), shear(k0 + 1, sx=0.5))
    assert y.path == "estop"


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError, match="current_cap_ma"):
        SlipConfig(current_cap_ma=0).validate()
    with pytest.raises(ConfigError, match="unknown"):
        SlipConfig().with_overrides(nope=1)


# -- replay ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def slip_run():
    return make_fixtures.simulate_offline_slip(ControllerConfig(), SlipConfig())


def test_the_slip_scenario_exercises_the_layer(slip_run):
    states, slips = slip_run
    assert any(s.floor > 0 for s in slips) and any(s.slip_flag for s in slips)
    assert any(s.load_ticks > 300 for s in slips)
    assert {s.guard for s in slips} >= {0, GUARD_STALE_SHEAR}
    assert any(m.stable for m in states) and any(m.mode == RELEASE for m in states)


def test_replay_slip_reproduces_and_catches_a_change(slip_run):
    states, slips = slip_run
    assert replay_slip(states, slips).ok
    i = next(k for k, s in enumerate(slips) if s.load_ticks > 100)
    bad = [type(s).decode(s.encode()) for s in slips]
    bad[i].load_ticks += 1e-6
    res = replay_slip(states, bad)
    assert res.divergence is not None and (res.divergence.index, res.divergence.field) == (i, "load_ticks")
    tampered = [type(s).decode(s.encode()) for s in slips]
    tampered[i].shear_x = [v + 0.2 for v in tampered[i].shear_x]  # the recorded inputs no longer explain it
    assert replay_slip(states, tampered).divergence is not None
    missing = replay_slip(states, slips[:i] + slips[i + 1:])
    assert missing.divergence is None and missing.gaps and missing.compared < len(states)


def test_slip_state_round_trips_its_inputs(slip_run):
    states, slips = slip_run
    s = slips[len(slips) // 2]
    again = slip_state_message(ControlInputs(now_utime=s.utime), shear_inputs_from_state(s),
                               SlipController().last or _out(s), s.seq)
    assert shear_inputs_from_state(again) == shear_inputs_from_state(s)


def _out(s):
    from gentlegrasp.grasp.slip import SlipOutput

    return SlipOutput(s.base_setpoint, s.floor, s.load_ticks, s.slip_ticks, s.load, s.slip_flag, s.no_close, s.guard)


def test_slip_state_bytes_are_lcm_gens_encoding(slip_run):
    """The 1 kHz loop's one-call encoding equals lcm-gen's, on every recorded cycle's record."""
    from gentlegrasp.grasp.slip import slip_state_bytes

    _states, slips = slip_run
    assert slips
    for s in slips:
        x, sh, y = ControlInputs(now_utime=s.utime), shear_inputs_from_state(s), _out(s)
        assert slip_state_bytes(x, sh, y, s.seq) == slip_state_message(x, sh, y, s.seq).encode()
