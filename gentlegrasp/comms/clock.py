"""The run's clock: wall time, or simulated time running slower than wall time.

A simulated system on a machine too slow for real time (its world, controller, driver, sensors and
tracker cannot all keep their rates on the cores there are) runs slower than real time instead of
failing: every process of the run reads a clock that advances `scale` seconds per wall second from
one epoch, so a 1 kHz loop runs at scale x 1 kHz of wall time, a 0.1 s staleness limit is 0.1 s of
the world's time, and the physics, the controller and the operator keep their timing relative to
each other. The run behaves as it would at real time on a faster machine, only slower to watch.
This is what ROS calls simulated time; here the clock is computed, not broadcast: every process
knows the scale and the epoch from its environment (set by launch.py), so there is no clock message
to miss and no process waits for one.

`install()` replaces the functions of the `time` module that read or wait on the clock
(time, time_ns, monotonic, monotonic_ns, perf_counter, perf_counter_ns, sleep) and the timeouts of
select.select and threading.Event.wait, so that every line of the process that keeps time keeps
run time. CPU clocks (process_time, thread_time) are left alone: CPU per wall second is
`cpu / wall_s(run_seconds)`. Kernel stamps (SO_TIMESTAMPNS) are wall time: `run_ns()` converts.
Real hardware has only wall time: a hardware profile never sets a scale (launch.py refuses one).
"""

from __future__ import annotations

import os
import select
import threading
import time

ENV_SCALE = "GENTLEGRASP_TIME_SCALE"
ENV_EPOCH = "GENTLEGRASP_TIME_EPOCH_NS"
MIN_SCALE = 0.05

# The wall clock, kept before install() replaces the time module's functions.
wall_time_ns = time.time_ns
wall_monotonic = time.monotonic
wall_perf_counter = time.perf_counter
_wall_sleep = time.sleep
_wall_select = select.select
_wall_event_wait = threading.Event.wait

scale = 1.0
epoch_ns = 0


def wall_s(run_s: float) -> float:
    """Wall seconds for `run_s` seconds of run time."""
    return run_s / scale


def run_ns(wall_ns: int) -> int:
    """Run time (ns since the epoch) of a wall-clock time in ns, e.g. a kernel's arrival stamp."""
    if scale == 1.0:
        return wall_ns
    return epoch_ns + int((wall_ns - epoch_ns) * scale)


def install(new_scale: float, new_epoch_ns: int) -> None:
    """Make this process keep run time: `new_scale` run seconds per wall second, equal to wall time
    at `new_epoch_ns` (wall ns since the Unix epoch). A scale of 1 leaves every function as it is."""
    global scale, epoch_ns
    if not MIN_SCALE <= new_scale <= 1.0:
        raise ValueError(f"a time scale is in [{MIN_SCALE}, 1] (run seconds per wall second), got {new_scale}")
    scale, epoch_ns = float(new_scale), int(new_epoch_ns)
    if scale == 1.0:
        return
    mono0 = wall_monotonic()
    perf0 = wall_perf_counter()

    def time_ns() -> int:
        return run_ns(wall_time_ns())

    def monotonic() -> float:
        return mono0 + (wall_monotonic() - mono0) * scale

    def perf_counter() -> float:
        return perf0 + (wall_perf_counter() - perf0) * scale

    def sleep(secs: float) -> None:
        _wall_sleep(secs / scale)

    def select_(rlist, wlist, xlist, timeout=None):  # type: ignore[no-untyped-def]
        return _wall_select(rlist, wlist, xlist, None if timeout is None else timeout / scale)

    def event_wait(self: threading.Event, timeout: float | None = None) -> bool:
        return _wall_event_wait(self, None if timeout is None else timeout / scale)

    # As staticmethods (callable since Python 3.10): a library that keeps one as a class attribute
    # (pyserial's Timeout.TIME = time.monotonic) calls it without a self, as it would the builtin.
    time.time_ns = staticmethod(time_ns)
    time.time = staticmethod(lambda: time_ns() / 1e9)
    time.monotonic = staticmethod(monotonic)
    time.monotonic_ns = staticmethod(lambda: int(monotonic() * 1e9))
    time.perf_counter = staticmethod(perf_counter)
    time.perf_counter_ns = staticmethod(lambda: int(perf_counter() * 1e9))
    time.sleep = staticmethod(sleep)
    select.select = staticmethod(select_)
    threading.Event.wait = event_wait  # type: ignore[method-assign]


def start(new_scale: float) -> None:
    """Start a run clock from now: install it in this process and put it in the environment, so the
    processes this one starts keep the same run time (launch.py, a slowed test session)."""
    epoch = wall_time_ns()
    os.environ.update(environment(new_scale, epoch))
    install(new_scale, epoch)


def environment(new_scale: float, new_epoch_ns: int) -> dict[str, str]:
    """The variables that make a child process keep the same run time (read by install_from_env)."""
    return {ENV_SCALE: repr(float(new_scale)), ENV_EPOCH: str(int(new_epoch_ns))}


def install_from_env() -> None:
    """Install the run's clock if this process's environment names one (a process of a slowed run)."""
    text = os.environ.get(ENV_SCALE, "")
    if not text:
        return
    try:
        s = float(text)
        e = int(os.environ.get(ENV_EPOCH, "0"))
    except ValueError:
        raise SystemExit(f"{ENV_SCALE}={text!r} / {ENV_EPOCH}: a number of run seconds per wall second and "
                         "an integer of ns") from None
    if s != 1.0 and e <= 0:
        raise SystemExit(f"{ENV_SCALE}={text} needs {ENV_EPOCH} (the wall ns at which run time equals wall time)")
    try:
        install(s, e)
    except ValueError as exc:
        raise SystemExit(f"{ENV_SCALE}: {exc}") from None
