"""YOLACT anchors (priors) for P3..P7 as a static NumPy array.

Anchors are centre form `(cx, cy, w, h)` normalised to the network input. Their order is the order
in which the prediction heads flatten their outputs: level (P3..P7), row, column, aspect ratio.
"""

from __future__ import annotations

import numpy as np

SIZE_RULES = ('max_size', 'min_side')   # values of model.anchors.size_rule (see make_anchors)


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

  `model_cfg.anchors` gives one scale s per level (pixels of a `reference_size` square input) and
  the aspect ratios r: an anchor is s sqrt(r) wide and s / sqrt(r) tall in those pixels, or, with
  `square_quirk` (YOLACT's `use_square_anchors`), a square of side s sqrt(r). `size_rule` maps
  them onto the input:
  - 'max_size' (YOLACT): divided by `reference_size` on both axes, as YOLACT divides by its
    `max_size`; on a non-square input the anchors stretch with it, like the frame YOLACT squashes
    into a square.
  - 'min_side': scaled by min(height, width) / reference_size into input pixels, so a square
    anchor stays square in the pixels of a non-square input.
  The two agree on a square input of any size. Centres are the level's cell centres.
  """
  acfg = model_cfg.anchors
  scales = tuple(acfg.scales)
  ratios = np.asarray(acfg.aspect_ratios, np.float64)
  if len(scales) != 5:
    raise ValueError(f'anchors.py: anchors.scales needs one scale per level P3..P7, got {scales}')
  if ratios.size == 0 or np.any(ratios <= 0):
    raise ValueError(f'anchors.py: anchors.aspect_ratios must be positive, got {tuple(ratios)}')
  if acfg.size_rule == 'max_size':
    unit_w = unit_h = float(acfg.reference_size)                  # reference px per unit of input
  elif acfg.size_rule == 'min_side':
    to_input = min(height, width) / float(acfg.reference_size)    # input px per reference px
    unit_w, unit_h = width / to_input, height / to_input
  else:
    raise ValueError(f"anchors.py: model.anchors.size_rule must be one of {SIZE_RULES}, got "
                     f"{acfg.size_rule!r}")
  per_level = []
  for (h_l, w_l), scale in zip(level_shapes(height, width), scales):
    extent_w = scale * np.sqrt(ratios)                            # [R], reference px
    extent_h = extent_w if acfg.square_quirk else scale / np.sqrt(ratios)
    cy, cx = np.meshgrid((np.arange(h_l) + 0.5) / h_l, (np.arange(w_l) + 0.5) / w_l,
                         indexing='ij')                           # [h_l, w_l]
    shape = (h_l, w_l, ratios.size)
    per_level.append(np.stack([
        np.broadcast_to(cx[..., None], shape),
        np.broadcast_to(cy[..., None], shape),
        np.broadcast_to(extent_w / unit_w, shape),
        np.broadcast_to(extent_h / unit_h, shape),
    ], axis=-1).reshape(-1, 4))
  return np.concatenate(per_level).astype(np.float32)
