"""Evaluation: COCO AP equal to pycocotools' COCOeval, pixel IoU, and the command end to end."""

import contextlib
import copy
import io
import json
import os

import numpy as np
import pytest
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from helpers import NUM_VAL
from helpers import ROOT_HW
from helpers import make_workdir
from imseg_jax import evaluate
from imseg_jax.data import format as fmt
from imseg_jax.data import tfds_builder


@pytest.fixture(scope='module')
def evaluated(tmp_path_factory, repo_root):
  """The evaluate command run once on the tiny workdir: (workdir, root, results JSON, rc)."""
  workdir, root = make_workdir(tmp_path_factory.mktemp('evaluate'), repo_root)
  out = os.path.join(workdir, 'eval.json')
  rc = evaluate.main(['--workdir', workdir, '--out', out, '--no-progress'])
  with open(out) as f:
    return workdir, root, json.load(f), rc


# ----------------------------------------------------------------------------- COCO AP


def _rle(mask):
  return fmt.mask_to_rle(mask)


def _coco_case(seed=0, h=40, w=50):
  """GT over 12 frames (some without GT, some crowd, one polygon) and detections (some frames
  without any): shifted copies of GT masks with random scores and classes, plus false positives."""
  rng = np.random.default_rng(seed)
  images, anns, dets = [], [], []
  for i in range(12):
    images.append({'id': i + 1, 'width': w, 'height': h, 'file_name': f'{i}.png'})
    for _ in range(0 if i % 4 == 0 else int(rng.integers(1, 4))):
      x, y = int(rng.integers(0, w - 15)), int(rng.integers(0, h - 15))
      bw, bh = int(rng.integers(5, 15)), int(rng.integers(5, 15))
      mask = np.zeros((h, w), np.uint8)
      mask[y:y + bh, x:x + bw] = 1
      seg = (_rle(mask) if len(anns) % 5 else
             [[x, y, x + bw, y, x + bw, y + bh, x, y + bh]])
      anns.append({'id': len(anns) + 1, 'image_id': i + 1, 'category_id': int(rng.integers(1, 3)),
                   'bbox': [x, y, bw, bh], 'area': float(bw * bh),
                   'iscrowd': int(rng.random() < 0.15), 'segmentation': seg})
      if i % 5 == 1:
        continue                                                 # GT but no detections
      for _ in range(2):
        moved = np.roll(mask, (int(rng.integers(-3, 4)), int(rng.integers(-3, 4))), (0, 1))
        ys, xs = np.nonzero(moved)
        dets.append({'image_id': i + 1, 'category_id': int(rng.integers(1, 3)),
                     'bbox': [float(xs.min()), float(ys.min()), float(np.ptp(xs) + 1),
                              float(np.ptp(ys) + 1)],
                     'score': float(rng.random()), 'segmentation': _rle(moved)})
    if i % 4 == 0 and i:                                         # no GT, a false positive
      mask = np.zeros((h, w), np.uint8)
      mask[5:15, 5:20] = 1
      dets.append({'image_id': i + 1, 'category_id': 1, 'bbox': [5.0, 5.0, 15.0, 10.0],
                   'score': 0.95, 'segmentation': _rle(mask)})
  categories = [{'id': 1, 'name': 'a'}, {'id': 2, 'name': 'b'}]
  return {'images': images, 'annotations': anns, 'categories': categories}, dets


def _pycocotools(gt_dict, dets, iou_type, cat_ids=None):
  """COCOeval.stats run directly, on COCO's results format for `iou_type`."""
  drop = 'segmentation' if iou_type == 'bbox' else 'bbox'
  with contextlib.redirect_stdout(io.StringIO()):
    gt = COCO()
    gt.dataset = copy.deepcopy(gt_dict)
    gt.createIndex()
    dt = gt.loadRes([{k: v for k, v in d.items() if k != drop} for d in copy.deepcopy(dets)])
    e = COCOeval(gt, dt, iou_type)
    if cat_ids is not None:
      e.params.catIds = cat_ids
    e.evaluate()
    e.accumulate()
    e.summarize()
  return e.stats


