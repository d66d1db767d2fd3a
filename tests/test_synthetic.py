"""The synthetic road scenes are physically consistent, match the paper's statistics, and the
generator writes deterministic canonical roots."""

import collections
import filecmp
import hashlib
import json
import math
import os

import numpy as np
import pytest

import helpers
from imseg_jax import config as config_lib
from imseg_jax import infer
from imseg_jax.data import datasets
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as fmt
from imseg_jax.data import synthetic
from imseg_jax.errors import UserError
from imseg_jax.data import validate
from imseg_jax.data.synthetic import dataset
from imseg_jax.data.synthetic.scene import _separation

H, W = 96, 128
PX = W / synthetic.REFERENCE_WIDTH  # separation thresholds are px at 256 px wide


@pytest.fixture(scope='module')
def frames():
  """A handful of rendered frames (scene, views, annotations), positives and negatives."""
  return [synthetic.make_frame(3, 'train', i, H, W) for i in range(14)]


def _ego_flow(scene, depth):
  """Flow of a static world from depth and the two camera poses (written independently of the
  renderer: back-project, move into the t-1 camera, project)."""
  f, cx, cy = synthetic.FOCAL * W, (W - 1) / 2, synthetic.HORIZON * (H - 1)
  ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
  x, z, yaw = scene['camera']
  px, pz, pyaw = scene['camera_prev']
  a, b = (xs - cx) / f, (ys - cy) / f
  finite = np.isfinite(depth)
  d = np.where(finite, depth, 1.0)
  # Camera-t point (a d, b d, d) -> world (yaw about the vertical axis) -> camera t-1.
  wx = math.cos(yaw) * a * d + math.sin(yaw) * d + np.where(finite, x - px, 0.0)
  wy = b * d
  wz = -math.sin(yaw) * a * d + math.cos(yaw) * d + np.where(finite, z - pz, 0.0)
  qx = math.cos(pyaw) * wx - math.sin(pyaw) * wz
  qz = math.sin(pyaw) * wx + math.cos(pyaw) * wz
  return np.stack([f * qx / qz + cx - xs, f * wy / qz + cy - ys], -1)


def _ego_flow_at(scene, x, y, depth):
  """Static flow at image point (x, y) of a point at camera depth `depth`."""
  f, cx, cy = synthetic.FOCAL * W, (W - 1) / 2, synthetic.HORIZON * (H - 1)
  cam_x, cam_z, yaw = scene['camera']
  px, pz, pyaw = scene['camera_prev']
  a, b = (x - cx) / f, (y - cy) / f
  wx = math.cos(yaw) * a * depth + math.sin(yaw) * depth + cam_x - px
  wz = -math.sin(yaw) * a * depth + math.cos(yaw) * depth + cam_z - pz
  qx = math.cos(pyaw) * wx - math.sin(pyaw) * wz
  qz = math.sin(pyaw) * wx + math.cos(pyaw) * wz
  return np.array([f * qx / qz + cx - x, f * b * depth / qz + cy - y])


def test_warping_the_pair_by_the_flow_reproduces_the_frame(frames):
  moved, mover_pixels, mover_valid = 0, 0, 0
  for scene, views, anns in frames:
    valid = views['valid']
    assert valid.mean() > 0.6
    for ann in anns:
      if ann['moving']:
        mask = views['labels'] == synthetic.OBJECT_BASE + ann['object_index']
        mover_pixels += mask.sum()
        mover_valid += (mask & valid).sum()
    image = views['image'].astype(np.float64)
    error = np.abs(flow_lib.warp(views['pair'], views['flow']) - image).mean(-1)[valid]
    assert error.mean() < 3.0 and np.percentile(error, 95) < 12.0
    still = np.abs(views['pair'].astype(np.float64) - image).mean(-1)[valid]
    if np.abs(views['flow'][valid]).max() > 2.0:
      moved += 1
      assert still.mean() > 2 * error.mean()  # the flow explains the change
  assert moved >= len(frames) // 2
  assert mover_valid > 0.6 * mover_pixels  # movers are checked too, not just masked out


