#!/usr/bin/env bash
# The prepared GPU check: benchmarks/device_smoke.py on the GPU, then benchmarks/gpu_check.py with its defaults
# (the paper preset on one CUDA GPU), within 8 minutes; prints the smoke run's checks and one Markdown table
# (docs/benchmarks.md, "GPU check"). Needs no network: only this repository and its virtual environment (a CUDA
# build of torch). Extra arguments go to gpu_check.py.
#
#   bash benchmarks/gpu_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-${AED_VENV:-.venv}/bin/python}  # the venv run.sh set up (AED_VENV as run.sh reads it)
LIMIT_S=420  # 8 minutes, less the GPU probe, the device smoke run and the interpreters' start

if [ ! -x "$PYTHON" ]; then
  echo "gpu_check: no Python at $PYTHON (set up the venv with ./run.sh, or set PYTHON=...)" >&2
  exit 2
fi
"$PYTHON" - <<'EOF' || exit 2
import os
import sys

import torch

if not torch.cuda.is_available():
    sys.exit(f"gpu_check: no CUDA GPU is visible to torch {torch.__version__} (CUDA build: {torch.version.cuda}, "
             f"CUDA_VISIBLE_DEVICES={os.environ.get('CUDA_VISIBLE_DEVICES', 'unset')}); this check needs one "
             "(an H100); nothing was measured")
EOF

# large blocks come and go between the rows (two models, then training near the memory limit)
export PYTORCH_CUDA_ALLOC_CONF=${PYTORCH_CUDA_ALLOC_CONF:-expandable_segments:True}
# first the device plumbing at the tiny preset (train, resume, deploy on the GPU against the CPU), ~30 s
PYTHONPATH=. timeout --kill-after=10 120 "$PYTHON" benchmarks/device_smoke.py --device cuda || exit 1
status=0
PYTHONPATH=. timeout --kill-after=10 "$LIMIT_S" "$PYTHON" benchmarks/gpu_check.py "$@" || status=$?
if [ "$status" -eq 124 ]; then
  echo "gpu_check: stopped at the ${LIMIT_S} s limit; the rows above are what was measured" >&2
fi
exit "$status"
