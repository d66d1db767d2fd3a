"""Detections against YOLACT's inference order: hand cases and a NumPy transcription of it."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from helpers import iou_np
from imseg_jax import masks
from imseg_jax import postprocess

EVAL = ml_collections.ConfigDict(dict(score_threshold=0.2, nms_iou=0.5, nms_top_k=20,
                                      max_detections=25, second_threshold=False))
B, A, C, K, HP, WP = 2, 60, 3, 4, 6, 8


def _anchors(rng):
  """Anchors in three tight clusters so that NMS has work to do."""
  centres = rng.uniform(0.2, 0.8, (3, 2))[rng.integers(0, 3, A)] + rng.normal(0, 0.03, (A, 2))
  sizes = rng.uniform(0.15, 0.3, (A, 2))
  return np.concatenate([centres, sizes], 1).astype(np.float32)


ANCHORS = _anchors(np.random.default_rng(0))
DETECT = {agnostic: jax.jit(lambda head_out, protos, agnostic=agnostic: postprocess.detect(
    head_out, protos, ANCHORS, EVAL, agnostic)) for agnostic in (False, True)}
CROPPED_MASKS = jax.jit(jax.vmap(lambda protos, coeffs, boxes: masks.crop_masks(
    masks.assemble_masks(protos, coeffs), boxes)))


def _detect_np(deltas, logits, anchors, agnostic):
  """YOLACT's Detect as its steps read: anchors whose best foreground score > threshold, per class
  those sorted by the class's score (top nms_top_k), Fast NMS among them, merged, best first.

  Returns (detections [(score, class, anchor)], decoded unclipped boxes, whether NMS dropped any).
  """
  centre = anchors[:, :2] + deltas[:, :2] * 0.1 * anchors[:, 2:]
  size = anchors[:, 2:] * np.exp(deltas[:, 2:] * 0.2)
  boxes = np.concatenate([centre - size / 2, centre + size / 2], 1)
  exp = np.exp(logits - logits.max(1, keepdims=True))
  scores = (exp / exp.sum(1, keepdims=True))[:, 1:]
  kept_anchors = np.nonzero(scores.max(1) > EVAL.score_threshold)[0]
  if agnostic:
    per_class = [(scores.max(1), scores.argmax(1) + 1)]
  else:
    per_class = [(scores[:, c], np.full(A, c + 1)) for c in range(C)]
  found, num_candidates = [], 0
  for class_scores, classes in per_class:
    order = kept_anchors[np.argsort(-class_scores[kept_anchors], kind='stable')][:EVAL.nms_top_k]
    num_candidates += len(order)
    for rank, j in enumerate(order):
      if all(iou_np(boxes[i], boxes[j]) <= EVAL.nms_iou for i in order[:rank]):
        found.append((class_scores[j], classes[j], j))
  found.sort(key=lambda d: -d[0])
  return found[:EVAL.max_detections], boxes, len(found) < num_candidates


def _head_out(seed):
  rng = np.random.default_rng(seed)
  head_out = {'box_deltas': rng.normal(0, 0.5, (B, A, 4)).astype(np.float32),
              'class_logits': rng.normal(0, 1.5, (B, A, C + 1)).astype(np.float32),
              'mask_coeffs': np.tanh(rng.normal(0, 1, (B, A, K))).astype(np.float32)}
  protos = np.maximum(rng.normal(0, 1, (B, HP, WP, K)), 0).astype(np.float32)
  return head_out, protos


def test_fast_nms_keep_hand_case():
  # b1 overlaps b0 (IoU 0.6), b2 overlaps only b1 (IoU 0.6): Fast NMS drops both b1 and b2,
  # since a suppressed box still suppresses; b3 is not a candidate and suppresses nothing.
  boxes = np.array([[0.0, 0.0, 0.8, 1.0], [0.2, 0.0, 1.0, 1.0], [0.4, 0.0, 1.2, 1.0],
                    [1.5, 0.0, 2.5, 1.0], [1.6, 0.0, 2.6, 1.0]], np.float32)
  candidates = np.array([True, True, True, False, True])
  keep = jax.jit(postprocess.fast_nms_keep, static_argnums=2)(boxes, candidates, 0.5)
  np.testing.assert_array_equal(keep, [True, False, False, False, True])


def _hand_head(boxes, probs, num_coeffs=2):
  """Head outputs whose decoded boxes are `boxes` (zero deltas on anchors made from them) and
  whose softmax scores are `probs` (logits = log p): one image."""
  boxes = np.asarray(boxes, np.float32)
  anchors = np.concatenate([(boxes[:, :2] + boxes[:, 2:]) / 2, boxes[:, 2:] - boxes[:, :2]], 1)
  n = len(boxes)
  head_out = {'box_deltas': np.zeros((1, n, 4), np.float32),
              'class_logits': np.log(np.asarray(probs, np.float32))[None],
              'mask_coeffs': np.ones((1, n, num_coeffs), np.float32)}
  return head_out, anchors


HAND_EVAL = ml_collections.ConfigDict(dict(score_threshold=0.05, nms_iou=0.5, nms_top_k=200,
                                           max_detections=10, second_threshold=False))


def _assert_detections(out, expected):
  """Image 0's valid detections are `expected` [(class, score)], in this order."""
  valid = np.asarray(out['valid'][0])
  assert int(valid.sum()) == len(expected) and valid[:len(expected)].all()
  np.testing.assert_array_equal(np.asarray(out['classes'][0])[valid], [c for c, _ in expected])
  np.testing.assert_allclose(np.asarray(out['scores'][0])[valid], [s for _, s in expected],
                             rtol=1e-5)


