"""Fuzzing the input boundaries: every LCM decoder, the bus's receive path, the qb reply decoders, the
launch-profile parser. Bad bytes and bad text must give the one documented error type, never another
exception (a stray IndexError in a callback or a parser is a crashed process or a traceback to a user).
"""

from __future__ import annotations

import random
import struct
import tomllib
from pathlib import Path

import pytest
from faultlib import faults
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import bus as busmod
from gentlegrasp.comms.channels import TYPES_BY_NAME
from gentlegrasp.hand import qbproto as qb
from gentlegrasp.system.profile import ProfileError, parse_profile

ROOT = Path(__file__).resolve().parents[2]
TYPES = sorted(TYPES_BY_NAME.values(), key=lambda t: t.__name__)
FINGERPRINTS = [t._get_packed_fingerprint() for t in TYPES]


def _sample(t: type, rng: random.Random) -> bytes:
    """A valid encoding of t with some content (arrays non-empty where the type has a length field)."""
    m = t()
    for name in t.__slots__:
        v = getattr(m, name)
        if isinstance(v, bool):
            setattr(m, name, rng.random() < 0.5)
        elif isinstance(v, int):
            setattr(m, name, rng.randrange(0, 3) if name.startswith(("num_", "size")) else rng.randrange(-99, 99))
        elif isinstance(v, float):
            setattr(m, name, rng.uniform(-1, 1))
        elif isinstance(v, str):
            setattr(m, name, "é" * rng.randrange(0, 5))
    try:
        return _fix_lengths(m).encode()
    except Exception:  # a length field that did not match its array: fall back to the empty message
        return t().encode()


def _fix_lengths(m):  # noqa: ANN001, ANN202
    """Make variable-length arrays agree with their length fields (heartbeat_t.num_counters, ...)."""
    for name in m.__slots__:
        if name.startswith("num_") or name == "size":
            n = getattr(m, name)
            for arr in m.__slots__:
                v = getattr(m, arr)
                if isinstance(v, (list, tuple, bytes)) and arr != name and _dims_on(m, arr, name):
                    if isinstance(v, bytes):
                        setattr(m, arr, bytes(n))
                    else:
                        elem = _element(m, arr)
                        setattr(m, arr, [elem() if callable(elem) else elem for _ in range(n)])
    return m


def _dims_on(m, arr: str, length: str) -> bool:  # noqa: ANN001
    dims = dict(zip(m.__slots__, m.__dimensions__, strict=True)).get(arr)
    return bool(dims) and dims[0] == length


def _element(m, arr: str):  # noqa: ANN001, ANN202
    typ = dict(zip(m.__slots__, m.__typenames__, strict=True))[arr]
    if typ in ("string",):
        return ""
    if typ in ("double", "float"):
        return 0.0
    if typ == "boolean":
        return False
    if "." in typ or typ.endswith("_t"):
        return getattr(msgs, typ.split(".")[-1])
    return 0


def test_every_type_has_a_working_sample() -> None:
    rng = random.Random(1)
    for t in TYPES:
        data = _sample(t, rng)
        assert isinstance(busmod.decode(t, data), t)


@settings(max_examples=400, deadline=None)
@given(t=st.sampled_from(TYPES), data=st.binary(max_size=400))
def test_decode_random_bytes_raises_value_error_only(t: type, data: bytes) -> None:
    try:
        busmod.decode(t, data)
    except ValueError:
        pass


@settings(max_examples=400, deadline=None)
@given(t=st.sampled_from(TYPES), body=st.binary(max_size=400))
def test_decode_right_fingerprint_random_body(t: type, body: bytes) -> None:
    try:
        m = busmod.decode(t, t._get_packed_fingerprint() + body)
    except ValueError:
        return
    assert isinstance(m, t)


@settings(max_examples=300, deadline=None)
@given(t=st.sampled_from(TYPES), other=st.sampled_from(TYPES), seed=st.integers(0, 2**31), cut=st.floats(0, 1))
def test_decode_wrong_type_or_truncated(t: type, other: type, seed: int, cut: float) -> None:
    rng = random.Random(seed)
    good = _sample(t, rng)
    if other is not t:
        with pytest.raises(ValueError):
            busmod.decode(other, good)  # another type's fingerprint
    n = int(cut * (len(good) - 1))
    try:
        busmod.decode(t, good[:n])
    except ValueError:
        pass


@settings(max_examples=300, deadline=None)
@given(t=st.sampled_from(TYPES), seed=st.integers(0, 2**31), flips=st.lists(st.tuples(st.integers(0, 10**6),
                                                                                       st.integers(1, 255)),
                                                                             min_size=1, max_size=6))
def test_decode_bit_flipped_valid_message(t: type, seed: int, flips: list[tuple[int, int]]) -> None:
    good = bytearray(_sample(t, random.Random(seed)))
    for pos, x in flips:
        good[8 + pos % max(1, len(good) - 8) if len(good) > 8 else pos % len(good)] ^= x
    try:
        busmod.decode(t, bytes(good))
    except ValueError:
        pass


def test_length_fields_out_of_range_are_value_errors() -> None:
    """A huge or negative array length must fail at once (no allocation of the claimed size, no hang)."""
    for n in (-1, -(2**31), 2**31 - 1):
        data = msgs.heartbeat_t._get_packed_fingerprint() + struct.pack(">q", 1)
        data += struct.pack(">I", 2) + b"a\0" + struct.pack(">I", 2) + b"h\0" + struct.pack(">ib", 1, 1)
        data += struct.pack(">I", 1) + b"\0" + struct.pack(">i", n)
        with pytest.raises(ValueError):
            busmod.decode(msgs.heartbeat_t, data)
        pv = msgs.tactile_preview_t._get_packed_fingerprint() + struct.pack(">qbhhi", 1, 0, 1, 1, n)
        try:
            busmod.decode(msgs.tactile_preview_t, pv)
        except ValueError:
            pass


