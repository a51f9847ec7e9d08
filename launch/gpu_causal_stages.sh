#!/usr/bin/env bash
# The stages after the bidirectional model, on one GPU machine, resumable over chained calls:
#   causal   configs/small_causal.py from INIT (default the shipped weights/small_flow): block-causal teacher
#            forcing (paper §2.3), then its evaluation (chunk by chunk through the KV cache) and its EMA weights
#            exported to $RESULTS/small_causal_weights (python -m hydra0_jax.train.weights export);
#   wam      configs/small_wam.py from the causal run (paper §2.4, Eq. world_action_objective);
#   inverse  python -m hydra0_jax.eval.inverse on the WAM: a demonstration by DEMO's object flow -> the WAM's
#            joint targets for ROBOT -> executed in MuJoCo, against the scripted expert and a random walk;
#   distill  configs/small_distill.py from the causal run (self-forcing DMD2, 4 steps a chunk).
# A stage whose run already holds a summary.json at its step target is skipped; a training stage stops on the
# call's wall-clock budget (BUDGET_S from the script's start, minus RESERVE_S for its evaluation and export;
# train.stop_at, an absolute time, so the run's start-up is inside the budget) and the next
# call resumes it from its last checkpoint (runs/<stage>/checkpoints), so the chain survives any number of
# calls on one warm machine. The corpus is generated first unless runs/data/small holds EPISODES episodes.
# SOURCE is the causal model the wam and distill stages start from: the causal stage's run, or the shipped
# weights/small_causal to skip that stage (STAGES="wam inverse").
# Exit status 0 with "pending: STAGE" on the last line when the budget ended before the stages did.
# Usage: RESULTS=DIR [STAGES="causal wam inverse distill"] [BUDGET_S=560] [RESERVE_S=180] [EPISODES=1000]
#        [INIT=weights/small_flow] [SOURCE=runs/small_causal] [CAUSAL_STEPS=1500] [WAM_STEPS=1000] [DISTILL_STEPS=1000]
#        [INVERSE_TASKS=push,pick_place] [INVERSE_EPISODES=20] [DEMO=handheld] [ROBOT=arm7]
#        [EVAL_WINDOWS=64] [EVAL_NUM_STEPS=1] [WORKERS=nproc-1]
#        bash launch/gpu_causal_stages.sh [--config.key=value ...]   (overrides apply to every training stage)
set -euo pipefail
: "${RESULTS:?set RESULTS to the folder for the summaries, metrics and logs}"
STAGES=${STAGES-"causal wam inverse distill"}  # set but empty: only the corpus
BUDGET_S=${BUDGET_S:-560}
RESERVE_S=${RESERVE_S:-180}
EPISODES=${EPISODES:-1000}
INIT=${INIT:-weights/small_flow}
SOURCE=${SOURCE:-runs/small_causal}
CAUSAL_STEPS=${CAUSAL_STEPS:-1500}
WAM_STEPS=${WAM_STEPS:-1000}
DISTILL_STEPS=${DISTILL_STEPS:-1000}
INVERSE_TASKS=${INVERSE_TASKS:-push,pick_place}
INVERSE_EPISODES=${INVERSE_EPISODES:-20}
DEMO=${DEMO:-handheld}
ROBOT=${ROBOT:-arm7}
EVAL_WINDOWS=${EVAL_WINDOWS:-64}
EVAL_NUM_STEPS=${EVAL_NUM_STEPS:-1}
WORKERS=${WORKERS:-$(( $(nproc) > 2 ? $(nproc) - 1 : 1 ))}
mkdir -p "$RESULTS"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/runs/jax-cache}
start=$(date +%s)
left() { echo $(( BUDGET_S - ($(date +%s) - start) )); }

have=$(ls runs/data/small/episodes 2>/dev/null | wc -l || true)
if [ "$have" -lt "$EPISODES" ]; then
  JAX_PLATFORMS=cpu python3 -m hydra0_jax.data.synth --out runs/data/small --preset small --episodes "$EPISODES" \
    --workers "$WORKERS" --no-wrist > "$RESULTS/generate.log" 2>&1 || { tail -n 30 "$RESULTS/generate.log"; exit 1; }
  echo "generation: $(( $(date +%s) - start )) s"
