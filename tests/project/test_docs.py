"""The docs are for users: generated parts are current, and no development diary creeps back in."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# Phrases of a work diary (people, work sessions, stories of what was tried); docs say what holds now and
# keep the reasons of a decision in docs/decisions/, the history in commit bodies.
DIARY = re.compile(
    r"\bsession[ -][0-9]|\bthis session\b|\bthe lead\b|\bother engineers\b|\btried and dropped\b|"
    r"\b(?:I|we) (?:found|have not|tried)\b|\breported to the\b|\blevers if\b|\bnot measured yet\b",
    re.IGNORECASE,
)


def _texts() -> list[Path]:
    files = [ROOT / "README.md", ROOT / "launch.py", *sorted((ROOT / "docs").rglob("*.md"))]
    for d in ("gentlegrasp", "procs", "tools"):
        files += sorted((ROOT / d).rglob("*.py"))
    return files


def test_performance_index_is_generated_and_current() -> None:
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "perf_doc.py"), "--check"], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr


def test_no_development_diary_in_docs_comments_or_help() -> None:
    hits = []
    for f in _texts():
        for n, line in enumerate(f.read_text().splitlines(), 1):
            if DIARY.search(line) and f.name != "test_docs.py":
                hits.append(f"{f.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not hits, "diary phrases (see tests/project/test_docs.py):\n" + "\n".join(hits)


def test_every_decision_record_is_listed_and_has_its_sections() -> None:
    d = ROOT / "docs" / "decisions"
    index = (d / "README.md").read_text()
    records = sorted(p for p in d.glob("[0-9][0-9][0-9][0-9]-*.md"))
    assert records
    for p in records:
        assert f"]({p.name})" in index, f"{p.name} is not listed in docs/decisions/README.md"
        text = p.read_text()
        for section in ("## Context", "## Decision", "## Consequences"):
            assert section in text, f"{p.name} has no '{section}'"