def test_static_world_flow_follows_from_depth_and_ego_motion(frames):
  checked = 0
  for scene, views, anns in frames:
    ego = _ego_flow(scene, views['depth'].astype(np.float64))
    static = views['labels'] < synthetic.OBJECT_BASE
    for ann in anns:
      if not ann['moving']:
        static |= views['labels'] == synthetic.OBJECT_BASE + ann['object_index']
    np.testing.assert_allclose(views['flow'][static], ego[static], atol=2e-2)
    checked += 1
  assert checked == len(frames)


def _moves_with_ground(scene, views, ann):
  """Share of the object's central bottom pixels (above the ground) whose flow is the ground's
  ego flow at the contact line, within half a row of ground flow; None if none is on the ground."""
  cy = synthetic.HORIZON * (H - 1)
  labels = views['labels']
  mask = labels == synthetic.OBJECT_BASE + ann['object_index']
  cols = np.flatnonzero(mask.any(0))
  lo, hi = np.percentile(cols, [30, 70])
  ground_depth = lambda y: synthetic.FOCAL * W * synthetic.CAMERA_HEIGHT / (y - cy)
  hits = []
  for x in cols[(cols >= lo) & (cols <= hi)]:
    y = np.flatnonzero(mask[:, x])[-1]
    if y + 1 >= H or labels[y + 1, x] != synthetic.GROUND or y + 0.5 <= cy:
      continue
    contact = _ego_flow_at(scene, x, y + 0.5, ground_depth(y + 0.5))
    below = _ego_flow_at(scene, x, y + 1.0, ground_depth(y + 1.0))
    tolerance = 1.2 * np.linalg.norm(below - contact) + 0.02
    hits.append(np.linalg.norm(views['flow'][y, x] - contact) <= tolerance)
  return np.mean(hits) if hits else None


def test_static_objects_move_like_the_ground_they_stand_on_and_movers_do_not(frames):
  """At the bottom edge of a vehicle or pedestrian (cyclists stand on a thin wheel), a static
  object's flow is the ground's ego flow; a mover's is not."""
  checked = collections.Counter()
  for scene, views, anns in frames:
    for ann in anns:
      obj = scene['objects'][ann['object_index']]
      if obj['category'] == 'cyclist' or ann['area'] < 40:
        continue
      share = _moves_with_ground(scene, views, ann)
      if share is None:
        continue
      if not ann['moving']:
        assert share >= 0.8, (obj['category'], obj['motion'], share)
      elif obj['motion'] != 'with_ego':
        assert share <= 0.5, (obj['category'], obj['motion'], share)
      checked[bool(ann['moving'])] += 1
  assert checked[False] >= 5 and checked[True] >= 3


def test_moving_objects_flow_differs_from_the_static_flow(frames):
  movers = 0
  for scene, views, anns in frames:
    ego = _ego_flow(scene, views['depth'].astype(np.float64))
    for ann in anns:
      if not ann['moving']:
        continue
      obj = scene['objects'][ann['object_index']]
      mask = views['labels'] == synthetic.OBJECT_BASE + ann['object_index']
      difference = np.linalg.norm(views['flow'][mask] - ego[mask], axis=-1).mean()
      needed = (synthetic.MIN_SEPARATION_WITH_EGO if obj['motion'] == 'with_ego'
                else 0.9 * synthetic.MIN_SEPARATION)
      assert difference >= needed * PX, (obj['category'], obj['motion'], difference)
      movers += 1
  assert movers >= 8


def test_annotations_are_the_visible_masks(frames):
  for scene, views, anns in frames:
    for ann in anns:
      mask = fmt.decode_segmentation(ann['segmentation'], H, W)
      np.testing.assert_array_equal(mask, views['labels'] == synthetic.OBJECT_BASE
                                    + ann['object_index'])
      ys, xs = np.nonzero(mask)
      assert ann['bbox'] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
      assert ann['area'] == mask.sum() >= synthetic.MIN_AREA and ann['iscrowd'] == 0
      assert ann['moving'] == int(scene['objects'][ann['object_index']]['moving'])


