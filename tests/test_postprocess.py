"""Fast NMS detections against a straightforward NumPy Fast NMS."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from helpers import iou_np
from imseg_jax import masks
from imseg_jax import postprocess

EVAL = ml_collections.ConfigDict(dict(score_threshold=0.2, nms_iou=0.5, nms_top_k=20,
                                      max_detections=25))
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
  centre = anchors[:, :2] + deltas[:, :2] * 0.1 * anchors[:, 2:]
  size = anchors[:, 2:] * np.exp(deltas[:, 2:] * 0.2)
  boxes = np.clip(np.concatenate([centre - size / 2, centre + size / 2], 1), 0, 1)
  exp = np.exp(logits - logits.max(1, keepdims=True))
  scores = (exp / exp.sum(1, keepdims=True))[:, 1:]
  if agnostic:
    per_class = [(scores.max(1), scores.argmax(1) + 1)]
  else:
    per_class = [(scores[:, c], np.full(A, c + 1)) for c in range(C)]
  found, num_candidates = [], 0
  for class_scores, classes in per_class:
    order = np.argsort(-class_scores, kind='stable')[:EVAL.nms_top_k]
    candidates = [i for i in order if class_scores[i] > EVAL.score_threshold]
    num_candidates += len(candidates)
    for rank, j in enumerate(candidates):
      if all(iou_np(boxes[i], boxes[j]) <= EVAL.nms_iou for i in candidates[:rank]):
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
  # since a suppressed box still suppresses; b3 is below the threshold and suppresses nothing.
  boxes = np.array([[0.0, 0.0, 0.8, 1.0], [0.2, 0.0, 1.0, 1.0], [0.4, 0.0, 1.2, 1.0],
                    [1.5, 0.0, 2.5, 1.0], [1.6, 0.0, 2.6, 1.0]], np.float32)
  candidates = np.array([True, True, True, False, True])
  keep = jax.jit(postprocess.fast_nms_keep, static_argnums=2)(boxes, candidates, 0.5)
  np.testing.assert_array_equal(keep, [True, False, False, False, True])


@pytest.mark.parametrize('agnostic', [False, True])
def test_detect_matches_numpy(agnostic):
  head_out, protos = _head_out(1)
  out = jax.tree.map(np.asarray, DETECT[agnostic](head_out, protos))
  suppressed = []
  assert out['boxes'].shape == (B, 25, 4) and out['coeffs'].shape == (B, 25, K)
  assert out['classes'].dtype == jnp.int32 and out['masks'].shape == (B, 25, HP, WP)
  for b in range(B):
    found, boxes, some_suppressed = _detect_np(head_out['box_deltas'][b],
                                               head_out['class_logits'][b], ANCHORS, agnostic)
    suppressed.append(some_suppressed)
    count = len(found)
    assert 0 < count and int(out['valid'][b].sum()) == count
    assert bool(out['valid'][b, :count].all())
    index = [d[2] for d in found]
    np.testing.assert_allclose(out['scores'][b, :count], [d[0] for d in found], rtol=1e-5)
    np.testing.assert_array_equal(out['classes'][b, :count], [d[1] for d in found])
    np.testing.assert_allclose(out['boxes'][b, :count], boxes[index], atol=1e-5)
    np.testing.assert_allclose(out['coeffs'][b, :count], head_out['mask_coeffs'][b, index])
    for key in ('boxes', 'scores', 'classes', 'coeffs', 'masks'):
      assert not np.asarray(out[key][b, count:]).any(), key
  assert all(suppressed)
  expected_masks = np.asarray(CROPPED_MASKS(protos, out['coeffs'], out['boxes']))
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
