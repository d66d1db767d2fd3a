"""YOLACT/SSD-style joint augmentation of one sample: frame, motion input, boxes and masks.

A sample is a dict with `image` uint8 [H, W, 3] RGB, optionally `pair` uint8 [H, W, 3] (the paired
frame) and `flow` float32 [H, W, 2], and per instance `boxes` float32 [N, 4] (pixel corner form),
`masks` uint8 [N, H, W], `classes`, `moving` (int [N]) and `crowd` (bool [N]); other keys
(`image_id`) pass through. Geometry moves every pixel-grid array together; photometric changes touch
the RGB frames only (the pair gets the same change as the frame, flow none). Flow follows the
project's convention (`flow[y, x] = (dx, dy)` on the annotated frame's grid): a mirror negates dx, a
resize by (sx, sy) scales (dx, dy) by (sx, sy), expand and crop shift nothing.
"""

from __future__ import annotations

import cv2
import numpy as np

from imseg_jax.data import inputs

INSTANCE_KEYS = ('boxes', 'masks', 'classes', 'moving', 'crowd')
FRAME_KEYS = ('image', 'pair')

# SSD's random-crop modes: None = keep the frame; else (min IoU, max IoU) with a kept box.
_CROP_MODES = (None, (0.1, None), (0.3, None), (0.7, None), (0.9, None), (None, None))
_CROP_TRIALS = 50        # crop windows tried per mode (SSD)
_CROP_MODE_TRIES = 20    # modes tried before giving up and keeping the frame (YOLACT: no limit)
CROP_IOU_RULES = ('yolact', 'ssd')   # values of data.augment.crop_iou_rule (see _window_passes)


def augment(sample: dict, rng: np.random.Generator, aug_cfg, out_hw: tuple[int, int]) -> dict:
  """Photometric, mirror, expand, SSD crop, resize to `out_hw`; drops small or emptied instances.

  The crop is attempted with probability `crop_prob` (YOLACT: 1, every sample; one mode in six
  keeps the whole frame) under `crop_iou_rule`. After the resize an instance is kept when its box
  is wider and taller than `min_box_px` and its mask is not empty. YOLACT compares its pixel box
  sizes with 4/550 (a fraction meant for normalised boxes), so in effect it drops no box: the
  default 4/550 px does the same; 4.0 drops boxes under 4 px as intended. An instance whose mask
  vanished in the resize is always dropped (YOLACT would keep it with an empty mask target).
  With `aug_cfg.enabled` False this is `resize_sample` alone.
  """
  if not aug_cfg.enabled:
    return resize_sample(sample, out_hw)
  if aug_cfg.crop_iou_rule not in CROP_IOU_RULES:
    raise ValueError(f'data/augment.py: data.augment.crop_iou_rule must be one of '
                     f'{CROP_IOU_RULES}, got {aug_cfg.crop_iou_rule!r}')
  s = dict(sample)
  s['boxes'] = np.asarray(s['boxes'], np.float32).reshape(-1, 4)
  _photometric(s, rng, aug_cfg.photometric_prob)
  # YOLACT mirrors after expand and crop; both are left-right symmetric, so mirroring first gives
  # the same distribution on a smaller frame.
  if rng.random() < aug_cfg.mirror_prob:
    s = _mirror(s)
  if rng.random() < aug_cfg.expand_prob:
    s = _expand(s, rng, aug_cfg.expand_max_ratio)
  if rng.random() < aug_cfg.crop_prob:
    s = _random_crop(s, rng, aug_cfg.crop_iou_rule)
  s = resize_sample(s, out_hw)
  wh = s['boxes'][:, 2:] - s['boxes'][:, :2]                       # [N, 2]
  keep = (wh > aug_cfg.min_box_px).all(axis=1) & s['masks'].any(axis=(1, 2))
  return _select(s, keep)


