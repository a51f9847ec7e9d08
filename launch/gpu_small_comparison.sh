#!/usr/bin/env bash
# The first measured result on one GPU machine, in one call:
#   1. generate the built-in `small` corpus (python -m hydra0_jax.data.synth, all CPU cores);
#   2. train configs/small_flow.py and configs/small_native.py *concurrently* on the one GPU (each gets
#      half the memory and half the CPU threads), with the same step budget and wall-clock limit, so the
#      comparison of action flow against the native-action baseline has equal compute;
#   3. each run ends with its held-out evaluation (PSNR, SSIM, gripper / object EPE vs the tracker floor);
#   4. the paired comparison of the two over the same windows (python -m hydra0_jax.eval.compare).
# Results (summaries, metrics, sample videos, logs) are copied into $RESULTS.
# Usage: RESULTS=DIR [EPISODES=240] [STEPS=3000] [MINUTES=4] [WORKERS=...] bash launch/gpu_small_comparison.sh
set -euo pipefail
: "${RESULTS:?set RESULTS to the folder for the summaries, metrics and videos}"
EPISODES=${EPISODES:-240}
STEPS=${STEPS:-3000}
MINUTES=${MINUTES:-4}
WORKERS=${WORKERS:-$(( $(nproc) > 2 ? $(nproc) - 1 : 1 ))}
THREADS=${THREADS:-$(( $(nproc) / 2 > 1 ? $(nproc) / 2 : 1 ))}
mkdir -p "$RESULTS"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1

start=$(date +%s)
# The generator's workers run MuJoCo and JAX on the CPU: on the GPU each would preallocate 75% of it.
JAX_PLATFORMS=cpu python3 -m hydra0_jax.data.synth --out runs/data/small --preset small --episodes "$EPISODES" \
  --workers "$WORKERS" > "$RESULTS/generate.log" 2>&1 || { tail -n 30 "$RESULTS/generate.log"; exit 1; }
tail -n 1 "$RESULTS/generate.log"
echo "generation: $(( $(date +%s) - start )) s" | tee -a "$RESULTS/generate.log"

pids=()
for name in small_flow small_native; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 python3 -m hydra0_jax.train --config "configs/$name.py" \
    --config.data.generate_episodes="$EPISODES" --config.train.steps="$STEPS" \
    --config.train.max_minutes="$MINUTES" --config.data.num_threads="$THREADS" --config.train.progress=False \
    "$@" > "$RESULTS/$name.log" 2>&1 &
  pids+=($!)
  # The first run builds the window index; the second waits for it (ensure_corpus is not concurrent-safe).
  while [ "$name" = small_flow ] && [ ! -f runs/data/small/windows.meta.json ] && kill -0 "${pids[0]}" 2>/dev/null; do
    sleep 1
  done
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=$?; done
for name in small_flow small_native; do
  for f in summary.json metrics.jsonl; do
    [ -f "runs/$name/$f" ] && cp "runs/$name/$f" "$RESULTS/$name.$f"
  done
  for v in runs/"$name"/samples/*.mp4; do
    [ -f "$v" ] && cp "$v" "$RESULTS/$name.$(basename "$v")"
  done
done
# The paired difference over the shared held-out windows (mean, 95% interval, wins).
python3 -m hydra0_jax.eval.compare runs/small_flow runs/small_native | tee "$RESULTS/compare.jsonl" || true
echo "total: $(( $(date +%s) - start )) s, status $status" | tee -a "$RESULTS/generate.log"
exit "$status"
