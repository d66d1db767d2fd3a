"""DAVIS 2017 converter on a tiny DAVIS tree with palette PNG annotations, and its TFDS builder."""

import json
import os
import struct
import zlib

import cv2
import numpy as np
import pytest

from imseg_jax.data import davis
from imseg_jax.data import files
from imseg_jax.data import format as fmt
from imseg_jax.data import tfds_datasets
from imseg_jax.data import validate
from imseg_jax.errors import DataError

H, W = 24, 32


def _davis_palette() -> np.ndarray:
  """DAVIS's (PASCAL VOC's) palette: the bits of the index spread over R, G and B."""
  palette = np.zeros((256, 3), np.uint8)
  for i in range(256):
    c, r, g, b = i, 0, 0, 0
    for shift in range(7, -1, -1):
      r, g, b = r | (c & 1) << shift, g | (c >> 1 & 1) << shift, b | (c >> 2 & 1) << shift
      c >>= 3
    palette[i] = (r, g, b)
  return palette


def write_palette_png(path, ids: np.ndarray, palette: np.ndarray) -> None:
  """An 8-bit palette PNG (colour type 3), as DAVIS ships; OpenCV cannot write these."""
  def chunk(kind, data):
    return struct.pack('>I', len(data)) + kind + data + struct.pack(
        '>I', zlib.crc32(kind + data) & 0xffffffff)
  h, w = ids.shape
  rows = b''.join(b'\x00' + ids[y].astype(np.uint8).tobytes() for y in range(h))
  data = (b'\x89PNG\r\n\x1a\n' + chunk(b'IHDR', struct.pack('>IIBBBBB', w, h, 8, 3, 0, 0, 0)) +
          chunk(b'PLTE', palette.astype(np.uint8).tobytes()) +
          chunk(b'IDAT', zlib.compress(rows)) + chunk(b'IEND', b''))
  files.write_bytes(path, data)


def _ids(frame: int) -> np.ndarray:
  ids = np.zeros((H, W), np.uint8)
  if frame == 2:
    return ids                                    # every object out of view: a negative
  ids[2:10, 3 + frame:13 + frame] = 1
  ids[12:20, 20:30] = 2
  ids[14:22, 0:8] = davis.VOID                    # 64 px: a crowd region
  ids[0:2, 30:32] = davis.VOID                    # 4 px: a speck left as background
  return ids


def make_davis(root, sequences=None, lists=None):
  """DAVIS/{JPEGImages,Annotations}/480p/<seq>/ and ImageSets/2017 lists."""
  sequences = sequences or {'bear': 3, 'cows': 2, 'dog': 1}
  lists = lists or {'train': ['bear', 'dog'], 'val': ['cows', 'missing']}
  for seq, n in sequences.items():
    for frame in range(n):
      rgb = np.full((H, W, 3), (40 * frame, 100, len(seq)), np.uint8)
      files.write_image(os.path.join(root, 'JPEGImages', '480p', seq, f'{frame:05d}.jpg'), rgb)
      write_palette_png(os.path.join(root, 'Annotations', '480p', seq, f'{frame:05d}.png'),
                        _ids(frame), _davis_palette())
  for split, names in lists.items():
    files.write_bytes(os.path.join(root, 'ImageSets', '2017', f'{split}.txt'),
                      ''.join(f'{n}\n' for n in names).encode())


def _repeating_palette() -> np.ndarray:
  """A palette that repeats colours: every entry black but ids 1, 2 and void (as many DAVIS-like
  tools write), and id 1's colour listed again at index 7."""
  palette = np.zeros((256, 3), np.uint8)
  palette[[1, 2, davis.VOID]] = _davis_palette()[[1, 2, davis.VOID]]
  palette[7] = palette[1]
  return palette


def test_read_index_png_returns_the_palette_indices(tmp_path):
  ids = _ids(0)
  write_palette_png(tmp_path / 'a.png', ids, _davis_palette())
  assert cv2.imread(str(tmp_path / 'a.png'), cv2.IMREAD_UNCHANGED).ndim == 3  # OpenCV: colours
  np.testing.assert_array_equal(davis.read_index_png(tmp_path / 'a.png'), ids)
  cv2.imwrite(str(tmp_path / 'grey.png'), ids)
  np.testing.assert_array_equal(davis.read_index_png(tmp_path / 'grey.png'), ids)
  ids[0, 0] = 7                                    # same colour as id 1, still its own id
  write_palette_png(tmp_path / 'b.png', ids, _repeating_palette())
  np.testing.assert_array_equal(davis.read_index_png(tmp_path / 'b.png'), ids)
  header = b'\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR' + struct.pack('>IIBB', W, H, 8, 3)
  for data, reason in ((b'', 'not a PNG file'), (header + b'\0' * 40, 'palette PNG without')):
    files.write_bytes(tmp_path / 'bad.png', data)
    with pytest.raises(DataError, match=f'bad.png: {reason}'):
      davis.read_index_png(tmp_path / 'bad.png')


def test_repeated_colour_palette_converts_every_frame(tmp_path, capsys):
  make_davis(tmp_path / 'DAVIS', {'bear': 3}, {'train': ['bear'], 'val': []})
  for frame in range(3):
    write_palette_png(tmp_path / 'DAVIS' / 'Annotations' / '480p' / 'bear' / f'{frame:05d}.png',
                      _ids(frame), _repeating_palette())
  assert davis.main([str(tmp_path), str(tmp_path / 'out')]) == 0
  report = json.loads((tmp_path / 'out' / 'conversion_report.json').read_text())
  assert report['skipped_frames'] == [] and report['counts']['train']['frames'] == 3
  split = fmt.read_split(tmp_path / 'out', 'train')
  assert sorted(a['instance_id'] for a in split.anns_by_image[1]) == [1, 2, davis.VOID]


