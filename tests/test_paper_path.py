"""The paper-scale path end to end at tiny shapes: README.md's "Pretrained Wan weights"
commands, exactly as written there, run as subprocesses on tiny random checkpoints in the released layouts, then
the README's generate line on the trained run.

Sources (in a work folder that stands for the user's, so the README's relative paths resolve as written):
  Wan2.2-TI2V-5B/             official Wan layout: config.json (WanModel), two safetensors shards + index, a
                              junk `Wan2.2_VAE.pth` (never opened), of a tiny diffusers WanTransformer3DModel
                              (48 -> 48 channels, dim 32, one layer, text width 32);
  Wan2.2-I2V-A14B-Diffusers/  a diffusers pipeline with two experts (transformer/, transformer_2/, boundary_ratio);
  Wan2.2-TI2V-5B-Diffusers/   a diffusers pipeline: vae/ (a tiny AutoencoderKLWan of the Wan2.2 family: z 48,
                              spatial stride 16), text_encoder/ (a tiny transformers UMT5EncoderModel, d_model 32),
                              tokenizer/tokenizer.json (a word-level tokenizer over the corpus' words),
                              model_index.json;
  data/corpus                 the session's tiny corpus (conftest `tiny_corpus`).
The README's `--model ti2v-5b` / `i2v-a14b` / `vae2.2` check the released sizes, which a tiny checkpoint cannot
have: they become `--model auto` (the architecture the source describes). The trainer gets the tiny sizes it
cannot take from the paper config (backbone, window, batch, steps, evaluation) through `--config.*` overrides
appended to the README's line; generate gets `--num-steps`.

Checked against the sources themselves: converted tensors against the safetensors (numpy), the stored text
embeddings against transformers' UMT5EncoderModel on the same tokens, the trained run's frozen base against the
converted backbone and its LoRA against its zero initialisation, and the written video's frames and size.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time

import numpy as np
import pytest

sys.path[:0] = [os.path.join(os.path.dirname(__file__), d) for d in ("convert", "models")]
import tiny_run  # noqa: E402

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
transformers = pytest.importorskip("transformers")
pytest.importorskip("tokenizers")
safetensors_numpy = pytest.importorskip("safetensors.numpy")

import convert_helpers as helpers  # noqa: E402
from test_umt5 import TINY as TINY_UMT5  # noqa: E402
from test_umt5 import tiny_model as tiny_umt5  # noqa: E402
from test_vae import tiny_diffusers_vae  # noqa: E402

from hydra0_jax.data import layout, video_io  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TEXT_DIM = TINY_UMT5["d_model"]
STEPS, GENERATE_STEPS = 2, 2
RESOLUTION = 64  # the tiny corpus' frames: 4 x 4 latents through the stride-16 VAE, 2 x 2 DiT tokens
# The README's `--model` names check the released architectures; a tiny source passes only "auto".
TINY_MODEL = {"ti2v-5b": "auto", "i2v-a14b": "auto", "vae2.2": "auto"}
# What configs/wan22_ti2v_5b.py sets at paper scale and a tiny run must shrink (all else, LoRA rank 64, bf16,
# side_concat, the Wan2.2 VAE codec, stored umT5 text, is the paper config's).
TRAIN_OVERRIDES = {
    "model.backbone": "custom", "model.dim": 32, "model.ffn_dim": 64, "model.num_heads": 2, "model.num_layers": 1,
    "model.text_dim": TEXT_DIM, "data.window": 17, "data.resolution": (RESOLUTION, RESOLUTION), "data.batch_size": 2,
    "data.num_threads": 1, "train.steps": STEPS, "train.progress": False, "eval.num_windows": 0,
    "train.compiler_options": tiny_run.FAST_COMPILE,
}


def readme_commands() -> list[list[str]]:
  """The argv of every command of README.md's "Pretrained Wan weights" section, in order (continuation lines
  joined, comments dropped)."""
  with open(os.path.join(ROOT, "README.md")) as handle:
    section = handle.read().split("## Pretrained Wan weights", 1)[1].split("\n## ", 1)[0]
  block = section.split("```bash", 1)[1].split("```", 1)[0].replace("\\\n", " ")
  return [shlex.split(line, comments=True) for line in block.splitlines() if line.strip()]


def _tokenizer(path, captions):
  from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors  # noqa: PLC0415

  words = sorted({w for c in captions for w in c.lower().split()})
  assert len(words) + 3 <= TINY_UMT5["vocab_size"], words
  vocab = {"<pad>": 0, "</s>": 1, "<unk>": 2, **{w: i + 3 for i, w in enumerate(words)}}
  tokenizer = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
  tokenizer.normalizer = normalizers.Lowercase()
  tokenizer.pre_tokenizer = pre_tokenizers.Whitespace()
  tokenizer.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
  os.makedirs(os.path.dirname(path), exist_ok=True)
  tokenizer.save(str(path))
  return str(path)


def build_sources(work, corpus) -> dict:
  """The tiny released-layout checkpoints of the module docstring under `work`; returns their torch models."""
  dit = helpers.tiny_model(1, in_channels=48, out_channels=48, heads=2, head_dim=16, ffn=64, layers=1,
                           text_dim=TEXT_DIM)
  helpers.write_official(work / "Wan2.2-TI2V-5B", helpers.state_dict(dit), helpers.official_config(dit))
  a14b = work / "Wan2.2-I2V-A14B-Diffusers"
  experts = {}
  for seed, folder in ((2, "transformer"), (3, "transformer_2")):
    experts[folder] = helpers.tiny_model(seed, in_channels=36, out_channels=16, heads=2, head_dim=8, ffn=32,
                                         layers=1, text_dim=TEXT_DIM)
    experts[folder].save_pretrained(a14b / folder, safe_serialization=True)
  (a14b / "model_index.json").write_text(json.dumps({"_class_name": "WanImageToVideoPipeline", "boundary_ratio": 0.9}))
  pipe = work / "Wan2.2-TI2V-5B-Diffusers"
  vae = tiny_diffusers_vae("wan2.2", seed=4)
  vae.save_pretrained(pipe / "vae", safe_serialization=True)
  encoder = tiny_umt5(seed=5)
  encoder.save_pretrained(pipe / "text_encoder", safe_serialization=True)
  captions = [layout.read_episode_info(corpus, e)["caption"] for e in layout.list_episodes(corpus)]
  tokenizer = _tokenizer(pipe / "tokenizer" / "tokenizer.json", captions)
  (pipe / "model_index.json").write_text(json.dumps({"_class_name": "WanPipeline", "vae": ["diffusers",
                                                     "AutoencoderKLWan"]}))
  return dict(dit=dit, experts=experts, vae=vae, encoder=encoder, tokenizer=tokenizer, captions=captions)


def tiny_argv(argv: list[str]) -> list[str]:
  """A README command made runnable on the tiny sources: `--model NAME` -> auto, the trainer's overrides."""
  argv = list(argv)
  if "--model" in argv:
    i = argv.index("--model") + 1
    argv[i] = TINY_MODEL[argv[i]]
  if argv[:3] == ["python", "-m", "hydra0_jax.train"]:
    argv += [f"--config.{key}={value!r}" if isinstance(value, tuple) else f"--config.{key}={value}"
             for key, value in TRAIN_OVERRIDES.items()]
  if argv[:3] == ["python", "-m", "hydra0_jax.generate"]:
    argv += ["--num-steps", str(GENERATE_STEPS)]
  return [sys.executable, *argv[1:]] if argv[0] == "python" else argv


