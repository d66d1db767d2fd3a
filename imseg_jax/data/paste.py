"""Camouflaged movers: patches of a training frame's own background pasted into it, some moving.

A model trained on one renderer's scenes can learn what its movers look like (a car on a road, a
walker on a pavement) instead of how they move, and then misses movers of another look (docs/
heldout.md). This augmentation (`data.augment.paste_prob`, motion input 'rgb_of' only; not
YOLACT's) adds objects whose look says nothing: each is a random shape filled with the pixels of
another place of the same frame. A moving one gets the flow under it plus one velocity of its own
and a motion label; a decoy, drawn the same way, keeps the flow under it and no label. Both have
the same pasted edges, so only the flow tells them apart.

It runs after `augment.augment`, on the sample at the output size (flow in output pixels), with
the sample's generator: with `paste_prob` 0 it draws nothing.
"""

from __future__ import annotations

import cv2
import numpy as np

_SHAPES = ('ellipse', 'upright', 'blob')
_PLACE_TRIES = 10        # positions tried per patch before it is left out


def paste_movers(s: dict, rng: np.random.Generator, aug_cfg, max_instances: int) -> dict:
  """With probability `aug_cfg.paste_prob`, pastes 1..`paste_max` movers and 0..`paste_max`
  decoys into sample `s` (augmented, at the output size, with `flow`); returns the new sample.

  Patches avoid every instance already in the frame (their labels stay true) and each other, so
  a position is redrawn up to `_PLACE_TRIES` times and a patch that finds none is left out; movers
  are added only while the frame has fewer than `max_instances` instances, so no pasted mover is
  cut by the batch's padding. A mover's speed is log-uniform in `paste_speed` (output pixels per
  frame) in a uniform direction; it gets class 0 (no category: the semantic head ignores it) and
  moving 1.
  """
  if not aug_cfg.paste_prob or rng.random() >= aug_cfg.paste_prob:
    return s
  image, flow = s['image'], s['flow']
  h, w = image.shape[:2]
  taken = s['masks'].any(axis=0) if len(s['masks']) else np.zeros((h, w), bool)
  num_movers = int(rng.integers(1, aug_cfg.paste_max + 1))
  num_decoys = int(rng.integers(0, aug_cfg.paste_max + 1))
  image, flow = image.copy(), flow.copy()
  min_side = int(np.floor(aug_cfg.min_box_px)) + 1     # the box survives augment's discard rule
  masks, boxes = [], []
  for i in range(num_movers + num_decoys):
    moving = i < num_movers
    shape = _shape_mask(rng, h, w, min_side)
    at = None if shape is None else _place(shape, taken, rng)
    if at is None or (moving and len(s['boxes']) + len(masks) >= max_instances):
      continue
    (y, x), (ph, pw) = at, shape.shape
    sy, sx = int(rng.integers(h - ph + 1)), int(rng.integers(w - pw + 1))    # its pixels' place
    region = (slice(y, y + ph), slice(x, x + pw))
    np.copyto(image[region], image[sy:sy + ph, sx:sx + pw].copy(), where=shape[..., None])
    if moving:
      speed = np.exp(rng.uniform(*np.log(aug_cfg.paste_speed)))
      angle = rng.uniform(0, 2 * np.pi)
      velocity = np.array([np.cos(angle), np.sin(angle)], np.float32) * np.float32(speed)
      flow[region][shape] += velocity
      mask = np.zeros((h, w), np.uint8)
      mask[region] = shape
      masks.append(mask)
      boxes.append((x, y, x + pw, y + ph))           # the shape is cropped to its tight box
    taken[region] |= shape
  out = dict(s, image=image, flow=flow)
  if masks:
    n = len(masks)
    out['masks'] = np.concatenate([s['masks'], np.stack(masks)])
    out['boxes'] = np.concatenate([s['boxes'], np.asarray(boxes, np.float32)])
    out['classes'] = np.concatenate([s['classes'], np.zeros(n, s['classes'].dtype)])
    out['moving'] = np.concatenate([s['moving'], np.ones(n, s['moving'].dtype)])
    out['crowd'] = np.concatenate([s['crowd'], np.zeros(n, bool)])
  return out


def _shape_mask(rng: np.random.Generator, h: int, w: int, min_side: int) -> np.ndarray | None:
  """A random object silhouette, bool [ph, pw], in its own tight box: an ellipse, an upright
  thin body (a walker's or an animal's proportions) or a blob of three overlapping ellipses.
  Its size is log-uniform between 3% and 30% of the frame's shorter side; None when drawing
  left a side under `min_side` pixels."""
  kind = _SHAPES[int(rng.integers(len(_SHAPES)))]
  side = np.exp(rng.uniform(np.log(0.03), np.log(0.3))) * min(h, w)
  if kind == 'upright':
    ph, pw = side * 2, side * rng.uniform(0.25, 0.6)
  else:
    aspect = np.exp(rng.uniform(np.log(0.5), np.log(2.0)))
    ph, pw = side * np.sqrt(aspect), side / np.sqrt(aspect)
  least = min_side * (2 if kind == 'blob' else 1)      # a blob's ellipses fill half its box
  ph, pw = max(least, int(round(ph))), max(least, int(round(pw)))
  canvas = np.zeros((ph, pw), np.uint8)
  # Pixel centres run from 0 to side - 1: an ellipse about the middle with these semi-axes
  # touches all four sides of the canvas.
  cy0, cx0 = (ph - 1) / 2, (pw - 1) / 2
  if kind == 'blob':
    ellipses = [((cx0 + rng.uniform(-0.2, 0.2) * pw, cy0 + rng.uniform(-0.2, 0.2) * ph),
                 (pw * rng.uniform(0.2, 0.3), ph * rng.uniform(0.2, 0.3))) for _ in range(3)]
  else:
    ellipses = [((cx0, cy0), (cx0, cy0))]
  for (cx, cy), (ax, ay) in ellipses:
    # Drawn at 1/16 px (shift 4), so that small shapes keep their sub-pixel size.
    cv2.ellipse(canvas, (int(cx * 16), int(cy * 16)), (int(ax * 16), int(ay * 16)),
                float(rng.uniform(-15, 15)), 0, 360, 1, -1, cv2.LINE_8, 4)
  ys, xs = np.nonzero(canvas)
  if len(ys) == 0:
    return None
  tight = canvas[ys.min():ys.max() + 1, xs.min():xs.max() + 1].astype(bool)
  return tight if min(tight.shape) >= min_side else None


def _place(shape: np.ndarray, taken: np.ndarray, rng: np.random.Generator):
  """A random top-left corner (y, x) at which `shape` lies wholly inside the frame and clear of
  `taken` (bool [H, W]); None when `_PLACE_TRIES` corners all fail or the shape does not fit."""
  h, w = taken.shape
  ph, pw = shape.shape
  if ph > h or pw > w:
    return None
  for _ in range(_PLACE_TRIES):
    y, x = int(rng.integers(h - ph + 1)), int(rng.integers(w - pw + 1))
    if not (taken[y:y + ph, x:x + pw] & shape).any():
      return y, x
  return None
