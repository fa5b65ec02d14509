"""The slip-aware floor starts from where the grasp is: while nothing raises it, its base follows the PI
(which eases off as the skin creeps in a steady hold), so a load tightens from the present grip, not
from the command of the moment the grasp first became stable."""

from __future__ import annotations

from gentlegrasp.grasp.control import GRASP, OPEN, ControlInputs
from gentlegrasp.grasp.slip import ShearInput, SlipConfig, SlipController

T0 = 1_700_000_000_000_000


def step(ctl, k, mu, sx, mode=GRASP):
    now = T0 + k * 1000
    x = ControlInputs(now_utime=now, deformation=(mu,) * 5, tactile_utimes=(now - 20_000,) * 5, position=10000.0,
                      hand_utime=now - 500, current_ma=150, mode=mode)
    sh = tuple(ShearInput(now - 20_000, sx, 0.0, 120 if mu > 0.05 else 0, False) for _ in range(5))
    return ctl.step(x, sh)


def test_a_load_tightens_from_the_present_grip():
    ctl = SlipController()
    c = SlipConfig()
    for k in range(50):
        step(ctl, k, 0.0, 0.0, OPEN)
    k = 50
    while not (y := step(ctl, k, 0.5, 0.02)).stable:
        k += 1
    stable_cmd = y.command
    for _ in range(3000):  # the skin creeps: mu a little above the setpoint, still in the band; the PI eases off
        k += 1
        y = step(ctl, k, 0.52, 0.02 + 0.1 * c.load_deadband)
        assert ctl.last.floor == -1.0  # creep inside the dead band is not load
    before = y.command
    assert before < stable_cmd - 50
    k += 1
    step(ctl, k, 0.52, 0.02 + c.load_deadband + 0.3)  # a load: 0.3 pitch past the dead band
    expected = before + 0.3 * c.load_ticks_per_pitch
    assert abs(ctl.last.floor - expected) < 5.0
