#!/usr/bin/env bash
# One-command check of the GPU path of the real teachers, on a machine with one GPU and no
# internet (package registries only), in well under 8 minutes:
#   1. a Python with focal-prep's dependencies: $FOCAL_PREP_PYTHON, else .venv (made and filled
#      from the package registries by scripts/env.sh when missing), else a system python3 that
#      already has torch (e.g. a CUDA image), with this checkout on PYTHONPATH;
#   2. the optional vggt source: VGGT_SRC=/path/to/a/vggt/checkout puts its `vggt` package on
#      PYTHONPATH (vggt is on no package index); without it the real-Aggregator tests skip;
#   3. tests/test_teacher_adapters.py (its GPU tests run only where CUDA is visible), with the
#      skip reasons printed;
#   4. benchmarks/teacher_throughput.py on the GPU and, for the record, the same on the CPU;
#   5. the real-size models with random weights (no download): VGGT-1B's aggregator from its
#      published config (needs VGGT_SRC) for batch sizes 1-8, and Track4World at its released
#      size (DA3-GIANT backbone; needs T4W_REPO=/path/to/a/Track4World checkout with its
#      requirements, `pip install -e ".[track4world]"`): frames/s of the teacher stage and of
#      the pure forward, their ratio, peak GPU memory, one JSON ($GPU_CHECK_JSON, default
#      gpu_check.json).
# Without CUDA it stops with a message; GPU_CHECK_CPU=1 runs its CPU mode instead (one forward
# of each real-size model at a reduced resolution: proves the path, not the speed).
# Usage: bash scripts/gpu_check.sh   (VGGT_SRC=..., T4W_REPO=... optional; GPU_CHECK_FRAMES=64 default)
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
START=$(date +%s)
say() { printf '\n== %s (t=%ss)\n' "$*" "$(( $(date +%s) - START ))"; }
# every step is bounded by its own cap and by what is left of a 470 s budget (under 8 minutes)
cap() { local left=$(( 470 - ($(date +%s) - START) )); if [ "$left" -lt "$1" ]; then echo $(( left > 5 ? left : 5 )); else echo "$1"; fi; }

say "python"
PY=${FOCAL_PREP_PYTHON:-}
if [ -z "$PY" ] && [ -x .venv/bin/python ] && .venv/bin/python -c 'import torch, focal_prep' 2>/dev/null; then PY=.venv/bin/python; fi
if [ -z "$PY" ]; then
  # scripts/env.sh makes .venv and installs focal-prep[test] from the registries; bounded in time
  if FOCAL_PREP_EXTRAS=test timeout "$(cap 240)" bash -c 'source scripts/env.sh' >/tmp/gpu_check_install.log 2>&1 && .venv/bin/python -c 'import torch' 2>/dev/null; then
    PY=.venv/bin/python
  else
    echo "could not install into .venv (log: /tmp/gpu_check_install.log); trying a system python with torch"
    for cand in python3 python; do
      if command -v "$cand" >/dev/null && "$cand" -c 'import torch, pydantic, cv2, PIL, yaml, pytest' 2>/dev/null; then PY=$cand; break; fi
    done
  fi
fi
[ -n "$PY" ] || { echo "no usable Python: set FOCAL_PREP_PYTHON to one with torch, pydantic, opencv, pillow, pyyaml, pytest" >&2; exit 1; }
export PYTHONPATH="$ROOT${VGGT_SRC:+:$VGGT_SRC}${PYTHONPATH:+:$PYTHONPATH}"
export HF_HUB_OFFLINE=1
"$PY" - <<'EOF'
import importlib.util, sys, torch
print("python", sys.version.split()[0], "| torch", torch.__version__, "| CUDA", torch.version.cuda, "| available:", torch.cuda.is_available())
if torch.cuda.is_available():
    p = torch.cuda.get_device_properties(0)
    print(f"GPU 0: {p.name}, {p.total_memory / 2**30:.1f} GiB, compute capability {p.major}.{p.minor}")
print("vggt importable:", importlib.util.find_spec("vggt") is not None)
EOF
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.used,memory.total,utilization.gpu --format=csv,noheader
if ! "$PY" -c 'import sys, torch; sys.exit(not torch.cuda.is_available())' && [ "${GPU_CHECK_CPU:-0}" != "1" ]; then
  echo "error: no CUDA device is visible to $PY (torch.cuda.is_available() is False): the GPU check needs one." >&2
  echo "       Run it on a GPU machine, or set GPU_CHECK_CPU=1 for its CPU mode (one reduced forward of each real-size model)." >&2
  exit 2
fi

say "tests (GPU tests run where CUDA is visible; skips are listed with their reasons)"
timeout "$(cap 180)" "$PY" -m pytest -q -rs -p no:cacheprovider tests/test_teacher_adapters.py
TEST_RC=$?

FR=${GPU_CHECK_FRAMES:-64}
JSON=${GPU_CHECK_JSON:-$ROOT/gpu_check.json}
REAL=()
[ -n "${VGGT_SRC:-}" ] && REAL+=(--model vggt-1b) || REAL+=(--model none)
[ -n "${T4W_REPO:-}" ] && REAL+=(--track4world "$T4W_REPO")
if ! "$PY" -c 'import sys, torch; sys.exit(not torch.cuda.is_available())'; then
  say "CPU mode: one forward of each real-size model at a reduced resolution (random weights)"
  if [ -z "${VGGT_SRC:-}" ] && [ -z "${T4W_REPO:-}" ]; then echo "set VGGT_SRC and/or T4W_REPO to run the real-size models"; fi
  timeout "$(cap 400)" "$PY" benchmarks/teacher_throughput.py --device cpu "${REAL[@]}" --batches 1 --frames 1 --views 1 --size 28 --repeats 1 --json "$JSON"
  REAL_RC=$?
else
say "benchmark on the GPU"
if "$PY" -c 'import importlib.util, sys; sys.exit(importlib.util.find_spec("vggt") is None)'; then
  timeout "$(cap 90)" "$PY" benchmarks/teacher_throughput.py --device cuda --model vggt-tiny --frames "$FR" --batch 8 --size 256 --repeats 3
fi
timeout "$(cap 90)" "$PY" benchmarks/teacher_throughput.py --device cuda --model small --frames "$FR" --batch 8 --size 256 --repeats 3
say "real-size models, random weights: batch sizes 1-8 (VGGT-1B), one clip per call (Track4World) -> $JSON"
timeout "$(cap 240)" "$PY" benchmarks/teacher_throughput.py --device cuda "${REAL[@]}" --batches 1,2,3,4,5,6,7,8 --frames 16 --views 2 --size 256 --repeats 3 --json "$JSON"
REAL_RC=$?
fi

say "benchmark on the CPU (same script, small module)"
timeout "$(cap 90)" "$PY" benchmarks/teacher_throughput.py --device cpu --model small --frames 8 --batch 4 --repeats 2 --threads 1

say "done: tests exit code $TEST_RC, real-size models exit code ${REAL_RC:-skipped} ($JSON)"
[ "$TEST_RC" -eq 0 ] && [ "${REAL_RC:-0}" -eq 0 ]
