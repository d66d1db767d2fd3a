"""The layered scene family (the held-out check's data): exact flow, the unseen class, negatives,
the visibly-moving rule, deterministic canonical roots; and the evaluator's `recall_at_50`."""

import filecmp
import json
import os

import numpy as np
import pytest

from imseg_jax import config as config_lib
from imseg_jax import evaluate
from imseg_jax import presets
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as fmt
from imseg_jax.data import layered
from imseg_jax.data import pipeline
from imseg_jax.data import validate
from imseg_jax.data.synthetic import MIN_AREA, REFERENCE_WIDTH, is_negative, root_arguments

H, W = 96, 128
PX = W / REFERENCE_WIDTH
ANIMAL_ID = layered.LAYERED_CATEGORIES.index('animal') + 1


@pytest.fixture(scope='module')
def frames():
  """Rendered frames (scene, views, annotations), 5 of them negative."""
  return [layered.make_frame(1, 'val', i, H, W) for i in range(25)]


def _plane_flow(scene):
  """The plane's flow written out from the homography (independently of the renderer)."""
  ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
  m = scene['ego']
  w = m[2, 0] * xs + m[2, 1] * ys + m[2, 2]
  return np.stack([(m[0, 0] * xs + m[0, 1] * ys + m[0, 2]) / w - xs,
                   (m[1, 0] * xs + m[1, 1] * ys + m[1, 2]) / w - ys], -1)


def _sprite_flow(scene, sprite, xs, ys):
  """A sprite's flow at frame-t pixels: its own scale about its foot and shift, then the plane's
  homography."""
  (fx, fy), (dx, dy), s = sprite['foot'], sprite['shift'], sprite['scale']
  x, y = fx + s * (xs - fx) + dx, fy + s * (ys - fy) + dy
  m = scene['ego']
  w = m[2, 0] * x + m[2, 1] * y + m[2, 2]
  return np.stack([(m[0, 0] * x + m[0, 1] * y + m[0, 2]) / w - xs,
                   (m[1, 0] * x + m[1, 1] * y + m[1, 2]) / w - ys], -1)


