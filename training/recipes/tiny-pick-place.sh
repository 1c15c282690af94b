#!/usr/bin/env bash
# Reproduce the bundled checkpoint model/checkpoints/tiny-pick-place (v7b) from an empty data folder.
#
#   training/recipes/tiny-pick-place.sh                      # the real recipe: ~6 h of two CPU cores
#   SMOKE=1 DATA=/tmp/d RUNS=/tmp/r OUT=/tmp/ck training/recipes/tiny-pick-place.sh   # every command, tiny counts
#
# Lineage (docs/research-log.md tells why each stage exists):
#   collect 200 pick-place demonstrations (seeds 0..199)
#   v2  atlasvla train from scratch, 660 steps (a 450-step schedule stopped at step 300, then resumed to 660)
#   v3  warm start from v2 with the keypoint stem and the subgoal loss, 200 steps, resumed to 320
#   v4  warm start from v3 with the subgoal-conditioned denoiser: 80 steps with the goal MLP at 1x the LR,
#       then 200 steps from that with the goal MLP at 10x
#   collect 200 DART demonstrations (seeds 300000..300199)
#   v6  atlasvla train-expert from v4 on both datasets, 6000 steps; v7 = the same run resumed to 9000 steps
#   export v7 with float16 weight storage (the bundled checkpoint before v7b)
#   v7b train-expert from the v7 export on the first 100 demonstrations, 1000 steps at LR 1e-4
#   export v7b with float16 weight storage and its sampling options (SHIP_SAMPLING) into $OUT
#
# Environment:
#   DATA     dataset root; pick-place/ and pick-place-dart/ are collected into it (default: data)
#   RUNS     training runs root; must not hold this recipe's run folders yet (default: runs)
#   OUT      the exported checkpoint (default: $RUNS/tiny-pick-place)
#   THREADS  torch threads per training process (default 1, as recorded)
#   WORKERS  simulator processes of `atlasvla collect` (default 2; does not change the data)
#   NPROC    torchrun processes of every `atlasvla train` stage (default 2, as recorded). The recorded runs
#            drew 4 episodes per process per step, 8 in all; NPROC must divide 8 and each process then draws
#            8 / NPROC. Each process samples its own episodes, so another NPROC trains on other batches.
#   SMOKE=1  run every stage with tiny counts (2 episodes per dataset, a few optimizer steps, 64-pixel model
#            input, 4-step clips) to prove that every command works (tests/training/test_recipe.py)
#   ATLASVLA, TORCHRUN, PYTHON   the commands to run (default: atlasvla, torchrun, python on PATH)
#
# Bit-identical weights are not to be expected: floating-point reductions depend on the CPU, the thread count
# and the torch build (constraints.txt pins it). The recorded runs used two CPU cores, one thread per process.
# Recorded figures (checkpoint README, meta.json): v7 mean loss 0.067 over its last 50 steps, v7b 0.052; on unseen
# layouts `atlasvla eval --task pick-place --episodes 50 --seed 100000 | 200000 --checkpoint "$RUNS/pp13-ft"` gave
# 37/50 and 32/50 for v7b (v7: 32/50, 31/50), and the float16 export in $OUT 67/100 on `--episodes 100 --seed 800000`
# (the float16 v7 export: 63/100).
set -euo pipefail

SMOKE=${SMOKE:-0}
DATA=${DATA:-data}
RUNS=${RUNS:-runs}
OUT=${OUT:-$RUNS/tiny-pick-place}
THREADS=${THREADS:-1}
WORKERS=${WORKERS:-2}
NPROC=${NPROC:-2}
ATLASVLA=${ATLASVLA:-atlasvla}
TORCHRUN=${TORCHRUN:-torchrun}
PYTHON=${PYTHON:-python}

if ((8 % NPROC != 0)); then
    echo "NPROC=$NPROC must divide the 8 episodes of a training step" >&2
    exit 2
