#!/usr/bin/env bash
# One-shot accelerator check (< 8 min on one H100): the CUDA tests, then one paper-scale iteration per
# component (benchmarks/paper_scale.py), eager and torch.compile'd. Needs no simulator and no weights.
#
# The accelerator machine has torch (CUDA), numpy, h5py, tensorboard, but not gymnasium / tyro / pytest,
# which the scripts import. Prepare their wheels once on a machine with PyPI, into .gpu_wheels/ (ignored
# by git, carried along by the device tool):
#   pip download --only-binary=:all: --python-version 3.12 --platform manylinux2014_x86_64 \
#       -d .gpu_wheels gymnasium==1.2.0 tyro==0.9.32 pytest==8.4.1
# SIM_SECONDS: the simulator's seconds per paper-scale iteration, measured on the CPU (8 stack_three envs,
# one chunk each, one 96 px render per chunk; `python benchmarks/paper_scale.py --device cpu` prints it):
# 0.78 s on the project's 2-core machine (README, "Paper scale").
set -euo pipefail
cd "$(dirname "$0")/.."
SIM_SECONDS="${SIM_SECONDS:-0.78}"

if ! python -c "import gymnasium, tyro, pytest" 2>/dev/null; then
  if [ ! -d .gpu_wheels ]; then
    echo "error: gymnasium / tyro / pytest missing and no .gpu_wheels/ (see the header of $0)"; exit 2
  fi
  pip install -q --no-index --find-links .gpu_wheels gymnasium==1.2.0 tyro==0.9.32 pytest==8.4.1
fi
python - <<'PY'
import torch
print("torch", torch.__version__, "| CUDA", torch.cuda.is_available(),
      torch.cuda.get_device_name(0) if torch.cuda.is_available() else "")
PY

echo "== CUDA tests (tests/test_device.py; the simulator tests need robosuite and are not collected)"
timeout 240 python -m pytest -q -p no:cacheprovider tests/test_device.py -k "cuda or resolve or potential or similarity or actor" 2>&1 | tail -15

echo "== paper-scale iteration (benchmarks/paper_scale.py)"
timeout 300 python benchmarks/paper_scale.py --device auto --compile ${SIM_SECONDS:+--sim-seconds "$SIM_SECONDS"}
