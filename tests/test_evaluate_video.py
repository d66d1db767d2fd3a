"""The real-footage check on a synthetic fixed-camera video: pseudo ground truth, flow baseline,
scoring, and the command end to end."""

import json
import pathlib

import cv2
import numpy as np
import pytest

import helpers
from imseg_jax import evaluate_video as ev
from imseg_jax import infer

REPO = pathlib.Path(__file__).resolve().parent.parent
H, W, FRAMES = 96, 128, 20
BOX_H, BOX_W, SPEED = 24, 20, 3


def _boxes(t: int) -> list[tuple[int, int, int, int]]:
  """(y0, x0, y1, x1) of the two movers at frame t: one rightwards on top, one leftwards below,
  never overlapping and never covering a pixel in more than BOX_W / SPEED of the frames."""
  a = (12, 10 + SPEED * t)
  b = (60, W - 10 - BOX_W - SPEED * t)
  return [(y, x, y + BOX_H, x + BOX_W) for y, x in (a, b)]


def _truth(t: int) -> np.ndarray:
  masks = np.zeros((2, H, W), bool)
  for i, (y0, x0, y1, x1) in enumerate(_boxes(t)):
    masks[i, y0:y1, x0:x1] = True
  return masks


def write_video(path, frames: int = FRAMES) -> list[np.ndarray]:
  """An MJPG .avi of a static textured background and two textured rectangles moving across it;
  returns the RGB frames written."""
  rng = np.random.default_rng(0)
  background = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (3, 3), 0)
  background = (background // 2 + 40).astype(np.uint8)                   # mid-grey texture
  textures = [np.clip(rng.integers(0, 80, (BOX_H, BOX_W, 3)) + c, 0, 255).astype(np.uint8)
              for c in (np.array([200, 40, 40]), np.array([30, 180, 200]))]
  writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*'MJPG'), 10.0, (W, H))
  assert writer.isOpened()
  written = []
  for t in range(frames):
    frame = background.copy()
    for (y0, x0, y1, x1), texture in zip(_boxes(t), textures):
      frame[y0:y1, x0:x1] = texture
    writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    written.append(frame)
  writer.release()
  return written


@pytest.fixture(scope='module')
def video(tmp_path_factory):
  path = tmp_path_factory.mktemp('video') / 'movers.avi'
  write_video(path)
  return str(path)


@pytest.fixture(scope='module')
def workdir(tmp_path_factory):
  return helpers.make_workdir(str(tmp_path_factory.mktemp('model')), REPO)[0]


def test_pseudo_ground_truth_finds_both_movers(video):
  names, frames, pairs = ev.read_frames(video, frames=FRAMES)
  assert len(frames) == FRAMES and frames[0].shape == (H, W, 3)
  assert names[0] == 'frame_000000' and pairs[0][1] and not pairs[1][1]   # as inference pairs
  assert pairs[1][0] is frames[0]
  background = ev.median_background(frames)
  perfect, empty = ev.Score(), ev.Score()
  for t, frame in enumerate(frames):
    gt = ev.pseudo_instances(frame, background)
    assert len(gt) == 2, f'frame {t}: {len(gt)} pseudo instances'
    truth = _truth(t)
    # Each pseudo instance is one mover (IoU well above the 0.5 match).
    iou = ev.head_fusion.mask_iou(gt, truth)
    assert sorted(iou.max(0)) > [0.8, 0.8] and sorted(iou.argmax(1)) == [0, 1]
    perfect.add(gt, truth)
    empty.add(gt, np.zeros((0, H, W), bool))
  metrics = perfect.metrics()
  assert metrics['instance_recall'] == 100.0 and metrics['false_instance_rate'] == 0.0
  assert metrics['pseudo_instances'] == 2 * FRAMES
  assert metrics['pixel']['moving_iou'] > 80
  assert empty.metrics()['instance_recall'] == 0.0
  assert empty.metrics()['pixel']['moving_iou'] == 0.0
  assert empty.metrics()['false_instance_rate'] is None


def test_score_counts_matches_and_false_instances():
  gt = np.zeros((2, 20, 20), bool)
  gt[0, 0:10, 0:10] = True
  gt[1, 10:20, 10:20] = True
  half = np.zeros((1, 20, 20), bool)
  half[0, 0:10, 0:4] = True                             # IoU 0.4 with gt[0]: no match
  spurious = np.zeros((1, 20, 20), bool)
  spurious[0, 0:5, 15:20] = True
  score = ev.Score()
  score.add(gt, np.concatenate([gt[1:], half, spurious]))
  m = score.metrics()
  assert (m['matched'], m['pseudo_instances'], m['false_instances'], m['predicted_instances']) \
      == (1, 2, 2, 3)
  assert m['instance_recall'] == 50.0
  assert m['false_instance_rate'] == pytest.approx(200 / 3)
  # Pixels: TP = 100 + 40, FP = 25, FN = 60.
  assert m['pixel']['moving_iou'] == pytest.approx(100 * 140 / 225)


