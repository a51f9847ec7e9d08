"""Tests for hydra0_jax.eval.fid: the JAX Inception-v3 (FID variant) against an independent PyTorch one
written here in plain torch.nn with the same random weights (BatchNorm statistics calibrated on random
images so activations stay O(1) through the 94 units), the pytorch-fid resize, the FID math on those
features, "FID: not computed" without weights, and the weight-file errors.

No package here ships the FID Inception weights, so every test uses random ones. torchvision's Inception-v3
is a second reference where a torchvision matching torch is importable (it is not on the CPU machines:
PyPI's torchvision 0.28.0 wheel does not load beside the torch 2.13.0+cpu build)."""

from __future__ import annotations

import copy
import functools
from unittest import mock

import numpy as np
import pytest
import safetensors.torch
import torch
import torch.nn.functional as F
from torch import nn

from hydra0_jax.eval import frechet, fid

# Against a float64 torch reference on pool3 features of mean ~0.5, max ~2.4: measured max |JAX - torch64|
# 1.1e-4 to 1.5e-4 over 4 seeds of random weights (torch float32 itself is 1.1e-4 to 1.7e-4 off float64: round-off
# grows through the 94 randomly calibrated units).
ATOL, RTOL = 5e-4, 1e-3


# --- the PyTorch reference (pytorch-fid's FIDInceptionA/C/E pools; torchvision's module names) ------------


class Basic(nn.Module):
  def __init__(self, cin, cout, kernel, stride=1, padding=0):
    super().__init__()
    self.conv = nn.Conv2d(cin, cout, kernel, stride=stride, padding=padding, bias=False)
    self.bn = nn.BatchNorm2d(cout, eps=0.001)

  def forward(self, x):
    return F.relu(self.bn(self.conv(x)))


def avg_exclusive(x):
  return F.avg_pool2d(x, 3, stride=1, padding=1, count_include_pad=False)


class BlockA(nn.Module):
  def __init__(self, cin, pool_features):
    super().__init__()
    self.branch1x1 = Basic(cin, 64, 1)
    self.branch5x5_1, self.branch5x5_2 = Basic(cin, 48, 1), Basic(48, 64, 5, padding=2)
    self.branch3x3dbl_1, self.branch3x3dbl_2 = Basic(cin, 64, 1), Basic(64, 96, 3, padding=1)
    self.branch3x3dbl_3 = Basic(96, 96, 3, padding=1)
    self.branch_pool = Basic(cin, pool_features, 1)

  def forward(self, x):
    return torch.cat([self.branch1x1(x), self.branch5x5_2(self.branch5x5_1(x)),
                      self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x))),
                      self.branch_pool(avg_exclusive(x))], 1)


class BlockB(nn.Module):
  def __init__(self, cin):
    super().__init__()
    self.branch3x3 = Basic(cin, 384, 3, stride=2)
    self.branch3x3dbl_1, self.branch3x3dbl_2 = Basic(cin, 64, 1), Basic(64, 96, 3, padding=1)
    self.branch3x3dbl_3 = Basic(96, 96, 3, stride=2)

  def forward(self, x):
    return torch.cat([self.branch3x3(x), self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x))),
                      F.max_pool2d(x, 3, stride=2)], 1)


class BlockC(nn.Module):
  def __init__(self, cin, c7):
    super().__init__()
    self.branch1x1 = Basic(cin, 192, 1)
    self.branch7x7_1, self.branch7x7_2 = Basic(cin, c7, 1), Basic(c7, c7, (1, 7), padding=(0, 3))
    self.branch7x7_3 = Basic(c7, 192, (7, 1), padding=(3, 0))
    self.branch7x7dbl_1, self.branch7x7dbl_2 = Basic(cin, c7, 1), Basic(c7, c7, (7, 1), padding=(3, 0))
    self.branch7x7dbl_3 = Basic(c7, c7, (1, 7), padding=(0, 3))
    self.branch7x7dbl_4 = Basic(c7, c7, (7, 1), padding=(3, 0))
    self.branch7x7dbl_5 = Basic(c7, 192, (1, 7), padding=(0, 3))
    self.branch_pool = Basic(cin, 192, 1)

  def forward(self, x):
    d = x
    for i in range(1, 6):
      d = getattr(self, f"branch7x7dbl_{i}")(d)
    return torch.cat([self.branch1x1(x), self.branch7x7_3(self.branch7x7_2(self.branch7x7_1(x))), d,
                      self.branch_pool(avg_exclusive(x))], 1)


