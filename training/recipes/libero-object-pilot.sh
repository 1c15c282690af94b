#!/usr/bin/env bash
# The LIBERO-Object pilot (issue 36, 2026-12-24): tasks 0-1, 30 scripted demonstrations each (layouts other than
# the official initial states), a warm start from the bundled pick-place checkpoint with the data's action range
# (--stats-from-data), 30 whole-episode steps, then 1000 steps of the action expert; shipped with the bundled
# checkpoint's sampling and evaluated through the service on official initial states 0-9 of both tasks.
#
#   training/recipes/libero-object-pilot.sh [WORK_DIR]     WORK_DIR default: ./libero-object-pilot
#
# Needs the main venv (make setup) and the LIBERO venv (make libero-venv); ~35 min on 2 cores. Every stage resumes.
set -euo pipefail
W="$(realpath -m "${1:-libero-object-pilot}")"
cd "$(dirname "$0")/../.."
mkdir -p "$W"
export OMP_NUM_THREADS=1
stage() { echo "== [$(date -u +%H:%M:%S)] $*"; }
stage collect
.venv-libero/bin/python -m atlasvla_client.libero collect --suite libero_object --tasks 0-1 --per-task 30 \
  --out "$W/data" --workers 2 --resume
stage train
.venv/bin/torchrun --standalone --nproc-per-node 2 -m atlasvla.training.train --data "$W/data" --out "$W/runs/warm" \
  --init-from model/checkpoints/tiny-pick-place --stats-from-data --steps 30 --batch 4 --threads 1 --save-every 10 \
  --seed 0 --resume --no-progress
stage expert
.venv/bin/atlasvla train-expert --init-from "$W/runs/warm" --data "$W/data" --out "$W/runs/expert" --steps 1000 \
  --threads 2 --save-every 500 --seed 1 --resume --no-progress
stage export
.venv/bin/atlasvla export "$W/runs/expert" "$W/ship" --cfg-scale 1 --noise-scale 0.5
stage eval
.venv/bin/atlasvla serve --host 127.0.0.1 --port 0 --metrics-port -1 --runtime onnx --onnx-dir "$W/onnx" \
  --checkpoint "$W/ship" --threads 1 >"$W/serve.log" 2>&1 &
server=$!
target=""
for _ in $(seq 1 1200); do  # up to 10 min: the first start exports the ONNX graphs
  target=$(grep -o "listening on [^ ]*" "$W/serve.log" | awk '{print $3}' | head -1 || true)
  [[ -n $target ]] && grep -q "ready" "$W/serve.log" && break
  kill -0 "$server" 2>/dev/null || { echo "the server exited:"; tail -20 "$W/serve.log"; exit 1; }
  sleep 0.5
done
rc=0
.venv-libero/bin/python -m atlasvla_client.libero eval --target "$target" --suite libero_object --tasks 0-1 \
  --init-states 0-9 --workers 2 --json "$W/eval.json" || rc=$?
kill -TERM "$server"
wait "$server" || true
stage "done: $W/eval.json"
exit "$rc"