def test_bus_counts_and_drops_garbage_on_every_channel_and_keeps_delivering() -> None:
    """The receive path end to end (memq: in-process, no network): undecodable messages are counted per
    channel, the callback never sees them, and good messages after them still arrive."""
    b = busmod.Bus("memq://")
    got: list[str] = []
    chans = list(faults.channels.CHANNELS)
    for ch in chans:
        b.subscribe(ch, faults.channels.CHANNELS[ch].type, lambda m, c, r: got.append(c), queue=100000)
    sent = faults.garbage(b, 30, chans, seed=3)
    while b.handle(0):
        pass
    assert not got
    for ch in chans:
        assert b.stats[ch].undecodable == sent[ch] == 30, ch
    for ch in chans:
        b.publish(ch, faults.channels.CHANNELS[ch].type())
    while b.handle(0):
        pass
    assert sorted(got) == sorted(chans)


# -- qb reply decoders -----------------------------------------------------------------------------------
DECODERS = [qb.decode_ping, qb.decode_set_inputs_ack, qb.decode_activate, qb.decode_inputs,
            qb.decode_set_inputs_request, qb.decode_measurements, qb.decode_currents, qb.decode_curr_and_meas,
            qb.decode_watchdog_request]


@settings(max_examples=400, deadline=None)
@given(dev=st.integers(0, 255), cmd=st.integers(0, 255), payload=st.binary(max_size=40),
       decoder=st.sampled_from(DECODERS))
def test_qb_reply_decoders_raise_protocol_error_only(dev: int, cmd: int, payload: bytes, decoder) -> None:  # noqa: ANN001
    """The hand driver catches qb.ProtocolError around every reply decoder; nothing else may escape."""
    try:
        decoder(qb.Frame(dev, cmd, payload))
    except qb.ProtocolError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_qb_info_text_never_raises(raw: bytes) -> None:
    assert isinstance(qb.decode_info(raw), str)


# -- the launch-profile parser ---------------------------------------------------------------------------
SIM = (ROOT / "profiles" / "sim.toml").read_text()
HW = (ROOT / "profiles" / "hardware.toml").read_text()
toml_scalars = st.one_of(st.booleans(), st.integers(-(2**40), 2**40), st.floats(allow_nan=False),
                         st.text(max_size=12))
toml_values = st.recursive(toml_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.sampled_from(["name", "cmd", "restart", "x", "env", "nice"]),
                                                 inner, max_size=4)), max_leaves=12)
KEYS = ["name", "cmd", "restart", "required", "heartbeat", "heartbeat_timeout_s", "max_restarts", "restart_window_s",
        "backoff_initial_s", "stop_priority", "start_delay_s", "env", "enabled", "hand_driver", "nice", "unknown",
        "log", "stop_when", "release_wait_s", "lcm_url", "description", "release_before_priority"]


def _parse_ok_or_profile_error(text: str) -> None:
    try:
        parse_profile(text, "fuzz.toml")
    except ProfileError as exc:
        assert "fuzz.toml" in str(exc)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text(max_size=300))
def test_profile_random_text(text: str) -> None:
    _parse_ok_or_profile_error(text)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(base=st.sampled_from([SIM, HW]), data=st.data())
def test_profile_mutated_lines(base: str, data: st.DataObject) -> None:
    lines = base.splitlines()
    for _ in range(data.draw(st.integers(1, 5))):
        i = data.draw(st.integers(0, len(lines) - 1))
        op = data.draw(st.sampled_from(["delete", "value", "key", "dup", "truncate"]))
        if op == "delete":
            del lines[i]
        elif op == "value" and "=" in lines[i]:
            k = lines[i].split("=", 1)[0]
            lines[i] = f"{k}= {faults._toml_value(data.draw(toml_values))}"
        elif op == "key":
            lines.insert(i, f"{data.draw(st.sampled_from(KEYS))} = {faults._toml_value(data.draw(toml_values))}")
        elif op == "dup":
            lines.insert(i, lines[i])
        elif lines[i]:
            lines[i] = lines[i][: data.draw(st.integers(0, len(lines[i]) - 1))]
        if not lines:
            break
    _parse_ok_or_profile_error("\n".join(lines))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(["profile", "vars", "defaults", "process", "other"]),
                       st.one_of(toml_values, st.lists(st.dictionaries(st.sampled_from(KEYS), toml_values,
                                                                       max_size=6), max_size=3)),
                       max_size=4))
def test_profile_structured_documents(doc: dict) -> None:
    """Whole documents in TOML's inline forms (process = [{...}], defaults = 3, ...): structure errors too."""
    text = "\n".join(f"{k} = {faults._toml_value(v)}" for k, v in doc.items())
    try:
        assume(isinstance(tomllib.loads(text), dict))
    except tomllib.TOMLDecodeError:
        pass
    _parse_ok_or_profile_error(text)


@pytest.mark.parametrize("text", [
    'process = [{name="a", cmd=["x"], restart="sometimes"}]',
    "process = [1]",
    'defaults = 3\n[[process]]\nname="a"\ncmd=["x"]',
    'vars = 3\n[[process]]\nname="a"\ncmd=["x"]',
])
def test_profile_structure_errors_found_by_the_fuzzer(text: str) -> None:
    _parse_ok_or_profile_error(text)