class BlockD(nn.Module):
  def __init__(self, cin):
    super().__init__()
    self.branch3x3_1, self.branch3x3_2 = Basic(cin, 192, 1), Basic(192, 320, 3, stride=2)
    self.branch7x7x3_1, self.branch7x7x3_2 = Basic(cin, 192, 1), Basic(192, 192, (1, 7), padding=(0, 3))
    self.branch7x7x3_3, self.branch7x7x3_4 = Basic(192, 192, (7, 1), padding=(3, 0)), Basic(192, 192, 3, stride=2)

  def forward(self, x):
    b = self.branch7x7x3_4(self.branch7x7x3_3(self.branch7x7x3_2(self.branch7x7x3_1(x))))
    return torch.cat([self.branch3x3_2(self.branch3x3_1(x)), b, F.max_pool2d(x, 3, stride=2)], 1)


class BlockE(nn.Module):
  def __init__(self, cin, max_pool):
    super().__init__()
    self.max_pool = max_pool
    self.branch1x1 = Basic(cin, 320, 1)
    self.branch3x3_1 = Basic(cin, 384, 1)
    self.branch3x3_2a = Basic(384, 384, (1, 3), padding=(0, 1))
    self.branch3x3_2b = Basic(384, 384, (3, 1), padding=(1, 0))
    self.branch3x3dbl_1, self.branch3x3dbl_2 = Basic(cin, 448, 1), Basic(448, 384, 3, padding=1)
    self.branch3x3dbl_3a = Basic(384, 384, (1, 3), padding=(0, 1))
    self.branch3x3dbl_3b = Basic(384, 384, (3, 1), padding=(1, 0))
    self.branch_pool = Basic(cin, 192, 1)

  def forward(self, x):
    b, d = self.branch3x3_1(x), self.branch3x3dbl_2(self.branch3x3dbl_1(x))
    pooled = F.max_pool2d(x, 3, stride=1, padding=1) if self.max_pool else avg_exclusive(x)
    return torch.cat([self.branch1x1(x), self.branch3x3_2a(b), self.branch3x3_2b(b), self.branch3x3dbl_3a(d),
                      self.branch3x3dbl_3b(d), self.branch_pool(pooled)], 1)


class TorchFIDInception(nn.Module):
  """Inception-v3 to pool3 (Szegedy et al. 2016) with the FID variant's pools, NCHW input in [-1, 1]."""

  def __init__(self):
    super().__init__()
    self.Conv2d_1a_3x3, self.Conv2d_2a_3x3 = Basic(3, 32, 3, stride=2), Basic(32, 32, 3)
    self.Conv2d_2b_3x3, self.Conv2d_3b_1x1 = Basic(32, 64, 3, padding=1), Basic(64, 80, 1)
    self.Conv2d_4a_3x3 = Basic(80, 192, 3)
    self.Mixed_5b, self.Mixed_5c, self.Mixed_5d = BlockA(192, 32), BlockA(256, 64), BlockA(288, 64)
    self.Mixed_6a = BlockB(288)
    self.Mixed_6b, self.Mixed_6c, self.Mixed_6d, self.Mixed_6e = (BlockC(768, 128), BlockC(768, 160),
                                                                  BlockC(768, 160), BlockC(768, 192))
    self.Mixed_7a, self.Mixed_7b, self.Mixed_7c = BlockD(768), BlockE(1280, False), BlockE(2048, True)
    self.fc = nn.Linear(2048, 1008)  # in the state_dict like pytorch-fid's file; ignored by the loader

  def forward(self, x):
    x = self.Conv2d_2b_3x3(self.Conv2d_2a_3x3(self.Conv2d_1a_3x3(x)))
    x = F.max_pool2d(self.Conv2d_4a_3x3(self.Conv2d_3b_1x1(F.max_pool2d(x, 3, stride=2))), 3, stride=2)
    for name in ("5b", "5c", "5d", "6a", "6b", "6c", "6d", "6e", "7a", "7b", "7c"):
      x = getattr(self, f"Mixed_{name}")(x)
    return x.mean(dim=(2, 3))


def to_nchw_protocol(images: np.ndarray) -> torch.Tensor:
  """pytorch-fid's input: [0, 1] pixels resized to 299 (bilinear, align_corners=False), then 2 x - 1."""
  x = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0
  return 2.0 * F.interpolate(x, size=(299, 299), mode="bilinear", align_corners=False) - 1.0


