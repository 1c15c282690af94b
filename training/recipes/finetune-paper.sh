#!/usr/bin/env bash
# Fine-tune the `paper` preset from OpenVLA-7B on a GPU host (the paper's Appendix: FSDP over 8 GPUs, global batch
# 256 = 32 per GPU x 8, peak LR 2e-5; bf16 LLaMA layers, activation checkpointing, frozen vision towers).
#
#   OPENVLA=/models/openvla-7b DATA=data/libero OUT=runs/paper training/recipes/finetune-paper.sh
#   SMOKE=1 ... training/recipes/finetune-paper.sh      # 3 steps, batch 2 x accumulation 2, on a CPU (the test)
#
# Environment:
#   OPENVLA  local OpenVLA-7B folder as published (config.json, model-0000N-of-00003.safetensors + index,
#            tokenizer.json); nothing is downloaded
#   DATA     dataset folder (atlasvla collect / the dataset writer's layout); several: DATA="dir1 dir2"
#   OUT      the run folder (checkpoint, sharded train state, losses); an existing run resumes
#   NPROC    processes (GPUs) on this host (default 8); the per-GPU batch is GLOBAL_BATCH / NPROC / ACCUM
#   BATCH    clips per GPU per forward pass (default 32); gradient accumulation makes up the rest of GLOBAL_BATCH
#   GLOBAL_BATCH (default 256), STEPS (default 10000), LR (default 2e-5), WARMUP (default 200)
#   EXTRA    more arguments for atlasvla.training.finetune_paper (e.g. "--set world_capacity=1024")
#   TORCHRUN, PYTHON   the commands to run (default: torchrun, python on PATH)
#
# A global batch of 256 clips needs NPROC x BATCH x accumulation = 256: with fewer GPUs or less memory per GPU,
# lower BATCH and the accumulation steps grow. Not run here on real weights (no GPU host, no 7B folder): the
# recipe's path is tested on a CPU with a tiny OpenVLA-layout folder (tests/training/test_finetune_paper.py).
set -euo pipefail

SMOKE=${SMOKE:-0}
OPENVLA=${OPENVLA:?set OPENVLA to a local OpenVLA-7B folder}
DATA=${DATA:?set DATA to a dataset folder}
OUT=${OUT:-runs/paper-finetune}
NPROC=${NPROC:-8}
TORCHRUN=${TORCHRUN:-torchrun}
EXTRA=${EXTRA:-}

if [[ $SMOKE == 1 ]]; then
    GLOBAL_BATCH=${GLOBAL_BATCH:-4} BATCH=${BATCH:-2} STEPS=${STEPS:-3} LR=${LR:-1e-3} WARMUP=${WARMUP:-1}
    LOSS_STEPS=2 SAVE_EVERY=3
else
    GLOBAL_BATCH=${GLOBAL_BATCH:-256} BATCH=${BATCH:-32} STEPS=${STEPS:-10000} LR=${LR:-2e-5} WARMUP=${WARMUP:-200}
    LOSS_STEPS=4 SAVE_EVERY=500
fi

data_args=()
for d in $DATA; do
    data_args+=(--data "$d")
done
resume=()
if [[ -f $OUT/train_state/progress.json ]]; then
    resume=(--resume)
fi

# shellcheck disable=SC2086  # EXTRA is a list of arguments
"$TORCHRUN" --standalone --nproc-per-node "$NPROC" -m atlasvla.training.finetune_paper \
    "${data_args[@]}" --openvla "$OPENVLA" --out "$OUT" --steps "$STEPS" --global-batch "$GLOBAL_BATCH" \
    --batch "$BATCH" --lr "$LR" --warmup "$WARMUP" --loss-steps "$LOSS_STEPS" --save-every "$SAVE_EVERY" \
    --precision bf16 ${resume[@]+"${resume[@]}"} $EXTRA
