"""Inference: fusion of the two heads, the Predictor, videos, frame directories, flow files, the
prototype figure and the command's errors, on a tiny random-weight multi-task model."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers import ROOT_HW
from helpers import make_workdir
from imseg_jax import checkpoints
from imseg_jax import errors
from imseg_jax import export
from imseg_jax import head_fusion
from imseg_jax import infer
from imseg_jax import predict
from imseg_jax import presets
from imseg_jax.data import files
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as fmt
from imseg_jax.data import pipeline

NAMES = ('car', 'van', 'truck', 'pedestrian', 'cyclist')


@pytest.fixture(scope='module')
def tiny(tmp_path_factory, repo_root):
  """(workdir, root, (cfg, model, variables), predictor) of a random-weight checkpoint. The whole
  MobileNetV2 depth: with these random weights its motion detection 1 overlaps a semantic one,
  so the prototype figure has both heads' coefficients."""
  workdir, root = make_workdir(tmp_path_factory.mktemp('infer'), repo_root,
                               ['model.depth_multiplier=1.0'])
  loaded = checkpoints.load_for_inference(workdir)
  return workdir, root, loaded, predict.Predictor(*loaded)


@pytest.fixture(scope='module')
def frames(tiny):
  """The root's val frames copied to a directory as 0.png.. and their flow as 0.flo.."""
  _, root, _, _ = tiny
  folder = os.path.join(os.path.dirname(root), 'frames')
  os.makedirs(folder)
  for i, image in enumerate(fmt.read_split(root, 'val').images):
    shutil.copy(fmt.image_path(root, image), os.path.join(folder, f'{i}.png'))
    shutil.copy(fmt.flow_path(root, image), os.path.join(folder, f'{i}.flo'))
  return folder


# ----------------------------------------------------------------------------- fusion


def _dets(boxes, scores, classes, hw=(40, 60)):
  masks = np.zeros((len(boxes),) + hw, bool)
  for m, (x1, y1, x2, y2) in zip(masks, boxes):
    m[y1:y2, x1:x2] = True
  return {'boxes': np.asarray(boxes, np.float32).reshape(-1, 4),
          'scores': np.asarray(scores, np.float32), 'classes': np.asarray(classes, np.int32),
          'masks': masks}


def _hand_built():
  semantic = _dets([(0, 0, 10, 10), (20, 0, 30, 10), (40, 20, 50, 30)], [0.9, 0.8, 0.7], [1, 4, 2])
  # Motion: the car almost exactly, a sliver of the pedestrian (IoU 0.3), an unknown mover.
  motion = _dets([(0, 0, 10, 9), (20, 0, 23, 10), (40, 0, 55, 10)], [0.95, 0.6, 0.85], [1, 1, 1])
  return semantic, motion


def test_fuse_marks_moving_static_and_unknown():
  semantic, motion = _hand_built()
  f = head_fusion.fuse(semantic, motion, iou_threshold=0.5)
  assert f['semantic_moving'].tolist() == [True, False, False]
  assert f['semantic_motion_index'].tolist() == [0, 1, -1]
  np.testing.assert_allclose(f['semantic_motion_iou'], [0.9, 0.3, 0.0], atol=1e-6)
  assert f['motion_semantic_index'].tolist() == [0, -1, -1]
  assert f['motion_unknown'].tolist() == [False, True, True]
  assert head_fusion.fuse(semantic, motion, iou_threshold=0.25)['semantic_moving'].tolist() == [
      True, True, False]
  no_motion = head_fusion.fuse(semantic, _dets([], [], []))
  assert not no_motion['semantic_moving'].any() and no_motion['motion_unknown'].size == 0
  no_semantic = head_fusion.fuse(_dets([], [], []), motion)
  assert no_semantic['motion_unknown'].all() and no_semantic['semantic_moving'].size == 0


def test_fused_results_labels_and_links():
  semantic, motion = _hand_built()
  dets = {'semantic': semantic, 'motion': motion}
  out = predict.fused_results(dets, 7, NAMES, head_fusion.fuse(semantic, motion), first_id=1)
  assert [r['label'] for r in out['semantic']] == ['car (moving)', 'pedestrian (static)',
                                                   'van (static)']
  assert [r['label'] for r in out['motion']] == ['car (moving)', 'unknown (moving)',
                                                 'unknown (moving)']
  ids = {r['id']: r for r in out['motion'] + out['semantic']}
  assert len(ids) == 6
  assert ids[out['semantic'][0]['motion_id']] is out['motion'][0]
  assert ids[out['motion'][0]['semantic_id']] is out['semantic'][0]
  assert out['semantic'][1]['motion_id'] == -1 and out['motion'][2]['semantic_id'] == -1
  car = out['semantic'][0]
  assert car['image_id'] == 7 and car['category_id'] == 1 and car['bbox'] == [0, 0, 10, 10]
  decoded = fmt.decode_segmentation(car['segmentation'], 40, 60)
  assert np.array_equal(decoded.astype(bool), semantic['masks'][0])