def calibrate(model: nn.Module, seed: int) -> nn.Module:
  """Random BatchNorm affines, then running statistics from one train-mode pass over random frames of the
  kind the tests feed (uint8 noise resized to 299), so eval-mode activations stay O(1)."""
  for m in model.modules():
    if isinstance(m, nn.BatchNorm2d):
      m.momentum = None  # cumulative average: one batch sets the statistics
      with torch.no_grad():
        m.weight.uniform_(0.5, 1.5)
        m.bias.normal_(0.0, 0.2)
  model.train()
  with torch.no_grad():
    model(to_nchw_protocol(np.random.default_rng(seed).integers(0, 256, (2, 64, 80, 3), dtype=np.uint8)))
  return model.eval()


@pytest.fixture(scope="module")
def random_model(tmp_path_factory):
  torch.manual_seed(0)  # the conv weights: torch's default init
  model = calibrate(TorchFIDInception(), seed=0)
  path = tmp_path_factory.mktemp("inception") / "inception_random.safetensors"
  safetensors.torch.save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path))
  return model, path


@pytest.fixture(scope="module")
def inception(random_model):
  return fid.InceptionV3(random_model[1], batch_size=2)


@pytest.fixture(scope="module")
def features_of_images(inception):
  """Two random frames (64 x 80, resized to 299 by the protocol) and their JAX pool3 features."""
  images = np.random.default_rng(0).integers(0, 256, (2, 64, 80, 3), dtype=np.uint8)
  return images, inception.features(images)


# --- tests --------------------------------------------------------------------------------------------


def test_features_match_torch_reference(random_model, features_of_images):
  images, got = features_of_images
  with torch.no_grad():
    want = copy.deepcopy(random_model[0]).double()(to_nchw_protocol(images).double()).numpy()
  assert got.shape == (2, fid.FEATURE_DIM) and got.dtype == np.float32
  assert 0.05 < float(np.mean(want)) < 10.0  # the calibrated random net is neither dead nor exploding
  np.testing.assert_allclose(got, want, atol=ATOL, rtol=RTOL)


def test_preprocess_maps_uint8_and_float_alike():
  images = np.random.default_rng(4).integers(0, 256, (2, 64, 80, 3), dtype=np.uint8)
  from_uint8 = np.asarray(fid.preprocess(images))
  np.testing.assert_allclose(np.asarray(fid.preprocess(images.astype(np.float32) / 127.5 - 1.0)), from_uint8,
                             atol=1e-6)
  frames = torch.from_numpy(images).permute(0, 3, 1, 2).double() / 127.5 - 1.0
  want = F.interpolate(frames, size=(299, 299), mode="bilinear", align_corners=False).permute(0, 2, 3, 1).numpy()
  assert from_uint8.shape == (2, 299, 299, 3)
  np.testing.assert_allclose(from_uint8, want, atol=1e-4)  # float32 sample positions, as in test_fvd


def test_fid_math_on_random_weight_features(inception, features_of_images, monkeypatch):
  images, features = features_of_images
  rng = np.random.default_rng(1)
  fake = np.clip(images.astype(np.int32) + rng.integers(-60, 60, images.shape), 0, 255).astype(np.uint8)
  seen = []
  extract = inception.features
  monkeypatch.setattr(inception, "features", lambda x: seen.append(extract(x)) or seen[-1])
  with pytest.warns(frechet.FewSamplesWarning) as record:
    value = fid.fid([images], fake[None], inception=inception)  # a list of batches, and a [1, T, H, W, 3] video
  assert sorted(str(w.message).split(":")[0] for w in record) == ["FID fake frames", "FID real frames"]
  np.testing.assert_array_equal(seen[0], features)  # deterministic: the features of the fixture's call
  # Two samples a side: S = a a^T with a = (x1 - x2) / sqrt(2), so tr((S1 S2)^{1/2}) = |a1 . a2|.
  a1, a2 = (seen[0][0] - seen[0][1]) / np.sqrt(2.0), (seen[1][0] - seen[1][1]) / np.sqrt(2.0)
  a1, a2 = a1.astype(np.float64), a2.astype(np.float64)
  mean_diff = seen[0].astype(np.float64).mean(0) - seen[1].astype(np.float64).mean(0)
  want = mean_diff @ mean_diff + a1 @ a1 + a2 @ a2 - 2.0 * abs(a1 @ a2)
  np.testing.assert_allclose(value, want, rtol=1e-8)  # the matrix square root's float64 error: 1.5e-9 seen
  with pytest.warns(frechet.FewSamplesWarning):
    np.testing.assert_allclose(value, frechet.frechet_distance_features(seen[0], seen[1]), rtol=1e-12)
    assert frechet.frechet_distance_features(seen[0], seen[0]) == pytest.approx(0.0, abs=1e-9)
  assert value > 0 and fid.report_line(value) == f"FID: {value:.2f}" and fid.report_line(3.14159) == "FID: 3.14"


