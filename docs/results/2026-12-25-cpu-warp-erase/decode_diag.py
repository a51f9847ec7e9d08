"""Decode conventions on the ground-truth latents and on the erase prior: codec frames, observed first frame +
decoded change (rollout.decode today), and the first frame's detail kept only where the latents did not change."""
import sys, json, numpy as np, jax, jax.numpy as jnp
from hydra0_jax.train import config as config_lib, evaluate, loop
from hydra0_jax.data import pipeline
from hydra0_jax.flow import warp
from hydra0_jax.eval import tracking

c = config_lib.from_file("configs/small_flow.py").unlock()
c.data.roots = ("runs/data/small_cpu",); c.data.generate_preset = ""
split = sys.argv[1]; limit = int(sys.argv[2]); taus = [float(t) for t in sys.argv[3].split(",")]
job = loop.build_job(c)
pcfg = evaluate.eval_pipeline_config(c, job)
entries = evaluate.eval_windows(c, split, limit)
samples, flows = evaluate.load_windows(entries, pcfg, with_flows=True)
codec = job.codec
res = {}
def score(name, dec, video, fl):
  gen = np.asarray(jnp.clip((dec + 1.0) * 127.5, 0, 255).round(), np.uint8)
  sc = evaluate.window_scores(gen, video, None)
  epe = tracking.window_epe(gen[0], video[0], fl["tracks"], fl["visible"], fl["category"], end_effector=fl["end_effector"])
  res.setdefault(name, []).append(dict(psnr=float(sc["psnr"][0]), ssim=float(sc["ssim"][0]), epe_gripper=epe["epe_gripper"]))
def expand(m, video_shape):  # latent-frame mask [1, K, h, w] -> video [1, T, H, W, 1]
  _, t, hh, ww, _ = video_shape
  m = jnp.concatenate([m[:, :1], jnp.repeat(m[:, 1:], codec.temporal_stride, axis=1)], axis=1)
  return jax.image.resize(m, (1, t, hh, ww), "linear")[..., None]
for i, (s, fl) in enumerate(zip(samples, flows)):
  batch = pipeline.collate([s], pcfg)
  video = np.asarray(batch["video"], np.uint8)
  x = jnp.asarray(video, jnp.float32) / 127.5 - 1.0
  z = codec.encode(x)
  prior = warp.pixel_warp_prior(codec, z[:, 0], jnp.asarray(batch["latent_tracks"]), jnp.asarray(batch["latent_visible"]), erase=True)
  detail = x[:, :1] - codec.decode(z[:, :1])  # what the codec loses of the observed first frame
  for src, zz in (("gt", z), ("prior", z[:, :1] + prior)):
    base = codec.decode(zz)
    score(f"{src}_codec", base, video, fl)
    score(f"{src}_raw", base + detail, video, fl)
    change = jnp.sqrt(jnp.mean((zz - zz[:, :1]) ** 2, axis=-1))  # [1, K, h, w] RMS latent change per cell
    for tau in taus:
      score(f"{src}_masked{tau}", base + (1.0 - expand(jnp.clip(change / tau, 0.0, 1.0), x.shape)) * detail, video, fl)
for k, r in res.items():
  g = [x["epe_gripper"] for x in r if x["epe_gripper"] is not None]
  print(json.dumps(dict(split=split, variant=k, windows=len(r), psnr=round(np.mean([x["psnr"] for x in r]), 3),
                        ssim=round(np.mean([x["ssim"] for x in r]), 4), epe_gripper=round(np.mean(g), 3))))
json.dump(res, open(f"/tmp/erase/decode_{split}.json", "w"))
