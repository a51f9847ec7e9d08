"""models/umt5_text.py (tokenizer, online encoder), train.config's `text_encoder = "umt5"` and the
precompute CLI convert/text_embeddings.py (issue 16 item 1).

References: transformers' `PreTrainedTokenizerFast` over the same tokenizer.json (ids and mask), and
diffusers' `WanPipeline._get_t5_prompt_embeds` with transformers' `UMT5EncoderModel` (cleaning, padding,
truncation, encoding and the zero rows, end to end). The tokenizer is a tiny WordLevel model built here
with the `tokenizers` library (`</s>` appended by its post-processor, as umT5's is).
"""

from __future__ import annotations

import json
import os
import shutil
import types

import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
tokenizers = pytest.importorskip("tokenizers")
pipeline_wan = pytest.importorskip("diffusers.pipelines.wan.pipeline_wan")

from test_umt5 import relative_error, tiny_model  # noqa: E402

from hydra0_jax.convert import text_embeddings  # noqa: E402
from hydra0_jax.convert.umt5 import default_tokenizer, load_text_encoder  # noqa: E402
from hydra0_jax.data import layout  # noqa: E402
from hydra0_jax.models import text, umt5  # noqa: E402
from hydra0_jax.train import config as config_lib  # noqa: E402

WORDS = ("the left right arm arms gripper pushes pulls drags lifts red blue green cube rope cloth towel to of "
         "bimanual robot slowly quickly & and table towards camera").split()
LENGTH = 12
CAPTIONS = ["the red cube", "  the bimanual   arms drag the blue rope to the left  ",
            "the gripper lifts the cloth &amp;amp; the towel", "robot pushes an unknown cube",
            "the arm pulls the green cube slowly towards the camera and the table quickly"]  # > LENGTH tokens


@pytest.fixture(scope="module")
def files(tmp_path_factory):
  from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors  # noqa: PLC0415

  root = tmp_path_factory.mktemp("umt5_text")
  vocab = {"<pad>": 0, "</s>": 1, "<unk>": 2, **{w: i + 3 for i, w in enumerate(WORDS)}}
  tokenizer = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
  tokenizer.normalizer = normalizers.Lowercase()
  tokenizer.pre_tokenizer = pre_tokenizers.Whitespace()
  tokenizer.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
  tokenizer_file = str(root / "tokenizer.json")
  tokenizer.save(tokenizer_file)
  model = tiny_model(seed=1)
  encoder_dir = str(root / "text_encoder")
  model.save_pretrained(encoder_dir, safe_serialization=True)
  return model, encoder_dir, tokenizer_file


def hf_tokenizer(tokenizer_file):
  return transformers.PreTrainedTokenizerFast(tokenizer_file=tokenizer_file, pad_token="<pad>", eos_token="</s>",
                                              unk_token="<unk>")


def pipeline_embeddings(model, tokenizer_file, captions) -> np.ndarray:
  pipe = pipeline_wan.WanPipeline(tokenizer=hf_tokenizer(tokenizer_file), text_encoder=model, vae=None,
                                  scheduler=None)
  with torch.no_grad():
    return pipe._get_t5_prompt_embeds(prompt=list(captions), max_sequence_length=LENGTH,
                                      device=torch.device("cpu")).double().numpy()


def test_tokenizer_matches_transformers(files):
  _, _, tokenizer_file = files
  ids, mask = text.UMT5Tokenizer(tokenizer_file, max_length=LENGTH)(CAPTIONS)
  want = hf_tokenizer(tokenizer_file)(CAPTIONS, padding="max_length", max_length=LENGTH, truncation=True,
                                      add_special_tokens=True, return_attention_mask=True, return_tensors="np")
  np.testing.assert_array_equal(ids, want["input_ids"])
  np.testing.assert_array_equal(mask, want["attention_mask"])
  assert ids.dtype == mask.dtype == np.int32 and ids.shape == (len(CAPTIONS), LENGTH)
  assert ids[-1, -1] == 1 and mask[-1].all()  # truncated, </s> kept last
  with pytest.raises(FileNotFoundError, match=r"nowhere/tokenizer\.json: expected a tokenizer\.json"):
    text.UMT5Tokenizer(os.path.join(os.path.dirname(tokenizer_file), "nowhere", "tokenizer.json"))


