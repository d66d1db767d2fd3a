"""Joint augmentation keeps frames, motion, boxes and masks consistent."""

import cv2
import numpy as np
import pytest

from imseg_jax import config as config_lib
from imseg_jax.data import augment as augment_lib
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import inputs

H, W = 48, 64
# The pair is the frame moved by the affine map p' = A p + t: flow (A - I) p + t varies in x and y.
MOTION_A = np.array([[1.0, 0.06], [-0.04, 1.0]])
MOTION_T = np.array([4.0, -2.0])


def aug_cfg(**overrides):
  cfg = config_lib.base_config().data.augment
  cfg.update(dict(photometric_prob=0.0, expand_prob=0.0, crop_prob=0.0, mirror_prob=0.0,
                  min_box_px=0.0))
  cfg.update(overrides)
  return cfg


def texture(moved=False):
  """Smooth RGB texture (periods of 14-24 px); `moved`: as seen in the pair (A^-1 (p' - t))."""
  ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
  if moved:
    xs, ys = np.einsum('ij,jhw->ihw', np.linalg.inv(MOTION_A),
                       np.stack([xs - MOTION_T[0], ys - MOTION_T[1]]))
  channels = [128 + 50 * np.sin(2 * np.pi * (xs / 19 + ys / 23) + c)
              + 40 * np.cos(2 * np.pi * (xs / 14 - ys / 17) + 2 * c) for c in range(3)]
  return np.clip(np.stack(channels, -1), 0, 255).round().astype(np.uint8)


def rect_mask(x1, y1, x2, y2, h=H, w=W):
  mask = np.zeros((h, w), np.uint8)
  mask[y1:y2, x1:x2] = 1
  return mask


def make_sample(rects=((4, 6, 24, 30), (30, 10, 60, 40), (40, 30, 50, 44)), crowd=None):
  """A frame, its moved pair, the exact flow between them and rectangle instances."""
  n = len(rects)
  ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
  flow = np.einsum('ij,jhw->hwi', MOTION_A - np.eye(2), np.stack([xs, ys])) + MOTION_T
  return {
      'image': texture(),
      'pair': texture(moved=True),                        # pair[y + dy, x + dx] = frame[y, x]
      'flow': flow.astype(np.float32),
      'boxes': np.array(rects, np.float32).reshape(-1, 4),
      'masks': np.stack([rect_mask(*r) for r in rects]) if n else np.zeros((0, H, W), np.uint8),
      'classes': np.arange(1, n + 1, dtype=np.int32),
      'moving': (np.arange(n) % 2).astype(np.int32),
      'crowd': np.zeros(n, bool) if crowd is None else np.asarray(crowd, bool),
      'image_id': 7,
  }


def warp_error(s):
  """Mean |warp(pair, flow) - image| where the flow points inside the pair."""
  h, w = s['image'].shape[:2]
  ys, xs = np.mgrid[0:h, 0:w]
  tx, ty = xs + s['flow'][..., 0], ys + s['flow'][..., 1]
  inside = (tx >= 0) & (tx <= w - 1) & (ty >= 0) & (ty <= h - 1)
  warped = flow_lib.warp(s['pair'], s['flow']).astype(np.float32)
  return np.abs(warped - s['image'].astype(np.float32))[inside].mean()


def assert_samples_equal(a, b):
  assert a.keys() == b.keys()
  for key in a:
    np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=key)


def mask_boxes(masks):
  """Tight pixel corner boxes [N, 4] of non-empty masks."""
  boxes = []
  for m in masks:
    ys, xs = np.nonzero(m)
    boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
  return np.array(boxes, np.float32).reshape(-1, 4)


def test_test_sample_pair_and_flow_agree():
  assert warp_error(make_sample()) < 1.5


def test_mirror_twice_is_identity():
  s = make_sample()
  cfg = aug_cfg(mirror_prob=1.0)
  once = augment_lib.augment(s, np.random.default_rng(0), cfg, (H, W))
  assert not np.array_equal(once['image'], s['image'])
  twice = augment_lib.augment(once, np.random.default_rng(1), cfg, (H, W))
  assert_samples_equal(twice, s)


def test_mirrored_flow_warps_mirrored_pair():
  s = make_sample()
  m = augment_lib.augment(s, np.random.default_rng(0), aug_cfg(mirror_prob=1.0), (H, W))
  np.testing.assert_array_equal(m['image'], s['image'][:, ::-1])
  np.testing.assert_array_equal(m['flow'][..., 0], -s['flow'][..., 0])
  assert warp_error(m) < 1.5
  assert warp_error({**m, 'flow': s['flow']}) > 10     # without negating dx it does not warp
  np.testing.assert_array_equal(m['boxes'], mask_boxes(m['masks']))