def test_frames_with_and_without_ego_motion_and_nearly_still_movers():
  scenes = [synthetic.sample_scene(np.random.default_rng([1, i]), False) for i in range(150)]
  forward = np.array([s['ego']['forward'] for s in scenes])
  assert 0.05 < (forward == 0).mean() < 0.3 and forward.max() > 0.9
  motions = collections.Counter(o['motion'] for s in scenes for o in s['objects'] if o['moving'])
  assert motions['with_ego'] > 0 and motions['crossing'] > 0 and motions['oncoming'] > 0


def test_class_and_moving_frequencies_follow_the_paper():
  counts = collections.Counter()
  for i in range(400):
    negative = synthetic.is_negative(i, 0.2)
    scene = synthetic.sample_scene(np.random.default_rng([2, i]), negative, 0.2)
    moving = [o['moving'] for o in scene['objects']]
    assert not any(moving) if negative else any(moving)
    assert len(moving) <= synthetic.OBJECTS_PER_FRAME[1]
    counts.update((o['category'], o['moving']) for o in scene['objects'])
  helpers.assert_paper_proportions(counts)
  car_moving = counts[('car', True)] / (counts[('car', True)] + counts[('car', False)])
  assert abs(car_moving - 8788 / (29656 + 8788)) < 0.05


def test_frames_are_byte_identical_to_the_reference_digest():
  """sha256 of the image, pair, flow and annotations of five frames (the last one negative), as
  the single-module generator of commit b99a2f9 made them: a change to the output must bump
  VERSION and this digest."""
  digest = hashlib.sha256()
  for i in range(5):
    _, views, anns = synthetic.make_frame(0, 'train', i, 48, 64)
    for key in ('image', 'pair', 'flow'):
      digest.update(np.ascontiguousarray(views[key]).tobytes())
    digest.update(json.dumps(anns, sort_keys=True).encode())
  assert digest.hexdigest() == '38d109f4c54f21ada824dc4ac97bd4f74c2d4e86cc4261ee993569e64b731a37'


def test_negative_schedule_is_exact():
  assert sum(synthetic.is_negative(i, 0.2) for i in range(1000)) == 200
  assert sum(synthetic.is_negative(i, 0.35) for i in range(200)) == 70
  assert not any(synthetic.is_negative(i, 0.0) for i in range(50))
  assert all(synthetic.is_negative(i, 1.0) for i in range(50))


def _files(root):
  return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)


@pytest.fixture(scope='module')
def generated(tmp_path_factory):
  """The same small root written by the CLI (one worker) and by generate() (two workers)."""
  base = tmp_path_factory.mktemp('synthetic')
  args = ['--num-train', '6', '--num-val', '3', '--height', '48', '--width', '64', '--seed', '5']
  assert synthetic.main(['--out', str(base / 'cli'), '--workers', '1', '--no-progress'] + args) == 0
  summary = synthetic.generate(base / 'pool', 6, 3, 48, 64, 5, workers=2, progress=False)
  return base, summary


def test_generation_is_deterministic_across_worker_counts(generated):
  base, summary = generated
  a, b = base / 'cli', base / 'pool'
  assert _files(a) == _files(b) and len(_files(a)) == 3 * 9 + 3
  match, mismatch, errors = filecmp.cmpfiles(a, b, _files(a), shallow=False)
  assert not mismatch and not errors
  assert summary['splits']['train']['frames'] == 6 and summary['frames_per_second'] > 0


