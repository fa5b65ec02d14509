"""The paper's deployment: processes placed on hosts by the profile, waited for by their heartbeats, and a
fingertip host's clock offset judged by the controller (docs/multihost.md)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.grasp.control import SAFE_MISSING_SENSOR, SAFE_OK, GraspController
from gentlegrasp.grasp.inputs import InputCache
from gentlegrasp.node.runtime import heartbeat_counters
from gentlegrasp.system.profile import ProfileError, hosts, load_profile, parse_profile

ROOT = Path(__file__).resolve().parents[2]
RING = channels.FINGERS.index("ring")


def tactile(finger: int, utime: int, d: float, processing_us: int = 0) -> msgs.tactile_state_t:
    m = msgs.tactile_state_t()
    m.utime, m.finger, m.deformation, m.processing_us = utime, finger, d, processing_us
    return m


# -- the controller's view of a fingertip host's clock ------------------------------------------------
def test_cache_corrects_a_fingertip_host_40_ms_ahead_and_reports_it() -> None:
    """Frames from a host 40 ms ahead were refused as 'from the future' (the finger missing: the grasp never
    closed); now they are taken, on this host's clock, and the offset is reported."""
    c = InputCache(clock_tolerance_s=0.02)
    ch = channels.TACTILE_CHANNELS
    t0 = now_utime()
    for k in range(30):
        true = t0 + k * 33_333  # capture time on the controller's clock
        for i in range(5):
            off = 40_000 if i == RING else 0
            c.on_tactile(tactile(i, true + off, 0.1, processing_us=6_000), ch[i], true + 6_000 + 400)
    assert c.counters["rejected"] == 0 and c.counters["tactile_frames"] == 150
    last = t0 + 29 * 33_333
    assert c.tactile_utimes[RING] == last + 400  # within the quickest delivery of the truth
    assert all(c.tactile_utimes[i] == last for i in range(5) if i != RING)  # synchronised: their own stamps
    note = c.clock_check()
    assert note == "clocks: ring ahead (corrected)"
    assert c.counters["clock_ring_us"] == 39_600 and c.counters["clock_thumb_us"] == -400
    h = msgs.hand_state_t()
    h.utime, h.position, h.current_ma = last, [0, 0, 0], [40, 40]
    c.on_hand(h, channels.HAND_STATE, last + 500)
    y = GraspController().step(c.inputs(last + 7_000))
    assert y.safety == SAFE_OK, y


def test_cache_refuses_a_lead_beyond_the_bound_as_before() -> None:
    from gentlegrasp.comms.clocksync import ClockConfig

    c = InputCache(clock_cfg=ClockConfig(max_lead_s=0.02))
    now = now_utime()
    c.on_tactile(tactile(RING, now + 40_000, 0.3), channels.TACTILE_CHANNELS[RING], now)
    assert c.tactile_utimes[RING] == 0 and c.counters["rejected"] == 1
    assert c.clock_check() == "clocks: ring too far ahead (refused)"
    assert GraspController().step(c.inputs(now)).safety == SAFE_MISSING_SENSOR


