"""Tests of the dataset validator on a small good root and on roots broken one way each."""

import numpy as np
import pytest

from imseg_jax.data import files
from imseg_jax.data import flow
from imseg_jax.data import format as fmt
from imseg_jax.data import validate

H, W = 24, 32
CATEGORIES = [{'id': 1, 'name': 'car'}, {'id': 2, 'name': 'pedestrian'}]


def _make_root(root):
  """Three frames: one with a moving car, one with a static car (negative), one empty."""
  rng = np.random.default_rng(0)
  mask = np.zeros((H, W), np.uint8)
  mask[4:12, 5:15] = 1
  images, anns = [], []
  for i in range(3):
    name = f'seq/{i:03d}.png'
    files.write_image(root / 'images' / name, rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    files.write_image(root / 'pairs' / name, rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    flow.write_flo(root / 'flow' / f'seq/{i:03d}.flo', np.zeros((H, W, 2), np.float32))
    images.append({'id': i + 1, 'file_name': name, 'pair_file_name': name,
                   'flow_file_name': f'seq/{i:03d}.flo', 'width': W, 'height': H,
                   'sequence': 'seq', 'frame_index': i})
  for i, moving in enumerate((1, 0)):
    anns.append({'id': 10 + i, 'image_id': i + 1, 'category_id': 1, 'bbox': [5, 4, 10, 8],
                 'area': 80, 'iscrowd': 0, 'segmentation': fmt.mask_to_rle(mask),
                 'moving': moving})
  anns.append({'id': 12, 'image_id': 1, 'category_id': 2, 'bbox': [0, 0, 4, 4], 'area': 16,
               'iscrowd': 0, 'segmentation': [[0, 0, 4, 0, 4, 4, 0, 4]], 'moving': 0})
  fmt.write_split(root, 'train', images, anns, CATEGORIES)
  fmt.write_split(root, 'val', images[:1], anns[:1], CATEGORIES)


@pytest.fixture
def root(tmp_path):
  _make_root(tmp_path)
  return tmp_path


def test_good_root_passes_with_summary(root, capsys):
  report = validate.validate_root(root)
  assert report.errors == [] and report.warnings == []
  train = report.summary['train']
  assert train['frames'] == 3 and train['annotations'] == 3 and train['ignore_regions'] == 0
  assert train['negative_frames'] == 2 and train['frames_with_flow'] == 3
  assert train['classes'] == {'car': {'objects': 2, 'moving': 1, 'static': 1},
                              'pedestrian': {'objects': 1, 'moving': 0, 'static': 1}}
  assert report.summary['val']['frames'] == 1
  assert validate.main([str(root)]) == 0
  out = capsys.readouterr().out
  assert 'split train: 3 frames, 3 objects, 0 ignore regions' in out and '0 errors' in out
  assert list(validate.validate_root(root, splits=['val']).summary) == ['val']


def _edit_json(root, edit, split='train'):
  data = fmt.read_split_json(root, split)
  edit(data)
  fmt.write_split_json(root, split, data)


def _drop(kind, index, key):
  return lambda data: data[kind][index].pop(key)


def _truncate(path):
  return lambda root: (root / path).write_bytes((root / path).read_bytes()[:50])


def test_a_frame_in_two_splits_is_checked_once(root, capsys):
  # Every other kind of damage is in the corruption corpus (tests/test_corruption.py).
  (root / 'pairs/seq/000.png').unlink()
  report = validate.validate_root(root)
  assert sum('pairs/seq/000.png: missing pair file (image 1)' in e for e in report.errors) == 1
  assert validate.main([str(root)]) == 2
  assert '1 errors, 0 warnings' in capsys.readouterr().out


def test_crowd_regions_are_counted_apart_from_objects(root):
  _edit_json(root, lambda d: d['annotations'][0].__setitem__('iscrowd', 1))
  train = validate.validate_root(root).summary['train']
  assert train['ignore_regions'] == 1 and train['negative_frames'] == 3
  assert train['classes']['car'] == {'objects': 1, 'moving': 0, 'static': 1}


def test_no_check_images_only_checks_existence(root):
  _truncate('images/seq/001.png')(root)
  assert validate.validate_root(root, check_images=False).errors == []
  (root / 'pairs/seq/001.png').unlink()
  errors = validate.validate_root(root, check_images=False).errors
  assert len(errors) == 1 and 'missing pair file' in errors[0]
  assert validate.main([str(root), '--no-check-images']) == 2
  # With image checks, the frame's other files are still decoded.
  errors = validate.validate_root(root).errors
  assert len(errors) == 2 and 'images/seq/001.png: corrupt' in errors[1]


def test_partial_flow_and_empty_split_warn(root):
  _edit_json(root, _drop('images', 0, 'flow_file_name'))
  fmt.write_split(root, 'test', [], [], CATEGORIES)
  report = validate.validate_root(root)
  assert report.errors == []
  assert any('only 2 of 3 frames have flow' in w for w in report.warnings)
  assert any('test.json: the split has no frames' in w for w in report.warnings)
  assert validate.main([str(root)]) == 0


def test_root_without_splits_is_an_error(tmp_path):
  assert 'no split JSON files' in validate.validate_root(tmp_path).errors[0]
