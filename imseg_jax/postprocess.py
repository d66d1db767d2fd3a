"""Detections from head outputs: decode, score threshold, Fast NMS, top detections, fixed shapes.

YOLACT's inference order (its `Detect`): softmax scores; the *candidates* are the anchors whose best
foreground score exceeds `score_threshold`; per class, the top `nms_top_k` candidates by that
class's score go through Fast NMS (a candidate is dropped when its IoU with a higher-scored
candidate of the class exceeds `nms_iou`, even if that one is itself dropped), whatever their score
for the class; then all classes are merged and the best `max_detections` kept. So a candidate can
also be detected, with a score under the threshold, in a class it is unlikely to be;
`eval.second_threshold` drops those after NMS (YOLACT's own, default-off option). NMS and the mask
crop see the decoded boxes as they are; only the returned boxes are clipped to the image. The
class-agnostic variant (the motion head, one class) runs one Fast NMS over every candidate's best
foreground score. Everything is vmapped over images (and classes); padding is marked invalid.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from imseg_jax import boxes as box_lib
from imseg_jax import masks as mask_lib


def fast_nms_keep(boxes: jax.Array, candidates: jax.Array, iou_threshold: float) -> jax.Array:
  """Fast NMS over boxes [k, 4] sorted by descending score: -> keep [k] bool.

  Box j is kept if it is a candidate and no candidate i < j has IoU(i, j) > iou_threshold.
  """
  iou = jnp.triu(box_lib.iou_matrix(boxes, boxes), k=1)                # [k, k], i < j only
  iou = jnp.where(candidates[:, None], iou, 0.0)
  return candidates & (iou.max(axis=0) <= iou_threshold)


def _nms_one_class(boxes, scores, candidates, eval_cfg):
  """Fast NMS of one class over the top nms_top_k candidates [A] by scores [A].

  -> (scores [k], anchor index [k], keep [k]); non-candidates rank last and are never kept.
  """
  top_k = min(eval_cfg.nms_top_k, scores.shape[0])
  top_scores, index = jax.lax.top_k(jnp.where(candidates, scores, -jnp.inf), top_k)
  keep = fast_nms_keep(boxes[index], candidates[index], eval_cfg.nms_iou)
  if eval_cfg.second_threshold:
    keep = keep & (top_scores > eval_cfg.score_threshold)
  return top_scores, index, keep


def _detect_image(box_deltas, class_logits, mask_coeffs, prototypes, anchors, eval_cfg,
                  class_agnostic):
  """Detections of one image; see `detect`."""
  boxes = box_lib.decode(box_deltas, anchors)                          # [A, 4], not clipped
  scores = jax.nn.softmax(class_logits.astype(jnp.float32), axis=-1)[:, 1:]  # [A, C]
  best = scores.max(axis=1)                                            # [A]
  candidates = best > eval_cfg.score_threshold                         # [A]
  if class_agnostic:
    top_scores, index, keep = _nms_one_class(boxes, best, candidates, eval_cfg)  # [k]
    classes = scores.argmax(axis=1)[index] + 1
  else:
    top_scores, index, keep = jax.vmap(_nms_one_class, in_axes=(None, 1, None, None))(
        boxes, scores, candidates, eval_cfg)                           # [C, k]
    classes = jnp.broadcast_to(jnp.arange(1, scores.shape[1] + 1)[:, None], index.shape)
  ranked = jnp.where(keep, top_scores, -jnp.inf).reshape(-1)           # [C*k]
  index, classes = index.reshape(-1), classes.reshape(-1)
  num_det = eval_cfg.max_detections
  short = max(num_det - ranked.shape[0], 0)
  ranked = jnp.pad(ranked, (0, short), constant_values=-jnp.inf)
  index, classes = jnp.pad(index, (0, short)), jnp.pad(classes, (0, short))
  det_scores, pick = jax.lax.top_k(ranked, num_det)                    # [D]
  valid = jnp.isfinite(det_scores)
  anchor = index[pick]
  det_boxes = jnp.where(valid[:, None], boxes[anchor], 0.0)
  det_coeffs = jnp.where(valid[:, None], mask_coeffs[anchor], 0.0)
  masks = mask_lib.detection_masks(prototypes, det_coeffs, det_boxes)   # [D, Hp, Wp]
  return {
      'boxes': box_lib.clip_boxes(det_boxes),
      'scores': jnp.where(valid, det_scores, 0.0),
      'classes': jnp.where(valid, classes[pick], 0).astype(jnp.int32),
      'coeffs': det_coeffs,
      'masks': jnp.where(valid[:, None, None], masks, 0.0),
      'valid': valid,
  }


def detect(head_out, prototypes, anchors, eval_cfg, class_agnostic: bool) -> dict:
  """Fixed-shape detections of one head for a batch.

  head_out: {'box_deltas' [B, A, 4], 'class_logits' [B, A, C+1], 'mask_coeffs' [B, A, K], ...};
  prototypes [B, Hp, Wp, K]; anchors [A, 4] centre form; eval_cfg: `config.eval`.
  Returns, with D = eval_cfg.max_detections and detections sorted by descending score:
  boxes [B, D, 4] (decoded, then clipped to the image, normalised corner), scores [B, D], classes
  [B, D] int32 (1..C, 0 on padding), coeffs [B, D, K], masks [B, D, Hp, Wp] (soft masks at
  prototype resolution cropped with the unclipped box, 1 px padding: `masks.detection_masks`;
  `masks.image_masks` resizes and thresholds them), valid [B, D] bool. Padding entries are zero.
  """
  detect_image = functools.partial(_detect_image, anchors=jnp.asarray(anchors, jnp.float32),
                                   eval_cfg=eval_cfg, class_agnostic=class_agnostic)
  return jax.vmap(detect_image)(head_out['box_deltas'], head_out['class_logits'],
                                head_out['mask_coeffs'], prototypes)
