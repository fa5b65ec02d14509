#!/usr/bin/env python3
"""Live Foxglove bridge: the bus as a Foxglove WebSocket server (scene, fingertips, plots, every channel).

    python tools/foxglove_bridge.py [--host 127.0.0.1] [--port 8765] [--channels RE] [--exclude RE]
                                    [--max-json-hz 100] [--no-json] [--queue 5000] [--queue-mb 16]

Open Foxglove, "Open connection" -> Foxglove WebSocket -> ws://HOST:PORT, and import
docs/foxglove-layout.json once. Published (docs/foxglove.md): the views of gentlegrasp.viz on /viz/*
(transforms, 3D scene, fingertip images with their Δ, grasp / hand / handover plots, process health,
a log of events), and every LCM channel as its decoded JSON on CHANNEL/json (at most --max-json-hz
per channel; only while a client subscribes to it). It joins all three LCM groups.

It never holds up the system: normal scheduling, LCM's receive thread only queues, and the queue is
bounded (--queue messages, --queue-mb): when the worker falls behind the oldest messages are dropped
and counted. Counters are in its HEARTBEAT (received, dropped, queue_peak, published, ...) and on exit.
Needs the `viz` extra: pip install -e '.[viz]'.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import re
import sys
import threading
import time
from typing import Any

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import Bus, BusError, decode, resolve_url
from gentlegrasp.comms.channels import type_for_data
from gentlegrasp.logs import JSON_SUFFIX, embedded_utime, json_schema, to_json, type_name
from gentlegrasp.node.runtime import Heartbeat, StopFlag, base_parser, setup_logging
from gentlegrasp.viz import views as viz

log = logging.getLogger("foxglove_bridge")


class DropQueue:
    """A bounded FIFO between LCM's receive thread and the worker: when full (messages or bytes), the
    oldest entries make room and are counted as dropped; nothing ever waits."""

    def __init__(self, max_items: int, max_bytes: int) -> None:
        self.max_items = max(1, max_items)
        self.max_bytes = max(1, max_bytes)
        self._q: collections.deque[tuple[str, bytes, int]] = collections.deque()
        self._bytes = 0
        self._lock = threading.Lock()
        self.dropped = 0
        self.peak = 0

    def put(self, channel: str, data: bytes, t_ns: int) -> None:
        n = len(data)
        with self._lock:
            q = self._q
            while q and (len(q) >= self.max_items or self._bytes + n > self.max_bytes):
                self._bytes -= len(q.popleft()[1])
                self.dropped += 1
            q.append((channel, data, t_ns))
            self._bytes += n
            if len(q) > self.peak:
                self.peak = len(q)

    def get(self) -> tuple[str, bytes, int] | None:
        with self._lock:
            if not self._q:
                return None
            item = self._q.popleft()
            self._bytes -= len(item[1])
            return item

    def __len__(self) -> int:
        return len(self._q)


class Subscribers:
    """Which channels some client subscribes to (the SDK's server listener): work nobody watches is skipped."""

    def __init__(self) -> None:
        self._count: collections.Counter[int] = collections.Counter()
        self._clients: set[int] = set()
        self._lock = threading.Lock()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._count[channel.id] += 1
            self._clients.add(client.id)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._count[channel.id] -= 1
            if self._count[channel.id] <= 0:
                del self._count[channel.id]

    def watched(self, channel_id: int) -> bool:
        return self._count.get(channel_id, 0) > 0

    def any_watched(self, channel_ids: frozenset[int]) -> bool:
        return any(self._count.get(c, 0) > 0 for c in channel_ids)

    @property
    def clients_seen(self) -> int:
        return len(self._clients)


class Bridge:
    """LCM -> DropQueue -> worker thread -> Foxglove channels (views and JSON copies)."""

    def __init__(self, bus: Bus, foxglove: Any, context: Any, *, channels: str, exclude: str | None,
                 max_items: int, max_bytes: int, max_json_hz: float, raw_json: bool,
                 views: viz.Views | None = None) -> None:
        self.fg = foxglove
        self.ctx = context
        self.views = views or viz.Views(viz.VizConfig(tf_hz=30.0, scene_hz=10.0, plot_hz=100.0, image_hz=10.0))
        self.exclude = re.compile(exclude) if exclude else None
        self.q = DropQueue(max_items, max_bytes)
        self.subs = Subscribers()
        self.raw_json = raw_json
        self.json_period_ns = int(1e9 / max_json_hz) if max_json_hz > 0 else 0
        self.view_channels = {
            topic: foxglove.Channel(topic, schema=viz.SCHEMAS[name], context=context,
                                    metadata={"source": "gentlegrasp.viz"})
            for topic, name in viz.topics().items()
        }
        self._view_ids = frozenset(c.id() for c in self.view_channels.values())
        self._json_channels: dict[str, tuple[Any, type]] = {}
        self._next_json: dict[str, int] = {}
        # counters: receive thread (received, excluded) and worker thread (the rest)
        self.received = 0
        self.excluded = 0
        self.processed = 0
        self.views_published = 0
        self.json_published = 0
        self.decimated = 0  # JSON copies left out by --max-json-hz
        self.undecodable = 0
        self.unknown_type = 0
        self.errors = 0
        self._last_error_log = 0.0
        self._stop = threading.Event()
        self.sub = bus.subscribe_bytes(channels, self._on_message, 10_000)
        self.bus = bus
        self._rx = threading.Thread(target=self._rx_loop, name="bridge-rx", daemon=True)
        self._worker = threading.Thread(target=self._work_loop, name="bridge-worker", daemon=True)

    def start(self) -> None:
        self._worker.start()
        self._rx.start()

    def stop(self) -> None:
        self._stop.set()
        self._rx.join(timeout=2.0)
        self._worker.join(timeout=5.0)

    @property
    def alive(self) -> bool:
        return self._rx.is_alive() and self._worker.is_alive()

    # -- receive thread: timestamp and queue, nothing else --------------------------------------
    def _on_message(self, channel: str, data: bytes) -> None:
        self.received += 1
        if self.exclude is not None and self.exclude.fullmatch(channel):
            self.excluded += 1
            return
        self.q.put(channel, data, time.time_ns())

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            if self.bus.handle(0.05):
                self.bus.drain(10_000)

    # -- worker thread ------------------------------------------------------------------------
    def _work_loop(self) -> None:
        while True:
            item = self.q.get()
            if item is None:
                if self._stop.is_set():
                    return
                time.sleep(0.005)
                continue
            try:
                self.handle(*item)
            except Exception as exc:  # one odd message must not end the bridge
                self.errors += 1
                now = time.monotonic()
                if now - self._last_error_log > 1.0:
                    self._last_error_log = now
                    log.error("cannot publish a message of %s (%d so far): %s: %s", item[0], self.errors,
                              type(exc).__name__, exc)

    def handle(self, channel: str, data: bytes, t_ns: int) -> None:
        self.processed += 1
        cls = type_for_data(data)
        if cls is None:
            self.unknown_type += 1
            return
        msg = None
        u = embedded_utime(data, cls)  # the views space their samples by the message's own time
        # no client watches a view: skip them (their state catches up within one message period)
        if self.subs.any_watched(self._view_ids) and self.views.wants(channel, u * 1000 if u else t_ns):
            try:
                msg = decode(cls, data)
            except ValueError:
                self.undecodable += 1
                return
            for topic, obj in self.views.feed(channel, msg, u * 1000 if u else t_ns):
                ch = self.view_channels[topic]
                if self.subs.watched(ch.id()):
                    ch.log(json.dumps(obj, separators=(",", ":"), allow_nan=False).encode(), log_time=t_ns)
                    self.views_published += 1
        if not self.raw_json:
            return
        jc = self._json_channels.get(channel)
        if jc is None or jc[1] is not cls:
            jc = self._json_channel(channel, cls)
        if not self.subs.watched(jc[0].id()):
            return
        if t_ns < self._next_json.get(channel, 0):
            self.decimated += 1
            return
        self._next_json[channel] = t_ns + self.json_period_ns
        if msg is None:
            try:
                msg = decode(cls, data)
            except ValueError:
                self.undecodable += 1
                return
        jc[0].log(to_json(msg), log_time=t_ns)
        self.json_published += 1

    def _json_channel(self, channel: str, cls: type) -> tuple[Any, type]:
        """CHANNEL/json, advertised at the first message (a channel whose type changes is re-advertised)."""
        old = self._json_channels.get(channel)
        if old is not None:
            old[0].close()
        ch = self.fg.Channel(channel + JSON_SUFFIX, schema=json_schema(cls), context=self.ctx,
                             metadata={"lcm_channel": channel, "lcm_type": type_name(cls)})
        self._json_channels[channel] = (ch, cls)
        return self._json_channels[channel]

    def counters(self) -> dict[str, int]:
        return {
            "received": self.received, "dropped": self.q.dropped, "excluded": self.excluded,
            "queue": len(self.q), "queue_peak": self.q.peak, "processed": self.processed,
            "views_published": self.views_published, "json_published": self.json_published,
            "decimated": self.decimated, "undecodable": self.undecodable, "unknown_type": self.unknown_type,
            "errors": self.errors, "clients_seen": self.subs.clients_seen,
        }


def build_parser() -> argparse.ArgumentParser:
    ap = base_parser(__doc__.splitlines()[1], "foxglove_bridge")
    ap.formatter_class = argparse.RawDescriptionHelpFormatter
    ap.epilog = __doc__
    ap.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    ap.add_argument("--port", type=int, default=8765, help="WebSocket port (0: any free port, printed at start)")
    ap.add_argument("--channels", default=".*", help="LCM channel regex to bridge (default all)")
    ap.add_argument("--exclude", default=None, help="regex (full match) of LCM channels to leave out")
    ap.add_argument("--max-json-hz", type=float, default=100.0,
                    help="at most this many JSON copies per second per channel (0: every message)")
    ap.add_argument("--json", action=argparse.BooleanOptionalAction, default=True,
                    help="publish every channel as CHANNEL/json (default on); the /viz views always")
    ap.add_argument("--queue", type=int, default=5000, help="messages queued for the worker before the oldest drop")
    ap.add_argument("--queue-mb", type=float, default=16.0, help="bytes queued before the oldest drop, MB")
    ap.add_argument("--client-backlog", type=int, default=1024,
                    help="messages the server buffers per client (the SDK drops a slow client's oldest)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level, args.name)
    try:
        import foxglove
    except ImportError:
        print(f"{args.name}: error: the foxglove-sdk package is missing; install it with pip install -e '.[viz]'",
              file=sys.stderr)
        return 2
    for opt, rx in (("--channels", args.channels), ("--exclude", args.exclude)):
        try:
            re.compile(rx or "")
        except re.error as exc:
            print(f"{args.name}: error: bad {opt} regex {rx!r}: {exc}", file=sys.stderr)
            return 2
    stop = StopFlag().install()
    try:
        bus = Bus(resolve_url(args.lcm_url), name=args.name)
    except BusError as exc:
        print(f"{args.name}: {exc}", file=sys.stderr)
        return 2
    hb = Heartbeat(bus, args.name)
    ctx = foxglove.Context()
    try:
        bridge = Bridge(bus, foxglove, ctx, channels=args.channels, exclude=args.exclude, max_items=args.queue,
                        max_bytes=int(args.queue_mb * 1e6), max_json_hz=args.max_json_hz, raw_json=args.json)
    except BusError as exc:
        print(f"{args.name}: error: {exc}", file=sys.stderr)
        return 2
    try:
        server = foxglove.start_server(name="gentlegrasp", host=args.host, port=args.port, context=ctx,
                                       server_listener=bridge.subs, message_backlog_size=args.client_backlog)
    except Exception as exc:  # the SDK raises a RuntimeError subclass for a taken port, bad address
        print(f"{args.name}: error: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    bridge.start()
    print(f"{args.name}: listening on ws://{args.host}:{server.port} (Foxglove: Open connection -> Foxglove "
          "WebSocket; layout docs/foxglove-layout.json)", file=sys.stderr, flush=True)
    hb.set(msgs.heartbeat_t.OK, f"ws://{args.host}:{server.port}")
    last_dropped, degraded_until = 0, 0.0
    code = 0
    while not stop:
        stop.wait(0.05)
        if not bridge.alive:
            log.error("a bridge thread has stopped; exiting so that the supervisor restarts the bridge")
            hb.set(msgs.heartbeat_t.FAULT, "bridge thread stopped")
            code = 1
            break
        c = bridge.counters()
        hb.counters.update(c)
        now = time.monotonic()
        if c["dropped"] != last_dropped:
            log.warning("queue full: %d messages dropped so far", c["dropped"])
            last_dropped, degraded_until = c["dropped"], now + 10.0
        if now < degraded_until:
            hb.set(msgs.heartbeat_t.DEGRADED, f"dropped {c['dropped']} messages (queue full)")
        else:
            hb.set(msgs.heartbeat_t.OK, f"ws://{args.host}:{server.port}")
        hb.poll()
    hb.set(msgs.heartbeat_t.STOPPING, "stopping")
    bridge.stop()
    server.stop()
    c = bridge.counters()
    print(f"{args.name}: received {c['received']}, dropped {c['dropped']} (queue peak {c['queue_peak']}), "
          f"published {c['views_published']} view and {c['json_published']} JSON messages, "
          f"JSON copies decimated {c['decimated']}, undecodable {c['undecodable']}, errors {c['errors']}",
          file=sys.stderr, flush=True)
    hb.counters.update(c)
    hb.send()
    return code


if __name__ == "__main__":
    sys.exit(main())