def test_prompt_clean_matches_diffusers():
  for caption in CAPTIONS + ["a\tb\n c", "&lt;b&gt;"]:
    assert text.prompt_clean(caption) == pipeline_wan.prompt_clean(caption)


def test_online_encoder_matches_the_wan_pipeline(files):
  model, encoder_dir, tokenizer_file = files
  encoder = load_text_encoder(encoder_dir, tokenizer_file, length=LENGTH, batch_size=2)
  got = encoder.encode(CAPTIONS)  # 3 batches, the last one padded
  assert got.dtype == np.float32 and got.shape == (len(CAPTIONS), LENGTH, 32)
  want = pipeline_embeddings(model, tokenizer_file, CAPTIONS)
  assert relative_error(got, want) < 1e-5
  assert np.array_equal(got == 0, want == 0)  # the same zero rows
  ids, mask = encoder.tokenize(CAPTIONS)
  bare = umt5.zero_padded(text.umt5_encode(encoder.config, encoder.params, jnp.asarray(ids), jnp.asarray(mask)),
                          jnp.asarray(mask))
  # Float32 of batch 2 (padded) against one batch of 5: XLA's CPU matmuls sum in an order that depends on the
  # shapes and the machine, so the two differ by a few ulps of values up to ~3 (1.4e-6 seen on one CPU).
  np.testing.assert_allclose(got, np.asarray(bare), rtol=0, atol=1e-5)


def test_pipeline_directory_gives_encoder_and_tokenizer(files, tmp_path):
  _, encoder_dir, tokenizer_file = files
  pipe = tmp_path / "Wan2.2-TI2V-5B-Diffusers"
  (pipe / "tokenizer").mkdir(parents=True)
  shutil.copytree(encoder_dir, pipe / "text_encoder")
  shutil.copy(tokenizer_file, pipe / "tokenizer" / "tokenizer.json")
  (pipe / "model_index.json").write_text(json.dumps({"_class_name": "WanPipeline"}))
  want = load_text_encoder(encoder_dir, tokenizer_file, length=LENGTH).encode(CAPTIONS)
  for encoder in (pipe, pipe / "text_encoder"):  # the tokenizer found beside it
    np.testing.assert_array_equal(load_text_encoder(str(encoder), length=LENGTH).encode(CAPTIONS), want)
  with pytest.raises(FileNotFoundError, match=r"tokenizer: expected a tokenizer\.json at one of"):
    load_text_encoder(encoder_dir, length=LENGTH)
  official = tmp_path / "Wan2.2-TI2V-5B"  # the official download's tokenizer folder, beside its exported T5
  (official / "google" / "umt5-xxl").mkdir(parents=True)
  shutil.copy(tokenizer_file, official / "google" / "umt5-xxl" / "tokenizer.json")
  assert default_tokenizer(str(official / "models_t5_umt5-xxl-enc.safetensors")) == \
      str(official / "google" / "umt5-xxl" / "tokenizer.json")
  shutil.rmtree(pipe / "text_encoder")
  with pytest.raises(FileNotFoundError, match="expected the umT5 text encoder in .*text_encoder"):
    load_text_encoder(str(pipe), length=LENGTH)


def _config(encoder_dir, tokenizer_file, **model):
  c = config_lib.base_config()
  c.model.text_encoder, c.model.text_encoder_path, c.model.text_tokenizer = "umt5", encoder_dir, tokenizer_file
  for key, value in model.items():
    c.model[key] = value
  return c


