"""YOLACT/SSD-style joint augmentation of one sample: frame, motion input, boxes and masks.

A sample is a dict with `image` uint8 [H, W, 3] RGB, optionally `pair` uint8 [H, W, 3] (the paired
frame) and `flow` float32 [H, W, 2], and per instance `boxes` float32 [N, 4] (pixel corner form),
`masks` uint8 [N, H, W], `classes`, `moving` (int [N]) and `crowd` (bool [N]); other keys
(`image_id`) pass through. Geometry moves every pixel-grid array together; photometric changes touch
the RGB frames only (the pair gets the same change as the frame, flow none). Flow follows the
project's convention (`flow[y, x] = (dx, dy)` on the annotated frame's grid): a mirror negates dx, a
resize by (sx, sy) scales (dx, dy) by (sx, sy), expand, zoom and crop shift nothing (a zoom is an
expand or a crop; the one resize to the output size scales the flow).
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from imseg_jax import config as config_lib
from imseg_jax.data import inputs

INSTANCE_KEYS = ('boxes', 'masks', 'classes', 'moving', 'crowd')
FRAME_KEYS = ('image', 'pair')

# SSD's random-crop modes: None = keep the frame; else (min IoU, max IoU) with a kept box.
_CROP_MODES = (None, (0.1, None), (0.3, None), (0.7, None), (0.9, None), (None, None))
_CROP_TRIALS = 50        # crop windows tried per mode (SSD)
_CROP_MODE_TRIES = 20    # modes tried before giving up and keeping the frame (YOLACT: no limit)
_MASK_CHANNELS = 4       # masks resized at once: OpenCV's fast paths take up to 4 channels


def augment(sample: dict, rng: np.random.Generator, aug_cfg, out_hw: tuple[int, int]) -> dict:
  """Photometric, mirror, expand, zoom, SSD crop, resize to `out_hw`; drops small or emptied
  instances.

  The zoom (`scale_range`, `scale_prob`; not YOLACT's) shows objects at other pixel sizes than
  the frame gives them: with probability `scale_prob` it draws s log-uniform in `scale_range`;
  s > 1 keeps a window 1/s the size of the (expanded) frame at a random place, its boxes clipped
  to the window and those left outside dropped; s < 1 puts the frame at a random place of a
  mean-colour canvas 1/s its size, as the expand does. The crop then picks its window in what the
  zoom shows, so with or without a crop every object ends up s times the size it would have had.
  With `scale_prob` 0 it draws nothing: the samples are those of the code without the zoom.

  The crop is attempted with probability `crop_prob` (YOLACT: 1, every sample; one mode in six
  keeps the whole frame) under `crop_iou_rule`. After the resize an instance is kept when its box
  is wider and taller than `min_box_px` and its mask is not empty. YOLACT compares its pixel box
  sizes with 4/550 (a fraction meant for normalised boxes), so in effect it drops no box: the
  default 4/550 px does the same; 4.0 drops boxes under 4 px as intended. An instance whose mask
  vanished in the resize is always dropped (YOLACT would keep it with an empty mask target).
  With probability `flow_speed_prob` the flow is multiplied by v, log-uniform in
  `flow_speed_range` (a frame-rate change: every motion v times as far per frame); with 0 it
  draws nothing. The flow's blur and noise come later (`degrade_flow`). With `aug_cfg.enabled`
  False this is `resize_sample` alone.

  The random draws come first and only move boxes: the expand and the zoom define a canvas (mean
  colour, zero flow and masks around the frame; each side up to `expand_max_ratio` /
  `scale_range[0]` times the frame's) that is never built, the crop picks a window of it, and
  each array is then made at `out_hw` from just the part of the frame inside the window
  (`_render`): the result is that of distorting, mirroring, expanding, zooming, cropping and
  resizing whole arrays in turn, without their cost, and with one resize per array, whose factors
  (the flow's too) are those from the window to `out_hw`. Output masks are uint8 {0, 1}.
  """
  if not aug_cfg.enabled:
    return resize_sample(sample, out_hw)
  config_lib.check_augment(aug_cfg)
  h, w = sample['image'].shape[:2]
  boxes = np.asarray(sample['boxes'], np.float32).reshape(-1, 4)
  distort = _photometric(rng, aug_cfg.photometric_prob)
  # YOLACT mirrors after expand and crop; both are left-right symmetric, so mirroring first gives
  # the same distribution on a smaller frame.
  mirror = rng.random() < aug_cfg.mirror_prob
  if mirror:
    boxes = np.stack([w - boxes[:, 2], boxes[:, 1], w - boxes[:, 0], boxes[:, 3]], axis=1)
  kept = np.arange(len(boxes))                     # the numbers of the instances still in
  canvas_h, canvas_w, left, top = h, w, 0, 0
  if rng.random() < aug_cfg.expand_prob:
    ratio = rng.uniform(1, aug_cfg.expand_max_ratio)
    left = int(rng.uniform(0, w * ratio - w))
    top = int(rng.uniform(0, h * ratio - h))
    canvas_h, canvas_w = int(h * ratio), int(w * ratio)
    boxes = boxes + np.array([left, top, left, top], np.float32)
  if aug_cfg.scale_prob and rng.random() < aug_cfg.scale_prob:
    x0, y0, canvas_w, canvas_h = _zoom_window(rng, aug_cfg.scale_range, canvas_h, canvas_w)
    left, top = left - x0, top - y0
    boxes = np.clip(boxes - np.array([x0, y0, x0, y0], np.float32), 0,
                    np.array([canvas_w, canvas_h, canvas_w, canvas_h], np.float32))
    # Kept while any of the box is in the window, not by the crop's centre rule: an object left in
    # sight without its label would teach the heads it is background. The rules after the resize
    # (min_box_px, empty mask) drop the slivers.
    inside = (boxes[:, 2:] > boxes[:, :2]).all(axis=1)
    kept, boxes = kept[inside], boxes[inside]
  window = (0, 0, canvas_w, canvas_h)
  if rng.random() < aug_cfg.crop_prob:
    crowd = np.asarray(sample['crowd'], bool).reshape(-1)[kept]
    found = _find_crop(boxes, crowd, canvas_h, canvas_w, rng, aug_cfg.crop_iou_rule)
    if found is not None:
      rect, inside = found
      window = tuple(int(v) for v in rect)
      kept = kept[inside]
      boxes = np.concatenate([np.maximum(boxes[inside, :2], rect[:2]),
                              np.minimum(boxes[inside, 2:], rect[2:])], axis=1) - rect[[0, 1, 0, 1]]
  view = _View(window, left, top, mirror)
  s = _select({k: v for k, v in sample.items() if k not in ('boxes', 'masks')}, kept)
  fill = tuple(int(v) for v in np.round(inputs.MEAN_RGB))
  for key in FRAME_KEYS:
    if key in s:
      s[key] = _render(s[key], view, out_hw, fill, distort)
  sx, sy = out_hw[1] / (window[2] - window[0]), out_hw[0] / (window[3] - window[1])
  if 'flow' in s:
    # The mirror's dx negation after the resize: bilinear weights commute with it exactly.
    speed = 1.0
    if aug_cfg.flow_speed_prob and rng.random() < aug_cfg.flow_speed_prob:
      lo, hi = aug_cfg.flow_speed_range
      speed = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    s['flow'] = _scale_flow(_render(s['flow'], view, out_hw, (0, 0)),
                            (-sx if mirror else sx) * speed, sy * speed)
  s['masks'] = _render_masks(sample['masks'], kept, view, out_hw)
  s['boxes'] = boxes * np.array([sx, sy, sx, sy], np.float32)
  wh = s['boxes'][:, 2:] - s['boxes'][:, :2]                       # [N, 2]
  keep = (wh > aug_cfg.min_box_px).all(axis=1) & s['masks'].any(axis=(1, 2))
  return _select(s, keep)


class _View(NamedTuple):
  """Where a window (x1, y1, x2, y2) of the (virtual) expanded and zoomed canvas lies on the
  frame, which sits at (`left`, `top`) of the canvas (negative where a zoom-in cut the canvas
  out of the frame), mirrored when `mirror`."""
  window: tuple[int, int, int, int]
  left: int
  top: int
  mirror: bool

  def overlap(self, h: int, w: int) -> tuple[slice, slice, tuple[int, int, int, int]] | None:
    """The frame's rows and columns (unmirrored) inside the window and the margins (top,
    bottom, left, right) around them in the window; None if the window misses the frame."""
    x1, y1, x2, y2 = self.window
    ox1, ox2 = max(x1, self.left), min(x2, self.left + w)
    oy1, oy2 = max(y1, self.top), min(y2, self.top + h)
    if ox1 >= ox2 or oy1 >= oy2:
      return None
    u1, u2 = ox1 - self.left, ox2 - self.left                      # columns of the mirrored frame
    cols = slice(w - u2, w - u1) if self.mirror else slice(u1, u2)
    return (slice(oy1 - self.top, oy2 - self.top), cols,
            (oy1 - y1, y2 - oy2, ox1 - x1, x2 - ox2))


def _render(array: np.ndarray, view: _View, out_hw: tuple[int, int], fill: tuple,
            change=None) -> np.ndarray:
  """The window of `view` of a frame or flow [H, W, C] resized (bilinear) to `out_hw`.

  Only the frame's part inside the window is touched: cropped, changed by `change` (the
  photometric distortion), mirrored, then bordered by `fill` to the window's size: the very input
  a resize of the expanded and cropped whole array would get.
  """
  x1, y1, x2, y2 = view.window
  part = view.overlap(*array.shape[:2])
  if part is None:
    windowed = np.empty((y2 - y1, x2 - x1, array.shape[2]), array.dtype)
    windowed[:] = fill
  else:
    rows, cols, margins = part
    crop = array[rows, cols]
    if change is not None:
      crop = change(crop)
    if view.mirror:
      crop = cv2.flip(crop, 1)
    windowed = (cv2.copyMakeBorder(crop, *margins, cv2.BORDER_CONSTANT, value=fill)
                if any(margins) else crop)
  return cv2.resize(windowed, out_hw[::-1], interpolation=cv2.INTER_LINEAR)


def _render_masks(masks: np.ndarray, kept: np.ndarray, view: _View,
                  out_hw: tuple[int, int]) -> np.ndarray:
  """`_render` of the masks [N, H, W] numbered in `kept` [n] (zero around the frame), each resized
  bilinearly as 0/255 and thresholded at one half: uint8 {0, 1} [n, oh, ow].

  The masks go through the resize four at a time as the channels of one image: the values of one
  resize per mask in a fraction of the time (more channels take OpenCV's slower generic path).
  Their window is zeroed lazily (np.zeros), so the memory of an expanded canvas that the resize
  never reads is never written either.
  """
  out_h, out_w = out_hw
  resized = np.zeros((len(kept), out_h, out_w), np.uint8)
  part = view.overlap(*masks.shape[1:])
  if part is None:                                # no frame pixel in the window: all zero
    return resized
  if masks.dtype != np.uint8:
    masks = (masks != 0).view(np.uint8)
  rows, cols, margins = part
  top, _, left, _ = margins
  x1, y1, x2, y2 = view.window
  for i in range(0, len(kept), _MASK_CHANNELS):
    channels = cv2.merge([masks[k, rows, cols] for k in kept[i:i + _MASK_CHANNELS]])
    channels = cv2.threshold(channels, 0, 255, cv2.THRESH_BINARY)[1]  # non-zero -> 255
    if view.mirror:
      channels = cv2.flip(channels, 1)
    if any(margins):
      crop = channels.reshape(*channels.shape[:2], -1)
      channels = np.zeros((y2 - y1, x2 - x1, crop.shape[2]), np.uint8)
      channels[top:top + crop.shape[0], left:left + crop.shape[1]] = crop
    scaled = cv2.resize(channels, (out_w, out_h), interpolation=cv2.INTER_LINEAR)
    above = cv2.threshold(scaled, 127, 1, cv2.THRESH_BINARY)[1]     # 1 where > 127
    resized[i:i + _MASK_CHANNELS] = above.reshape(out_h, out_w, -1).transpose(2, 0, 1)
  return resized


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
    s['flow'] = _scale_flow(cv2.resize(s['flow'], (out_w, out_h), interpolation=cv2.INTER_LINEAR),
                            sx, sy)
  s['masks'] = resize_binary_masks(s['masks'], out_hw)
  s['boxes'] = (np.asarray(s['boxes'], np.float32).reshape(-1, 4)
                * np.array([sx, sy, sx, sy], np.float32))
  return s


def _scale_flow(flow: np.ndarray, sx: float, sy: float) -> np.ndarray:
  """`flow` [H, W, 2] as float32 times (float32(sx), float32(sy)), in place for a float32 array:
  the values of NumPy's broadcast product, which on a last axis of 2 takes ten times as long."""
  flow = np.asarray(flow, np.float32)
  return cv2.multiply(flow, (float(np.float32(sx)), float(np.float32(sy)), 0, 0), dst=flow)


def degrade_flow(s: dict, rng: np.random.Generator, aug_cfg) -> dict:
  """With probability `aug_cfg.flow_blur_prob`, sample `s` with its flow [H, W, 2] (output px)
  smoothed by a Gaussian of sigma uniform in `flow_blur_sigma` plus per-pixel Gaussian noise of
  std uniform in [0, `flow_noise`], as an estimator (DIS) smooths and perturbs a flow field; with
  0, `s` itself and no draw. The last step of a training sample (after `augment` and the pasted
  movers, so their flow is degraded as the rest is)."""
  if not aug_cfg.flow_blur_prob or rng.random() >= aug_cfg.flow_blur_prob:
    return s
  sigma = rng.uniform(*aug_cfg.flow_blur_sigma)
  noise = rng.uniform(0.0, aug_cfg.flow_noise)
  blurred = cv2.GaussianBlur(s['flow'], (0, 0), sigma)
  return {**s, 'flow': blurred + rng.normal(0.0, noise, blurred.shape).astype(np.float32)}


def resize_binary_masks(masks: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
  """Bilinear resize of binary masks [N, H, W] (non-zero = object) thresholded at one half.

  Returns uint8 {0, 1} [N, oh, ow].
  """
  masks = np.asarray(masks)
  n, h, w = masks.shape
  return _render_masks(masks, np.arange(n), _View((0, 0, w, h), 0, 0, False), out_hw)


def _select(s: dict, keep: np.ndarray) -> dict:
  """Keeps the instances `keep` selects: a bool mask [N] or their numbers."""
  for key in INSTANCE_KEYS:
    if key in s:
      s[key] = s[key][keep]
  return s


def _zoom_window(rng: np.random.Generator, scale_range, h: int, w: int
                 ) -> tuple[int, int, int, int]:
  """Draws the zoom of an h x w canvas: s log-uniform in `scale_range`, then the canvas of the
  zoomed sample as (x0, y0, width, height) in the old one's pixels: round(w / s) x round(h / s)
  at a uniform integer position, inside the old canvas for s > 1 and around it for s < 1."""
  lo, hi = scale_range
  scale = np.exp(rng.uniform(np.log(lo), np.log(hi)))
  zoom_w, zoom_h = max(1, round(w / scale)), max(1, round(h / scale))
  x0 = int(rng.integers(min(0, w - zoom_w), max(0, w - zoom_w) + 1))
  y0 = int(rng.integers(min(0, h - zoom_h), max(0, h - zoom_h) + 1))
  return x0, y0, zoom_w, zoom_h


def _photometric(rng: np.random.Generator, prob: float):
  """Draws SSD's photometric distortion; returns the function applying it to RGB uint8 pixels
  (the same one for `image` and `pair`; per pixel, so it may see a crop only), or None when
  nothing changes."""
  brightness = rng.uniform(-32, 32) if rng.random() < prob else None
  contrast_first = rng.random() < 0.5
  contrast = rng.uniform(0.5, 1.5) if rng.random() < prob else None
  saturation = rng.uniform(0.5, 1.5) if rng.random() < prob else None
  hue = rng.uniform(-18, 18) if rng.random() < prob else None
  if brightness is None and contrast is None and saturation is None and hue is None:
    return None

  hsv_change = saturation is not None or hue is not None

  def value_table(table: np.ndarray, first: bool) -> np.ndarray:
    """The steps before (`first`) or after the HSV change, on float32 values [256]."""
    if first and brightness is not None:
      table = np.clip(table + brightness, 0, 255)
    if contrast is not None and contrast_first == first:
      table = np.clip(table * contrast, 0, 255)
    return table

  # Brightness and contrast change each value alone, so on uint8 pixels they are a table lookup
  # (the same float32 arithmetic); without an HSV change the whole distortion is one.
  table = value_table(np.arange(256, dtype=np.float32), True)
  if not hsv_change:
    table = np.rint(value_table(table, False)).astype(np.uint8)

  def distort(rgb: np.ndarray) -> np.ndarray:
    if not hsv_change:
      return cv2.LUT(rgb, table)
    hsv = cv2.cvtColor(cv2.LUT(rgb, table), cv2.COLOR_RGB2HSV)   # H in degrees, S in [0, 1]
    if saturation is not None:
      sat = hsv[..., 1]
      sat *= saturation
      np.clip(sat, 0, 1, out=sat)
    if hue is not None:                           # np.mod(h + hue, 360) for |hue| < 360, faster
      h = hsv[..., 0]
      h += hue
      np.subtract(h, 360, out=h, where=h >= 360)
      np.add(h, 360, out=h, where=h < 0)
    img = value_table(np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0, 255), False)
    return np.rint(img).astype(np.uint8)
  return distort


def _iou_with(boxes: np.ndarray, rects: np.ndarray) -> np.ndarray:
  """IoU of corner boxes [N, 4] with corner rectangles [T, 4]: [T, N]."""
  lt = np.maximum(boxes[None, :, :2], rects[:, None, :2])
  rb = np.minimum(boxes[None, :, 2:], rects[:, None, 2:])
  wh = np.clip(rb - lt, 0, None)
  inter = wh[..., 0] * wh[..., 1]
  area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
  rect_area = (rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])
  return inter / np.maximum(area + rect_area[:, None] - inter, 1e-9)


def _window_passes(overlap: np.ndarray, mode: tuple, rule: str) -> np.ndarray:
  """Whether crop windows with IoUs `overlap` [..., N] against the boxes satisfy `mode` [...].

  'ssd', SSD's intent: some box overlaps the window by at least the mode's min IoU (and none by
  more than its max). 'yolact', YOLACT's check as written: the window is rejected only when some
  IoU is below the min *and* some above the max; no mode bounds the max, so no window is ever
  rejected and every mode is a free crop. YOLACT's author kept it so: the SSD rule halved mAP in
  his early training.
  """
  min_iou = -np.inf if mode[0] is None else mode[0]
  max_iou = np.inf if mode[1] is None else mode[1]
  low, high = overlap.min(-1), overlap.max(-1)
  if rule == 'ssd':
    return (high >= min_iou) & (low <= max_iou)
  return ~((low < min_iou) & (high > max_iou))


def _crop_windows(rng: np.random.Generator, h: int, w: int):
  """One mode's `_CROP_TRIALS` window draws in an h x w canvas: the windows of the right aspect
  [T, 4] (integer corners), and the generator's doubles used up to the end of each, then by all.

  A trial draws its width and height (`rng.uniform(0.3 * w, w)`, `rng.uniform(0.3 * h, h)`) and,
  when their aspect is kept, its left and top. `uniform(low, high)` is low + (high - low) times
  the next double, so the doubles are drawn at once and used in the same order."""
  u = rng.random(4 * _CROP_TRIALS).tolist()
  rects, used, i = [], [], 0
  for _ in range(_CROP_TRIALS):
    cw, ch = 0.3 * w + (w - 0.3 * w) * u[i], 0.3 * h + (h - 0.3 * h) * u[i + 1]
    i += 2
    if not 0.5 <= ch / cw <= 2:
      continue
    left, top = (w - cw) * u[i], (h - ch) * u[i + 1]
    i += 2
    rects.append((int(left), int(top), int(left + cw), int(top + ch)))
    used.append(i)
  return np.array(rects, np.float32).reshape(-1, 4), used + [i]


def _find_crop(boxes: np.ndarray, crowd, h: int, w: int, rng: np.random.Generator,
               iou_rule: str) -> tuple[np.ndarray, np.ndarray] | None:
  """SSD's crop search in an h x w canvas with `boxes` [N, 4]: a window [4] (integer corners) and
  the kept instances [N], or None.

  Each mode's trials are drawn at once and checked together; the generator is then rewound to
  the end of the first window kept, so it draws on exactly as a trial-by-trial search would."""
  crowd = np.asarray(crowd, bool).reshape(-1)
  # The window must keep a regular (non-crowd) box centre; a frame of crowds only keeps any.
  regular = ~crowd if (~crowd).any() else np.ones_like(crowd)
  centres = (boxes[:, :2] + boxes[:, 2:]) / 2                      # [N, 2]
  for _ in range(_CROP_MODE_TRIES):
    mode = _CROP_MODES[rng.integers(len(_CROP_MODES))]
    if mode is None:
      return None
    start = rng.bit_generator.state
    rects, used = _crop_windows(rng, h, w)
    inside = ((rects[:, None, :2] < centres) & (centres < rects[:, None, 2:])).all(-1)  # [T, N]
    if boxes.shape[0]:
      kept = (_window_passes(_iou_with(boxes[regular], rects), mode, iou_rule)
              & (inside & regular).any(-1))
    else:
      kept = np.ones(len(rects), bool)
    first = int(np.argmax(kept)) if kept.any() else len(rects)
    rng.bit_generator.state = start               # then the doubles the search used
    rng.random(used[first])
    if first < len(rects):
      return rects[first], inside[first]
  return None
