"""The logger's core: a receive thread (every LCM group -> an in-memory queue) and a writer thread (queue ->
LogWriter), so the receive path never waits on the disk. When the writer falls behind, JSON copies and
Foxglove views are skipped first, then whole messages are dropped and counted; a write error is retried
in a new file. procs/logger.py wires it to the bus and the heartbeat.
"""

from __future__ import annotations

import bisect
import collections
import logging
import re
import threading
import time

from gentlegrasp.comms.bus import Bus, BusError
from gentlegrasp.comms.channels import type_for_data

from .copies import CopyPolicy
from .writer import LogWriteError, LogWriter

log = logging.getLogger("logger")


BATCH_S = 0.02  # the receive thread's pause between batches (the kernel stamps each datagram's arrival)
HOLD_NS = 5_000_000  # the newest messages of a batch wait for the next one (the other groups' messages)
SILENT_S = 3.0  # nothing received for this long, not even the logger's own heartbeat: say so


class Recorder:
    """Receive thread (LCM handle -> deque) and writer thread (deque -> LogWriter)."""

    def __init__(
        self, bus: Bus, writer: LogWriter, *, channels: str, exclude: str | None,
        flush_s: float, max_queue_bytes: int, retry_s: float, json_exclude: str | None = None,
        max_unknown_types: int = 16, json_max_hz: float = 0.0,
    ) -> None:
        self.bus = bus
        self.writer = writer
        self.exclude = re.compile(exclude) if exclude else None
        self.copies = CopyPolicy(json_exclude, json_max_hz)  # which messages get a JSON copy
        self.flush_s = flush_s
        self.max_queue_bytes = max_queue_bytes
        self.json_high_water = max_queue_bytes // 8  # above this backlog, skip JSON copies
        self.retry_s = retry_s
        self.q: collections.deque[tuple[str, bytes, int, int]] = collections.deque()
        # single-writer counters (each touched by one thread only, so no lock is needed)
        self.received = 0
        self.bytes_in = 0
        self.dropped = 0  # queue full
        self.excluded = 0
        self.bytes_out = 0
        self.written = 0
        self.lost_to_errors = 0  # taken off the queue while the file was broken
        self.json_skipped = 0
        self.views_skipped = 0  # messages whose Foxglove views were skipped (writer behind)
        self.unknown_dropped = 0  # messages of unknown types beyond max_unknown_types per channel
        self.unexpected_errors = 0  # messages the writer failed on with something other than a file error
        self.max_unknown_types = max_unknown_types
        self._unknown: dict[str, set[bytes]] = {}
        self._last_unexpected_log = 0.0
        self.queue_peak = 0
        self.error: str = ""  # last write error; "" when healthy
        self.error_count = 0
        self._seq: dict[str, int] = {}
        # log_time: a monotonic clock anchored to the wall clock once, so it never steps backwards
        self._wall0 = time.time_ns()
        self._mono0 = time.monotonic_ns()
        self._last_t = 0
        self._batch: list[tuple[str, bytes, int, int]] = []  # one drain's messages, put in arrival order
        self._seen_received = 0  # silent_s() (the heartbeat thread's): received, and when it last changed
        self._seen_at = time.monotonic()
        self._stop_rx = threading.Event()
        self._rx_done = threading.Event()
        self._stop_wr = threading.Event()
        try:
            self.sub = bus.subscribe_bytes(channels, self._on_message, 100_000)  # every group
        except BusError as exc:  # LCM returns no subscription for a regex it cannot compile
            raise re.error(f"LCM refused the channel regex {channels!r}") from exc
        self._rx = threading.Thread(target=self._rx_loop, name="logger-rx", daemon=True)
        self._wr = threading.Thread(target=self._wr_loop, name="logger-wr", daemon=True)

    def start(self) -> None:
        self._wr.start()
        self._rx.start()

    @property
    def writing(self) -> bool:
        return self._wr.is_alive()

    @property
    def receiving(self) -> bool:
        """The receive thread runs (until stop() ends it): a logger that no longer receives records nothing
        while its heartbeat still looks healthy, so procs/logger.py exits for a restart."""
        return self._rx.is_alive() or self._stop_rx.is_set()

    @property
    def queue_bytes(self) -> int:
        return self.bytes_in - self.bytes_out

    # -- receive thread -----------------------------------------------------------------------
    def _on_message(self, channel: str, data: bytes) -> None:
        # read in a batch: the kernel's arrival time (wall clock); _commit puts the batch in that order
        t = self.bus.arrival_ns or self._wall0 + (time.monotonic_ns() - self._mono0)
        self.received += 1
        if self.exclude is not None and self.exclude.fullmatch(channel):
            self.excluded += 1
            return
        seq = self._seq.get(channel, 0)  # per channel, counts drops too: a gap in sequence = dropped here
        self._seq[channel] = seq + 1
        if type_for_data(data) is None:
            # Not one of our types. The writer registers an MCAP schema and channel per fingerprint, so
            # random bytes would add one per message (MCAP ids are 16-bit: the writer thread would die
            # after 65535). Keep the first few distinct fingerprints per channel as evidence; count the rest.
            seen = self._unknown.setdefault(channel, set())
            fp = bytes(data[:8])
            if fp not in seen:
                if len(seen) >= self.max_unknown_types:
                    self.unknown_dropped += 1
                    return
                seen.add(fp)
        if self.bytes_in - self.bytes_out + len(data) > self.max_queue_bytes:
            self.dropped += 1
            return
        self.bytes_in += len(data)
        self._batch.append((channel, data, t, seq))

    def _commit(self, horizon_ns: int | None = None) -> None:
        """Queue the batch's messages stamped up to horizon_ns (all of them without one) in the order they
        arrived; the newer ones wait for the next batch. The bus reads one group's socket after another,
        so a batch holds each group's messages in a row; sorted by the kernel's stamps, every message keeps
        its own arrival time. A message of one group that arrived while another group's socket was being
        read comes in the next drain, so the newest messages of this one wait for it (horizon_ns). Log
        times never step backwards: a message stamped before the last batch's newest (it came later than
        the horizon allowed for) is logged at that time."""
        batch = self._batch
        if not batch:
            return
        batch.sort(key=lambda m: m[2])  # stable: one channel's messages stay in sequence
        n = len(batch) if horizon_ns is None else bisect.bisect_right(batch, horizon_ns, key=lambda m: m[2])
        if n == 0:
            return
        last = self._last_t
        q = self.q
        for channel, data, t, seq in batch[:n]:
            if t < last:
                t = last
            q.append((channel, data, t, seq))
        self._last_t = max(last, batch[n - 1][2])
        del batch[:n]

    def _rx_loop(self) -> None:
        """Take what has arrived in batches (BATCH_S apart): the socket buffers hold seconds of traffic, and
        reading ~3,000 messages/s one wake-up at a time cost more than recording them."""
        bus = self.bus
        try:
            while not self._stop_rx.is_set():
                if bus.handle(0.05):
                    # every datagram stamped before this is in its socket now, and the drain reads every
                    # socket until it is empty (HOLD_NS: the kernel stamps a datagram before it queues it)
                    horizon = time.time_ns() - HOLD_NS
                    bus.drain(100_000)
                    self._commit(horizon)
                    self._stop_rx.wait(BATCH_S)
                else:  # nothing came for a while: nothing can arrive out of order, the held ones go too
                    self._commit()
            bus.drain(1_000_000)
            self._commit()
        except Exception:
            log.exception("the receive thread failed")  # the thread ends; the logger sees it not receiving
            self._commit()
        finally:
            self._rx_done.set()

    # -- writer thread ------------------------------------------------------------------------
    def _wr_loop(self) -> None:
        w = self.writer
        q = self.q
        next_flush = time.monotonic() + self.flush_s
        retry_at = 0.0
        while True:
            try:
                channel, data, t, seq = q.popleft()
            except IndexError:
                if self._rx_done.is_set() and self._stop_wr.is_set():
                    break
                now = time.monotonic()
                if now >= next_flush:
                    next_flush = now + self.flush_s
                    self._flush()
                if w.broken is not None and now >= retry_at:
                    retry_at = self._retry(now)
                time.sleep(BATCH_S)  # the receive thread queues in batches this far apart
                continue
            self.bytes_out += len(data)
            if w.broken is not None:
                self.lost_to_errors += 1
                now = time.monotonic()
                if now >= retry_at:
                    retry_at = self._retry(now)
                continue
            want_json = w.json and self.copies.wanted(channel) and self.copies.due(channel, t)
            if want_json and (self.bytes_in - self.bytes_out) >= self.json_high_water:
                want_json = False
                self.json_skipped += 1
            try:
                w.write(channel, data, t, sequence=seq, json=want_json, views=self._views_wanted())
                self.written += 1
            except LogWriteError as exc:
                self.lost_to_errors += 1
                self._on_error(exc)
                retry_at = time.monotonic() + self.retry_s
                continue
            except Exception as exc:  # one message the writer cannot take must not end the recording
                self.lost_to_errors += 1
                self.unexpected_errors += 1
                now = time.monotonic()
                if now - self._last_unexpected_log > 1.0:
                    self._last_unexpected_log = now
                    log.error("cannot record a message on %s (%d so far): %s: %s", channel,
                              self.unexpected_errors, type(exc).__name__, exc)
                continue
            now = time.monotonic()
            if now >= next_flush:
                next_flush = now + self.flush_s
                self._flush()
        self._flush()

    def _views_wanted(self) -> bool:
        """The Foxglove views (--foxglove) while the writer keeps up; skipped and counted when it falls
        behind, like the JSON copies."""
        if self.writer.views is None:
            return False
        if (self.bytes_in - self.bytes_out) >= self.json_high_water:
            self.views_skipped += 1
            return False
        return True

    def _flush(self) -> None:
        if self.writer.broken is not None:
            return
        try:
            self.writer.flush()
        except LogWriteError as exc:
            self._on_error(exc)

    def _on_error(self, exc: LogWriteError) -> None:
        self.error_count += 1
        self.error = str(exc)
        log.error("%s; what was written so far is kept; retrying in a new file every %g s", exc, self.retry_s)

    def _retry(self, now: float) -> float:
        try:
            path = self.writer.recover()
        except LogWriteError as exc:
            self.error = str(exc)
            return now + self.retry_s
        log.warning("recording resumed in %s (%d messages lost while the log was unwritable)",
                    path, self.lost_to_errors)
        self.error = ""
        return now

    # -- shutdown -----------------------------------------------------------------------------
    def stop(self) -> None:
        """Stop receiving, write out everything queued, finish the file (summary)."""
        self._stop_rx.set()
        self._rx.join(timeout=2.0)
        self._rx_done.set()
        self._stop_wr.set()
        self._wr.join()
        try:
            self.bus.unsubscribe(self.sub)
        except Exception:
            pass

    def silent_s(self, now: float | None = None) -> float:
        """Seconds since the receive count last rose (as seen by this method's caller, the heartbeat loop):
        over SILENT_S the bus or the receive thread is stuck, since every process (the logger too)
        heartbeats several times a second."""
        now = time.monotonic() if now is None else now
        if self.received != self._seen_received:
            self._seen_received, self._seen_at = self.received, now
        return now - self._seen_at

    def kernel_dropped(self) -> int | None:
        """Messages lost before they reached this logger: datagrams its sockets had no room for (the
        receive thread read too late). None when the bus cannot tell."""
        count = getattr(self.bus, "kernel_dropped", None)
        return count() if count is not None else None

    def counters(self) -> dict[str, int]:
        depth = len(self.q) + len(self._batch)  # received and not yet written, the drain under way included
        self.queue_peak = max(self.queue_peak, depth)
        kernel = self.kernel_dropped()
        return {
            "received": self.received,
            "written": self.written,
            "dropped": self.dropped,
            "lost_to_errors": self.lost_to_errors,
            "json_written": self.writer.json_messages,
            "json_skipped": self.json_skipped,
            "views_written": self.writer.view_messages,
            "views_skipped": self.views_skipped,
            "view_errors": self.writer.view_errors,
            "excluded": self.excluded,
            "queue": depth,
            "silent_ms": int(1000 * self.silent_s()),
            "queue_peak": self.queue_peak,
            "bytes_written": self.writer.bytes_written,
            "files": len(self.writer.files),
            "write_errors": self.error_count,
            "unknown_dropped": self.unknown_dropped,
            "unexpected_errors": self.unexpected_errors,
            **({"kernel_dropped": kernel} if kernel is not None else {}),
        }
