"""Box conversions, overlaps, SSD coding and YOLACT matching against hand values and NumPy."""

import jax
import numpy as np
import pytest

from helpers import iou_np
from imseg_jax import boxes

MATCH = jax.jit(jax.vmap(boxes.match, in_axes=(None, 0, 0, 0)))
IOU = jax.jit(boxes.iou_matrix)
IOA = jax.jit(boxes.ioa_matrix)
ENCODE = jax.jit(boxes.encode)
DECODE = jax.jit(boxes.decode)


def _corner_to_center_np(b):
  b = np.asarray(b, np.float32)
  return np.concatenate([(b[:, :2] + b[:, 2:]) / 2, b[:, 2:] - b[:, :2]], axis=1)


def _ioa_np(crowd, anchor):
  iw = max(min(crowd[2], anchor[2]) - max(crowd[0], anchor[0]), 0.0)
  ih = max(min(crowd[3], anchor[3]) - max(crowd[1], anchor[1]), 0.0)
  return iw * ih / ((anchor[2] - anchor[0]) * (anchor[3] - anchor[1]))


def _match_np(anchors, gt, valid, crowd, pos=0.5, neg=0.4, crowd_ioa=0.7):
  """YOLACT's matching written with loops."""
  corners = np.concatenate([anchors[:, :2] - anchors[:, 2:] / 2,
                            anchors[:, :2] + anchors[:, 2:] / 2], axis=1)
  num_gt, num_anchors = len(gt), len(anchors)
  overlaps = np.full((num_gt, num_anchors), -1.0)
  for n in range(num_gt):
    if valid[n] and not crowd[n]:
      for a in range(num_anchors):
        overlaps[n, a] = iou_np(gt[n], corners[a])
  best, index = overlaps.max(0), overlaps.argmax(0)
  pool = overlaps.copy()
  for _ in range(num_gt):
    n, a = np.unravel_index(np.argmax(pool), pool.shape)
    if pool[n, a] <= 0:
      break
    best[a], index[a] = 2.0, n
    pool[n, :], pool[:, a] = -1.0, -1.0
  state = np.where(best >= pos, 1, np.where(best < neg, 0, -1))
  for a in range(num_anchors):
    for n in range(num_gt):
      if valid[n] and crowd[n] and state[a] != 1 and _ioa_np(gt[n], corners[a]) > crowd_ioa:
        state[a] = -1
  return index, state


def test_iou_and_ioa_hand_values():
  a = np.array([[0, 0, 2, 2], [0, 0, 4, 4], [5, 5, 5, 5]], np.float32)
  b = np.array([[1, 1, 3, 3], [0, 0, 2, 2], [1, 1, 2, 2], [10, 10, 11, 11]], np.float32)
  expected = np.array([[1 / 7, 1, 1 / 4, 0], [1 / 4, 1 / 4, 1 / 16, 0], [0, 0, 0, 0]])
  np.testing.assert_allclose(IOU(a, b), expected, atol=1e-6)
  # ioa: intersection over the area of the second argument.
  np.testing.assert_allclose(IOA(a, b), [[1 / 4, 1, 1, 0], [1, 1, 1, 0], [0, 0, 0, 0]],
                             atol=1e-6)
  # b[2] covers 1/16 of a[1]; the zero-area a[2] gives 0, not NaN.
  np.testing.assert_allclose(IOA(b, a)[:, 1:], [[1 / 4, 0], [1 / 4, 0], [1 / 16, 0], [0, 0]],
                             atol=1e-6)


def test_conversions_and_clip():
  center = np.array([[0.5, 0.4, 0.2, 0.6]], np.float32)
  corner = jax.jit(boxes.center_to_corner)(center)
  np.testing.assert_allclose(corner, [[0.4, 0.1, 0.6, 0.7]], atol=1e-6)
  np.testing.assert_allclose(jax.jit(boxes.corner_to_center)(corner), center, atol=1e-6)
  clipped = jax.jit(boxes.clip_boxes)(np.array([[-0.2, 0.3, 1.4, 0.9]], np.float32))
  np.testing.assert_allclose(clipped, [[0.0, 0.3, 1.0, 0.9]])


def test_encode_hand_value_and_round_trip():
  gt = np.array([[0.1, 0.2, 0.3, 0.6]], np.float32)
  anchor = np.array([[0.25, 0.35, 0.1, 0.2]], np.float32)
  expected = [[-5.0, 2.5, np.log(2) / 0.2, np.log(2) / 0.2]]
  np.testing.assert_allclose(ENCODE(gt, anchor), expected, rtol=1e-5)
  rng = np.random.default_rng(0)
  anchors = np.concatenate([rng.uniform(0.1, 0.9, (50, 2)), rng.uniform(0.02, 0.5, (50, 2))], 1)
  low = rng.uniform(0, 0.6, (50, 2))
  gt = np.concatenate([low, low + rng.uniform(0.01, 0.4, (50, 2))], 1).astype(np.float32)
  anchors = anchors.astype(np.float32)
  np.testing.assert_allclose(DECODE(ENCODE(gt, anchors), anchors), gt, atol=1e-5)


def test_coding_is_finite_for_degenerate_input():
  anchors = np.array([[0.5, 0.5, 0.1, 0.1]] * 3, np.float32)
  gt = np.array([[0.3, 0.3, 0.3, 0.3], [0.2, 0.2, 0.6, 0.2], [0.0, 0.0, 0.0, 0.0]], np.float32)
  assert np.isfinite(ENCODE(gt, anchors)).all()
  huge = np.array([[1e4, -1e4, 1e4, 1e4], [0, 0, -1e4, -1e4], [0, 0, 1e30, 1e30]], np.float32)
  assert np.isfinite(DECODE(huge, anchors)).all()


