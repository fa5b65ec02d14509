"""gentlegrasp.logs without a bus: schema text, JSON copies, the rotating writer, the damage-tolerant reader,
and the lcm-logger event-log codec."""

from __future__ import annotations

import base64
import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

import gentlegrasp_msgs as msgs
from gentlegrasp import logs as ml
from gentlegrasp.comms.channels import TYPES_BY_NAME

T0 = 1_700_000_000_000_000_000  # ns


def hand_command(i: int) -> bytes:
    m = msgs.hand_command_t()
    m.utime = T0 // 1000 + i * 1000
    m.reference = i
    m.tactile_utime = i
    return m.encode()


def write_series(path: Path, n: int = 3000, **kw) -> tuple[ml.LogWriter, list[tuple[str, bytes, int]]]:
    """n HAND_COMMAND messages at 1 kHz log time, an unknown-type message every 100."""
    sent = []
    w = ml.LogWriter(path, chunk_kb=kw.pop("chunk_kb", 4), **kw)
    for i in range(n):
        d = hand_command(i)
        w.write("HAND_COMMAND", d, T0 + i * 1_000_000)
        sent.append(("HAND_COMMAND", d, T0 + i * 1_000_000))
        if i % 100 == 0:
            junk = b"\x00\x01\x02\x03\x04\x05\x06\x07junk%d" % i
            w.write("JUNK", junk, T0 + i * 1_000_000 + 1)
            sent.append(("JUNK", junk, T0 + i * 1_000_000 + 1))
    w.close()
    return w, sent


def read_all(paths, **kw) -> tuple[list[ml.LogMessage], list[ml.LogProblem]]:
    problems: list[ml.LogProblem] = []
    out = list(ml.iter_messages(paths, on_problem=problems.append, **kw))
    return out, problems


# ---------------------------------------------------------------------------------------------
# schema text
# ---------------------------------------------------------------------------------------------


def test_every_type_gets_its_lcm_source_as_schema():
    sc = ml.build_schemas()
    assert set(sc) == set(TYPES_BY_NAME)
    for name, s in sc.items():
        assert s.origin.startswith("lcmtypes/"), (name, s.origin)
        assert s.text.startswith("package gentlegrasp_msgs;")
        assert f"struct {name.split('.')[1]}" in s.text
    # a type that uses another carries that one's definition too, so the schema stands alone
    pt = sc["gentlegrasp_msgs.process_table_t"].text
    assert "struct process_info_t" in pt and "heartbeat_age_s" in pt
    # comments of the source are kept
    assert "// The supervisor's process table" in pt


def test_parsed_members_match_the_generated_bindings():
    structs = ml.load_lcm_structs()
    for name, cls in TYPES_BY_NAME.items():
        assert structs[name].members == ml.class_members(cls), name


def test_schema_falls_back_to_the_bindings_without_lcm_sources(tmp_path: Path, caplog):
    sc = ml.build_schemas(lcm_dir=tmp_path / "nowhere")
    assert set(sc) == set(TYPES_BY_NAME)
    assert all(s.origin.startswith("reconstructed from gentlegrasp_msgs") for s in sc.values())
    assert "rebuilt from the generated bindings" in caplog.text


def test_schema_falls_back_when_a_source_is_out_of_date(tmp_path: Path):
    src = (ml.default_lcmtypes_dir() / "core.lcm").read_text()
    (tmp_path / "core.lcm").write_text(src.replace("int32_t reference;", "int32_t reference_renamed;", 1))
    sc = ml.build_schemas(lcm_dir=tmp_path)
    assert "differs from the bindings" in sc["gentlegrasp_msgs.hand_state_t"].origin
    assert "reference;" in sc["gentlegrasp_msgs.hand_state_t"].text


