"""KITTI InstanceMotSeg converter on a tiny release in the distributed layout (40x124 "2x")."""

import json
import os

import cv2
import numpy as np
import pytest

from imseg_jax.data import files
from imseg_jax.data import format as fmt
from imseg_jax.data import kitti_moseg
from imseg_jax.data import tfds_datasets
from imseg_jax.data import validate
from imseg_jax.errors import DataError

H, W = 40, 124                       # release ("2x") frame size; output is 20x62
CAR = (1, 1, 10, 20, 30, 60, 1)      # instance_id moving y0 x0 y1 x1 class (release pixels)
PEDESTRIAN = (2, 1, 4, 64, 36, 76, 4)
VAN = (3, 0, 8, 84, 28, 112, 2)
TRAM = (4, 0, 30, 0, 40, 16, 7)
MISC = (5, 0, 0, 100, 6, 124, 8)     # class 8 has no class-map channel -> crowd box region
NEAR_CAR = (6, 0, 20, 10, 40, 50, 1)  # two static cars, no instance masks, boxes overlapping
FAR_CAR = (7, 0, 10, 40, 30, 80, 1)


def _frame_rgb(drive_number: int, frame: int, hw=(H, W)) -> np.ndarray:
  """A flat colour that identifies the frame, so pairs can be checked."""
  return np.full(hw + (3,), (10 * frame + 5, 7 * drive_number, 200), np.uint8)


def _rect(y0, x0, y1, x1) -> np.ndarray:
  mask = np.zeros((H, W), np.uint8)
  mask[y0:y1, x0:x1] = 1
  return mask


def _write_frame(folder, frame, drive_number, lines, instances, class_objects, rgb=True):
  """One frame of a drive folder: text lines, the moving npz (instances in the given order),
  the class-map npz, the binary moving union and the 2x JPEG."""
  name = f'{frame:010d}'
  with open(os.path.join(folder, 'Text_data_Output', f'{name}.txt'), 'w') as f:
    f.write(''.join(' '.join(map(str, line)) + '\n' for line in lines))
  stack = np.stack(instances, -1) if instances else np.zeros((H, W, 0), np.uint8)
  np.savez_compressed(os.path.join(folder, 'np_array_moving_Output', f'{name}.npz'), stack)
  classes = np.zeros((H, W, 7), np.uint8)
  for obj in class_objects:
    y0, x0, y1, x1, cid = obj[2:]
    classes[y0:y1, x0:x1, cid - 1] = 1
  np.savez_compressed(os.path.join(folder, 'np_array_All_classes_Output', f'{name}.npz'), classes)
  binary = (stack.any(-1) * 255).astype(np.uint8)
  cv2.imwrite(os.path.join(folder, 'binary_img_Output', f'{name}.png'), binary)
  if rgb:
    files.write_image(os.path.join(folder, 'rgb_img_Output', f'{name}.jpg'),
                    _frame_rgb(drive_number, frame))


def _drive_folder(src, name):
  folder = os.path.join(src, name)
  for sub in kitti_moseg.SUBDIRS.values():
    os.makedirs(os.path.join(folder, sub))
  return folder