fi

# done RUN STEPS: the run's summary.json reports at least STEPS steps.
done_() {
  [ -f "runs/$1/summary.json" ] && python3 -c "import json,sys; sys.exit(json.load(open('runs/$1/summary.json'))['steps'] < $2)"
}

# train STAGE CONFIG STEPS [overrides]: trains until STEPS or the budget; returns 1 when not finished.
train() {
  local stage=$1 config=$2 steps=$3; shift 3
  if done_ "$stage" "$steps"; then return 0; fi
  local budget=$(( $(left) - RESERVE_S ))
  if [ "$budget" -lt 60 ]; then return 1; fi
  rm -f "runs/$stage/summary.json"
  # train.stop_at: an absolute end, so the start-up before the loop (window index, restore, compile) counts too.
  python3 -m hydra0_jax.train --config "configs/$config.py" --config.workdir="runs/$stage" \
    --config.data.generate_episodes="$EPISODES" --config.train.steps="$steps" --config.optim.total_steps="$steps" \
    --config.train.stop_at="$(( $(date +%s) + budget ))" --config.train.progress=False \
    --config.eval.num_windows="$EVAL_WINDOWS" --config.eval.num_steps="$EVAL_NUM_STEPS" --config.eval.train_windows=0 \
    "$@" >> "$RESULTS/$stage.log" 2>&1 || { tail -n 30 "$RESULTS/$stage.log"; exit 1; }
  for f in summary.json metrics.jsonl; do [ -f "runs/$stage/$f" ] && cp "runs/$stage/$f" "$RESULTS/$stage.$f"; done
  if ls "runs/$stage"/samples/*.mp4 > /dev/null 2>&1; then cp "$(ls "runs/$stage"/samples/*.mp4 | tail -n 1)" "$RESULTS/$stage.mp4"; fi
  tail -n 3 "$RESULTS/$stage.log"
  done_ "$stage" "$steps"
}

for stage in $STAGES; do
  case $stage in
    causal)
      train small_causal small_causal "$CAUSAL_STEPS" --config.init_from="$INIT" "$@" || { echo "pending: causal"; exit 0; }
      if [ ! -f "$RESULTS/small_causal_weights/index.json" ]; then
        python3 -m hydra0_jax.train.weights export --run runs/small_causal --out "$RESULTS/small_causal_weights" \
          --overwrite > "$RESULTS/export.log" 2>&1 || { tail -n 20 "$RESULTS/export.log"; exit 1; }
      fi ;;
    wam)
      train small_wam small_wam "$WAM_STEPS" --config.init_from="$SOURCE" "$@" || { echo "pending: wam"; exit 0; } ;;
    inverse)
      if [ ! -f "$RESULTS/inverse/inverse.json" ]; then
        if [ "$(left)" -lt 60 ]; then echo "pending: inverse"; exit 0; fi
        # Resumable per episode (episodes/<id>.json): a call cut short is continued by the next one.
        timeout "$(left)" python3 -m hydra0_jax.eval.inverse --checkpoint runs/small_wam --tasks "$INVERSE_TASKS" \
          --episodes "$INVERSE_EPISODES" --demo-embodiment "$DEMO" --robot "$ROBOT" --workers "$WORKERS" \
          --batch 8 --out "$RESULTS/inverse" --no-progress > "$RESULTS/inverse.log" 2>&1 \
          || { tail -n 20 "$RESULTS/inverse.log"; echo "pending: inverse"; exit 0; }
        tail -n 12 "$RESULTS/inverse.log"
      fi ;;
    distill)
      train small_distill small_distill "$DISTILL_STEPS" --config.init_from="$SOURCE" "$@" \
        || { echo "pending: distill"; exit 0; } ;;
    *) echo "unknown stage $stage (causal, wam, inverse, distill)" >&2; exit 2 ;;
  esac
done
echo "all stages done: $STAGES ($(( $(date +%s) - start )) s)"
