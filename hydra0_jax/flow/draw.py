"""Drawing action flow for people: tracks over frames with fading trails, heat maps of the presence gate.

Host-side numpy + OpenCV; used by the flow demo and, later, by the training samples laid out like the
paper's qualitative figures (rows: action-flow overlay, generated, ground truth).
"""

from __future__ import annotations

import cv2
import numpy as np

from hydra0_jax.flow.tracks import EMBODIMENT, OBJECT, SCENE

# RGB per category: embodiment orange, object cyan, scene light grey.
CATEGORY_RGB = {EMBODIMENT: (255, 140, 0), OBJECT: (0, 200, 255), SCENE: (200, 200, 200)}


def draw_tracks(frames, tracks, visible, category, *, trail: int = 8, radius: int = 2,
                max_points: int | None = 256) -> np.ndarray:
  """Overlays tracks on frames[T,H,W,3] uint8: a dot at the current position and a trail of the last
  `trail` frames whose opacity fades with age, coloured by category. Padding and invisible samples are
  not drawn; a trail segment is drawn only where both of its ends are visible."""
  frames = np.asarray(frames)
  tracks, visible, category = np.asarray(tracks), np.asarray(visible, bool), np.asarray(category)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
    raise ValueError(f"frames: expected uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
  if tracks.shape[:1] != frames.shape[:1]:
    raise ValueError(f"tracks: expected T = {frames.shape[0]} frames, got {tracks.shape[0]}")
  index = np.flatnonzero(category >= 0)
  if max_points is not None and index.size > max_points:
    index = index[np.linspace(0, index.size - 1, max_points).astype(int)]
  out = frames.copy()
  # Subpixel drawing: OpenCV takes fixed-point coordinates with `shift` fractional bits. Our pixel
  # (i, j) is centred at (j + 0.5, i + 0.5) while OpenCV's is at (j, i), hence the -0.5.
  shift = 4
  scale = 1 << shift
  to_cv = lambda p: tuple(int(round((c - 0.5) * scale)) for c in p)  # noqa: E731
  for t in range(frames.shape[0]):
    canvas = out[t]
    for age in range(min(trail, t), 0, -1):
      layer = canvas.copy()
      a, b = t - age, t - age + 1
      for n in index:
        if visible[a, n] and visible[b, n]:
          cv2.line(layer, to_cv(tracks[a, n]), to_cv(tracks[b, n]), CATEGORY_RGB.get(int(category[n]), (255, 255, 255)),
                   1, cv2.LINE_AA, shift)
      alpha = 0.85 * (1.0 - age / (trail + 1))
      canvas[:] = cv2.addWeighted(layer, alpha, canvas, 1.0 - alpha, 0.0)
    for n in index:
      if visible[t, n]:
        cv2.circle(canvas, to_cv(tracks[t, n]), radius * scale, CATEGORY_RGB.get(int(category[n]), (255, 255, 255)),
                   -1, cv2.LINE_AA, shift)
  return out


def heatmap(values, size: tuple[int, int], *, vmax: float = 1.0) -> np.ndarray:
  """values[T,h,w] in [0, vmax] -> uint8 RGB [T,H,W,3] (inferno colour map, nearest upsampling so that
  latent cells stay visible as blocks). size = (W, H)."""
  values = np.clip(np.asarray(values, np.float32) / vmax, 0.0, 1.0)
  out = []
  for v in values:
    gray = (v * 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(gray, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)
    out.append(cv2.resize(rgb, size, interpolation=cv2.INTER_NEAREST))
  return np.stack(out)


def features_to_rgb(features, size: tuple[int, int], *, lo: float = -1.0, hi: float = 1.0) -> np.ndarray:
  """features[T,h,w,3] (e.g. a propagated RGB stand-in latent) -> uint8 [T,H,W,3], nearest upsampling."""
  features = np.clip((np.asarray(features, np.float32) - lo) / (hi - lo), 0.0, 1.0)
  return np.stack([cv2.resize((f * 255).astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) for f in features])


# Captions: text height (cap height) ~ 1/10 of the frame height, never below LABEL_MIN_PX, so a 64-pixel
# frame keeps most of its content and a 480p one still shows a readable label.
LABEL_HEIGHT = 0.1
LABEL_MIN_PX = 7
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def label_layout(text: str, height: int, width: int):
  """(text, font scale, thickness, (x, y) baseline origin) of a caption scaled to a height x width frame:
  truncated with "..." where it is wider than the frame less its margins; None where not even "..." fits."""
  cap = max(LABEL_MIN_PX, LABEL_HEIGHT * height)
  scale = cap / cv2.getTextSize("A", _FONT, 1.0, 1)[0][1]
  thickness = max(1, int(round(scale)))
  margin = max(2, int(round(0.03 * height)))
  room = width - 2 * margin - 2  # the outline adds a pixel on each side
  fits = lambda t: cv2.getTextSize(t, _FONT, scale, thickness)[0][0] <= room  # noqa: E731
  shown = text
  while shown and not fits(shown if shown == text else shown + "..."):
    shown = shown[:-1].rstrip()
  shown = shown if shown == text else (shown + "..." if shown else "")  # "..." alone says nothing
  if not shown or not fits(shown):
    return None
  return shown, scale, thickness, (margin + 1, margin + int(round(cap)) + 1)


def label(frames, text: str) -> np.ndarray:
  """Writes a caption in the top-left corner of every frame [T, H, W, 3]: white with a dark outline, its
  size scaled to the frame (`label_layout`: ~1/10 of the height, truncated with "..." to the width)."""
  out = np.asarray(frames).copy()
  layout = label_layout(str(text), out.shape[1], out.shape[2]) if out.ndim == 4 else None
  if layout is None:
    return out
  shown, scale, thickness, origin = layout
  for f in out:
    cv2.putText(f, shown, origin, _FONT, scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
    cv2.putText(f, shown, origin, _FONT, scale, (255, 255, 255), thickness, cv2.LINE_AA)
  return out
