"""Loss terms against slow NumPy versions, normalisation, false-positive suppression, gradients."""

import functools

import jax
import numpy as np
import pytest

from imseg_jax import config
from imseg_jax import losses
from imseg_jax import masks as mask_lib


def _loss_cfg(**changes):
  cfg = config.base_config().loss
  cfg.update(changes)
  return cfg


CFG = _loss_cfg()
CFG_OFF = _loss_cfg(fp_suppression=False)

# Anchors for head_loss: a 4x4 grid of two square sizes and a 2x2 grid of large squares.
_GRID4 = (np.arange(4) + 0.5) / 4
_GRID2 = (np.arange(2) + 0.5) / 2
ANCHORS = np.array(
    [[x, y, s, s] for y in _GRID4 for x in _GRID4 for s in (0.2, 0.35)]
    + [[x, y, 0.6, 0.6] for y in _GRID2 for x in _GRID2], np.float32)  # [36, 4]
B, N, H, HP, H3, K = 3, 4, 16, 8, 8, 4
A = len(ANCHORS)


def _value_and_grad(cfg):
  def loss_fn(head_out, prototypes, targets, rng):
    return losses.head_loss(head_out, prototypes, targets, ANCHORS, cfg, rng)
  return jax.jit(jax.value_and_grad(loss_fn, argnums=(0, 1), has_aux=True))


HEAD_LOSS = _value_and_grad(CFG)
HEAD_LOSS_OFF = _value_and_grad(CFG_OFF)
CONF = jax.jit(functools.partial(losses.confidence_loss, loss_cfg=CFG))
BOX = jax.jit(functools.partial(losses.box_loss, loss_cfg=CFG))
MASK = jax.jit(functools.partial(losses.mask_loss, loss_cfg=_loss_cfg(max_masks=4)))
SEGM = jax.jit(functools.partial(losses.segm_loss, loss_cfg=CFG))
MATCH = jax.jit(functools.partial(losses.match_batch, ANCHORS, loss_cfg=CFG))
TARGETS = jax.jit(losses.task_targets, static_argnums=1)
HARD_NEGATIVES = jax.jit(losses.hard_negatives, static_argnums=3)
DOWNSAMPLE = jax.jit(lambda masks, out_hw: mask_lib.image_masks(masks > 0, out_hw),
                     static_argnums=1)


def _numpy(tree):
  return jax.tree.map(np.asarray, tree)


# ---------------------------------------------------------------- NumPy references (slow, obvious)

def _log_softmax_np(x):
  x = np.asarray(x, np.float64)
  shifted = x - x.max(-1, keepdims=True)
  return shifted - np.log(np.exp(shifted).sum(-1, keepdims=True))


def _hardest_np(values, candidates, count):
  order = sorted([a for a in range(len(values)) if candidates[a]], key=lambda a: -values[a])
  return order[:count]


def _conf_np(logits, labels, state, ratio):
  total = 0.0
  for b in range(len(logits)):
    log_p = _log_softmax_np(logits[b])
    positives = [a for a in range(len(state[b])) if state[b][a] == 1]
    for a in positives:
      total -= log_p[a, labels[b][a]]
    for a in _hardest_np(-log_p[:, 0], state[b] == 0, ratio * len(positives)):
      total -= log_p[a, 0]
  return total


def _encode_np(box, anchor):
  cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
  w, h = box[2] - box[0], box[3] - box[1]
  return [(cx - anchor[0]) / (0.1 * anchor[2]), (cy - anchor[1]) / (0.1 * anchor[3]),
          np.log(w / anchor[2]) / 0.2, np.log(h / anchor[3]) / 0.2]


