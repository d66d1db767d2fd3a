"""Tests of the canonical format: images, RLE/polygon masks, split JSON and frame reading."""

import json

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_util

from imseg_jax.data import files
from imseg_jax.data import flow
from imseg_jax.data import format as fmt
from imseg_jax.errors import DataError

CATEGORIES = [{'id': 1, 'name': 'car'}, {'id': 2, 'name': 'pedestrian'}]


def _rgb(h=12, w=16, seed=0):
  return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_png_round_trip_is_exact_and_deterministic(tmp_path):
  rgb = _rgb()
  files.write_image(tmp_path / 'a' / 'x.png', rgb)
  files.write_image(tmp_path / 'y.png', rgb)
  np.testing.assert_array_equal(files.read_image(tmp_path / 'a' / 'x.png'), rgb)
  assert (tmp_path / 'a' / 'x.png').read_bytes() == (tmp_path / 'y.png').read_bytes()
  # On disk the channels are BGR, as every other tool expects.
  np.testing.assert_array_equal(cv2.imread(str(tmp_path / 'y.png'))[..., ::-1], rgb)


def test_jpeg_round_trip_is_close(tmp_path):
  rgb = np.full((16, 16, 3), (200, 40, 90), np.uint8)
  files.write_image(tmp_path / 'x.jpg', rgb)
  assert np.abs(files.read_image(tmp_path / 'x.jpg').astype(int) - rgb).max() <= 4


def test_rgba_drops_alpha(tmp_path):
  rgb = _rgb()
  bgra = np.concatenate([rgb[..., ::-1], np.full(rgb.shape[:2] + (1,), 7, np.uint8)], -1)
  cv2.imwrite(str(tmp_path / 'a.png'), bgra)
  np.testing.assert_array_equal(files.read_image(tmp_path / 'a.png'), rgb)


@pytest.mark.parametrize('kind, reason', [
    ('missing', 'cannot read'), ('garbage', 'corrupt'), ('truncated', 'corrupt'),
    ('grey', '3 channels'), ('16bit', '8-bit')])
def test_read_image_errors_name_the_file(tmp_path, kind, reason):
  path = tmp_path / 'bad.png'
  if kind == 'garbage':
    path.write_bytes(b'not a png at all')
  elif kind == 'truncated':
    files.write_image(path, _rgb())
    path.write_bytes(path.read_bytes()[:60])
  elif kind == 'grey':
    cv2.imwrite(str(path), _rgb()[..., 0])
  elif kind == '16bit':
    cv2.imwrite(str(path), _rgb().astype(np.uint16) * 256)
  with pytest.raises(DataError, match=reason) as e:
    files.read_image(path)
  assert str(path) in str(e.value)


def test_write_image_rejects_bad_input(tmp_path):
  with pytest.raises(ValueError, match='uint8'):
    files.write_image(tmp_path / 'x.png', np.zeros((4, 4), np.uint8))
  with pytest.raises(ValueError, match='extension'):
    files.write_image(tmp_path / 'x.bmp', _rgb())


@pytest.mark.filterwarnings('ignore::DeprecationWarning')  # pycocotools vs NumPy 2
def test_rle_round_trip_matches_pycocotools():
  rng = np.random.default_rng(0)
  for i in range(20):
    h, w = rng.integers(1, 40, 2)
    mask = (rng.random((h, w)) < rng.random()).astype(np.uint8)
    rle = fmt.mask_to_rle(mask)
    assert isinstance(rle['counts'], str) and rle['size'] == [h, w]
    decoded = fmt.decode_segmentation(rle, h, w)
    assert decoded.dtype == np.uint8 and decoded.flags.c_contiguous
    np.testing.assert_array_equal(decoded, mask, err_msg=f'mask {i}')
    coco = mask_util.decode({'size': [h, w], 'counts': rle['counts'].encode()})
    np.testing.assert_array_equal(decoded, coco)


def test_uncompressed_rle_and_polygons():
  # Column-major runs: 3 background pixels, 2 foreground, the rest background.
  mask = fmt.decode_segmentation({'size': [2, 3], 'counts': [3, 2, 1]}, 2, 3)
  np.testing.assert_array_equal(mask, [[0, 0, 1], [0, 1, 0]])
  square = fmt.decode_segmentation([[2, 2, 8, 2, 8, 6, 2, 6]], 10, 10)
  assert square.shape == (10, 10) and square[3:6, 3:8].all() and not square[8:].any()