fi
BATCH=$((8 / NPROC))

if [[ $SMOKE == 1 ]]; then
    EPISODES=2
    # steps / save interval / where a stopped stage stops, per stage
    V2A_STEPS=8 V2A_SAVE=4 V2A_STOP=4 V2B_STEPS=5 V2B_SAVE=1
    V3A_STEPS=1 V3A_SAVE=1 V3B_STEPS=2 V3B_SAVE=1
    V4A_STEPS=8 V4A_SAVE=4 V4A_STOP=4 V4B_STEPS=1 V4B_SAVE=1
    V6_STEPS=2 V7_STEPS=3 EXPERT_SAVE=1
    V7B_STEPS=2 V7B_SAVE=1
    BATCH=1
    # the first stage's model input shrinks (later stages inherit its config); clips stop after 4 steps
    SMOKE_SCRATCH=(--set image_size=64 --set world_capacity=256 --set ego_len=4)
    SMOKE_TRAIN=(--max-clip 4 --probe-episodes 2 --no-progress)
    SMOKE_EXPERT=(--no-progress)
else
    EPISODES=200
    V2A_STEPS=450 V2A_SAVE=50 V2A_STOP=300 V2B_STEPS=660 V2B_SAVE=30
    V3A_STEPS=200 V3A_SAVE=25 V3B_STEPS=320 V3B_SAVE=20
    V4A_STEPS=240 V4A_SAVE=20 V4A_STOP=80 V4B_STEPS=200 V4B_SAVE=20
    V6_STEPS=6000 V7_STEPS=9000 EXPERT_SAVE=500
    V7B_STEPS=1000 V7B_SAVE=250
    SMOKE_SCRATCH=()
    SMOKE_TRAIN=()
    SMOKE_EXPERT=()
fi

PP=$DATA/pick-place
DART=$DATA/pick-place-dart
V2=$RUNS/pp2-full
V3=$RUNS/pp5-ft
V4A=$RUNS/pp6-goal
V4A_SNAP=$RUNS/pp6-goal-80
V4=$RUNS/pp7-goal
V7=$RUNS/pp10-expert-full
V6_SNAP=$RUNS/pp10-expert-full-6000
V7_EXPORT=$RUNS/tiny-pick-place-v7
V7B=$RUNS/pp13-ft
# the inference options the bundled checkpoint ships with (config fields that shape no weights): guidance 1 and
# initial noise 0.5, chosen on layouts 100000+ and 200000+ (docs/research-log.md, "Guidance 1 and initial noise 0.5")
SHIP_SAMPLING=(--cfg-scale 1.0 --noise-scale 0.5)

for d in "$V2" "$V3" "$V4A" "$V4A_SNAP" "$V4" "$V7" "$V6_SNAP" "$V7_EXPORT" "$V7B"; do
    if [[ -e $d ]]; then
        echo "$d exists: run the recipe with an empty RUNS (RUNS=$RUNS)" >&2
        exit 2
    fi
done

stage() { # a banner with the time since the recipe started
    echo "== [$((SECONDS / 60)) min $((SECONDS % 60)) s] $*"
}

# one `atlasvla train` stage under torchrun (DDP over gloo on CPU)
TRAIN=("$TORCHRUN" --standalone --nproc-per-node "$NPROC" -m atlasvla.training.train)
train() {
    "${TRAIN[@]}" "$@" ${SMOKE_TRAIN[@]+"${SMOKE_TRAIN[@]}"}
}

saved_step() { # the optimizer step of the last complete save in folder $1 (meta.json and losses.json agree), or -1
    "$PYTHON" - "$1" <<'EOF'
import json, sys
from pathlib import Path

d = Path(sys.argv[1])
try:
    step = json.loads((d / "meta.json").read_text())["step"]
    n = len(json.loads((d / "losses.json").read_text()))
except (OSError, ValueError, KeyError):
    print(-1)
else:
    print(step if step == n else -1)
EOF
}

