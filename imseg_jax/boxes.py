"""Box utilities: form conversions, overlaps, SSD box coding and YOLACT's anchor matching.

Boxes are normalised corner form `(x1, y1, x2, y2)` unless a name says otherwise; anchors are
centre form `(cx, cy, w, h)`. Every function is pure jnp, jit-compatible with static shapes; the
per-image functions (`match`) are meant to be vmapped over the batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

VARIANCES = (0.1, 0.2)
# Smallest width/height used in divisions and logarithms (normalised units).
_EPS = 1e-6
# Largest log-scale change `decode` applies (log(1000 / 16), a ratio of 62.5): exp stays finite.
_MAX_LOG_SCALE = 4.135166556742356


def center_to_corner(boxes: jax.Array) -> jax.Array:
  """`(cx, cy, w, h)` -> `(x1, y1, x2, y2)`, any leading shape."""
  center, size = boxes[..., :2], boxes[..., 2:]
  return jnp.concatenate([center - size / 2, center + size / 2], axis=-1)


def corner_to_center(boxes: jax.Array) -> jax.Array:
  """`(x1, y1, x2, y2)` -> `(cx, cy, w, h)`, any leading shape."""
  low, high = boxes[..., :2], boxes[..., 2:]
  return jnp.concatenate([(low + high) / 2, high - low], axis=-1)


def box_area(boxes: jax.Array) -> jax.Array:
  """Area of corner boxes; inverted boxes count as empty. [...]"""
  size = jnp.maximum(boxes[..., 2:] - boxes[..., :2], 0.0)
  return size[..., 0] * size[..., 1]


def _intersection(a: jax.Array, b: jax.Array) -> jax.Array:
  low = jnp.maximum(a[:, None, :2], b[None, :, :2])    # [N, M, 2]
  high = jnp.minimum(a[:, None, 2:], b[None, :, 2:])   # [N, M, 2]
  size = jnp.maximum(high - low, 0.0)
  return size[..., 0] * size[..., 1]                   # [N, M]


def iou_matrix(a: jax.Array, b: jax.Array) -> jax.Array:
  """Intersection over union of corner boxes a [N, 4] and b [M, 4] -> [N, M]; 0 for empty pairs."""
  inter = _intersection(a, b)
  union = box_area(a)[:, None] + box_area(b)[None, :] - inter
  return inter / jnp.maximum(union, _EPS * _EPS)


def ioa_matrix(a: jax.Array, b: jax.Array) -> jax.Array:
  """Intersection over the area of the *second* argument: a [N, 4], b [M, 4] -> [N, M].

  `ioa_matrix(crowd_boxes, anchors)[i, j]` is the fraction of anchor j that lies inside crowd i.
  """
  return _intersection(a, b) / jnp.maximum(box_area(b)[None, :], _EPS * _EPS)


def encode(gt_boxes: jax.Array, anchors: jax.Array, variances=VARIANCES) -> jax.Array:
  """SSD coding of corner GT boxes [..., 4] against centre anchors [..., 4] -> deltas [..., 4].

  t_xy = (g_c - a_c) / (v0 a_wh), t_wh = log(g_wh / a_wh) / v1; a zero-size GT box is widened to
  `_EPS` so the log stays finite.
  """
  gt = corner_to_center(gt_boxes)
  anchor_size = jnp.maximum(anchors[..., 2:], _EPS)
  t_xy = (gt[..., :2] - anchors[..., :2]) / (variances[0] * anchor_size)
  t_wh = jnp.log(jnp.maximum(gt[..., 2:], _EPS) / anchor_size) / variances[1]
  return jnp.concatenate([t_xy, t_wh], axis=-1)


def decode(deltas: jax.Array, anchors: jax.Array, variances=VARIANCES) -> jax.Array:
  """Inverse of `encode`: deltas [..., 4] and centre anchors [..., 4] -> corner boxes [..., 4].

  The log-scale change is clamped to `_MAX_LOG_SCALE` so huge deltas give large, finite boxes.
  """
  center = anchors[..., :2] + deltas[..., :2] * variances[0] * anchors[..., 2:]
  log_scale = jnp.minimum(deltas[..., 2:] * variances[1], _MAX_LOG_SCALE)
  size = anchors[..., 2:] * jnp.exp(log_scale)
  return center_to_corner(jnp.concatenate([center, size], axis=-1))


def clip_boxes(boxes: jax.Array) -> jax.Array:
  """Clips normalised corner boxes to the image, [0, 1]."""
  return jnp.clip(boxes, 0.0, 1.0)


def match(anchors: jax.Array, gt_boxes: jax.Array, gt_valid: jax.Array, gt_crowd: jax.Array,
          pos_iou: float = 0.5, neg_iou: float = 0.4, crowd_ioa: float = 0.7):
  """YOLACT's anchor matching for one image.

  Args:
    anchors: [A, 4] centre form.
    gt_boxes: [N, 4] corner form (padded).
    gt_valid: [N] bool, real annotation (not padding).
    gt_crowd: [N] bool, crowd region; a valid crowd box is never matched, it only neutralises.
  Returns:
    gt_index [A] int32 (the matched GT; meaningful where state == 1) and state [A] int32:
    1 positive, 0 negative, -1 neutral.

  Every anchor takes the non-crowd valid GT of highest IoU (corner form of the anchor). Then, N
  times, the globally best remaining (gt, anchor) pair is forced: the anchor becomes positive for
  that GT whatever its IoU, and the GT row and anchor column leave the pool; so every valid GT that
  overlaps any anchor at all owns one (a zero-area GT, IoU 0 everywhere, owns none). IoU >= pos_iou
  is positive, < neg_iou negative, in between neutral. A non-positive anchor with IoA (fraction of
  the anchor inside the box) > crowd_ioa against a valid crowd box becomes neutral.
  """
  num_gt = gt_boxes.shape[0]
  if num_gt == 0:
    zeros = jnp.zeros(anchors.shape[0], jnp.int32)
    return zeros, zeros
  anchor_boxes = center_to_corner(anchors)                             # [A, 4]
  matchable = gt_valid & ~gt_crowd                                     # [N]
  overlaps = jnp.where(matchable[:, None], iou_matrix(gt_boxes, anchor_boxes), -1.0)  # [N, A]
  best_iou = overlaps.max(axis=0)                                      # [A]
  gt_index = overlaps.argmax(axis=0).astype(jnp.int32)                 # [A]

  # Forced assignment. Before the t-th pick only t - 1 anchors are taken, so the best free anchor
  # of every GT is among its N best: the loop works on those [N, N] candidates.
  num_candidates = min(num_gt, anchors.shape[0])
  cand_iou, cand_anchor = jax.lax.top_k(overlaps, num_candidates)      # [N, N]

  def force_one(step, carry):
    best_iou, gt_index, gt_free, taken = carry
    anchor_free = ~(cand_anchor[:, :, None] == taken[None, None, :]).any(axis=-1)  # [N, N]
    pool = jnp.where(gt_free[:, None] & anchor_free, cand_iou, -1.0)
    flat = jnp.argmax(pool)
    gt, rank = flat // num_candidates, flat % num_candidates
    anchor = cand_anchor[gt, rank]
    take = pool[gt, rank] > 0.0
    best_iou = best_iou.at[anchor].set(jnp.where(take, 2.0, best_iou[anchor]))
    gt_index = gt_index.at[anchor].set(jnp.where(take, gt.astype(jnp.int32), gt_index[anchor]))
    gt_free = gt_free.at[gt].set(gt_free[gt] & ~take)
    taken = taken.at[step].set(jnp.where(take, anchor, -1))
    return best_iou, gt_index, gt_free, taken

  init = (best_iou, gt_index, matchable, jnp.full(num_gt, -1, cand_anchor.dtype))
  best_iou, gt_index, _, _ = jax.lax.fori_loop(0, num_gt, force_one, init)

  state = jnp.where(best_iou >= pos_iou, 1, jnp.where(best_iou < neg_iou, 0, -1))
  crowd = gt_valid & gt_crowd
  crowd_cover = jnp.where(crowd[:, None], ioa_matrix(gt_boxes, anchor_boxes), 0.0).max(axis=0)
  state = jnp.where((state != 1) & (crowd_cover > crowd_ioa), -1, state)
  return gt_index, state.astype(jnp.int32)