def test_skipped_frames_are_listed_and_too_many_fail(tmp_path, capsys):
  make_davis(tmp_path / 'DAVIS', {'bear': 3}, {'train': ['bear'], 'val': []})
  labels = tmp_path / 'DAVIS' / 'Annotations' / '480p' / 'bear'
  (labels / '00001.png').write_bytes(b'')
  files.write_bytes(tmp_path / 'DAVIS' / 'JPEGImages' / '480p' / 'bear' / '00002.jpg', b'')
  assert davis.main([str(tmp_path), str(tmp_path / 'out'), '--max-skipped', '0.5']) == 2
  out, err = capsys.readouterr()
  report = tmp_path / 'out' / 'conversion_report.json'
  assert f'error: {report}: 2 of 3 frames skipped (67% > 50%' in err and 'Traceback' not in err
  assert '2 skipped frames' in out
  skipped = json.loads(report.read_text())['skipped_frames']
  assert [(s['frame'], s['reason'].split(': ')[-1]) for s in skipped] == [
      ('00001', 'not a PNG file'), ('00002', 'empty image file (0 bytes)')]
  for png in labels.glob('*.png'):
    png.write_bytes(b'')
  assert davis.main([str(tmp_path), str(tmp_path / 'out2')]) == 2
  err = capsys.readouterr().err
  assert 'the conversion wrote no frame (3 skipped; first:' in err
  assert (tmp_path / 'out2' / 'conversion_report.json').is_file()


@pytest.fixture(scope='module')
def converted(tmp_path_factory):
  src = tmp_path_factory.mktemp('davis_src')
  make_davis(os.path.join(src, 'DAVIS'))
  dst = str(tmp_path_factory.mktemp('davis_canonical'))
  assert davis.main([str(src), dst]) == 0
  with open(os.path.join(dst, 'conversion_report.json')) as f:
    report = json.load(f)
  return dst, report, {s: fmt.read_split(dst, s) for s in davis.SPLITS}


def test_converted_root(converted):
  dst, report, splits = converted
  assert validate.validate_root(dst).errors == []
  train, val = splits['train'], splits['val']
  assert train.categories == [{'id': 1, 'name': 'object'}]
  assert {im['sequence'] for im in train.images} == {'bear'}
  assert {im['sequence'] for im in val.images} == {'cows'}
  reasons = [s['reason'] for s in report['skipped_frames']]
  assert any('missing: no frames' in r for r in reasons)
  assert any('single-frame sequence' in r for r in reasons)

  by_frame = {im['frame_index']: im for im in train.images}
  assert [by_frame[i]['pair_frame_index'] for i in range(3)] == [1, 0, 1]
  frame = fmt.read_frame(dst, by_frame[1])
  assert abs(int(frame['pair'][0, 0, 0]) - 0) <= 3 and abs(int(frame['image'][0, 0, 0]) - 40) <= 3

  anns = train.anns_by_image[by_frame[1]['id']]
  objects = {a['instance_id']: a for a in anns if not a['iscrowd']}
  crowds = [a for a in anns if a['iscrowd']]
  assert sorted(objects) == [1, 2] and len(crowds) == 1
  assert all(a['moving'] == 1 and a['category_id'] == 1 for a in anns)
  np.testing.assert_allclose(objects[1]['bbox'], [4, 2, 10, 8])
  np.testing.assert_array_equal(fmt.decode_segmentation(objects[2]['segmentation'], H, W),
                                _ids(1) == 2)
  np.testing.assert_allclose(crowds[0]['bbox'], [0, 14, 8, 8])
  assert train.anns_by_image[by_frame[2]['id']] == []            # negative frame kept
  assert report['counts']['train']['negative_frames'] == 1


def test_duplicate_sequence_in_lists_is_an_error(tmp_path, capsys):
  make_davis(tmp_path, {'bear': 2}, {'train': ['bear'], 'val': ['bear']})
  with pytest.raises(DataError, match='also in the train list'):
    davis.convert(tmp_path, tmp_path / 'out', progress=False)
  assert davis.main([str(tmp_path), str(tmp_path / 'out')]) == 2
  err = capsys.readouterr().err
  assert 'also in the train list' in err and 'Traceback' not in err


def test_tfds_builder_from_manual_dir(tmp_path):
  data_dir = tmp_path / 'tfds'
  with pytest.raises(DataError, match='DAVIS-2017-trainval-480p.zip'):
    tfds_datasets.build_davis2017_motion(data_dir)
  assert tfds_datasets.main(['davis2017_motion', '--data-dir', str(data_dir)]) == 2
  make_davis(data_dir / 'downloads' / 'manual' / 'DAVIS')
  builder = tfds_datasets.build_davis2017_motion(data_dir)
  train = builder.as_data_source('train')
  assert len(train) == 3
  record = train[1]
  assert list(record['objects']['moving']) == [1, 1, 1]
  assert list(record['objects']['crowd']) == [False, False, True]
  assert os.path.isfile(data_dir / 'downloads' / 'extracted' / 'davis2017_motion_canonical' /
                        'annotations' / 'val.json')