def _downsample2_np(mask):
  """Bilinear x1/2 without antialiasing = mean of 2x2 blocks, then > 0.5."""
  h, w = mask.shape
  return mask.reshape(h // 2, 2, w // 2, 2).astype(np.float64).mean((1, 3)) > 0.5


def _mask_np(protos, coeffs, masks, boxes, gt_index, state):
  total = 0.0
  hp, wp = protos.shape[1:3]
  for b in range(len(protos)):
    for a in range(len(state[b])):
      if state[b][a] != 1:
        continue
      n = gt_index[b][a]
      target = _downsample2_np(masks[b][n])
      x1, y1, x2, y2 = boxes[b][n]
      prob = 1 / (1 + np.exp(-(protos[b].astype(np.float64) @ coeffs[b][a])))
      loss = 0.0
      for i in range(hp):
        for j in range(wp):
          if y1 * hp - 1 <= i < y2 * hp + 1 and x1 * wp - 1 <= j < x2 * wp + 1:  # YOLACT's crop
            t = target[i, j]
            loss -= t * np.log(prob[i, j]) + (1 - t) * np.log(1 - prob[i, j])
      total += loss / max((x2 - x1) * wp * (y2 - y1) * hp, 1.0)
  return total


def _segm_np(logits, masks, labels, valid):
  total = 0.0
  h3, w3, num_classes = logits.shape[1:]
  for b in range(len(logits)):
    for c in range(num_classes):
      target = np.zeros((h3, w3), bool)
      for n in range(len(labels[b])):
        if valid[b][n] and labels[b][n] == c + 1:
          target |= _downsample2_np(masks[b][n])
      x = logits[b, :, :, c].astype(np.float64)
      prob = 1 / (1 + np.exp(-x))
      total -= (target * np.log(prob) + (1 - target) * np.log(1 - prob)).sum() / (h3 * w3)
  return total


# ---------------------------------------------------------------- synthetic inputs

def _random_boxes(rng, shape):
  low = rng.uniform(0.0, 0.6, shape + (2,))
  return np.concatenate([low, low + rng.uniform(0.15, 0.4, shape + (2,))], -1).astype(np.float32)


def _box_masks(boxes, size):
  """Filled box masks [..., size, size] uint8 of corner boxes [..., 4]."""
  centres = (np.arange(size) + 0.5) / size
  inside_x = (centres >= boxes[..., 0:1]) & (centres < boxes[..., 2:3])
  inside_y = (centres >= boxes[..., 1:2]) & (centres < boxes[..., 3:4])
  return (inside_y[..., :, None] & inside_x[..., None, :]).astype(np.uint8)


def _head_out(seed):
  rng = np.random.default_rng(seed)
  head_out = {
      'box_deltas': rng.normal(0, 0.5, (B, A, 4)),
      'class_logits': rng.normal(0, 1.0, (B, A, 2)),
      'mask_coeffs': np.tanh(rng.normal(0, 1.0, (B, A, K))),
      'segm_logits': rng.normal(0, 1.0, (B, H3, H3, 1)),
  }
  prototypes = np.maximum(rng.normal(0, 1.0, (B, HP, HP, K)), 0)
  return {k: v.astype(np.float32) for k, v in head_out.items()}, prototypes.astype(np.float32)


def _run(loss_and_grad, head_out, protos, targets):
  """(loss, terms), grads of a jitted head loss, as NumPy."""
  return _numpy(loss_and_grad(head_out, protos, targets, jax.random.key(0)))


def _batch(kind):
  """Pipeline-format batch. 'mixed': frame 0 two moving objects and a degenerate (zero-size)
  moving box, frame 1 only a static object, frame 2 only a moving crowd. 'negative': no
  moving object anywhere (frame 0 static, frames 1-2 empty)."""
  boxes = np.zeros((B, N, 4), np.float32)
  valid = np.zeros((B, N), bool)
  moving = np.zeros((B, N), np.int32)
  crowd = np.zeros((B, N), bool)
  if kind == 'mixed':
    boxes[0, :3] = [[0.05, 0.1, 0.4, 0.45], [0.5, 0.45, 0.95, 0.9], [0.3, 0.3, 0.3, 0.3]]
    valid[0, :3], moving[0, :3] = True, 1
    boxes[1, 0], valid[1, 0] = [0.2, 0.2, 0.6, 0.6], True
    boxes[2, 0], valid[2, 0], moving[2, 0], crowd[2, 0] = [0.0, 0.0, 0.7, 0.7], True, 1, True
  else:
    boxes[0, 0], valid[0, 0] = [0.2, 0.2, 0.6, 0.6], True
  return {'boxes': boxes, 'classes': valid.astype(np.int32), 'moving': moving, 'crowd': crowd,
          'masks': _box_masks(boxes, H) * valid[..., None, None], 'valid': valid}


# ---------------------------------------------------------------- tests

def test_task_targets_motion_and_semantic():
  # Objects: moving, static, moving crowd, static crowd, padding.
  batch = {'boxes': np.zeros((1, 5, 4), np.float32), 'classes': np.array([[2, 3, 1, 2, 0]]),
           'moving': np.array([[1, 0, 1, 0, 0]]), 'crowd': np.array([[0, 0, 1, 1, 0]], bool),
           'masks': np.zeros((1, 5, 2, 2), np.uint8), 'valid': np.array([[1, 1, 1, 1, 0]], bool)}
  motion = _numpy(TARGETS(batch, 'motion'))
  np.testing.assert_array_equal(motion['labels'], [[1, 0, 1, 0, 0]])
  np.testing.assert_array_equal(motion['valid'], [[True, False, True, False, False]])
  np.testing.assert_array_equal(motion['crowd'], [[False, False, True, False, False]])
  semantic = _numpy(TARGETS(batch, 'semantic'))
  np.testing.assert_array_equal(semantic['labels'], [[2, 3, 1, 2, 0]])
  np.testing.assert_array_equal(semantic['valid'], [[True, True, True, True, False]])
  np.testing.assert_array_equal(semantic['crowd'], [[False, False, True, True, False]])
  assert semantic['labels'].dtype == np.int32 and motion['masks'].shape == (1, 5, 2, 2)
  with pytest.raises(ValueError, match='losses.py'):
    losses.task_targets(batch, 'depth')


def test_hard_negatives_skips_non_candidates():
  scores = np.array([0.1, 0.5, 0.9, 0.7, 0.3], np.float32)
  candidates = np.array([True, True, False, True, True])
  np.testing.assert_array_equal(HARD_NEGATIVES(scores, candidates, 2),
                                [False, True, False, True, False])
  assert not HARD_NEGATIVES(scores, candidates, 0).any()
  assert int(HARD_NEGATIVES(scores, candidates, 10).sum()) == 4


def _sorted_hard_negatives(scores, candidates, num_keep):
  """The sort-based reference: rank of each candidate in a stable descending sort of the scores."""
  ranked = np.where(candidates, scores, -np.inf)
  order = np.argsort(-ranked, kind='stable')
  rank = np.empty_like(order)
  rank[order] = np.arange(order.size)
  return candidates & (rank < num_keep)


@pytest.mark.parametrize('max_keep', [None, 7, 40])
def test_hard_negatives_top_k_equals_stable_sort(max_keep):
  rng = np.random.default_rng(3)
  for trial in range(20):
    size = int(rng.integers(5, 60))
    # Scores on a coarse grid (many ties), with +0 and -0 among them.
    scores = (rng.integers(-2, 4, size) * 0.5).astype(np.float32)
    scores[rng.random(size) < 0.2] = -0.0
    candidates = rng.random(size) < 0.7
    for num_keep in range(0, size + 2):
      if max_keep is not None and num_keep > max_keep:
        continue
      got = HARD_NEGATIVES(scores, candidates, num_keep, max_keep)
      np.testing.assert_array_equal(got, _sorted_hard_negatives(scores + 0.0, candidates,
                                                                num_keep), err_msg=f'{trial}')


@pytest.mark.parametrize('top_k', [4, 64])
def test_batch_hard_negatives_either_branch_equals_stable_sort(top_k, monkeypatch):
  # With a small _OHEM_TOP_K, frames keeping more than it take the full-sort branch.
  monkeypatch.setattr(losses, '_OHEM_TOP_K', top_k)
  rng = np.random.default_rng(4)
  scores = rng.integers(0, 6, (3, 50)).astype(np.float32)
  candidates = rng.random((3, 50)) < 0.8
  for num_keep in ([0, 2, 3], [1, 4, 9], [30, 0, 50]):
    got = jax.jit(losses._batch_hard_negatives)(scores, candidates, np.array(num_keep))
    for f in range(3):
      np.testing.assert_array_equal(got[f], _sorted_hard_negatives(scores[f], candidates[f],
                                                                   num_keep[f]))


def test_ohem_picks_the_hardest_negatives():
  # One positive; negatives with bg-logit 0 vs fg-logit -3..3: the 3 with the largest fg-logit
  # (lowest p(background)) must be the ones kept; the neutral anchor with fg 9 never counts.
  fg = np.array([0.0, -3.0, 1.0, 3.0, -1.0, 2.0, 9.0, 0.5])
  state = np.array([[1, 0, 0, 0, 0, 0, -1, 0]])
  logits = np.stack([np.zeros_like(fg), fg], -1)[None]
  total, stats = CONF(logits.astype(np.float32), np.ones((1, 8), np.int32), state)
  log_p = _log_softmax_np(logits[0])
  expected = -log_p[0, 1] - log_p[3, 0] - log_p[5, 0] - log_p[2, 0]
  np.testing.assert_allclose(total, expected, rtol=1e-5)
  assert int(stats['num_neg']) == 3 and int(stats['num_pos']) == 1


def test_confidence_loss_against_numpy():
  rng = np.random.default_rng(1)
  logits = rng.normal(0, 2, (3, 40, 4)).astype(np.float32)
  state = rng.choice([1, 0, 0, 0, 0, -1], size=(3, 40)).astype(np.int32)
  state[2] = np.where(state[2] == 1, 0, state[2])      # a frame without positives adds nothing
  state[1, :38] = np.where(state[1, :38] == 0, 1, state[1, :38])  # more positives than negatives
  labels = rng.integers(1, 4, (3, 40)).astype(np.int32)
  total, _ = CONF(logits, labels, state)
  np.testing.assert_allclose(total, _conf_np(logits, labels, state, 3), rtol=1e-5)


def test_box_loss_against_numpy():
  rng = np.random.default_rng(2)
  matched = _random_boxes(rng, (2, A))
  deltas = rng.normal(0, 2, (2, A, 4)).astype(np.float32)
  state = rng.choice([1, 0, -1], size=(2, A)).astype(np.int32)
  expected = 0.0
  for b in range(2):
    for a in range(A):
      if state[b, a] == 1:
        for d, t in zip(deltas[b, a], _encode_np(matched[b, a], ANCHORS[a])):
          diff = abs(d - t)
          expected += 0.5 * diff ** 2 if diff < 1 else diff - 0.5
  np.testing.assert_allclose(BOX(deltas, matched, ANCHORS, state), 1.5 * expected, rtol=1e-5)


def _mask_inputs(seed):
  rng = np.random.default_rng(seed)
  boxes = _random_boxes(rng, (2, 3))
  masks = _box_masks(_random_boxes(rng, (2, 3)), 16) * _box_masks(boxes, 16)
  return (np.maximum(rng.normal(0, 1, (2, 8, 8, K)), 0).astype(np.float32),
          np.tanh(rng.normal(0, 1, (2, 10, K))).astype(np.float32), masks, boxes,
          rng.integers(0, 3, (2, 10)).astype(np.int32),
          rng.choice([1, 0, -1], size=(2, 10)).astype(np.int32))


def test_downsampling_reference_matches_resize():
  masks = _mask_inputs(3)[2][0]
  ours = DOWNSAMPLE(masks, (8, 8))
  np.testing.assert_array_equal(ours, [_downsample2_np(m) for m in masks])


def test_mask_loss_against_numpy():
  protos, coeffs, masks, boxes, gt_index, state = _mask_inputs(3)
  assert (state == 1).sum(1).max() <= 4                # max_masks: every positive is used
  total, stats = MASK(protos, coeffs, masks, boxes, gt_index, state, rng=jax.random.key(0))
  expected = 6.125 * _mask_np(protos, coeffs, masks, boxes, gt_index, state)
  np.testing.assert_allclose(total, expected, rtol=1e-4)
  assert int(stats['num_kept']) == int((state == 1).sum())


def test_mask_subset_is_rescaled():
  # Every positive of a frame shares one GT and one coefficient vector, so the rescaled random
  # subset of max_masks = 4 must give the loss of all 6.
  protos, coeffs, masks, boxes, _, _ = _mask_inputs(4)
  coeffs = np.broadcast_to(coeffs[:, :1], coeffs.shape).copy()
  gt_index = np.zeros((2, 10), np.int32)
  state = np.array([[1, 1, 1, 1, 1, 0, 0, 0, -1, 1], [1, 0, 0, 0, 0, 0, 0, 0, 0, 0]], np.int32)
  few, stats = MASK(protos, coeffs, masks, boxes, gt_index, state, rng=jax.random.key(1))
  full = 6.125 * _mask_np(protos, coeffs, masks, boxes, gt_index, state)
  np.testing.assert_allclose(few, full, rtol=1e-4)
  assert int(stats['num_kept']) == 5


def test_mask_loss_slots_keep_every_positive():
  # Fewer slots a frame than max_masks: the same loss and gradient when every frame's positives
  # fit (frames 5 and 1 positives, 6 slots), the max_masks computation when one does not (3).
  protos, coeffs, masks, boxes, gt_index, _ = _mask_inputs(5)
  state = np.array([[1, 1, 0, 1, -1, 1, 0, 1, 0, 0], [0, 0, 1, 0, 0, 0, 0, 0, -1, 0]], np.int32)
  cfg = _loss_cfg(max_masks=8)
  expected = 6.125 * _mask_np(protos, coeffs, masks, boxes, gt_index, state)

  def value_and_grad(slots):
    loss = lambda c: losses.mask_loss(protos, c, masks, boxes, gt_index, state, cfg,
                                      jax.random.key(2), slots=slots)
    return jax.jit(jax.value_and_grad(loss, has_aux=True))(coeffs)

  (full, stats), grad = value_and_grad(8)
  for slots in (6, 3):
    (total, kept), slot_grad = value_and_grad(slots)
    np.testing.assert_allclose(total, expected, rtol=1e-4)
    np.testing.assert_allclose(total, full, rtol=1e-6)
    np.testing.assert_allclose(slot_grad, grad, rtol=1e-5, atol=1e-7)
    assert int(kept['num_kept']) == int(stats['num_kept']) == 6


def test_segm_loss_against_numpy():
  rng = np.random.default_rng(5)
  logits = rng.normal(0, 2, (2, H3, H3, 2)).astype(np.float32)
  masks = _box_masks(_random_boxes(rng, (2, 3)), 16)
  labels = rng.integers(1, 3, (2, 3)).astype(np.int32)
  valid = np.array([[True, True, False], [True, False, True]])
  np.testing.assert_allclose(SEGM(logits, masks, labels, valid),
                             _segm_np(logits, masks, labels, valid), rtol=1e-5)
  only_first = SEGM(logits, masks, labels, valid, frames=np.array([True, False]))
  np.testing.assert_allclose(only_first, _segm_np(logits[:1], masks[:1], labels[:1], valid[:1]),
                             rtol=1e-5)


def _finite(tree):
  return all(np.isfinite(x).all() for x in jax.tree.leaves(tree))


def test_head_loss_normalisation_and_terms():
  head_out, protos = _head_out(0)
  targets = _numpy(TARGETS(_batch('mixed'), 'motion'))
  (loss, terms), grads = _run(HEAD_LOSS, head_out, protos, targets)
  gt_index, state = _numpy(MATCH(targets))
  num_pos = int((state == 1).sum())
  assert num_pos > 0 and float(terms['num_pos']) == num_pos
  assert (state[1:] != 1).all() and float(terms['num_neg_frames']) == 2
  assert (state[2] == -1).any()                   # the crowd neutralises anchors
  labels = np.where(state == 1, 1, 0)
  matched = np.take_along_axis(targets['boxes'], gt_index[..., None], 1)
  conf_np = _conf_np(head_out['class_logits'], labels, state, 3) / num_pos
  np.testing.assert_allclose(terms['conf'], conf_np, rtol=1e-5)
  np.testing.assert_allclose(
      terms['box'], BOX(head_out['box_deltas'], matched, ANCHORS, state) / num_pos, rtol=1e-5)
  valid = targets['valid'] & ~targets['crowd']
  segm_np = _segm_np(head_out['segm_logits'], targets['masks'],
                     targets['labels'], valid) / B
  np.testing.assert_allclose(terms['segm'], segm_np, rtol=1e-5)
  total = sum(float(terms[k]) for k in ('conf', 'box', 'mask', 'segm', 'fp'))
  np.testing.assert_allclose(loss, total, rtol=1e-6)
  assert float(terms['mask']) > 0 and float(terms['fp']) > 0
  assert _finite((loss, terms, grads))


def test_masks_downsampled_on_the_host_give_the_same_loss():
  # The pipeline ships the GT masks at the losses' sizes (pipeline.make_loader(mask_sizes=...)),
  # downsampled in NumPy with the losses' own resize: the loss and its gradients are unchanged.
  head_out, protos = _head_out(1)
  batch = _batch('mixed')
  rng = np.random.default_rng(0)
  batch['masks'] = (batch['masks'] & (rng.random(batch['masks'].shape) < 0.8)).astype(np.uint8)
  small = dict(batch, masks=mask_lib.image_masks(batch['masks'].reshape(B * N, H, H), (HP, HP)),
               segm_masks=mask_lib.image_masks(batch['masks'].reshape(B * N, H, H), (H3, H3)))
  assert isinstance(small['masks'], np.ndarray)
  small = {k: v.reshape(B, N, *v.shape[1:]) if 'masks' in k else v for k, v in small.items()}
  full = _run(HEAD_LOSS, head_out, protos, _numpy(TARGETS(batch, 'motion')))
  host = _run(HEAD_LOSS, head_out, protos, _numpy(TARGETS(small, 'motion')))
  assert float(full[0][1]['mask']) > 0 and float(full[0][1]['segm']) > 0
  jax.tree.map(np.testing.assert_array_equal, host, full)
  # The segmentation term reads `segm_masks`, the mask term `masks`.
  blank = dict(small, segm_masks=np.zeros_like(small['segm_masks']))
  terms = _run(HEAD_LOSS, head_out, protos, _numpy(TARGETS(blank, 'motion')))[0][1]
  assert terms['mask'] == full[0][1]['mask'] and terms['segm'] != full[0][1]['segm']


def _fp_raw_np(class_logits, state, num_negatives=16):
  """Sum over frames without positives of their hardest negatives' mean CE, / B."""
  total = 0.0
  for b in range(len(state)):
    if (state[b] == 1).any():
      continue
    bg_nll = -_log_softmax_np(class_logits[b])[:, 0]
    kept = _hardest_np(bg_nll, state[b] == 0, num_negatives)
    total += bg_nll[kept].mean() if kept else 0.0
  return total / len(state)


@pytest.mark.parametrize('negative_fg_logit', [-4.0, 8.0])
def test_fp_share_is_capped(negative_fg_logit):
  head_out, protos = _head_out(1)
  logits = head_out['class_logits'].copy()
  logits[1:, :, 1] = negative_fg_logit            # negative frames: confident background / not
  logits[1:, :, 0] = 0.0
  head_out['class_logits'] = logits
  targets = _numpy(TARGETS(_batch('mixed'), 'motion'))
  (_, terms), grads = _run(HEAD_LOSS, head_out, protos, targets)
  state = _numpy(MATCH(targets))[1]
  fp_raw = _fp_raw_np(logits, state)
  cap = 0.5 * float(terms['conf'])
  np.testing.assert_allclose(terms['fp'], min(fp_raw, cap), rtol=1e-5)
  assert (fp_raw > cap) == (negative_fg_logit > 0)
  # The gradient still lowers the foreground logits of the negative frame's kept anchors.
  fg_grad = grads[0]['class_logits'][1, :, 1]
  assert (fg_grad >= 0).all() and (fg_grad > 0).sum() == 16


def test_negative_only_batch():
  head_out, protos = _head_out(2)
  targets = _numpy(TARGETS(_batch('negative'), 'motion'))
  (loss, terms), grads = _run(HEAD_LOSS, head_out, protos, targets)
  state = _numpy(MATCH(targets))[1]
  assert (state == 0).all()
  segm_np = _segm_np(head_out['segm_logits'], targets['masks'],
                     targets['labels'], targets['valid']) / B
  fp_np = _fp_raw_np(head_out['class_logits'], state)
  np.testing.assert_allclose(terms['fp'], fp_np, rtol=1e-5)
  np.testing.assert_allclose(loss, fp_np + segm_np, rtol=1e-5)
  for key in ('conf', 'box', 'mask', 'num_pos'):
    assert float(terms[key]) == 0.0
  assert float(terms['num_neg_frames']) == B
  assert _finite((loss, grads)) and np.abs(grads[0]['class_logits']).sum() > 0

  (loss_off, terms_off), grads_off = _run(HEAD_LOSS_OFF, head_out, protos, targets)
  assert float(loss_off) == 0.0 and float(terms_off['fp']) == 0.0
  assert all(np.abs(g).max() == 0.0 for g in jax.tree.leaves(grads_off))


def test_fp_off_keeps_negative_frames_out():
  head_out, protos = _head_out(3)
  targets = _numpy(TARGETS(_batch('mixed'), 'motion'))
  (loss, terms), grads = _run(HEAD_LOSS_OFF, head_out, protos, targets)
  assert float(terms['fp']) == 0.0 and _finite((loss, grads))
  segm_np = _segm_np(head_out['segm_logits'][:1], targets['masks'][:1],
                     targets['labels'][:1], targets['valid'][:1]) / B
  np.testing.assert_allclose(terms['segm'], segm_np, rtol=1e-5)
  for key in grads[0]:
    assert np.abs(grads[0][key][1:]).max() == 0.0, key


def test_sgd_on_negative_frames_lowers_foreground_scores():
  # A tiny linear stand-in for the head: class_logits = features @ W. The gradient w.r.t. W
  # follows from the head_loss gradient w.r.t. the logits by the chain rule.
  rng = np.random.default_rng(4)
  features = rng.normal(0, 1, (B, A, 6))
  weights = rng.normal(0, 0.5, (6, 2))
  head_out, protos = _head_out(4)
  targets = _numpy(TARGETS(_batch('negative'), 'motion'))

  def max_fg_score(w):
    logits = features @ w
    return (1 / (1 + np.exp(logits[..., 0] - logits[..., 1]))).max()

  start = max_fg_score(weights)
  for _ in range(5):
    head_out['class_logits'] = (features @ weights).astype(np.float32)
    _, grads = _run(HEAD_LOSS, head_out, protos, targets)
    weights = weights - 0.5 * np.einsum('baf,bac->fc', features, grads[0]['class_logits'])
  assert max_fg_score(weights) < start - 0.05