def test_semantic_thresholding_follows_yolact_order():
  # Scores (background, class 1, class 2); threshold 0.05 on the best foreground score.
  # a0 and a1 overlap (IoU 0.935), a2 and a4 overlap (IoU 0.935), a3 is alone.
  boxes = [[0.05, 0.05, 0.35, 0.35], [0.06, 0.05, 0.36, 0.35], [0.60, 0.05, 0.90, 0.35],
           [0.60, 0.60, 0.90, 0.90], [0.61, 0.05, 0.91, 0.35]]
  probs = [[0.11, 0.85, 0.04], [0.50, 0.02, 0.48], [0.30, 0.67, 0.03], [0.96, 0.02, 0.02],
           [0.40, 0.58, 0.02]]
  head_out, anchors = _hand_head(boxes, probs)
  protos = np.ones((1, 4, 4, 2), np.float32)
  # a3's best score 0.02 fails the threshold: it is nowhere. a0, a1, a2, a4 are candidates of
  # both classes. Class 1 by score: a0 .85, a2 .67, a4 .58 (IoU .935 with a2: dropped), a1 .02
  # (IoU .935 with a0: dropped). Class 2: a1 .48, a0 .04 (dropped by a1), a2 .03 (overlaps
  # neither a1 nor a0: kept, although under the threshold), a4 .02 (dropped by a2, itself
  # under the threshold). Merged by score:
  expected = [(1, 0.85), (1, 0.67), (2, 0.48), (2, 0.03)]
  out = postprocess.detect(head_out, protos, anchors, HAND_EVAL, class_agnostic=False)
  _assert_detections(out, expected)
  # YOLACT's optional second threshold drops a detection scoring under the threshold after NMS.
  second = ml_collections.ConfigDict({**HAND_EVAL.to_dict(), 'second_threshold': True})
  out = postprocess.detect(head_out, protos, anchors, second, class_agnostic=False)
  _assert_detections(out, expected[:3])