train_until_save() { # train_until_save STEP DIR ARGS...: run a train stage, stop it once DIR holds its step-STEP save
    local step=$1 dir=$2 rc=0
    shift 2
    "${TRAIN[@]}" "$@" ${SMOKE_TRAIN[@]+"${SMOKE_TRAIN[@]}"} &
    local pid=$! # torchrun's own pid: it passes the stop on to its worker processes
    # the conditioning probe's line is the last thing a save writes
    until grep -qs "^{\"step\": $step," "$dir/probe.jsonl"; do
        if ! kill -0 "$pid" 2>/dev/null; then
            wait "$pid" || rc=$?
            echo "the stage writing $dir ended (exit $rc) before its step-$step save" >&2
            exit 1
        fi
        sleep 0.1
    done
    echo "stopping the stage writing $dir after its step-$step save, as the recorded run was stopped"
    kill -TERM "$pid"
    wait "$pid" || true # it exits non-zero because it was stopped; the check below is what counts
    local got
    got=$(saved_step "$dir")
    if [[ $got != "$step" ]]; then
        echo "$dir holds step $got, not $step: the stage ran past the save it should stop at" >&2
        exit 1
    fi
}

stage "demonstrations: $EPISODES pick-place episodes, scripted expert, 128 x 128 wrist RGB + depth"
"$ATLASVLA" collect --task pick-place --episodes "$EPISODES" --out "$PP" --image-size 128 --workers "$WORKERS" \
    --seed 0

stage "v2, steps 0-$V2A_STOP: loss on 16 random steps of each whole-episode clip, a $V2A_STEPS-step schedule"
# v2 predates the keypoint stem, the subgoal loss and the subgoal condition: today's `tiny` preset has all three
# on, so they are switched off here (the values checkpoints of that time load with, model/checkpoint.py
# LEGACY_CONFIG); likewise the depth-confidence loss and trailing DDIM spacing. The recorded run was stopped by hand
# after its step-300 save; this stops it there too.
train_until_save "$V2A_STOP" "$V2" --data "$PP" --out "$V2" --preset tiny \
    --set keypoints=0 --set subgoal_loss_weight=0 --set subgoal_cond=false ${SMOKE_SCRATCH[@]+"${SMOKE_SCRATCH[@]}"} \
    --set depth_conf_loss_weight=0 --set ddim_spacing=leading \
    --steps "$V2A_STEPS" --batch "$BATCH" --loss-steps 16 --diffusion-repeats 4 --lr 1e-3 --warmup 30 \
    --threads "$THREADS" --save-every "$V2A_SAVE" --seed 0

stage "v2, steps $V2A_STOP-$V2B_STEPS: loss at every step, the schedule re-planned to $V2B_STEPS steps"
train --data "$PP" --out "$V2" --steps "$V2B_STEPS" --batch "$BATCH" --loss-steps 0 --diffusion-repeats 4 --lr 1e-3 \
    --warmup 30 --threads "$THREADS" --save-every "$V2B_SAVE" --seed 0 --resume

stage "v3, steps 0-$V3A_STEPS: warm start from v2 into the keypoint stem and the subgoal loss"
# keypoints, kp_to_queries, kp_to_cond and subgoal_head start fresh. The keypoint stem trains at
# --keypoint-lr-mult times the LR; the checkpoint README does not record the multiplier of that run, today's
# default (10) is assumed.
train --data "$PP" --out "$V3" --init-from "$V2" --set keypoints=8 --set subgoal_loss_weight=0.3 \
    --steps "$V3A_STEPS" --batch "$BATCH" --diffusion-repeats 4 --lr 5e-4 --warmup 10 --threads "$THREADS" \
    --save-every "$V3A_SAVE" --seed 1