@pytest.mark.parametrize('out_hw', [(36, 48), (72, 80)])
def test_resized_flow_warps_resized_pair(out_hw):
  s = make_sample()
  r = augment_lib.resize_sample(s, out_hw)
  sx, sy = out_hw[1] / W, out_hw[0] / H
  np.testing.assert_allclose(r['flow'].mean((0, 1)), s['flow'].mean((0, 1)) * [sx, sy], rtol=1e-3)
  assert r['image'].shape == (*out_hw, 3) and r['masks'].shape == (3, *out_hw)
  assert warp_error(r) < 3
  assert warp_error({**r, 'flow': r['flow'] / np.float32([sx, sy])}) > 10
  np.testing.assert_allclose(r['boxes'], s['boxes'] * np.array([sx, sy, sx, sy]), rtol=1e-6)
  np.testing.assert_allclose(mask_boxes(r['masks']), r['boxes'], atol=1)


def test_photometric_same_on_pair_never_on_flow():
  s = make_sample()
  s['pair'] = s['image'].copy()
  out = augment_lib.augment(s, np.random.default_rng(3), aug_cfg(photometric_prob=1.0), (H, W))
  assert np.abs(out['image'].astype(int) - s['image']).mean() > 2
  np.testing.assert_array_equal(out['pair'], out['image'])
  np.testing.assert_array_equal(out['flow'], s['flow'])
  np.testing.assert_array_equal(out['masks'], s['masks'])


def test_expand_and_crop_keep_boxes_on_masks_and_a_centre():
  s = make_sample()
  cfg = aug_cfg(expand_prob=0.5, crop_prob=1.0, mirror_prob=0.5, photometric_prob=0.5)
  changed = 0
  for seed in range(40):
    out = augment_lib.augment(s, np.random.default_rng(seed), cfg, (H, W))
    n = len(out['boxes'])
    assert n >= 1                                         # the crop keeps a box centre
    assert out['masks'].shape == (n, H, W) and out['flow'].shape == (H, W, 2)
    assert all(len(out[k]) == n for k in augment_lib.INSTANCE_KEYS)
    assert out['masks'].any(axis=(1, 2)).all()
    np.testing.assert_allclose(mask_boxes(out['masks']), out['boxes'], atol=1.5)
    assert (out['boxes'] >= 0).all() and (out['boxes'][:, [0, 2]] <= W).all()
    changed += not np.array_equal(out['image'], s['image'])
  assert changed > 20


def test_crop_and_mirror_keep_flow_on_the_pair():
  s = make_sample()
  for seed in range(20):
    out = augment_lib.augment(s, np.random.default_rng(seed),
                              aug_cfg(crop_prob=1.0, mirror_prob=0.5), (H, W))
    assert warp_error(out) < 3


def test_crop_drops_instances_whose_centre_leaves():
  s = make_sample()
  seen = set()
  for seed in range(30):
    out = augment_lib.augment(s, np.random.default_rng(seed), aug_cfg(crop_prob=1.0), (H, W))
    seen.add(len(out['boxes']))
    assert set(out['classes']) <= {1, 2, 3}
  assert 1 in seen or 2 in seen                            # some crops lost an instance


def test_negative_frame_crops_to_zero_instances():
  s = make_sample(rects=())
  cfg = aug_cfg(crop_prob=1.0, expand_prob=0.5)
  outputs = [augment_lib.augment(s, np.random.default_rng(seed), cfg, (H, W)) for seed in range(10)]
  for out in outputs:
    assert out['boxes'].shape == (0, 4) and out['masks'].shape == (0, H, W)
    assert out['image'].shape == (H, W, 3)
  assert any(not np.array_equal(out['image'], s['image']) for out in outputs)


def test_crowd_only_centres_do_not_satisfy_the_crop():
  s = make_sample(crowd=[True, True, False])
  for seed in range(20):
    out = augment_lib.augment(s, np.random.default_rng(seed), aug_cfg(crop_prob=1.0), (H, W))
    assert (~out['crowd']).any()


def test_small_and_empty_instances_are_dropped():
  # Widths 20, 2, 4 and 5 px; the third instance's mask is emptied.
  rects = ((4, 6, 24, 30), (30, 10, 32, 40), (40, 30, 50, 44), (52, 2, 57, 20), (8, 36, 12, 46))
  s = make_sample(rects=rects)
  s['masks'][2] = 0
  # YOLACT's rule (the default, 4/550 px) keeps every box with a mask, the 2 px one too.
  default = augment_lib.augment(s, np.random.default_rng(0), aug_cfg(min_box_px=4 / 550), (H, W))
  np.testing.assert_array_equal(default['classes'], [1, 2, 4, 5])
  # 4 px: a box must be wider and taller than 4 px (the 4 px wide one goes too).
  out = augment_lib.augment(s, np.random.default_rng(0), aug_cfg(min_box_px=4.0), (H, W))
  np.testing.assert_array_equal(out['classes'], [1, 4])
  kept = augment_lib.augment(s, np.random.default_rng(0), aug_cfg(enabled=False, min_box_px=4.0),
                             (H, W))
  np.testing.assert_array_equal(kept['classes'], [1, 2, 3, 4, 5])