@pytest.mark.parametrize('segmentation, reason', [
    ({'size': [5, 6], 'counts': '02'}, 'does not match the image size'),
    ({'size': [4, 6], 'counts': [3, 2, 1]}, 'cover 6 pixels'),
    ({'size': [4, 6], 'counts': [30, -6]}, 'negative'),
    ({'size': [4, 6], 'counts': 'P'}, 'truncated'),
    ({'size': [4, 6], 'counts': '0 2'}, 'alphabet'),
    ({'size': [4, 6], 'counts': 5}, 'str or a list'),
    ({'size': [4, 6]}, 'str or a list'),
    ([[1, 2, 3, 4]], 'at least 3'),
    ([], 'empty'),
    ([[0, 0, 1, 0, float('nan'), 1]], 'finite'),
    ('counts', 'RLE dict or polygons'),
])
def test_malformed_segmentations_raise(segmentation, reason):
  with pytest.raises(DataError, match=reason):
    fmt.decode_segmentation(segmentation, 4, 6)
  with pytest.raises(DataError, match=reason):
    fmt.check_segmentation(segmentation, 4, 6)


def test_annotation_masks():
  mask = np.zeros((6, 8), np.uint8)
  mask[1:3, 2:5] = 1
  anns = [{'id': 1, 'segmentation': fmt.mask_to_rle(mask)},
          {'id': 2, 'segmentation': [[0, 0, 4, 0, 4, 4, 0, 4]]}]
  masks = fmt.annotation_masks(anns, 6, 8)
  assert masks.shape == (2, 6, 8) and masks.dtype == np.uint8
  np.testing.assert_array_equal(masks[0], mask)
  assert fmt.annotation_masks([], 6, 8).shape == (0, 6, 8)
  with pytest.raises(DataError, match='annotation 9'):
    fmt.annotation_masks([{'id': 9, 'segmentation': {'size': [1, 1], 'counts': [1]}}], 6, 8)
  # The mask rules of the validator hold for every reader too.
  for ann, reason in (({'iscrowd': 0, 'bbox': [0, 0, 2, 2]}, 'annotation 3: empty mask'),
                      ({'area': 60, 'bbox': [2, 1, 3, 2]}, 'area 60 is inconsistent'),
                      ({'bbox': [5, 3, 3, 3]}, 'holds only 0 of')):
    segmentation = fmt.mask_to_rle(np.zeros_like(mask) if 'iscrowd' in ann else mask)
    with pytest.raises(DataError, match=reason):
      fmt.annotation_masks([dict(ann, id=3, segmentation=segmentation)], 6, 8)


def test_is_moving():
  assert fmt.is_moving({'moving': 1}) and not fmt.is_moving({'moving': 0})
  for bad in ({}, {'moving': 2}, {'moving': '1'}, {'moving': 1.0}):
    with pytest.raises(DataError, match='moving'):
      fmt.is_moving({'id': 3, **bad})


def _image(i, w=16, h=12, **extra):
  return {'id': i, 'file_name': f's/{i}.png', 'pair_file_name': f's/{i}.png', 'width': w,
          'height': h, 'sequence': 's', 'frame_index': i, **extra}


def _ann(i, image_id, moving=1):
  mask = np.zeros((12, 16), np.uint8)
  mask[2:6, 3:9] = 1
  return {'id': i, 'image_id': image_id, 'category_id': 1, 'bbox': [3, 2, 6, 4], 'area': 24,
          'iscrowd': 0, 'segmentation': fmt.mask_to_rle(mask), 'moving': moving}


