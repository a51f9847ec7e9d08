#!/usr/bin/env bash
# The world-model comparison on one GPU machine: action flow against the native-action baseline, from nothing.
#   1. generate the built-in `small` corpus (python -m hydra0_jax.data.synth, all CPU cores; skipped when
#      runs/data/small already holds EPISODES episodes, e.g. on the second call of a chained session); without
#      the wrist camera as the small configs (data.generate_wrist), unless SYNTH_ARGS says otherwise;
#   2. train every RUNS entry (CONFIG:SEED) one after another, each alone on the card with all CPU threads,
#      the same step budget and wall-clock limit (equal compute per run); CONCURRENT=1 trains them side by side
#      instead, each with an equal share of the GPU's memory and the threads. Alone is much faster: on one H200
#      small_flow ran 11.6-11.9 steps/s alone and 1.5 steps/s each as a concurrent pair (docs/perf.md,
#      2026-12-25). A run whose workdir holds a checkpoint resumes from it (chained calls on one warm machine);
#   3. each run ends with its held-out evaluation (val + held-out embodiment: PSNR, SSIM, gripper / robot /
#      object EPE with their references);
#   4. the paired comparison of each flow run against the native run of the same seed (eval.compare).
#   5. with EVAL_STEPS (e.g. "1,30"), each run's evaluation again at those sampler steps, with EPE
#      (python -m hydra0_jax.train.evaluate; $RESULTS/<run>.eval.json): one step is the network's mean
#      estimate of the change, which scores higher PSNR than a multi-step sample (docs/results.md).
# Summaries, metrics, per-window scores, sample videos and logs go to $RESULTS.
# Usage: RESULTS=DIR [EPISODES=1000] [STEPS=100000] [MINUTES=6] [RUNS="small_flow:0 small_native:0"] [CONCURRENT=1]
#        [SYNTH_ARGS=--no-wrist] [EVAL_STEPS=1,30] [EVAL_FLOW_MODES=none] [EVAL_WINDOWS=64 [EVAL_NUM_STEPS=1] [EVAL_BATCH=16]]
#        bash launch/gpu_world_model.sh [--config.key=value ...]   (overrides apply to every run)
set -euo pipefail
: "${RESULTS:?set RESULTS to the folder for the summaries, metrics and videos}"
EPISODES=${EPISODES:-1000}
STEPS=${STEPS:-100000}
MINUTES=${MINUTES:-6}
RUNS=${RUNS:-"small_flow:0 small_native:0"}
read -r -a runs <<< "$RUNS"
n=${#runs[@]}
WORKERS=${WORKERS:-$(( $(nproc) > 2 ? $(nproc) - 1 : 1 ))}
CONCURRENT=${CONCURRENT:-0}
share=$([ "$CONCURRENT" = 1 ] && echo "$n" || echo 1)
THREADS=${THREADS:-$(( $(nproc) / share > 1 ? $(nproc) / share : 1 ))}
FRACTION=${FRACTION:-$(python3 -c "print(round(0.9 / $share, 3))")}
mkdir -p "$RESULTS"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
# Compiled executables persist between chained calls on one warm machine: a resumed run loads its step and
# sampler instead of compiling them again.
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/runs/jax-cache}

start=$(date +%s)
have=$(ls runs/data/small/episodes 2>/dev/null | wc -l || true)
if [ "$have" -lt "$EPISODES" ]; then
  # The generator's workers run MuJoCo and JAX on the CPU: on the GPU each would preallocate 75% of it.
  JAX_PLATFORMS=cpu python3 -m hydra0_jax.data.synth --out runs/data/small --preset small --episodes "$EPISODES" \
    --workers "$WORKERS" ${SYNTH_ARGS---no-wrist} > "$RESULTS/generate.log" 2>&1 || { tail -n 30 "$RESULTS/generate.log"; exit 1; }
  tail -n 1 "$RESULTS/generate.log"
fi
echo "generation: $(( $(date +%s) - start )) s" | tee -a "$RESULTS/generate.log"

