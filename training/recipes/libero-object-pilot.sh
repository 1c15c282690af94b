#!/usr/bin/env bash
# The LIBERO-Object pilot (issue 36, 2026-12-24): tasks 0-1, 30 scripted demonstrations each (layouts other than
# the official initial states), a warm start from the bundled pick-place checkpoint with the data's action range
# (--stats-from-data), 30 whole-episode steps, then 1000 steps of the action expert; shipped with the bundled
# checkpoint's sampling and evaluated through the service on official initial states 0-9 of both tasks.
#
#   training/recipes/libero-object-pilot.sh [WORK_DIR]     WORK_DIR default: ./libero-object-pilot
#
# Needs the main venv (make setup) and the LIBERO venv (make libero-venv); ~35 min on 2 cores. Every stage resumes.
#
# Other arms of the pilot share the demonstrations and differ by these variables (defaults: the first pilot):
#   ARM           name of the arm: its runs, shipped weights and results get this suffix (default: none)
#   INIT          warm (from the bundled pick-place checkpoint, --stats-from-data) or scratch (--preset tiny)
#   TRAIN_STEPS   whole-model optimizer steps (default 30)
#   EXPERT_STEPS  optimizer steps of the action expert after it (default 1000)
set -euo pipefail
ARM=${ARM:-}
INIT=${INIT:-warm}
TRAIN_STEPS=${TRAIN_STEPS:-30}
EXPERT_STEPS=${EXPERT_STEPS:-1000}
sfx=${ARM:+-$ARM}
W="$(realpath -m "${1:-libero-object-pilot}")"
cd "$(dirname "$0")/../.."
mkdir -p "$W"
export OMP_NUM_THREADS=1
stage() { echo "== [$(date -u +%H:%M:%S)] $*"; }
stage collect
.venv-libero/bin/python -m atlasvla_client.envs.libero collect --suite libero_object --tasks 0-1 --per-task 30 \
  --out "$W/data" --workers 2 --resume
case $INIT in
  warm) start=(--init-from model/checkpoints/tiny-pick-place --stats-from-data) ;;
  scratch) start=(--preset tiny) ;;
  *) echo "INIT must be warm or scratch, not '$INIT'" >&2; exit 2 ;;
esac
base="$W/runs/$INIT"
[[ $INIT == warm && $TRAIN_STEPS == 30 ]] || base="$W/runs/$INIT-$TRAIN_STEPS"
stage "train ($INIT, $TRAIN_STEPS steps)"
.venv/bin/torchrun --standalone --nproc-per-node 2 -m atlasvla.training.train --data "$W/data" --out "$base" \
  "${start[@]}" --steps "$TRAIN_STEPS" --batch 4 --threads 1 --save-every 10 --seed 0 --resume --no-progress
stage "expert ($EXPERT_STEPS steps)"
.venv/bin/atlasvla train-expert --init-from "$base" --data "$W/data" --out "$W/runs/expert$sfx" \
  --steps "$EXPERT_STEPS" --threads 2 --save-every 500 --seed 1 --resume --no-progress
stage export
.venv/bin/atlasvla export "$W/runs/expert$sfx" "$W/ship$sfx" --cfg-scale 1 --noise-scale 0.5
stage eval
.venv/bin/atlasvla serve --host 127.0.0.1 --port 0 --metrics-port -1 --runtime onnx --onnx-dir "$W/onnx$sfx" \
  --checkpoint "$W/ship$sfx" --threads 1 >"$W/serve$sfx.log" 2>&1 &
server=$!
target=""
for _ in $(seq 1 1200); do  # up to 10 min: the first start exports the ONNX graphs
  target=$(grep -o "listening on [^ ]*" "$W/serve$sfx.log" | awk '{print $3}' | head -1 || true)
  [[ -n $target ]] && grep -q "ready" "$W/serve$sfx.log" && break
  kill -0 "$server" 2>/dev/null || { echo "the server exited:"; tail -20 "$W/serve$sfx.log"; exit 1; }
  sleep 0.5
done
rc=0
.venv-libero/bin/python -m atlasvla_client.envs.libero eval --target "$target" --suite libero_object --tasks 0-1 \
  --init-states 0-9 --workers 2 --json "$W/eval$sfx.json" || rc=$?
kill -TERM "$server"
wait "$server" || true
stage "done: $W/eval$sfx.json"
exit "$rc"
