"""Anchors: count, order and sizes against values worked out by hand from YOLACT's prior rule."""

import math

import numpy as np
import pytest

from imseg_jax import anchors
from imseg_jax.config import base_config


def _model_cfg(square_quirk=False, size_rule='min_side', scales=None, reference_size=None):
  cfg = base_config().model
  cfg.anchors.square_quirk = square_quirk
  cfg.anchors.size_rule = size_rule
  if scales is not None:
    cfg.anchors.scales = scales
    cfg.anchors.reference_size = reference_size
  return cfg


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


# A 96 x 160 input, scales (10, 20, 40, 80, 160) px of a 100 px reference. Levels (ceil halving):
# P3 12 x 20, P4 6 x 10, P5 3 x 5, P6 2 x 3, P7 1 x 2: 3 * 323 = 969 anchors. Anchor index =
# 3 * (cells before) + ratio index, ratios (1, 1/2, 2). Below, r2 = sqrt(2).
# YOLACT's rule (use_pixel_scales, divide by max_size = 100): w = s sqrt(r) / 100, h = s / sqrt(r)
# / 100, or h = w with use_square_anchors. The min-side rule scales reference px by 96 / 100 into
# input px: w = 0.96 s sqrt(r) / 160, h = 0.96 s / sqrt(r) / 96 (h = 0.96 s sqrt(r) / 96 square).
R2 = math.sqrt(2.0)
P3_00 = (0.5 / 20, 0.5 / 12)          # P3 row 0, column 0
NON_SQUARE = {
    ('max_size', False): {
        0: (*P3_00, 0.1, 0.1),
        1: (*P3_00, 0.1 / R2, 0.1 * R2),
        2: (*P3_00, 0.1 * R2, 0.1 / R2),
        3: (1.5 / 20, 0.5 / 12, 0.1, 0.1),                  # P3 row 0, column 1
        60: (0.5 / 20, 1.5 / 12, 0.1, 0.1),                 # P3 row 1, column 0
        720: (0.5 / 10, 0.5 / 6, 0.2, 0.2),                 # P4 row 0, column 0
        968: (1.5 / 2, 0.5, 1.6 * R2, 1.6 / R2),            # P7 row 0, column 1, ratio 2
    },
    ('max_size', True): {
        0: (*P3_00, 0.1, 0.1),
        1: (*P3_00, 0.1 / R2, 0.1 / R2),
        2: (*P3_00, 0.1 * R2, 0.1 * R2),
        968: (1.5 / 2, 0.5, 1.6 * R2, 1.6 * R2),
    },
    ('min_side', False): {
        0: (*P3_00, 0.06, 0.1),                             # 9.6 x 9.6 px
        1: (*P3_00, 0.06 / R2, 0.1 * R2),
        2: (*P3_00, 0.06 * R2, 0.1 / R2),
        720: (0.5 / 10, 0.5 / 6, 0.12, 0.2),
        968: (1.5 / 2, 0.5, 0.96 * R2, 1.6 / R2),
    },
    ('min_side', True): {
        1: (*P3_00, 0.06 / R2, 0.1 / R2),                   # 6.79 x 6.79 px
        2: (*P3_00, 0.06 * R2, 0.1 * R2),
        968: (1.5 / 2, 0.5, 0.96 * R2, 1.6 * R2),
    },
}


@pytest.mark.parametrize('size_rule,square', sorted(NON_SQUARE))
def test_non_square_input_against_hand_values(size_rule, square):
  a = anchors.make_anchors(_model_cfg(square, size_rule, (10, 20, 40, 80, 160), 100), 96, 160)
  assert a.shape == (969, 4)
  for index, value in NON_SQUARE[size_rule, square].items():
    np.testing.assert_allclose(a[index], value, rtol=1e-6, err_msg=f'anchor {index}')


def test_size_rules_agree_on_square_inputs():
  for square in (False, True):
    for size in (64, 550):
      np.testing.assert_array_equal(
          anchors.make_anchors(_model_cfg(square, 'max_size'), size, size),
          anchors.make_anchors(_model_cfg(square, 'min_side'), size, size))


def test_square_quirk_sets_height_to_width():
  plain = anchors.make_anchors(_model_cfg(False), 550, 550)
  quirk = anchors.make_anchors(_model_cfg(True), 550, 550)
  np.testing.assert_array_equal(quirk[:, :3], plain[:, :3])
  np.testing.assert_array_equal(quirk[:, 3], quirk[:, 2])
  assert not np.allclose(plain[:, 3], plain[:, 2])
  # YOLACT's yolact_base: P3 anchors at 550 are squares of side 24, 24 / sqrt(2), 24 sqrt(2).
  np.testing.assert_allclose(quirk[:3, 2], [24 / 550, 24 / R2 / 550, 24 * R2 / 550], rtol=1e-6)


def test_bad_anchor_config_is_rejected():
  cfg = _model_cfg()
  cfg.anchors.scales = (24, 48)
  with pytest.raises(ValueError, match='one scale per level'):
    anchors.make_anchors(cfg, 64, 64)
  with pytest.raises(ValueError, match='model.anchors.size_rule'):
    anchors.make_anchors(_model_cfg(size_rule='max_side'), 64, 64)