def test_split_round_trip_and_determinism(tmp_path):
  images = [_image(1), _image(np.int64(2))]
  anns = [_ann(10, 1), _ann(11, 1, moving=0)]
  path = fmt.write_split(tmp_path, 'train', images, anns, CATEGORIES)
  assert path == str(tmp_path / 'annotations' / 'train.json')
  first = (tmp_path / 'annotations' / 'train.json').read_bytes()
  fmt.write_split(tmp_path, 'train', images, anns, CATEGORIES)
  assert (tmp_path / 'annotations' / 'train.json').read_bytes() == first
  assert b', ' not in first and b'": ' not in first  # compact separators
  fmt.write_split(tmp_path, 'val', [], [], CATEGORIES)
  assert fmt.list_splits(tmp_path) == ['train', 'val']

  split = fmt.read_split(tmp_path, 'train')
  assert split.split == 'train' and split.categories == CATEGORIES
  assert [im['id'] for im in split.images] == [1, 2]
  assert [a['id'] for a in split.anns_by_image[1]] == [10, 11]
  assert split.anns_by_image[2] == []
  assert split.anns_by_image[1][0]['segmentation'] == anns[0]['segmentation']


def test_write_split_requires_extension_keys(tmp_path):
  image = _image(1)
  del image['pair_file_name']
  with pytest.raises(DataError, match='pair_file_name'):
    fmt.write_split(tmp_path, 'train', [image], [], CATEGORIES)
  ann = _ann(1, 1)
  del ann['moving']
  with pytest.raises(DataError, match='moving'):
    fmt.write_split(tmp_path, 'train', [_image(1)], [ann], CATEGORIES)


@pytest.mark.parametrize('content, reason', [
    (None, 'cannot read'),
    ('{"images": [', 'not valid JSON'),
    ('[]', 'JSON object'),
    (json.dumps({'images': [{'id': 1}], 'annotations': [], 'categories': []}), 'file_name'),
    (json.dumps({'images': [_image(1), _image(1)], 'annotations': [], 'categories': []}),
     'duplicate image id 1'),
    (json.dumps({'images': [_image(1)], 'annotations': [_ann(1, 5)], 'categories': []}),
     'unknown image 5'),
    (json.dumps({'images': [_image(1)], 'annotations': [_ann(1, 1)], 'categories': []}),
     'annotation 1 has unknown category_id 1'),
    (json.dumps({'images': [], 'categories': []}), '"annotations" must be a list'),
])
def test_load_split_errors_name_the_json(tmp_path, content, reason):
  path = tmp_path / 'annotations' / 'train.json'
  if content is not None:
    path.parent.mkdir()
    path.write_text(content)
  with pytest.raises(DataError, match=reason) as e:
    fmt.read_split(tmp_path, 'train')
  assert str(path) in str(e.value)


def test_read_frame(tmp_path):
  frame, pair = _rgb(seed=1), _rgb(seed=2)
  files.write_image(tmp_path / 'images' / 's' / '1.png', frame)
  files.write_image(tmp_path / 'pairs' / 's' / '1.png', pair)
  flow.write_flo(tmp_path / 'flow' / 's' / '1.flo', np.ones((12, 16, 2), np.float32))
  image = _image(1, flow_file_name='s/1.flo')
  out = fmt.read_frame(tmp_path, image, need_flow=True)
  np.testing.assert_array_equal(out['image'], frame)
  np.testing.assert_array_equal(out['pair'], pair)
  assert out['flow'].shape == (12, 16, 2) and out['flow'].dtype == np.float32
  assert set(fmt.read_frame(tmp_path, image, need_flow=False)) == {'image', 'pair'}

  with pytest.raises(DataError, match='image 1 .*no flow_file_name'):
    fmt.read_frame(tmp_path, _image(1), need_flow=True)
  with pytest.raises(DataError, match='2.flo'):
    fmt.read_frame(tmp_path, _image(1, flow_file_name='s/2.flo'), need_flow=True)
  with pytest.raises(DataError, match='JSON width x height'):
    fmt.read_frame(tmp_path, _image(1, w=17))

  files.write_image(tmp_path / 'pairs' / 's' / '1.png', _rgb(h=10))
  with pytest.raises(DataError, match='differ in size') as e:
    fmt.read_frame(tmp_path, image)
  assert 'images/s/1.png' in str(e.value) and 'pairs/s/1.png' in str(e.value)
  # Without need_pair the (now bad) pair is never read.
  assert set(fmt.read_frame(tmp_path, image, need_flow=True, need_pair=False)) == {'image', 'flow'}
