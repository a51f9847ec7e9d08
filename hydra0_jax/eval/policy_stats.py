"""Statistics of open-loop policy evaluation (paper app. "Open-loop policy evaluation"): success-rate
intervals, the agreement of generated with reference success rates across policy-task pairs (Pearson,
Spearman, mean absolute error, as the paper and the neural-simulator evaluations it follows report), the
policies' ranking agreement, and the scatter plot of the paper's figure.

All host-side float64 numpy; scipy only for the Beta quantiles (it ships with the scientific stack jax
depends on).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from hydra0_jax.files import write_file


def wilson_interval(successes: int, trials: int, *, z: float = 1.959963984540054) -> tuple[float, float]:
  """The Wilson score interval of a binomial proportion (95% by default); (0, 1) for no trials."""
  if trials <= 0:
    return 0.0, 1.0
  p = successes / trials
  denom = 1.0 + z * z / trials
  centre = (p + z * z / (2 * trials)) / denom
  half = z * np.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
  return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def beta_interval(successes: int, trials: int, *, level: float = 0.95) -> tuple[float, float]:
  """The equal-tailed Jeffreys interval (Beta(s + 1/2, n - s + 1/2) posterior quantiles); the bound at a
  0 or n count is 0 / 1 (Brown, Cai and DasGupta's modification)."""
  from scipy.stats import beta

  if trials <= 0:
    return 0.0, 1.0
  a, b = successes + 0.5, trials - successes + 0.5
  low = 0.0 if successes == 0 else float(beta.ppf((1 - level) / 2, a, b))
  high = 1.0 if successes == trials else float(beta.ppf(1 - (1 - level) / 2, a, b))
  return low, high


def _ranks(x) -> np.ndarray:
  """Average ranks (ties share the mean of their positions), 1-based."""
  x = np.asarray(x, np.float64)
  order = np.argsort(x, kind="mergesort")
  ranks = np.empty(len(x))
  ranks[order] = np.arange(1, len(x) + 1)
  for value in np.unique(x):
    tie = x == value
    ranks[tie] = ranks[tie].mean()
  return ranks


def pearson(x, y) -> float | None:
  """Pearson's r; None when either side is constant (undefined)."""
  x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
  if len(x) < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
    return None
  dx, dy = x - x.mean(), y - y.mean()
  return float((dx @ dy) / np.sqrt((dx @ dx) * (dy @ dy)))


def spearman(x, y) -> float | None:
  """Spearman's rho: Pearson's r of the average ranks."""
  return pearson(_ranks(x), _ranks(y))


def kendall_tau_b(x, y) -> float | None:
  """Kendall's tau-b (tie-corrected) between two score lists; None when either is constant."""
  x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
  n = len(x)
  if n < 2:
    return None
  sx = np.sign(x[:, None] - x[None, :])[np.triu_indices(n, 1)]
  sy = np.sign(y[:, None] - y[None, :])[np.triu_indices(n, 1)]
  nx, ny = np.count_nonzero(sx), np.count_nonzero(sy)
  if nx == 0 or ny == 0:
    return None
  return float((sx * sy).sum() / np.sqrt(nx * ny))


def agreement(reference: Sequence[float], generated: Sequence[float]) -> dict:
  """Pearson, Spearman and MAE (percentage points) between per-pair success rates in [0, 1]."""
  reference, generated = np.asarray(reference, np.float64), np.asarray(generated, np.float64)
  if reference.shape != generated.shape or reference.ndim != 1:
    raise ValueError(f"agreement: expected two equal-length rate lists, got {reference.shape} and {generated.shape}")
  return dict(pearson=pearson(reference, generated), spearman=spearman(reference, generated),
              mae_pp=float(100.0 * np.abs(reference - generated).mean()) if len(reference) else None,
              pairs=int(len(reference)))


def ranking(reference: Mapping[str, float], generated: Mapping[str, float]) -> dict:
  """The policies ordered by reference and by generated success (best first), Kendall's tau-b between
  them, and whether the orders agree exactly (ties: equal rates may come in either order)."""
  names = sorted(reference)
  ref = np.array([reference[n] for n in names])
  gen = np.array([generated[n] for n in names])
  by_ref = [names[i] for i in np.argsort(-ref, kind="mergesort")]
  by_gen = [names[i] for i in np.argsort(-gen, kind="mergesort")]
  concordant = all((ref[i] - ref[j]) * (gen[i] - gen[j]) >= 0 and not ((ref[i] == ref[j]) ^ (gen[i] == gen[j]))
                   for i in range(len(names)) for j in range(i + 1, len(names)))
  return dict(reference_order=by_ref, generated_order=by_gen, kendall_tau_b=kendall_tau_b(ref, gen),
              same_order=bool(concordant))


def summarise(rows: Sequence[dict], key: str) -> dict:
  """Per-pair rates of `key` (a bool or None per rollout; None counts as failure) against the reference,
  with intervals, the agreement across pairs and the policies' ranking."""
  pairs = []
  for policy in dict.fromkeys(r["policy"] for r in rows):
    for task in dict.fromkeys(r["task"] for r in rows):
      mine = [r for r in rows if r["policy"] == policy and r["task"] == task]
      if not mine:
        continue
      n = len(mine)
      ref = sum(bool(r["reference"]) for r in mine)
      gen = sum(bool(r[key]) for r in mine)
      pairs.append(dict(policy=policy, task=task, rollouts=n, reference_successes=ref, generated_successes=gen,
                        undecided=sum(r[key] is None for r in mine), reference_rate=ref / n, generated_rate=gen / n,
                        reference_wilson=wilson_interval(ref, n), generated_wilson=wilson_interval(gen, n),
                        reference_jeffreys=beta_interval(ref, n),
                        generated_jeffreys=beta_interval(gen, n)))
  agree = agreement([p["reference_rate"] for p in pairs], [p["generated_rate"] for p in pairs])
  by_policy = {}
  for p in pairs:
    by_policy.setdefault(p["policy"], []).append(p)
  ref_policy = {k: float(np.mean([p["reference_rate"] for p in v])) for k, v in by_policy.items()}
  gen_policy = {k: float(np.mean([p["generated_rate"] for p in v])) for k, v in by_policy.items()}
  decided = [r for r in rows if r[key] is not None]
  tp = sum(bool(r[key]) and r["reference"] for r in decided)
  tn = sum((not r[key]) and not r["reference"] for r in decided)
  return dict(pairs=pairs, agreement=agree, ranking=ranking(ref_policy, gen_policy),
              policy_reference_rate=ref_policy, policy_generated_rate=gen_policy,
              accuracy=(tp + tn) / len(rows) if rows else None,
              confusion=dict(true_positive=tp, true_negative=tn, false_positive=sum(bool(r[key]) and not r["reference"]
                                                                                    for r in decided),
                             false_negative=sum((not r[key]) and r["reference"] for r in decided),
                             undecided=len(rows) - len(decided)))


def travel_summary(rows: Sequence[Mapping]) -> dict:
  """The object's travel read by the judge (judge.travel, m) on the generated videos against the ground
  truth of the same rollouts: medians, their ratio and the Pearson correlation over the rollouts where
  both are known. A world model that draws the robot but not its consequences has a ratio far below 1."""
  both = [(r["travel_generated"], r["travel_truth"]) for r in rows
          if r.get("travel_generated") is not None and r.get("travel_truth") is not None]
  if not both:
    return dict(rollouts=0, median_generated_m=None, median_truth_m=None, ratio_of_medians=None, pearson=None)
  gen, truth = (np.array(v, np.float64) for v in zip(*both))
  median_truth = float(np.median(truth))
  return dict(rollouts=len(both), median_generated_m=float(np.median(gen)), median_truth_m=median_truth,
              ratio_of_medians=float(np.median(gen)) / median_truth if median_truth > 0 else None,
              pearson=pearson(truth, gen))


def scatter_plot(path: str, pairs: Sequence[Mapping], *, title: str = "Open-loop policy evaluation",
                 ylabel: str = "generated success rate (%)") -> str:
  """Reference (x) against generated (y) success rate per policy-task pair, one marker colour per policy,
  Wilson intervals on both axes, the identity line and a dashed least-squares fit per policy (the
  paper's figure), written atomically as PNG."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  policies = sorted({p["policy"] for p in pairs})
  tasks = sorted({p["task"] for p in pairs})
  markers = "osD^vP*Xh<>"
  fig, ax = plt.subplots(figsize=(5.2, 5.0), dpi=150)
  ax.plot([0, 100], [0, 100], color="0.7", lw=1, zorder=0)
  colours = plt.get_cmap("tab10")
  for k, name in enumerate(policies):
    mine = [p for p in pairs if p["policy"] == name]
    x = np.array([100 * p["reference_rate"] for p in mine])
    y = np.array([100 * p["generated_rate"] for p in mine])
    xerr = np.abs(np.array([[100 * v for v in p["reference_wilson"]] for p in mine]).T - x)
    yerr = np.abs(np.array([[100 * v for v in p["generated_wilson"]] for p in mine]).T - y)
    for p, xi, yi in zip(mine, x, y):
      ax.scatter(xi, yi, color=colours(k % 10), marker=markers[tasks.index(p["task"]) % len(markers)], s=36,
                 zorder=3)
    ax.errorbar(x, y, xerr=xerr, yerr=yerr, fmt="none", ecolor=colours(k % 10), alpha=0.35, lw=0.8, zorder=2)
    if len(x) >= 2 and np.ptp(x) > 0:
      slope, intercept = np.polyfit(x, y, 1)
      grid = np.array([x.min(), x.max()])
      ax.plot(grid, slope * grid + intercept, ls="--", color=colours(k % 10), lw=1)
    ax.scatter([], [], color=colours(k % 10), marker="o", label=name)
  for j, task in enumerate(tasks):
    ax.scatter([], [], color="0.3", marker=markers[j % len(markers)], label=task)
  ax.set_xlim(-5, 105)
  ax.set_ylim(-5, 105)
  ax.set_xlabel("reference success rate (%)")
  ax.set_ylabel(ylabel)
  ax.set_title(title, fontsize=10)
  ax.legend(fontsize=7, loc="upper left", frameon=False)
  ax.set_aspect("equal")
  fig.tight_layout()
  try:
    write_file(path, lambda handle: fig.savefig(handle, format="png"))
  finally:
    plt.close(fig)
  return path