def make_release(src):
  """Three drives: 0001 (release frames only), 0070 (`_syn_`, with KITTI raw frames) and 0002
  (nested one folder deeper) holding the malformed frames."""
  d1 = _drive_folder(src, '2011_09_26_drive_0001_sync_output_Data')
  car, ped = _rect(10, 20, 30, 60), _rect(4, 64, 36, 76)
  car[10:12, 20:24] = 0                                      # not a plain rectangle
  for frame in range(3):                                     # text order ped, car; npz car, ped
    _write_frame(d1, frame, 1, [PEDESTRIAN, CAR, VAN, TRAM, MISC], [car, ped],
                 [CAR, PEDESTRIAN, VAN, TRAM])
  _write_frame(d1, 3, 1, [VAN], [], [VAN])                   # only a static object: a negative
  _write_frame(d1, 4, 1, [], [], [])                         # no object at all: a negative
  _write_frame(d1, 5, 1, [NEAR_CAR, FAR_CAR], [], [NEAR_CAR, FAR_CAR])   # same class, overlapping

  d70 = _drive_folder(src, '2011_09_26_drive_0070_syn_output_Data')
  raw = os.path.join(src, 'raw', '2011_09_26', '2011_09_26_drive_0070_sync', 'image_02', 'data')
  for frame in range(4, 8):
    files.write_image(os.path.join(raw, f'{frame:010d}.png'),
                      _frame_rgb(70, frame, (H // 2, W // 2)))
  for frame in range(5, 8):
    _write_frame(d70, frame, 70, [CAR], [_rect(10, 20, 30, 60)], [CAR])

  d2 = _drive_folder(os.path.join(src, 'nested'), '2011_09_26_drive_0002_sync_output_Data')
  _write_frame(d2, 0, 2, [CAR], [_rect(10, 20, 30, 60)], [CAR])
  _write_frame(d2, 1, 2, [CAR[:6]], [_rect(10, 20, 30, 60)], [CAR])        # 6 fields
  _write_frame(d2, 2, 2, [CAR], [_rect(10, 20, 30, 60), _rect(0, 90, 10, 120)], [CAR])
  _write_frame(d2, 3, 2, [CAR], [_rect(10, 20, 30, 60)], [CAR], rgb=False)  # no image
  for frame in (4, 5):                                       # 4: a 0-byte frame, 5's pair
    _write_frame(d2, frame, 2, [CAR], [_rect(10, 20, 30, 60)], [CAR])
  files.write_bytes(os.path.join(d2, 'rgb_img_Output', f'{4:010d}.jpg'), b'')
  return os.path.join(src, 'raw')


@pytest.fixture(scope='module')
def converted(tmp_path_factory):
  src = tmp_path_factory.mktemp('release')
  dst = str(tmp_path_factory.mktemp('canonical'))
  raw = make_release(str(src))
  assert kitti_moseg.main([str(src), dst, '--kitti-raw', raw, '--test-fraction', '0.3',
                           '--max-skipped', '0.5']) == 0
  with open(os.path.join(dst, 'conversion_report.json')) as f:
    report = json.load(f)
  splits = {s: fmt.read_split(dst, s) for s in ('train', 'val')}
  images = {(im['sequence'], im['frame_index']): (s, im) for s in splits
            for im in splits[s].images}
  return dst, report, splits, images


def _anns(splits, images, drive, frame):
  split, image = images[(drive, frame)]
  return image, {a['instance_id']: a for a in splits[split].anns_by_image[image['id']]}


def test_validates_and_splits_by_drive(converted):
  dst, _, splits, images = converted
  report = validate.validate_root(dst)
  assert report.errors == []
  with open(os.path.join(dst, 'splits.json')) as f:
    split_list = json.load(f)
  assert not set(split_list['train']) & set(split_list['val'])
  assert set(split_list['train']) | set(split_list['val']) == {
      '2011_09_26_drive_0001', '2011_09_26_drive_0002', '2011_09_26_drive_0070'}
  assert split_list['val'] and split_list['train']
  for split, data in splits.items():
    assert {im['sequence'] for im in data.images} <= set(split_list[split])
  assert len(images) == 6 + 3 + 1


def test_boxes_masks_classes_and_moving_flags(converted):
  _, _, splits, images = converted
  image, anns = _anns(splits, images, '2011_09_26_drive_0001', 1)
  assert (image['height'], image['width']) == (20, 62)
  names = {c['id']: c['name'] for c in splits['train'].categories + splits['val'].categories}
  assert [names[anns[i]['category_id']] for i in range(1, 6)] == [
      'car', 'pedestrian', 'van', 'tram', 'misc']
  assert [anns[i]['moving'] for i in range(1, 6)] == [1, 1, 0, 0, 0]
  np.testing.assert_allclose(anns[1]['bbox'], [10, 5, 20, 10])   # y-before-x, halved
  np.testing.assert_allclose(anns[2]['bbox'], [32, 2, 6, 16])
  masks = {i: fmt.decode_segmentation(a['segmentation'], 20, 62) for i, a in anns.items()}
  expected_car = np.zeros((20, 62), np.uint8)
  expected_car[5:15, 10:30] = 1
  expected_car[5, 10:12] = 0                                     # the notch, halved
  np.testing.assert_array_equal(masks[1], expected_car)
  assert masks[2].sum() == 16 * 6 and masks[2][2:18, 32:38].all()   # matched despite order
  assert masks[3].sum() == 10 * 14 and masks[3][4:14, 42:56].all()  # from the class map
  assert [anns[i]['mask_source'] for i in range(1, 6)] == [
      'instance', 'instance', 'class_map', 'class_map', 'box']
  assert [anns[i]['iscrowd'] for i in range(1, 6)] == [0, 0, 0, 0, 1]
  assert masks[5][0:3, 50:62].all()


def test_negatives_and_pairs(converted):
  dst, _, splits, images = converted
  for frame, count in ((3, 1), (4, 0)):
    _, anns = _anns(splits, images, '2011_09_26_drive_0001', frame)
    assert len(anns) == count and not any(a['moving'] for a in anns.values())
  first, _ = _anns(splits, images, '2011_09_26_drive_0001', 0)
  assert first['pair_frame_index'] == 1 and first['pair_source'] == 'release'
  second, _ = _anns(splits, images, '2011_09_26_drive_0001', 2)
  assert second['pair_frame_index'] == 1
  frame = fmt.read_frame(dst, second)
  assert abs(int(frame['pair'][0, 0, 0]) - (10 * 1 + 5)) <= 3    # JPEG-rounded frame colour
  raw_first, _ = _anns(splits, images, '2011_09_26_drive_0070', 5)
  assert raw_first['pair_frame_index'] == 4 and raw_first['pair_source'] == 'kitti_raw'
  assert raw_first['image_source'] == 'kitti_raw'
  frame = fmt.read_frame(dst, raw_first)
  np.testing.assert_array_equal(frame['image'], _frame_rgb(70, 5, (20, 62)))
  np.testing.assert_array_equal(frame['pair'], _frame_rgb(70, 4, (20, 62)))


def test_malformed_frames_are_reported(converted):
  _, report, _, images = converted
  skipped = {s['frame']: s['reason'] for s in report['skipped_frames']
             if s['drive'] == '2011_09_26_drive_0002'}
  assert set(skipped) == {1, 2, 3, 4, 5}
  assert skipped[4].endswith('0000000004.jpg: empty image file (0 bytes)')
  assert skipped[5] == 'its pair frame 4 could not be converted'
  assert '6 fields, expected 7' in skipped[1] and '0000000001.txt:1' in skipped[1]
  assert 'instance mask 1' in skipped[2] and 'matches no text line' in skipped[2]
  assert 'no image of frame 3' in skipped[3]
  assert not any(('2011_09_26_drive_0002', f) in images for f in (1, 2, 3, 4, 5))
  assert len(report['warnings']) == 2                # raw dirs of drives 0001 and 0002
  assert all('missing, drive' in w for w in report['warnings'])
  assert report['class_map_check']['car'][0] > 0.9


def test_overlapping_same_class_boxes_are_noted_with_the_rule(converted):
  _, report, splits, images = converted
  notes = [n['note'] for n in report['notes'] if n['frame'] == 5
           and n['drive'] == '2011_09_26_drive_0001']
  assert len(notes) == 1 and '0000000005.txt:1 and :2: two car boxes' in notes[0]
  assert 'go to line 1 (lower bottom edge' in notes[0]
  _, anns = _anns(splits, images, '2011_09_26_drive_0001', 5)
  near = fmt.decode_segmentation(anns[6]['segmentation'], 20, 62)
  far = fmt.decode_segmentation(anns[7]['segmentation'], 20, 62)
  assert near[10:15, 20:25].all() and not far[10:15, 20:25].any()   # the shared pixels
  assert not (near & far).any()


def test_too_many_skipped_frames_fail_after_writing_the_report(tmp_path, capsys):
  make_release(str(tmp_path / 'src'))
  assert kitti_moseg.main([str(tmp_path / 'src'), str(tmp_path / 'dst')]) == 2
  err = capsys.readouterr().err
  report = tmp_path / 'dst' / 'conversion_report.json'
  assert f'error: {report}: ' in err and 'frames skipped' in err and 'Traceback' not in err
  assert json.loads(report.read_text())['skipped_frames']


def test_split_drives_is_deterministic_and_near_the_fraction():
  frames = {f'drive_{i:04d}': 300 + 37 * i for i in range(38)}
  split = kitti_moseg.split_drives(frames, 0.2, seed=0)
  assert split == kitti_moseg.split_drives(frames, 0.2, seed=0)
  assert split != kitti_moseg.split_drives(frames, 0.2, seed=1)
  assert not set(split['train']) & set(split['val'])
  assert set(split['train']) | set(split['val']) == set(frames)
  share = sum(frames[d] for d in split['val']) / sum(frames.values())
  assert abs(share - 0.2) < 0.02
  assert kitti_moseg.split_drives({'a': 5}, 0.5, seed=0) == {'train': ['a'], 'val': []}


@pytest.mark.parametrize('line, message', [
    ('1 1 10 20 30', '5 fields'),
    ('1 2 10 20 30 60 1', 'moving flag'),
    ('1 1 10 20 30 60 9', 'unknown class'),
    ('1 1 20 10 60 30 1', 'outside'),                 # x before y: y1 = 60 > 40
    ('1 1 10 20 10 60 1', 'empty box'),
    ('1 1 10 a 30 60 1', 'non-numeric'),
])
def test_parse_text_rejects_bad_lines(tmp_path, line, message):
  path = tmp_path / 'x.txt'
  path.write_text(f'2 0 0 0 5 5 2\n{line}\n')
  with pytest.raises(DataError, match=message) as info:
    kitti_moseg.parse_text(path, H, W)
  assert 'x.txt:2' in str(info.value)


def test_command_reports_a_bad_source_without_a_traceback(tmp_path, capsys):
  assert kitti_moseg.main([str(tmp_path / 'missing'), str(tmp_path / 'dst')]) == 2
  err = capsys.readouterr().err
  assert 'missing: not a directory' in err and 'Traceback' not in err


def test_wrong_class_channel_order_is_detected(tmp_path):
  src = tmp_path / 'src'
  folder = _drive_folder(src, '2011_09_26_drive_0001_sync_output_Data')
  for frame in range(2):
    _write_frame(folder, frame, 1, [CAR], [_rect(10, 20, 30, 60)], [CAR])
  report = kitti_moseg.convert(src, tmp_path / 'dst', test_fraction=0.0,
                               class_channels=(2, 1, 3, 4, 5, 6, 7), progress=False)
  assert any('car instance-mask pixels fall mostly in class-map channel 0' in w
             for w in report['warnings'])


def test_tfds_builder_without_tensorflow(converted, tmp_path):
  import importlib.util
  assert importlib.util.find_spec('tensorflow') is None
  dst, _, splits, _ = converted
  builder = tfds_datasets.build_kitti_instancemotseg(tmp_path / 'tfds', work_dir=dst)
  source = builder.as_data_source('train')
  assert len(source) == len(splits['train'].images)
  record = source[0]
  assert record['image_id'] == splits['train'].images[0]['id']
  again = tfds_datasets.build_kitti_instancemotseg(tmp_path / 'tfds', work_dir=dst)
  assert len(again.as_data_source('val')) == len(splits['val'].images)
