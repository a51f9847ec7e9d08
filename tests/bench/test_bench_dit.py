"""The DiT benchmark: its analytic FLOP count against XLA's own cost analysis, and a CPU smoke run."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from hydra0_jax.bench import dit as bench_dit
from hydra0_jax.models import configs, dit


def test_analytic_flops_match_xla_cost_analysis():
  # A small config whose matmuls dominate, so XLA's count (which adds elementwise work) is comparable.
  # Unrolled layers: XLA counts a scanned (while-loop) body once, not once per layer.
  cfg = dataclasses.replace(configs.CONFIGS["tiny"], dim=64, num_heads=2, ffn_dim=256, text_dim=64, text_len=16,
                            scan_layers=False)
  frames, h, w = 3, 8, 8
  params = dit.init_params(cfg, jax.random.key(0))
  latents = jnp.zeros((1, frames, h, w, cfg.in_channels))
  context = jnp.zeros((1, cfg.text_len, cfg.text_dim))
  fn = jax.jit(lambda p, x, c: dit.apply(cfg, p, x, jnp.full((1,), 500.0), c))
  cost = fn.lower(params, latents, context).compile().cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  analytic = bench_dit.dit_flops(cfg, frames, h, w)
  assert 0.85 < analytic / float(cost["flops"]) < 1.05, (analytic, cost["flops"])


def test_quick_run_emits_both_modes(capsys):
  records = bench_dit.run(["--quick", "--iters", "1", "--no-torch"])
  assert [r["config"]["mode"] for r in records] == ["bidirectional", "chunk7_cache14"]
  assert all(r["median_s"] > 0 and r["flops"] > 0 for r in records)
  assert capsys.readouterr().out.count('"dit.evaluation"') == 2
