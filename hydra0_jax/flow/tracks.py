"""The action-flow pytree (paper §2.1): image-plane tracks of points with visibility and a category.

`F = {tau_n}`, `tau_n = {(x_{n,t}, m_{n,t})}`: `tracks[T, N, 2]` pixels `(u, v)`, `visible[T, N]`, and
`category[N]` (0 scene, 1 embodiment, 2 object, -1 padding). Pixel and normalised coordinates follow
architecture.md §3: `(u, v)` continuous with the origin at the image's top-left corner, pixel `(i, j)` centred at
`(j + 0.5, i + 0.5)`; normalised coordinates divide by half the short edge around the image centre.

N is a fixed maximum so that everything jits; padded slots have category -1 and are never visible.
Validation (`ActionFlow.create`, `validate_flow`) runs on the host at public boundaries only.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

SCENE, EMBODIMENT, OBJECT = 0, 1, 2
PADDING = -1
CATEGORY_NAMES = {PADDING: "padding", SCENE: "scene", EMBODIMENT: "embodiment", OBJECT: "object"}


@struct.dataclass
class ActionFlow:
  """Tracks of N points over T frames in one camera, plus the image size they are expressed in."""

  tracks: jax.Array  # [T, N, 2] float32 pixels (u, v)
  visible: jax.Array  # [T, N] bool
  category: jax.Array  # [N] int8
  width: int = struct.field(pytree_node=False, default=0)
  height: int = struct.field(pytree_node=False, default=0)

  @classmethod
  def create(cls, tracks, visible, category, *, width: int, height: int, name: str = "flow") -> "ActionFlow":
    """Validates on the host and builds the pytree. Padded slots (category -1) are forced invisible."""
    tracks = np.asarray(tracks)
    visible = np.asarray(visible)
    category = np.asarray(category)
    validate_flow(tracks, visible, category, width=width, height=height, name=name)
    visible = visible & (category >= 0)[None, :]
    return cls(
        tracks=jnp.asarray(tracks, jnp.float32),
        visible=jnp.asarray(visible, bool),
        category=jnp.asarray(category, jnp.int8),
        width=int(width),
        height=int(height),
    )

  @property
  def num_frames(self) -> int:
    return self.tracks.shape[-3]

  @property
  def num_points(self) -> int:
    return self.tracks.shape[-2]

  @property
  def valid(self) -> jax.Array:
    """[N] bool: slots that hold a real track (not padding)."""
    return self.category >= 0

  def normalized(self) -> jax.Array:
    """Tracks in the isotropic normalised coordinates of architecture.md §3."""
    return to_normalized(self.tracks, self.width, self.height)

  def select(self, keep) -> "ActionFlow":
    """Marks slots outside `keep[N]` as padding (shape-preserving, so it jits)."""
    keep = jnp.asarray(keep, bool) & self.valid
    return self.replace(
        visible=self.visible & keep[..., None, :],
        category=jnp.where(keep, self.category, jnp.int8(PADDING)),
    )


def to_normalized(uv, width: int, height: int):
  """Pixels (u, v) -> `((2u - W) / S, (2v - H) / S)` with S = min(W, H) (architecture.md §3, ATI's convention)."""
  short = float(min(width, height))
  size = jnp.asarray([width, height], jnp.float32)
  return (2.0 * uv - size) / short


def from_normalized(xy, width: int, height: int):
  """Inverse of `to_normalized`."""
  short = float(min(width, height))
  size = jnp.asarray([width, height], jnp.float32)
  return (xy * short + size) / 2.0


def inside_image(uv, width: int, height: int):
  """[...] bool: the continuous point lies in [0, W) x [0, H)."""
  u, v = uv[..., 0], uv[..., 1]
  return (u >= 0) & (u < width) & (v >= 0) & (v < height)


def pad_flow(flow: ActionFlow, num_points: int) -> ActionFlow:
  """Pads (never truncates) to a fixed maximum N with invisible padding slots."""
  n = flow.num_points
  if num_points < n:
    raise ValueError(f"pad_flow: num_points must be >= the flow's N; expected >= {n}, got {num_points}")
  extra = num_points - n
  return flow.replace(
      tracks=jnp.pad(flow.tracks, ((0, 0), (0, extra), (0, 0))),
      visible=jnp.pad(flow.visible, ((0, 0), (0, extra))),
      category=jnp.pad(flow.category, (0, extra), constant_values=PADDING),
  )


def concat_flows(*flows: ActionFlow) -> ActionFlow:
  """Concatenates flows of the same camera and length along N (e.g. egomotion + interaction tracks)."""
  if not flows:
    raise ValueError("concat_flows: expected at least one flow, got none")
  first = flows[0]
  for i, f in enumerate(flows[1:], 1):
    if (f.width, f.height) != (first.width, first.height):
      raise ValueError(
          f"concat_flows: flows[{i}] image size expected {first.width}x{first.height}, got {f.width}x{f.height}")
    if f.num_frames != first.num_frames:
      raise ValueError(f"concat_flows: flows[{i}] T expected {first.num_frames}, got {f.num_frames}")
  return first.replace(
      tracks=jnp.concatenate([f.tracks for f in flows], axis=-2),
      visible=jnp.concatenate([f.visible for f in flows], axis=-1),
      category=jnp.concatenate([f.category for f in flows], axis=-1),
  )


def _describe(x: Any) -> str:
  return f"shape {tuple(np.shape(x))} dtype {np.asarray(x).dtype}"


def validate_flow(tracks, visible, category, *, width: int | None = None, height: int | None = None,
                  name: str = "flow") -> None:
  """Raises ValueError naming the field, the expected and the actual value. Host-side (numpy) only."""
  tracks, visible, category = np.asarray(tracks), np.asarray(visible), np.asarray(category)
  if tracks.ndim != 3 or tracks.shape[-1] != 2:
    raise ValueError(f"{name}.tracks: expected shape [T, N, 2], got {_describe(tracks)}")
  if not np.issubdtype(tracks.dtype, np.floating):
    raise ValueError(f"{name}.tracks: expected a floating dtype, got {tracks.dtype}")
  t, n, _ = tracks.shape
  if t < 1:
    raise ValueError(f"{name}.tracks: expected T >= 1 frames, got T = {t}")
  if visible.shape != (t, n):
    raise ValueError(f"{name}.visible: expected shape [T, N] = {(t, n)}, got {_describe(visible)}")
  if visible.dtype != np.bool_:
    raise ValueError(f"{name}.visible: expected dtype bool, got {visible.dtype}")
  if category.shape != (n,):
    raise ValueError(f"{name}.category: expected shape [N] = {(n,)}, got {_describe(category)}")
  if not np.issubdtype(category.dtype, np.integer):
    raise ValueError(f"{name}.category: expected an integer dtype (int8), got {category.dtype}")
  bad_cat = (category < PADDING) | (category > OBJECT)
  if bad_cat.any():
    idx = int(np.argmax(bad_cat))
    raise ValueError(
        f"{name}.category: expected values in {{-1 padding, 0 scene, 1 embodiment, 2 object}}, "
        f"got {int(category[idx])} at point {idx}")
  finite = np.isfinite(tracks)
  if not finite.all():
    ti, ni, ci = np.argwhere(~finite)[0]
    raise ValueError(
        f"{name}.tracks: expected finite coordinates, got {tracks[ti, ni, ci]} at frame {ti}, point {ni}")
  if width is not None or height is not None:
    if width is None or height is None or int(width) <= 0 or int(height) <= 0:
      raise ValueError(f"{name}: expected positive width and height, got width={width} height={height}")
