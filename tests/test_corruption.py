"""The corruption corpus: a small canonical root broken one way per case.

Every case must end, for `python -m imseg_jax.data.validate`, in exit code 2 with the damaged file
(or the split JSON and the image or annotation id) in the message and no traceback; a
representative subset goes through `python -m imseg_jax.evaluate` and `python -m imseg_jax.train`
too, which must end in one `error: ...` line naming it. The root is written once per module and
copied per case; every case damages frame 0 (image 1, annotation 10), the only frame of `val`, so
evaluation and a training run on `val` meet it in their first batch.
"""

import json
import shutil

import numpy as np
import pytest

import helpers
from imseg_jax import errors
from imseg_jax import evaluate
from imseg_jax import train
from imseg_jax.data import files
from imseg_jax.data import flow
from imseg_jax.data import format as fmt
from imseg_jax.data import validate

H, W = 24, 32
CATEGORIES = [{'id': 1, 'name': 'car'}, {'id': 2, 'name': 'pedestrian'}]


def _box_mask(y0, y1, x0, x1):
  mask = np.zeros((H, W), np.uint8)
  mask[y0:y1, x0:x1] = 1
  return mask


def _write_root(root):
  """Three frames with flow: a moving car, a static pedestrian and a crowd region in frame 0, a
  static car in frame 1, nothing in frame 2; `val` is frame 0 alone."""
  rng = np.random.default_rng(0)
  images = []
  for i in range(3):
    name = f'seq/{i:03d}.png'
    files.write_image(root / 'images' / name, rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    files.write_image(root / 'pairs' / name, rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    flow.write_flo(root / 'flow' / f'seq/{i:03d}.flo', np.ones((H, W, 2), np.float32))
    images.append({'id': i + 1, 'file_name': name, 'pair_file_name': name,
                   'flow_file_name': f'seq/{i:03d}.flo', 'width': W, 'height': H,
                   'sequence': 'seq', 'frame_index': i})
  car = _box_mask(4, 12, 5, 15)
  anns = [
      {'id': 10, 'image_id': 1, 'category_id': 1, 'bbox': [5, 4, 10, 8], 'area': 80,
       'iscrowd': 0, 'segmentation': fmt.mask_to_rle(car), 'moving': 1},
      {'id': 11, 'image_id': 1, 'category_id': 2, 'bbox': [0, 0, 4, 4], 'area': 16,
       'iscrowd': 0, 'segmentation': [[0, 0, 4, 0, 4, 4, 0, 4]], 'moving': 0},
      {'id': 12, 'image_id': 1, 'category_id': 1, 'bbox': [20, 14, 8, 6], 'area': 48,
       'iscrowd': 1, 'segmentation': fmt.mask_to_rle(_box_mask(14, 20, 20, 28)), 'moving': 1},
      {'id': 13, 'image_id': 2, 'category_id': 1, 'bbox': [5, 4, 10, 8], 'area': 80,
       'iscrowd': 0, 'segmentation': fmt.mask_to_rle(car), 'moving': 0},
  ]
  fmt.write_split(root, 'train', images, anns, CATEGORIES)
  fmt.write_split(root, 'val', images[:1], anns[:3], CATEGORIES)


@pytest.fixture(scope='module')
def good_root(tmp_path_factory):
  root = tmp_path_factory.mktemp('good') / 'root'
  _write_root(root)
  return root


# Damage, applied to both splits' JSON (the frame is in both).


def _json(edit):
  def damage(root):
    for split in ('train', 'val'):
      data = fmt.read_split_json(root, split)
      edit(data)
      fmt.write_split_json(root, split, data)
  return damage


def _image(key, value):
  return _json(lambda d: d['images'][0].__setitem__(key, value))


def _drop_image(key):
  return _json(lambda d: d['images'][0].pop(key))


def _ann(key, value, index=0):
  return _json(lambda d: d['annotations'][index].__setitem__(key, value))


def _drop_ann(key):
  return _json(lambda d: d['annotations'][0].pop(key))


def _rle(key, value):
  return _json(lambda d: d['annotations'][0]['segmentation'].__setitem__(key, value))


def _bytes(path, data):
  return lambda root: (root / path).write_bytes(data)


def _truncate(path, keep=50):
  return lambda root: (root / path).write_bytes((root / path).read_bytes()[:keep])


def _image_file(path, array):
  def damage(root):
    ok, data = __import__('cv2').imencode('.png', array)
    assert ok
    (root / path).write_bytes(data.tobytes())
  return damage


def _flow_values(value):
  def damage(root):
    field = np.ones((H, W, 2), np.float32)
    field[3, 4] = value
    flow.write_flo(root / 'flow/seq/000.flo', field)
  return damage


def _raw_json(text):
  def damage(root):
    for split in ('train', 'val'):
      (root / 'annotations' / f'{split}.json').write_text(text)
  return damage


def _empty_splits(root):
  for split in ('train', 'val'):
    fmt.write_split(root, split, [], [], CATEGORIES)


IMG, PAIR, FLO = 'images/seq/000.png', 'pairs/seq/000.png', 'flow/seq/000.flo'
ANN = 'annotation 10'

# name: (damage, text the message must hold: the file or the id, and the problem)
CORRUPTIONS = {
    # Files of frame 0.
    'missing image': (lambda r: (r / IMG).unlink(), f'{IMG}: missing image file'),
    'missing pair': (lambda r: (r / PAIR).unlink(), f'{PAIR}: missing pair file'),
    'missing flow': (lambda r: (r / FLO).unlink(), f'{FLO}: missing flow file'),
    'zero-byte image': (_bytes(IMG, b''), f'{IMG}: empty image file (0 bytes)'),
    'zero-byte pair': (_bytes(PAIR, b''), f'{PAIR}: empty image file (0 bytes)'),
    'zero-byte flow': (_bytes(FLO, b''), f'{FLO}: not a .flo file'),
    'truncated image': (_truncate(IMG), f'{IMG}: corrupt'),
    'garbage image': (_bytes(IMG, bytes(range(256)) * 4), f'{IMG}: corrupt'),
    'opencv-raising header': (_bytes(IMG, b'P6\n99999 99999\n255\n' + b'\0' * 64),
                              f'{IMG}: corrupt or unsupported image file (OpenCV'),
    'grey image': (_image_file(IMG, np.zeros((H, W), np.uint8)), f'{IMG}: image must have 3'),
    '16-bit image': (_image_file(IMG, np.zeros((H, W, 3), np.uint16)), f'{IMG}: image must be'),
    'pair size': (_image_file(PAIR, np.zeros((H, W + 2, 3), np.uint8)), 'and its pair'),
    'image size vs json': (_image('width', W + 1), 'differs from the JSON width x height'),
    'flow size': (lambda r: flow.write_flo(r / FLO, np.zeros((H, 3, 2))), 'and its flow'),
    'truncated flo': (_truncate(FLO), f'{FLO}: .flo of 32x24 needs'),
    'flo bad magic': (_bytes(FLO, b'\0' * (12 + H * W * 8)), f'{FLO}: not a .flo file'),
    'nan flow': (_flow_values(np.nan), f'{FLO}: flow has 1 pixels with NaN'),
    'inf flow': (_flow_values(np.inf), f'{FLO}: flow has 1 pixels with NaN or infinite'),
    'absurd flow': (_flow_values(1e9), f'{FLO}: flow value 1e+09 px is beyond'),
    'flow extension': (_image('flow_file_name', 'seq/000.txt'),
                       'flow/seq/000.txt: missing flow file'),
    '8-bit kitti flow png': (lambda r: (files.write_image(r / 'flow/seq/000.png',
                                                          np.zeros((H, W, 3), np.uint8)),
                                        _image('flow_file_name', 'seq/000.png')(r)),
                             'flow/seq/000.png: KITTI flow must be a 16-bit'),
    # Split JSON structure.
    'unparsable json': (_raw_json('{'), 'train.json: not valid JSON'),
    'json top level list': (_raw_json('[]'), 'train.json: top level must be a JSON object'),
    'images not a list': (_json(lambda d: d.__setitem__('images', {})),
                          'train.json: "images" must be a list'),
    'image without pair': (_drop_image('pair_file_name'), "image 1 lacks required keys"),
    'zero width': (_image('width', 0), 'image 1 has bad width x height 0 x 24'),
    'string height': (_image('height', '24'), "image 1 has bad width x height 32 x '24'"),
    'duplicate image id': (_json(lambda d: d['images'][-1].__setitem__('id', 1)),
                           'duplicate image id 1'),
    'image id not int': (_image('id', 'one'), "image id 'one' is not an integer"),
    'absolute file_name': (_image('file_name', '/etc/passwd'),
                           "image 1 file_name '/etc/passwd' must be relative"),
    'file_name leaves root': (_image('file_name', '../../x.png'),
                              "image 1 file_name '../../x.png' must not leave its folder"),
    'pair leaves root': (_image('pair_file_name', 'seq/../../x.png'),
                         "image 1 pair_file_name 'seq/../../x.png' must not leave"),
    'absolute flow': (_image('flow_file_name', '/tmp/x.flo'),
                      "image 1 flow_file_name '/tmp/x.flo' must be relative"),
    'empty file_name': (_image('file_name', ''), "image 1 file_name '' must be a non-empty"),
    'sequence not str': (_image('sequence', 3), 'image 1 sequence 3 is not a string'),
    'negative frame_index': (_image('frame_index', -1), 'image 1 frame_index -1 is not'),
    # Annotations of frame 0.
    'moving missing': (_drop_ann('moving'), f"{ANN} lacks required key 'moving'"),
    'moving 2': (_ann('moving', 2), f'{ANN}: moving must be 0 or 1, got 2'),
    'iscrowd 2': (_ann('iscrowd', 2), f'{ANN}: iscrowd must be 0 or 1, got 2'),
    'iscrowd string': (_ann('iscrowd', 'no'), f"{ANN}: iscrowd must be 0 or 1, got 'no'"),
    'negative area': (_ann('area', -5), f'{ANN}: area -5 must be a finite number >= 0'),
    'inconsistent area': (_ann('area', 5000), f'{ANN}: area 5000 is inconsistent with its mask'),
    'empty object mask': (_ann('segmentation', fmt.mask_to_rle(np.zeros((H, W), np.uint8))),
                          f'{ANN}: empty mask'),
    'bbox far from mask': (_ann('bbox', [20, 14, 10, 8]), f'{ANN}: bbox [20, 14, 10, 8] holds'),
    'bbox outside': (_ann('bbox', [25, 4, 10, 8]), 'lies outside the 32x24 image'),
    'bbox zero size': (_ann('bbox', [5, 4, 0, 8]), f'{ANN}: bbox [5, 4, 0, 8] has a non-positive'),
    'bbox nan': (_ann('bbox', [float('nan'), 4, 10, 8]), f'{ANN}: bbox [nan, 4, 10, 8] must be'),
    'bbox three numbers': (_ann('bbox', [5, 4, 10]), f'{ANN}: bbox [5, 4, 10] must be 4'),
    'rle size': (_rle('size', [H, W + 1]), f'{ANN}: malformed segmentation: RLE size'),
    'rle counts': (_rle('counts', 'zz'), f'{ANN}: malformed segmentation'),
    'odd polygon': (_ann('segmentation', [[0, 0, 4, 0, 4]], index=1),
                    'annotation 11: malformed segmentation: a polygon must be'),
    'segmentation missing': (_drop_ann('segmentation'), f"{ANN} lacks required key 'segmentation'"),
    'unknown category': (_ann('category_id', 7), f'{ANN} has unknown category 7'),
    'unknown image': (_ann('image_id', 99), f'{ANN} points to unknown image 99'),
    'duplicate annotation id': (_ann('id', 10, index=1), 'duplicate annotation id 10'),
    'annotation id not int': (_ann('id', 'ten'), "annotation 'ten': id 'ten' is not an integer"),
    'category without name': (_json(lambda d: d['categories'][0].pop('name')),
                              "train.json: category {'id': 1} needs"),
    # The root.
    'no split files': (lambda r: shutil.rmtree(r / 'annotations'), 'no split JSON files found'),
    'no frames at all': (_empty_splits, 'no frames in any split'),
}


def _corrupt(good_root, tmp_path, name):
  root = tmp_path / 'root'
  shutil.copytree(good_root, root)
  CORRUPTIONS[name][0](root)
  return root


def _assert_one_error(capsys, rc, expected):
  out, err = capsys.readouterr()
  assert rc == 2, (out, err)
  assert expected in out + err, (out, err)
  assert 'Traceback' not in out + err


def test_the_corpus_is_large_and_the_good_root_passes(good_root, capsys):
  assert len(CORRUPTIONS) >= 45
  assert validate.main([str(good_root)]) == 0
  assert '0 errors' in capsys.readouterr().out


@pytest.mark.parametrize('name', list(CORRUPTIONS))
def test_validate_reports_each_corruption(good_root, tmp_path, capsys, name):
  root = _corrupt(good_root, tmp_path, name)
  _assert_one_error(capsys, validate.main([str(root)]), CORRUPTIONS[name][1])


# Through evaluation and training: one error line naming the file (or id), exit code 2.
THROUGH_COMMANDS = ('zero-byte image', 'opencv-raising header', 'nan flow', 'absurd flow',
                    'absolute file_name', 'iscrowd 2', 'bbox far from mask', 'empty object mask')


@pytest.fixture(scope='module')
def workdir(tmp_path_factory, repo_root):
  return helpers.make_workdir(tmp_path_factory.mktemp('eval'), repo_root)[0]


def _single_error_line(capsys, rc, expected):
  out, err = capsys.readouterr()
  assert rc == 2, (out, err)
  lines = [line for line in err.splitlines() if line.startswith('error: ')]
  assert len(lines) == 1 and expected in lines[0], err
  assert 'Traceback' not in out + err and 'read only' not in err


@pytest.mark.parametrize('name', THROUGH_COMMANDS)
def test_evaluate_reports_each_corruption(good_root, tmp_path, workdir, capsys, name):
  root = _corrupt(good_root, tmp_path, name)
  rc = evaluate.main(['--workdir', workdir, '--data', str(root), '--split', 'val', '--no-progress',
                      '--out', str(tmp_path / 'eval.json')])
  _single_error_line(capsys, rc, CORRUPTIONS[name][1])   # and no absl "read only" warnings
  assert not (tmp_path / 'eval.json').exists()


@pytest.mark.parametrize('name', ('zero-byte image', 'nan flow', 'iscrowd 2'))
def test_train_reports_each_corruption(good_root, tmp_path, repo_root, capsys, name):
  root = _corrupt(good_root, tmp_path, name)
  rc = train.main(['--config', str(repo_root / 'configs/synthetic/tiny.py'),
                   '--workdir', str(tmp_path / 'work'), '--no-progress',
                   f'--config.datasets.main.root={root}', '--config.datasets.main.train_split=val',
                   '--config.train.num_steps=2'])
  _single_error_line(capsys, rc, CORRUPTIONS[name][1])
  assert json.loads((tmp_path / 'work' / 'config.json').read_text())  # written before the data


def test_precompute_flow_on_a_root_without_frames(good_root, tmp_path, capsys):
  from imseg_jax.data import precompute_flow  # pylint: disable=import-outside-toplevel
  root = _corrupt(good_root, tmp_path, 'no frames at all')
  _single_error_line(capsys, precompute_flow.main([str(root), '--workers', '1']),
                     'no frames in any split')


def test_infer_rejects_an_unknown_output_extension(tmp_path, capsys):
  from imseg_jax import infer  # pylint: disable=import-outside-toplevel
  out = tmp_path / 'o.xyz'
  rc = infer.main(['--workdir', str(tmp_path), '--input', 'x.png', '--output', str(out)])
  _single_error_line(capsys, rc, f"{out}: unknown output extension '.xyz'; give a folder")
  assert not out.exists()
  rc = infer.main(['--workdir', str(tmp_path), '--input', 'x.png', '--output', str(out),
                   '--prototypes'])
  _single_error_line(capsys, rc, '--prototypes writes one PNG')


# Training: what non-finite inputs and a stop during the final evaluation leave behind.


def _train_args(repo_root, root, workdir, *extra):
  return ['--config', str(repo_root / 'configs/synthetic/tiny.py'), '--workdir', str(workdir),
          '--no-progress', f'--config.datasets.main.root={root}',
          '--config.datasets.main.train_split=val', *extra]


def test_nonfinite_inputs_are_named_with_the_right_step(good_root, tmp_path, repo_root, capsys):
  # flow / data.flow_scale with a scale of 0 makes every motion input infinite.
  rc = train.main(_train_args(repo_root, good_root, tmp_path / 'work', '--config.train.num_steps=4',
                              '--config.train.max_nonfinite=2', '--config.data.flow_scale=0.0'))
  out, err = capsys.readouterr()
  assert rc == 1 and 'Traceback' not in out + err
  assert ('error: 2 consecutive steps had a non-finite loss (the last at step 2, task '
          "'motion'); 2 of them had non-finite inputs") in err


def test_a_stop_during_the_final_evaluation_loses_no_step(good_root, tmp_path, repo_root,
                                                          monkeypatch, capsys):
  from imseg_jax import trainer  # pylint: disable=import-outside-toplevel
  work = tmp_path / 'work'
  args = _train_args(repo_root, good_root, work, '--config.train.num_steps=2',
                     '--config.train.ckpt_every=100', '--config.train.num_overlays=1')
  real = trainer.evaluate.validation_metrics

  def stopped(*a, **k):
    raise errors.RunError('stopped during the final evaluation')

  monkeypatch.setattr(trainer.evaluate, 'validation_metrics', stopped)
  assert train.main(args) == 1
  assert sorted(p.name for p in (work / 'checkpoints').iterdir()) == ['2']
  assert not (work / 'final_metrics.json').exists()
  trained_lines = (work / 'metrics.jsonl').read_text().splitlines()
  monkeypatch.setattr(trainer.evaluate, 'validation_metrics', real)
  capsys.readouterr()
  assert train.main(args) == 0                 # evaluates and draws, without training
  assert 'resumed' in capsys.readouterr().out
  lines = (work / 'metrics.jsonl').read_text().splitlines()
  assert lines[:len(trained_lines)] == trained_lines and len(lines) == len(trained_lines) + 1
  assert all(key.startswith('val/') for key in json.loads(lines[-1]) if key != 'step')
  assert json.loads((work / 'final_metrics.json').read_text())
  assert list((work / 'overlays').iterdir())
