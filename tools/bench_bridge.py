#!/usr/bin/env python3
"""What the Foxglove bridge costs: a recorded log replayed through it, with a client subscribed to everything.

    python tools/bench_bridge.py LOG [--speed 1 | --fast] [--no-client | --subscribe RE] [--queue 5000]
                                 [--max-json-hz 100]

Starts tools/foxglove_bridge.py, connects a Foxglove WebSocket client (subprotocol foxglove.sdk.v1)
that subscribes to every channel it is offered (--subscribe RE: those whose topic matches; --no-client:
none), replays LOG onto LCM with
tools/replay.py, and prints one JSON line: the bridge's CPU time (user + system, from /proc) over
the replay in % of one core, what it received, dropped, published (its exit summary), and what the
client got (messages, MB/s). CPU time, not wall time: it depends much less on the machine's other
load, so the figure holds under chrt -i 0. Re-executes itself in a private network namespace.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from gentlegrasp.system.hostinfo import proc_cpu_s

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable


class Client(threading.Thread):
    """Subscribes to everything advertised; counts messages and bytes until stopped."""

    def __init__(self, port: int, topics: str) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.topics = re.compile(topics)
        self.messages = 0
        self.bytes = 0
        self.channels = 0
        self.stop_flag = threading.Event()
        self.ready = threading.Event()

    def run(self) -> None:
        asyncio.run(self._run())

    async def _run(self) -> None:
        import websockets

        async with websockets.connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"],
                                      max_size=None) as ws:
            n = 0
            while not self.stop_flag.is_set():
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    j = json.loads(frame)
                    if j["op"] == "advertise":
                        chans = [c for c in j["channels"] if self.topics.fullmatch(c["topic"])]
                        subs = [{"id": n + i, "channelId": c["id"]} for i, c in enumerate(chans)]
                        n += len(subs)
                        self.channels += len(subs)
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        self.ready.set()
                elif frame[0] == 0x01:
                    self.messages += 1
                    self.bytes += len(frame)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if os.environ.get("GG_IN_NETNS") != "1":
        os.execvp(str(ROOT / "tools/netns.sh"), [str(ROOT / "tools/netns.sh"), PY, __file__, *argv])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", type=Path)
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--fast", action="store_true", help="replay as fast as it goes")
    ap.add_argument("--no-client", action="store_true", help="no client: the bridge's cost when nobody watches")
    ap.add_argument("--subscribe", default=".*", metavar="RE",
                    help="the client subscribes to the topics matching RE (default all; '/viz/.*': what the "
                         "layout shows)")
    ap.add_argument("--queue", type=int, default=5000)
    ap.add_argument("--max-json-hz", type=float, default=100.0)
    args = ap.parse_args(argv)
    os.environ.setdefault("LCM_DEFAULT_URL", f"udpm://239.255.76.67:{7900 + 3 * (os.getpid() % 30)}?ttl=0")
    bridge = subprocess.Popen([PY, str(ROOT / "tools/foxglove_bridge.py"), "--port", "0", "--log-level", "WARNING",
                               "--queue", str(args.queue), "--max-json-hz", str(args.max_json_hz)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT)
    buf, port, end = b"", None, time.monotonic() + 60
    while port is None and time.monotonic() < end and bridge.poll() is None:
        if select.select([bridge.stdout], [], [], 0.2)[0]:
            buf += os.read(bridge.stdout.fileno(), 4096)
            m = re.search(rb"listening on ws://[\d.]+:(\d+)", buf)
            port = int(m.group(1)) if m else None
    if port is None:
        print(f"bench_bridge: the bridge did not start: {buf.decode()}", file=sys.stderr)
        return 2
    client = None
    if not args.no_client:
        client = Client(port, args.subscribe)
        client.start()
        client.ready.wait(10)
    time.sleep(1.0)
    c0, t0 = proc_cpu_s(bridge.pid), time.monotonic()
    speed = ["--fast"] if args.fast else ["--speed", str(args.speed)]
    r = subprocess.run([PY, str(ROOT / "tools/replay.py"), *speed, str(args.log)], cwd=ROOT,
                       capture_output=True, text=True)
    time.sleep(0.5)
    c1, wall = proc_cpu_s(bridge.pid), time.monotonic() - t0
    if client is not None:
        client.stop_flag.set()
        client.join(5)
    bridge.send_signal(signal.SIGINT)
    out = buf.decode() + bridge.communicate(timeout=30)[0].decode()
    summary = next((ln for ln in out.splitlines() if "received" in ln and "dropped" in ln), "")
    pub = re.search(r"published (\d+) view and (\d+) JSON", summary)
    m = re.search(r"received (\d+), dropped (\d+) \(queue peak (\d+)\)", summary)
    replayed = re.search(r"published (\d+) messages in ([\d.]+) s", r.stderr)
    result = {
        "bench": "bridge", "log": str(args.log), "replay": "fast" if args.fast else f"speed {args.speed:g}",
        "replayed_messages": int(replayed.group(1)) if replayed else None,
        "replay_s": float(replayed.group(2)) if replayed else None, "wall_s": round(wall, 1),
        "bridge_cpu_pct": round(100 * (c1 - c0) / wall, 1),
        "client": "none" if args.no_client else args.subscribe,
        "received": int(m.group(1)) if m else None, "dropped": int(m.group(2)) if m else None,
        "queue_peak": int(m.group(3)) if m else None,
        "views_published": int(pub.group(1)) if pub else None, "json_published": int(pub.group(2)) if pub else None,
        "client_channels": client.channels if client else 0, "client_messages": client.messages if client else 0,
        "client_mb_per_s": round(client.bytes / 1e6 / wall, 2) if client else 0.0,
        "load_1min": round(os.getloadavg()[0], 2), "summary": summary,
    }
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