def test_yolact_defaults():
  cfg = config_lib.base_config().data.augment
  assert (cfg.crop_prob, cfg.crop_iou_rule, cfg.min_box_px) == (1.0, 'yolact', 4 / 550)


def test_crop_window_rules():
  # Mode (0.3, no max): the SSD rule needs some box at IoU >= 0.3; YOLACT's check never rejects.
  low = np.array([0.05, 0.2])
  assert not augment_lib._window_passes(low, (0.3, None), 'ssd')
  assert augment_lib._window_passes(low, (0.3, None), 'yolact')
  assert augment_lib._window_passes(np.array([0.05, 0.5]), (0.3, None), 'ssd')
  # As written, YOLACT's check rejects only a window with an IoU under the min *and* one over the
  # max, which a bounded mode (none of YOLACT's) would show; the SSD rule accepts that one.
  assert not augment_lib._window_passes(np.array([0.05, 0.6]), (0.1, 0.5), 'yolact')
  assert augment_lib._window_passes(np.array([0.05, 0.6]), (0.1, 0.5), 'ssd')
  assert augment_lib._window_passes(np.array([0.2, 0.6]), (0.1, 0.5), 'yolact')


def test_crop_rate_on_a_small_box():
  # One 4 x 4 px box: every window (at least 0.3 of each side) has IoU < 16 / 276 < 0.1 with it.
  # Modes are drawn uniformly from six: 'keep the frame', 'free', four IoU modes. YOLACT's check
  # lets every mode but 'keep' crop: 5/6 of the samples. Under the SSD rule the IoU modes always
  # fail and draw again, so a sample is cropped when 'free' comes before 'keep': 1/2.
  s = make_sample(rects=((30, 20, 34, 24),))
  rates = {}
  for rule in config_lib.CROP_IOU_RULES:
    cfg = aug_cfg(crop_prob=1.0, crop_iou_rule=rule)
    cropped = [not np.array_equal(
        augment_lib.augment(s, np.random.default_rng(seed), cfg, (H, W))['image'], s['image'])
               for seed in range(120)]
    rates[rule] = np.mean(cropped)
  assert 0.72 < rates['yolact'] < 0.94 and 0.38 < rates['ssd'] < 0.62, rates
  with pytest.raises(ValueError, match='data.augment.crop_iou_rule'):
    augment_lib.augment(s, np.random.default_rng(0), aug_cfg(crop_iou_rule='iou'), (H, W))


def reference_find_crop(boxes, crowd, h, w, rng, rule):
  """SSD's crop search one trial at a time, as SSD and YOLACT write it."""
  regular = ~crowd if (~crowd).any() else np.ones_like(crowd)
  centres = (boxes[:, :2] + boxes[:, 2:]) / 2
  for _ in range(augment_lib._CROP_MODE_TRIES):
    mode = augment_lib._CROP_MODES[rng.integers(len(augment_lib._CROP_MODES))]
    if mode is None:
      return None
    for _ in range(augment_lib._CROP_TRIALS):
      cw, ch = rng.uniform(0.3 * w, w), rng.uniform(0.3 * h, h)
      if not 0.5 <= ch / cw <= 2:
        continue
      left, top = rng.uniform(0, w - cw), rng.uniform(0, h - ch)
      rect = np.array([int(left), int(top), int(left + cw), int(top + ch)], np.float32)
      inside = ((rect[:2] < centres) & (centres < rect[2:])).all(axis=1)
      if not len(boxes):
        return rect, inside
      b = boxes[regular]
      lt, rb = np.maximum(b[:, :2], rect[:2]), np.minimum(b[:, 2:], rect[2:])
      inter = np.prod(np.clip(rb - lt, 0, None), axis=1)
      union = np.prod(b[:, 2:] - b[:, :2], axis=1) + np.prod(rect[2:] - rect[:2]) - inter
      if not augment_lib._window_passes(inter / np.maximum(union, 1e-9), mode, rule):
        continue
      if (inside & regular).any():
        return rect, inside
  return None


