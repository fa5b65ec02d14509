"""What the 1 kHz hand loop's wake-ups cost with no work in them: the floor under the system's budget.

The simulated hand loop crosses three processes a cycle: the controller publishes a command (UDP
multicast), the hand driver writes it to the serial port and waits for the reply, the world's
firmware emulation answers on the pseudo-terminal, and the driver publishes the state back. This
runs the same wiring (the same sockets, the same pty, the same scheduling as profiles/sim.toml)
with no logic in any step, and prints each process's CPU from /proc over the measured seconds:
what the loop would cost if all of its Python were free. Then this process sleeps to the next
millisecond for as long on normal scheduling, doing nothing else: what this machine charges for a
wake-up alone (gentlegrasp.system.hostinfo.wake_cost_us; on a virtual machine far more than the
Python around it).

    tools/netns.sh .venv/bin/python tools/bench_hand_loop_floor.py [--seconds 10] [--rate 1000]
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import struct
import sys
import time
import tty
from multiprocessing import Process, Queue
from typing import Any

from gentlegrasp.system.hostinfo import proc_cpu_s, wake_cost_us

GROUP = "239.255.76.67"
PORT_COMMAND, PORT_STATE = 7701, 7702  # the command and the state, each in its own group (docs/channels.md)


def _rx(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("", port))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, struct.pack("4sl", socket.inet_aton(GROUP),
                                                                          socket.INADDR_ANY))
    s.setblocking(False)
    return s


def _tx() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    return s


def _fifo(priority: int) -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError):
        pass


def controller(rate: float, seconds: float) -> None:
    """A rate keeper: sleep to the next period, read the state, publish a command (+ its own state)."""
    _fifo(50)
    rx, tx = _rx(PORT_STATE), _tx()
    period, nxt, end = 1.0 / rate, time.monotonic(), time.monotonic() + seconds
    command, grasp_state = bytes(60), bytes(120)
    while (now := time.monotonic()) < end:
        nxt += period
        if nxt > now:
            time.sleep(nxt - now)
        try:
            while True:
                rx.recv(2048)
        except BlockingIOError:
            pass
        tx.sendto(command, (GROUP, PORT_COMMAND))
        tx.sendto(grasp_state, (GROUP, PORT_STATE + 10))  # the controller's own state, read only by the logger


def driver(slave: str, seconds: float, out: Any) -> None:
    """Woken by a command: write a request to the serial port, wait for the reply, publish the state (the
    real driver sleeps out its 1 ms period and then reads the bus: the same wake-ups a cycle)."""
    _fifo(45)
    trips: list[float] = []
    rx, tx = _rx(PORT_COMMAND), _tx()
    fd = os.open(slave, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    end, state = time.monotonic() + seconds, bytes(80)
    while time.monotonic() < end:
        if not select.select([rx], [], [], 0.1)[0]:
            continue
        try:
            while True:
                rx.recv(2048)
        except BlockingIOError:
            pass
        t0 = time.perf_counter()
        os.write(fd, bytes(12))  # SET_INPUTS and the next request in one write
        if select.select([fd], [], [], 0.01)[0]:
            os.read(fd, 64)
            trips.append(time.perf_counter() - t0)
        tx.sendto(state, (GROUP, PORT_STATE))
    out.put(sorted(trips))


def world(master: int, rate: float, seconds: float) -> None:
    """A 1 kHz step that does nothing, answering serial requests as they come (the firmware's part)."""
    _fifo(40)
    period, nxt, end = 1.0 / rate, time.monotonic(), time.monotonic() + seconds
    while (now := time.monotonic()) < end:
        if select.select([master], [], [], max(0.0, nxt - now))[0]:
            os.read(master, 64)
            os.write(master, bytes(24))
        if time.monotonic() >= nxt:
            nxt += period


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds (after 1 s of warm-up)")
    ap.add_argument("--rate", type=float, default=1000.0, help="control rate, Hz")
    args = ap.parse_args()
    master, slave_fd = os.openpty()
    tty.setraw(master)
    slave = os.ttyname(slave_fd)
    total = args.seconds + 2.0
    trips_q: Queue = Queue()
    procs = {"world (firmware's part)": Process(target=world, args=(master, args.rate, total)),
             "hand_driver": Process(target=driver, args=(slave, total, trips_q)),
             "grasp_controller": Process(target=controller, args=(args.rate, total))}
    for p in procs.values():
        p.start()
    time.sleep(1.0)
    before = {n: proc_cpu_s(p.pid) for n, p in procs.items()}
    t0 = time.monotonic()
    time.sleep(args.seconds)
    wall = time.monotonic() - t0
    after = {n: proc_cpu_s(p.pid) for n, p in procs.items()}
    trips = trips_q.get(timeout=30.0)
    for p in procs.values():
        p.join()
    print(f"hand loop at {args.rate:g} Hz with no work in it, {wall:.1f} s (% of one core, from /proc):")
    for n in procs:
        print(f"  {n:26s} {100 * (after[n] - before[n]) / wall:6.1f}")
    print(f"  {'total':26s} {100 * sum(after[n] - before[n] for n in procs) / wall:6.1f}")
    if trips:
        q = [trips[min(len(trips) - 1, int(f * len(trips)))] * 1e6 for f in (0.5, 0.9, 0.99)]
        print(f"serial round trip (write to reply read), us: p50 {q[0]:.0f}, p90 {q[1]:.0f}, p99 {q[2]:.0f}, "
              f"max {trips[-1] * 1e6:.0f} ({len(trips)} round trips)")
    us = wake_cost_us(args.seconds, args.rate)  # this process, its children gone
    print(f"a process that only sleeps to the next period at {args.rate:g} Hz: {us * args.rate / 1e4:.1f} % of a core, "
          f"{us:.0f} us a wake-up")
    return 0


if __name__ == "__main__":
    sys.exit(main())
