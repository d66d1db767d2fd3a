"""Anchors: count, order and sizes against YOLACT's prior formula, the square quirk, any H x W."""

import math

import numpy as np
import pytest

from imseg_jax import anchors
from imseg_jax.config import base_config


def _model_cfg(square_quirk=False):
  cfg = base_config().model
  cfg.anchors.square_quirk = square_quirk
  return cfg


def _yolact_priors(height, width, scales, ratios, reference, square):
  """YOLACT's make_priors written as its nested loops (row, column, ratio), one scale per level."""
  priors = []
  h, w = height, width
  sizes = []
  for level in range(7):
    h, w = math.ceil(h / 2), math.ceil(w / 2)
    if level >= 2:
      sizes.append((h, w))
  for (conv_h, conv_w), scale in zip(sizes, scales):
    px = scale * min(height, width) / reference
    for i in range(conv_h):
      for j in range(conv_w):
        for ar in ratios:
          aw = px * math.sqrt(ar) / width
          ah = aw if square else px / math.sqrt(ar) / height
          priors.append(((j + 0.5) / conv_w, (i + 0.5) / conv_h, aw, ah))
  return np.asarray(priors, np.float32)


def test_level_shapes_ceil_halving():
  assert anchors.level_shapes(550, 550) == [(69, 69), (35, 35), (18, 18), (9, 9), (5, 5)]
  assert anchors.level_shapes(64, 100) == [(8, 13), (4, 7), (2, 4), (1, 2), (1, 1)]
  with pytest.raises(ValueError, match='anchors.py'):
    anchors.level_shapes(0, 10)


def test_count_and_hand_checked_entries_at_550():
  a = anchors.make_anchors(_model_cfg(), 550, 550)
  assert a.shape == (19248, 4) and a.dtype == np.float32
  s2 = math.sqrt(2.0)
  expected = {
      0: (0.5 / 69, 0.5 / 69, 24 / 550, 24 / 550),                  # P3, row 0, col 0, ratio 1
      1: (0.5 / 69, 0.5 / 69, 24 / s2 / 550, 24 * s2 / 550),        # ratio 1/2: tall
      2: (0.5 / 69, 0.5 / 69, 24 * s2 / 550, 24 / s2 / 550),        # ratio 2: wide
      3: (1.5 / 69, 0.5 / 69, 24 / 550, 24 / 550),                  # next column
      3 * 69: (0.5 / 69, 1.5 / 69, 24 / 550, 24 / 550),             # next row
      3 * 69 * 69: (0.5 / 35, 0.5 / 35, 48 / 550, 48 / 550),        # first P4 anchor
      19247: (4.5 / 5, 4.5 / 5, 384 * s2 / 550, 384 / s2 / 550),    # last P7 anchor
  }
  for index, value in expected.items():
    np.testing.assert_allclose(a[index], value, rtol=1e-6, err_msg=f'anchor {index}')


def test_matches_yolact_loops_on_non_square_input():
  cfg = _model_cfg()
  a = anchors.make_anchors(cfg, 96, 160)
  ref = _yolact_priors(96, 160, cfg.anchors.scales, cfg.anchors.aspect_ratios, 550, False)
  assert a.shape == ref.shape == (3 * (12 * 20 + 6 * 10 + 3 * 5 + 2 * 3 + 1 * 2), 4)
  np.testing.assert_allclose(a, ref, rtol=1e-6)
  # In pixels, ratio 1 is a square of side scale * min(H, W) / 550 and ratio 2 is twice as wide.
  px_w, px_h = a[:, 2] * 160, a[:, 3] * 96
  np.testing.assert_allclose(px_w[0::3], px_h[0::3], rtol=1e-6)
  np.testing.assert_allclose(px_w[0], 24 * 96 / 550, rtol=1e-6)
  np.testing.assert_allclose(px_w[2::3] / px_h[2::3], 2.0, rtol=1e-5)


def test_square_quirk_sets_height_to_width():
  plain = anchors.make_anchors(_model_cfg(False), 550, 550)
  quirk = anchors.make_anchors(_model_cfg(True), 550, 550)
  np.testing.assert_array_equal(quirk[:, :3], plain[:, :3])
  np.testing.assert_array_equal(quirk[:, 3], quirk[:, 2])
  assert not np.allclose(plain[:, 3], plain[:, 2])
  ref = _yolact_priors(550, 550, (24, 48, 96, 192, 384), (1.0, 0.5, 2.0), 550, True)
  np.testing.assert_allclose(quirk, ref, rtol=1e-6)


def test_bad_anchor_config_is_rejected():
  cfg = _model_cfg()
  cfg.anchors.scales = (24, 48)
  with pytest.raises(ValueError, match='one scale per level'):
    anchors.make_anchors(cfg, 64, 64)