def test_crop_search_equals_the_trial_by_trial_search():
  # The search checks each mode's trials at once and rewinds the generator to the first kept
  # window: the same window, the same kept instances and the same draws after it.
  gen = np.random.default_rng(7)
  for case in range(300):
    n, h, w = int(gen.integers(0, 6)), int(gen.integers(20, 200)), int(gen.integers(20, 200))
    xy = gen.uniform(0, [w, h], size=(n, 2))
    boxes = np.concatenate([xy, np.minimum(xy + gen.uniform(1, [w / 2, h / 2], (n, 2)), [w, h])],
                           1).astype(np.float32)
    crowd = gen.random(n) < 0.2
    rule = config_lib.CROP_IOU_RULES[case % 2]
    seed = int(gen.integers(1 << 30))
    ours, theirs = np.random.default_rng(seed), np.random.default_rng(seed)
    got = augment_lib._find_crop(boxes, crowd, h, w, ours, rule)
    want = reference_find_crop(boxes, crowd, h, w, theirs, rule)
    assert (got is None) == (want is None), case
    if want is not None:
      np.testing.assert_array_equal(got[0], want[0])
      np.testing.assert_array_equal(got[1], want[1])
    assert ours.random() == theirs.random(), case


def test_disabled_is_resize_only_and_seeded_is_deterministic():
  s = make_sample()
  off = augment_lib.augment(s, np.random.default_rng(0), aug_cfg(enabled=False, mirror_prob=1.0),
                            (24, 32))
  assert_samples_equal(off, augment_lib.resize_sample(s, (24, 32)))
  cfg = aug_cfg(photometric_prob=0.5, expand_prob=0.5, crop_prob=0.5, mirror_prob=0.5)
  a = augment_lib.augment(s, np.random.default_rng(5), cfg, (24, 32))
  b = augment_lib.augment(s, np.random.default_rng(5), cfg, (24, 32))
  assert_samples_equal(a, b)


# The augmentation as it was before it stopped building the expanded canvas: every step on whole
# arrays in turn (photometric, mirror, expand, crop, resize). `augment` must give the same samples,
# bit for bit (checked too against the old code on 200 samples, KITTI-size ones among them).


def reference_photometric(s, rng, prob):
  brightness = rng.uniform(-32, 32) if rng.random() < prob else None
  contrast_first = rng.random() < 0.5
  contrast = rng.uniform(0.5, 1.5) if rng.random() < prob else None
  saturation = rng.uniform(0.5, 1.5) if rng.random() < prob else None
  hue = rng.uniform(-18, 18) if rng.random() < prob else None
  for key in augment_lib.FRAME_KEYS:
    img = s[key].astype(np.float32)
    if brightness is not None:
      img = np.clip(img + brightness, 0, 255)
    if contrast is not None and contrast_first:
      img = np.clip(img * contrast, 0, 255)
    if saturation is not None or hue is not None:
      hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
      if saturation is not None:
        hsv[..., 1] = np.clip(hsv[..., 1] * saturation, 0, 1)
      if hue is not None:
        hsv[..., 0] = np.mod(hsv[..., 0] + hue, 360)
      img = np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0, 255)
    if contrast is not None and not contrast_first:
      img = np.clip(img * contrast, 0, 255)
    s[key] = np.round(img).astype(np.uint8)


