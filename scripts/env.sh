# Sourced by demo.sh and test.sh: make .venv with Python 3.12 and install focal-prep into it.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for cand in python3.12 python3 python; do
    if command -v "$cand" >/dev/null && "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then PY=$cand; break; fi
  done
fi
[ -n "$PY" ] || { echo "focal-prep needs Python 3.12 (lerobot 0.6 requires it); set PYTHON=/path/to/python3.12" >&2; exit 1; }
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[${FOCAL_PREP_EXTRAS:-test}]"
export HF_HUB_OFFLINE=1