def _hand_case():
  """8 anchors and 5 GT slots with known IoUs (see the comments)."""
  anchor_corners = [
      [0.0, 0.0, 0.2, 0.2],    # A0: IoU 1 with GT0 -> positive
      [0.0, 0.0, 0.2, 0.44],   # A1: IoU 0.4545 with GT0 -> neutral
      [0.1, 0.0, 0.3, 0.2],    # A2: IoU 0.333 with GT0 -> negative
      [0.65, 0.6, 0.85, 0.9],  # A3: IoU 0.4286 with GT1, its best anchor -> forced positive
      [0.5, 0.0, 0.7, 0.2],    # A4: only the invalid padding GT2 covers it -> negative
      [0.1, 0.6, 0.3, 0.8],    # A5: inside crowd GT3 -> neutral
      [0.3, 0.5, 0.5, 0.7],    # A6: half inside crowd GT3 (IoA 0.5) -> negative
      [0.1, 0.8, 0.3, 1.0],    # A7: IoU 1 with GT4, inside the crowd -> stays positive
  ]
  gt = [[0.0, 0.0, 0.2, 0.2], [0.6, 0.6, 0.8, 0.8], [0.5, 0.0, 0.7, 0.2], [0.0, 0.5, 0.4, 1.0],
        [0.1, 0.8, 0.3, 1.0]]
  valid = [True, True, False, True, True]
  crowd = [False, False, False, True, False]
  return (_corner_to_center_np(anchor_corners), np.array(gt, np.float32), np.array(valid),
          np.array(crowd))


def test_match_hand_case_empty_and_all_crowd():
  anchors, gt, valid, crowd = _hand_case()
  no_gt = np.zeros_like(valid)
  only_crowd = np.array([False, False, False, True, False])
  gt_index, state = jax.tree.map(np.asarray, MATCH(
      anchors, np.stack([gt] * 3), np.stack([valid, no_gt, only_crowd]),
      np.stack([crowd, crowd, only_crowd])))
  np.testing.assert_array_equal(state[0], [1, -1, 0, 1, 0, -1, 0, 1])
  np.testing.assert_array_equal(gt_index[0, [0, 1, 3, 7]], [0, 0, 1, 4])
  np.testing.assert_array_equal(state[1], np.zeros(8))
  np.testing.assert_array_equal(state[2], [0, 0, 0, 0, 0, -1, 0, -1])
  assert gt_index.dtype == np.int32 and state.dtype == np.int32


def test_forced_assignment_gives_every_gt_an_anchor():
  anchors, _, _, _ = _hand_case()
  # GT0 and GT1 both prefer A0 and A1 (IoU 1 and 0.667 vs 0.9 and 0.6); forcing gives A1 to GT1.
  gt = np.zeros((5, 4), np.float32)
  gt[0], gt[1] = [0.0, 0.0, 0.2, 0.2], [0.0, 0.0, 0.2, 0.18]
  anchors = anchors.copy()
  anchors[1] = _corner_to_center_np([[0.0, 0.0, 0.2, 0.3]])[0]
  valid = np.array([True, True, False, False, False])
  gt_index, state = jax.tree.map(np.asarray, MATCH(anchors, gt[None], valid[None],
                                                   np.zeros((1, 5), bool)))
  np.testing.assert_array_equal(state[0, :2], [1, 1])
  np.testing.assert_array_equal(gt_index[0, :2], [0, 1])


def test_degenerate_gt_is_never_positive():
  anchors, _, _, _ = _hand_case()
  gt = np.zeros((5, 4), np.float32)
  gt[0] = [0.1, 0.1, 0.1, 0.1]
  gt[1] = [0.6, 0.6, 0.8, 0.8]
  valid = np.array([True, True, False, False, False])
  gt_index, state = jax.tree.map(np.asarray, MATCH(anchors, gt[None], valid[None],
                                                   np.zeros((1, 5), bool)))
  assert (gt_index[0][state[0] == 1] == 1).all()
  assert int(state[0, 3]) == 1


@pytest.mark.parametrize('seed,clustered', [(0, False), (1, False), (2, True)])
def test_match_against_numpy(seed, clustered):
  # clustered: the GTs of a frame are jittered copies of one box, so they compete for the same
  # anchors and the forced assignment has to go down each GT's list of best anchors.
  rng = np.random.default_rng(seed)
  num_anchors, num_gt, batch = 300, 6, 4
  anchors = np.concatenate([rng.uniform(0.1, 0.9, (num_anchors, 2)),
                            rng.uniform(0.1, 0.4, (num_anchors, 2))], 1).astype(np.float32)
  low = rng.uniform(0, 0.6, (batch, 1 if clustered else num_gt, 2))
  size = rng.uniform(0.1, 0.4, low.shape)
  if clustered:
    low = low + rng.normal(0, 0.01, (batch, num_gt, 2))
    size = size + rng.normal(0, 0.01, (batch, num_gt, 2))
  gt = np.concatenate([low, low + size], -1)
  gt = gt.astype(np.float32)
  valid = rng.uniform(size=(batch, num_gt)) < 0.7
  crowd = rng.uniform(size=(batch, num_gt)) < 0.25
  gt_index, state = jax.tree.map(np.asarray, MATCH(anchors, gt, valid, crowd))
  for b in range(batch):
    index_np, state_np = _match_np(anchors, gt[b], valid[b], crowd[b])
    np.testing.assert_array_equal(state[b], state_np)
    positive = state_np == 1
    np.testing.assert_array_equal(gt_index[b][positive], index_np[positive])
  assert (state == 1).any() and (state == -1).any()