def reference_augment(sample, rng, cfg, out_hw):
  s = dict(sample)
  s['boxes'] = np.asarray(s['boxes'], np.float32).reshape(-1, 4)
  reference_photometric(s, rng, cfg.photometric_prob)
  w = s['image'].shape[1]
  if rng.random() < cfg.mirror_prob:
    for key in augment_lib.FRAME_KEYS:
      s[key] = s[key][:, ::-1]
    s['flow'] = s['flow'][:, ::-1] * np.array([-1, 1], np.float32)
    s['masks'] = s['masks'][:, :, ::-1]
    b = s['boxes']
    s['boxes'] = np.stack([w - b[:, 2], b[:, 1], w - b[:, 0], b[:, 3]], axis=1)
  if rng.random() < cfg.expand_prob:
    h, w = s['image'].shape[:2]
    ratio = rng.uniform(1, cfg.expand_max_ratio)
    left, top = int(rng.uniform(0, w * ratio - w)), int(rng.uniform(0, h * ratio - h))
    eh, ew = int(h * ratio), int(w * ratio)
    fill = np.round(inputs.MEAN_RGB).astype(np.uint8)
    for key in (*augment_lib.FRAME_KEYS, 'flow'):
      canvas = np.zeros((eh, ew, s[key].shape[2]), s[key].dtype)
      canvas[:] = fill if key != 'flow' else 0
      canvas[top:top + h, left:left + w] = s[key]
      s[key] = canvas
    masks = np.zeros((len(s['masks']), eh, ew), np.uint8)
    masks[:, top:top + h, left:left + w] = s['masks']
    s['masks'] = masks
    s['boxes'] = s['boxes'] + np.array([left, top, left, top], np.float32)
  if cfg.scale_prob and rng.random() < cfg.scale_prob:
    h, w = s['image'].shape[:2]
    scale = np.exp(rng.uniform(np.log(cfg.scale_range[0]), np.log(cfg.scale_range[1])))
    zw, zh = max(1, round(w / scale)), max(1, round(h / scale))
    x0 = int(rng.integers(min(0, w - zw), max(0, w - zw) + 1))
    y0 = int(rng.integers(min(0, h - zh), max(0, h - zh) + 1))
    fill = np.round(inputs.MEAN_RGB).astype(np.uint8)
    for key in augment_lib.FRAME_KEYS:
      s[key] = reference_window(s[key], x0, y0, zw, zh, fill)
    s['flow'] = reference_window(s['flow'], x0, y0, zw, zh, 0)
    masks = reference_window(s['masks'].transpose(1, 2, 0), x0, y0, zw, zh, 0)
    s['masks'] = masks.transpose(2, 0, 1)
    shift, size = np.float32([x0, y0, x0, y0]), np.float32([zw, zh, zw, zh])
    s['boxes'] = np.minimum(np.maximum(s['boxes'] - shift, np.float32(0)), size)
    inside = (s['boxes'][:, 2:] > s['boxes'][:, :2]).all(axis=1)
    for key in augment_lib.INSTANCE_KEYS:
      s[key] = s[key][inside]
  if rng.random() < cfg.crop_prob:
    h, w = s['image'].shape[:2]
    found = augment_lib._find_crop(s['boxes'], s['crowd'], h, w, rng, cfg.crop_iou_rule)
    if found is not None:
      rect, inside = found
      x1, y1, x2, y2 = (int(v) for v in rect)
      for key in augment_lib.INSTANCE_KEYS:
        s[key] = s[key][inside]
      for key in (*augment_lib.FRAME_KEYS, 'flow'):
        s[key] = s[key][y1:y2, x1:x2]
      s['masks'] = s['masks'][:, y1:y2, x1:x2]
      s['boxes'] = np.concatenate([np.maximum(s['boxes'][:, :2], rect[:2]),
                                   np.minimum(s['boxes'][:, 2:], rect[2:])], 1) - rect[[0, 1, 0, 1]]
  h, w = s['image'].shape[:2]
  sx, sy = out_hw[1] / w, out_hw[0] / h
  for key in (*augment_lib.FRAME_KEYS, 'flow'):
    s[key] = cv2.resize(np.ascontiguousarray(s[key]), out_hw[::-1],
                        interpolation=cv2.INTER_LINEAR)
  s['flow'] = s['flow'] * np.array([sx, sy], np.float32)
  masks = np.zeros((len(s['masks']), *out_hw), np.uint8)
  for i, m in enumerate(s['masks']):
    scaled = cv2.resize(np.ascontiguousarray(m > 0).view(np.uint8) * np.uint8(255), out_hw[::-1],
                        interpolation=cv2.INTER_LINEAR)
    masks[i] = scaled > 127
  s['masks'] = masks
  s['boxes'] = s['boxes'] * np.array([sx, sy, sx, sy], np.float32)
  wh = s['boxes'][:, 2:] - s['boxes'][:, :2]
  keep = (wh > cfg.min_box_px).all(axis=1) & s['masks'].any(axis=(1, 2))
  for key in augment_lib.INSTANCE_KEYS:
    s[key] = s[key][keep]
  return s


def reference_window(array, x0, y0, width, height, fill):
  """The width x height window at (x0, y0) of `array` [H, W, C] (it may reach outside): what of
  the array lies in it, `fill` around."""
  out = np.empty((height, width, array.shape[2]), array.dtype)
  out[:] = fill
  h, w = array.shape[:2]
  ax1, ay1, ax2, ay2 = max(x0, 0), max(y0, 0), min(x0 + width, w), min(y0 + height, h)
  if ax1 < ax2 and ay1 < ay2:
    out[ay1 - y0:ay2 - y0, ax1 - x0:ax2 - x0] = array[ay1:ay2, ax1:ax2]
  return out


def small_sample(rng, h=40, w=60, n=4):
  """Random frames and flow (worst case for interpolation) and random rectangle instances."""
  x1, y1 = rng.integers(0, w - 8, n), rng.integers(0, h - 8, n)
  x2, y2 = x1 + rng.integers(4, w - x1 + 1), y1 + rng.integers(4, h - y1 + 1)
  rects = np.stack([x1, y1, x2, y2], 1)
  return {
      'image': rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
      'pair': rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
      'flow': rng.normal(0, 5, (h, w, 2)).astype(np.float32),
      'boxes': rects.astype(np.float32),
      'masks': np.stack([rect_mask(*r, h=h, w=w) for r in rects]) if n else
               np.zeros((0, h, w), np.uint8),
      'classes': np.arange(1, n + 1, dtype=np.int32), 'moving': (np.arange(n) % 2).astype(np.int32),
      'crowd': np.arange(n) == 1, 'image_id': 3,
  }