def test_root_is_canonical_and_holds_the_rendered_frames(generated):
  base, _ = generated
  root = base / 'cli'
  assert not validate.validate_root(root).errors
  split = fmt.read_split(root, 'train')
  assert [c['name'] for c in split.categories] == ['car', 'van', 'truck', 'pedestrian', 'cyclist']
  assert [c['id'] for c in split.categories] == [1, 2, 3, 4, 5]
  image = split.images[1]
  assert image['sequence'] and image['frame_index'] == 1
  assert (image['height'], image['width']) == (48, 64)
  frame = fmt.read_frame(root, image, need_flow=True)
  _, views, anns = synthetic.make_frame(5, 'train', 1, 48, 64)
  np.testing.assert_array_equal(frame['image'], views['image'])
  np.testing.assert_array_equal(frame['pair'], views['pair'])
  np.testing.assert_array_equal(frame['flow'], views['flow'])
  assert len(split.anns_by_image[image['id']]) == len(anns)
  assert len(fmt.read_split(root, 'val').images) == 3
  info = json.loads((root / 'synthetic.json').read_text())
  assert info['arguments'] == {'num_train': 6, 'num_val': 3, 'height': 48, 'width': 64, 'seed': 5,
                               'negative_fraction': 0.2, 'min_separation': 1.0, 'flow': 'exact'}


def test_ensure_synthetic_reuses_or_regenerates(generated, tmp_path):
  base, _ = generated
  root = base / 'pool'
  stamp = os.stat(fmt.split_path(root, 'train')).st_mtime_ns
  kept = synthetic.ensure_synthetic(root, 6, 3, 48, 64, 5, workers=1, progress=False)
  assert not kept['generated'] and os.stat(fmt.split_path(root, 'train')).st_mtime_ns == stamp
  fresh = tmp_path / 'root'
  made = synthetic.ensure_synthetic(fresh, 2, 1, 32, 40, 0, workers=1, progress=False)
  assert made['generated']
  remade = synthetic.ensure_synthetic(fresh, 3, 1, 32, 40, 0, workers=1, progress=False)
  assert remade['generated'] and len(fmt.read_split(fresh, 'train').images) == 3
  assert sorted(os.listdir(tmp_path)) == ['root']  # no temporary folders left behind


def test_interrupted_generation_leaves_no_root(tmp_path, monkeypatch):
  def broken(task):
    raise KeyboardInterrupt
  monkeypatch.setattr(dataset, '_frame_task', broken)
  with pytest.raises(KeyboardInterrupt):
    synthetic.generate(tmp_path / 'root', 2, 1, 32, 40, 0, workers=1, progress=False)
  assert os.listdir(tmp_path) == []


def test_refuses_to_replace_other_data_and_bad_arguments(tmp_path):
  (tmp_path / 'mine').mkdir()
  (tmp_path / 'mine' / 'notes.txt').write_text('keep')
  with pytest.raises(UserError, match='no synthetic.json'):
    synthetic.generate(tmp_path / 'mine', 1, 1, 32, 40, 0, workers=1, progress=False)
  with pytest.raises(ValueError, match='negative_fraction'):
    synthetic.generate(tmp_path / 'x', 1, 1, 32, 40, 0, negative_fraction=1.5)
  with pytest.raises(ValueError, match='height'):
    synthetic.generate(tmp_path / 'x', 1, 1, 8, 40, 0)


def test_min_separation_sets_how_visibly_movers_move():
  for threshold in (1.0, 3.0):
    separations = []
    for i in range(60):
      scene = synthetic.sample_scene(np.random.default_rng([7, i]), False, 0.2, threshold)
      separations += [_separation(scene, obj)[0] for obj in scene['objects']
                      if obj['moving'] and obj['motion'] != 'with_ego']
    assert separations and min(separations) >= threshold
  with pytest.raises(ValueError, match='min_separation'):
    synthetic.generate('/nonexistent', 1, 1, 32, 32, 0, min_separation=0.0)


