"""Benchmarks of the MCAP logger against lcm-logger on the same traffic, replay speed, SIGKILL loss.

    python tools/bench_logger.py [small|large|kill|replay|system|all] [--seconds S] [--json] [--rate N]

- small:  20,000 small messages/s (10 channels) for --seconds (default 10; --seconds 60 for a long run)
- large:  5 channels x 30 Hz of 64 KB messages for --seconds
- kill:   SIGKILL the logger mid-recording (--trials N) and measure what was lost
- replay: messages/s of tools/replay.py --fast on the small recording
- system: no traffic of its own: record whatever runs on the bus (e.g. the simulated system) for
          --seconds with both loggers, and report CPU and per-channel capture (--replay LOG: the
          traffic is LOG played back at its own pace instead, e.g. a recorded simulated run). Run it in the same
          network namespace as the system, e.g.
          tools/netns.sh bash -c 'python launch.py --profile sim & sleep 5;
                                  python tools/bench_logger.py system --seconds 30'
- index:  no bus: the writer alone, fed the simulated system's channel mix (~3,200 messages/s) for
          --seconds of log time, as fast as it goes, flushed every 0.25 s of log time, at --chunk-kb
          64 and 1024: chunks written and the memory the writer holds until the file is closed (the
          MCAP summary's chunk index, one entry per chunk and channel), per hour of recording
- writer: no bus: the writer alone, fed every message of a recorded log (--log, e.g. a simulated
          run's) in its order and flushed every 0.25 s of log time, as the logger's writer thread
          would; CPU time (process_time, not wall time) per second of log, in % of one core,
          without and with the JSON copies (previews raw only, at most --json-max-hz (10) a
          channel, as profiles/sim.toml records them)
          and the Foxglove views (--foxglove), the least of --trials runs each. CPU time depends
          far less on the machine's other load than wall time, so it can be taken under chrt -i 0.
Both loggers record at once; "captured" counts distinct messages of the bench channels in each file.
CPU is user+system time of the logger process over the traffic period, in % of one core.
Everything runs in a private network namespace (re-executes itself under tools/netns.sh).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import re
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable

# ---------------------------------------------------------------------------------------------
# publisher child (python tools/bench_logger.py _publish ...)
# ---------------------------------------------------------------------------------------------


def publish(kind: str, rate: float, seconds: float, channels: int, size: int, record: str | None) -> None:
    """Publish sequenced messages at a fixed total rate; print a JSON summary; optionally write
    (seq, channel, utime) of every message to `record` (for the SIGKILL measurement)."""
    import lcm

    import gentlegrasp_msgs as msgs

    lc = lcm.LCM()
    if kind == "small":
        proto = msgs.hand_command_t().encode()  # fingerprint + utime(8) + reference(4) + activate(1) + tactile(8)
        fp = proto[:8]

        def encode(seq: int, utime: int) -> bytes:
            return fp + struct.pack(">qib", utime, seq & 0x7FFFFFFF, 1) + struct.pack(">q", seq)
    else:
        m = msgs.tactile_preview_t()
        m.size = size
        m.data = bytes(size)
        proto = m.encode()
        head = len(proto) - size

        def encode(seq: int, utime: int) -> bytes:
            # fresh random payload per message: incompressible, like PNG previews
            return proto[:8] + struct.pack(">q", utime) + proto[16:head] + struct.pack(">q", seq) + os.urandom(size - 8)
    names = [f"BENCH_{kind.upper()}_{i}" for i in range(channels)]
    log = [] if record else None
    t0 = time.monotonic()
    sent = 0
    end = t0 + seconds
    while True:
        now = time.monotonic()
        if now >= end:
            break
        due = int((now - t0) * rate)
        while sent < due:
            utime = time.time_ns() // 1000
            ch = names[sent % channels]
            lc.publish(ch, encode(sent, utime))
            if log is not None:
                log.append((sent, utime))
            sent += 1
        time.sleep(0.0005)
    if record:
        with open(record, "w") as f:
            json.dump(log, f)
    print(json.dumps({"sent": sent, "seconds": time.monotonic() - t0, "channels": names}), flush=True)


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def lcm_logger_bin() -> str:
    import lcm

    return os.path.realpath(os.path.join(lcm.LCM_BIN_DIR, "lcm-logger"))


def start_loggers(tmp: Path, tag: str, json_copy: bool, extra: list[str] | None = None):
    out = tmp / f"{tag}.mcap"
    lcmfile = tmp / f"{tag}.lcm"
    ours = subprocess.Popen(
        [PY, "-m", "procs.logger", "--out", str(out), "--log-level", "WARNING", "--recv-buf-mb", "4",
         "--json" if json_copy else "--no-json", *(extra or [])],
        stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )
    theirs = subprocess.Popen([lcm_logger_bin(), "-q", "-f", "-l", lcm_logger_url(), str(lcmfile)], cwd=ROOT)
    wait_ready(ours, lcmfile)
    return ours, theirs, out, lcmfile


def wait_ready(ours: subprocess.Popen, lcmfile: Path | None = None, timeout: float = 60.0) -> None:
    """Until our logger reports OK and lcm-logger has written a probe message (a loaded machine can
    take seconds to start Python): no benchmark traffic may go out before both listen."""
    import lcm

    import gentlegrasp_msgs as msgs

    lc = lcm.LCM()
    ok = []

    def on_hb(_ch: str, data: bytes) -> None:
        try:
            hb = msgs.heartbeat_t.decode(data)
        except ValueError:
            return
        if hb.pid == ours.pid and hb.state == msgs.heartbeat_t.OK:
            ok.append(hb)

    sub = lc.subscribe("HEARTBEAT", on_hb)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        lc.handle_timeout(100)
        if ours.poll() is not None:
            raise SystemExit(f"logger exited: {ours.stderr.read() if ours.stderr else ''}")
        if ok and (lcmfile is None or (lcmfile.exists() and lcmfile.stat().st_size > 0)):
            lc.unsubscribe(sub)
            time.sleep(0.2)
            return
        if ok:
            lc.publish("BENCH_PROBE", b"probe")
    raise SystemExit(f"loggers did not start within {timeout:.0f} s")


LCM_LOGGER_BUF = True  # both loggers get a 4 MB socket buffer (ours through --recv-buf-mb): a fair comparison


def lcm_logger_url() -> str:
    url = os.environ["LCM_DEFAULT_URL"]
    if LCM_LOGGER_BUF and "recv_buf_size" not in url:
        url += ("&" if "?" in url else "?") + "recv_buf_size=4194304"
    return url


def stop(p: subprocess.Popen, sig: int = signal.SIGTERM) -> str:
    if p.poll() is None:
        p.send_signal(sig)
    try:
        _, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        _, err = p.communicate()
    return err or ""


def count_mcap(paths, prefix: str) -> Counter:
    from gentlegrasp import logs

    c: Counter = Counter()
    for m in logs.iter_messages(paths, decode=False, on_problem=None):
        if m.channel.startswith(prefix):
            c[m.channel] += 1
    return c


def count_lcm(path: Path, prefix: str) -> Counter:
    from gentlegrasp import logs

    c: Counter = Counter()
    for ev in logs.iter_lcm_log(path, on_problem=None):
        if ev.channel.startswith(prefix):
            c[ev.channel] += 1
    return c


def machine() -> str:
    from gentlegrasp.system.hostinfo import cpu_model

    return f"{os.cpu_count()} cores, {cpu_model()}, Linux {platform.release()}"


# ---------------------------------------------------------------------------------------------
# benchmarks
# ---------------------------------------------------------------------------------------------


def bench_traffic(kind: str, rate: float, seconds: float, channels: int, size: int, json_copy: bool,
                  tmp: Path) -> dict:
    tag = f"{kind}{'_json' if json_copy else ''}"
    ours, theirs, out, lcmfile = start_loggers(tmp, tag, json_copy)
    c0 = (cpu_seconds(ours.pid), cpu_seconds(theirs.pid))
    t0 = time.monotonic()
    pub = subprocess.run(
        [PY, __file__, "_publish", kind, str(rate), str(seconds), str(channels), str(size)],
        capture_output=True, text=True, check=True, cwd=ROOT,
    )
    wall = time.monotonic() - t0
    c1 = (cpu_seconds(ours.pid), cpu_seconds(theirs.pid))
    time.sleep(1.0)  # let both write out their queues
    err = stop(ours)
    stop(theirs)
    info = json.loads(pub.stdout.strip().splitlines()[-1])
    prefix = f"BENCH_{kind.upper()}_"
    from gentlegrasp import logs

    files = logs.series_paths(out)
    got = sum(count_mcap(files, prefix).values())
    got_lcm = sum(count_lcm(lcmfile, prefix).values())
    summary = err.strip().splitlines()[-1] if err.strip() else ""
    return {
        "bench": tag, "rate_target": rate, "seconds": round(info["seconds"], 2), "sent": info["sent"],
        "sent_rate": round(info["sent"] / info["seconds"]),
        "ours_captured": got, "ours_lost": info["sent"] - got,
        "ours_cpu_pct": round(100 * (c1[0] - c0[0]) / wall, 1),
        "lcm_logger_captured": got_lcm, "lcm_logger_lost": info["sent"] - got_lcm,
        "lcm_logger_cpu_pct": round(100 * (c1[1] - c0[1]) / wall, 1),
        "ours_mb": round(sum(p.stat().st_size for p in files) / 1e6, 2),
        "lcm_logger_mb": round(lcmfile.stat().st_size / 1e6, 2),
        "logger_summary": summary, "mcap": str(out),
    }


def bench_kill(trials: int, rate: float, tmp: Path, flush_s: float = 0.25) -> dict:
    """SIGKILL the logger at a random moment; measure which messages sent before the kill are missing."""
    from gentlegrasp import logs

    worst_ms = 0.0
    worst_n = 0
    rows = []
    for k in range(trials):
        out = tmp / f"kill{k}.mcap"
        ours = subprocess.Popen(
            [PY, "-m", "procs.logger", "--out", str(out), "--log-level", "WARNING",
             "--flush-s", str(flush_s)], cwd=ROOT, stderr=subprocess.DEVNULL,
        )
        wait_ready(ours)
        rec = tmp / f"kill{k}.json"
        pub = subprocess.Popen([PY, __file__, "_publish", "small", str(rate), "4", "4", "0", str(rec)],
                               stdout=subprocess.PIPE, text=True, cwd=ROOT)
        time.sleep(random.uniform(1.5, 3.0))
        t_kill = time.time_ns() // 1000
        ours.kill()
        ours.wait()
        pub.communicate()
        sent = json.load(open(rec))
        problems: list = []
        got = set()
        for m in logs.iter_messages(out, decode=False, on_problem=problems.append):
            if m.channel.startswith("BENCH_SMALL_"):
                got.add(struct.unpack_from(">q", m.data, 8 + 13)[0])
        before = [(s, u) for s, u in sent if u <= t_kill]
        lost = [(s, u) for s, u in before if s not in got]
        holes = [s for s, _ in lost if s < max(got, default=-1)]
        window_ms = (t_kill - min(u for _, u in lost)) / 1000 if lost else 0.0
        worst_ms = max(worst_ms, window_ms)
        worst_n = max(worst_n, len(lost))
        rows.append({"trial": k, "sent_before_kill": len(before), "recovered": len(got & {s for s, _ in before}),
                     "lost": len(lost), "loss_window_ms": round(window_ms, 1), "holes": len(holes),
                     "problems": [p.kind for p in problems]})
    return {"bench": "kill", "rate": rate, "flush_s": flush_s, "trials": rows,
            "worst_loss_window_ms": round(worst_ms, 1), "worst_lost_messages": worst_n}


def bench_replay(mcap: Path, tmp: Path) -> dict:
    from gentlegrasp import logs

    n = sum(1 for _ in logs.iter_messages(mcap, decode=False, on_problem=None))
    n_bench = sum(count_mcap(mcap, "BENCH_").values())
    ours, theirs, out, lcmfile = start_loggers(tmp, "replay_capture", False)
    t0 = time.monotonic()
    r = subprocess.run([PY, str(ROOT / "tools/replay.py"), "--fast", str(mcap)],
                       capture_output=True, text=True, cwd=ROOT)
    wall = time.monotonic() - t0
    time.sleep(1.0)
    stop(ours)
    stop(theirs)
    m = re.search(r"published (\d+) messages in ([\d.]+) s \((\d+) msg/s\)", r.stderr)
    got = sum(count_lcm(lcmfile, "BENCH_").values())
    got_ours = sum(count_mcap(logs.series_paths(out), "BENCH_").values())
    return {"bench": "replay --fast", "messages": n, "published": int(m.group(1)) if m else None,
            "replay_rate_msg_s": int(m.group(3)) if m else None, "wall_s_incl_startup": round(wall, 2),
            "bench_messages": n_bench, "ours_captured": got_ours, "lcm_logger_captured": got}


def bench_system(seconds: float, json_copy: bool, tmp: Path, replay: Path | None = None,
                 extra: list[str] | None = None) -> dict:
    ours, theirs, out, lcmfile = start_loggers(tmp, "system", json_copy, extra)
    c0 = (cpu_seconds(ours.pid), cpu_seconds(theirs.pid))
    t0 = time.monotonic()
    if replay is not None:  # the traffic: a recorded log played back at its own pace
        subprocess.run([PY, str(ROOT / "tools/replay.py"), "--quiet", str(replay)], cwd=ROOT, check=False)
        time.sleep(0.5)
    else:
        time.sleep(seconds)
    wall = time.monotonic() - t0
    c1 = (cpu_seconds(ours.pid), cpu_seconds(theirs.pid))
    err = stop(ours)
    stop(theirs)
    from gentlegrasp import logs

    ca = count_mcap(logs.series_paths(out), "")
    cb = count_lcm(lcmfile, "")
    chans = sorted(set(ca) | set(cb))
    return {
        "bench": "system", "seconds": round(wall, 1), "json": json_copy, "replay": str(replay or ""),
        "logger_args": " ".join(extra or []),
        "ours_cpu_pct": round(100 * (c1[0] - c0[0]) / wall, 1),
        "lcm_logger_cpu_pct": round(100 * (c1[1] - c0[1]) / wall, 1),
        "channels": {c: {"ours": ca.get(c, 0), "lcm_logger": cb.get(c, 0)} for c in chans},
        "logger_summary": err.strip().splitlines()[-1] if err.strip() else "",
    }


# The simulated system's channel mix (tools/bench_system.py, rounded): channel, type, rate Hz
SYSTEM_MIX = (("GRASP_STATE", "grasp_state_t", 1000), ("HAND_COMMAND", "hand_command_t", 1000),
              ("HAND_STATE", "hand_state_t", 400), ("SIM_CONTACT", "sim_contact_t", 200),
              ("SIM_ARM", "sim_arm_t", 125), ("ARM_STATE", "arm_state_t", 100),
              ("SIM_MARKERS", "sim_markers_t", 60), ("SIM_OBJECT", "sim_object_t", 50),
              ("HEARTBEAT", "heartbeat_t", 40)) + tuple(
    (f"TACTILE_{f}", "tactile_state_t", 30) for f in ("THUMB", "INDEX", "MIDDLE", "RING", "LITTLE"))


def bench_index(seconds: float, chunk_kb: float, json_copy: bool, tmp: Path) -> dict:
    """Memory the LogWriter keeps for the summary while it records (see the module docstring)."""
    import tracemalloc

    import gentlegrasp_msgs as msgs
    from gentlegrasp.logs import LogWriter

    payloads = []
    for ch, tname, hz in SYSTEM_MIX:
        m = getattr(msgs, tname)()
        m.utime = 1
        payloads.append((ch, m.encode(), 1e9 / hz))
    path = tmp / f"index-{chunk_kb:g}.mcap"
    tracemalloc.start()
    w = LogWriter(path, json=json_copy, chunk_kb=chunk_kb, exact_path=True)
    t0 = time.perf_counter()
    events = sorted((k * period, i) for i, (_c, _d, period) in enumerate(payloads)
                    for k in range(int(seconds * 1e9 / period)))
    next_flush, n = 0.25e9, 0
    base = tracemalloc.get_traced_memory()[0]
    for t, i in events:
        if t >= next_flush:
            w.flush()
            next_flush += 0.25e9
        ch, data, _p = payloads[i]
        w.write(ch, data, int(t) + 1)
        n += 1
    w.flush()
    held = tracemalloc.get_traced_memory()[0] - base
    w.close()
    tracemalloc.stop()
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = len(summary.chunk_indexes) if summary else -1
    return {"bench": "index", "chunk_kb": chunk_kb, "json": json_copy, "log_seconds": seconds, "messages": n,
            "chunks": chunks, "chunks_per_s": round(chunks / seconds, 2), "held_mb": round(held / 1e6, 2),
            "bytes_per_chunk": round(held / max(1, chunks)), "held_mb_per_hour": round(held / 1e6 * 3600 / seconds, 1),
            "file_mb": round(path.stat().st_size / 1e6, 2), "wall_s": round(time.perf_counter() - t0, 1)}


def bench_writer(log: Path, combos: list[tuple[bool, bool]], tmp: Path, repeat: int = 3,
                 json_max_hz: float = 10.0) -> list[dict]:
    """CPU time of LogWriter.write for a recorded log's messages (see the module docstring), for each
    (json, views) combination; the combinations take turns, repeat times, and the least CPU time of
    each counts (the machine's other load only ever adds)."""
    from gentlegrasp.logs import LogWriter, iter_messages

    events = [(m.channel, m.data, m.log_time_ns) for m in iter_messages(log, decode=False, on_problem=None)]
    span_s = (events[-1][2] - events[0][2]) * 1e-9
    no_json = re.compile(r"TACTILE_PREVIEW_.*")
    period = int(1e9 / json_max_hz) if json_max_hz > 0 else 0
    wanted = []  # the JSON copies the logger would write: not previews, at most json_max_hz a channel
    nxt: dict[str, int] = {}
    for ch, _d, t in events:
        due = nxt.get(ch, 0)
        ok = no_json.fullmatch(ch) is None and (not period or t >= due)
        if ok and period:
            nxt[ch] = due + period if t - due < period else t + period
        wanted.append(ok)
    best: dict[tuple[bool, bool], float] = {}
    sizes: dict[tuple[bool, bool], int] = {}
    for k in range(repeat):
        for json_copy, views in combos:
            path = tmp / f"writer-{int(json_copy)}{int(views)}-{k}.mcap"
            w = LogWriter(path, json=json_copy, views=views, exact_path=True)
            c0 = time.process_time()
            next_flush = events[0][2] + 250_000_000
            for (ch, data, t), want in zip(events, wanted, strict=True):
                if t >= next_flush:
                    w.flush()
                    next_flush = t + 250_000_000
                w.write(ch, data, t, json=json_copy and want)
            w.close()
            cpu = time.process_time() - c0
            key = (json_copy, views)
            best[key] = min(cpu, best.get(key, cpu))
            sizes[key] = path.stat().st_size
            path.unlink()
    return [{"bench": "writer", "log": str(log), "json": j, "json_max_hz": json_max_hz, "foxglove": v,
             "messages": len(events), "json_copies": sum(wanted) if j else 0,
             "log_seconds": round(span_s, 2), "cpu_s_best_of": repeat, "cpu_s": round(best[j, v], 3),
             "cpu_pct_of_core": round(100 * best[j, v] / span_s, 2),
             "us_per_message": round(1e6 * best[j, v] / len(events), 2), "file_mb": round(sizes[j, v] / 1e6, 2)}
            for j, v in combos]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_publish"]:
        kind, rate, seconds, channels, size = argv[1], float(argv[2]), float(argv[3]), int(argv[4]), int(argv[5])
        publish(kind, rate, seconds, channels, size, argv[6] if len(argv) > 6 else None)
        return 0
    if os.environ.get("GG_IN_NETNS") != "1":
        os.execvp(str(ROOT / "tools/netns.sh"), [str(ROOT / "tools/netns.sh"), PY, __file__, *argv])
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", nargs="?", default="all",
                    choices=("small", "large", "kill", "replay", "system", "index", "writer", "all"))
    ap.add_argument("--log", type=Path, default=None, help="writer: the recorded log to feed the writer")
    ap.add_argument("--foxglove", action="store_true", help="writer: also with the Foxglove views; system: logger "
                    "--foxglove")
    ap.add_argument("--json-max-hz", type=float, default=10.0,
                    help="writer, system: JSON copies per channel and second, as the logger's --json-max-hz "
                         "(default 10, as profiles/sim.toml; 0: every message)")
    ap.add_argument("--replay", type=Path, default=None,
                    help="system: the traffic is this log, replayed at its own pace (tools/replay.py)")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=20000, help="small messages per second")
    ap.add_argument("--json", action="store_true", help="logger writes JSON copies too")
    ap.add_argument("--both", action="store_true", help="run small/large with and without JSON")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--kill-rate", type=float, default=2000)
    ap.add_argument("--lcm-logger-default-buffer", action="store_true",
                    help="run lcm-logger with the URL as is (LCM's default 208 kB socket buffer)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the recordings in this directory")
    ap.add_argument("--out", type=Path, default=None, help="also write the results as JSON here")
    args = ap.parse_args(argv)
    global LCM_LOGGER_BUF
    LCM_LOGGER_BUF = not args.lcm_logger_default_buffer
    os.environ.setdefault("LCM_DEFAULT_URL", f"udpm://239.255.76.67:{7800 + os.getpid() % 100}?ttl=0")
    results = {"machine": machine(), "lcm_url": os.environ["LCM_DEFAULT_URL"], "results": []}
    print(f"# {results['machine']}", flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_logger_") as td:
        tmp = args.keep or Path(td)
        tmp.mkdir(parents=True, exist_ok=True)
        jsons = [False, True] if args.both else [args.json]
        small = None
        if args.what in ("small", "all", "replay"):
            for j in jsons:
                r = bench_traffic("small", args.rate, args.seconds, 10, 0, j, tmp)
                small = small or Path(r["mcap"])
                results["results"].append(r)
                print(json.dumps(r), flush=True)
        if args.what in ("large", "all"):
            for j in jsons:
                r = bench_traffic("large", 150, args.seconds, 5, 64 * 1024 - 64, j, tmp)
                results["results"].append(r)
                print(json.dumps(r), flush=True)
        if args.what in ("kill", "all"):
            r = bench_kill(args.trials, args.kill_rate, tmp)
            results["results"].append(r)
            print(json.dumps(r), flush=True)
        if args.what in ("replay", "all") and small is not None:
            r = bench_replay(small, tmp)
            results["results"].append(r)
            print(json.dumps(r), flush=True)
        if args.what == "index":
            for kb in (64, 1024):
                r = bench_index(args.seconds, kb, True, tmp)
                results["results"].append(r)
                print(json.dumps(r), flush=True)
        if args.what == "writer":
            if args.log is None:
                ap.error("writer needs --log LOG (a recorded log, e.g. of the simulated system)")
            combos = [(False, False), (True, False)]
            combos += [(False, True), (True, True)] if args.foxglove else []
            for r in bench_writer(args.log, combos, tmp, args.trials, args.json_max_hz):
                results["results"].append(r)
                print(json.dumps(r), flush=True)
        if args.what == "system":
            r = bench_system(args.seconds, args.json, tmp, args.replay,
                             ["--json-exclude", "TACTILE_PREVIEW_.*", "--json-max-hz", f"{args.json_max_hz:g}"]
                             + (["--foxglove"] if args.foxglove else []))
            results["results"].append(r)
            print(json.dumps(r, indent=1), flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
