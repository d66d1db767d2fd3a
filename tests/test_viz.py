"""Drawing: overlays of both heads, prototype and coefficient grids, the prototype figure."""

import numpy as np

from imseg_jax import head_fusion
from imseg_jax import viz
from imseg_jax.data import files

H, W = 120, 160


def _box_mask(x1, y1, x2, y2):
  mask = np.zeros((H, W), bool)
  mask[y1:y2, x1:x2] = True
  return mask


def _dets(boxes, scores, classes):
  return {'boxes': np.asarray(boxes, np.float32), 'scores': np.asarray(scores, np.float32),
          'classes': np.asarray(classes, np.int32),
          'masks': np.stack([_box_mask(*b) for b in boxes]) if boxes else np.zeros((0, H, W), bool)}


def _scene():
  frame = np.full((H, W, 3), 100, np.uint8)
  motion = _dets([(10, 30, 50, 70), (110, 20, 150, 50)], [0.9, 0.7], [1, 1])
  semantic = _dets([(12, 31, 50, 70), (70, 70, 100, 100)], [0.8, 0.6], [1, 4])
  return frame, {'motion': motion, 'semantic': semantic}


def test_overlay_fills_motion_and_outlines_semantic():
  frame, dets = _scene()
  out = viz.overlay(frame, dets, ('car', 'van', 'truck', 'pedestrian', 'cyclist'))
  assert out.shape == frame.shape and out.dtype == np.uint8
  assert np.all(frame == 100), 'the input frame must not be drawn on'
  inside = out[50, 30].astype(int)                               # motion mask, no outline
  assert inside[0] > inside[1] + 30 and inside[0] > inside[2] + 30
  assert np.all(out[5, 80] == 100)                               # nothing drawn far away
  # Pedestrian (label 4) outline in its class colour on the left edge of its mask.
  edge = out[85, 69:72].astype(int)
  assert np.any(np.all(np.abs(edge - viz.class_color(4)) < 40, axis=1))


def test_overlay_labels_follow_fusion():
  frame, dets = _scene()
  fused = head_fusion.fuse(dets['semantic'], dets['motion'])
  assert list(fused['motion_unknown']) == [False, True]
  out = viz.overlay(frame, dets, ('car',) * 5, fused)
  plain = viz.overlay(frame, dets, ('car',) * 5)
  red = lambda img, y1, y2, x1, x2: np.all(img[y1:y2, x1:x2] == viz.MOTION_COLOR, axis=-1).sum()
  # Below the matched motion box: a "moving" label only without fusion (the semantic label
  # "car (moving)" says it); below the unknown mover: a label in both.
  assert red(plain, 71, 85, 10, 50) > 20 and red(out, 71, 85, 10, 50) == 0
  assert red(out, 51, 65, 110, 160) > 20


def test_prototype_and_coefficient_grids_share_a_layout():
  rng = np.random.default_rng(0)
  protos = rng.random((16, 20, 8)).astype(np.float32)
  protos[..., 3] = 0.5                                           # constant: one flat colour
  grid = viz.prototype_grid(protos, tile=96)
  th, tw = viz.prototype_tile_hw((16, 20), 96)
  assert (th, tw) == (77, 96)
  cols, rows = 3, 3                                              # about square in pixels
  assert grid.shape == (rows * th + (rows - 1) * 2, cols * tw + (cols - 1) * 2, 3)
  tile3 = grid[th + 2 + 40:2 * th + 2 - 5, 40:tw - 5]            # row 1, col 0, below the index
  assert np.ptp(tile3.reshape(-1, 3), axis=0).max() == 0
  coeffs = np.array([0.9, -0.9, 0.0, 0.3, -0.2, 0.1, 0.5, -0.5], np.float32)
  cgrid = viz.coefficient_grid(coeffs, (th, tw), vmax=1.0)
  assert cgrid.shape == grid.shape

  def corner(i):                                                 # inside a cell, away from text
    return cgrid[(i // cols) * (th + 2) + th - 4, (i % cols) * (tw + 2) + tw - 4].astype(int)

  assert corner(0)[0] > corner(0)[2] + 100                       # positive: red
  assert corner(1)[2] > corner(1)[0] + 100                       # negative: blue
  assert np.all(corner(2) == 255)                                # zero: white
  assert np.all(cgrid[2 * (th + 2) + 10, 2 * (tw + 2) + 10] == 255)  # the empty ninth cell


def test_diverging_color_saturates():
  assert viz.diverging_color(0.0) == (255, 255, 255)
  assert viz.diverging_color(5.0) == viz.diverging_color(1.0)
  r, g, b = viz.diverging_color(-1.0)
  assert b > r and b > g


def test_prototype_figure_layout(tmp_path):
  rng = np.random.default_rng(1)
  frame = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
  protos = rng.random((16, 16, 8)).astype(np.float32)
  mask = np.zeros((60, 80), bool)
  mask[20:40, 30:50] = True
  both = viz.prototype_figure(frame, protos, rng.normal(size=8), rng.normal(size=8), mask,
                              (30, 20, 50, 40), 'moving 0.87')
  motion_only = viz.prototype_figure(frame, protos, rng.normal(size=8))
  grid = viz.prototype_grid(protos)
  assert both.shape[0] == motion_only.shape[0] == grid.shape[0] + 60
  # Frame (scaled to the grid height) + prototypes + two coefficient grids, 16 px gaps.
  frame_w = round(80 * grid.shape[0] / 60)
  assert both.shape[1] == frame_w + 3 * grid.shape[1] + 3 * 16
  assert motion_only.shape[1] == both.shape[1] - grid.shape[1] - 16
  path = tmp_path / 'fig.png'
  files.write_image(path, both)
  assert np.array_equal(files.read_image(path), both)