def test_controller_process_takes_a_skewed_fingertip_and_says_so(procs, lcm_url: str) -> None:
    """The process: one finger's frames stamped 40 ms ahead; the grasp state is SAFE_OK with that finger's
    time corrected, and the heartbeat carries the bound and the note."""
    bus = Bus(lcm_url)
    states: list = []
    beats: list = []
    bus.subscribe(channels.GRASP_STATE, msgs.grasp_state_t, lambda m, c, r: states.append(m), queue=5000)
    bus.subscribe(channels.HEARTBEAT, msgs.heartbeat_t,
                  lambda m, c, r: beats.append(m) if m.name == "grasp_controller" else None)
    procs.start("-m", "procs.grasp_controller", "--rate", "200", "--log-level", "WARNING")
    end = time.monotonic() + 20
    next_hand = next_tac = 0
    sent_ring: list[int] = []
    try:
        while time.monotonic() < end:
            now = now_utime()
            if now >= next_hand:
                h = msgs.hand_state_t()
                h.utime, h.position, h.current_ma, h.active = now, [0, 0, 0], [40, 40], True
                bus.publish(channels.HAND_STATE, h)
                next_hand = now + 5_000
            if now >= next_tac:
                for i, ch in enumerate(channels.TACTILE_CHANNELS):
                    u = now + (40_000 if i == RING else 0)
                    bus.publish(ch, tactile(i, u, 0.0))
                sent_ring.append(now)
                next_tac = now + 33_333
            bus.handle(0.001)
            hb = beats[-1] if beats else None
            if hb is not None and "ring ahead (corrected)" in hb.detail and states and states[-1].safety == SAFE_OK:
                break
    finally:
        bus.close()
    assert beats, "no heartbeat from the controller"
    hb = beats[-1]
    counters = heartbeat_counters(hb)
    assert "ring ahead (corrected)" in hb.detail, hb.detail
    assert 30_000 < counters["clock_ring_us"] <= 40_000 and abs(counters["clock_thumb_us"]) < 10_000, counters
    s = states[-1]
    assert s.safety == SAFE_OK
    ring_t = s.tactile_utimes[RING]
    assert any(0 <= ring_t - t < 10_000 for t in sent_ring), "the ring finger's time is not on the PC's clock"


# -- profiles and launch.py -----------------------------------------------------------------------------
def test_host_field_is_parsed_and_checked(tmp_path: Path) -> None:
    p = parse_profile('[[process]]\nname = "a"\ncmd = ["x.py"]\nhost = "pi-a"\n[[process]]\nname = "b"\n'
                      'cmd = ["x.py"]\n')
    assert p.process("a").host == "pi-a" and p.process("b").host == "" and hosts(p) == ["", "pi-a"]
    with pytest.raises(ProfileError) as e:
        parse_profile('[[process]]\nname = "a"\ncmd = ["x.py"]\nhost = "pi a"\n', "bad.toml")
    assert e.value.line == 4 and e.value.field == "a.host"
    with pytest.raises(ProfileError, match="needs heartbeat = true"):
        parse_profile('[[process]]\nname = "a"\ncmd = ["x.py"]\nhost = "pi-a"\nheartbeat = false\n')


def test_multihost_profile_is_the_sim_profile_placed_on_hosts() -> None:
    """profiles/sim-multihost.toml must not drift from profiles/sim.toml: the same processes and settings,
    the five sensors each on its own host, ttl=1, in real time (the hosts keep one clock)."""
    sim, mh = load_profile(ROOT / "profiles" / "sim.toml"), load_profile(ROOT / "profiles" / "sim-multihost.toml")
    assert sim.vars["time_scale"] == "auto" and mh.vars["time_scale"] == "1"
    assert mh.vars == {**sim.vars, "time_scale": "1"}
    assert [p.name for p in mh.processes] == [p.name for p in sim.processes]
    for a, b in zip(sim.processes, mh.processes, strict=True):
        want = asdict(a)
        if a.name.startswith("tactile_"):
            want["host"] = "pi-" + a.name.removeprefix("tactile_")
        assert asdict(b) == want, a.name
    assert mh.lcm_url is not None and mh.lcm_url.endswith("ttl=1")
    head = {k: v for k, v in vars(sim).items()
            if k not in ("path", "name", "description", "processes", "lcm_url", "vars")}
    assert head == {k: v for k, v in vars(mh).items() if k in head}


def _launch(args: list[str], lcm_url: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "launch.py", "--no-colour", *args], cwd=ROOT,
                            env=dict(os.environ, LCM_DEFAULT_URL=lcm_url), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


TWO_HOSTS = """
[profile]
release_wait_s = 0.0
[[process]]
name = "world"
cmd = ["tests/procs/dummy.py", "--name", "world", "--ready-after", "2"]
[[process]]
name = "sensor"
host = "pi-a"
after = ["world"]
cmd = ["tests/procs/dummy.py", "--name", "sensor"]
ready_timeout_s = 20.0
[[process]]
name = "ctl"
after = ["sensor"]
cmd = ["tests/procs/dummy.py", "--name", "ctl"]
"""


