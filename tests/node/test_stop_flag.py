"""StopFlag and handle_signals_in_thread: a signal ends a process's loops (or runs its handler), whatever
the main thread is doing when it comes."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

from gentlegrasp.node.runtime import StopFlag

ROOT = Path(__file__).resolve().parents[2]

# The main thread polls the flag as fast as it can while a timer signals the process: a handler that
# took a lock the wait holds (threading.Event.set inside Event.wait) deadlocks here within a few rounds,
# and the process then ignores SIGINT and SIGTERM alike.
_STRESS = textwrap.dedent("""
    import os, signal, sys, threading
    from gentlegrasp.node.runtime import StopFlag
    for k in range(300):
        flag = StopFlag().install()
        threading.Timer(0.002 + (k % 7) * 0.0013, os.kill, (os.getpid(), signal.SIGINT)).start()
        while not flag.wait(0):
            pass
        assert flag.signum == signal.SIGINT
    print("300 signals, 300 stops")
""")


def test_a_signal_during_the_flags_own_wait_stops_the_loop():
    p = subprocess.Popen([sys.executable, "-c", _STRESS], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    try:
        out, _ = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
        raise AssertionError(f"the process hung on a signal (deadlocked in its handler): {out[-1000:]}") from None
    assert p.returncode == 0 and "300 signals, 300 stops" in out, out[-2000:]


_EVENT_STRESS = textwrap.dedent("""
    import os, signal, sys, threading
    from gentlegrasp.node.runtime import handle_signals_in_thread
    got = []
    for k in range(300):
        ev = threading.Event()
        handle_signals_in_thread({signal.SIGINT: lambda s, ev=ev: (got.append(s), ev.set())})
        threading.Timer(0.002 + (k % 7) * 0.0013, os.kill, (os.getpid(), signal.SIGINT)).start()
        while not ev.wait(0):
            pass
    assert got == [signal.SIGINT] * 300
    print("300 signals, 300 handlers run")
""")


def test_a_handler_run_in_the_signal_thread_may_set_what_the_main_thread_waits_on():
    """launch.py and tools/replay.py set threading.Events from their handlers, which the main thread waits
    on: run in the signal handler itself that deadlocks (the same loop as above hangs within a few rounds)."""
    p = subprocess.run([sys.executable, "-c", _EVENT_STRESS], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "300 signals, 300 handlers run" in p.stdout, (p.stdout + p.stderr)[-2000:]


def test_set_ends_every_wait_now_and_later():
    flag = StopFlag()
    assert not flag and flag.wait(0.0) is False
    woke: list[bool] = []
    waiter = threading.Thread(target=lambda: woke.append(flag.wait(30.0)))
    waiter.start()
    time.sleep(0.05)
    flag.set()
    waiter.join(10.0)
    assert woke == [True] and flag
    assert flag.wait(30.0) is True  # set stays set: a later wait does not sleep


def test_a_second_signal_exits_at_once():
    code = ("import os, signal, time\n"
            "from gentlegrasp.node.runtime import StopFlag\n"
            "flag = StopFlag().install()\n"
            "os.kill(os.getpid(), signal.SIGTERM)\n"
            "assert flag and flag.signum == signal.SIGTERM\n"
            "os.kill(os.getpid(), signal.SIGINT)\n"
            "time.sleep(30)\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, timeout=60, capture_output=True, text=True)
    assert p.returncode == 128 + signal.SIGINT, (p.returncode, p.stderr[-1000:])
