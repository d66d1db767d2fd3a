"""Instance masks from prototypes and coefficients: assembly, box crop, resize, threshold.

All functions work on one image (vmap them over the batch) and are pure jnp with static shapes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def mask_logits(prototypes: jax.Array, coeffs: jax.Array) -> jax.Array:
  """Linear combination P @ c^T: prototypes [Hp, Wp, K], coeffs [D, K] -> logits [D, Hp, Wp]."""
  return jnp.einsum('hwk,dk->dhw', prototypes, coeffs)


def assemble_masks(prototypes: jax.Array, coeffs: jax.Array) -> jax.Array:
  """sigmoid(P @ c^T): prototypes [Hp, Wp, K], coeffs [D, K] -> soft masks [D, Hp, Wp]."""
  return jax.nn.sigmoid(mask_logits(prototypes, coeffs))


def box_window(boxes: jax.Array, height: int, width: int, padding: int = 1) -> jax.Array:
  """Pixels of an H x W grid inside each normalised corner box grown by `padding` pixels.

  boxes [D, 4] -> bool [D, H, W]. YOLACT's crop rule: with x1 <= x2 after sorting, column j is
  inside when x1 W - padding <= j < x2 W + padding, compared as floats (YOLACT also clamps the
  bounds to [0, W], which changes no column of the grid); rows likewise. A fractional edge keeps
  the pixel it cuts and `padding` more beyond it: with padding 1, x1 W = 2.7 and x2 W = 6.3 keep
  columns 2..7.
  """
  x1 = jnp.minimum(boxes[:, 0], boxes[:, 2]) * width
  x2 = jnp.maximum(boxes[:, 0], boxes[:, 2]) * width
  y1 = jnp.minimum(boxes[:, 1], boxes[:, 3]) * height
  y2 = jnp.maximum(boxes[:, 1], boxes[:, 3]) * height
  cols = jnp.arange(width, dtype=x1.dtype)[None, :]                     # [1, W]
  rows = jnp.arange(height, dtype=y1.dtype)[None, :]                    # [1, H]
  in_cols = (cols >= (x1 - padding)[:, None]) & (cols < (x2 + padding)[:, None])
  in_rows = (rows >= (y1 - padding)[:, None]) & (rows < (y2 + padding)[:, None])
  return in_rows[:, :, None] & in_cols[:, None, :]                      # [D, H, W]


def crop_masks(masks: jax.Array, boxes: jax.Array, padding: int = 1) -> jax.Array:
  """Zeroes masks [D, H, W] outside their boxes [D, 4] (normalised corner) grown by `padding` px."""
  window = box_window(boxes, masks.shape[1], masks.shape[2], padding)
  return jnp.where(window, masks, jnp.zeros((), masks.dtype))


def _linear_taps(size_in: int, size_out: int):
  """Source pixels and weight of the upper one for a half-pixel linear resize along one axis."""
  position = np.clip((np.arange(size_out) + 0.5) * size_in / size_out - 0.5, 0, size_in - 1)
  low = np.floor(position).astype(np.int32)
  high = np.minimum(low + 1, size_in - 1)
  return low, high, (position - low).astype(np.float32)


def resize_masks(masks, out_hw):
  """Bilinear resize (half-pixel centres, no antialiasing) of masks [D, H, W] -> float [D, oh, ow].

  The same values as `jax.image.resize(..., 'bilinear', antialias=False)`, computed from the two
  source pixels of each output pixel instead of dense resampling matrices (550 <-> 138 px at a
  fraction of the cost). Takes a jax or a NumPy array and returns the same kind, with the same
  float32 values: the input pipeline downsamples the training masks on the host with it, and the
  losses, given masks already at their size, leave them as they are (a resize to the same size is
  the identity).
  """
  out_h, out_w = out_hw
  if tuple(masks.shape[1:]) == (out_h, out_w):
    return masks.astype(jnp.float32)
  low, high, weight = _linear_taps(masks.shape[1], out_h)
  masks = (masks[:, low].astype(jnp.float32) * (1 - weight)[:, None]
           + masks[:, high].astype(jnp.float32) * weight[:, None])        # [D, oh, W]
  low, high, weight = _linear_taps(masks.shape[2], out_w)
  return masks[:, :, low] * (1 - weight) + masks[:, :, high] * weight             # [D, oh, ow]


def binarize(masks: jax.Array, threshold: float = 0.5) -> jax.Array:
  """Hard masks: value > threshold -> bool, same shape."""
  return masks > threshold


def detection_masks(prototypes: jax.Array, coeffs: jax.Array, boxes: jax.Array) -> jax.Array:
  """Soft masks of one image's detections at prototype resolution (docs/reference.md §4).

  prototypes [Hp, Wp, K], coeffs [D, K], predicted corner boxes [D, 4] -> [D, Hp, Wp]:
  sigmoid(P @ c^T) cropped with the box (1 px padding). `image_masks` makes the final masks.
  """
  return crop_masks(assemble_masks(prototypes, coeffs), boxes, padding=1)


def image_masks(masks: jax.Array, out_hw, threshold: float = 0.5) -> jax.Array:
  """Hard masks at `out_hw`: masks [D, H, W] (soft, or binary GT) bilinearly resized, thresholded.

  Returns bool [D, oh, ow].
  """
  return binarize(resize_masks(masks, out_hw), threshold)
