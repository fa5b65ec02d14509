"""Foxglove: the views (gentlegrasp.viz) against Foxglove's own message types and the scene's geometry, the
logger's recorded views, the live bridge as a Foxglove client sees it while a log is replayed, its bounded
queue, the layout file, the scene picture and launch.py --with."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import os
import re
import select
import signal
import struct
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import foxglove.messages as fm
import numpy as np
import pytest
import websockets

import gentlegrasp_msgs as msgs
from gentlegrasp.arm.ur5 import pose_to_matrix
from gentlegrasp.comms import channels as ch
from gentlegrasp.comms.bus import Bus, decode
from gentlegrasp.handover import geometry as ho
from gentlegrasp.logs import LogWriter, iter_messages, read_metadata
from gentlegrasp.node.runtime import heartbeat_counters
from gentlegrasp.viz import views as viz

ROOT = Path(__file__).resolve().parents[2]
SCENE_LOG = ROOT / "tests" / "fixtures" / "handover_scene.mcap"
LAYOUT = ROOT / "docs" / "foxglove-layout.json"
SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk servers speak: the ws-protocol v1 messages under a new name


def scene_messages() -> list:
    return list(iter_messages(SCENE_LOG))


def run_views(messages, views: viz.Views | None = None, fed: list[int] | None = None):
    """(topic, obj, the input message's index) of every view, feeding only what wants() asks for (their
    indices appended to fed)."""
    v = views or viz.Views()
    out = []
    for i, m in enumerate(messages):
        if v.wants(m.channel, m.publish_time_ns):
            if fed is not None:
                fed.append(i)
            out += [(t, o, i) for t, o in v.feed(m.channel, m.msg, m.publish_time_ns)]
    return out


# -- conformance: our JSON is Foxglove's schema -----------------------------------------------------


def _enum_member(title: str, value: int):
    e = getattr(fm, title.split(".", 1)[1])
    members = [getattr(e, n) for n in dir(e) if not n.startswith("_") and n not in ("name", "value")]
    return next(m for m in members if m.value == value)


def to_sdk(schema: dict, value):
    """Builds the foxglove-sdk message for a JSON value of a foxglove.* schema: a field our schema lacks is a
    KeyError, a field Foxglove's type lacks a TypeError, a wrong type fails in the SDK's constructor."""
    if "oneOf" in schema:
        assert value in [o["const"] for o in schema["oneOf"]]
        return _enum_member(schema["title"], value)
    t = schema.get("type")
    if t == "array":
        assert isinstance(value, list)
        return [to_sdk(schema["items"], v) for v in value]
    if t == "object":
        title = schema["title"]
        cls = {"time": fm.Timestamp, "duration": fm.Duration}.get(title) or getattr(fm, title.split(".", 1)[1])
        return cls(**{k: to_sdk(schema["properties"][k], v) for k, v in value.items()})
    if schema.get("contentEncoding") == "base64":
        return base64.b64decode(value, validate=True)
    kind = {"number": (int, float), "integer": int, "string": str, "boolean": bool}[t]
    assert isinstance(value, kind) and (t != "number" or math.isfinite(value)), (schema, value)
    return value


def conforms(schema: dict, value) -> None:
    """A JSON value against one of our own (gentlegrasp.viz.*) schemas: every field declared, with its type."""
    t = schema.get("type")
    if t == "object":
        assert isinstance(value, dict)
        assert set(value) <= set(schema["properties"]), set(value) - set(schema["properties"])
        for k, v in value.items():
            conforms(schema["properties"][k], v)
    elif t == "array":
        assert isinstance(value, list)
        for v in value:
            conforms(schema["items"], v)
    else:
        to_sdk(schema, value) if "oneOf" not in schema else None


def test_every_view_is_a_valid_message_of_its_schema():
    out = run_views(scene_messages())
    schemas_seen = Counter()
    for topic, obj, _i in out:
        name = viz.topics()[topic]
        schema = viz.SCHEMAS[name]
        json.dumps(obj, allow_nan=False)  # strict JSON
        if name.startswith("foxglove."):
            to_sdk(schema, obj).encode()  # Foxglove's own type takes it and serialises it
        else:
            conforms(schema, obj)
        schemas_seen[name] += 1
    assert set(schemas_seen) == set(viz.SCHEMAS), set(viz.SCHEMAS) - set(schemas_seen)
    assert set(t for t, _o, _i in out) == set(viz.topics())  # every topic, every finger


def test_the_schema_names_are_foxglove_well_known_ones():
    for name in viz.SCHEMAS:
        if name.startswith("foxglove."):
            assert hasattr(fm, name.split(".", 1)[1]), name
    bad = dict(viz.SCHEMAS["foxglove.SceneUpdate"])
    bad["properties"] = {**bad["properties"], "entities": viz._arr(viz._obj("foxglove.SceneEntity", colour=viz.STR))}
    with pytest.raises(TypeError):  # the check above would catch a field name Foxglove does not have
        to_sdk(bad, {"entities": [{"colour": "red"}]})


# -- geometry: the scene shows where things are -------------------------------------------------------


def _last_before(messages, channel: str, i: int):
    return next(m for m in reversed(messages[:i + 1]) if m.channel == channel)


def _tf(obj: dict, child: str) -> dict:
    return next(t for t in obj["transforms"] if t["child_frame_id"] == child)


def _quat_matrix(q: dict) -> np.ndarray:
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _xyz(v: dict) -> np.ndarray:
    return np.array([v["x"], v["y"], v["z"]])


def test_transforms_are_the_arm_camera_and_object_poses():
    messages = scene_messages()
    out = [(o, i) for t, o, i in run_views(messages) if t == viz.TF]
    assert len(out) >= 10
    for obj, i in out[-5:]:
        arm = _last_before(messages, ch.ARM_STATE, i).msg
        T = pose_to_matrix(arm.tcp_pose)
        tcp = _tf(obj, "tcp")
        assert tcp["parent_frame_id"] == "base"
        assert np.allclose(_xyz(tcp["translation"]), T[:3, 3], atol=1e-4)
        assert np.allclose(_quat_matrix(tcp["rotation"]), T[:3, :3], atol=1e-5)
        cam = _tf(obj, "camera")
        assert np.allclose(_xyz(cam["translation"]), ho.DEFAULT_T_BASE_CAMERA[:3, 3])
        assert np.allclose(_quat_matrix(cam["rotation"]), ho.DEFAULT_T_BASE_CAMERA[:3, :3], atol=1e-5)
        o = _last_before(messages, ch.SIM_OBJECT, i).msg
        assert np.allclose(_xyz(_tf(obj, "object")["translation"]), o.position, atol=1e-4)
        seen = _last_before(messages, ch.ARUCO_MARKERS, i).msg
        a = next(m for m in seen.markers if m.id == ho.MARKER_A_ID)
        ta = _tf(obj, "marker_A")
        assert ta["parent_frame_id"] == "camera"
        assert np.allclose(_xyz(ta["translation"]), np.reshape(a.T_camera_marker, (4, 4))[:3, 3], atol=1e-4)
        assert {f"finger_{f}" for f in ch.FINGERS} <= {t["child_frame_id"] for t in obj["transforms"]}


def test_scene_has_markers_target_palm_object_hand_and_bin():
    messages = scene_messages()
    fed: list[int] = []
    obj, i = [(o, i) for t, o, i in run_views(messages, fed=fed) if t == viz.SCENE][-1]
    ents = {e["id"]: e for e in obj["entities"]}
    assert {"bin", "camera", "marker_A", "marker_C", "target_BD", "operator_palm", "object", "hand_palm",
            *(f"finger_{f}" for f in ch.FINGERS)} <= set(ents)
    assert obj["deletions"] == [{"timestamp": ents["bin"]["timestamp"], "type": 1, "id": ""}]  # a full snapshot
    # BD: from the TCP (point B) to where the tracker says the palm is
    arm = _last_before(messages, ch.ARM_STATE, i).msg
    target = _last_before(messages, ch.HANDOVER_TARGET, i).msg
    b = pose_to_matrix(arm.tcp_pose)[:3, 3]
    arrow = ents["target_BD"]["arrows"][0]
    assert np.allclose(_xyz(arrow["pose"]["position"]), b, atol=1e-4)
    direction = _quat_matrix(arrow["pose"]["orientation"])[:, 0]
    bd = np.asarray(target.bd_base)
    assert np.allclose(direction, bd / np.linalg.norm(bd), atol=1e-4)
    assert arrow["shaft_length"] + arrow["head_length"] == pytest.approx(np.linalg.norm(bd), abs=1e-6)
    assert np.allclose(_xyz(ents["target_BD"]["spheres"][0]["pose"]["position"]), b + bd, atol=1e-4)
    # the operator's palm: handover.palm_point of the glove marker's true pose, in the base frame
    sm = _last_before(messages, ch.SIM_MARKERS, i).msg
    d_cam = ho.palm_point(np.reshape(sm.T_camera_c, (4, 4)), ho.DZ_CD)
    d_base = (ho.DEFAULT_T_BASE_CAMERA @ np.append(d_cam, 1.0))[:3]
    assert np.allclose(_xyz(ents["operator_palm"]["spheres"][0]["pose"]["position"]), d_base, atol=1e-4)
    # the tracker's BD ends near the true palm (the approach is what the handover is about)
    assert np.linalg.norm(b + bd - d_base) < 0.05
    # the object in its own frame, named, coloured by its state
    o = _last_before(messages, ch.SIM_OBJECT, i).msg
    assert ents["object"]["frame_id"] == "object" and o.name in ents["object"]["texts"][0]["text"]
    assert ents["object"]["spheres"][0]["color"] == viz.OBJECT_COLORS[o.state]
    # fingertips coloured by their Δ (the newest frame the views took: they sample each finger at 10 Hz)
    tips = {f: ents[f"finger_{f}"]["spheres"][0]["color"] for f in ch.FINGERS}
    taken = [messages[k] for k in fed if k <= i]
    for f in ch.FINGERS:
        last = next(m for m in reversed(taken) if m.channel == ch.tactile_channel(f)).msg
        newest = _last_before(messages, ch.tactile_channel(f), i).msg
        assert (newest.utime - last.utime) < 1.1e6 / viz.VizConfig().tactile_hz + 34_000  # ≤ one sample + a frame
        assert tips[f] == viz.deformation_color(last.deformation, last.contact)
    assert tips["thumb"]["g"] < tips["little"]["g"]  # the thumb presses (Δ 0.55), the little finger does not


def test_plots_images_and_annotations_carry_the_source_values():
    messages = scene_messages()
    out = run_views(messages)
    for topic, obj, i in out:
        src = messages[i].msg
        if topic == viz.GRASP:
            assert (obj["mu"], obj["setpoint"], obj["command"], obj["position"]) == (
                src.mu, src.setpoint, src.command, src.position)
            assert obj["timestamp"] == viz.time_of(src.utime)
        elif topic == viz.HAND:
            assert obj["current_ma"] == src.current_ma[0] and obj["warning_ma"] == 350.0
        elif topic.endswith("/image"):
            assert base64.b64decode(obj["data"]) == bytes(src.data) and obj["format"] == "png"
            assert bytes(src.data[:8]) == b"\x89PNG\r\n\x1a\n"
        elif topic.endswith("/annotations") and messages[i].channel.startswith("TACTILE_") \
                and "PREVIEW" not in messages[i].channel:
            assert f"Δ = {src.deformation:.3f}" in obj["texts"][0]["text"]
        elif topic == viz.HANDOVER:
            assert obj["phase_name"] == src.phase_name
        elif topic == viz.HEALTH:
            assert [r["name"] for r in obj["processes"]] == [p.name for p in src.processes]


def test_views_are_rate_bounded_and_skip_what_they_do_not_read():
    messages = scene_messages()
    v = viz.Views()
    span_s = (messages[-1].log_time_ns - messages[0].log_time_ns) * 1e-9
    counts = Counter(t for t, _o, _i in run_views(messages, v))
    n_grasp = sum(m.channel == ch.GRASP_STATE for m in messages)
    assert n_grasp > 900 * span_s  # the input is the 1 kHz loop
    assert counts[viz.GRASP] <= span_s * v.cfg.plot_hz + 1
    assert counts[viz.TF] <= span_s * v.cfg.tf_hz + 1 and counts[viz.SCENE] <= span_s * v.cfg.scene_hz + 1
    assert not v.wants(ch.HAND_COMMAND, 0) and not v.wants(ch.SIM_CONTACT, 0)


def test_a_sender_clock_far_ahead_does_not_silence_a_plot():
    v = viz.Views(viz.VizConfig(plot_hz=50.0))
    gs = msgs.grasp_state_t()
    t = 1_800_000_000 * 10**9
    got = []
    for k, dt in enumerate([0, 3600 * 10**9] + [20_000_000 * j for j in range(1, 20)]):  # one stamp an hour ahead
        gs.utime = (t + dt) // 1000
        if v.wants(ch.GRASP_STATE, t + dt):
            got += [k for topic, _o in v.feed(ch.GRASP_STATE, gs, t + dt) if topic == viz.GRASP]
    assert got == list(range(21))  # every 20 ms sample after it is plotted (the period is 20 ms)


def test_the_drawn_bin_is_the_simulated_worlds_bin():
    from gentlegrasp.sim.world import WorldParams

    p, c = WorldParams(), viz.VizConfig()
    assert c.bin_center_xy == p.bin_center_xy
    assert c.bin_size_m[:2] == tuple(2 * h for h in p.bin_half_size_xy)


def test_a_view_failure_never_costs_the_raw_message(tmp_path):
    messages = scene_messages()
    w = LogWriter(tmp_path / "v.mcap", views=True, exact_path=True)  # break one view: PROCESS_TABLE raises
    w.views._HANDLERS = {**w.views._HANDLERS, ch.PROCESS_TABLE: lambda *a: 1 / 0}
    for m in messages:
        w.write(m.channel, m.data, m.log_time_ns, m.publish_time_ns, m.sequence)
    w.close()
    n_tables = sum(m.channel == ch.PROCESS_TABLE for m in messages)
    assert n_tables and w.view_errors == n_tables
    assert len(list(iter_messages(tmp_path / "v.mcap"))) == len(messages)


# -- the log: the same views recorded --------------------------------------------------------------


def test_log_writer_records_the_views_with_their_schemas(tmp_path):
    from mcap.reader import make_reader

    messages = scene_messages()
    out = tmp_path / "views.mcap"
    with LogWriter(out, views=True, exact_path=True) as w:
        for m in messages:
            w.write(m.channel, m.data, m.log_time_ns, m.publish_time_ns, m.sequence)
    expected = Counter(t for t, _o, _i in run_views(messages))
    with open(out, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        topics = {c.topic: (c.message_encoding, summary.schemas[c.schema_id]) for c in summary.channels.values()}
        got = Counter()
        for _s, c, m in r.iter_messages():
            if c.topic.startswith("/viz/"):
                got[c.topic] += 1
                obj = json.loads(m.data)
                assert obj == json.loads(json.dumps(obj))
    assert got == expected
    for topic, name in viz.topics().items():
        enc, schema = topics[topic]
        assert (enc, schema.name, schema.encoding) == ("json", name, "jsonschema")
        assert json.loads(schema.data) == viz.SCHEMAS[name]
    # the raw recording is untouched: the same messages as without views
    assert [m.data for m in iter_messages(out)] == [m.data for m in messages]
    assert dict(read_metadata(out))["gentlegrasp.log"]["foxglove_views"] == "true"


def test_logger_process_records_views(procs, tmp_path):
    out = tmp_path / "run.mcap"
    p = procs.start("-m", "procs.logger", "--out", str(out), "--foxglove", "--name", "fxlogger")
    _wait_heartbeat(procs.url, "fxlogger")
    r = subprocess.run([sys.executable, "tools/replay.py", "--quiet", str(SCENE_LOG)], cwd=ROOT,
                       env=dict(os.environ, LCM_DEFAULT_URL=procs.url), timeout=60)
    assert r.returncode == 0
    time.sleep(0.5)
    os.killpg(p.pid, signal.SIGINT)
    text = p.communicate(timeout=30)[0].decode()
    assert p.returncode == 0, text
    m = re.search(r"(\d+) Foxglove view messages", text)
    assert m and int(m.group(1)) > 100, text
    topics = Counter(m.channel for m in iter_messages(out, include_json=True, decode=False))
    assert {viz.SCENE, viz.TF, viz.GRASP, viz.HAND} <= set(topics)
    assert topics[ch.GRASP_STATE] > 1000  # the raw channel, all of it


def _wait_heartbeat(url: str, name: str, timeout: float = 30.0) -> msgs.heartbeat_t:
    bus = Bus(url, name="test")
    got = []
    bus.subscribe(ch.HEARTBEAT, msgs.heartbeat_t, lambda m, _c, _r: got.append(m) if m.name == name else None)
    end = time.monotonic() + timeout
    while time.monotonic() < end and not any(h.state == msgs.heartbeat_t.OK for h in got):
        bus.handle(0.1)
    assert got, f"no heartbeat from {name}"
    return got[-1]


# -- the live bridge -------------------------------------------------------------------------------


def _start_bridge(procs, *extra: str) -> tuple[subprocess.Popen, int]:
    p = procs.start("tools/foxglove_bridge.py", "--port", "0", "--name", "fxbridge", *extra)
    buf, end = b"", time.monotonic() + 60
    while time.monotonic() < end:
        if p.poll() is not None:
            pytest.fail(f"bridge exited: {buf.decode()}{p.stdout.read().decode()}")
        if select.select([p.stdout], [], [], 0.2)[0]:
            buf += os.read(p.stdout.fileno(), 4096)
            m = re.search(rb"listening on ws://127\.0\.0\.1:(\d+)", buf)
            if m:
                return p, int(m.group(1))
    pytest.fail(f"bridge did not start: {buf.decode()}")


def _replay(url: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "tools/replay.py", "--quiet", *args, str(SCENE_LOG)], cwd=ROOT,
                            env=dict(os.environ, LCM_DEFAULT_URL=url), start_new_session=True)


async def _client(port: int, want: set[str], timeout: float) -> dict:
    """A Foxglove client: connect, read serverInfo and advertise, subscribe to every channel, collect one
    message per schema name until every wanted schema came (or timeout)."""
    out: dict = {"advertised": {}, "samples": {}}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL, "foxglove.websocket.v1"],
                                  max_size=None) as ws:
        out["subprotocol"] = ws.subprotocol
        subs: dict[int, dict] = {}
        end = time.monotonic() + timeout
        while time.monotonic() < end and not want <= set(out["samples"]):
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                j = json.loads(frame)
                if j["op"] == "serverInfo":
                    out["serverInfo"] = j
                elif j["op"] == "advertise":
                    new = []
                    for c in j["channels"]:
                        out["advertised"][c["topic"]] = c
                        sid = len(subs)
                        subs[sid] = c
                        new.append({"id": sid, "channelId": c["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif frame[0] == 0x01:  # message data: subscription id, receive time, payload
                sid, _t = struct.unpack_from("<IQ", frame, 1)
                c = subs[sid]
                out["samples"].setdefault(c["schemaName"], (c["topic"], json.loads(frame[13:])))
    return out


def test_bridge_serves_a_foxglove_client_every_schema_while_a_log_replays(procs):
    bridge, port = _start_bridge(procs)
    replay = _replay(procs.url, "--loop")
    try:
        want = set(viz.SCHEMAS) | {"gentlegrasp_msgs.grasp_state_t", "gentlegrasp_msgs.tactile_preview_t"}
        got = asyncio.run(_client(port, want, timeout=90))
    finally:
        os.killpg(replay.pid, signal.SIGTERM)
        replay.wait(timeout=10)
    assert got["subprotocol"] == SUBPROTOCOL
    assert got["serverInfo"]["name"] == "gentlegrasp"
    adv = got["advertised"]
    for topic, name in viz.topics().items():  # every view, advertised with its schema, JSON encoded
        assert adv[topic]["schemaName"] == name and adv[topic]["encoding"] == "json"
        assert json.loads(adv[topic]["schema"]) == viz.SCHEMAS[name]
    assert adv["GRASP_STATE/json"]["schemaName"] == "gentlegrasp_msgs.grasp_state_t"  # every channel as JSON
    assert want <= set(got["samples"]), want - set(got["samples"])
    for name, (_topic, obj) in got["samples"].items():
        if name.startswith("foxglove."):
            to_sdk(viz.SCHEMAS[name], obj).encode()
        elif name in viz.SCHEMAS:
            conforms(viz.SCHEMAS[name], obj)
    _t, img = got["samples"]["foxglove.CompressedImage"]
    assert base64.b64decode(img["data"])[:8] == b"\x89PNG\r\n\x1a\n"
    _t, scene = got["samples"]["foxglove.SceneUpdate"]
    assert "bin" in {e["id"] for e in scene["entities"]}
    _t, gs = got["samples"]["gentlegrasp_msgs.grasp_state_t"]
    assert set(gs) >= {"mu", "setpoint", "command", "position"}
    os.killpg(bridge.pid, signal.SIGINT)
    text = bridge.communicate(timeout=30)[0].decode()
    assert bridge.returncode == 0, text
    assert re.search(r"received \d+, dropped 0 ", text), text


def test_bridge_refuses_a_client_of_the_old_subprotocol_name_only(procs):
    _bridge, port = _start_bridge(procs)

    async def old_client() -> None:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1"]):
            pass

    with pytest.raises(websockets.exceptions.InvalidStatus, match="400"):
        asyncio.run(old_client())


def test_bridge_queue_is_bounded_and_counts_what_it_drops(procs):
    """A flood (the log replayed as fast as it goes, several times) with a 50-message queue: the bridge drops
    the oldest, counts them in its heartbeat and exit summary, and keeps serving."""
    bridge, port = _start_bridge(procs, "--queue", "50")
    bus = Bus(procs.url, name="test")
    beats: list[msgs.heartbeat_t] = []
    bus.subscribe(ch.HEARTBEAT, msgs.heartbeat_t, lambda m, _c, _r: beats.append(m) if m.name == "fxbridge" else None)
    for _ in range(3):
        r = subprocess.run([sys.executable, "tools/replay.py", "--quiet", "--fast", str(SCENE_LOG)], cwd=ROOT,
                           env=dict(os.environ, LCM_DEFAULT_URL=procs.url), timeout=60)
        assert r.returncode == 0
    end = time.monotonic() + 10
    while time.monotonic() < end:
        bus.handle(0.1)
        if beats and heartbeat_counters(beats[-1]).get("dropped", 0):
            break
    c = heartbeat_counters(beats[-1])
    assert c["dropped"] > 0 and c["queue_peak"] <= 50, c
    assert c["received"] >= c["processed"] + c["dropped"] - 50
    got = asyncio.run(_client(port, {"gentlegrasp.viz.grasp"}, timeout=5))  # still serving
    assert got["subprotocol"] == SUBPROTOCOL
    os.killpg(bridge.pid, signal.SIGINT)
    text = bridge.communicate(timeout=30)[0].decode()
    m = re.search(r"dropped (\d+) \(queue peak (\d+)\)", text)
    assert m and int(m.group(1)) >= c["dropped"] and int(m.group(2)) <= 50, text


def test_bridge_without_the_sdk_says_how_to_install_it(tmp_path):
    blocker = tmp_path / "foxglove.py"
    blocker.write_text("raise ImportError('not installed')\n")
    r = subprocess.run([sys.executable, "tools/foxglove_bridge.py"], cwd=ROOT, capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(tmp_path)), timeout=60)
    assert r.returncode == 2 and "pip install -e '.[viz]'" in r.stderr


# -- the layout, the picture, launch.py ------------------------------------------------------------


def _layout_topics(node) -> set[str]:
    found: set[str] = set()
    if isinstance(node, dict):
        for k, v in node.items():
            if k in ("topics", "imageTopic", "topicPath", "value") or k.endswith("Topic"):
                if isinstance(v, dict):
                    found |= set(v)
                elif isinstance(v, str):
                    found.add(v)
            found |= _layout_topics(v)
    elif isinstance(node, list):
        for v in node:
            found |= _layout_topics(v)
    return found


def test_layout_file_names_only_topics_that_exist():
    layout = json.loads(LAYOUT.read_text())
    assert {"configById", "layout", "globalVariables"} <= set(layout)
    refs = _layout_topics(layout["configById"])
    topics = {re.match(r'"?(/[^".\[]+|[A-Z_]+/json)"?', r).group(1) for r in refs if r.startswith(("/", '"'))}
    assert topics, refs
    known = set(viz.topics()) | {c + "/json" for c in ch.CHANNELS}
    assert topics <= known, topics - known
    for panel in layout["configById"]:
        assert panel in json.dumps(layout["layout"]), f"{panel} is configured but not placed"


def test_render_scene_draws_the_views_of_a_log(tmp_path):
    out = tmp_path / "scene.png"
    r = subprocess.run([sys.executable, "tools/render_scene.py", str(SCENE_LOG), "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for entity in ("marker_A", "marker_C", "target_BD", "operator_palm", "object", "bin"):
        assert entity in r.stdout


def test_launch_runs_the_bridge_only_when_asked():
    def listed(*args: str) -> str:
        r = subprocess.run([sys.executable, "launch.py", "--list", *args], cwd=ROOT, capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 0, r.stderr
        return r.stdout

    assert not re.search(r"^foxglove_bridge ", listed(), re.M)
    assert re.search(r"^foxglove_bridge .*-m tools.foxglove_bridge --port", listed("--with", "foxglove_bridge"), re.M)
    r = subprocess.run([sys.executable, "launch.py", "--list", "--with", "nosuch"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "nosuch" in r.stderr


def test_decode_of_the_fixture_matches_its_bytes():
    """The fixture is a cut of a real run: every message decodes with the committed bindings."""
    for m in iter_messages(SCENE_LOG, decode=False):
        cls = ch.type_for_data(m.data)
        assert cls is not None and decode(cls, m.data).encode() == m.data
