"""Policies of graded quality for open-loop policy evaluation (paper §2.4 "Forward mode", app. "Open-loop
policy evaluation"; docs/architecture.md "Open-loop policy evaluation").

The paper replays five pre-trained policies of RoboLab (10 rollouts on each of 6 tasks) and compares the
success the world model's video shows with the environment's. The built-in corpus has no learned
policies; what matters for the comparison is a set of policies whose real success rates spread from near
0 to near 1, whose failures look like real ones (a miss, a drop, a slip), and whose rollouts are not the
training episodes. These are the scripted expert of the corpus (data/synth/tasks.py, deformables.py) at
full skill and degraded versions of it:

  expert         the scripted plan without waypoint noise;
  corpus         the plan at a skill drawn as for the training corpus (waypoint noise up to ~3 cm);
  noisy          the expert plus temporally correlated action noise (an Ornstein-Uhlenbeck process on the
                 effector target: `sigma` m, correlation time `tau` s; half of it in z);
  laggy          the expert's targets reach the controller `delay` of the episode late (a slow policy);
                 the end of the plan (placing, releasing) is cut off;
  offset_grasp   every waypoint after the start shifted by `offset` m in a random horizontal direction
                 (a biased grasp / contact point);
  early_release  the plan stops at `fraction` of its manipulation phase and the gripper opens there
                 (a drop in mid-carry, a push stopped half way);
  random         an Ornstein-Uhlenbeck walk of the effector over the workspace with random grip toggles.

A policy is a callable `policy(plan, context) -> plan-like` for `data.synth.generate.simulate_episode`:
the executed plan keeps the scripted plan's task, target, goal and effector (so the task's success
predicate judges it against the same goal) and replaces `at(time) -> (position, grip)`. `skill` is the
skill the scripted plan is made with (1: no waypoint noise; None: drawn as in the corpus). Each policy
draws from the context's generator only, which is the episode's own ([seed, index, POLICY_SALT]): the
scene and the scripted plan of rollout k are the same for every policy (paired comparisons).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping

import numpy as np

DEFAULT_POLICIES = ("expert", "noisy", "laggy", "offset_grasp", "early_release", "random")
# Tasks whose outcome the video judge can read (eval/judge.py); reach has no consequence in the scene.
EVAL_TASKS = ("push", "pick_place", "drag_rope")


class Executed:
  """The scripted plan as a policy executes it: every field of the plan, `at` replaced."""

  def __init__(self, plan, at: Callable[[float], tuple[np.ndarray, float]], policy: str):
    self._plan, self._at, self.policy = plan, at, policy

  def __getattr__(self, name):  # only for names not set on the instance: the plan's fields
    return getattr(self.__dict__["_plan"], name)

  def at(self, time: float) -> tuple[np.ndarray, float]:
    pos, grip = self._at(float(time))
    return np.asarray(pos, float), float(np.clip(grip, 0.0, 1.0))

  @property
  def scripted(self):
    return self._plan


def ou_path(rng: np.random.Generator, num: int, dt: float, sigma: float, tau: float, dims: int = 3) -> np.ndarray:
  """[num, dims] stationary Ornstein-Uhlenbeck samples at spacing dt (std `sigma`, correlation time tau)."""
  a = float(np.exp(-dt / tau))
  out = np.empty((num, dims))
  out[0] = rng.normal(0.0, sigma, dims)
  for k in range(1, num):
    out[k] = a * out[k - 1] + np.sqrt(1.0 - a * a) * rng.normal(0.0, sigma, dims)
  return out


def _interp_path(path: np.ndarray, dt: float, time: float) -> np.ndarray:
  grid = np.arange(path.shape[0]) * dt
  return np.array([np.interp(time, grid, path[:, k]) for k in range(path.shape[1])])


def _manipulation_phase(plan) -> tuple[float, float]:
  """(start, end) s of the plan's contact phase: from its third waypoint (the pre-contact / grasp pose of
  every scripted plan) to its second-to-last (the last manipulation waypoint before the retreat)."""
  times = np.asarray(plan.times, float)
  return float(times[min(2, len(times) - 1)]), float(times[max(len(times) - 2, 0)])


@dataclasses.dataclass(frozen=True)
class Policy:
  """kind (a builder), name (as given, with its parameters), the scripted plan's skill (None: drawn as in
  the corpus) and the builder's parameters."""

  kind: str
  name: str
  skill: float | None = 1.0
  params: Mapping[str, float] = dataclasses.field(default_factory=dict)

  def __call__(self, plan, context: Mapping) -> Executed:
    return BUILDERS[self.kind](plan, context, self)


def _expert(plan, context, policy):
  return Executed(plan, plan.at, policy.name)


