"""The slip-aware controller's closure limit: a grasp the hand can tighten no further (command at the
closure limit, or held by the current cap) with the fingers in contact and nothing slipping is reported
stable, where the paper's controller waits for a mean Delta it cannot reach."""

from __future__ import annotations

from gentlegrasp.grasp.control import GRASP, OPEN, ControlInputs, ControllerConfig, GraspController
from gentlegrasp.grasp.slip import ShearInput, SlipConfig, SlipController

T0 = 1_700_000_000_000_000


def run(ctl, seconds: float, defs=(0.25,) * 5, current=200, slip_at: float | None = None, position=18600.0,
        creep_per_s: float = 0.0):
    """OPEN 50 ms, then GRASP on a small object: the tips read `defs` (under the band) from the start, so
    the PI closes until the command reaches ref_max. Returns the outputs of every GRASP cycle."""
    out = []
    for k in range(int(seconds * 1000)):
        now = T0 + k * 1000
        mode = OPEN if k < 50 else GRASP
        d = (0.0,) * 5 if k < 50 else tuple(v + creep_per_s * max(0.0, k * 1e-3 - 0.05) for v in defs)
        x = ControlInputs(now_utime=now, deformation=d, tactile_utimes=(now - 20_000,) * 5, position=position,
                          hand_utime=now - 500, current_ma=current, mode=mode)
        t = k * 1e-3
        sh = tuple(ShearInput(now - 20_000, 0.02, 0.0, 120 if k >= 50 else 0,
                              slip_at is not None and t >= slip_at) for _ in range(5))
        y = ctl.step(x, sh) if isinstance(ctl, SlipController) else ctl.step(x)
        if mode == GRASP:
            out.append(y)
    return out


def test_paper_controller_never_settles_at_the_closure_limit():
    ys = run(GraspController(), 12.0)
    assert ys[-1].command == ControllerConfig().ref_max and not any(y.stable for y in ys)


def test_at_the_closure_limit_the_grasp_is_stable_after_the_hold():
    ys = run(SlipController(), 12.0)
    limit = next(i for i, y in enumerate(ys) if y.command >= ControllerConfig().ref_max)
    first = next(i for i, y in enumerate(ys) if y.stable)
    assert 490 <= first - limit <= 510  # closure_stable_s = 0.5 at 1 kHz
    assert all(y.stable for y in ys[first:])
    assert abs(ys[first].settle_time_s - limit * 1e-3) < 0.01  # first contact (GRASP start) -> the limit


def test_a_mu_still_rising_at_the_limit_is_not_yet_stable():
    """The skin creeping after the hand has closed fully: mu still rises towards the band (0.03/s from 0.25)
    and the PI may yet get there, so the closure limit does not claim stable; the band does, as for the
    paper's controller."""
    ys = run(SlipController(), 10.0, creep_per_s=0.03)
    limit = next(i for i, y in enumerate(ys) if y.command >= ControllerConfig().ref_max)
    first = next(i for i, y in enumerate(ys) if y.stable)
    assert first - limit > 2000 and ys[first].mu >= 0.475  # from the band, not the closure limit
    steady = run(SlipController(), 10.0)
    assert any(y.stable and y.mu < 0.475 for y in steady)  # without the creep the limit claims it


def test_incipient_slip_or_the_setting_off_keeps_it_unstable():
    assert not any(y.stable for y in run(SlipController(), 12.0, slip_at=0.0))
    off = SlipController(slip=SlipConfig(closure_stable_s=0.0))
    assert not any(y.stable for y in run(off, 12.0))


def test_the_current_cap_is_a_closure_limit_too():
    """Held below ref_max by the cap (no closing at 330 mA): as firm as this controller may grip."""
    ys = run(SlipController(), 6.0, current=340)
    assert max(y.command for y in ys) < ControllerConfig().ref_max and any(y.stable for y in ys)
