#!/usr/bin/env bash
# LIBERO-Object, wrist camera only, end to end: scripted demonstrations (50 per task, layouts other than the 50
# official initial states), `tiny` trained from scratch with and without the world memory at the same budget,
# and both evaluated through the policy service by the official protocol (10 tasks x 50 initial states). Each
# variant is trained, shipped and evaluated before the next starts, so the full model's result comes first.
#
# Training has the bundled pick-place checkpoint's two stages (docs/training.md): `atlasvla train` from scratch
# (whole episodes, 8 per step, under torchrun: NPROC processes of THREADS threads each drawing 8 / NPROC), then
# `atlasvla train-expert` on conditions cached from that frozen encoder. On 2 cores two one-thread processes
# train ~1.2x faster than one two-thread process (docs/research-log.md, "16 robots in half the runs"). Measured
# with NPROC=2, THREADS=1, WORKERS=2 on 2 cores of this project's AMD EPYC (same section): collection 9.75
# demonstrations a minute, from scratch 18.3 s a step over LIBERO's ~105-step demonstrations, caching ~80 steps/s,
# the expert 0.55 s a step, evaluation ~25 s per failing 280-step episode per worker. So ~51 min of collection,
# then per variant ~2.3 h of training and at most ~1.7 h per 500-episode evaluation (less when episodes succeed
# early): ~9 h for both variants.
#
#   training/recipes/libero-object.sh [WORK_DIR]        WORK_DIR default: ./libero-object-run
#
# Every stage resumes: collection skips complete episodes, training resumes from its last save, evaluation
# keeps the episodes its results JSON already holds. Run it in the background (nohup ... &); rerun after an
# interruption. Needs the main venv (`make setup`) and the LIBERO venv (`make libero-venv`).
#
# Environment:
#   SCRATCH_STEPS  optimizer steps of `atlasvla train` from scratch, per variant (default 300)
#   EXPERT_STEPS   optimizer steps of `atlasvla train-expert` after it, per variant (default 4000)
#   WORKERS    simulator processes for collection and evaluation (default 1)
#   NPROC      torchrun processes of `atlasvla train` (default 2; must divide 8, each draws 8 / NPROC episodes)
#   THREADS    torch threads per training process (default 1; the evaluation servers run one thread per worker)
#   SAMPLING   the inference options both models are exported and evaluated with (default "--cfg-scale 1
#              --noise-scale 0.5": what the bundled pick-place checkpoint ships with, chosen there before any
#              LIBERO evaluation; "--cfg-scale 1.5 --noise-scale 1" is the paper's)
#   TASKS, PER_TASK, INIT_STATES, VARIANTS   a part of the run (defaults 0-9, 50, 0-49, "full noworld": the
#              issue's experiment; anything less is not the official protocol: the results JSON lists what ran)
#   SMOKE=1    every stage with tiny counts (1 task, 2 demonstrations, 2 steps, 1 short episode): checks the
#              pipeline in a few minutes, results mean nothing
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
work="$(realpath -m "${1:-libero-object-run}")"
venv="${VENV:-$root/.venv}"
libero_py="${LIBERO_PYTHON:-$root/.venv-libero/bin/python}"
SCRATCH_STEPS=${SCRATCH_STEPS:-300}
EXPERT_STEPS=${EXPERT_STEPS:-4000}
WORKERS=${WORKERS:-1}
NPROC=${NPROC:-2}
THREADS=${THREADS:-1}
if ((8 % NPROC != 0)); then
    echo "NPROC=$NPROC must divide the 8 episodes of a training step" >&2
    exit 2
fi
read -r -a SAMPLING <<<"${SAMPLING:---cfg-scale 1 --noise-scale 0.5}"
TASKS=${TASKS:-0-9}
PER_TASK=${PER_TASK:-50}
INIT_STATES=${INIT_STATES:-0-49}
read -r -a VARIANTS <<<"${VARIANTS:-full noworld}"
for variant in "${VARIANTS[@]}"; do  # checked before the first stage, not after the collection
    [[ $variant == full || $variant == noworld ]] || { echo "VARIANTS: full and/or noworld, got $variant" >&2; exit 2; }
