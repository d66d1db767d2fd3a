"""YOLACT's training losses for one prediction head, with false-positive suppression.

All functions are pure jnp, jit-compatible with static shapes and differentiable with respect to
the network outputs; `loss_cfg` is `config.loss` (read at trace time). Every term function returns
an *unnormalised, weighted* sum over the batch; `head_loss` matches anchors and normalises.

With P the number of positive anchors in the batch, B the batch size and w_conf, w_box, w_mask,
w_segm the weights of `loss_cfg`:

  conf = w_conf * sum over frames with positives of the softmax CE over their positives and their
         neg_pos_ratio * (their positives) hardest negatives (OHEM, ranked by -log p(background))
         / max(P, 1)
  box  = w_box * sum over positives of smooth-L1 (beta 1) of the SSD-coded deltas / max(P, 1)
  mask = w_mask * sum over kept positives (at most max_masks per frame, random, each frame rescaled
         by its positives / its kept) of the per-pixel BCE inside the matched GT box grown by one
         prototype pixel, divided by the GT box area in prototype pixels (at least 1) / max(P, 1)
  segm = w_segm * sum over frames of the per-pixel BCE of `segm_logits` against the per-class union
         of GT masks at H3 x W3, divided by H3 * W3 / B

False-positive suppression. The paper says in one sentence that frames with no moving object stay
in training and that the loss pushes down the confidences of false positives there; how is not
given. What follows is this project's formulation, and its two hyperparameters (fp_num_negatives =
16, fp_max_share = 0.5) are its own choices, not the paper's. For each *negative frame* f (no
positive anchor), let fp_f be the mean of -log p(background) over its fp_num_negatives hardest
negative anchors (fewer if it has fewer; 0 if none), and

  fp_raw = w_conf * sum over negative frames of fp_f / B
  fp     = fp_raw * min(1, fp_max_share * sg(conf) / sg(fp_raw))   when P > 0
  fp     = fp_raw                                                  when P = 0

where sg is stop-gradient (the ratio is 1 when fp_raw = 0). So with positives in the batch the
negative frames never add more than fp_max_share times the positive frames' confidence loss, yet
their gradient keeps its direction; a batch of negative frames only (P = 0, every frame negative)
gets the mean of fp_f per negative frame. With `fp_suppression` False, negative frames contribute
nothing at all (as in YOLACT): fp = 0 and they are left out of `segm` too, so a batch of negative
frames has loss exactly 0.

  loss = conf + box + mask + segm + fp
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from imseg_jax import boxes as box_lib
from imseg_jax import config as config_lib
from imseg_jax import masks as mask_lib
from imseg_jax.models import yolact



def task_targets(batch, head: str) -> dict:
  """Ground truth of one head from a pipeline batch (docs/architecture.md).

  Returns boxes [B, N, 4], labels [B, N] int32, masks [B, N, H, W] (the mask loss's; at any
  size), segm_masks (the segmentation loss's: the batch's `segm_masks` if it has them, else
  `masks`), valid [B, N] bool and crowd [B, N] bool. 'motion': label 1 for moving objects;
  static objects (and static crowds) are background, so valid = valid & moving; a moving crowd
  stays a crowd. 'semantic': labels are the classes 1..C, valid as given; an object of a category
  outside data.categories (class 0) is an ignore region (crowd). `crowd` is always a subset of
  `valid`.
  """
  valid = jnp.asarray(batch['valid']).astype(bool)
  if head == 'motion':
    valid = valid & (jnp.asarray(batch['moving']) == 1)
    labels = valid.astype(jnp.int32)
    crowd = jnp.asarray(batch['crowd']).astype(bool) & valid
  elif head == 'semantic':
    labels = jnp.where(valid, jnp.asarray(batch['classes']), 0).astype(jnp.int32)
    crowd = (jnp.asarray(batch['crowd']).astype(bool) | (labels == 0)) & valid
  else:
    raise ValueError(f'imseg_jax/losses.py: unknown head {head!r}, expected one of '
                     f'{config_lib.HEADS}')
  return dict(boxes=jnp.asarray(batch['boxes'], jnp.float32), labels=labels,
              masks=jnp.asarray(batch['masks']),
              segm_masks=jnp.asarray(batch.get('segm_masks', batch['masks'])), valid=valid,
              crowd=crowd)


def mask_sizes(model_cfg, height: int, width: int) -> dict:
  """The sizes the losses use the GT masks at, for `model_cfg`'s network on an input of `height` x
  `width`: `masks` at the prototypes' resolution, `segm_masks` at P3's. A pipeline batch with
  masks at these sizes (`pipeline.make_loader(mask_sizes=...)`) gives the same losses as one at
  the input size."""
  return {'masks': yolact.prototype_shape(height, width, yolact.protonet_upsample(model_cfg)),
          'segm_masks': yolact.level_shapes(height, width)[0]}


# Static bound of the OHEM selection's top-k (per frame): a batch whose frames all keep at most this
# many negatives ranks them with `jax.lax.top_k` of this size; otherwise with a full top-k (a sort).
_OHEM_TOP_K = 512


def hard_negatives(scores: jax.Array, candidates: jax.Array, num_keep,
                   max_keep: int | None = None) -> jax.Array:
  """The `num_keep` candidates of highest score of one image.

  scores [A] float (not NaN), candidates [A] bool, num_keep int scalar (may be traced) -> bool [A].
  Ties go to the lower index (+0 and -0 are equal), as in a stable descending sort. max_keep, a
  static bound num_keep never exceeds (default A), sets the size of the `jax.lax.top_k` that ranks
  the candidates: top_k orders equal values by index, so its first num_keep entries are exactly
  the stable sort's first num_keep, at a fraction of a sort's cost when max_keep << A.
  """
  ranked = jax.lax.stop_gradient(scores)
  ranked = jnp.where(candidates, jnp.where(ranked == 0, 0.0, ranked), -jnp.inf)
  k = ranked.shape[0] if max_keep is None else min(max_keep, ranked.shape[0])
  _, top = jax.lax.top_k(ranked, k)                                   # [k]
  kept = jnp.zeros(ranked.shape, bool).at[top].set(jnp.arange(k) < num_keep)
  return candidates & kept


def _within_bound(needed, bound: int, full: int, compute):
  """`compute(bound)` when the traced scalar `needed` <= `bound`, else `compute(full)`: one
  `lax.cond`, so only one branch runs. The static bounds of OHEM and the mask loss: a smaller
  static shape for the usual batch, the full one for the rest. `compute(full)` alone when
  `bound` >= `full`."""
  if bound >= full:
    return compute(full)
  return jax.lax.cond(needed <= bound, lambda: compute(bound), lambda: compute(full))


def _batch_hard_negatives(scores, candidates, num_keep, max_keep: int | None = None):
  """`hard_negatives` of every frame: scores, candidates [B, A], num_keep [B] or a scalar.

  Without a static `max_keep` the top-k is `_OHEM_TOP_K` when every frame keeps at most that many
  (one `lax.cond` for the whole batch, so only one branch runs) and the whole row otherwise.
  """
  num_keep = jnp.broadcast_to(num_keep, scores.shape[:1])
  select = lambda k: jax.vmap(functools.partial(hard_negatives, max_keep=k))(
      scores, candidates, num_keep)
  if max_keep is not None:
    return select(max_keep)
  return _within_bound(jnp.max(num_keep), _OHEM_TOP_K, scores.shape[1], select)


def _log_probs(class_logits):
  return jax.nn.log_softmax(class_logits.astype(jnp.float32), axis=-1)  # [B, A, C+1]


def confidence_loss(class_logits, labels, state, loss_cfg):
  """OHEM softmax cross-entropy over frames with positives.

  class_logits [B, A, C+1], labels [B, A] int (the class of each positive; ignored elsewhere),
  state [B, A] (1 positive, 0 negative, -1 neutral). Per frame, the neg_pos_ratio * num_pos
  negatives of highest -log p(background) are kept; a frame without positives keeps none.
  Returns (conf_weight * summed CE, {'num_pos', 'num_neg'}).
  """
  log_probs = _log_probs(class_logits)
  positive = state == 1
  num_pos = positive.sum(axis=1)                                       # [B]
  kept = _batch_hard_negatives(-log_probs[..., 0], state == 0,
                               loss_cfg.neg_pos_ratio * num_pos)       # [B, A]
  target = jnp.where(positive, labels, 0).astype(jnp.int32)
  ce = -jnp.take_along_axis(log_probs, target[..., None], axis=-1)[..., 0]  # [B, A]
  total = loss_cfg.conf_weight * jnp.where(positive | kept, ce, 0.0).sum()
  return total, {'num_pos': num_pos.sum(), 'num_neg': kept.sum()}


def negative_frame_loss(class_logits, state, loss_cfg):
  """False-positive suppression term of the frames with no positive anchor.

  Per negative frame: mean -log p(background) over its fp_num_negatives hardest negatives.
  Returns (conf_weight * sum of these means, number of negative frames).
  """
  bg_nll = -_log_probs(class_logits)[..., 0]                           # [B, A]
  negative_frame = ~(state == 1).any(axis=1)                           # [B]
  kept = _batch_hard_negatives(bg_nll, state == 0, loss_cfg.fp_num_negatives,
                               max_keep=loss_cfg.fp_num_negatives) & negative_frame[:, None]
  per_frame = jnp.where(kept, bg_nll, 0.0).sum(axis=1) / jnp.maximum(kept.sum(axis=1), 1)
  return loss_cfg.conf_weight * per_frame.sum(), negative_frame.sum()


def box_loss(box_deltas, matched_boxes, anchors, state, loss_cfg):
  """box_weight * smooth-L1 (beta 1) of box_deltas [B, A, 4] against the SSD coding of the
  matched GT corner boxes [B, A, 4] w.r.t. anchors [A, 4] (centre), summed over positives."""
  targets = box_lib.encode(matched_boxes, jnp.asarray(anchors, jnp.float32)[None])
  diff = jnp.abs(box_deltas.astype(jnp.float32) - targets)
  smooth_l1 = jnp.where(diff < 1.0, 0.5 * diff * diff, diff - 0.5)
  return loss_cfg.box_weight * jnp.where((state == 1)[..., None], smooth_l1, 0.0).sum()


def _bce_with_logits(logits, targets):
  return jax.nn.softplus(logits) - logits * targets


def _frame_mask_loss(prototypes, coeffs, gt_masks, gt_boxes, gt_index, positive, key, max_masks):
  """Mask loss of one frame before the weight: see `mask_loss`. Returns (sum, num_kept)."""
  hp, wp = prototypes.shape[:2]
  num_slots = min(max_masks, positive.shape[0])
  priority = jnp.where(positive, jax.random.uniform(key, positive.shape), -1.0)
  _, slot = jax.lax.top_k(priority, num_slots)                         # [M]
  kept = positive[slot]                                                # [M]
  gt = gt_index[slot]                                                  # [M]
  targets = mask_lib.image_masks(gt_masks > 0, (hp, wp))[gt].astype(jnp.float32)  # [M, Hp, Wp]
  boxes = gt_boxes[gt]                                                 # [M, 4]
  logits = mask_lib.mask_logits(prototypes.astype(jnp.float32), coeffs[slot].astype(jnp.float32))
  bce = jnp.where(mask_lib.box_window(boxes, hp, wp, padding=1),
                  _bce_with_logits(logits, targets), 0.0)              # [M, Hp, Wp]
  size = jnp.maximum(boxes[:, 2:] - boxes[:, :2], 0.0) * jnp.array([wp, hp], jnp.float32)
  per_mask = bce.sum(axis=(1, 2)) / jnp.maximum(size[:, 0] * size[:, 1], 1.0)  # [M]
  num_kept = kept.sum()
  rescale = positive.sum() / jnp.maximum(num_kept, 1)
  return rescale * jnp.where(kept, per_mask, 0.0).sum(), num_kept


# Static bound of the mask loss's slots per frame tried first: a batch whose frames all have at most
# this many positives computes this many masks a frame instead of max_masks (one `lax.cond` for the
# batch; the same kept positives, so the same loss). In 300 of the default's training batches
# (IoU 0.3 matching) the frame with the most positives had 19 at the median and 42 at most; 98%
# of the batches stayed within 32.
_MASK_SLOTS = 32


def mask_loss(prototypes, mask_coeffs, gt_masks, gt_boxes, gt_index, state, loss_cfg, rng,
              slots: int = _MASK_SLOTS):
  """YOLACT's lincomb mask loss.

  prototypes [B, Hp, Wp, K], mask_coeffs [B, A, K], gt_masks [B, N, H, W], gt_boxes [B, N, 4]
  (corner), gt_index / state [B, A] from `match`. GT masks are bilinearly downsampled to Hp x Wp
  (no antialiasing) and thresholded at 0.5; at most max_masks positives per frame are used (a
  random subset drawn with `rng`, the frame's sum rescaled by num_pos / num_kept). Each mask's BCE
  of sigmoid(P @ c^T) is summed inside its matched GT box grown by 1 prototype pixel and divided by
  the box area in prototype pixels (at least 1).
  A frame computes a mask per slot, kept or not. When every frame has at most `slots` (< max_masks)
  positives, each gets `slots` slots instead of max_masks: every positive is kept either way.
  Returns (mask_weight * summed loss, {'num_kept'}).
  """
  keys = jax.random.split(rng, state.shape[0])
  positive = state == 1

  def frames(max_masks):
    frame_loss = functools.partial(_frame_mask_loss, max_masks=max_masks)
    return jax.vmap(frame_loss)(prototypes, mask_coeffs, gt_masks, gt_boxes, gt_index, positive,
                                keys)

  sums, kept = _within_bound(positive.sum(axis=1).max(), slots,
                             min(loss_cfg.max_masks, state.shape[1]), frames)
  return loss_cfg.mask_weight * sums.sum(), {'num_kept': kept.sum()}


def _frame_segm_loss(segm_logits, gt_masks, labels, valid):
  h3, w3, num_classes = segm_logits.shape
  small = mask_lib.image_masks(gt_masks > 0, (h3, w3)).astype(jnp.float32)  # [N, H3, W3]
  onehot = jax.nn.one_hot(labels - 1, num_classes) * valid[:, None]    # [N, C]
  targets = (jnp.einsum('nc,nhw->hwc', onehot, small) > 0).astype(jnp.float32)
  return _bce_with_logits(segm_logits.astype(jnp.float32), targets).sum() / (h3 * w3)


def segm_loss(segm_logits, gt_masks, labels, valid, loss_cfg, frames=None):
  """Auxiliary semantic segmentation loss (before the division by the batch size).

  segm_logits [B, H3, W3, C]; gt_masks [B, N, H, W]; labels [B, N] in 1..C; valid [B, N] marks
  the instances that paint their class (crowds excluded); frames [B] bool selects the frames that
  contribute (default all). Per frame: BCE summed over pixels and classes against the per-class
  union of the GT masks downsampled to H3 x W3 (bilinear, thresholded at 0.5), divided by H3 * W3.
  Returns segm_weight * the sum over frames.
  """
  per_frame = jax.vmap(_frame_segm_loss)(segm_logits, gt_masks, labels, valid)  # [B]
  if frames is not None:
    per_frame = jnp.where(frames, per_frame, 0.0)
  return loss_cfg.segm_weight * per_frame.sum()


def match_batch(anchors, targets, loss_cfg):
  """`boxes.match` over the batch: -> gt_index [B, A] int32, state [B, A] int32."""
  matcher = functools.partial(box_lib.match, pos_iou=loss_cfg.pos_iou, neg_iou=loss_cfg.neg_iou,
                              crowd_ioa=loss_cfg.crowd_ioa)
  return jax.vmap(matcher, in_axes=(None, 0, 0, 0))(
      jnp.asarray(anchors, jnp.float32), targets['boxes'], targets['valid'], targets['crowd'])


def head_loss(head_out, prototypes, targets, anchors, loss_cfg, rng, axis_name=None):
  """Total loss of one head (formula in the module docstring).

  With `axis_name` (inside `jax.pmap`/`shard_map` over that axis) the normalisers P and B and the
  fp cap are taken over the whole global batch, so each device returns its share of the global
  loss: the shares (and their gradients) sum to the single-device result on the same batch.
  The returned terms are this device's shares too (`num_pos`, `num_neg_frames` its counts).

  head_out: {'box_deltas' [B, A, 4], 'class_logits' [B, A, C+1], 'mask_coeffs' [B, A, K],
  'segm_logits' [B, H3, W3, C] (optional)}; prototypes [B, Hp, Wp, K]; targets from
  `task_targets`; anchors [A, 4] centre form; rng: key for the mask subset.
  Returns (loss, terms) with terms 'conf', 'box', 'mask', 'segm', 'fp', 'num_pos',
  'num_neg_frames', 'loss' (float32 scalars).
  """
  total = (lambda x: jax.lax.psum(x, axis_name)) if axis_name else (lambda x: x)
  batch_size = total(jnp.float32(targets['boxes'].shape[0]))
  gt_index, state = match_batch(anchors, targets, loss_cfg)            # [B, A]
  positive = state == 1
  labels = jnp.where(positive, jnp.take_along_axis(targets['labels'], gt_index, axis=1), 0)
  matched_boxes = jnp.take_along_axis(targets['boxes'], gt_index[..., None], axis=1)  # [B, A, 4]

  local_pos = positive.sum().astype(jnp.float32)
  num_pos = total(local_pos)
  norm = jnp.maximum(num_pos, 1.0)
  conf = confidence_loss(head_out['class_logits'], labels, state, loss_cfg)[0] / norm
  box = box_loss(head_out['box_deltas'], matched_boxes, anchors, state, loss_cfg) / norm
  mask = mask_loss(prototypes, head_out['mask_coeffs'], targets['masks'], targets['boxes'],
                   gt_index, state, loss_cfg, rng)[0] / norm

  fp_sum, num_neg_frames = negative_frame_loss(head_out['class_logits'], state, loss_cfg)
  if loss_cfg.fp_suppression:
    fp_raw = fp_sum / batch_size
    ratio = loss_cfg.fp_max_share * jax.lax.stop_gradient(total(conf)) / jnp.maximum(
        jax.lax.stop_gradient(total(fp_raw)), 1e-12)
    fp = fp_raw * jnp.where(num_pos > 0, jnp.minimum(ratio, 1.0), 1.0)
    segm_frames = None
  else:
    fp = jnp.zeros((), jnp.float32)
    segm_frames = positive.any(axis=1)

  if 'segm_logits' in head_out:
    segm = segm_loss(head_out['segm_logits'], targets['segm_masks'], targets['labels'],
                     targets['valid'] & ~targets['crowd'], loss_cfg, segm_frames) / batch_size
  else:
    segm = jnp.zeros((), jnp.float32)

  loss = conf + box + mask + segm + fp
  terms = {'conf': conf, 'box': box, 'mask': mask, 'segm': segm, 'fp': fp, 'num_pos': local_pos,
           'num_neg_frames': num_neg_frames.astype(jnp.float32), 'loss': loss}
  return loss, terms
