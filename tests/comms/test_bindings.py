"""The committed LCM bindings are exactly what lcm-gen makes from lcmtypes/, and importable by full name."""

from __future__ import annotations

import importlib
from pathlib import Path

from tools import gen_lcm

ROOT = Path(__file__).resolve().parents[2]


def test_committed_bindings_match_fresh_generation(tmp_path: Path) -> None:
    fresh = gen_lcm.generate(tmp_path)
    committed = ROOT / "gentlegrasp_msgs"
    fresh_files = {p.name: p.read_text() for p in fresh.glob("*.py")}
    committed_files = {p.name: p.read_text() for p in committed.glob("*.py")}
    assert sorted(fresh_files) == sorted(committed_files), "run: python tools/gen_lcm.py"
    for name, text in fresh_files.items():
        assert committed_files[name] == text, f"{name} differs from lcm-gen output; run: python tools/gen_lcm.py"


def test_types_importable_by_full_lcm_name() -> None:
    for lcm_file in (ROOT / "lcmtypes").glob("*.lcm"):
        text = lcm_file.read_text()
        pkg = text.split("package", 1)[1].split(";", 1)[0].strip()
        for line in text.splitlines():
            if line.startswith("struct "):
                name = line.split()[1]
                cls = importlib.import_module(f"{pkg}.{name}")
                assert getattr(cls, "__name__", "") == name or hasattr(cls, name)
                msg_cls = getattr(importlib.import_module(pkg), name)
                assert msg_cls.decode(msg_cls().encode()).encode() == msg_cls().encode()


def test_every_channel_type_round_trips() -> None:
    from gentlegrasp.comms.channels import CHANNELS

    for ch in CHANNELS.values():
        m = ch.type()
        assert ch.type.decode(m.encode()).encode() == m.encode(), ch.name


def test_channels_doc_matches_table() -> None:
    from gentlegrasp.comms.channels import markdown_table

    assert markdown_table() in (ROOT / "docs" / "channels.md").read_text(), "regenerate docs/channels.md"


CONTROL_PROCESSES = ("grasp_controller.py", "hand_driver.py", "executive.py", "aruco_tracker.py")


def test_no_control_process_reads_sim_ground_truth() -> None:
    """Control processes must work on hardware: they may not subscribe to SIM_* channels."""
    from gentlegrasp.comms import channels

    sim_names = [n for n, c in channels.CHANNELS.items() if c.sim_only]
    for name in CONTROL_PROCESSES:
        path = ROOT / "procs" / name
        assert path.is_file(), f"{path} not found: update CONTROL_PROCESSES"
        text = path.read_text()
        for n in sim_names:
            # The tracker's *simulated camera source* renders from SIM_MARKERS, as a sensor does.
            if name == "aruco_tracker.py" and n == "SIM_MARKERS":
                continue
            assert n not in text, f"{name} mentions {n}"