# ----------------------------------------------------------------------------- the predictor


def test_predictor_inputs_match_the_evaluation_pipeline(tiny):
  _, root, (cfg, _, _), predictor = tiny
  batch = next(iter(pipeline.make_loader(root, 'val', cfg.data, cfg.model.motion_mode, 2,
                                         train=False, seed=0)))
  image = fmt.read_split(root, 'val').images[0]
  frame = fmt.read_frame(root, image, need_flow=True)
  x, motion = predictor.prepare(frame['image'], frame['flow'])
  assert x.shape == (1, 64, 64, 3) and motion.shape == (1, 64, 64, 2)
  np.testing.assert_allclose(x[0], batch['image'][0], atol=1e-5)
  np.testing.assert_allclose(motion[0], batch['motion'][0], atol=1e-5)
  with pytest.raises(errors.UserError, match='flow'):
    predictor.prepare(frame['image'], None)


def test_predictor_maps_detections_to_the_frame_size(tiny, frames):
  _, _, (cfg, _, _), predictor = tiny
  frame = files.read_image(os.path.join(frames, '0.png'))
  flow = flow_lib.read_flow(os.path.join(frames, '0.flo'))
  dets = predictor(frame, flow, min_score=0.0)
  assert dets['prototypes'].shape == (16, 16, cfg.model.num_prototypes)
  for head in ('motion', 'semantic'):
    d = dets[head]
    n = len(d['scores'])
    assert 0 < n <= cfg.eval.max_detections
    assert d['masks'].shape == (n,) + ROOT_HW and d['masks'].dtype == bool
    assert d['coeffs'].shape == (n, cfg.model.num_prototypes)
    assert np.all(np.diff(d['scores']) <= 0)
    if head == 'motion':        # semantic detections may score under it (YOLACT's order)
      assert d['scores'].min() > cfg.eval.score_threshold
    assert np.all(d['boxes'][:, 2] <= ROOT_HW[1]) and np.all(d['boxes'][:, 3] <= ROOT_HW[0])
  assert set(dets['motion']['classes'].tolist()) == {1}
  high = predictor(frame, flow, min_score=float(np.median(dets['motion']['scores'])))
  assert 0 < len(high['motion']['scores']) < len(dets['motion']['scores'])


# ----------------------------------------------------------------------------- inputs and outputs


def test_video_in_video_out(tiny, frames, tmp_path):
  _, _, _, predictor = tiny
  video = str(tmp_path / 'in.mp4')
  writer = cv2.VideoWriter(video, cv2.VideoWriter_fourcc(*'mp4v'), 5, (80, 64))
  base = cv2.resize(cv2.imread(os.path.join(frames, '0.png')), (80, 64))
  for i in range(5):
    writer.write(np.roll(base, 2 * i, axis=1))
  writer.release()
  summary = infer.run(predictor, [video], str(tmp_path / 'out.mp4'), score=0.0, show_flow=True,
                      progress=False)
  assert summary['frames'] == 5 and summary['json'] == str(tmp_path / 'out.json')
  capture = cv2.VideoCapture(str(tmp_path / 'out.mp4'))
  assert capture.get(cv2.CAP_PROP_FPS) == pytest.approx(5.0)
  shapes = []
  while True:
    ok, image = capture.read()
    if not ok:
      break
    shapes.append(image.shape)
  assert shapes == [(64, 160, 3)] * 5                            # overlay + flow side by side
  record = json.loads((tmp_path / 'out.json').read_text())
  assert [im['file_name'] for im in record['images']] == [f'frame_{i:06d}' for i in range(5)]
  assert {(im['width'], im['height']) for im in record['images']} == {(80, 64)}
  assert record['motion']
  assert {tuple(r['segmentation']['size']) for r in record['motion']} == {(64, 80)}
  assert all('unknown' in r for r in record['motion'])
  assert all(r['label'].endswith(('(moving)', '(static)')) for r in record['semantic'])