def resize_sample(sample: dict, out_hw: tuple[int, int]) -> dict:
  """Resizes frames, flow (vectors scaled by the resize) and masks to `out_hw`, boxes with them."""
  out_h, out_w = out_hw
  h, w = sample['image'].shape[:2]
  if (h, w) == (out_h, out_w):
    return dict(sample)
  sx, sy = out_w / w, out_h / h
  s = dict(sample)
  for key in FRAME_KEYS:
    if key in s:
      s[key] = cv2.resize(s[key], (out_w, out_h), interpolation=cv2.INTER_LINEAR)
  if 'flow' in s:
    flow = cv2.resize(s['flow'], (out_w, out_h), interpolation=cv2.INTER_LINEAR)
    s['flow'] = (flow * np.array([sx, sy], np.float32)).astype(np.float32)
  s['masks'] = resize_binary_masks(s['masks'], out_hw)
  s['boxes'] = (np.asarray(s['boxes'], np.float32).reshape(-1, 4)
                * np.array([sx, sy, sx, sy], np.float32))
  return s


def resize_binary_masks(masks: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
  """Bilinear resize of binary masks [N, H, W] (non-zero = object) thresholded at one half.

  Returns uint8 {0, 1} [N, oh, ow]; masks are resized one at a time (no large transposes).
  """
  masks = np.asarray(masks)
  out_h, out_w = out_hw
  resized = np.zeros((masks.shape[0], out_h, out_w), np.uint8)
  for i, mask in enumerate(masks):
    scaled = cv2.resize((mask > 0).view(np.uint8) * np.uint8(255), (out_w, out_h),
                        interpolation=cv2.INTER_LINEAR)
    np.greater(scaled, 127, out=resized[i].view(bool))
  return resized


def _select(s: dict, keep: np.ndarray) -> dict:
  """Keeps the instances where `keep` [N] is true."""
  for key in INSTANCE_KEYS:
    if key in s:
      s[key] = s[key][keep]
  return s


def _photometric(s: dict, rng: np.random.Generator, prob: float) -> None:
  """SSD's photometric distortion, drawn once and applied identically to `image` and `pair`."""
  brightness = rng.uniform(-32, 32) if rng.random() < prob else None
  contrast_first = rng.random() < 0.5
  contrast = rng.uniform(0.5, 1.5) if rng.random() < prob else None
  saturation = rng.uniform(0.5, 1.5) if rng.random() < prob else None
  hue = rng.uniform(-18, 18) if rng.random() < prob else None
  if brightness is None and contrast is None and saturation is None and hue is None:
    return
  for key in FRAME_KEYS:
    if key not in s:
      continue
    img = s[key].astype(np.float32)
    if brightness is not None:
      img = np.clip(img + brightness, 0, 255)
    if contrast is not None and contrast_first:
      img = np.clip(img * contrast, 0, 255)
    if saturation is not None or hue is not None:
      hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)                   # H in degrees, S in [0, 1]
      if saturation is not None:
        hsv[..., 1] = np.clip(hsv[..., 1] * saturation, 0, 1)
      if hue is not None:
        hsv[..., 0] = np.mod(hsv[..., 0] + hue, 360)
      img = np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0, 255)
    if contrast is not None and not contrast_first:
      img = np.clip(img * contrast, 0, 255)
    s[key] = np.round(img).astype(np.uint8)


def _expand(s: dict, rng: np.random.Generator, max_ratio: float) -> dict:
  """Places the frame on a canvas up to `max_ratio` times larger (mean colour, zero flow/masks)."""
  h, w = s['image'].shape[:2]
  ratio = rng.uniform(1, max_ratio)
  left = int(rng.uniform(0, w * ratio - w))
  top = int(rng.uniform(0, h * ratio - h))
  out_h, out_w = int(h * ratio), int(w * ratio)
  s = dict(s)
  fill = np.round(inputs.MEAN_RGB).astype(np.uint8)
  for key in FRAME_KEYS:
    if key in s:
      canvas = np.empty((out_h, out_w, 3), np.uint8)
      canvas[:] = fill
      canvas[top:top + h, left:left + w] = s[key]
      s[key] = canvas
  if 'flow' in s:
    flow = np.zeros((out_h, out_w, 2), np.float32)
    flow[top:top + h, left:left + w] = s['flow']
    s['flow'] = flow
  masks = np.zeros((s['masks'].shape[0], out_h, out_w), np.uint8)
  masks[:, top:top + h, left:left + w] = s['masks']
  s['masks'] = masks
  s['boxes'] = s['boxes'] + np.array([left, top, left, top], np.float32)
  return s