def test_each_host_starts_its_own_processes_and_waits_for_the_others(tmp_path: Path, lcm_url: str) -> None:
    prof = tmp_path / "p.toml"
    prof.write_text(TWO_HOSTS)
    main = _launch(["--profile", str(prof), "--duration", "14"], lcm_url)
    time.sleep(4.0)  # pi-a comes up late: the main host says what it waits for meanwhile
    pi = _launch(["--profile", str(prof), "--host", "pi-a", "--duration", "10"], lcm_url)
    out_main, _ = main.communicate(timeout=60)
    out_pi, _ = pi.communicate(timeout=60)
    assert main.returncode == 0 and pi.returncode == 0, out_main + out_pi
    # the main host ran world and ctl, not the sensor; ctl only once the sensor on pi-a was ready
    assert "[world" in out_main and "[ctl" in out_main and "[sensor" not in out_main
    assert "on host main: 2, the others on pi-a" in out_main
    assert out_main.index("sensor ready after") < out_main.index("ctl ready after")
    assert "waiting for sensor (on pi-a: no heartbeat yet); ctl (not started: after sensor)" in out_main, out_main
    # pi-a ran the sensor once the main host's world was ready
    assert "[sensor" in out_pi and "[world" not in out_pi and "[ctl" not in out_pi
    assert out_pi.index("world ready after") < out_pi.index("sensor ready after")
    assert "all 3 processes ready" in out_main and "all 3 processes ready" in out_pi


