"""YOLACT anchors (priors) for P3..P7 as a static NumPy array.

Anchors are centre form `(cx, cy, w, h)` normalised to the network input. Their order is the order
in which the prediction heads flatten their outputs: level (P3..P7), row, column, aspect ratio.
"""

from __future__ import annotations

import numpy as np


def level_shapes(height: int, width: int, num_levels: int = 5) -> list[tuple[int, int]]:
  """Sizes of P3..P7 for an input: iterated ceil halving, as every stride-2 layer does."""
  if height < 1 or width < 1:
    raise ValueError(f'anchors.py: input size must be positive, got {height}x{width}')
  shapes = []
  h, w = height, width
  for level in range(1, 3 + num_levels):
    h, w = -(-h // 2), -(-w // 2)
    if level >= 3:
      shapes.append((h, w))
  return shapes


def make_anchors(model_cfg, height: int, width: int) -> np.ndarray:
  """Anchors for an input of `height` x `width`; [A, 4] float32, centre form, normalised.

  One scale per level (`model_cfg.anchors.scales`, pixels at `reference_size`, rescaled with
  min(height, width)) and every aspect ratio ar: w = s sqrt(ar) / width, h = s / sqrt(ar) / height.
  With `square_quirk` the height is set to the width, as in the original YOLACT code.
  """
  acfg = model_cfg.anchors
  scales = tuple(acfg.scales)
  ratios = np.asarray(acfg.aspect_ratios, np.float64)
  if len(scales) != 5:
    raise ValueError(f'anchors.py: anchors.scales needs one scale per level P3..P7, got {scales}')
  if ratios.size == 0 or np.any(ratios <= 0):
    raise ValueError(f'anchors.py: anchors.aspect_ratios must be positive, got {tuple(ratios)}')
  pixel_factor = min(height, width) / float(acfg.reference_size)
  per_level = []
  for (h_l, w_l), scale in zip(level_shapes(height, width), scales):
    size = scale * pixel_factor                                   # px at this input size
    aw = size * np.sqrt(ratios) / width                           # [R]
    ah = aw if acfg.square_quirk else size / np.sqrt(ratios) / height
    cy, cx = np.meshgrid((np.arange(h_l) + 0.5) / h_l, (np.arange(w_l) + 0.5) / w_l,
                         indexing='ij')                           # [h_l, w_l]
    shape = (h_l, w_l, ratios.size)
    per_level.append(np.stack([
        np.broadcast_to(cx[..., None], shape),
        np.broadcast_to(cy[..., None], shape),
        np.broadcast_to(aw, shape),
        np.broadcast_to(ah, shape),
    ], axis=-1).reshape(-1, 4))
  return np.concatenate(per_level).astype(np.float32)
