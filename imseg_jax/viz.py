"""Pictures drawn with OpenCV: detection overlays, prototype and coefficient grids, the figure.

Every function takes and returns RGB uint8 arrays. Motion instances are red filled masks labelled
"moving 0.87" under their box; semantic instances are class-coloured outlines labelled "car 0.91"
above their box, "car (moving) 0.91" / "car (static) 0.91" once fused with the motion head, and
motion instances no semantic instance explains are labelled "unknown (moving) 0.87".
"""

from __future__ import annotations

import math

import cv2
import numpy as np

MOTION_COLOR = (230, 30, 30)
# Class outlines, none of them red so they stay distinct from the motion fill.
CLASS_COLORS = ((40, 120, 255), (0, 220, 220), (255, 160, 0), (60, 220, 60), (220, 60, 255),
                (255, 255, 60), (150, 100, 255), (0, 160, 120), (255, 120, 200), (160, 160, 160))
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_WHITE = (255, 255, 255)
_BLACK = (0, 0, 0)


def class_color(label: int) -> tuple[int, int, int]:
  """Outline colour of semantic label `label` (1..C)."""
  return CLASS_COLORS[(int(label) - 1) % len(CLASS_COLORS)]


def _text_scale(height: int, width: int) -> float:
  return max(0.35, min(height, width) / 700.0)


def put_label(image: np.ndarray, text: str, x: int, y: int, color, scale: float,
              below: bool = False) -> None:
  """Draws `text` on a filled box of `color` with its corner at (x, y), kept inside the image."""
  thickness = max(1, int(round(scale * 2)))
  (tw, th), base = cv2.getTextSize(text, _FONT, scale, thickness)
  h, w = image.shape[:2]
  box_h = th + base + 2
  x = int(np.clip(x, 0, max(0, w - tw - 2)))
  top = y if below else y - box_h
  top = int(np.clip(top, 0, max(0, h - box_h)))
  cv2.rectangle(image, (x, top), (x + tw + 2, top + box_h), color, -1)
  luminance = 0.299 * color[0] + 0.587 * color[1] + 0.114 * color[2]
  cv2.putText(image, text, (x + 1, top + th + 1), _FONT, scale,
              _BLACK if luminance > 140 else _WHITE, thickness, cv2.LINE_AA)


def _box_px(box, h: int, w: int) -> tuple[int, int, int, int]:
  x1, y1, x2, y2 = (int(round(v)) for v in box)
  return max(0, x1), max(0, y1), min(w - 1, x2), min(h - 1, y2)


def _fill(image: np.ndarray, mask: np.ndarray, color, alpha: float) -> None:
  """Blends `color` into `image` in place where `mask` [H, W] is set."""
  image[mask] = ((1 - alpha) * image[mask] + alpha * np.array(color, np.float32)).astype(np.uint8)