def test_a_remote_process_that_never_reports_ends_the_run_naming_its_host(tmp_path: Path, lcm_url: str) -> None:
    prof = tmp_path / "p.toml"
    prof.write_text(TWO_HOSTS.replace("ready_timeout_s = 20.0", "ready_timeout_s = 2.0"))
    r = subprocess.run([sys.executable, "launch.py", "--no-colour", "--profile", str(prof), "--duration", "30"],
                       cwd=ROOT, env=dict(os.environ, LCM_DEFAULT_URL=lcm_url), capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1, r.stdout
    assert re.search(r"sensor not ready \d+ s after it was due on host pi-a; is `launch.py --host pi-a` running there",
                     r.stdout), r.stdout
    assert "[ctl" not in r.stdout
    r = subprocess.run([sys.executable, "launch.py", "--profile", str(prof), "--host", "pi-b"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "no process of" in r.stderr and "pi-a" in r.stderr


# -- the whole system across hosts ------------------------------------------------------------------------
class Lab:
    """Hosts as network namespaces (each with its own hostname) on one virtual bridge, all inside this test's
    private network namespace (tools/netns.sh): nothing leaves this machine. close() removes everything."""

    SUBNET = "10.77.0"

    def __init__(self) -> None:
        self.holders: dict[str, subprocess.Popen] = {}
        self.links: list[str] = []
        self.bridge = ""

    @staticmethod
    def _run(*cmd: str) -> None:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
        if r.returncode:
            raise RuntimeError(f"{' '.join(cmd)}: {r.stderr.strip()}")

    def add_bridge(self) -> None:
        self._run("ip", "link", "add", "ggbr0", "type", "bridge", "mcast_snooping", "0")
        self.bridge = "ggbr0"
        self._run("ip", "link", "set", "ggbr0", "up")

    def add_host(self, name: str) -> list[str]:
        """A host named `name` on the bridge; returns the command prefix that runs a command on it."""
        n = len(self.holders) + 1
        p = subprocess.Popen(["unshare", "-n", "-u", "--", "sh", "-c", f"hostname {name} && exec sleep 100000"],
                             start_new_session=True)
        self.holders[name] = p
        ours = os.readlink("/proc/self/ns/net")
        end = time.monotonic() + 10
        while time.monotonic() < end:  # until the holder is in its namespace with its name
            try:
                if (os.readlink(f"/proc/{p.pid}/ns/net") != ours
                        and Path(f"/proc/{p.pid}/comm").read_text().strip() == "sleep"):
                    break
            except OSError:
                pass
            time.sleep(0.02)
        enter = ["nsenter", "-t", str(p.pid), "-n", "-u", "--"]
        out, inside = f"gg{n}a", f"gg{n}b"
        self._run("ip", "link", "add", out, "type", "veth", "peer", "name", inside)
        self.links.append(out)
        self._run("ip", "link", "set", inside, "netns", str(p.pid))
        self._run("ip", "link", "set", out, "master", self.bridge, "up")
        for cmd in (("ip", "link", "set", "lo", "up"), ("ip", "link", "set", inside, "name", "eth0"),
                    ("ip", "addr", "add", f"{self.SUBNET}.{n}/24", "dev", "eth0"),
                    ("ip", "link", "set", "eth0", "multicast", "on", "up"),
                    ("ip", "route", "add", "224.0.0.0/4", "dev", "eth0")):
            self._run(*enter, *cmd)
        return enter

    def close(self) -> None:
        for p in self.holders.values():
            if p.poll() is None:
                os.killpg(p.pid, 9)
            p.wait()
        for link in self.links:  # gone with their peers' namespaces; make sure
            subprocess.run(["ip", "link", "del", link], capture_output=True)
        if self.bridge:
            subprocess.run(["ip", "link", "del", self.bridge], capture_output=True)

    def leftovers(self) -> list[str]:
        out = subprocess.run(["ip", "-o", "link", "show"], capture_output=True, text=True).stdout
        links = [ln.split(":")[1].strip().split("@")[0] for ln in out.splitlines()
                 if ln.split(":")[1].strip().startswith(("gg", "ggbr"))]
        alive = [n for n, p in self.holders.items() if p.poll() is None]
        return links + [f"namespace of {n}" for n in alive]


SKEWED, SKEW_MS = "ring", 40


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        try:
            os.killpg(p.pid, 2)
            p.wait(timeout=15)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(p.pid, 9)
            p.wait()


@pytest.mark.system
@pytest.mark.timeout(500)
def test_the_papers_deployment_across_hosts_with_one_clock_40_ms_ahead(tmp_path: Path, lcm_url: str) -> None:
    """profiles/sim-multihost.toml on six hosts (the PC and a Pi per fingertip) joined by a bridge, LCM with
    ttl=1, pi-ring's clock 40 ms ahead: the controller corrects it and says so, the handover succeeds, and
    the PC's MCAP log holds every channel from every host."""
    if os.environ.get("GG_IN_NETNS") != "1":
        pytest.skip("builds a virtual network: run inside tools/netns.sh's private namespace")
    url = lcm_url.replace("ttl=0", "ttl=1")
    log = tmp_path / "run.mcap"
    lab = Lab()
    launches: dict[str, subprocess.Popen] = {}
    outs: dict[str, str] = {}
    prof = ["--profile", "profiles/sim-multihost.toml", "--lcm-url", url, "--no-colour"]
    try:
        lab.add_bridge()
        pc = lab.add_host("pc")
        sensors = {f: lab.add_host(f"pi-{f}") for f in channels.FINGERS}
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.pop("LCM_DEFAULT_URL", None)
        for f, enter in sensors.items():
            e = dict(env, GENTLEGRASP_TEST_CLOCK_OFFSET_MS=str(SKEW_MS)) if f == SKEWED else env
            launches[f] = subprocess.Popen([*enter, sys.executable, "launch.py", *prof, "--host", f"pi-{f}",
                                            "--duration", "400"], cwd=ROOT, env=e, stdout=subprocess.PIPE,
                                           stderr=subprocess.STDOUT, text=True, start_new_session=True)
        launches["pc"] = subprocess.Popen([*pc, sys.executable, "launch.py", *prof, "--log", str(log),
                                           "--duration", "300"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                          stderr=subprocess.STDOUT, text=True, start_new_session=True)
        outs["pc"], _ = launches["pc"].communicate(timeout=420)
        for f in channels.FINGERS:  # each sensor host ends with the handover (stop_when), or is stopped
            try:
                outs[f], _ = launches[f].communicate(timeout=30)
            except subprocess.TimeoutExpired:
                _stop(launches[f])
                outs[f], _ = launches[f].communicate()
    finally:
        for p in launches.values():
            _stop(p)
        lab.close()
    for host, text in outs.items():  # kept with the test's temporary files for a look after a failure
        (tmp_path / f"{host}.out").write_text(text)
    assert not lab.leftovers(), lab.leftovers()
    out = outs["pc"]
    tail = "\n".join(out.splitlines()[-80:])
    # every host ran its own part: the PC no sensor, each Pi its one sensor
    assert "on host main: 7, the others on pi-index, pi-little, pi-middle, pi-ring, pi-thumb" in out, tail
    assert "[tactile_" not in out and all(f"[tactile_{f}" in outs[f] for f in channels.FINGERS), tail
    # the skew: detected and corrected, said in the output and the heartbeat
    assert f"TACTILE_{SKEWED.upper()}: its host's clock is" in out, tail
    assert "handover finished" in out, tail
    m = re.search(r"OUTCOME: (\w[\w ]*); settle time ([\d.]+) s; peak motor current (\d+) mA", out)
    assert m and m.group(1) == "success", tail
    assert 0.2 < float(m.group(2)) < 8.0
    assert launches["pc"].returncode == 0, tail

    from gentlegrasp.logs import iter_messages

    seen: dict[str, int] = {}
    beats: dict[str, set[str]] = {}
    tables: set[str] = set()
    ctl_beats = []
    leads: dict[str, list[int]] = {}
    for msg in iter_messages(log):
        seen[msg.channel] = seen.get(msg.channel, 0) + 1
        if msg.channel == channels.HEARTBEAT:
            beats.setdefault(msg.msg.name, set()).add(msg.msg.host)
            if msg.msg.name == "grasp_controller":
                ctl_beats.append(msg.msg)
        elif msg.channel == channels.PROCESS_TABLE:
            tables.add(msg.msg.host)
        elif msg.channel in channels.TACTILE_CHANNELS:
            leads.setdefault(msg.channel, []).append(msg.msg.utime + msg.msg.processing_us - msg.log_time_ns // 1000)
    core = [*channels.TACTILE_CHANNELS, channels.HAND_STATE, channels.HAND_COMMAND, channels.GRASP_STATE,
            channels.GRASP_REQUEST, channels.HANDOVER_STATUS, channels.ARM_STATE, channels.HEARTBEAT,
            channels.PROCESS_TABLE, channels.SIM_CONTACT]
    assert not [c for c in core if not seen.get(c)], sorted(seen)
    assert all(seen[c] > 100 for c in channels.TACTILE_CHANNELS), seen
    for f in channels.FINGERS:  # each sensor's heartbeats, from its own host; each host's supervisor table
        assert beats.get(f"tactile_{f}") == {f"pi-{f}"}, beats
    assert tables == {"pc", *(f"pi-{f}" for f in channels.FINGERS)}, tables
    assert beats["grasp_controller"] == {"pc"}
    # the frames were really stamped 40 ms ahead, and only pi-ring's
    for ch, ls in leads.items():
        best = max(ls)
        assert (30_000 < best <= SKEW_MS * 1000) if ch == channels.tactile_channel(SKEWED) else best <= 0, (ch, best)
    counters = [heartbeat_counters(h) for h in ctl_beats]
    last = counters[-1]
    assert 30_000 < last[f"clock_{SKEWED}_us"] <= SKEW_MS * 1000, last
    assert all(-10_000 < last[f"clock_{f}_us"] <= 0 for f in channels.FINGERS if f != SKEWED), last
    assert any(f"{SKEWED} ahead (corrected)" in h.detail for h in ctl_beats)


def test_monitor_shows_every_hosts_process_table() -> None:
    from tools import monitor

    mon = monitor.Monitor("memq://", 2.0)
    try:
        for host, proc in (("pc", "grasp_controller"), ("pi-ring", "tactile_ring")):
            pt = msgs.process_table_t()
            pt.utime, pt.host, pt.profile = now_utime(), host, "sim-multihost"
            p = msgs.process_info_t()
            p.name, p.state = proc, "running"
            pt.processes, pt.num_processes = [p], 1
            mon._on_message(channels.PROCESS_TABLE, pt.encode())
        text = "\n".join(mon.process_view(120))
        assert "supervisor on pc" in text and "supervisor on pi-ring" in text
        assert "grasp_controller" in text and "tactile_ring" in text
    finally:
        mon.close()