def test_directory_with_flow_files(tiny, frames, tmp_path):
  _, _, _, predictor = tiny
  out = tmp_path / 'overlays'
  summary = infer.run(predictor, [frames], str(out), flow='file', flow_dir=frames, score=0.2,
                      progress=False)
  assert summary['frames'] == 3
  for i in range(3):
    assert files.read_image(out / f'{i}.png').shape == ROOT_HW + (3,)
  record = json.loads((out / 'detections.json').read_text())
  assert len(record['images']) == 3
  # The JSON holds what the predictor finds on the same frame and flow file.
  frame = files.read_image(os.path.join(frames, '1.png'))
  dets = predictor(frame, flow_lib.read_flow(os.path.join(frames, '1.flo')), min_score=0.2)
  scores = [r['score'] for r in record['motion'] if r['image_id'] == 1]
  np.testing.assert_allclose(scores, dets['motion']['scores'], rtol=1e-6)


@pytest.mark.parametrize('count', [1, 2, 3, 5])
def test_pair_gap_pairs_each_frame_with_the_one_k_earlier(tmp_path, count):
  """Video and directory frames get the frame `pair_gap` earlier; the first ones the frame that
  far later; with fewer frames than gap + 1 none. Gap 1 is the pairing infer always had."""
  folder, video = tmp_path / 'frames', str(tmp_path / 'in.avi')
  writer = cv2.VideoWriter(video, cv2.VideoWriter_fourcc(*'MJPG'), 5, (32, 16))
  for i in range(count):
    files.write_image(folder / f'{i}.png', np.full((16, 32, 3), 40 * i, np.uint8))
    writer.write(np.full((16, 32, 3), 40 * i, np.uint8))
  writer.release()
  for gap in (1, 2, 3):
    expected = [(i, i - gap, False) if i >= gap else
                (i, i + gap, True) if i + gap < count else (i, None, False) for i in range(count)]
    for source in (str(folder), video):
      frames, _, _ = infer.open_input([source], pair_gap=gap)
      got = [(int(round(frame.mean() / 40)), None if pair is None else
              int(round(pair.mean() / 40)), is_next) for _, frame, pair, is_next in frames]
      assert got == expected, (source, gap)
  with pytest.raises(errors.UserError, match='--pair-gap must be an integer >= 1'):
    infer.open_input([video], pair_gap=0)


def test_first_frame_uses_negated_flow_to_the_next():
  rng = np.random.default_rng(0)
  a = cv2.GaussianBlur(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), (7, 7), 2)
  b = np.roll(a, 2, axis=1)
  forward = infer.frame_flow(a, b, False, 'a', 'dis-fast', None)
  assert np.array_equal(infer.frame_flow(a, b, True, 'a', 'dis-fast', None), -forward)
  with pytest.raises(errors.UserError, match='no paired frame'):
    infer.frame_flow(a, None, False, 'a', 'dis-fast', None)
  with pytest.raises(errors.UserError, match='--flow-dir'):
    infer.frame_flow(a, b, False, 'a', 'file', None)


def test_command_prototype_figure_and_errors(tiny, frames, tmp_path, monkeypatch, capsys):
  _, _, loaded, _ = tiny
  monkeypatch.setattr(checkpoints, 'load_for_inference', lambda workdir, step=None: loaded)
  pair = f"{os.path.join(frames, '1.png')},{os.path.join(frames, '0.png')}"
  figure = tmp_path / 'fig.png'
  assert infer.main(['--workdir', 'w', '--input', pair, '--output', str(figure), '--prototypes',
                     '--score', '0', '--instance', '1']) == 0
  picture = files.read_image(figure)
  assert picture.shape[0] == 3 * 96 + 2 * 2 + 60                 # 8 prototypes of 16x16: 3x3 grid
  assert picture.shape[1] > 3 * picture.shape[0]                  # frame and three grids in a row
  capsys.readouterr()
  (tmp_path / 'bad.mp4').write_text('not a video')
  cases = [
      (['--input', str(tmp_path / 'bad.mp4'), '--output', str(tmp_path / 'o')], 'bad.mp4'),
      (['--input', str(tmp_path / 'missing.png'), '--output', str(tmp_path / 'o')],
       'no such file'),
      (['--input', os.path.join(frames, '0.png'), '--output', str(tmp_path / 'o')],
       'no paired frame'),
      (['--input', pair, '--output', str(figure), '--prototypes', '--instance', '999'],
       '--instance 999'),
  ]
  for args, message in cases:
    assert infer.main(['--workdir', 'w'] + args) == 2, args
    err = capsys.readouterr().err
    assert message in err and 'Traceback' not in err, err
  monkeypatch.undo()
  assert infer.main(['--workdir', str(tmp_path / 'none'), '--input', pair, '--output', 'x']) == 2
  assert 'config.json' in capsys.readouterr().err