def test_no_weights_means_not_computed(monkeypatch, random_model):
  monkeypatch.delenv(fid.WEIGHTS_ENV, raising=False)
  images = np.zeros((2, 8, 8, 3), np.uint8)
  assert fid.fid(images, images) is None
  assert fid.report_line(None) == "FID: not computed" == fid.NOT_COMPUTED
  monkeypatch.setenv(fid.WEIGHTS_ENV, str(random_model[1]))
  assert fid.resolve_weights() == random_model[1]
  assert str(fid.resolve_weights("/explicit/file.safetensors")) == "/explicit/file.safetensors"


def test_weight_file_errors(tmp_path, random_model):
  model, _ = random_model
  state = {k: v.contiguous() for k, v in model.state_dict().items()}
  missing = dict(state)
  del missing["Mixed_6c.branch7x7dbl_3.bn.running_var"]
  path = tmp_path / "missing.safetensors"
  safetensors.torch.save_file(missing, str(path))
  with pytest.raises(ValueError, match=r"missing.safetensors: expected tensor Mixed_6c.branch7x7dbl_3.bn.running_var "
                                       r"\(160,\) \(pytorch-fid / torchvision Inception-v3 names\), got none"):
    fid.load_weights(path)
  wrong = dict(state)
  wrong["Mixed_7c.branch_pool.conv.weight"] = torch.zeros(192, 2048, 3, 3)
  path = tmp_path / "wrong.safetensors"
  safetensors.torch.save_file(wrong, str(path))
  with pytest.raises(ValueError, match=r"wrong.safetensors: tensor Mixed_7c.branch_pool.conv.weight: expected shape "
                                       r"\(192, 2048, 1, 1\), got \(192, 2048, 3, 3\)"):
    fid.load_weights(path)
  with pytest.raises(ValueError, match=r"expected a safetensors file, got a path that does not exist: .*nope"):
    fid.load_weights(tmp_path / "nope.safetensors")
  (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
  with pytest.raises(ValueError, match=r"junk.safetensors: expected a safetensors file of Inception-v3 weights"):
    fid.load_weights(tmp_path / "junk.safetensors")
  with pytest.raises(ValueError, match=r"images: expected \[N, H >= 75, W >= 75, 3\], got shape \(1, 64, 64, 3\)"):
    fid.inception_forward({}, np.zeros((1, 64, 64, 3), np.float32))
  with pytest.raises(ValueError, match=r"images: expected float pixels in \[-1, 1\]"):
    fid.InceptionV3.features(None, np.full((1, 8, 8, 3), 3.0, np.float32))


def _torchvision():
  try:
    import torchvision  # noqa: PLC0415
  except Exception as err:  # ImportError, or PyPI's CUDA wheel failing against the CPU torch
    return None, f"{type(err).__name__}: {err}"
  want = {"2.13": "0.28"}.get(".".join(torch.__version__.split(".")[:2]))
  if want is None or not torchvision.__version__.startswith(want):
    return None, f"torchvision {torchvision.__version__} does not match torch {torch.__version__}"
  return torchvision, ""


def test_features_match_torchvision_inception(random_model, inception):
  torchvision, why = _torchvision()
  if torchvision is None:
    pytest.skip(f"torchvision not usable beside torch {torch.__version__} ({why}); the plain torch.nn reference "
                f"test covers the parity")
  from torchvision.models import inception as tv_inception  # noqa: PLC0415
  net = tv_inception.inception_v3(weights=None, aux_logits=False, init_weights=False, transform_input=False)
  missing, _ = net.load_state_dict(random_model[0].state_dict(), strict=False)
  assert not [k for k in missing if not k.startswith("fc.")]
  net.fc = nn.Identity()
  net.eval()
  # The FID variant: exclusive average pools, and a max pool in Mixed_7c's pool branch.
  exclusive = functools.partial(F.avg_pool2d, count_include_pad=False)
  mixed_7c = net.Mixed_7c.forward

  def mixed_7c_max(x):
    with mock.patch.object(tv_inception.F, "avg_pool2d", lambda y, **_: F.max_pool2d(y, 3, stride=1, padding=1)):
      return mixed_7c(x)

  net.Mixed_7c.forward = mixed_7c_max
  images = np.random.default_rng(2).integers(0, 256, (2, 64, 80, 3), dtype=np.uint8)
  with torch.no_grad(), mock.patch.object(tv_inception.F, "avg_pool2d", exclusive):
    want = net(to_nchw_protocol(images)).numpy()
  np.testing.assert_allclose(inception.features(images), want, atol=ATOL, rtol=RTOL)