done
EVAL_EXTRA=()
TRAIN_EXTRA=()
if [[ ${SMOKE:-0} == 1 ]]; then
    SCRATCH_STEPS=2
    EXPERT_STEPS=2
    TASKS=0
    PER_TASK=2
    INIT_STATES=0
    EVAL_EXTRA=(--max-steps 5)
    TRAIN_EXTRA=(--max-clip 8)
fi
mkdir -p "$work"
export OMP_NUM_THREADS=$THREADS
stage() { echo "== [$(date -u +%H:%M:%S)] $*"; }

stage "demonstrations: LIBERO-Object tasks $TASKS x $PER_TASK, scripted expert, 128 x 128 wrist RGB-D"
"$libero_py" -m atlasvla_client.envs.libero collect --suite libero_object --tasks "$TASKS" --per-task "$PER_TASK" \
    --out "$work/data" --workers "$WORKERS" --resume

for variant in "${VARIANTS[@]}"; do
    ablate=()
    [[ $variant == noworld ]] && ablate=(--ablate world)
    stage "train tiny ($variant) from scratch for $SCRATCH_STEPS steps"
    "$venv/bin/torchrun" --standalone --nproc-per-node "$NPROC" -m atlasvla.training.train --data "$work/data" \
        --preset tiny --out "$work/runs/$variant-scratch" --steps "$SCRATCH_STEPS" --batch $((8 / NPROC)) \
        --threads "$THREADS" --save-every 25 --seed 0 --resume --no-progress \
        ${ablate[@]+"${ablate[@]}"} ${TRAIN_EXTRA[@]+"${TRAIN_EXTRA[@]}"}
    stage "train the action expert of $variant for $EXPERT_STEPS steps (encoder frozen)"
    "$venv/bin/atlasvla" train-expert --init-from "$work/runs/$variant-scratch" --data "$work/data" \
        --out "$work/runs/$variant" --steps "$EXPERT_STEPS" --threads "$THREADS" --save-every 250 --seed 1 \
        --resume --no-progress
    stage "ship $variant: float16, sampled with ${SAMPLING[*]}"
    "$venv/bin/atlasvla" export "$work/runs/$variant" "$work/ship/$variant" "${SAMPLING[@]}"

    stage "evaluate $variant through the service: tasks $TASKS x initial states $INIT_STATES"
    log="$work/serve-$variant.log"
    # as the service ships: ONNX Runtime (exported into $work/onnx/$variant on first start), one thread per
    # inference worker, as many workers as the cores hold
    "$venv/bin/atlasvla" serve --host 127.0.0.1 --port 0 --metrics-port -1 --runtime onnx \
        --onnx-dir "$work/onnx/$variant" --checkpoint "$work/ship/$variant" --threads 1 >"$log" 2>&1 &
    server=$!
    target=""
    for _ in $(seq 1 1200); do  # up to 10 min: the first start exports the ONNX graphs
        target=$(grep -o "listening on [^ ]*" "$log" | awk '{print $3}' | head -1 || true)
        [[ -n $target ]] && grep -q "ready" "$log" && break
        kill -0 "$server" 2>/dev/null || { echo "the server exited:"; tail -20 "$log"; exit 1; }
        sleep 0.5
    done
    [[ -n $target ]] || { echo "the server was not ready"; kill "$server"; exit 1; }
    rc=0
    "$libero_py" -m atlasvla_client.envs.libero eval --target "$target" --suite libero_object --tasks "$TASKS" \
        --init-states "$INIT_STATES" --workers "$WORKERS" --json "$work/eval-$variant.json" \
        ${EVAL_EXTRA[@]+"${EVAL_EXTRA[@]}"} || rc=$?
    kill -TERM "$server"
    wait "$server" || true
    [[ $rc == 0 ]] || exit "$rc"
done
stage "done: $(printf "%s.json " "${VARIANTS[@]/#/$work/eval-}")"