def test_flow_is_each_layers_motion_and_warping_the_pair_reproduces_the_frame(frames):
  moved = 0
  for scene, views, _ in frames:
    labels, flow = views['labels'], views['flow'].astype(np.float64)
    plane = labels == 0
    np.testing.assert_allclose(flow[plane], _plane_flow(scene)[plane], atol=1e-3)
    for k, sprite in enumerate(scene['sprites']):
      ys, xs = np.nonzero(labels == k + 1)
      np.testing.assert_allclose(flow[ys, xs], _sprite_flow(scene, sprite, xs, ys), atol=1e-3)
    # Away from layer edges (bilinear sampling mixes layers there) on pixels visible in both.
    padded = np.pad(labels, 1, mode='edge')
    uniform = np.all([padded[1 + dy:H + 1 + dy, 1 + dx:W + 1 + dx] == labels
                      for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
    checked = views['valid'] & uniform
    assert checked.mean() > 0.75
    image = views['image'].astype(np.float64)
    error = np.abs(flow_lib.warp(views['pair'], views['flow']) - image).mean(-1)[checked]
    assert error.mean() < 1.5 and np.percentile(error, 95) < 5.0
    if np.abs(flow[checked]).max() > 2.0:
      moved += 1
      still = np.abs(views['pair'].astype(np.float64) - image).mean(-1)[checked]
      assert still.mean() > 3 * error.mean()
  assert moved >= len(frames) // 2


def test_movers_are_visibly_moving_and_static_objects_move_with_the_plane(frames):
  movers = 0
  for scene, views, anns in frames:
    plane = _plane_flow(scene)
    for ann in anns:
      mask = views['labels'] == ann['object_index'] + 1
      difference = np.linalg.norm(views['flow'][mask] - plane[mask], axis=-1)
      if ann['moving']:
        movers += 1
        assert difference.min() >= layered.MIN_SEPARATION * PX - 1e-3
        assert np.linalg.norm(views['flow'][mask], axis=-1).max() <= layered.MAX_FLOW * PX + 1e-3
      else:
        assert difference.max() < 1e-3
  assert movers >= 20


def test_negative_frames_hold_static_objects_only(frames):
  negatives = [i for i in range(len(frames)) if is_negative(i, 0.2)]
  assert len(negatives) == 5
  for i, (scene, _, anns) in enumerate(frames):
    if i in negatives:
      assert anns and not any(a['moving'] for a in anns)
      assert not any(s['moving'] for s in scene['sprites'])
    else:
      assert any(a['moving'] for a in anns)


def test_the_unseen_class_is_annotated_like_the_others(frames):
  seen = {0: 0, 1: 0}
  for scene, views, anns in frames:
    for ann in anns:
      sprite = scene['sprites'][ann['object_index']]
      assert layered.LAYERED_CATEGORIES[ann['category_id'] - 1] == sprite['category']
      assert ann['moving'] == int(sprite['moving'])
      mask = fmt.decode_segmentation(ann['segmentation'], H, W)
      np.testing.assert_array_equal(mask, views['labels'] == ann['object_index'] + 1)
      x, y, w, h = ann['bbox']
      assert ann['area'] == mask.sum() == mask[y:y + h, x:x + w].sum() >= MIN_AREA
      if ann['category_id'] == ANIMAL_ID:
        assert sprite['category'] == 'animal' and sprite['view'] == 'side'
        assert 0.3 < h / w < 1.0            # a quadruped: wider than tall
        seen[ann['moving']] += 1
  assert seen[0] >= 2 and seen[1] >= 2


def test_min_separation_is_the_embedded_defaults():
  assert (layered.MIN_SEPARATION ==
          presets.synthetic_default().datasets.main.synthetic.min_separation)


# ----------------------------------------------------------------------------- roots


@pytest.fixture(scope='module')
def roots(tmp_path_factory):
  """The same small root written by the CLI (one process) and by `generate` (two workers)."""
  base = tmp_path_factory.mktemp('layered')
  args = ['--num-train', '2', '--num-val', '5', '--height', '48', '--width', '64', '--seed', '3']
  assert layered.main(['--out', str(base / 'cli'), '--workers', '1', '--no-progress'] + args) == 0
  layered.generate(base / 'pool', 2, 5, 48, 64, 3, workers=2, progress=False)
  return base


def _files(root):
  return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, names in os.walk(root)
                for f in names)


def test_generation_is_deterministic_across_worker_counts(roots):
  a, b = roots / 'cli', roots / 'pool'
  assert _files(a) == _files(b) and len(_files(a)) == 3 * 7 + 3
  _, mismatch, errors = filecmp.cmpfiles(a, b, _files(a), shallow=False)
  assert not mismatch and not errors


def test_root_validates_and_records_its_arguments_and_counts(roots):
  root = roots / 'cli'
  report = validate.validate_root(root)
  assert not report.errors, report.errors
  info = json.loads((root / 'layered.json').read_text())
  assert info['arguments'] == root_arguments('layered', 2, 5, 48, 64, 3, 0.2,
                                             layered.MIN_SEPARATION, 'exact')
  for name in ('train', 'val'):
    split = fmt.read_split(root, name)
    assert [c['name'] for c in split.categories] == list(layered.LAYERED_CATEGORIES)
    anns = [a for im in split.images for a in split.anns_by_image[im['id']]]
    counts = info['splits'][name]
    assert counts['frames'] == len(split.images) and counts['annotations'] == len(anns)
    assert counts['classes']['animal']['moving'] == sum(
        a['moving'] for a in anns if a['category_id'] == ANIMAL_ID)
    image = split.images[0]
    assert image['sequence'] == f'{name}_000000' and image['frame_index'] == 1
    sample = fmt.read_frame(root, image, need_flow=True)
    _, views, _ = layered.make_frame(3, name, 0, 48, 64)
    np.testing.assert_array_equal(sample['image'], views['image'])
    np.testing.assert_array_equal(sample['pair'], views['pair'])
    np.testing.assert_array_equal(sample['flow'], views['flow'])


def test_the_loader_reads_the_unseen_class_as_a_moving_object_without_a_label(roots):
  with pytest.warns(UserWarning, match='animal'):
    source = pipeline.open_source(roots / 'cli', 'val', config_lib.CATEGORIES, need_flow=True,
                                  flow_source='file', need_pair=False)
  split = fmt.read_split(roots / 'cli', 'val')
  checked = 0
  for i, image in enumerate(split.images):
    anns = split.anns_by_image[image['id']]
    sample = source[i]
    for ann, label, moving in zip(anns, sample['classes'], sample['moving']):
      assert moving == ann['moving']
      assert (label == 0) == (ann['category_id'] == ANIMAL_ID)
      checked += ann['category_id'] == ANIMAL_ID
  assert checked >= 1


def test_estimated_flow_roots_and_bad_arguments(tmp_path, capsys):
  root = tmp_path / 'dis'
  layered.generate(root, 0, 2, 48, 64, 0, flow='dis-medium', progress=False)
  split = fmt.read_split(root, 'val')
  assert fmt.list_splits(root) == ['val']
  sample = fmt.read_frame(root, split.images[1], need_flow=True)
  np.testing.assert_array_equal(
      sample['flow'], flow_lib.compute_flow(sample['image'], sample['pair'], 'dis-medium'))
  assert layered.main(['--out', str(tmp_path / 'x'), '--num-val', '0', '--no-progress']) == 2
  assert 'num_train + num_val must be positive' in capsys.readouterr().err
  other = tmp_path / 'other'
  other.mkdir()
  (other / 'keep.txt').write_text('not a layered root')
  assert layered.main(['--out', str(other), '--num-val', '1', '--no-progress']) == 2
  assert 'no layered.json' in capsys.readouterr().err and (other / 'keep.txt').exists()


# ----------------------------------------------------------------------------- recall_at_50


def _square(h, w, x, y, side):
  mask = np.zeros((h, w), bool)
  mask[y:y + side, x:x + side] = True
  return mask


def test_recall_at_50_counts_moving_objects_per_category_at_the_score_and_at_any_score():
  h, w = 40, 60
  categories = [{'id': 1, 'name': 'car'}, {'id': 2, 'name': 'van'}, {'id': 6, 'name': 'animal'}]
  gt = {1: [(1, 1, 1, 2, 2, 0), (2, 6, 1, 20, 2, 0), (3, 1, 0, 40, 2, 0), (4, 2, 0, 2, 25, 0),
            (5, 1, 1, 30, 25, 1)],
        2: [(6, 6, 1, 2, 2, 0)]}                 # (id, category, moving, x, y, crowd): 10x10
  images, anns_by_image = [], {}
  for image_id, objects in gt.items():
    images.append({'id': image_id, 'width': w, 'height': h, 'file_name': f'{image_id}.png',
                   'pair_file_name': f'{image_id}.png'})
    anns_by_image[image_id] = [
        {'id': i, 'image_id': image_id, 'category_id': c, 'moving': m, 'iscrowd': crowd,
         'bbox': [x, y, 10, 10], 'area': 100,
         'segmentation': fmt.mask_to_rle(_square(h, w, x, y, 10).astype(np.uint8))}
        for i, c, m, x, y, crowd in objects]
  split = fmt.Split(root='', split='val', images=images, anns_by_image=anns_by_image,
                    categories=categories)

  def dets(*found):
    """Motion detections (x, y, score): 10x10 squares."""
    return {'motion': {'masks': np.stack([_square(h, w, x, y, 10) for x, y, _ in found]
                                         ) if found else np.zeros((0, h, w), bool),
                       'boxes': np.array([[x, y, x + 10, y + 10] for x, y, _ in found],
                                         np.float32).reshape(-1, 4),
                       'scores': np.array([s for _, _, s in found], np.float32),
                       'classes': np.ones(len(found), np.int32)}}

  acc = evaluate.Accumulator(config_lib.base_config(), split)
  # Image 1: the moving car found (IoU 0.67), the moving animal only by a low-scoring instance,
  # the static car fired on, the static van and the crowd region not counted as moving.
  acc.add(images[0], dets((4, 2, 0.9), (20, 3, 0.2), (40, 2, 0.8)))
  # Image 2: a moving animal covered at IoU 0.43 only (6 of 10 columns): not found.
  acc.add(images[1], dets((6, 2, 0.9)))
  metrics = acc.metrics()
  recall = metrics['recall_at_50']
  assert recall['score'] == 0.5 and recall['iou'] == 0.5
  assert set(recall['per_class']) == {'car', 'animal'}          # the van is static only
  assert recall['per_class']['car'] == {'moving': 1, 'found': 1, 'recall': 100.0,
                                        'found_any_score': 1, 'recall_any_score': 100.0}
  assert recall['per_class']['animal'] == {'moving': 2, 'found': 0, 'recall': 0.0,
                                           'found_any_score': 1, 'recall_any_score': 50.0}
  assert recall['all']['moving'] == 3 and recall['all']['found'] == 1
  assert recall['all']['recall_any_score'] == pytest.approx(200 / 3)
  assert metrics['moving_static']['car']['static_fired'] == 1
  assert metrics['moving_static']['van']['static_fired'] == 0
  table = evaluate.format_tables({**metrics, 'latency': {'ms_per_frame': 1.0, 'fps': 1000.0,
                                                         'batch_size': 1, 'device': 'cpu'}})
  assert '| animal | 2      | 0            | 0.00   | 1         | 50.00  |' in table
