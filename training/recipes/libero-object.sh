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
# then per variant ~3.9 h of training and at most ~1.7 h per 500-episode evaluation (less when episodes succeed
# early): ~12 h for both variants.
#
#   training/recipes/libero-object.sh [WORK_DIR [STAGE [--minutes M]]]      WORK_DIR default: ./libero-object-run
#
# STAGE (training/stages.py): all (default: every stage not done, in order), status, collect, train-V, expert-V,
# eval-V (V: full, noworld). Each stage resumes, ends at a save point or task boundary within --minutes, and leaves
# its outputs in the repository (weights of each training stage in float16, the results JSON, stages.json) for a
# commit, so the run goes on in the next session, on another machine: a stage that trains re-collects the
# demonstrations first (seeded; their actions' sha256 is checked against the record). Run it in the background
# (nohup ... &). Needs the main venv (`make setup`) and the LIBERO venv (`make libero-venv`).
#
# Environment:
#   SCRATCH_STEPS  optimizer steps of `atlasvla train` from scratch, per variant (default 600: 480 episode passes a task)
#   EXPERT_STEPS   optimizer steps of `atlasvla train-expert` after it, per variant (default 4000)
#   WORKERS    simulator processes for collection and evaluation (default 1)
#   NPROC      torchrun processes of `atlasvla train` (default 2; must divide 8, each draws 8 / NPROC episodes)
#   THREADS    torch threads per training process (default 1; the evaluation servers run one thread per worker)
#   SAMPLING   the inference options both models are exported and evaluated with (default "--cfg-scale 1
#              --noise-scale 0.5": what the bundled pick-place checkpoint ships with, chosen there before any
#              LIBERO evaluation; "--cfg-scale 1.5 --noise-scale 1" is the paper's)
#   TASKS, PER_TASK, INIT_STATES, VARIANTS   a part of the run (defaults 0-9, 50, 0-49, "full noworld": the
#              issue's experiment; anything less is not the official protocol: the results JSON lists what ran)
#   OUTPUTS    where the committed outputs go (default: this repository); RECORD the record (default
#              OUTPUTS/training/recipes/libero-object-stages/stages.json)
#   SMOKE=1    every stage with tiny counts (1 task, 1 demonstration, 2 steps, 1 short episode): checks the
#              pipeline in a few minutes, results mean nothing (give it OUTPUTS elsewhere)
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
work="$(realpath -m "${1:-libero-object-run}")"
stage="${2:-all}"
shift $(($# > 2 ? 2 : $#))
exec "${VENV:-$root/.venv}/bin/python" -m atlasvla.training.stages "$stage" --work "$work" "$@"