@pytest.fixture(scope="module")
def paper_path(tmp_path_factory, tiny_corpus):
  """Every README command run in order in one work folder: {"work", "sources", "times", "outputs"}."""
  work = tmp_path_factory.mktemp("paper_path")
  tiny_run.copy_corpus(tiny_corpus, work / "data" / "corpus")
  os.symlink(os.path.join(ROOT, "configs"), work / "configs")
  sources = build_sources(work, work / "data" / "corpus")
  env = tiny_run.subprocess_env(work / "jax_cache")
  env["PYTHONPATH"] = os.pathsep.join([ROOT, *filter(None, [env.get("PYTHONPATH")])])
  times, outputs = [], []
  for argv in readme_commands():
    started = time.time()
    done = subprocess.run(tiny_argv(argv), cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{shlex.join(argv)}:\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
    times.append((shlex.join(argv[:3]), time.time() - started))
    outputs.append(done.stdout)
  return dict(work=work, sources=sources, times=times, outputs=outputs)


def test_readme_lists_the_whole_path():
  """The section's commands: the three conversions, the embeddings, training and generation, in that order."""
  modules = [argv[2] for argv in readme_commands()]
  assert modules == ["hydra0_jax.convert"] * 3 + ["hydra0_jax.convert.text_embeddings", "hydra0_jax.train",
                                                  "hydra0_jax.generate"]


def _converted(path):
  from hydra0_jax.convert import load_pretrained  # noqa: PLC0415

  return helpers.flat(load_pretrained(path)[1])


def _tensors(folder) -> dict[str, np.ndarray]:
  """Every tensor of the safetensors files in `folder` (sharded or not), by name."""
  out = {}
  for name in sorted(os.listdir(folder)):
    if name.endswith(".safetensors"):
      out.update(safetensors_numpy.load_file(os.path.join(folder, name)))
  return out


@pytest.mark.slow
def test_converted_parameters_are_the_source_tensors(paper_path):
  """Spot checks of the three conversions against the safetensors, by the layouts' own names and PyTorch's
  weight conventions (Linear (out, in), Conv3d (out, in, t, h, w)), not the importer's rule table."""
  work = paper_path["work"]
  linear, conv = (lambda w: w.T), (lambda w: w.transpose(2, 3, 4, 1, 0))  # noqa: E731
  official = _tensors(work / "Wan2.2-TI2V-5B")
  got = _converted(work / "ckpt" / "ti2v-5b")
  checks = {"blocks.self_attn.q.kernel": ("blocks.0.self_attn.q.weight", linear),
            "blocks.cross_attn.k.bias": ("blocks.0.cross_attn.k.bias", None),
            "blocks.ffn.fc1.kernel": ("blocks.0.ffn.0.weight", linear),
            "blocks.modulation": ("blocks.0.modulation", lambda w: w[0]),
            "text_embedding.fc1.kernel": ("text_embedding.0.weight", linear),
            "patch_embedding.kernel": ("patch_embedding.weight", lambda w: conv(w).reshape(-1, w.shape[0]))}
  for leaf, (name, fn) in checks.items():
    want = official[name] if fn is None else fn(official[name])
    value = got[leaf][0] if leaf.startswith("blocks.") else got[leaf]
    np.testing.assert_array_equal(value, want, err_msg=leaf)
  for expert, folder in (("high", "transformer"), ("low", "transformer_2")):  # diffusers layout, two experts
    source = _tensors(work / "Wan2.2-I2V-A14B-Diffusers" / folder)
    got = _converted(work / "ckpt" / "a14b" / expert)
    np.testing.assert_array_equal(got["blocks.self_attn.q.kernel"][0], source["blocks.0.attn1.to_q.weight"].T)
    np.testing.assert_array_equal(got["blocks.ffn.fc2.kernel"][0], source["blocks.0.ffn.net.2.weight"].T)
    np.testing.assert_array_equal(got["text_embedding.fc2.kernel"],
                                  source["condition_embedder.text_embedder.linear_2.weight"].T)
  source = _tensors(work / "Wan2.2-TI2V-5B-Diffusers" / "vae")
  got = _converted(work / "ckpt" / "vae22")
  np.testing.assert_array_equal(got["decoder.conv_in.kernel"], conv(source["decoder.conv_in.weight"]))
  np.testing.assert_array_equal(got["decoder.mid_block.attention.to_qkv.kernel"],
                                source["decoder.mid_block.attentions.0.to_qkv.weight"][:, :, 0, 0].T)
  np.testing.assert_array_equal(got["decoder.conv_out.bias"], source["decoder.conv_out.bias"])


@pytest.mark.slow
def test_stored_text_is_the_umt5_context(paper_path):
  """The `.npz` rows are transformers' UMT5EncoderModel on the same tokens (the README's bf16 encoder: to bf16
  precision), zero after each caption's tokens, one per distinct caption of the corpus."""
  work, sources = paper_path["work"], paper_path["sources"]
  with np.load(work / "data" / "corpus" / "umt5.npz") as stored:
    captions, embeddings = [str(c) for c in stored["captions"]], stored["embeddings"]
  assert sorted(captions) == sorted(set(sources["captions"]))
  tokenizer = transformers.PreTrainedTokenizerFast(tokenizer_file=sources["tokenizer"], pad_token="<pad>",
                                                   eos_token="</s>", unk_token="<unk>")
  tokens = tokenizer(captions, padding="max_length", max_length=embeddings.shape[1], return_tensors="pt")
  with torch.no_grad():
    want = sources["encoder"](tokens.input_ids, attention_mask=tokens.attention_mask).last_hidden_state.numpy()
  mask = tokens.attention_mask.numpy().astype(bool)
  assert np.all(embeddings[~mask] == 0.0)
  error = np.abs(embeddings[mask] - want[mask]).max() / np.abs(want[mask]).max()
  assert error < 3e-2, error  # bfloat16 compute (8 mantissa bits) through two layers


@pytest.mark.slow
def test_trained_run_froze_the_base_moved_lora_and_saw_the_stored_text(paper_path, monkeypatch):
  """The run (loaded as generate loads it): the frozen base is the converted backbone in the config's
  frozen_dtype, bit for bit; every LoRA B (zero at initialisation) moved; the text context its trainer feeds
  (train/data.py model_inputs) is the stored embeddings."""
  import jax.numpy as jnp  # noqa: PLC0415

  from hydra0_jax.models import text, vae  # noqa: PLC0415
  from hydra0_jax.train import data as train_data  # noqa: PLC0415
  from hydra0_jax.train import inference  # noqa: PLC0415

  work = paper_path["work"]
  monkeypatch.chdir(work)  # the run's config names the README's relative paths
  loaded = inference.load_run("runs/wan22_ti2v_5b", devices=1)
  assert loaded.step == STEPS
  c = loaded.config.model
  assert (c.lora_rank, c.condition, c.codec, c.text_encoder, c.frozen_dtype) == (64, "side_concat", "wan2.2-vae",
                                                                                 "stored", "bfloat16")
  assert isinstance(loaded.job.codec, vae.WanVAECodec) and isinstance(loaded.job.text_encoder,
                                                                      text.StoredTextEmbeddings)
  got, base = helpers.flat(loaded.params), _converted("ckpt/ti2v-5b")
  frozen = [k for k in base if not k.startswith("patch_embedding.")]  # the patch embedding trains (97 inputs)
  for k in frozen:
    np.testing.assert_array_equal(got[k], np.asarray(jnp.asarray(base[k]).astype(jnp.bfloat16)), err_msg=k)
  lora_b = [k for k in got if k.endswith(".lora.b")]
  assert len(lora_b) == 10 and all(np.any(got[k] != 0.0) for k in lora_b)  # q k v o of both attentions, the FFN's 2
  with np.load("data/corpus/umt5.npz") as stored:
    captions, embeddings = [str(s) for s in stored["captions"]], stored["embeddings"]
  batch = {"caption": np.asarray(captions[::-1])}
  arrays, _ = train_data.model_inputs(batch, loaded.job.text_encoder)
  np.testing.assert_array_equal(np.asarray(arrays["context"]), embeddings[::-1].astype(np.float32))


@pytest.mark.slow
def test_generate_wrote_the_predicted_panel(paper_path):
  """generate's panel for the README's episode: the window's 17 frames, three rows (action flow, generated,
  ground truth) of the 64 x 64 frames."""
  summary = json.loads(paper_path["outputs"][-1][paper_path["outputs"][-1].index("{"):])
  assert summary["step"] == STEPS and summary["frames"] == TRAIN_OVERRIDES["data.window"]
  assert summary["window"].startswith("ep000003/")
  frames, fps = video_io.read_video(paper_path["work"] / "pred.mp4")
  assert frames.shape == (TRAIN_OVERRIDES["data.window"], 3 * RESOLUTION, RESOLUTION, 3)
  assert fps == pytest.approx(16.0) and np.isfinite(summary["psnr"])