def overlay(frame_rgb: np.ndarray, dets: dict, class_names=(), fused: dict | None = None,
            alpha: float = 0.45) -> np.ndarray:
  """Draws one frame's detections (all of them: filter by score first).

  Args:
    frame_rgb: uint8 [H, W, 3].
    dets: per head ('motion', 'semantic', either may be absent) a dict with `boxes` [D, 4] corner
      pixels, `scores` [D], `classes` [D] (1..C) and `masks` bool [D, H, W].
    class_names: names of the semantic labels 1..C.
    fused: `fusion.fuse` of the same detections, for "(moving)"/"(static)"/"unknown" labels.
    alpha: opacity of the motion fill.
  """
  image = np.array(frame_rgb, np.uint8, copy=True)
  h, w = image.shape[:2]
  scale = _text_scale(h, w)
  thickness = max(1, int(round(scale * 3)))
  motion, semantic = dets.get('motion'), dets.get('semantic')
  if motion is not None and len(motion['scores']):
    _fill(image, np.any(np.asarray(motion['masks'], bool), axis=0), MOTION_COLOR, alpha)
  if semantic is not None:
    for i, (box, score, label) in enumerate(zip(semantic['boxes'], semantic['scores'],
                                                semantic['classes'])):
      color = class_color(label)
      contours, _ = cv2.findContours(np.asarray(semantic['masks'][i], np.uint8), cv2.RETR_EXTERNAL,
                                     cv2.CHAIN_APPROX_SIMPLE)
      cv2.drawContours(image, contours, -1, color, thickness, cv2.LINE_AA)
      name = class_names[label - 1] if 0 < label <= len(class_names) else f'class {label}'
      if fused is not None:
        name += ' (moving)' if fused['semantic_moving'][i] else ' (static)'
      x1, y1, _, _ = _box_px(box, h, w)
      put_label(image, f'{name} {score:.2f}', x1, y1, color, scale)
  if motion is not None:
    for i, (box, score) in enumerate(zip(motion['boxes'], motion['scores'])):
      x1, y1, x2, y2 = _box_px(box, h, w)
      cv2.rectangle(image, (x1, y1), (x2, y2), MOTION_COLOR, max(1, thickness // 2))
      if fused is None:
        text = f'moving {score:.2f}'
      elif fused['motion_unknown'][i]:
        text = f'unknown (moving) {score:.2f}'
      else:
        continue                                                  # its semantic label says it
      put_label(image, text, x1, y2, MOTION_COLOR, scale, below=True)
  return image


def _grid_shape(k: int, tile_hw: tuple[int, int], cols: int | None) -> tuple[int, int]:
  """Columns and rows of a grid of `k` tiles, roughly square in pixels unless `cols` is given."""
  if cols is None:
    cols = max(1, math.ceil(math.sqrt(k * tile_hw[0] / tile_hw[1])))
  cols = min(cols, k)
  return cols, math.ceil(k / cols)


def _tile(cells: list[np.ndarray], cols: int, gap: int = 2) -> np.ndarray:
  """Tiles equal-size RGB cells row by row on a white background with `gap` pixels between."""
  th, tw = cells[0].shape[:2]
  rows = math.ceil(len(cells) / cols)
  grid = np.full((rows * th + (rows - 1) * gap, cols * tw + (cols - 1) * gap, 3), 255, np.uint8)
  for i, cell in enumerate(cells):
    r, c = divmod(i, cols)
    grid[r * (th + gap):r * (th + gap) + th, c * (tw + gap):c * (tw + gap) + tw] = cell
  return grid


def prototype_tile_hw(prototypes_hw: tuple[int, int], tile: int = 96) -> tuple[int, int]:
  """Size of one grid tile: the prototype's aspect ratio with its longer side `tile` pixels."""
  hp, wp = prototypes_hw
  return (max(1, round(tile * hp / max(hp, wp))), max(1, round(tile * wp / max(hp, wp))))


def prototype_grid(prototypes: np.ndarray, tile: int = 96, cols: int | None = None) -> np.ndarray:
  """Each prototype [Hp, Wp, K] min-max normalised, viridis-coloured, tiled with its index."""
  prototypes = np.asarray(prototypes, np.float32)
  k = prototypes.shape[-1]
  th, tw = prototype_tile_hw(prototypes.shape[:2], tile)
  cols, _ = _grid_shape(k, (th, tw), cols)
  scale = max(0.35, th / 220.0)
  cells = []
  for i in range(k):
    p = prototypes[..., i]
    span = float(p.max() - p.min())
    norm = (p - p.min()) / span if span > 0 else np.zeros_like(p)
    gray = cv2.resize((norm * 255).astype(np.uint8), (tw, th), interpolation=cv2.INTER_LINEAR)
    cell = cv2.cvtColor(cv2.applyColorMap(gray, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
    put_label(cell, str(i), 0, 0, _BLACK, scale, below=True)
    cells.append(cell)
  return _tile(cells, cols)


def diverging_color(value: float, vmax: float = 1.0) -> tuple[int, int, int]:
  """Blue for negative, white for zero, red for positive values (saturating at +-vmax)."""
  t = float(np.clip(value / vmax, -1.0, 1.0)) if vmax > 0 else 0.0
  far = np.array((200, 30, 30) if t > 0 else (30, 60, 200), np.float32)
  return tuple(int(v) for v in np.round((1 - abs(t)) * 255 + abs(t) * far))


def coefficient_grid(coeffs: np.ndarray, tile_hw: tuple[int, int] = (96, 96),
                     cols: int | None = None, vmax: float = 1.0) -> np.ndarray:
  """The coefficients [K] in the prototype grid's layout: diverging colour, index and value."""
  coeffs = np.asarray(coeffs, np.float32).reshape(-1)
  th, tw = tile_hw
  cols, _ = _grid_shape(coeffs.size, (th, tw), cols)
  index_scale = max(0.35, th / 220.0)
  value_scale = max(0.35, min(th, tw) / 160.0)
  thickness = max(1, int(round(value_scale * 2)))
  cells = []
  for i, c in enumerate(coeffs):
    color = diverging_color(c, vmax)
    cell = np.empty((th, tw, 3), np.uint8)
    cell[:] = color
    cv2.rectangle(cell, (0, 0), (tw - 1, th - 1), (170, 170, 170), 1)
    put_label(cell, str(i), 0, 0, _BLACK, index_scale, below=True)
    text = f'{c:+.2f}'
    (text_w, text_h), _ = cv2.getTextSize(text, _FONT, value_scale, thickness)
    ink = _BLACK if abs(c) < 0.6 * vmax else _WHITE
    cv2.putText(cell, text, ((tw - text_w) // 2, (th + text_h) // 2 + th // 8), _FONT, value_scale,
                ink, thickness, cv2.LINE_AA)
    cells.append(cell)
  return _tile(cells, cols)


def _titled(panel: np.ndarray, title: str, height: int, scale: float) -> np.ndarray:
  """Puts `title` above `panel` on white and pads it to `height` pixels."""
  thickness = max(1, int(round(scale * 2)))
  (tw, th), base = cv2.getTextSize(title, _FONT, scale, thickness)
  bar_h = th + base + 12
  width = max(panel.shape[1], tw + 8)
  out = np.full((height, width, 3), 255, np.uint8)
  cv2.putText(out, title, (4, th + 6), _FONT, scale, _BLACK, thickness, cv2.LINE_AA)
  out[bar_h:bar_h + panel.shape[0], :panel.shape[1]] = panel
  return out


def prototype_figure(frame: np.ndarray, prototypes: np.ndarray, motion_coeffs: np.ndarray,
                     semantic_coeffs: np.ndarray | None = None, mask: np.ndarray | None = None,
                     box=None, label: str = '', tile: int = 96) -> np.ndarray:
  """The paper's prototype figure: the frame with one instance, the prototypes, its coefficients.

  Args:
    frame: uint8 [H, W, 3].
    prototypes: [Hp, Wp, K] of that frame.
    motion_coeffs: the instance's motion-head coefficients [K].
    semantic_coeffs: its semantic-head coefficients [K] (None for a motion-only model).
    mask: the instance's mask bool [H, W], drawn in red.
    box: its corner box in pixels.
    label: caption of the instance, e.g. "moving 0.87".
    tile: longer side of one prototype tile in pixels.

  Returns:
    uint8 RGB: panels side by side with titles. Both coefficient grids share one colour scale,
    saturating at the instance's largest absolute coefficient; the values are printed.
  """
  proto = prototype_grid(prototypes, tile)
  tile_hw = prototype_tile_hw(np.asarray(prototypes).shape[:2], tile)
  k = np.asarray(prototypes).shape[-1]
  cols, _ = _grid_shape(k, tile_hw, None)
  grid_h = proto.shape[0]
  h, w = frame.shape[:2]
  zoom = grid_h / h                                               # frame drawn at panel size
  shown = cv2.resize(np.asarray(frame, np.uint8), (max(1, round(w * zoom)), grid_h),
                     interpolation=cv2.INTER_AREA if zoom < 1 else cv2.INTER_LINEAR)
  if mask is not None:
    _fill(shown, cv2.resize(np.asarray(mask, np.uint8), shown.shape[1::-1],
                            interpolation=cv2.INTER_NEAREST) > 0, MOTION_COLOR, 0.45)
  if box is not None:
    x1, y1, x2, y2 = _box_px(np.asarray(box, np.float64) * zoom, *shown.shape[:2])
    scale = _text_scale(*shown.shape[:2])
    cv2.rectangle(shown, (x1, y1), (x2, y2), MOTION_COLOR, max(1, round(scale * 3)))
    if label:
      put_label(shown, label, x1, y1, MOTION_COLOR, scale)
  coeffs = [np.asarray(c, np.float32) for c in (motion_coeffs, semantic_coeffs) if c is not None]
  vmax = max(float(np.abs(c).max(initial=0.0)) for c in coeffs) or 1.0
  panels = [(shown, 'input frame'), (proto, f'prototypes (k={k})'),
            (coefficient_grid(motion_coeffs, tile_hw, cols, vmax), 'motion coefficients')]
  if semantic_coeffs is not None:
    panels.append((coefficient_grid(semantic_coeffs, tile_hw, cols, vmax),
                   'semantic coefficients'))
  scale = max(0.5, grid_h / 500.0)
  height = grid_h + 60
  titled = [_titled(p, t, height, scale) for p, t in panels]
  gap = np.full((height, 16, 3), 255, np.uint8)
  parts = [titled[0]]
  for p in titled[1:]:
    parts += [gap, p]
  return np.concatenate(parts, axis=1)