@pytest.mark.parametrize('iou_type', ['bbox', 'segm'])
def test_coco_metrics_equal_pycocotools(iou_type):
  gt, dets = _coco_case()
  images_with_gt = {a['image_id'] for a in gt['annotations']}
  images_with_dets = {d['image_id'] for d in dets}
  assert len(gt['images']) > len(images_with_gt) and len(gt['images']) > len(images_with_dets)
  assert images_with_dets - images_with_gt and any(a['iscrowd'] for a in gt['annotations'])
  ours = evaluate.coco_metrics(gt, dets, iou_type)
  stats = _pycocotools(gt, dets, iou_type)
  assert 0 < ours['AP'] < 100
  for i, key in enumerate(('AP', 'AP50', 'AP75', 'APs', 'APm', 'APl')):
    expected = stats[i] * 100 if stats[i] >= 0 else -1.0
    assert ours[key] == pytest.approx(expected, abs=1e-9), key
  for cat_id in (1, 2):
    one = _pycocotools(gt, dets, iou_type, [cat_id])
    assert ours['per_category'][cat_id]['AP'] == pytest.approx(one[0] * 100, abs=1e-9)
    assert ours['per_category'][cat_id]['AP50'] == pytest.approx(one[1] * 100, abs=1e-9)


def test_coco_metrics_without_detections_or_ground_truth():
  gt, dets = _coco_case()
  none = evaluate.coco_metrics(gt, [], 'segm')
  assert none['AP'] == 0.0 and none['per_category'][1]['AP'] == 0.0
  no_gt = dict(gt, annotations=[])
  assert evaluate.coco_metrics(no_gt, dets, 'bbox')['AP'] == -1.0
  perfect = [{'image_id': a['image_id'], 'category_id': a['category_id'], 'bbox': a['bbox'],
              'score': 1.0} for a in gt['annotations']]
  assert evaluate.coco_metrics(gt, perfect, 'bbox')['AP'] == pytest.approx(100.0)


# ----------------------------------------------------------------------------- pixel IoU


def test_confusion_matrix_iou_over_all_pixels():
  confusion = np.zeros((2, 2), np.int64)
  gt1 = np.array([[1, 1, 0, 0], [0, 0, 0, 0]], bool)
  pr1 = np.array([[1, 0, 1, 0], [0, 0, 0, 0]], bool)
  gt2 = np.zeros((3, 3), bool)                                   # a frame with no movers
  pr2 = np.zeros((3, 3), bool)
  pr2[0, 0] = True
  evaluate.confusion_update(confusion, gt1, pr1)
  evaluate.confusion_update(confusion, gt2, pr2)
  # rows: GT background/moving, columns: predicted background/moving.
  assert confusion.tolist() == [[5 + 8, 1 + 1], [1, 1]]
  iou = evaluate.confusion_iou(confusion)
  assert iou['moving_iou'] == pytest.approx(100 * 1 / (1 + 2 + 1))
  assert iou['background_iou'] == pytest.approx(100 * 13 / (13 + 2 + 1))
  assert iou['miou'] == pytest.approx((iou['moving_iou'] + iou['background_iou']) / 2)
  with pytest.raises(ValueError, match='differ'):
    evaluate.confusion_update(confusion, gt1, pr2)


def test_crowd_regions_are_left_out_of_the_pixel_ground_truth():
  masks = np.zeros((4, 4, 6), np.uint8)
  masks[0, :2, :2] = 1                                           # moving object
  masks[1, 2:, :2] = 1                                           # static object: background
  masks[2, :, 1:4] = 1                                           # moving crowd (e.g. DAVIS void)
  masks[3, 3, 5] = 1                                             # static crowd
  anns = [{'id': 1, 'moving': 1}, {'id': 2, 'moving': 0}, {'id': 3, 'moving': 1, 'iscrowd': 1},
          {'id': 4, 'moving': 0, 'iscrowd': 1}]
  moving, counted = evaluate.moving_ground_truth(anns, masks)
  np.testing.assert_array_equal(moving, masks[0] > 0)
  np.testing.assert_array_equal(counted, ~((masks[2] | masks[3]) > 0) | (masks[0] > 0))
  none_moving, all_counted = evaluate.moving_ground_truth([], np.zeros((0, 4, 6), np.uint8))
  assert not none_moving.any() and all_counted.all() and all_counted.shape == (4, 6)