def _iou_with(boxes: np.ndarray, rect: np.ndarray) -> np.ndarray:
  """IoU of corner boxes [N, 4] with one corner rectangle [4]."""
  lt = np.maximum(boxes[:, :2], rect[:2])
  rb = np.minimum(boxes[:, 2:], rect[2:])
  inter = np.prod(np.clip(rb - lt, 0, None), axis=1)
  area = np.prod(boxes[:, 2:] - boxes[:, :2], axis=1)
  rect_area = np.prod(rect[2:] - rect[:2])
  return inter / np.maximum(area + rect_area - inter, 1e-9)


def _window_passes(overlap: np.ndarray, mode: tuple, rule: str) -> bool:
  """Whether a crop window with IoUs `overlap` [N] against the boxes satisfies `mode`.

  'ssd', SSD's intent: some box overlaps the window by at least the mode's min IoU (and none by
  more than its max). 'yolact', YOLACT's check as written: the window is rejected only when some
  IoU is below the min *and* some above the max; no mode bounds the max, so no window is ever
  rejected and every mode is a free crop. YOLACT's author kept it so: the SSD rule halved mAP in
  his early training.
  """
  min_iou = -np.inf if mode[0] is None else mode[0]
  max_iou = np.inf if mode[1] is None else mode[1]
  if rule == 'ssd':
    return overlap.max() >= min_iou and overlap.min() <= max_iou
  return not (overlap.min() < min_iou and overlap.max() > max_iou)


def _find_crop(s: dict, rng: np.random.Generator,
               iou_rule: str) -> tuple[np.ndarray, np.ndarray] | None:
  """SSD's crop search: a window [4] (integer corners) and the kept instances [N], or None."""
  h, w = s['image'].shape[:2]
  boxes = s['boxes']
  crowd = np.asarray(s['crowd'], bool).reshape(-1)
  # The window must keep a regular (non-crowd) box centre; a frame of crowds only keeps any.
  regular = ~crowd if (~crowd).any() else np.ones_like(crowd)
  centres = (boxes[:, :2] + boxes[:, 2:]) / 2                      # [N, 2]
  for _ in range(_CROP_MODE_TRIES):
    mode = _CROP_MODES[rng.integers(len(_CROP_MODES))]
    if mode is None:
      return None
    for _ in range(_CROP_TRIALS):
      cw, ch = rng.uniform(0.3 * w, w), rng.uniform(0.3 * h, h)
      if not 0.5 <= ch / cw <= 2:
        continue
      left, top = rng.uniform(0, w - cw), rng.uniform(0, h - ch)
      rect = np.array([int(left), int(top), int(left + cw), int(top + ch)], np.float32)
      inside = ((rect[:2] < centres) & (centres < rect[2:])).all(axis=1)   # [N]
      if not boxes.shape[0]:
        return rect, inside
      if not _window_passes(_iou_with(boxes[regular], rect), mode, iou_rule):
        continue
      if not (inside & regular).any():
        continue
      return rect, inside
  return None


def _random_crop(s: dict, rng: np.random.Generator, iou_rule: str) -> dict:
  """SSD random sample crop; boxes whose centre leaves the window are dropped, the rest clipped."""
  found = _find_crop(s, rng, iou_rule)
  if found is None:
    return s
  rect, inside = found
  x1, y1, x2, y2 = (int(v) for v in rect)
  s = _select(dict(s), inside)
  for key in (*FRAME_KEYS, 'flow'):
    if key in s:
      s[key] = np.ascontiguousarray(s[key][y1:y2, x1:x2])
  s['masks'] = np.ascontiguousarray(s['masks'][:, y1:y2, x1:x2])
  offset = np.array([x1, y1, x1, y1], np.float32)
  s['boxes'] = np.concatenate([np.maximum(s['boxes'][:, :2], rect[:2]),
                               np.minimum(s['boxes'][:, 2:], rect[2:])], axis=1) - offset
  return s


def _mirror(s: dict) -> dict:
  """Horizontal flip of frames, flow (dx negated), masks and boxes."""
  w = s['image'].shape[1]
  s = dict(s)
  for key in FRAME_KEYS:
    if key in s:
      s[key] = cv2.flip(s[key], 1)
  if 'flow' in s:
    s['flow'] = cv2.flip(s['flow'], 1) * np.array([-1, 1], np.float32)
  s['masks'] = s['masks'][:, :, ::-1].copy()
  boxes = s['boxes']
  s['boxes'] = np.stack([w - boxes[:, 2], boxes[:, 1], w - boxes[:, 0], boxes[:, 3]], axis=1)
  return s
