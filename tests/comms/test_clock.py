"""The run's clock (gentlegrasp/comms/clock.py): a run slower than real time keeps one run time in
every process, for reading and for waiting; a process without one keeps wall time untouched."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from gentlegrasp.comms import clock
from gentlegrasp.system import pace

CHILD = r"""
import json, select, threading, time
from gentlegrasp.comms import clock
from gentlegrasp.comms.bus import now_utime
out = {"scale": clock.scale}
w0, r0 = clock.wall_monotonic(), time.monotonic()
p0 = time.perf_counter()
time.sleep(0.1)
out["sleep"] = [clock.wall_monotonic() - w0, time.monotonic() - r0, time.perf_counter() - p0]
w0 = clock.wall_monotonic(); threading.Event().wait(0.05); out["event_wall"] = clock.wall_monotonic() - w0
w0 = clock.wall_monotonic(); select.select([], [], [], 0.05); out["select_wall"] = clock.wall_monotonic() - w0
out["utime"], out["wall_ns"] = now_utime(), clock.wall_time_ns()
out["run_ns_of_wall"] = clock.run_ns(out["wall_ns"])
print(json.dumps(out))
"""


def _child(env_extra: dict[str, str]) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in (clock.ENV_SCALE, clock.ENV_EPOCH)}
    r = subprocess.run([sys.executable, "-c", CHILD], env={**env, **env_extra}, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_a_slowed_process_reads_and_waits_in_run_time() -> None:
    epoch = clock.wall_time_ns() - 10_000_000_000  # the run began 10 s ago
    out = _child(clock.environment(0.25, epoch))
    assert out["scale"] == 0.25
    wall, run, perf = out["sleep"]
    assert wall >= 0.4 and run == pytest.approx(wall * 0.25, rel=0.02) and perf == pytest.approx(run, rel=0.02)
    assert out["event_wall"] >= 0.2 and out["select_wall"] >= 0.2  # 0.05 s of run time each
    # utime: equal to wall time at the epoch, then a quarter as fast; the same mapping as kernel stamps get
    expect_us = (epoch + (out["wall_ns"] - epoch) * 0.25) / 1000
    assert out["utime"] == pytest.approx(expect_us, abs=5_000)
    assert out["run_ns_of_wall"] == epoch + int((out["wall_ns"] - epoch) * 0.25)
    assert out["utime"] < clock.wall_time_ns() / 1000 - 7e6  # 10 s of wall since the epoch are 2.5 s of run time


def test_two_processes_of_one_run_agree_on_its_time() -> None:
    env = clock.environment(0.5, clock.wall_time_ns())
    a, b = _child(env), _child(env)
    for out in (a, b):
        assert out["utime"] == pytest.approx(out["run_ns_of_wall"] / 1000, abs=5_000)
    # b started after a: its run time is later by half the wall time between them
    assert 0 < b["utime"] - a["utime"] == pytest.approx((b["wall_ns"] - a["wall_ns"]) / 2000, abs=10_000)


def test_without_a_run_clock_the_time_module_is_untouched() -> None:
    out = _child({})
    assert out["scale"] == 1.0
    wall, run, _ = out["sleep"]
    assert run == pytest.approx(wall, rel=0.01)
    assert out["utime"] == pytest.approx(out["wall_ns"] / 1000, abs=5_000)
    code = ("import time, gentlegrasp.comms.clock as c; "
            "print(time.monotonic is c.wall_monotonic, time.sleep is c._wall_sleep)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={k: v for k, v in os.environ.items() if k != clock.ENV_SCALE})
    assert r.stdout.split() == ["True", "True"]


@pytest.mark.parametrize("env, says", [
    ({clock.ENV_SCALE: "half"}, "a number"),
    ({clock.ENV_SCALE: "0.5"}, clock.ENV_EPOCH),
    ({clock.ENV_SCALE: "2", clock.ENV_EPOCH: "1"}, "a time scale is in"),
])
def test_a_bad_run_clock_stops_the_process_with_its_name(env: dict[str, str], says: str) -> None:
    base = {k: v for k, v in os.environ.items() if k not in (clock.ENV_SCALE, clock.ENV_EPOCH)}
    r = subprocess.run([sys.executable, "-c", "import gentlegrasp"], env={**base, **env},
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and says in r.stderr


def test_the_scale_follows_the_machine_speed_in_steps() -> None:
    ref = pace.REFERENCE_US
    assert pace.choose_scale(ref * 0.5) == 1.0  # faster than the reference: real time
    assert pace.choose_scale(ref) == 1.0
    assert pace.choose_scale(ref * 1.05) == 0.75  # slower: the headroom, then the step below
    assert pace.choose_scale(ref * 1.1) == 0.67
    assert pace.choose_scale(ref * 1.3) == 0.5
    assert pace.choose_scale(ref * 1.6) == 0.5
    assert pace.choose_scale(ref * 2.0) == 0.33
    assert pace.choose_scale(ref * 3.0) == 0.25
    assert pace.choose_scale(ref * 100) == pace.SCALES[-1]  # never stopped
    assert pace.parse_scale("auto") is None and pace.parse_scale(" AUTO ") is None
    assert pace.parse_scale("0.5") == 0.5
    for bad in ("fast", "0", "1.5", "-1"):
        with pytest.raises(ValueError, match="time_scale"):
            pace.parse_scale(bad)
    assert pace.probe_us(window_s=0.02, windows=2) > 0


def test_a_slow_probe_is_confirmed_before_a_run_is_slowed(monkeypatch: pytest.MonkeyPatch) -> None:
    ref = pace.REFERENCE_US
    readings: list[float] = []

    def fake(*_a: object, **_k: object) -> float:
        return readings.pop(0)

    monkeypatch.setattr(pace, "probe_us", fake)
    readings[:] = [ref * 0.9, ref * 5]
    assert pace.measure_us() == ref * 0.9 and readings == [ref * 5]  # fast at once: one probe
    readings[:] = [ref * 1.3, ref * 0.95, ref * 5]
    assert pace.measure_us() == ref * 0.95 and readings == [ref * 5]  # a busy moment, then real time
    readings[:] = [ref * 2.1, ref * 2.0, ref * 2.2, ref * 0.5]
    assert pace.measure_us() == ref * 2.0 and readings == [ref * 0.5]  # slow three times: slow