stage "v3, steps $V3A_STEPS-$V3B_STEPS: resumed, the schedule re-planned to $V3B_STEPS steps"
train --data "$PP" --out "$V3" --init-from "$V2" --set keypoints=8 --set subgoal_loss_weight=0.3 \
    --steps "$V3B_STEPS" --batch "$BATCH" --diffusion-repeats 4 --lr 5e-4 --warmup 10 --threads "$THREADS" \
    --save-every "$V3B_SAVE" --seed 1 --resume

stage "v4 phase 1: warm start from v3 into the subgoal-conditioned denoiser, goal MLP at 1x the LR"
# denoiser.goal starts fresh with a zero output layer. The recorded run predates --goal-lr-mult, i.e. ran the
# goal MLP at 1x (--goal-lr-mult 1 today). It planned 240 steps and was stopped at its step-80 save, which was
# copied aside as the parent of phase 2.
train_until_save "$V4A_STOP" "$V4A" --data "$PP" --out "$V4A" --init-from "$V3" --set subgoal_cond=true \
    --goal-lr-mult 1 --steps "$V4A_STEPS" --batch "$BATCH" --diffusion-repeats 4 --lr 5e-4 --warmup 10 \
    --threads "$THREADS" --save-every "$V4A_SAVE" --seed 2
cp -r "$V4A" "$V4A_SNAP"

stage "v4 phase 2: the goal MLP at 10x the LR"
train --data "$PP" --out "$V4" --init-from "$V4A_SNAP" --goal-lr-mult 10 --steps "$V4B_STEPS" --batch "$BATCH" \
    --diffusion-repeats 4 --lr 5e-4 --warmup 10 --threads "$THREADS" --save-every "$V4B_SAVE" --seed 3

stage "DART demonstrations: $EPISODES pick-place episodes with drifted approach, clean expert labels"
"$ATLASVLA" collect --task pick-place --episodes "$EPISODES" --out "$DART" --image-size 128 --seed 300000 \
    --perturb 0.012 --workers "$WORKERS"

stage "v6: the second stage (train-expert) from v4 on both datasets, encoder frozen, $V6_STEPS steps"
# --batch 256 and --lr 3e-4 are the defaults the recorded run used (meta.json); they are spelled out here.
"$ATLASVLA" train-expert --init-from "$V4" --data "$PP" --data "$DART" --out "$V7" --steps "$V6_STEPS" \
    --batch 256 --lr 3e-4 --threads "$THREADS" --save-every "$EXPERT_SAVE" --seed 4 \
    ${SMOKE_EXPERT[@]+"${SMOKE_EXPERT[@]}"}
cp -r "$V7" "$V6_SNAP"

stage "v7: the same run resumed, the schedule re-planned to $V7_STEPS steps"
"$ATLASVLA" train-expert --init-from "$V4" --data "$PP" --data "$DART" --out "$V7" --steps "$V7_STEPS" \
    --batch 256 --lr 3e-4 --threads "$THREADS" --save-every "$EXPERT_SAVE" --seed 4 --resume \
    ${SMOKE_EXPERT[@]+"${SMOKE_EXPERT[@]}"}


stage "export v7: float16 weight storage, no optimizer state -> $V7_EXPORT"
"$ATLASVLA" export "$V7" "$V7_EXPORT"

stage "v7b: the action expert from the v7 export on the first 100 demonstrations, $V7B_STEPS steps at LR 1e-4"
"$ATLASVLA" train-expert --init-from "$V7_EXPORT" --data "$PP" --max-episodes 100 --out "$V7B" \
    --steps "$V7B_STEPS" --lr 1e-4 --warmup 50 --threads "$THREADS" --save-every "$V7B_SAVE" --seed 11 \
    ${SMOKE_EXPERT[@]+"${SMOKE_EXPERT[@]}"}

stage "export v7b: float16 weight storage, no optimizer state, the sampling options it ships with -> $OUT"
"$ATLASVLA" export "$V7B" "$OUT" "${SHIP_SAMPLING[@]}"
