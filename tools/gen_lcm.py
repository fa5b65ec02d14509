"""Regenerate the Python LCM bindings in gentlegrasp_msgs/ from lcmtypes/*.lcm with lcm-gen.

Usage: python tools/gen_lcm.py [--out DIR]   (default: the repository root)
The lcm wheel ships lcm-gen; this finds it beside the running interpreter or on PATH.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "gentlegrasp_msgs"


def lcm_gen_path() -> str:
    """lcm-gen from the same environment as this interpreter, else from PATH."""
    beside = Path(sys.executable).parent / "lcm-gen"
    if beside.exists():
        return str(beside)
    found = shutil.which("lcm-gen")
    if not found:
        raise SystemExit("lcm-gen not found: pip install lcm (the wheel ships lcm-gen)")
    return found


def generate(out: Path) -> Path:
    """Write out/gentlegrasp_msgs/*.py; returns the package directory."""
    sources = sorted(str(p) for p in (ROOT / "lcmtypes").glob("*.lcm"))
    pkg = out / PACKAGE
    if pkg.exists():
        shutil.rmtree(pkg)
    subprocess.run([lcm_gen_path(), "-p", "--ppath", str(out), *sources], check=True)
    return pkg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=ROOT)
    args = ap.parse_args()
    pkg = generate(args.out)
    print(f"generated {len(list(pkg.glob('*.py'))) - 1} types in {pkg}")


if __name__ == "__main__":
    main()
