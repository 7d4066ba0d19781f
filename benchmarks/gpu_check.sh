#!/usr/bin/env bash
# One-shot accelerator check (< 8 min on one H100), three steps, each reported even when an earlier one
# failed: (1) the RL scripts' start-up path with --device auto on synthetic inputs
# (benchmarks/startup_check.py), (2) the CUDA tests, (3) one paper-scale iteration per component
# (benchmarks/paper_scale.py), eager and torch.compile'd. Needs no simulator and no weights. Exit status:
# the number of steps that failed.
#
# The accelerator machine has torch (CUDA), numpy, h5py, tensorboard, but not gymnasium / tyro / pytest,
# which the scripts import. Prepare their wheels once on a machine with PyPI, into .gpu_wheels/ (ignored
# by git, carried along by the device tool):
#   pip download --only-binary=:all: --python-version 3.12 --platform manylinux2014_x86_64 \
#       -d .gpu_wheels gymnasium==1.2.0 tyro==0.9.32 pytest==8.4.1
# They are installed with `python -m pip` (the interpreter that runs the checks, no dependency resolution,
# numpy left out) into .gpu_site/, put on
# PYTHONPATH, so a read-only system environment is never written.
# SIM_SECONDS: the simulator's seconds per paper-scale iteration, measured on the CPU (8 stack_three envs,
# one chunk each, one 96 px render per chunk; `python benchmarks/paper_scale.py --device cpu` prints it):
# 0.78 s on the project's 2-core machine (README, "Paper scale").
set -uo pipefail
cd "$(dirname "$0")/.."
SIM_SECONDS="${SIM_SECONDS:-0.78}"
UPDATES="${UPDATES:-20}"  # gradient steps timed per variant (a CPU dry run: UPDATES=2)
LIMIT="${LIMIT:-1}"  # multiplies every step's time limit (a CPU dry run: LIMIT=4)
PY="${PYTHON:-python}"

if ! "$PY" -c "import gymnasium, tyro, pytest" 2>/dev/null; then
  if [ ! -d .gpu_wheels ]; then
    echo "error: gymnasium / tyro / pytest missing and no .gpu_wheels/ (see the header of $0)"; exit 2
  fi
  # every wheel there but numpy (the machine's own stays: torch was built against it), without resolving
  wheels=$(ls .gpu_wheels/*.whl | grep -v '/numpy-')
  "$PY" -m pip install -q --no-deps --no-index --target .gpu_site $wheels \
    || { echo "error: installing .gpu_wheels failed"; exit 2; }
  export PYTHONPATH="$PWD/.gpu_site${PYTHONPATH:+:$PYTHONPATH}"
fi
"$PY" - <<'PY'
import torch
print("torch", torch.__version__, "| CUDA", torch.cuda.is_available(),
      torch.cuda.get_device_name(0) if torch.cuda.is_available() else "")
PY

failed=()
step() {  # step NAME SECONDS CMD...: run, report its status, go on
  local name=$1 limit=$2; shift 2
  echo "== $name"
  timeout "$((limit * LIMIT))" "$@"
  local rc=$?
  [ "$rc" -eq 0 ] && echo "== $name: ok" || { echo "== $name: FAILED (exit $rc)"; failed+=("$name"); }
}

step "start-up path, --device auto (benchmarks/startup_check.py)" 120 \
  "$PY" benchmarks/startup_check.py --device auto
# the simulator tests need robosuite and are not collected
step "CUDA tests (tests/test_device.py)" 240 \
  "$PY" -m pytest -q -p no:cacheprovider tests/test_device.py \
  -k "cuda or resolve or potential or similarity or actor or fused or dtype or rng"
step "paper-scale iteration (benchmarks/paper_scale.py)" 300 \
  "$PY" benchmarks/paper_scale.py --device auto --compile --updates "$UPDATES" ${SIM_SECONDS:+--sim-seconds "$SIM_SECONDS"}

echo "== summary: ${#failed[@]} of 3 steps failed${failed:+: ${failed[*]}}"
exit "${#failed[@]}"