def _noisy(plan, context, policy):
  dt = 1.0 / float(context["fps"])
  noise = ou_path(context["rng"], int(context["frames"]) + 2, dt, policy.params.get("sigma", 0.015),
                  policy.params.get("tau", 0.3))
  noise[:, 2] *= 0.5

  def at(time):
    pos, grip = plan.at(time)
    return pos + _interp_path(noise, dt, time), grip

  return Executed(plan, at, policy.name)


def _laggy(plan, context, policy):
  delay = policy.params.get("delay", 0.2) * float(context["duration"])
  return Executed(plan, lambda time: plan.at(max(time - delay, 0.0)), policy.name)


def _offset_grasp(plan, context, policy):
  angle = context["rng"].uniform(0.0, 2.0 * np.pi)
  shift = policy.params.get("offset", 0.025) * np.array([np.cos(angle), np.sin(angle), 0.0])
  start = float(np.asarray(plan.times)[1])  # the first waypoint after the start pose

  def at(time):
    pos, grip = plan.at(time)
    return pos + shift * min(time / max(start, 1e-9), 1.0), grip  # ramps in over the first segment

  return Executed(plan, at, policy.name)


def _early_release(plan, context, policy):
  begin, end = _manipulation_phase(plan)
  stop = begin + policy.params.get("fraction", 0.5) * (end - begin)
  held, _ = plan.at(stop)

  def at(time):
    if time <= stop:
      return plan.at(time)
    return held, 1.0  # holds there, gripper open

  return Executed(plan, at, policy.name)


def _random(plan, context, policy):
  rng, dt = context["rng"], 1.0 / float(context["fps"])
  frames = int(context["frames"]) + 2
  (x0, x1), (y0, y1) = context["embodiment"].workspace
  start = np.asarray(context["sites"][plan.effector], float)
  walk = ou_path(rng, frames, dt, policy.params.get("sigma", 0.08), policy.params.get("tau", 0.6))
  low, high = np.array([x0 - 0.05, y0 - 0.05, 0.02]), np.array([x1 + 0.05, y1 + 0.05, 0.2])
  centre = 0.5 * (low + high)
  path = np.clip(centre + walk, low, high)
  ramp = np.minimum(np.arange(frames) * dt / 0.3, 1.0)[:, None]  # leaves the start pose over 0.3 s
  path = (1.0 - ramp) * start + ramp * path
  toggles = rng.uniform(size=frames) < dt / policy.params.get("grip_period", 0.5)
  grips = np.where(np.cumsum(toggles) % 2 == 0, float(np.asarray(plan.grips)[0]), 1.0 - float(np.asarray(plan.grips)[0]))

  def at(time):
    return _interp_path(path, dt, time), float(grips[min(int(round(time / dt)), frames - 1)])

  return Executed(plan, at, policy.name)


BUILDERS = {"expert": _expert, "corpus": _expert, "noisy": _noisy, "laggy": _laggy, "offset_grasp": _offset_grasp,
            "early_release": _early_release, "random": _random}
PARAMS = {"noisy": ("sigma", "tau"), "laggy": ("delay",), "offset_grasp": ("offset",),
          "early_release": ("fraction",), "random": ("sigma", "tau", "grip_period")}


def get(spec: str) -> Policy:
  """A policy from `NAME` or `NAME:KEY=VALUE,...` (e.g. "noisy:sigma=0.03"); errors name the valid ones."""
  name, _, rest = str(spec).partition(":")
  if name not in BUILDERS:
    raise ValueError(f"policy: expected one of {sorted(BUILDERS)} (optionally NAME:KEY=VALUE,...), got {spec!r}")
  params = {}
  for item in filter(None, rest.split(",")):
    key, eq, value = item.partition("=")
    if not eq or key not in PARAMS.get(name, ()):
      raise ValueError(f"policy {name!r}: expected parameters KEY=VALUE with KEY in {list(PARAMS.get(name, ()))}, "
                       f"got {item!r} in {spec!r}")
    try:
      params[key] = float(value)
    except ValueError:
      raise ValueError(f"policy {name!r}: {key}: expected a number, got {value!r}") from None
  return Policy(kind=name, name=str(spec) if params else name, skill=None if name == "corpus" else 1.0,
                params=params)


def rollout(policy: Policy, task: str, *, preset, seed: int, index: int, embodiment: str):
  """Simulates one rollout of `policy` on `task` (no rendering): a `generate.Simulated`."""
  from hydra0_jax.data.synth import generate

  return generate.simulate_episode(preset, seed, index, embodiment=embodiment, task=task, skill=policy.skill,
                                   policy=policy)


def plan_of(executed):
  """The scripted plan under an executed one (itself when it is not wrapped)."""
  return executed.scripted if isinstance(executed, Executed) else executed


__all__ = ["DEFAULT_POLICIES", "EVAL_TASKS", "Executed", "Policy", "get", "ou_path", "rollout", "plan_of"]