def test_masks_are_resized_soft_to_the_frame_then_thresholded():
  # One detection whose soft mask row is (0.45, 0.9). Resized bilinearly (half-pixel centres) to
  # 4 columns it reads 0.45, 0.5625, 0.7875, 0.9, so > 0.5 keeps columns 1..3. Binarised first
  # (0, 1) and stretched, it would keep only columns 2..3.
  dets = {'scores': np.array([[0.9]]), 'valid': np.array([[True]]),
          'boxes': np.array([[[0.0, 0.0, 1.0, 1.0]]]), 'classes': np.array([[1]]),
          'coeffs': np.zeros((1, 1, 2)), 'masks': np.array([[[[0.45, 0.9]]]], np.float32)}
  out = predict.to_original(dets, 0, (1, 4), mask_threshold=0.5)
  np.testing.assert_array_equal(out['masks'], [[[False, True, True, True]]])
  np.testing.assert_allclose(predict.resize_soft_masks(dets['masks'][0], (1, 4))[0, 0],
                             [0.45, 0.5625, 0.7875, 0.9], atol=1e-6)
  np.testing.assert_array_equal(out['boxes'], [[0, 0, 4, 1]])


# ----------------------------------------------------------------------------- --size


def test_size_values_and_the_auto_rule():
  assert infer.parse_size(None) is None and infer.parse_size('auto') == 'auto'
  assert infer.parse_size('96x128') == (96, 128) and infer.parse_size('64') == (64, 64)
  with pytest.raises(errors.UserError, match='multiples of 32.*nearest: 96x160'):
    infer.parse_size('100x150')
  for bad in ('big', '0x64', '64x'):
    with pytest.raises(errors.UserError, match='HxW, N or auto'):
      infer.parse_size(bad)
  # The frame's aspect ratio, longer side twice the training input's, sides multiples of 32.
  assert infer.auto_size((576, 768), (128, 160)) == (256, 320)     # vtest.avi
  assert infer.auto_size((375, 1242), (128, 160)) == (96, 320)     # KITTI
  assert infer.auto_size((1080, 1920), (128, 160)) == (192, 320)
  assert infer.auto_size(ROOT_HW, (64, 64)) == (64, 64)            # never larger than the frame


def test_command_runs_at_another_input_size(tiny, frames, tmp_path, monkeypatch, capsys):
  _, _, loaded, predictor = tiny
  monkeypatch.setattr(checkpoints, 'load_for_inference', lambda workdir, step=None: loaded)
  pair = f"{os.path.join(frames, '1.png')},{os.path.join(frames, '0.png')}"
  out = tmp_path / 'o'
  assert infer.main(['--workdir', 'w', '--input', pair, '--output', str(out), '--size', '96x128',
                     '--score', '0', '--no-progress']) == 0
  assert 'model input 96x128' in capsys.readouterr().out
  assert files.read_image(out / '1.png').shape == ROOT_HW + (3,)
  record = json.loads((out / 'detections.json').read_text())
  assert (record['images'][0]['height'], record['images'][0]['width']) == ROOT_HW
  assert record['motion'] and {tuple(r['segmentation']['size']) for r in record['motion']} == {
      ROOT_HW}
  frame = files.read_image(os.path.join(frames, '1.png'))
  larger = infer.at_input_size(predictor, (96, 128), ROOT_HW)
  assert larger.prepare(frame, np.zeros(ROOT_HW + (2,), np.float32))[0].shape == (1, 96, 128, 3)
  assert infer.at_input_size(predictor, None, ROOT_HW) is predictor
  assert infer.main(['--workdir', 'w', '--input', pair, '--output', str(tmp_path / 'a'),
                     '--size', 'auto', '--no-progress']) == 0
  assert '--size auto: model input 64x64 for 64x48 frames' in capsys.readouterr().out
  assert infer.main(['--workdir', 'w', '--input', pair, '--output', str(out),
                     '--size', '100x150']) == 2
  err = capsys.readouterr().err
  assert err.count('\n') == 1 and 'multiples of 32' in err and 'Traceback' not in err


