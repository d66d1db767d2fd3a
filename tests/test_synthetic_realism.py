"""`realism`: off gives the original frames; on gives fixed and pole cameras, articulated walkers
with exact flow, camera effects on the images only, the paper's statistics, and deterministic
roots."""

import collections
import filecmp
import hashlib
import json
import math
import os

import numpy as np
import pytest

import helpers
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import synthetic
from imseg_jax.data.synthetic import dataset, scene as scene_lib, sensor

H, W = 96, 128


def test_realism_off_is_the_original_generator():
  """realism=0 (given or left out) makes the frames of the reference digest (the generator before
  the key existed, as in test_synthetic) and records no new argument, so caches stay valid."""
  digest = hashlib.sha256()
  for i in range(5):
    _, views, anns = synthetic.make_frame(0, 'train', i, 48, 64, realism=0.0)
    for key in ('image', 'pair', 'flow'):
      digest.update(np.ascontiguousarray(views[key]).tobytes())
    digest.update(json.dumps(anns, sort_keys=True).encode())
  assert digest.hexdigest() == '38d109f4c54f21ada824dc4ac97bd4f74c2d4e86cc4261ee993569e64b731a37'
  off = dataset._arguments(4, 2, 32, 40, 0, 0.2, 1.0, 'exact', 0.0)
  assert off == dataset._arguments(4, 2, 32, 40, 0, 0.2, 1.0, 'exact') and 'realism' not in off
  assert dataset._arguments(4, 2, 32, 40, 0, 0.2, 1.0, 'exact', 0.5)['realism'] == 0.5
  for bad in (1.5, -0.1, True, 'high'):
    with pytest.raises(ValueError, match='realism must be a number in'):
      dataset._arguments(4, 2, 32, 40, 0, 0.2, 1.0, 'exact', bad)


def test_fixed_and_pole_cameras_see_a_still_world():
  scenes = [synthetic.sample_scene(np.random.default_rng([4, i]), False, realism=1.0)
            for i in range(60)]
  fixed = [s for s in scenes if s['camera'] == s['camera_prev']]
  pole = [s for s in fixed if len(s['camera']) == 5]
  slow = [s for s in scenes if 0 < s['ego']['forward'] <= 0.3]
  assert 0.35 < len(fixed) / len(scenes) < 0.75 and pole and slow
  assert all(3.0 <= s['camera'][3] <= 7.0 and s['camera'][4] > 0.1 for s in pole)
  for s in (pole[0], next(s for s in fixed if len(s['camera']) == 3)):
    views = synthetic.render(s, H, W)
    world = views['labels'] < synthetic.OBJECT_BASE
    assert np.abs(views['flow'][world]).max() < 1e-3
    assert np.abs(views['static_flow']).max() < 1e-3
  # The pitched camera's ground: a ray (a, b, 1) tilted down by p falls (b cos p + sin p) per unit
  # of camera depth, so it meets the ground at depth height / (b cos p + sin p).
  views = synthetic.render(pole[0], H, W)
  height, tilt = pole[0]['camera'][3:]
  b = (np.arange(H)[:, None] - synthetic.HORIZON * (H - 1)) / (synthetic.FOCAL * W)
  expected = np.broadcast_to(height / (b * math.cos(tilt) + math.sin(tilt)), (H, W))
  ground = views['labels'] == synthetic.GROUND
  assert ground.mean() > 0.2
  assert np.allclose(views['depth'][ground], expected[ground], rtol=1e-4)


def _walker_scene(gait: bool) -> dict:
  """A fixed camera and one walker crossing 5 m ahead (its limbs swinging unless `gait` is off)."""
  rng = np.random.default_rng(0)
  world = scene_lib._sample_world(rng, 1.0)
  world['camera'] = world['camera_prev'] = (0.0, 0.0, 0.0)
  size, parts = scene_lib._articulated_parts(rng, 'pedestrian')
  walker = scene_lib._candidate(world, 'pedestrian', True, 'crossing', size, parts, np.zeros(2),
                                np.array([-0.3, 5.0]), math.pi / 2, np.array([0.15, 0.0]))
  if not gait:
    walker['gait'] = 0.0
  world['objects'] = [walker]
  return world