@pytest.mark.parametrize('scale_prob', [0.0, 0.6])
@pytest.mark.parametrize('out_hw', [(32, 32), (40, 60), (90, 70)])
def test_augment_equals_whole_array_reference(out_hw, scale_prob):
  cfg = aug_cfg(photometric_prob=0.5, expand_prob=0.5, crop_prob=1.0, mirror_prob=0.5,
                scale_prob=scale_prob, scale_range=(0.4, 2.5))
  for seed in range(80):
    s = small_sample(np.random.default_rng(seed), n=seed % 5)
    rng, ref_rng = np.random.default_rng(seed), np.random.default_rng(seed)
    out = augment_lib.augment(s, rng, cfg, out_hw)
    ref = reference_augment(s, ref_rng, cfg, out_hw)
    assert_samples_equal(out, ref)
    assert rng.bit_generator.state == ref_rng.bit_generator.state     # the same draws
    assert out['image'].shape == (*out_hw, 3) and out['masks'].dtype == np.uint8


def test_masks_resize_as_one_resize_per_mask():
  rng = np.random.default_rng(0)
  masks = (rng.random((520, 9, 13)) < 0.5).astype(np.uint8) * rng.integers(1, 4, (520, 1, 1),
                                                                          dtype=np.uint8)
  for out_hw in ((5, 7), (20, 31)):
    expected = np.stack([cv2.resize((m > 0).view(np.uint8) * np.uint8(255), out_hw[::-1],
                                    interpolation=cv2.INTER_LINEAR) > 127 for m in masks])
    np.testing.assert_array_equal(augment_lib.resize_binary_masks(masks, out_hw), expected)


# The zoom (data.augment.scale_range, scale_prob).

SQUARE = 96                                      # frame and output side of the zoom tests
FLOW = np.float32([3.0, -2.0])                   # their constant flow


def square_sample():
  """A SQUARE x SQUARE frame with one 20 x 20 px square instance in the middle and constant flow:
  every zoom window of the tests below (0.5 <= s <= 1.6) holds the whole square."""
  rng = np.random.default_rng(0)
  return {
      'image': rng.integers(0, 256, (SQUARE, SQUARE, 3), dtype=np.uint8),
      'pair': rng.integers(0, 256, (SQUARE, SQUARE, 3), dtype=np.uint8),
      'flow': np.broadcast_to(FLOW, (SQUARE, SQUARE, 2)).copy(),
      'boxes': np.float32([[38, 38, 58, 58]]),
      'masks': rect_mask(38, 38, 58, 58, SQUARE, SQUARE)[None],
      'classes': np.int32([1]), 'moving': np.int32([1]), 'crowd': np.zeros(1, bool), 'image_id': 1,
  }


def zoom_factor(out):
  """The resize factor a zoom gave, read off the flow of square_sample (FLOW times it on the
  frame, zero on a zoom-out's canvas, in between on the seam)."""
  return out['flow'][..., 0].max() / FLOW[0]


@pytest.mark.parametrize('scale', [0.5, 0.8, 1.25, 1.6])
def test_zoom_scales_objects_flow_and_boxes(scale):
  s = square_sample()
  factor = SQUARE / round(SQUARE / scale)        # the zoom window is a whole number of pixels
  cfg = aug_cfg(scale_prob=1.0, scale_range=(scale, scale))
  for seed in range(4):
    out = augment_lib.augment(s, np.random.default_rng(seed), cfg, (SQUARE, SQUARE))
    assert len(out['boxes']) == 1
    box = out['boxes'][0]
    np.testing.assert_allclose(box[2:] - box[:2], [20 * factor] * 2, rtol=1e-5)
    np.testing.assert_allclose(mask_boxes(out['masks'])[0], box, atol=1)
    # The square's area goes with factor^2 (to within the half-pixel band around its outline).
    np.testing.assert_allclose(out['masks'].sum() / 400, factor ** 2, rtol=0.2)
    # A constant flow comes out as the constant times the resize factor (on the frame).
    np.testing.assert_allclose(zoom_factor(out), factor, rtol=1e-6)
    np.testing.assert_allclose(out['flow'][..., 1].min(), FLOW[1] * factor, rtol=1e-6)
    if scale > 1:                                # a window inside the frame: flow constant
      np.testing.assert_allclose(out['flow'], np.broadcast_to(FLOW * factor, out['flow'].shape),
                                 rtol=1e-6)


