"""Prior-only diagnosis: the decoded pixel-warp prior (what a fresh small_flow model outputs) with and without
erase, on the CPU corpus: PSNR / SSIM vs ground truth and the tracker's gripper EPE, per split."""
import sys, json, numpy as np, jax, jax.numpy as jnp
from hydra0_jax.train import config as config_lib, evaluate, loop
from hydra0_jax.data import pipeline
from hydra0_jax.flow import warp
from hydra0_jax.eval import tracking
from PIL import Image

c = config_lib.from_file("configs/small_flow.py").unlock()
c.data.roots = ("runs/data/small_cpu",)
c.data.generate_preset = ""
split = sys.argv[1]; limit = int(sys.argv[2]); variants = sys.argv[3].split(",")
job = loop.build_job(c)
pcfg = evaluate.eval_pipeline_config(c, job)
entries = evaluate.eval_windows(c, split, limit)
samples, flows = evaluate.load_windows(entries, pcfg, with_flows=True)
codec = job.codec
res = {v: [] for v in variants}
for i, (s, fl) in enumerate(zip(samples, flows)):
  batch = pipeline.collate([s], pcfg)
  video = np.asarray(batch["video"], np.uint8)  # [1, T, H, W, 3]
  x = jnp.asarray(video, jnp.float32) / 127.5 - 1.0
  z = codec.encode(x)
  for v in variants:
    prior = warp.pixel_warp_prior(codec, z[:, 0], jnp.asarray(batch["latent_tracks"]), jnp.asarray(batch["latent_visible"]),
                                  beta=220.0, top_k=2, erase=(v == "erase"))
    if v == "still":
      prior = jnp.zeros_like(prior)
    # As rollout.decode: the decoded change added to the observed first frame (frame 0 is the observed one).
    dec = codec.decode(z[:, :1] + prior) - codec.decode(z[:, :1]) + x[:, :1]
    gen = np.asarray(jnp.clip((dec + 1.0) * 127.5, 0, 255).round(), np.uint8)
    sc = evaluate.window_scores(gen, video, None)
    epe = tracking.window_epe(gen[0], video[0], fl["tracks"], fl["visible"], fl["category"], end_effector=fl["end_effector"])
    res[v].append(dict(psnr=float(sc["psnr"][0]), ssim=float(sc["ssim"][0]), epe_gripper=epe["epe_gripper"],
                       floor=epe["floor_epe_gripper"], static=epe["static_epe_gripper"], id=entries[i].id))
    if i < 3:
      Image.fromarray(np.concatenate([gen[0, t] for t in (0, 40, 80)], 1)).save(f"/tmp/erase/{split}{i}_{v}.png")
  if i < 3:
    Image.fromarray(np.concatenate([video[0, t] for t in (0, 40, 80)], 1)).save(f"/tmp/erase/{split}{i}_gt.png")
for v in variants:
  r = res[v]
  g = [x["epe_gripper"] for x in r if x["epe_gripper"] is not None]
  print(json.dumps(dict(split=split, variant=v, windows=len(r), psnr=np.mean([x["psnr"] for x in r]),
                        ssim=np.mean([x["ssim"] for x in r]), epe_gripper=np.mean(g) if g else None,
                        floor=np.mean([x["floor"] for x in r if x["floor"] is not None]),
                        static=np.mean([x["static"] for x in r if x["static"] is not None]))))
json.dump(res, open(f"/tmp/erase/{split}_res.json", "w"))
