"""The thresholded residual-flow baseline: instances from flow, the command on a layered root."""

import glob
import json
import os

import numpy as np
import pytest

from imseg_jax import flow_baseline
from imseg_jax.data import layered


def _homography_flow(h, w, zoom=0.04, shift=(1.5, -0.5)):
  """The flow of a plane zooming about the centre and shifting (a camera's motion)."""
  ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
  return np.stack([zoom * (xs - w / 2) + shift[0], zoom * (ys - h / 2) + shift[1]], -1)


def test_a_mover_on_a_moving_plane_is_one_instance_and_the_plane_none():
  h, w = 48, 64
  flow = _homography_flow(h, w)
  flow[10:30, 20:28] += (4.0, 0.0)                    # a mover 4 px faster than the plane
  residual = flow_baseline.residual_flow(flow)
  dets = flow_baseline.flow_detections(residual)
  assert len(dets['masks']) == 1
  np.testing.assert_array_equal(dets['boxes'][0], [20, 10, 28, 30])
  mask = dets['masks'][0]          # the 3x3 elliptical opening takes the four corner pixels
  assert mask.sum() == mask[10:30, 20:28].sum() == 20 * 8 - 4 and dets['classes'].tolist() == [1]
  assert 0.5 < dets['scores'][0] < 1.0                # mean residual ~4 px above the 1.5 px cut
  # The plane alone: nothing once compensated, everything without the compensation.
  plane = _homography_flow(h, w)
  assert len(flow_baseline.flow_detections(flow_baseline.residual_flow(plane))['masks']) == 0
  raw = flow_baseline.flow_detections(flow_baseline.residual_flow(plane, 'none'))
  assert raw['masks'].sum() > 0.5 * h * w


def test_the_command_scores_a_layered_root_like_a_model(tmp_path, capsys):
  root = str(tmp_path / 'layered')
  layered.generate(root, 0, 6, 48, 64, 0, progress=False)
  out = str(tmp_path / 'baseline.json')
  assert flow_baseline.main(['--data', root, '--out', out, '--no-progress']) == 0
  printed = capsys.readouterr().out
  assert 'Moving objects found per class' in printed and 'Mask AP' in printed
  results = json.load(open(out))
  assert results['baseline'] == {'threshold': 1.5, 'ego_motion': 'planar', 'min_area': 0.0005,
                                 'open_kernel': 3}
  assert results['data']['num_images'] == 6
  # Exact flow on the layered family: static sprites move with the plane, so none is fired on,
  # and movers (>= 3 px apart from the plane at 256 px width, 0.75 px here) are found.
  assert all(c['static_fired'] == 0 for c in results['moving_static'].values())
  assert results['recall_at_50']['all']['moving'] > 0
  assert results['recall_at_50']['all']['found'] > 0
  assert 0 < results['motion']['mask']['AP'] <= 100


def test_bad_input_is_named(tmp_path, capsys):
  root = str(tmp_path / 'layered')
  layered.generate(root, 0, 2, 32, 48, 0, progress=False)
  missing = sorted(glob.glob(os.path.join(root, 'flow', '*', '*.flo')))[0]
  os.remove(missing)
  assert flow_baseline.main(['--data', root, '--no-progress']) != 0
  assert missing in capsys.readouterr().err
  assert flow_baseline.main(['--data', str(tmp_path / 'absent'), '--no-progress']) != 0
  assert 'is not a directory' in capsys.readouterr().err
  with pytest.raises(ValueError, match='--threshold must be positive'):
    flow_baseline.evaluate_flow_baseline(root, 'val', threshold=0)