# ----------------------------------------------------------------------------- end to end


def test_evaluate_command_writes_every_metric(evaluated):
  _, root, results, rc = evaluated
  assert rc == 0
  assert results['data'] == {'root': root, 'split': 'val', 'num_images': NUM_VAL}
  for head in ('motion', 'semantic'):
    for kind in ('mask', 'box'):
      assert set(results[head][kind]) == {'AP', 'AP50', 'AP75', 'APs', 'APm', 'APl'}
      assert all(-1.0 <= v <= 100.0 for v in results[head][kind].values())
  split = fmt.read_split(root, 'val')
  anns = [a for im in split.images for a in split.anns_by_image[im['id']]]
  assert results['motion']['num_gt'] == sum(a['moving'] for a in anns)
  assert results['semantic']['num_gt'] == len(anns)
  assert set(results['semantic']['per_class']) == {'car', 'van', 'truck', 'pedestrian', 'cyclist'}
  pixel = results['pixel']
  assert np.sum(pixel['confusion']) == NUM_VAL * ROOT_HW[0] * ROOT_HW[1]
  assert 0 <= pixel['moving_iou'] <= 100 and 0 <= pixel['miou'] <= 100
  gt_moving_pixels = sum(
      int(fmt.annotation_masks([a for a in split.anns_by_image[im['id']] if a['moving']],
                                      *ROOT_HW).any(0).sum()) for im in split.images)
  assert sum(pixel['confusion'][1]) == gt_moving_pixels > 0
  for name, counts in results['moving_static'].items():
    cat = next(c['id'] for c in split.categories if c['name'] == name)
    assert counts['moving'] == sum(a['moving'] for a in anns if a['category_id'] == cat)
    assert counts['static'] == sum(1 - a['moving'] for a in anns if a['category_id'] == cat)
    assert 0 <= counts['static_fired'] <= counts['static']
    assert counts['moving_found'] <= counts['moving_found_any'] <= counts['moving']
  recall = results['recall_at_50']
  assert recall['all']['moving'] == results['motion']['num_gt']
  assert set(recall['per_class']) == {name for name, c in results['moving_static'].items()
                                      if c['moving']}
  assert results['latency']['ms_per_frame'] > 0
  flat = evaluate.flatten_metrics(results)
  assert 'motion/mask_AP50' in flat and 'semantic/car/box_AP' in flat and 'pixel/miou' in flat
  assert all(isinstance(v, float) for v in flat.values())


def test_evaluate_command_max_images_and_errors(evaluated, tmp_path, capsys):
  workdir, _, _, _ = evaluated
  out = tmp_path / 'two.json'
  assert evaluate.main(['--workdir', workdir, '--out', str(out), '--max-images', '2',
                        '--no-progress']) == 0
  assert json.loads(out.read_text())['data']['num_images'] == 2
  capsys.readouterr()
  assert evaluate.main(['--workdir', str(tmp_path / 'nothing')]) == 2
  err = capsys.readouterr().err
  assert 'config.json' in err and 'Traceback' not in err
  assert evaluate.main(['--workdir', workdir, '--data', str(tmp_path / 'missing')]) == 2
  assert 'not a directory' in capsys.readouterr().err


def test_evaluate_reads_a_tfds_dataset_like_its_root(evaluated, tmp_path):
  workdir, root, results, _ = evaluated
  data_dir = tfds_builder.build_tfds(root, tmp_path / 'tfds').data_dir
  out = tmp_path / 'tfds.json'
  assert evaluate.main(['--workdir', workdir, '--data', data_dir, '--out', str(out),
                        '--no-progress']) == 0
  from_tfds = json.loads(out.read_text())
  assert from_tfds['data'] == dict(results['data'], root=data_dir)
  for key in ('motion', 'semantic', 'pixel', 'moving_static', 'recall_at_50'):
    assert from_tfds[key] == results[key], key