def test_zoom_out_canvas_is_mean_colour_with_zero_flow_and_masks():
  s = square_sample()
  s['masks'][0] = 1                              # an instance over the whole frame
  s['boxes'] = np.float32([[0, 0, SQUARE, SQUARE]])
  fill = np.round(inputs.MEAN_RGB).astype(np.uint8)
  cfg = aug_cfg(scale_prob=1.0, scale_range=(0.5, 0.5), mirror_prob=0.5)
  for seed in range(6):
    out = augment_lib.augment(s, np.random.default_rng(seed), cfg, (SQUARE, SQUARE))
    canvas = (out['flow'] == 0).all(axis=-1)     # off the frame (48 x 48 px of 96 x 96)
    assert canvas.sum() >= SQUARE ** 2 - 49 ** 2
    assert (out['image'][canvas] == fill).all() and (out['pair'][canvas] == fill).all()
    assert not out['masks'][0][canvas].any()
    # The frame's 48 x 48 px (at an odd offset half a pixel off the grid, so its mask is 49 px
    # wide there): the instance's mask and box, the flow halved (dx mirrored or not).
    np.testing.assert_allclose(mask_boxes(out['masks']), out['boxes'], atol=0.5)
    np.testing.assert_allclose(out['boxes'][0, 2:] - out['boxes'][0, :2], [48, 48])
    assert 48 * 48 <= out['masks'].sum() <= 49 * 49
    assert np.isclose(np.abs(out['flow'][..., 0]), FLOW[0] / 2).sum() >= 46 ** 2


def test_zoom_is_log_uniform_with_its_probability():
  s = square_sample()
  factors = {}
  for prob in (1.0, 0.5):
    cfg = aug_cfg(scale_prob=prob, scale_range=(0.5, 2.0))
    factors[prob] = np.array([zoom_factor(augment_lib.augment(
        s, np.random.default_rng(seed), cfg, (SQUARE, SQUARE))) for seed in range(200)])
  zoomed = factors[1.0]
  assert 0.5 <= zoomed.min() < 0.55 and 1.8 < zoomed.max() <= 2.0
  # Log-uniform on [1/2, 2]: half the draws zoom out (a uniform s would zoom out a third).
  assert 0.4 < np.mean(zoomed < 1) < 0.6
  assert 0.4 < np.mean(np.abs(np.log(zoomed)) < np.log(2) / 2) < 0.6
  assert 0.4 < np.mean(factors[0.5] == 1.0) < 0.6     # prob 0.5: half the samples unzoomed


def test_zoom_in_clips_boxes_to_masks_and_drops_instances_outside():
  s = make_sample()
  # No expand: its canvas edge, magnified by the zoom, would dominate the warp error.
  cfg = aug_cfg(scale_prob=1.0, scale_range=(1.5, 3.0), crop_prob=0.5, mirror_prob=0.5,
                photometric_prob=0.5)
  counts = []
  for seed in range(40):
    out = augment_lib.augment(s, np.random.default_rng(seed), cfg, (H, W))
    n = len(out['boxes'])
    counts.append(n)
    assert all(len(out[k]) == n for k in augment_lib.INSTANCE_KEYS)
    assert out['masks'].any(axis=(1, 2)).all()
    np.testing.assert_allclose(mask_boxes(out['masks']), out['boxes'], atol=1.5)
    # Clipped to the window, then scaled in float32: at most the output size to within rounding.
    assert (out['boxes'] >= 0).all() and (out['boxes'][:, 2:] <= np.float32([W, H]) + 1e-4).all()
    assert warp_error(out) < 3                   # the flow still maps the frame onto the pair
  assert min(counts) < 3                         # some zooms cut instances out


def test_zoom_off_is_the_default_and_draws_nothing():
  cfg = config_lib.base_config().data.augment
  assert cfg.scale_prob == 0.0 and tuple(cfg.scale_range) == (1.0, 1.0)
  s = make_sample()
  base = aug_cfg(photometric_prob=0.5, expand_prob=0.5, crop_prob=1.0, mirror_prob=0.5)
  off = aug_cfg(photometric_prob=0.5, expand_prob=0.5, crop_prob=1.0, mirror_prob=0.5,
                scale_range=(0.5, 2.0), scale_prob=0.0)
  for seed in range(10):
    a, b = np.random.default_rng(seed), np.random.default_rng(seed)
    assert_samples_equal(augment_lib.augment(s, a, base, (H, W)),
                         augment_lib.augment(s, b, off, (H, W)))
    assert a.random() == b.random()


def test_flow_degradation_blurs_and_adds_noise_and_is_off_by_default():
  cfg = config_lib.base_config().data.augment
  assert cfg.flow_blur_prob == 0.0
  base = dict(photometric_prob=0.5, crop_prob=1.0, mirror_prob=0.5)
  for seed in range(4):
    plain = augment_lib.augment(make_sample(), np.random.default_rng(seed), aug_cfg(**base), (H, W))
    # Off: the sample itself, no draw.
    a, b = np.random.default_rng(seed), np.random.default_rng(seed)
    assert augment_lib.degrade_flow(plain, a, aug_cfg(flow_blur_sigma=(1.0, 3.0),
                                                      flow_noise=1.0)) is plain
    assert a.random() == b.random()
    # On, without noise: the flow is the Gaussian blur of the sample's flow, nothing else
    # changes.
    blurred = augment_lib.degrade_flow(plain, np.random.default_rng(seed), aug_cfg(
        flow_blur_prob=1.0, flow_blur_sigma=(1.5, 1.5), flow_noise=0.0))
    np.testing.assert_allclose(blurred['flow'], cv2.GaussianBlur(plain['flow'], (0, 0), 1.5),
                               atol=1e-6)
    assert_samples_equal({k: v for k, v in plain.items() if k != 'flow'},
                         {k: v for k, v in blurred.items() if k != 'flow'})
    # With noise: what is added has zero mean and a std below the largest one allowed.
    noisy = augment_lib.degrade_flow(plain, np.random.default_rng(seed), aug_cfg(
        flow_blur_prob=1.0, flow_blur_sigma=(1.5, 1.5), flow_noise=0.5))
    added = noisy['flow'] - blurred['flow']
    assert 0 < added.std() < 0.55 and abs(added.mean()) < 0.05


