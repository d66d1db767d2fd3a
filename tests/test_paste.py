"""Camouflaged movers: pasted patches move in the flow only, with true labels, or draw nothing."""

import cv2
import numpy as np
import pytest

from imseg_jax import config as config_lib
from imseg_jax import presets
from imseg_jax.data import paste, pipeline

H, W = 64, 80
BACKGROUND_FLOW = np.array([1.5, -0.5], np.float32)


def paste_cfg(**overrides):
  cfg = config_lib.base_config().data.augment
  cfg.update(dict(paste_prob=1.0, paste_max=3, min_box_px=4.0))
  cfg.update(overrides)
  return cfg


def sample(num_instances=1):
  """A noise frame under a constant flow with `num_instances` 10x10 static squares."""
  rng = np.random.default_rng(5)
  masks = np.zeros((num_instances, H, W), np.uint8)
  boxes = []
  for i in range(num_instances):
    y, x = 4 + 12 * (i // 6), 4 + 12 * (i % 6)
    masks[i, y:y + 10, x:x + 10] = 1
    boxes.append((x, y, x + 10, y + 10))
  return {
      'image': rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
      'flow': np.broadcast_to(BACKGROUND_FLOW, (H, W, 2)).copy(),
      'boxes': np.asarray(boxes, np.float32).reshape(-1, 4),
      'masks': masks, 'classes': np.full(num_instances, 2, np.int32),
      'moving': np.zeros(num_instances, np.int32), 'crowd': np.zeros(num_instances, bool),
      'image_id': 3,
  }


def test_off_draws_nothing_and_returns_the_sample():
  s, rng = sample(), np.random.default_rng(0)
  state = rng.bit_generator.state
  assert paste.paste_movers(s, rng, paste_cfg(paste_prob=0.0), 16) is s
  assert rng.bit_generator.state == state


def test_movers_move_in_the_flow_decoys_do_not_and_labels_are_true():
  cfg = paste_cfg(paste_speed=(2.0, 3.0))
  seen_decoy = 0
  for seed in range(40):
    s = sample()
    out = paste.paste_movers(s, np.random.default_rng(seed), cfg, 16)
    new = slice(len(s['boxes']), None)
    movers = out['masks'][new].astype(bool)
    assert 1 <= len(movers) <= cfg.paste_max
    np.testing.assert_array_equal(out['masks'][:1], s['masks'])       # the old labels stay
    np.testing.assert_array_equal(out['classes'][new], 0)
    np.testing.assert_array_equal(out['moving'][new], 1)
    assert not out['crowd'][new].any()
    assert movers.sum(0).max() == 1 and not (movers.any(0) & s['masks'][0].astype(bool)).any()
    for mask, box in zip(movers, out['boxes'][new]):
      ys, xs = np.nonzero(mask)
      np.testing.assert_array_equal(box, [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
      assert (box[2:] - box[:2] > cfg.min_box_px).all()      # survives the discard rule
      own = out['flow'][mask] - BACKGROUND_FLOW                  # one velocity per mover
      np.testing.assert_allclose(own, np.broadcast_to(own[0], own.shape), atol=1e-6)
      assert 2.0 - 1e-5 <= np.hypot(*own[0]) <= 3.0 + 1e-5
    # Outside the movers the flow is the background's; pixels changed outside them are decoys.
    still = ~movers.any(0)
    np.testing.assert_array_equal(out['flow'][still], s['flow'][still])
    decoy = (out['image'] != s['image']).any(-1) & still
    assert not (decoy & s['masks'][0].astype(bool)).any()
    seen_decoy += decoy.any()
    np.testing.assert_array_equal(s['flow'], np.broadcast_to(BACKGROUND_FLOW, (H, W, 2)))
  assert seen_decoy >= 10                                     # 0..3 decoys a frame


def test_no_mover_beyond_max_instances_and_the_rate_follows_paste_prob():
  full = sample(num_instances=4)
  out = paste.paste_movers(full, np.random.default_rng(1), paste_cfg(), 4)
  assert len(out['boxes']) == 4
  np.testing.assert_array_equal(out['flow'], full['flow'])   # decoys only
  pasted = sum(len(paste.paste_movers(sample(), np.random.default_rng(i), paste_cfg(paste_prob=0.3),
                                      16)['boxes']) > 1 for i in range(400))
  assert 90 <= pasted <= 150                                  # 120 expected


@pytest.mark.parametrize('key, value, message', [
    ('paste_prob', 1.5, r'paste_prob must be in \[0, 1\], got 1.5'),
    ('paste_max', 0, 'paste_max must be an integer >= 1, got 0'),
    ('paste_speed', (3.0, 1.0), r'paste_speed \(lo, hi\) must have 0 < lo <= hi'),
])
def test_bad_paste_keys_are_refused(key, value, message):
  cfg = config_lib.base_config()
  cfg.data.augment[key] = value
  with pytest.raises(ValueError, match=f'^data.augment.{message}'):
    config_lib.check_config(cfg)


def test_paste_needs_flow():
  cfg = presets.synthetic_default('rgb_rgb')
  cfg.data.augment.paste_prob = 0.5
  with pytest.raises(ValueError, match="paste_prob is 0.5 but model.motion_mode is 'rgb_rgb'"):
    config_lib.check_config(cfg)


def test_flow_degradation_comes_after_the_pasted_movers():
  """A training sample's flow blur (`augment.degrade_flow`) is its last step: with the same
  draws before it, the blurred sample's flow is the blur of the unblurred one, pasted movers
  included, as an estimator would smooth them."""
  data_cfg = config_lib.base_config().data
  data_cfg.update(dict(height=H, width=W, max_instances=8))
  data_cfg.augment.update(dict(paste_prob=1.0, paste_max=3, flow_blur_sigma=(1.5, 1.5),
                               flow_noise=0.0))
  prepared = {}
  for blur in (0.0, 1.0):
    data_cfg.augment.flow_blur_prob = blur
    prepared[blur] = pipeline._prepare(0, 0, source=[sample()], data_cfg=data_cfg,
                                       motion_mode='rgb_of', train=True, seed=0, epoch_length=1,
                                       mask_sizes=None)
  off, on = prepared[0.0], prepared[1.0]
  assert off['moving'].sum() > 0                                 # a mover was pasted
  np.testing.assert_array_equal(off['image'], on['image'])
  np.testing.assert_allclose(on['motion'], cv2.GaussianBlur(off['motion'], (0, 0), 1.5),
                             atol=1e-6)
