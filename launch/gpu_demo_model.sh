#!/usr/bin/env bash
# The demo-scale model on the GPU machine: EPISODES tiny episodes, configs/demo.py for MINUTES, exported.
set -euo pipefail
OUTDIR=${OUTDIR:?}; EPISODES=${EPISODES:-1024}; MINUTES=${MINUTES:-2}; WORKERS=${WORKERS:-$(( $(nproc) - 1 ))}
mkdir -p "$OUTDIR"; export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
start=$(date +%s)
JAX_PLATFORMS=cpu python3 -m hydra0_jax.data.synth --out runs/data/tiny_gpu --preset tiny --episodes "$EPISODES" \
  --workers "$WORKERS" > "$OUTDIR/generate.log" 2>&1 || { tail -n 20 "$OUTDIR/generate.log"; exit 1; }
tail -n 1 "$OUTDIR/generate.log"; echo "generation: $(( $(date +%s) - start )) s"
python3 -m hydra0_jax.train --config configs/demo.py --config.workdir=runs/demo_gpu \
  --config.data.roots="('runs/data/tiny_gpu',)" --config.data.generate_episodes="$EPISODES" \
  --config.data.batch_size=32 --config.data.num_threads=8 --config.data.cache_gb=4 --config.optim.ema_decay=0.999 --config.train.steps=100000 \
  --config.train.max_minutes="$MINUTES" --config.train.log_every=100 --config.train.checkpoint_every=2000 \
  --config.eval.num_windows=16 --config.eval.train_windows=16 --config.train.progress=False "$@" \
  > "$OUTDIR/train.log" 2>&1 || { tail -n 30 "$OUTDIR/train.log"; exit 1; }
cp runs/demo_gpu/summary.json runs/demo_gpu/metrics.jsonl "$OUTDIR/"
python3 -m hydra0_jax.train.weights export --run runs/demo_gpu --out "$OUTDIR/w_demo" > "$OUTDIR/export.log" 2>&1 || tail -n 5 "$OUTDIR/export.log"
python3 - "$OUTDIR/summary.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print("steps", s["steps"], {k: round(v, 3) for k, v in s["eval"].items() if isinstance(v, float) and ("psnr" in k or "ssim" in k)})
PY
echo "total: $(( $(date +%s) - start )) s"
