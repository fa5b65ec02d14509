#!/usr/bin/env bash
# Create .venv (if missing) and install gentlegrasp from this repository's own files.
#   tools/setup.sh [extra]     e.g. tools/setup.sh test
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
extra=${1:-}
if [ "$extra" = "-h" ] || [ "$extra" = "--help" ]; then
  echo "usage: tools/setup.sh [extra]   extra: one of pyproject.toml's [project.optional-dependencies]"
  exit 0
fi
if [ -n "$extra" ] && ! grep -q "^$extra = \[" pyproject.toml; then
  echo "tools/setup.sh: no extra '$extra' in pyproject.toml's [project.optional-dependencies]" >&2
  exit 2
fi
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi
stamp=.venv/.installed${extra:+-$extra}
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q -e ".${extra:+[$extra]}"
  .venv/bin/python -m gentlegrasp.arm.kinematics  # compile the arm's kernels into numba's cache once
  touch "$stamp"
fi