pids=()
status=0
for entry in "${runs[@]}"; do
  config=${entry%%:*}; seed=${entry##*:}; name="${config}_s${seed}"
  XLA_PYTHON_CLIENT_MEM_FRACTION=$FRACTION python3 -m hydra0_jax.train --config "configs/$config.py" \
    --config.workdir="runs/$name" --config.seed="$seed" \
    --config.data.generate_episodes="$EPISODES" --config.train.steps="$STEPS" \
    --config.train.max_minutes="$MINUTES" --config.data.num_threads="$THREADS" --config.train.progress=False \
    "$@" > "$RESULTS/$name.log" 2>&1 &
  pids+=($!)
  if [ "$CONCURRENT" = 1 ]; then
    # The first run builds the window index; the others wait for it (ensure_corpus is not concurrent-safe).
    while [ ! -f runs/data/small/windows.meta.json ] && kill -0 "${pids[0]}" 2>/dev/null; do sleep 1; done
  else
    wait "${pids[-1]}" || status=$?
  fi
done
if [ "$CONCURRENT" = 1 ]; then
  for pid in "${pids[@]}"; do wait "$pid" || status=$?; done
fi
for entry in "${runs[@]}"; do
  name="${entry%%:*}_s${entry##*:}"
  for f in summary.json metrics.jsonl; do
    [ -f "runs/$name/$f" ] && cp "runs/$name/$f" "$RESULTS/$name.$f"
  done
  ls runs/"$name"/samples/*.mp4 >/dev/null 2>&1 && cp "$(ls runs/"$name"/samples/*.mp4 | tail -n 1)" "$RESULTS/$name.mp4"
done
if [ -n "${EVAL_STEPS:-}" ]; then
  for entry in "${runs[@]}"; do
    name="${entry%%:*}_s${entry##*:}"
    python3 -m hydra0_jax.train.evaluate "runs/$name" --num-steps "$EVAL_STEPS" --epe \
      --json "$RESULTS/$name.eval.json" > "$RESULTS/$name.eval.log" 2>&1 || status=$?
  done
fi
# 5b. with EVAL_FLOW_MODES (e.g. "none"), each action-flow run evaluated again under those flow modes (16 windows a
#     split unless EVAL_WINDOWS, one sampler step; $RESULTS/<run>.flow_<mode>.json): a model that scores as well
#     without the flow ("none") has not learnt to use it (docs/results.md, 2026-12-22).
if [ -n "${EVAL_FLOW_MODES:-}" ]; then
  for entry in "${runs[@]}"; do
    name="${entry%%:*}_s${entry##*:}"
    [ "${entry%%:*}" = small_native ] && continue
    for mode in ${EVAL_FLOW_MODES//,/ }; do
      python3 -m hydra0_jax.train.evaluate "runs/$name" --num-steps 1 --windows "${EVAL_WINDOWS:-16}" --epe \
        --flow-mode "$mode" --json "$RESULTS/$name.flow_$mode.json" > "$RESULTS/$name.flow_$mode.log" 2>&1 || status=$?
    done
  done
fi
# 6. with EVAL_WINDOWS (e.g. 64), every run through the evaluation entry point (python -m hydra0_jax.eval: the
#    paper-style table, per-window lines, the page with curves and panels) into $RESULTS/eval, at the sampler
#    steps of EVAL_NUM_STEPS (default the runs' own); resumable, so a later call with more windows extends it.
if [ -n "${EVAL_WINDOWS:-}" ]; then
  checkpoints=()
  for entry in "${runs[@]}"; do checkpoints+=(--checkpoint "runs/${entry%%:*}_s${entry##*:}"); done
  python3 -m hydra0_jax.eval "${checkpoints[@]}" --windows "$EVAL_WINDOWS" --batch "${EVAL_BATCH:-16}" \
    ${EVAL_NUM_STEPS:+--num-steps "$EVAL_NUM_STEPS"} --out "$RESULTS/eval" --quiet \
    > "$RESULTS/eval.log" 2>&1 || status=$?
  tail -n 2 "$RESULTS/eval.log"
fi
# The paired differences over the shared held-out windows (mean, 95% interval, wins), flow vs native per seed.
for entry in "${runs[@]}"; do
  seed=${entry##*:}
  config=${entry%%:*}
  if [ "$config" != small_native ] && [ -d "runs/small_native_s$seed" ]; then
    python3 -m hydra0_jax.eval.compare "runs/${config}_s$seed" "runs/small_native_s$seed" \
      > "$RESULTS/compare_${config}_s$seed.jsonl" 2>&1 || true
  fi
done
echo "total: $(( $(date +%s) - start )) s, status $status" | tee -a "$RESULTS/generate.log"
exit "$status"