def test_make_text_encoder_builds_umt5(files):
  _, encoder_dir, tokenizer_file = files
  backbone = types.SimpleNamespace(backbone=types.SimpleNamespace(text_dim=32, text_len=LENGTH))
  encoder = config_lib.make_text_encoder(_config(encoder_dir, tokenizer_file, text_batch_size=4), backbone)
  assert isinstance(encoder, text.UMT5TextEncoder) and (encoder.dim, encoder.length) == (32, LENGTH)
  reference = load_text_encoder(encoder_dir, tokenizer_file, length=LENGTH, batch_size=1)
  np.testing.assert_allclose(encoder.encode(CAPTIONS), reference.encode(CAPTIONS), rtol=0, atol=1e-6)
  wide = types.SimpleNamespace(backbone=types.SimpleNamespace(text_dim=64, text_len=LENGTH))
  with pytest.raises(ValueError, match="expected width text_dim = 64, got d_model 32"):
    config_lib.make_text_encoder(_config(encoder_dir, tokenizer_file), wide)
  with pytest.raises(ValueError, match="text_encoder_path: expected a umT5 checkpoint"):
    config_lib.make_text_encoder(_config("", tokenizer_file), backbone)


def tiny_corpus(root, captions):
  """episode.json files only (what the caption reader opens; data/layout.py read_episode_info)."""
  for i, caption in enumerate(captions):
    folder = os.path.join(root, layout.EPISODES, f"ep{i}")
    os.makedirs(folder)
    with open(os.path.join(folder, "episode.json"), "w") as f:
      json.dump(dict(format_version=layout.FORMAT_VERSION, episode_id=f"ep{i}", embodiment_id="arm", task_id="t",
                     caption=caption, success=None, fps=16.0, num_frames=9, seed=None,
                     cameras=dict(front=dict(width=32, height=24, depth=None, segmentation=False, latents=[]))), f)
  return str(root)


def test_precompute_cli_is_resumable_and_stored_embeddings_match(files, tmp_path, capsys):
  model, encoder_dir, tokenizer_file = files
  corpus = tiny_corpus(tmp_path / "corpus", CAPTIONS[:3] + CAPTIONS[:2])  # duplicates: encoded once
  out = str(tmp_path / "umt5.npz")
  args = ["--encoder", encoder_dir, "--tokenizer", tokenizer_file, "--data", corpus, "--out", out,
          "--length", str(LENGTH), "--batch-size", "2", "--save-every", "1"]
  assert text_embeddings.main(args) == 0
  assert "3 captions (3 encoded now, 0 already done)" in capsys.readouterr().out
  assert not os.path.exists(text_embeddings.partial_path(out))
  extra = tmp_path / "more.txt"
  extra.write_text("\n".join(CAPTIONS) + "\n")
  assert text_embeddings.main(args + ["--captions", str(extra)]) == 0  # resumes: only the 2 new ones
  assert "5 captions (2 encoded now, 3 already done)" in capsys.readouterr().out

  stored = text.StoredTextEmbeddings(out)
  want = pipeline_embeddings(model, tokenizer_file, CAPTIONS)
  assert stored.dim == 32 and stored.length <= LENGTH
  got = stored.encode(CAPTIONS)
  assert relative_error(got, want[:, :stored.length]) < 1e-5
  assert not want[:, stored.length:].any()  # the trimmed rows were zeros (the DiT pads to text_len)

  with pytest.raises(ValueError, match="encoder: expected"):  # another encoder setting does not resume
    text_embeddings.main(args[:-4] + ["--batch-size", "2", "--length", str(LENGTH - 1)])


def test_precompute_resumes_from_a_partial_file(files, tmp_path):
  _, encoder_dir, tokenizer_file = files
  encoder = load_text_encoder(encoder_dir, tokenizer_file, length=LENGTH, batch_size=2)
  out = str(tmp_path / "e.npz")
  calls = []

  def interrupt(n, total):
    calls.append(n)
    if len(calls) == 2:  # killed after batch 2 (4 captions) was saved
      raise KeyboardInterrupt

  with pytest.raises(KeyboardInterrupt):
    text_embeddings.precompute(encoder, CAPTIONS, out, source=encoder_dir, save_every=1, progress=interrupt)
  assert not os.path.exists(out) and os.path.exists(text_embeddings.partial_path(out))
  result = text_embeddings.precompute(encoder, CAPTIONS, out, source=encoder_dir, save_every=1)
  assert result == dict(captions=5, encoded=1, skipped=4)
  full = text.StoredTextEmbeddings(out).encode(CAPTIONS)
  np.testing.assert_allclose(full, encoder.encode(CAPTIONS)[:, :full.shape[1]], rtol=0, atol=1e-6)