def test_exported_files_take_only_their_own_size(tiny):
  _, _, (cfg, _, _), _ = tiny
  fixed = export.ExportedPredictor.__new__(export.ExportedPredictor)
  predict.Predictor.__init__(fixed, cfg, None, None, predict_fn=lambda *args: None)
  assert infer.at_input_size(fixed, (64, 64), ROOT_HW) is fixed
  with pytest.raises(errors.UserError, match='takes 64x64 inputs'):
    infer.at_input_size(fixed, (96, 128), ROOT_HW)


# ----------------------------------------------------------------------------- the default model


def test_without_workdir_or_model_the_default_model_is_trained_once(tiny, frames, tmp_path,
                                                                    monkeypatch, capsys):
  workdir, _, loaded, _ = tiny
  monkeypatch.setenv('IMSEG_JAX_CACHE', str(tmp_path / 'cache'))
  # The tiny model stands in for the embedded default: its config is the default's.
  monkeypatch.setattr(presets, 'synthetic_default',
                      lambda arg=None: checkpoints.read_config(workdir))
  default = Path(checkpoints.default_model_dir())
  assert default.parent == tmp_path / 'cache'
  commands = []

  def train(command, check):                 # what `python -m imseg_jax.train` leaves behind
    commands.append(command)
    shutil.copytree(workdir, default)
    (default / 'final_metrics.json').write_text('{}')
    return subprocess.CompletedProcess(command, 0)

  monkeypatch.setattr(subprocess, 'run', train)
  pair = f"{os.path.join(frames, '1.png')},{os.path.join(frames, '0.png')}"
  for out in ('first', 'again'):
    assert infer.main(['--input', pair, '--output', str(tmp_path / out), '--no-progress']) == 0
    assert (tmp_path / out / 'detections.json').is_file()
  # Trained on the first use only, by the training command, with a message that says so.
  assert commands == [[sys.executable, '-m', 'imseg_jax.train', '--workdir', str(default),
                       '--no-progress']]
  printed = capsys.readouterr().out
  assert printed.count('training the embedded default model once into') == 1
  assert '15 to 40 minutes' in printed

  # A training run that did not finish is a one-line error, and it resumes next time.
  shutil.rmtree(default)
  monkeypatch.setattr(subprocess, 'run', lambda command, check: subprocess.CompletedProcess(
      command, 130))
  assert infer.main(['--input', pair, '--output', str(tmp_path / 'x')]) == 1
  err = capsys.readouterr().err
  assert 'did not finish (exit code 130)' in err and 'resume' in err and 'Traceback' not in err
  assert infer.main(['--input', pair, '--output', str(tmp_path / 'x'), '--checkpoint', '3']) == 2
  assert '--checkpoint needs --workdir' in capsys.readouterr().err

  # A changed default config is a model of its own, not the older default's.
  monkeypatch.setattr(presets, 'synthetic_default', presets.road_scenes)
  assert Path(checkpoints.default_model_dir()) != default


def test_a_cached_default_model_is_reused_while_its_config_trains_the_same_model(
    tiny, tmp_path, monkeypatch):
  workdir = tiny[0]
  monkeypatch.setenv('IMSEG_JAX_CACHE', str(tmp_path / 'cache'))
  wanted = checkpoints.read_config(workdir)
  monkeypatch.setattr(presets, 'synthetic_default', lambda arg=None: wanted)
  # Trained before two keys existed (so under another hash): they are off, the model is the same.
  older = tmp_path / 'cache' / 'default_model-0000beef'
  shutil.copytree(workdir, older)
  (older / 'final_metrics.json').write_text('{}')
  saved = json.loads((older / 'config.json').read_text())
  del saved['data']['frame_cache'], saved['model']['protonet_upsample']
  (older / 'config.json').write_text(json.dumps(saved))
  assert Path(checkpoints.default_model_dir()) != older
  monkeypatch.setattr(subprocess, 'run', lambda *a, **k: pytest.fail('trained again'))
  assert checkpoints.default_model_workdir(progress=False) == str(older)
  # A loader-only key may differ too; a model key may not.
  with wanted.unlocked():
    wanted.data.num_workers = 3
  assert checkpoints.default_model_workdir(progress=False) == str(older)
  with wanted.unlocked():
    wanted.model.protonet_upsample = 4
  assert checkpoints._trained_default_model() is None