@pytest.mark.parametrize("mode", ["source", "reconstructed"])
def test_schema_text_compiles_to_the_same_fingerprints(tmp_path: Path, mode: str):
    """lcm-gen turns each schema text (renamed into its own package) back into the same fingerprint."""
    lcm_gen = Path(sys.executable).parent / "lcm-gen"
    assert lcm_gen.exists(), f"{lcm_gen} missing: the lcm wheel (a dependency) ships lcm-gen"
    sc = ml.build_schemas(lcm_dir=None if mode == "source" else tmp_path / "none")
    files = []
    for name, s in sc.items():
        short = name.split(".")[1]
        text = s.text.replace("package gentlegrasp_msgs;", f"package chk_{short};")
        f = tmp_path / f"{short}.lcm"
        f.write_text(text)
        files.append(str(f))
    out = tmp_path / "py"
    subprocess.run([str(lcm_gen), "-p", "--ppath", str(out), *files], check=True, capture_output=True)
    code = (  # the generated packages are importable from `out` (PYTHONPATH)
        "import importlib\n"
        f"for short in {sorted(n.split('.')[1] for n in sc)!r}:\n"
        "    cls = getattr(importlib.import_module(f'chk_{short}.{short}'), short)\n"
        "    print(short, cls._get_packed_fingerprint().hex())\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                       env=dict(os.environ, PYTHONPATH=str(out)))
    got = dict(line.split() for line in r.stdout.splitlines())
    want = {n.split(".")[1]: c._get_packed_fingerprint().hex() for n, c in TYPES_BY_NAME.items()}
    assert got == want


def test_parse_lcm_handles_comments_consts_and_multiple_declarators():
    text = """package p;
/* block */
// doc line 1
// doc line 2
struct a_t {
    const int8_t X = 1, Y = 2;  // consts are not members
    int32_t n;
    double  v[n][3], w;   // two declarators
    q.b_t   other;
}
"""
    (s,) = ml.parse_lcm(text, "x.lcm")
    assert s.full_name == "p.a_t"
    assert s.members == (
        ml.LcmMember("n", "int32_t"), ml.LcmMember("v", "double", ("n", 3)), ml.LcmMember("w", "double"),
        ml.LcmMember("other", "q.b_t"),
    )
    assert s.text.startswith("// doc line 1") and s.text.endswith("}")
    with pytest.raises(ml.LcmParseError):
        ml.parse_lcm("package p; struct a_t { int32_t x; } @", "bad.lcm")


# ---------------------------------------------------------------------------------------------
# JSON copies
# ---------------------------------------------------------------------------------------------


def _validate(value, schema, defs):
    """The JSON Schema subset json_schema() emits: type, properties, required, items, min/maxItems, $ref."""
    if "$ref" in schema:
        return _validate(value, defs[schema["$ref"].rsplit("/", 1)[1]], defs)
    t = schema["type"]
    if t == "object":
        assert isinstance(value, dict) and set(value) == set(schema["properties"]) == set(schema["required"])
        for k, sub in schema["properties"].items():
            _validate(value[k], sub, defs)
    elif t == "array":
        assert isinstance(value, list)
        if "minItems" in schema:
            assert schema["minItems"] <= len(value) <= schema["maxItems"]
        for v in value:
            _validate(v, schema["items"], defs)
    elif t == "integer":
        assert isinstance(value, int) and not isinstance(value, bool)
        assert schema.get("minimum", value) <= value <= schema.get("maximum", value)
    elif t == "number":
        assert value is None or (isinstance(value, int | float) and not isinstance(value, bool))
    elif t == "boolean":
        assert isinstance(value, bool)
    elif t == "string":
        assert isinstance(value, str)
        if schema.get("contentEncoding") == "base64":
            base64.b64decode(value, validate=True)
    else:
        raise AssertionError(f"unexpected type {t}")


def _sample(cls):
    """An instance with every variable-length array filled, nested types included."""
    m = cls()
    for name, tn, dims in zip(cls.__slots__, cls.__typenames__, cls.__dimensions__, strict=True):
        if tn == "string":
            setattr(m, name, f"{name}-x")
        if dims and isinstance(dims[0], str):
            n = 2
            setattr(m, dims[0], n)
            if tn == "byte":
                setattr(m, name, bytes(range(n)))
            elif tn in TYPES_BY_NAME:
                setattr(m, name, [_sample(TYPES_BY_NAME[tn]) for _ in range(n)])
            elif tn == "string":
                setattr(m, name, ["a", "b"])
            else:
                setattr(m, name, [1] * n)
        elif tn in TYPES_BY_NAME and not dims:
            setattr(m, name, _sample(TYPES_BY_NAME[tn]))
        elif tn in TYPES_BY_NAME and dims:
            setattr(m, name, [_sample(TYPES_BY_NAME[tn]) for _ in range(dims[0])])
    return msgs.__dict__[cls.__name__].decode(m.encode())


@pytest.mark.parametrize("name", sorted(TYPES_BY_NAME))
def test_json_copy_matches_its_schema(name: str):
    cls = TYPES_BY_NAME[name]
    schema = ml.json_schema(cls)
    value = json.loads(ml.to_json(_sample(cls)))
    _validate(value, schema, schema.get("$defs", {}))


def test_json_values():
    m = msgs.tactile_preview_t()
    m.utime, m.size, m.data = 5, 3, b"\x00\xffA"
    assert json.loads(ml.to_json(m))["data"] == base64.b64encode(b"\x00\xffA").decode()
    pt = msgs.process_table_t()
    p = msgs.process_info_t()
    p.name, p.cpu_percent, p.uptime_s = "x", float("nan"), float("inf")
    pt.processes, pt.num_processes = [p], 1
    d = json.loads(ml.to_json(pt))  # strict JSON: NaN/inf become null
    assert d["processes"][0]["cpu_percent"] is None and d["processes"][0]["uptime_s"] is None
    mk = msgs.marker_t()
    assert json.loads(ml.to_json(mk))["corners"] == [[0.0, 0.0]] * 4


# ---------------------------------------------------------------------------------------------
# writer + reader
# ---------------------------------------------------------------------------------------------


def test_round_trip_byte_exact_in_order(tmp_path: Path):
    w, sent = write_series(tmp_path / "a.mcap", json=True)
    got, problems = read_all(w.files)
    assert problems == []
    assert [(m.channel, m.data, m.log_time_ns) for m in got] == sent
    first = got[0]
    assert first.type_name == "gentlegrasp_msgs.hand_command_t"
    assert first.publish_time_ns == msgs.hand_command_t.decode(first.data).utime * 1000
    assert first.msg.reference == 0
    junk = [m for m in got if m.channel == "JUNK"]
    assert junk and all(m.type_name == "unknown" and m.msg is None and m.publish_time_ns == m.log_time_ns
                        for m in junk)


def test_file_is_standard_mcap_with_schemas_and_json_channels(tmp_path: Path):
    w, sent = write_series(tmp_path / "a.mcap", n=500, json=True)
    with open(w.path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None and summary.statistics.message_count == len(sent) + 500
        by_topic = {}
        for c in summary.channels.values():
            by_topic.setdefault(c.topic, []).append(c)
        hc, = by_topic["HAND_COMMAND"]
        assert hc.message_encoding == "lcm"
        fp = msgs.hand_command_t._get_packed_fingerprint().hex()
        assert hc.metadata["fingerprint"] == fp and hc.metadata["lcm_type"] == "gentlegrasp_msgs.hand_command_t"
        s = summary.schemas[hc.schema_id]
        assert (s.name, s.encoding) == ("gentlegrasp_msgs.hand_command_t", "lcm")
        assert b"struct hand_command_t" in s.data
        js, = by_topic["HAND_COMMAND" + ml.JSON_SUFFIX]
        assert js.message_encoding == "json" and summary.schemas[js.schema_id].encoding == "jsonschema"
        junk, = by_topic["JUNK"]
        assert summary.schemas[junk.schema_id].name == "unknown"
        assert junk.metadata["lcm_type"] == "unknown" and junk.metadata["fingerprint"] == "0001020304050607"
        assert "JUNK/json" not in by_topic
    with open(w.path, "rb") as f:
        decoded = [json.loads(m.data) for _s, c, m in make_reader(f).iter_messages(topics=["HAND_COMMAND/json"])]
    assert [d["reference"] for d in decoded] == list(range(500))


def test_reader_filters_channels(tmp_path: Path):
    w, sent = write_series(tmp_path / "a.mcap", n=300, json=True)
    assert {m.channel for m in ml.iter_messages(w.path, channels="JU.*")} == {"JUNK"}
    assert {m.channel for m in ml.iter_messages(w.path, channels=["HAND_COMMAND"])} == {"HAND_COMMAND"}
    with_json = {m.channel for m in ml.iter_messages(w.path, include_json=True)}
    assert with_json == {"HAND_COMMAND", "HAND_COMMAND/json", "JUNK"}
    assert all(m.msg is None for m in ml.iter_messages(w.path, decode=False))


def test_rotation_by_size_gives_valid_numbered_files(tmp_path: Path):
    w, sent = write_series(tmp_path / "run.mcap", n=6000, rotate_mb=0.05)
    assert len(w.files) >= 3
    assert [p.name for p in w.files[:3]] == ["run.mcap", "run.001.mcap", "run.002.mcap"]
    for p in w.files:
        with open(p, "rb") as f:
            assert make_reader(f).get_summary() is not None  # each file finished on its own
        assert p.stat().st_size < 0.05e6 + 20_000
    got, problems = read_all(w.files)
    assert problems == [] and [(m.channel, m.data) for m in got] == [(c, d) for c, d, _ in sent]
    assert ml.series_paths(tmp_path / "run.mcap") == w.files
    assert [d["reason"] for _, d in (ml.read_metadata(p)[0] for p in w.files)][:2] == ["start", "rotate"]
    assert ml.log_gaps(w.files) == []  # rotation is not a gap


def test_rotation_by_duration(tmp_path: Path):
    w, sent = write_series(tmp_path / "run.mcap", n=3000, rotate_s=1.0)  # 3 s of log time
    assert len(w.files) == 3
    spans = []
    for p in w.files:
        ts = [m.log_time_ns for m in ml.iter_messages(p)]
        spans.append((ts[-1] - ts[0]) / 1e9)
    assert all(s < 1.0 for s in spans)
    assert sum(1 for _ in ml.iter_messages(w.files)) == len(sent)


def test_restart_never_clobbers_and_marks_the_gap(tmp_path: Path):
    base = tmp_path / "run.mcap"
    w1, sent1 = write_series(base, n=200)
    before = base.read_bytes()
    w2 = ml.LogWriter(base, clock_ns=lambda: T0 + 10_000_000_000)
    w2.write("HAND_COMMAND", hand_command(1), T0 + 10_000_000_000)
    w2.close()
    assert base.read_bytes() == before
    assert w2.files == [tmp_path / "run.001.mcap"]
    (gap,) = ml.log_gaps([base, *w2.files])
    assert gap.file == "run.001.mcap" and gap.previous_file == "run.mcap" and gap.reason == "restart"
    assert gap.previous_end_ns == sent1[-1][2] and gap.previous_complete
    assert gap.duration_s == pytest.approx(10.0 - 0.199, abs=1e-6)


def test_gap_after_an_unfinished_file(tmp_path: Path):
    base = tmp_path / "run.mcap"
    w = ml.LogWriter(base, chunk_kb=1)
    for i in range(500):
        w.write("HAND_COMMAND", hand_command(i), T0 + i * 1_000_000)
    w.flush()
    w._file.close()  # noqa: SLF001 - simulate a SIGKILL: no summary
    w2 = ml.LogWriter(base)
    w2.close()
    (gap,) = ml.log_gaps(w2.files)
    assert not gap.previous_complete and gap.previous_end_ns == T0 + 499 * 1_000_000


def test_several_files_merge_by_log_time(tmp_path: Path):
    a = ml.LogWriter(tmp_path / "a.mcap")
    b = ml.LogWriter(tmp_path / "b.mcap")
    for i in range(100):
        (a if i % 2 else b).write("HAND_COMMAND", hand_command(i), T0 + i)
    a.close()
    b.close()
    got = [m.msg.reference for m in ml.iter_messages([tmp_path / "a.mcap", tmp_path / "b.mcap"])]
    assert got == list(range(100))
    assert len(list(ml.iter_messages(tmp_path))) == 100  # a directory reads all its .mcap files


# ---------------------------------------------------------------------------------------------
# damage
# ---------------------------------------------------------------------------------------------


def test_unfinished_file_reads_completely(tmp_path: Path):
    w = ml.LogWriter(tmp_path / "k.mcap", chunk_kb=2)
    for i in range(1000):
        w.write("HAND_COMMAND", hand_command(i), T0 + i)
    w.flush()  # everything handed to the OS, then "killed": no summary
    got, problems = read_all(tmp_path / "k.mcap")
    assert [m.msg.reference for m in got] == list(range(1000))
    assert [p.kind for p in problems] == ["unfinished"] and not problems[0].lost_data
    assert "not closed" in str(problems[0])


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_truncated_file_yields_an_intact_prefix(tmp_path: Path, compression: str):
    w, sent = write_series(tmp_path / "t.mcap", n=2000, compression=compression)
    data = w.path.read_bytes()
    expected = [d for _, d, _ in sent]
    for cut in range(9, len(data), max(1, len(data) // 37)):
        p = tmp_path / "cut.mcap"
        p.write_bytes(data[:cut])
        got, problems = read_all(p)
        datas = [m.data for m in got]
        assert datas == expected[: len(datas)], f"cut at {cut}: not a prefix"
        assert problems and problems[-1].kind in ("truncated", "unfinished"), cut
        assert str(p) in str(problems[-1])
    # the last complete chunk before the cut is always recovered: lose at most one chunk's worth
    p.write_bytes(data[: len(data) // 2])
    got, _ = read_all(p)
    assert len(got) > len(expected) // 2 - 200


def test_cut_uncompressed_chunk_recovers_its_complete_records(tmp_path: Path):
    w, sent = write_series(tmp_path / "t.mcap", n=400, compression="none", chunk_kb=64)
    data = w.path.read_bytes()
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[: len(data) // 2])  # inside the one big chunk
    got, problems = read_all(p)
    assert len(got) > 100 and [m.data for m in got] == [d for _, d, _ in sent][: len(got)]
    assert problems[-1].kind == "truncated" and "recovered" in problems[-1].detail


def test_corrupt_chunk_is_skipped_and_the_rest_is_read(tmp_path: Path):
    w, sent = write_series(tmp_path / "c.mcap", n=3000)
    data = bytearray(w.path.read_bytes())
    # damage the compressed payload of a chunk in the middle
    chunks = []
    pos = 8
    while pos < len(data):
        op = data[pos]
        length = int.from_bytes(data[pos + 1:pos + 9], "little")
        if op == 0x06:
            chunks.append(pos)
        if op == 0x02:
            break
        pos += 9 + length
    victim = chunks[len(chunks) // 2]
    data[victim + 9 + 60:victim + 9 + 90] = b"\xa5" * 30
    p = tmp_path / "bad.mcap"
    p.write_bytes(bytes(data))
    got, problems = read_all(p)
    assert any(pr.kind == "corrupt" and pr.offset == victim for pr in problems), problems
    expected = [d for _, d, _ in sent]
    datas = [m.data for m in got]
    idx = {d: i for i, d in enumerate(expected)}
    order = [idx[d] for d in datas]
    assert order == sorted(order)  # a subsequence, in order
    assert order[-1] == len(expected) - 1  # read past the damage to the end
    assert len(expected) - len(datas) < 200  # only the damaged chunk is lost


def test_garbage_in_the_middle_resynchronises(tmp_path: Path):
    w, sent = write_series(tmp_path / "c.mcap", n=2000)
    data = w.path.read_bytes()
    mid = len(data) // 2
    p = tmp_path / "bad.mcap"
    p.write_bytes(data[:mid] + os.urandom(3000) + data[mid:])
    got, problems = read_all(p)
    assert any(pr.kind == "corrupt" for pr in problems)
    assert got[-1].data == sent[-1][1] and len(got) > len(sent) - 300


def test_not_an_mcap_file(tmp_path: Path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, definitely not mcap" * 10)
    got, problems = read_all(p)
    assert got == [] and problems[0].kind == "unreadable" and "bad magic" in problems[0].detail
    p.write_bytes(b"")
    got, problems = read_all(p)
    assert got == [] and problems[0].kind == "unreadable"
    got, problems = read_all(tmp_path / "missing.mcap")
    assert got == [] and problems[0].kind == "unreadable" and "cannot open" in problems[0].detail


def test_reader_default_reports_through_logging(tmp_path: Path, caplog):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"nope" * 10)
    assert list(ml.iter_messages(p)) == []
    assert "x.mcap" in caplog.text and "bad magic" in caplog.text


# ---------------------------------------------------------------------------------------------
# write errors
# ---------------------------------------------------------------------------------------------


def test_unwritable_path_is_a_clear_error(tmp_path: Path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ml.LogWriteError) as ei:
        ml.LogWriter(blocker / "sub" / "run.mcap")
    assert "cannot create log file" in str(ei.value) and str(blocker) in str(ei.value)


def test_disk_full_keeps_what_was_written_and_recovers(tmp_path: Path, monkeypatch):
    w = ml.LogWriter(tmp_path / "run.mcap", chunk_kb=1)
    real_write = os.write
    budget = {"left": 20_000}

    def full_write(fd, data):
        if fd == w._file.fd:  # noqa: SLF001
            if budget["left"] <= 0:
                raise OSError(errno.ENOSPC, "No space left on device")
            n = min(len(data), budget["left"])
            budget["left"] -= n
            return real_write(fd, bytes(data[:n]))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", full_write)
    written = 0
    with pytest.raises(ml.LogWriteError) as ei:
        for i in range(100_000):
            w.write("HAND_COMMAND", hand_command(i), T0 + i)
            written += 1
    assert "disk full" in str(ei.value) and "run.mcap" in str(ei.value)
    with pytest.raises(ml.LogWriteError):  # stays broken until recover()
        w.flush()
    monkeypatch.setattr(os, "write", real_write)
    got, problems = read_all(tmp_path / "run.mcap")
    assert len(got) > 200 and [m.msg.reference for m in got] == list(range(len(got)))
    assert problems[-1].kind == "truncated"
    new = w.recover()
    w.write("HAND_COMMAND", hand_command(7), T0 + 10**9)
    w.close()
    assert new.name == "run.001.mcap"
    (gap,) = ml.log_gaps(new)
    assert gap.reason == "after-error" and gap.previous_file == "run.mcap"


# ---------------------------------------------------------------------------------------------
# .lcm event logs
# ---------------------------------------------------------------------------------------------


def test_lcm_event_log_round_trip_and_damage(tmp_path: Path):
    p = tmp_path / "a.lcm"
    evs = [ml.LcmEvent(i * 3, 1000 - i, f"CH{i % 3}", os.urandom(i % 50)) for i in range(300)]
    with ml.LcmLogWriter(p) as w:
        for e in evs:
            w.write(e.utime, e.channel, e.data, e.eventnum)
    assert list(ml.iter_lcm_log(p)) == evs
    import lcm

    theirs = [(e.eventnum, e.timestamp, e.channel, e.data) for e in lcm.EventLog(str(p), "r")]
    assert theirs == [(e.eventnum, e.utime, e.channel, e.data) for e in evs]
    data = p.read_bytes()
    problems: list = []
    p.write_bytes(data[:-5])
    assert list(ml.iter_lcm_log(p, on_problem=problems.append)) == evs[:-1]
    assert problems[0].kind == "truncated"
    problems.clear()
    bad = bytearray(data)
    off5 = sum(28 + len(e.channel) + len(e.data) for e in evs[:5])
    bad[off5:off5 + 4] = b"\x00\x00\x00\x00"  # break event 5's sync word
    p.write_bytes(bytes(bad))
    got = list(ml.iter_lcm_log(p, on_problem=problems.append))
    assert [pr.kind for pr in problems] == ["corrupt"] and problems[0].offset == off5
    assert got == evs[:5] + evs[6:]
    with pytest.raises(FileExistsError):
        ml.LcmLogWriter(p)