def test_flow_speed_scales_the_whole_flow_and_is_off_by_default():
  s = make_sample()
  assert config_lib.base_config().data.augment.flow_speed_prob == 0.0
  base = dict(photometric_prob=0.5, crop_prob=1.0, mirror_prob=0.5)
  for seed in range(4):
    a, b = np.random.default_rng(seed), np.random.default_rng(seed)
    plain = augment_lib.augment(s, a, aug_cfg(**base), (H, W))
    # Off: the same samples and draws as without the keys.
    assert_samples_equal(plain, augment_lib.augment(
        s, b, aug_cfg(**base, flow_speed_range=(0.2, 0.5)), (H, W)))
    assert a.random() == b.random()
    # On: the flow times v (a power of two here, so exactly), nothing else changes.
    slowed = augment_lib.augment(s, np.random.default_rng(seed), aug_cfg(
        **base, flow_speed_prob=1.0, flow_speed_range=(0.25, 0.25)), (H, W))
    np.testing.assert_array_equal(slowed['flow'], plain['flow'] * 0.25)
    assert_samples_equal({k: v for k, v in plain.items() if k != 'flow'},
                         {k: v for k, v in slowed.items() if k != 'flow'})


@pytest.mark.parametrize('key, value, message', [
    ('flow_blur_sigma', (0.0, 1.0), r'flow_blur_sigma \(lo, hi\) must have 0 < lo <= hi'),
    ('flow_blur_prob', 2.0, r'flow_blur_prob must be in \[0, 1\], got 2.0'),
    ('flow_noise', -1.0, r'flow_noise must be >= 0 \(px\), got -1.0'),
    ('flow_speed_range', (0.0, 1.0), r'flow_speed_range \(lo, hi\) must have 0 < lo <= hi'),
    ('flow_speed_prob', -0.5, r'flow_speed_prob must be in \[0, 1\], got -0.5'),
    ('scale_range', (2.0, 1.0), r'scale_range \(lo, hi\) must have 0 < lo <= hi, got \(2.0, 1.0\)'),
    ('scale_range', (0.0, 1.0), r'scale_range \(lo, hi\) must have 0 < lo <= hi'),
    ('scale_range', (0.5,), r'scale_range must be two numbers \(lo, hi\), got \(0.5,\)'),
    ('scale_range', ('a', 'b'), 'scale_range must be two numbers'),
    ('scale_prob', 1.5, r'scale_prob must be in \[0, 1\], got 1.5'),
    ('scale_prob', -0.1, 'scale_prob must be in'),
    ('crop_iou_rule', 'iou', 'crop_iou_rule must be one of'),
])
def test_bad_augment_keys_are_refused(key, value, message):
  cfg = config_lib.base_config()
  cfg.data.augment[key] = value
  with pytest.raises(ValueError, match=f'^data.augment.{message}'):
    config_lib.check_config(cfg)
  with pytest.raises(ValueError, match=f'^data.augment.{message}'):
    augment_lib.augment(make_sample(), np.random.default_rng(0), cfg.data.augment, (H, W))


def test_zoom_in_keeps_an_instance_whose_centre_it_cuts_off():
  # One instance on the frame's left 20 columns; s = 2 keeps a 32 x 24 window at a random column
  # x0 in [0, 32]. For 10 < x0 < 20 the instance's centre is outside but 20 - x0 columns are in:
  # it stays, clipped (output width 2 (20 - x0) < 20), unlike under the crop's centre rule.
  s = make_sample(rects=((0, 0, 20, H),))
  cfg = aug_cfg(scale_prob=1.0, scale_range=(2.0, 2.0))
  widths = []
  for seed in range(40):
    out = augment_lib.augment(s, np.random.default_rng(seed), cfg, (H, W))
    if len(out['boxes']):
      np.testing.assert_allclose(mask_boxes(out['masks']), out['boxes'], atol=1)
      widths.append(out['boxes'][0, 2] - out['boxes'][0, 0])
  assert any(0 < width < 20 for width in widths) and len(widths) < 40