def test_nms_and_mask_crop_use_unclipped_boxes():
  # b0 [0.70, 1.00] and b1 [0.75, 2.00] in x (same rows): IoU 0.25 / 1.30 = 0.19, both kept;
  # clipped to the image first, b1 would be [0.75, 1.00] and IoU 0.25 / 0.30 = 0.83 would drop it.
  # b2 lies right of the image (x 1.1..1.5): on 8 prototype columns its window 7.8 <= j < 13
  # holds no column, so its mask is empty; clipped to x = 1.0 it would keep column 7.
  boxes = [[0.70, 0.25, 1.00, 0.75], [0.75, 0.25, 2.00, 0.75], [1.10, 0.25, 1.50, 0.75]]
  head_out, anchors = _hand_head(boxes, [[0.2, 0.8], [0.3, 0.7], [0.4, 0.6]])
  protos = np.ones((1, 8, 8, 2), np.float32)
  out = postprocess.detect(head_out, protos, anchors, HAND_EVAL, class_agnostic=True)
  _assert_detections(out, [(1, 0.8), (1, 0.7), (1, 0.6)])
  np.testing.assert_allclose(out['boxes'][0, :3], [[0.70, 0.25, 1.00, 0.75],
                                                   [0.75, 0.25, 1.00, 0.75],
                                                   [1.00, 0.25, 1.00, 0.75]], atol=1e-6)
  masks = np.asarray(out['masks'][0])
  assert masks[0].any() and masks[1].any() and not masks[2].any()
  # b1's window reaches past the right edge: columns 5..7 (0.75 * 8 - 1 = 5), rows 1..6.
  np.testing.assert_array_equal(masks[1] > 0, np.pad(np.ones((6, 3), bool), ((1, 1), (5, 0))))


@pytest.mark.parametrize('agnostic', [False, True])
def test_detect_matches_numpy(agnostic):
  head_out, protos = _head_out(1)
  out = jax.tree.map(np.asarray, DETECT[agnostic](head_out, protos))
  suppressed = []
  assert out['boxes'].shape == (B, 25, 4) and out['coeffs'].shape == (B, 25, K)
  assert out['classes'].dtype == jnp.int32 and out['masks'].shape == (B, 25, HP, WP)
  raw_boxes = np.zeros((B, 25, 4), np.float32)
  for b in range(B):
    found, boxes, some_suppressed = _detect_np(head_out['box_deltas'][b],
                                               head_out['class_logits'][b], ANCHORS, agnostic)
    suppressed.append(some_suppressed)
    count = len(found)
    assert 0 < count and int(out['valid'][b].sum()) == count
    assert bool(out['valid'][b, :count].all())
    index = [d[2] for d in found]
    raw_boxes[b, :count] = boxes[index]
    np.testing.assert_allclose(out['scores'][b, :count], [d[0] for d in found], rtol=1e-5)
    np.testing.assert_array_equal(out['classes'][b, :count], [d[1] for d in found])
    np.testing.assert_allclose(out['boxes'][b, :count], np.clip(boxes[index], 0, 1), atol=1e-5)
    np.testing.assert_allclose(out['coeffs'][b, :count], head_out['mask_coeffs'][b, index])
    for key in ('boxes', 'scores', 'classes', 'coeffs', 'masks'):
      assert not np.asarray(out[key][b, count:]).any(), key
  assert all(suppressed)
  expected_masks = np.asarray(CROPPED_MASKS(protos, out['coeffs'], raw_boxes))
  np.testing.assert_allclose(out['masks'], expected_masks * out['valid'][..., None, None],
                             atol=1e-5)
  if agnostic:
    assert int(out['valid'].sum(1).min()) < EVAL.max_detections   # padding was needed


def test_detect_nothing_above_threshold():
  head_out, protos = _head_out(2)
  head_out['class_logits'][..., 0] = 20.0                             # background everywhere
  out = jax.tree.map(np.asarray, DETECT[False](head_out, protos))
  assert not bool(out['valid'].any()) and not np.asarray(out['classes']).any()
  assert all(np.isfinite(v).all() for v in jax.tree.leaves(out))