def test_dis_flow_is_infers_flow_and_agrees_with_the_exact_flow(frames):
  """The stored DIS flow is what `infer` computes for the frame and its previous frame, it points
  the way the exact flow does, and it is deterministic."""
  ratios, valid_errors = [], []
  for _, views, anns in frames:
    dis = synthetic.stored_flow(views, 'dis-medium')
    np.testing.assert_array_equal(dis, infer.frame_flow(views['image'], views['pair'], False, 'f',
                                                        'dis-medium', None))
    np.testing.assert_array_equal(dis, synthetic.stored_flow(views, 'dis-medium'))
    error = np.linalg.norm(dis - views['flow'], axis=-1)
    valid_errors.append(error[views['valid']])
    for ann in anns:
      mask = views['labels'] == synthetic.OBJECT_BASE + ann['object_index']
      magnitude = np.median(np.linalg.norm(views['flow'][mask], axis=-1))
      if ann['moving'] and ann['area'] >= 100 and magnitude > 2.0:
        ratios.append(np.median(error[mask]) / magnitude)
  # Median end-point errors (px; the flow's median magnitude is 2-3 px): the wrong direction would
  # give about twice the magnitude.
  assert np.median(np.concatenate(valid_errors)) < 1.0
  assert len(ratios) >= 5 and np.median(ratios) < 0.5, ratios
  assert synthetic.stored_flow(frames[0][1]) is frames[0][1]['flow']


def test_dis_roots_are_deterministic_recorded_and_cached_apart(generated, tmp_path, monkeypatch):
  base, _ = generated
  args = ['--num-train', '6', '--num-val', '3', '--height', '48', '--width', '64', '--seed', '5',
          '--flow', 'dis-medium']
  assert synthetic.main(['--out', str(tmp_path / 'cli'), '--workers', '1', '--no-progress']
                        + args) == 0
  synthetic.generate(tmp_path / 'pool', 6, 3, 48, 64, 5, workers=2, progress=False,
                     flow='dis-medium')
  names = _files(tmp_path / 'cli')
  _, mismatch, errors = filecmp.cmpfiles(tmp_path / 'cli', tmp_path / 'pool', names, shallow=False)
  assert not mismatch and not errors
  info = json.loads((tmp_path / 'cli' / 'synthetic.json').read_text())
  assert info['arguments']['flow'] == 'dis-medium'
  image = fmt.read_split(tmp_path / 'cli', 'train').images[1]
  _, views, _ = synthetic.make_frame(5, 'train', 1, 48, 64)
  np.testing.assert_array_equal(fmt.read_frame(tmp_path / 'cli', image, need_flow=True)['flow'],
                                synthetic.stored_flow(views, 'dis-medium'))
  # Images and annotations are the exact root's; only the flow files differ.
  flows = [n for n in names if n.startswith(fmt.FLOW_DIR)]
  same, _, _ = filecmp.cmpfiles(base / 'cli', tmp_path / 'cli', names, shallow=False)
  assert set(names) - set(same) == set(flows) | {'synthetic.json'}
  kept = synthetic.ensure_synthetic(tmp_path / 'cli', 6, 3, 48, 64, 5, workers=1, progress=False,
                                    flow='dis-medium')
  assert not kept['generated']
  with pytest.raises(ValueError, match='flow must be one of'):
    synthetic.generate(tmp_path / 'x', 1, 1, 32, 40, 0, flow='raft')
  # The cache keeps exact and DIS sets in different roots.
  monkeypatch.setenv('IMSEG_JAX_CACHE', str(tmp_path / 'cache'))
  cfg = config_lib.base_config()
  s = cfg.datasets.main.synthetic
  s.num_train, s.num_val, s.height, s.width = 1, 1, 32, 40
  exact = datasets.resolve_datasets(cfg, progress=False).datasets.main.root
  s.flow = 'dis-fast'
  dis = datasets.resolve_datasets(cfg, progress=False).datasets.main.root
  assert exact != dis
  recorded = [json.loads(open(os.path.join(r, 'synthetic.json')).read())['arguments']['flow']
              for r in (exact, dis)]
  assert recorded == ['exact', 'dis-fast']