def test_articulated_walkers_have_limbs_moving_apart_and_exact_flow():
  articulated = synthetic.render(_walker_scene(True), H, W)
  rigid = synthetic.render(_walker_scene(False), H, W)
  mask = articulated['labels'] == synthetic.OBJECT_BASE
  assert mask.sum() > 60 and (mask == (rigid['labels'] == synthetic.OBJECT_BASE)).mean() > 0.97
  for views in (articulated, rigid):               # each flow maps the frame onto its pair
    error = np.abs(flow_lib.warp(views['pair'], views['flow'])
                   - views['image'].astype(np.float64)).mean(-1)
    seen = mask & views['valid']
    assert seen.sum() > 20 and error[seen].mean() < 1.0
  wrong = np.abs(flow_lib.warp(articulated['pair'], rigid['flow'])
                 - articulated['image'].astype(np.float64)).mean(-1)
  assert wrong[mask & articulated['valid']].mean() > 3.0   # a rigid flow misses the limbs
  both = mask & (rigid['labels'] == synthetic.OBJECT_BASE)
  rigid_flow, limb_flow = rigid['flow'][both], articulated['flow'][both]
  assert np.ptp(rigid_flow[:, 0]) < 0.5                  # one rigid motion: nearly one flow
  differs = np.abs(limb_flow - rigid_flow).max(1) > 0.5   # swinging limbs move otherwise
  assert 0.1 < differs.mean() < 0.9 and np.ptp(limb_flow[:, 0]) > 1.0


def test_camera_effects_change_the_images_not_the_exact_flow():
  scene, views, _ = synthetic.make_frame(1, 'train', 0, H, W, realism=1.0)
  clean = synthetic.render(scene, H, W)
  for key in ('flow', 'static_flow', 'labels', 'valid'):
    assert np.array_equal(views[key], clean[key]), key
  for key in ('image', 'pair'):
    change = np.abs(views[key].astype(np.float64) - clean[key]).mean()
    assert 0.5 < change < 25.0, key
  again = sensor.degrade(np.random.default_rng(3), clean, 1.0)
  repeat = sensor.degrade(np.random.default_rng(3), clean, 1.0)
  assert np.array_equal(again['image'], repeat['image'])
  grey = {'image': np.full((H, W, 3), 128, np.uint8), 'pair': np.full((H, W, 3), 128, np.uint8)}
  out = sensor.degrade(np.random.default_rng(5), grey, 1.0)
  centre, corner = out['image'][H // 2 - 8:H // 2 + 8, W // 2 - 8:W // 2 + 8], out['image'][:8, :8]
  assert out['image'].std() > 0.3 and not np.array_equal(out['image'], out['pair'])
  assert centre.mean() > corner.mean()                   # vignetting darkens the corners


def test_class_and_moving_frequencies_follow_the_paper_with_realism_and_walkers_pair_up():
  counts, pairs = collections.Counter(), 0
  for i in range(300):
    negative = synthetic.is_negative(i, 0.2)
    scene = synthetic.sample_scene(np.random.default_rng([6, i]), negative, 0.2, realism=1.0)
    moving = [o['moving'] for o in scene['objects']]
    assert not any(moving) if negative else any(moving)
    assert len(moving) <= synthetic.OBJECTS_PER_FRAME[1]
    counts.update((o['category'], o['moving']) for o in scene['objects'])
    walkers = [o for o in scene['objects'] if o['category'] == 'pedestrian' and o['moving']]
    pairs += any(np.linalg.norm(a['position'] - b['position']) < 1.6
                 and a['heading'] == b['heading'] for a in walkers for b in walkers if a is not b)
  assert pairs >= 3                                      # walkers walking together
  helpers.assert_paper_proportions(counts)


def _files(root):
  return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)


def test_realism_roots_are_deterministic_across_worker_counts(tmp_path):
  args = ['--num-train', '4', '--num-val', '2', '--height', '32', '--width', '40', '--seed', '2']
  assert synthetic.main(['--out', str(tmp_path / 'cli'), '--workers', '1', '--no-progress',
                         '--realism', '0.5'] + args) == 0
  summary = synthetic.generate(tmp_path / 'pool', 4, 2, 32, 40, 2, workers=2, progress=False,
                               realism=0.5)
  a, b = tmp_path / 'cli', tmp_path / 'pool'
  _, mismatch, errors = filecmp.cmpfiles(a, b, _files(a), shallow=False)
  assert _files(a) == _files(b) and not mismatch and not errors
  assert summary['arguments']['realism'] == 0.5
  assert json.loads((a / 'synthetic.json').read_text())['arguments']['realism'] == 0.5
