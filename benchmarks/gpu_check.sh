#!/usr/bin/env bash
# The GPU check: the `paper` preset (8.9 B parameters; random weights, or --openvla DIR) in bf16 on one GPU, 1 and 8
# episodes, eager and compiled (`atlasvla serve --compile`: CUDA graphs) DDIM loop, built as `atlasvla serve` builds
# it (AtlasPolicy.from_config / from_preset, one bf16 copy of the weights, no patches); prints a table and JSON and writes the JSON to
# $GPU_CHECK_JSON (default benchmarks/results/gpu_check.json). Sized to finish within 5 minutes on one H100.
#
#   benchmarks/gpu_check.sh                      # the check
#   benchmarks/gpu_check.sh --batch 1 --variants eager      # any flag of benchmarks/bench_gpu.py is passed on
#   benchmarks/gpu_check.sh --dry-run            # the same code path on the CPU with `tiny`, in seconds
#
# Python: $PYTHON, else .venv/bin/python, else python3; it needs torch with CUDA and this project installed
# (pip install -e .). Exit status: 0 all cases ran, 1 a case failed (its row says why), 2 no usable GPU.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
py="${PYTHON:-}"
if [ -z "$py" ]; then
  if [ -x "$root/.venv/bin/python" ]; then py="$root/.venv/bin/python"; else py="python3"; fi
fi
if ! "$py" -c "import atlasvla.model, atlasvla_client" 2>/dev/null; then
  echo "gpu_check: $py cannot import atlasvla (install the project: pip install -e .)" >&2
  exit 2
fi
for arg in "$@"; do
  if [ "$arg" = "--dry-run" ]; then
    exec "$py" benchmarks/bench_gpu.py "$@"
  fi
done
if ! "$py" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  echo "gpu_check: torch $("$py" -c 'import torch; print(torch.__version__)') sees no CUDA device" >&2
  exit 2
fi
if command -v nvidia-smi >/dev/null; then
  nvidia-smi --query-gpu=name,memory.used,memory.total,utilization.gpu --format=csv,noheader >&2 || echo "gpu_check: nvidia-smi failed" >&2
fi
exec "$py" benchmarks/bench_gpu.py --device cuda --preset paper --dtype bfloat16 --batch 1 8 \
  --variants eager compiled --json "${GPU_CHECK_JSON:-benchmarks/results/gpu_check.json}" "$@"
