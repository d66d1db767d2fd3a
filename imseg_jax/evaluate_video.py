"""A real-footage check without labels: moving-object masks on a fixed-camera video scored against
a pseudo ground truth from background subtraction, beside a thresholded-flow baseline.

  python -m imseg_jax.evaluate_video VIDEO [--workdir DIR [--checkpoint STEP] | --model FILE
      [--runtime R]] [--start K] [--frames N] [--score S] [--out DIR] [--flow dis-medium]
      [--diff-threshold 30] [--flow-threshold 1.0] [--min-area 0.001] [--overlays 4]
      [--size HxW|auto] [--no-progress]

The pseudo ground truth ASSUMES A FIXED CAMERA (a moving camera makes the whole frame differ from
the median background; nothing here detects that, the numbers are then meaningless):

- background: the per-pixel temporal median of the evaluated frames (at most `MEDIAN_FRAMES` of
  them, evenly spaced): a pixel shows the background in most frames when movers pass it in fewer
  than half of them;
- per frame: the per-channel maximum of |frame - background| above `--diff-threshold`, cleaned by
  a morphological opening (speckle: compression and sensor noise) then a closing (holes where a
  mover's colour matches the background), split into 8-connected components; components of at
  least `--min-area` (a share of the frame) are the pseudo instances, their union the moving
  pixels.

Two predictors are scored against it on the same frames:

- the flow baseline: OpenCV flow (`--flow`, the default of `imseg_jax.infer`) of each frame towards
  its previous one, computed as inference computes it (`infer.frame_flow`), its magnitude above
  `--flow-threshold` pixels, cleaned and split exactly as the pseudo ground truth;
- the model: its motion head's masks scoring >= `--score` (default: the config's
  `eval.moving_score`, the threshold of the pixel moving IoU of `imseg_jax.evaluate`, so the two
  commands' pixel numbers mean the same); the union for pixels, the masks as instances.

Metrics of each: pixel moving IoU (one confusion matrix over every pixel of every frame,
`evaluate.confusion_update` / `confusion_iou`, 0..100), instance recall (the share of pseudo
instances some predicted instance overlaps with mask IoU >= `MATCH_IOU`, 0..100) and the false
instance rate (the share of predicted instances that overlap no pseudo instance at that IoU).
Beside them, the share of pseudo instances that a mask at the model's mask resolution (its
prototypes' at the input size, `mask_ceiling`) can match at all: about the best instance recall
any model gets at that input size.
The command prints a Markdown table and writes OUT/video_metrics.json and a few overlay PNGs
(frame | pseudo ground truth | baseline | model). See docs/real_footage.md.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys

import cv2
import numpy as np
import tqdm

from imseg_jax import errors
from imseg_jax import export
from imseg_jax import head_fusion
from imseg_jax import infer
from imseg_jax import viz
from imseg_jax.data import files
from imseg_jax.data import flow as flow_lib
from imseg_jax.errors import UserError
from imseg_jax.evaluate import confusion_iou
from imseg_jax.evaluate import confusion_update
from imseg_jax.models import yolact
from imseg_jax.predict import Predictor

# Pseudo ground truth and baseline thresholds (options of the command; the reasons are here).
DIFF_THRESHOLD = 30          # of 255, per-channel max: above MJPEG/H.264 block noise and sensor
                             # noise (a few levels), below a person's contrast with pavement
FLOW_THRESHOLD = 1.0         # pixels per frame: DIS on a static textured scene stays well under
                             # it; a walker a few hundred pixels from the camera moves 1-3 px
MIN_AREA = 0.001             # share of the frame: smaller components are noise, not an object
OPEN_KERNEL = 3              # pixels: removes isolated noise pixels, keeps thin limbs
CLOSE_KERNEL = 7             # pixels: fills holes where a mover looks like the background
MEDIAN_FRAMES = 50           # frames in the median: bounds its memory and time on long runs
MIN_FRAMES = 10              # a median of fewer frames keeps too much of a slow mover
MATCH_IOU = 0.5              # mask IoU at which a predicted instance finds a pseudo instance
DEFAULT_FRAMES = 100
NUM_OVERLAYS = 4
METHODS = ('baseline', 'model')
FLOW_CHOICES = tuple(m for m in infer.FLOW_CHOICES if m != 'file')


# ----------------------------------------------------------------------------- frames


def read_frames(video: str, start: int = 0, frames: int = DEFAULT_FRAMES, progress: bool = False,
                pair_gap: int = 1) -> tuple[list[str], list[np.ndarray], list[tuple]]:
  """(names, RGB frames, (pair, pair_is_next) of each) of frames start..start+frames-1 of a video.

  Frames and pairs come from `infer.open_input`, the decoder and pairing of inference: each frame
  is paired with the one `pair_gap` frames earlier, the video's first frames with the ones
  `pair_gap` later (the pairs are the same arrays as the frames, so keeping them costs no memory
  beyond the first frames' pairs).
  """
  if not os.path.isfile(video):
    raise UserError(f'{video}: no such file')
  if not infer._is_video(video):                        # pylint: disable=protected-access
    raise UserError(f'{video}: not a video file ({", ".join(infer.VIDEO_EXTENSIONS)})')
  if start < 0 or frames < MIN_FRAMES:
    raise UserError(f'{video}: --start must be >= 0 and --frames >= {MIN_FRAMES} (the median '
                    f'background needs them), got --start {start} --frames {frames}')
  iterator, count, _ = infer.open_input([video], pair_gap)
  total = frames if count is None else max(0, min(frames, count - start))
  names, rgb, pairs = [], [], []
  for name, frame, pair, is_next in tqdm.tqdm(
      itertools.islice(iterator, start, start + frames), total=total, desc='read',
      disable=not progress, dynamic_ncols=True):
    names.append(name)
    rgb.append(frame)
    pairs.append((pair, is_next))
  if len(rgb) < MIN_FRAMES:
    raise UserError(f'{video}: only {len(rgb)} frames from frame {start} (need at least '
                    f'{MIN_FRAMES} for the median background)')
  return names, rgb, pairs


# ----------------------------------------------------------------------------- pseudo instances


def median_background(frames: list[np.ndarray], max_frames: int = MEDIAN_FRAMES) -> np.ndarray:
  """The per-pixel temporal median (uint8 [H, W, 3]) of at most `max_frames` evenly spaced
  frames: the fixed camera's background wherever movers cover a pixel in under half of them."""
  picks = np.unique(np.linspace(0, len(frames) - 1, min(len(frames), max_frames)).round())
  stack = np.stack([frames[int(i)] for i in picks])
  return np.round(np.median(stack, axis=0)).astype(np.uint8)


def clean_instances(moving: np.ndarray, min_area: float = MIN_AREA,
                    open_kernel: int = OPEN_KERNEL, close_kernel: int = CLOSE_KERNEL
                    ) -> np.ndarray:
  """Instances (bool [N, H, W]) of a raw moving mask: opened, closed, then its 8-connected
  components of at least `min_area` of the frame, largest first."""
  mask = np.asarray(moving, np.uint8)
  h, w = mask.shape
  for op, size in ((cv2.MORPH_OPEN, open_kernel), (cv2.MORPH_CLOSE, close_kernel)):
    if size > 1:
      mask = cv2.morphologyEx(mask, op, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
  count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
  areas = stats[1:count, cv2.CC_STAT_AREA]
  keep = 1 + np.flatnonzero(areas >= min_area * h * w)
  keep = keep[np.argsort(-areas[keep - 1], kind='stable')]
  return labels[None] == keep[:, None, None] if len(keep) else np.zeros((0, h, w), bool)


def pseudo_instances(frame: np.ndarray, background: np.ndarray,
                     threshold: float = DIFF_THRESHOLD, **clean) -> np.ndarray:
  """Pseudo ground-truth instances of a frame: the per-channel max of |frame - background| above
  `threshold`, cleaned by `clean_instances` (its keyword options)."""
  diff = np.abs(frame.astype(np.int16) - background.astype(np.int16)).max(-1)
  return clean_instances(diff > threshold, **clean)


def flow_instances(flow: np.ndarray, threshold: float = FLOW_THRESHOLD, **clean) -> np.ndarray:
  """The baseline's instances: flow magnitude above `threshold` pixels, cleaned as the pseudo
  ground truth."""
  return clean_instances(np.linalg.norm(flow, axis=-1) > threshold, **clean)


def mask_ceiling(instances: np.ndarray, mask_hw: tuple[int, int]) -> np.ndarray:
  """The mask IoU (float32 [N]) of each instance (bool [N, H, W]) with itself drawn at `mask_hw`:
  averaged down to that resolution, upsampled back bilinearly and thresholded at 0.5, as the
  model draws its masks at its prototypes' resolution and upsamples them to the frame. One below
  `MATCH_IOU` is too thin or small for masks of that resolution: the share at or above it is
  about the best instance recall a model with that mask resolution gets."""
  out = np.zeros(len(instances), np.float32)
  for i, mask in enumerate(np.asarray(instances, bool)):
    small = cv2.resize(mask.astype(np.float32), (mask_hw[1], mask_hw[0]),
                       interpolation=cv2.INTER_AREA)
    back = cv2.resize(small, (mask.shape[1], mask.shape[0]), interpolation=cv2.INTER_LINEAR) > 0.5
    out[i] = (back & mask).sum() / max((back | mask).sum(), 1)
  return out


# ----------------------------------------------------------------------------- scoring


class Score:
  """One predictor's pixel confusion and instance counts over the frames of a video."""

  def __init__(self):
    self.confusion = np.zeros((2, 2), np.int64)
    self.gt_instances = self.gt_matched = self.predicted = self.false = 0

  def add(self, gt: np.ndarray, pred: np.ndarray) -> None:
    """Adds one frame: pseudo instances `gt` [G, H, W] and predicted instances `pred` [P, H, W]."""
    gt, pred = np.asarray(gt, bool), np.asarray(pred, bool)
    confusion_update(self.confusion, gt.any(0), pred.any(0))
    iou = (head_fusion.mask_iou(gt, pred) if len(gt) and len(pred)
           else np.zeros((len(gt), len(pred)), np.float32))
    self.gt_instances += len(gt)
    self.gt_matched += int((iou.max(1) >= MATCH_IOU).sum()) if len(pred) else 0
    self.predicted += len(pred)
    self.false += int((iou.max(0) < MATCH_IOU).sum()) if len(gt) else len(pred)

  def metrics(self) -> dict:
    """Pixel IoUs (0..100), instance recall and false instance rate (0..100, None when there is
    nothing to count) and the counts behind them."""
    return {'pixel': {**confusion_iou(self.confusion), 'confusion': self.confusion.tolist()},
            'instance_recall': (100.0 * self.gt_matched / self.gt_instances
                                if self.gt_instances else None),
            'false_instance_rate': 100.0 * self.false / self.predicted if self.predicted else None,
            'pseudo_instances': self.gt_instances, 'matched': self.gt_matched,
            'predicted_instances': self.predicted, 'false_instances': self.false}


def model_instances(predictor: Predictor, frame, pair, is_next, name, flow, flow_method,
                    score: float) -> np.ndarray:
  """The model's motion masks scoring >= `score` (bool [D, H, W]); `flow` is the frame's flow
  (reused for RGB+OF models, so the baseline and the model see the same field)."""
  if predictor.motion_mode == 'rgb_of':
    motion = flow
  else:
    motion, _ = infer.motion_input(predictor, frame, pair, is_next, name, flow_method, None)
  return predictor(frame, motion, min_score=score)['motion']['masks']


# ----------------------------------------------------------------------------- pictures


def _panel(frame: np.ndarray, instances: np.ndarray, title: str) -> np.ndarray:
  """The frame with each instance filled in its own colour and outlined, titled."""
  image = frame.astype(np.float32)
  for i, mask in enumerate(np.asarray(instances, bool)):
    image[mask] = 0.5 * image[mask] + 0.5 * np.array(viz.class_color(i + 1), np.float32)
  image = image.astype(np.uint8)
  for i, mask in enumerate(np.asarray(instances, bool)):
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(image, contours, -1, viz.class_color(i + 1), 1)
  h, w = image.shape[:2]
  viz.put_label(image, title, 0, 0, (40, 40, 40), max(0.3, min(h, w) / 900), below=True)
  return image


def overlay_picture(frame, gt, baseline, model) -> np.ndarray:
  """frame | pseudo ground truth | baseline | model, side by side."""
  h, w = frame.shape[:2]
  scale = max(0.3, min(h, w) / 900)
  plain = frame.copy()
  viz.put_label(plain, 'frame', 0, 0, (40, 40, 40), scale, below=True)
  panels = [plain, _panel(frame, gt, f'pseudo GT ({len(gt)})'),
            _panel(frame, baseline, f'flow baseline ({len(baseline)})'),
            _panel(frame, model, f'model ({len(model)})')]
  return np.concatenate(panels, axis=1)


# ----------------------------------------------------------------------------- the check


def evaluate_video(predictor: Predictor, video: str, out: str | None = None, *, start: int = 0,
                   frames: int = DEFAULT_FRAMES, score: float | None = None,
                   flow: str = 'dis-medium', diff_threshold: float = DIFF_THRESHOLD,
                   flow_threshold: float = FLOW_THRESHOLD, min_area: float = MIN_AREA,
                   num_overlays: int = NUM_OVERLAYS, size=None, pair_gap: int = 1,
                   progress: bool = True) -> dict:
  """Scores the baseline and `predictor` against the pseudo ground truth of `video`'s frames
  start..start+frames-1; writes OUT/video_metrics.json and overlays when `out` is given. `size`
  is the network input (`infer.parse_size`: None for the training size, 'auto', or (h, w));
  `pair_gap` the frames between a frame and its pair, for the model's and the baseline's flow."""
  if 'motion' not in predictor.heads:
    raise UserError('evaluate_video scores the motion head; this model has none')
  flow_lib.check_method(flow)
  score = float(predictor.cfg.eval.moving_score if score is None else score)
  names, rgb, pairs = read_frames(video, start, frames, progress, pair_gap)
  predictor = infer.at_input_size(predictor, size, rgb[0].shape[:2])
  background = median_background(rgb)
  scores = {m: Score() for m in METHODS}
  mask_hw = yolact.prototype_shape(*predictor.input_hw,
                                   yolact.protonet_upsample(predictor.cfg.model))
  ceiling = []
  shown = (set(np.linspace(0, len(rgb) - 1, num_overlays).round().astype(int)) if num_overlays
           else set())
  overlays = []
  if out:
    os.makedirs(out, exist_ok=True)
  for i in tqdm.tqdm(range(len(rgb)), desc='evaluate_video', disable=not progress,
                     dynamic_ncols=True):
    frame, (pair, is_next), name = rgb[i], pairs[i], names[i]
    gt = pseudo_instances(frame, background, diff_threshold, min_area=min_area)
    ceiling.extend(mask_ceiling(gt, mask_hw))
    frame_flow = infer.frame_flow(frame, pair, is_next, name, flow, None)
    found = {'baseline': flow_instances(frame_flow, flow_threshold, min_area=min_area),
             'model': model_instances(predictor, frame, pair, is_next, name, frame_flow, flow,
                                      score)}
    for method in METHODS:
      scores[method].add(gt, found[method])
    if out and i in shown:
      path = os.path.join(out, f'overlay_{name}.png')
      files.write_image(path, overlay_picture(frame, gt, found['baseline'], found['model']))
      overlays.append(path)
  h, w = rgb[0].shape[:2]
  result = {
      'video': video, 'first_frame': names[0], 'frames': len(rgb), 'width': w, 'height': h,
      'assumes': 'fixed camera (pseudo ground truth = difference to the median background)',
      'settings': {'score': score, 'flow': flow, 'pair_gap': pair_gap,
                   'input_size': list(predictor.input_hw),
                   'diff_threshold': diff_threshold,
                   'flow_threshold': flow_threshold, 'min_area': min_area,
                   'open_kernel': OPEN_KERNEL, 'close_kernel': CLOSE_KERNEL,
                   'median_frames': min(len(rgb), MEDIAN_FRAMES), 'match_iou': MATCH_IOU},
      **{m: scores[m].metrics() for m in METHODS},
      'mask_resolution': list(mask_hw),
      'reachable_recall': (100.0 * float(np.mean(np.asarray(ceiling) >= MATCH_IOU))
                           if ceiling else None),
      'overlays': overlays,
  }
  if out:
    result['json'] = os.path.join(out, 'video_metrics.json')
    files.write_json(result['json'], result)
  return result


def format_table(result: dict) -> str:
  """The Markdown table of `evaluate_video`'s result."""
  def pct(v):
    return 'n/a' if v is None else f'{v:.1f}'
  rows = ['| method | moving IoU | instance recall @0.5 | false instance rate | instances |',
          '|---|---|---|---|---|']
  for method, label in (('baseline', f'flow > {result["settings"]["flow_threshold"]} px'),
                        ('model', f'model (score >= {result["settings"]["score"]})')):
    m = result[method]
    rows.append(f'| {label} | {pct(m["pixel"]["moving_iou"])} | {pct(m["instance_recall"])} | '
                f'{pct(m["false_instance_rate"])} | {m["predicted_instances"]} |')
  mask_h, mask_w = result['mask_resolution']
  return '\n'.join(rows) + (
      f'\n\n{result["frames"]} frames from {result["first_frame"]}, '
      f'{result["baseline"]["pseudo_instances"]} pseudo instances; at the model\'s mask '
      f'resolution ({mask_h}x{mask_w}) {pct(result["reachable_recall"])}% of them can reach mask '
      f'IoU {MATCH_IOU} (about the best instance recall at this input size)')


# ----------------------------------------------------------------------------- command line


def parse_args(argv):
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  parser.add_argument('video', help='a fixed-camera video (.avi, .mp4, ...)')
  export.add_model_arguments(parser)
  parser.add_argument('--start', type=int, default=0, help='first frame (0-based)')
  parser.add_argument('--frames', type=int, default=DEFAULT_FRAMES,
                      help=f'frames to evaluate (default {DEFAULT_FRAMES}, at least {MIN_FRAMES})')
  parser.add_argument('--score', type=float, default=None,
                      help="minimum motion score (default: the config's eval.moving_score)")
  parser.add_argument('--out', default=None, help='folder for video_metrics.json and overlays')
  parser.add_argument('--flow', default='dis-medium', choices=FLOW_CHOICES,
                      help='flow of the baseline and RGB+OF models (default: as infer)')
  parser.add_argument('--diff-threshold', type=float, default=DIFF_THRESHOLD,
                      help=f'pseudo GT: |frame - median| above this (0..255, default '
                      f'{DIFF_THRESHOLD})')
  parser.add_argument('--flow-threshold', type=float, default=FLOW_THRESHOLD,
                      help=f'baseline: flow magnitude above this (pixels, default '
                      f'{FLOW_THRESHOLD})')
  parser.add_argument('--min-area', type=float, default=MIN_AREA,
                      help=f'smallest instance, a share of the frame (default {MIN_AREA})')
  parser.add_argument('--overlays', type=int, default=NUM_OVERLAYS,
                      help=f'overlay PNGs written to --out (default {NUM_OVERLAYS})')
  parser.add_argument('--size', default=None,
                      help='network input HxW (multiples of 32) or auto, as infer; default: the '
                      'training size')
  infer.add_pair_gap_argument(parser)
  parser.add_argument('--no-progress', action='store_true', help='no progress bar')
  return parser.parse_args(argv)


@errors.command
def main(argv=None) -> int:
  args = parse_args(sys.argv[1:] if argv is None else argv)
  size = infer.parse_size(args.size)
  predictor = export.load_predictor(args.workdir, args.checkpoint, args.model, args.runtime,
                                    not args.no_progress)
  result = evaluate_video(predictor, args.video, args.out, start=args.start, frames=args.frames,
                          score=args.score, flow=args.flow, diff_threshold=args.diff_threshold,
                          flow_threshold=args.flow_threshold, min_area=args.min_area,
                          num_overlays=args.overlays, size=size, pair_gap=args.pair_gap,
                          progress=not args.no_progress)
  print(format_table(result))
  if args.out:
    print(f"wrote {result['json']} and {len(result['overlays'])} overlays")
  return 0


if __name__ == '__main__':
  sys.exit(main())