def test_mask_ceiling_loses_thin_instances_at_low_resolution():
  """A block survives a coarse mask resolution; a 2 px bar does not; at the frame's own
  resolution every instance is itself."""
  masks = np.zeros((2, 64, 64), bool)
  masks[0, 8:40, 8:40] = True
  masks[1, 10:50, 50:52] = True
  coarse = ev.mask_ceiling(masks, (8, 8))
  assert coarse[0] > 0.9 and coarse[1] < ev.MATCH_IOU
  np.testing.assert_array_equal(ev.mask_ceiling(masks, (64, 64)), [1.0, 1.0])
  assert ev.mask_ceiling(masks[:0], (8, 8)).shape == (0,)


def test_clean_instances_drops_specks_and_orders_by_area():
  raw = np.zeros((40, 40), bool)
  raw[5:25, 5:25] = True
  raw[30:36, 30:38] = True
  raw[0, 39] = True                                      # one noise pixel: opened away
  found = ev.clean_instances(raw, min_area=0.01)
  assert len(found) == 2 and found[0].sum() > found[1].sum()
  assert not found[:, 0, 39].any()
  assert len(ev.clean_instances(raw, min_area=0.05)) == 1   # 48 px < 5% of 1600


def test_flow_baseline_finds_the_movers(video):
  _, frames, pairs = ev.read_frames(video, frames=FRAMES)
  background = ev.median_background(frames)
  score = ev.Score()
  for t, (frame, (pair, is_next)) in enumerate(zip(frames, pairs)):
    flow = infer.frame_flow(frame, pair, is_next, f'{t}', 'dis-medium', None)
    score.add(ev.pseudo_instances(frame, background), ev.flow_instances(flow))
  metrics = score.metrics()
  assert metrics['pixel']['moving_iou'] > 50, metrics
  assert metrics['instance_recall'] > 50, metrics


def test_command_end_to_end(tmp_path, video, workdir, capsys):
  out = tmp_path / 'out'
  code = ev.main([video, '--workdir', workdir, '--start', '2', '--frames', '16', '--score',
                  '0.05', '--out', str(out), '--overlays', '2', '--no-progress'])
  assert code == 0
  printed = capsys.readouterr().out
  assert '| method | moving IoU |' in printed and 'model (score >= 0.05)' in printed
  result = json.loads((out / 'video_metrics.json').read_text())
  assert result['frames'] == 16 and result['first_frame'] == 'frame_000002'
  assert result['settings']['input_size'] == [64, 64]           # --size left out: training size
  assert result['mask_resolution'] == [16, 16]                  # the prototypes' (stride 4)
  assert 0 < result['reachable_recall'] <= 100
  assert "at the model's mask resolution (16x16)" in printed
  assert result['baseline']['pseudo_instances'] == 2 * 16
  assert result['model']['pseudo_instances'] == 2 * 16
  assert result['baseline']['pixel']['moving_iou'] > 50
  assert sum(map(sum, result['model']['pixel']['confusion'])) == 16 * H * W
  overlays = sorted(out.glob('overlay_*.png'))
  assert [p.name for p in overlays] == ['overlay_frame_000002.png', 'overlay_frame_000017.png']
  picture = cv2.imread(str(overlays[0]))
  assert picture.shape == (H, 4 * W, 3)


def test_bad_inputs_exit_2_naming_the_file(tmp_path, video, workdir, capsys):
  broken = tmp_path / 'broken.avi'
  broken.write_bytes(b'not a video at all')
  short = tmp_path / 'short.avi'
  write_video(short, frames=4)
  text = tmp_path / 'notes.txt'
  text.write_text('x')
  for path in (broken, short, text, tmp_path / 'missing.avi'):
    assert ev.main([str(path), '--workdir', workdir, '--no-progress']) == 2
    err = capsys.readouterr().err
    assert err.startswith('error: ') and str(path) in err and err.count('\n') == 1, err
  assert ev.main([video, '--workdir', workdir, '--start', '20', '--no-progress']) == 2
  assert video in capsys.readouterr().err
  assert ev.main([video, '--workdir', workdir, '--size', '50x70', '--no-progress']) == 2
  assert 'nearest: 64x64' in capsys.readouterr().err
