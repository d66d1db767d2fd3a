"""Inference on image pairs, frame directories and videos: overlays, fused labels and COCO JSON.

  python -m imseg_jax.infer [--workdir DIR] --input INPUT --output OUTPUT [--flow dis-medium]
      [--flow-dir DIR] [--score 0.3] [--show-flow] [--checkpoint STEP] [--size HxW|auto]
      [--prototypes --instance I]
  python -m imseg_jax.infer --model PATH.onnx|PATH.stablehlo [--runtime openvino] --input ...

INPUT is an image pair `frame.png,previous.png` (or the two paths as two arguments), a directory
of frames (sorted by name; each frame is paired with the previous one, the first with the next)
or a video file. OUTPUT is a directory of overlay PNGs, or a video if it ends in .mp4/.avi
(mp4v codec, the input's frame rate). Detections of both heads, fused, go to OUTPUT/detections.json
(or OUTPUT.json beside a video) in COCO results format with RLE masks. With `--prototypes` the
output is one PNG: the paper's prototype figure for detection `--instance` of the motion head.

The model runs through `predict.Predictor` (the same predict function as evaluation), or with
`--model` through `export.ExportedPredictor` (a file of `python -m imseg_jax.export`, no workdir);
this module reads the inputs, computes flow, draws and writes the outputs. With neither --workdir
nor --model it runs the embedded default model, trained once into the cache directory on first
use (`checkpoints.default_model_workdir`).

The network sees each frame resized to its training input size (the config's data.height x
data.width), or with `--size` to another one: the network is fully convolutional and the anchors
follow the input size, so a larger input keeps more of a large frame's detail. Sides must be
multiples of SIZE_MULTIPLE; `--size auto` picks one from the first frame (`auto_size`). An exported
file has a fixed input size, so with `--model` only that size is accepted.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import json
import os
import sys

import cv2
import numpy as np
import tqdm

from imseg_jax import config as config_lib
from imseg_jax import errors
from imseg_jax import export
from imseg_jax import head_fusion
from imseg_jax import viz
from imseg_jax.data import files
from imseg_jax.data import flow as flow_lib
from imseg_jax.errors import UserError
from imseg_jax.predict import fused_results
from imseg_jax.predict import Predictor

VIDEO_EXTENSIONS = ('.mp4', '.avi', '.mov', '.mkv', '.webm', '.m4v')
IMAGE_EXTENSIONS = ('.png', '.jpg', '.jpeg', '.bmp')
FLOW_CHOICES = ('dis-medium', 'dis-fast', 'dis-ultrafast', 'farneback', 'file')
# --size sides are multiples of the backbones' output stride (C5, and P5 of the FPN): P3..P5 then
# tile the input exactly, as at the training sizes of the synthetic configs (128x160, 64x64). Any
# size runs (every stride-2 layer maps n pixels to ceil(n / 2), as the anchors assume), but only
# these keep the feature cells and the anchor centres aligned as in training.
SIZE_MULTIPLE = 32
# --size auto: the longer side is this many times the training input's longer side (the frame's own
# if smaller). Not tuned on measurements: the default stays the training size.
AUTO_SCALE = 2


# ----------------------------------------------------------------------------- input size


def parse_size(text: str | None):
  """The value of `--size`: None (the training size), 'auto', or (height, width) from 'HxW' or
  'N' with sides multiples of SIZE_MULTIPLE; anything else is a UserError naming the nearest
  valid size."""
  if text is None or text == 'auto':
    return text
  try:
    height, width = config_lib.parse_size(text)
  except argparse.ArgumentTypeError:
    raise UserError(f'--size must be HxW, N or auto, got {text!r}') from None
  if height % SIZE_MULTIPLE or width % SIZE_MULTIPLE:
    raise UserError(f'--size {text}: both sides must be multiples of {SIZE_MULTIPLE} (the '
                    f'network\'s output stride); nearest: {_to_multiple(height)}x'
                    f'{_to_multiple(width)}')
  return height, width


def _to_multiple(side: float) -> int:
  """`side` rounded to the nearest multiple of SIZE_MULTIPLE (at least SIZE_MULTIPLE)."""
  return max(SIZE_MULTIPLE, int(side / SIZE_MULTIPLE + 0.5) * SIZE_MULTIPLE)


def auto_size(frame_hw: tuple[int, int], train_hw: tuple[int, int]) -> tuple[int, int]:
  """The `--size auto` input (height, width) for frames of `frame_hw`: the frame's aspect ratio,
  the longer side AUTO_SCALE times the training input's longer side or the frame's own if that is
  smaller (no upsampling), both sides rounded to multiples of SIZE_MULTIPLE."""
  scale = min(AUTO_SCALE * max(train_hw), max(frame_hw)) / max(frame_hw)
  return _to_multiple(frame_hw[0] * scale), _to_multiple(frame_hw[1] * scale)


def at_input_size(predictor: Predictor, size, frame_hw: tuple[int, int]) -> Predictor:
  """`predictor` with network input `size` (a `parse_size` value) for frames of `frame_hw`;
  `auto` prints the size it picks. An exported file's fixed size is the only one it accepts."""
  if size is None:
    return predictor
  if size == 'auto':
    hw = auto_size(frame_hw, predictor.input_hw)
    tqdm.tqdm.write(f'--size auto: model input {hw[0]}x{hw[1]} for {frame_hw[1]}x{frame_hw[0]} '
                    'frames')
  else:
    hw = tuple(size)
  if hw == predictor.input_hw:
    return predictor
  if isinstance(predictor, export.ExportedPredictor):
    raise UserError(f'--size {hw[0]}x{hw[1]}: this exported file takes {predictor.input_hw[0]}x'
                    f'{predictor.input_hw[1]} inputs (export the model again with --size)')
  return Predictor(export.at_size(predictor.cfg, *hw), predictor.model, predictor.variables)


# ----------------------------------------------------------------------------- inputs


def _is_video(path: str) -> bool:
  return os.path.splitext(path)[1].lower() in VIDEO_EXTENSIONS


def _stem(path: str) -> str:
  return os.path.splitext(os.path.basename(path))[0]


def _image_frames(items: list[tuple[str, str | None, bool]]):
  """Yields (name, frame, pair, pair_is_next) for (frame file, pair file, pair is next) items."""
  for frame_file, pair_file, is_next in items:
    pair = files.read_image(pair_file) if pair_file else None
    yield _stem(frame_file), files.read_image(frame_file), pair, is_next


def _paired(frames, gap: int):
  """Yields (index, frame, pair, pair_is_next) of an iterator of frames, in order: each frame
  with the one `gap` frames earlier; each of the first `gap` frames with the one `gap` frames
  later, or None when the stream is shorter. Holds at most 2 * gap + 1 frames."""
  frames = iter(frames)
  head = list(itertools.islice(frames, 2 * gap))      # every early frame's later pair is in it
  for i, frame in enumerate(head):
    if i >= gap:
      yield i, frame, head[i - gap], False
    else:
      yield i, frame, head[i + gap] if i + gap < len(head) else None, i + gap < len(head)
  earlier = collections.deque(head[-gap:], maxlen=gap)  # earlier[0]: the frame gap back
  count = len(head)
  del head
  for index, frame in enumerate(frames, count):
    yield index, frame, earlier[0], False
    earlier.append(frame)


def _video_frames(path: str, gap: int = 1):
  """Yields (name, frame, pair, pair_is_next) of a video's frames, paired as `_paired` does."""
  def decoded():
    capture = cv2.VideoCapture(path)
    try:
      ok, bgr = capture.read()
      if not ok:
        raise UserError(f'{path}: cannot read any frame (not a video OpenCV can decode)')
      while ok:
        yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        ok, bgr = capture.read()
    finally:
      capture.release()
  for index, frame, pair, is_next in _paired(decoded(), gap):
    yield f'frame_{index:06d}', frame, pair, is_next


def open_input(inputs: list[str], pair_gap: int = 1):
  """(frames iterator, number of frames or None, frames per second) of the command's INPUT.

  INPUT: `frame,pair` or [frame, pair] (a pair), one image, a directory of frames or a video.
  The frames of a directory or a video are paired with the frame `pair_gap` earlier (the first
  ones with the frame `pair_gap` later): a gap above 1 gives the flow of several frames, for
  footage whose objects move less per frame than the training scenes' (a high frame rate, slow
  or distant movers).
  """
  if not config_lib.is_int(pair_gap) or pair_gap < 1:
    raise UserError(f'--pair-gap must be an integer >= 1, got {pair_gap!r}')
  paths = [p for item in inputs for p in item.split(',') if p]
  if not paths or len(paths) > 2:
    raise UserError(f'--input takes a video, a directory, an image or an image pair, got {inputs}')
  for path in paths:
    if not os.path.exists(path):
      raise UserError(f'{path}: no such file or directory')
  if len(paths) == 2:
    return _image_frames([(paths[0], paths[1], False)]), 1, 10.0
  path = paths[0]
  if os.path.isdir(path):
    files = sorted(os.path.join(path, f) for f in os.listdir(path)
                   if f.lower().endswith(IMAGE_EXTENSIONS))
    if not files:
      raise UserError(f'{path}: no image files ({", ".join(IMAGE_EXTENSIONS)}) in the directory')
    items = [(files[i], None if pair is None else files[pair], is_next)
             for i, _, pair, is_next in _paired(range(len(files)), pair_gap)]
    return _image_frames(items), len(files), 10.0
  if _is_video(path):
    capture = cv2.VideoCapture(path)
    if not capture.isOpened():
      raise UserError(f'{path}: OpenCV cannot open the video')
    fps = capture.get(cv2.CAP_PROP_FPS) or 10.0
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    capture.release()
    return _video_frames(path, pair_gap), count, fps
  return _image_frames([(path, None, False)]), 1, 10.0


def frame_flow(frame: np.ndarray, pair: np.ndarray | None, pair_is_next: bool, name: str,
               method: str, flow_dir: str | None) -> np.ndarray:
  """Flow [H, W, 2] of a frame towards its previous frame, read from `flow_dir` or computed.

  A first frame paired with the next one gets the negated flow towards the next frame, the
  constant-velocity estimate of its flow towards the (missing) previous frame.
  """
  if method == 'file':
    if not flow_dir:
      raise UserError('--flow file needs --flow-dir with one <frame name>.flo or .png per frame')
    for ext in ('.flo', '.png'):
      path = os.path.join(flow_dir, name + ext)
      if os.path.isfile(path):
        flow = flow_lib.read_flow(path)
        if flow.shape[:2] != frame.shape[:2]:
          raise UserError(f'{path}: flow size {flow.shape[1]}x{flow.shape[0]} differs from the '
                          f'frame {frame.shape[1]}x{frame.shape[0]}')
        return flow
    raise UserError(f'{flow_dir}: no flow file {name}.flo or {name}.png')
  if pair is None:
    raise UserError(f'frame {name}: no paired frame to compute flow with (give frame,previous)')
  if pair.shape != frame.shape:
    raise UserError(f'frame {name} {frame.shape} and its pair {pair.shape} differ in size')
  flow = flow_lib.compute_flow(frame, pair, method)
  return -flow if pair_is_next else flow


class OverlayWriter:
  """Writes overlay frames to a directory of PNGs or to a video (by OUTPUT's extension)."""

  def __init__(self, output: str, fps: float):
    self.output = output
    self.is_video = _is_video(output)
    self.fps = fps
    self.video = None
    self.size = None
    self.count = 0
    if not self.is_video:
      os.makedirs(output, exist_ok=True)

  @property
  def json_path(self) -> str:
    if self.is_video:
      return os.path.splitext(self.output)[0] + '.json'
    return os.path.join(self.output, 'detections.json')

  def write(self, name: str, rgb: np.ndarray) -> None:
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if not self.is_video:
      files.write_image(os.path.join(self.output, f'{name}.png'), rgb)
    else:
      if self.video is None:
        parent = os.path.dirname(os.path.abspath(self.output))
        os.makedirs(parent, exist_ok=True)
        self.size = (bgr.shape[1], bgr.shape[0])
        fourcc = cv2.VideoWriter_fourcc(*('mp4v' if self.output.lower().endswith('.mp4')
                                          else 'MJPG'))
        self.video = cv2.VideoWriter(self.output, fourcc, self.fps, self.size)
        if not self.video.isOpened():
          raise UserError(f'{self.output}: OpenCV cannot write this video')
      if (bgr.shape[1], bgr.shape[0]) != self.size:
        bgr = cv2.resize(bgr, self.size, interpolation=cv2.INTER_AREA)
      self.video.write(bgr)
    self.count += 1

  def close(self) -> None:
    if self.video is not None:
      self.video.release()


def motion_input(predictor: Predictor, frame, pair, is_next, name, flow_method, flow_dir):
  """(the predictor's motion input, the flow when the model uses it)."""
  if predictor.motion_mode == 'rgb_of':
    flow = frame_flow(frame, pair, is_next, name, flow_method, flow_dir)
    return flow, flow
  if predictor.motion_mode == 'rgb_rgb':
    if pair is None:
      raise UserError(f'frame {name}: this RGB+RGB model needs the previous frame (give '
                      'frame,previous)')
    return pair, None
  return None, None


def run(predictor: Predictor, inputs: list[str], output: str, *, flow: str = 'dis-medium',
        flow_dir: str | None = None, score: float = 0.3, show_flow: bool = False,
        fuse_iou: float = 0.5, size=None, pair_gap: int = 1, progress: bool = True) -> dict:
  """Runs `predictor` over INPUT, writes the overlays and the detections JSON; returns a summary.

  Detections scoring below `score` are dropped; with both heads the frame's instances are fused
  (`head_fusion.fuse` at `fuse_iou`). `show_flow` puts the colour-coded flow beside each overlay.
  `size` is the network input (`parse_size`; 'auto' is picked from the first frame); `pair_gap`
  the frames between a frame and its pair (`open_input`).
  """
  frames, count, fps = open_input(inputs, pair_gap)
  writer = OverlayWriter(output, fps)
  names = predictor.class_names
  record = {'images': [], 'categories': {'motion': [{'id': 1, 'name': 'moving'}],
                                         'semantic': [{'id': i + 1, 'name': n}
                                                      for i, n in enumerate(names)]},
            'motion': [], 'semantic': []}
  next_id = 1
  try:
    for image_id, (name, frame, pair, is_next) in enumerate(
        tqdm.tqdm(frames, total=count, desc='infer', disable=not progress, dynamic_ncols=True)):
      if image_id == 0:
        predictor = at_input_size(predictor, size, frame.shape[:2])
      motion, used_flow = motion_input(predictor, frame, pair, is_next, name, flow, flow_dir)
      dets = predictor(frame, motion, min_score=score)
      fused = (head_fusion.fuse(dets['semantic'], dets['motion'], fuse_iou)
               if 'semantic' in dets and 'motion' in dets else None)
      picture = viz.overlay(frame, dets, names, fused)
      if show_flow:
        if used_flow is None:
          used_flow = frame_flow(frame, pair, is_next, name, flow, flow_dir)
        picture = np.concatenate([picture, flow_lib.flow_to_color(used_flow)], axis=1)
      writer.write(name, picture)
      h, w = frame.shape[:2]
      record['images'].append({'id': image_id, 'file_name': name, 'width': w, 'height': h})
      results = fused_results(dets, image_id, names, fused, next_id)
      for head, entries in results.items():
        record[head] += entries
        next_id += len(entries)
  finally:
    writer.close()
  with open(writer.json_path, 'w') as f:
    json.dump(record, f)
  return {'frames': writer.count, 'output': output, 'json': writer.json_path,
          'input_size': predictor.input_hw,
          'motion_detections': len(record['motion']),
          'semantic_detections': len(record['semantic'])}


def prototypes(predictor: Predictor, inputs: list[str], output: str, *, instance: int = 0,
               flow: str = 'dis-medium', flow_dir: str | None = None, score: float = 0.3,
               size=None, pair_gap: int = 1) -> str:
  """Writes the prototype figure (PNG) of motion detection `instance` on INPUT's first frame.

  The semantic coefficients shown are those of the semantic detection overlapping it most.
  """
  if 'motion' not in predictor.heads:
    raise UserError('--prototypes shows motion-head instances; this model has no motion head')
  frames, _, _ = open_input(inputs, pair_gap)
  name, frame, pair, is_next = next(iter(frames))
  predictor = at_input_size(predictor, size, frame.shape[:2])
  motion, _ = motion_input(predictor, frame, pair, is_next, name, flow, flow_dir)
  dets = predictor(frame, motion, min_score=score)
  found = len(dets['motion']['scores'])
  if not 0 <= instance < found:
    raise UserError(f'--instance {instance}: frame {name} has {found} motion detections scoring '
                    f'>= {score} (lower --score)')
  mask = dets['motion']['masks'][instance]
  semantic_coeffs = None
  if 'semantic' in dets and len(dets['semantic']['scores']):
    iou = head_fusion.mask_iou(mask[None], dets['semantic']['masks'])[0]
    if iou.max() > 0:
      semantic_coeffs = dets['semantic']['coeffs'][int(iou.argmax())]
  picture = viz.prototype_figure(
      frame, dets['prototypes'], dets['motion']['coeffs'][instance], semantic_coeffs, mask,
      dets['motion']['boxes'][instance], f'moving {dets["motion"]["scores"][instance]:.2f}')
  files.write_image(output, picture)
  return output


# ----------------------------------------------------------------------------- command line


def parse_args(argv):
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  export.add_model_arguments(parser)
  parser.add_argument('--input', required=True, nargs='+',
                      help='video, directory of frames, image, or frame,previous image pair')
  parser.add_argument('--output', required=True,
                      help='overlay directory, .mp4/.avi video, or .png with --prototypes')
  parser.add_argument('--flow', default='dis-medium', choices=FLOW_CHOICES,
                      help='how RGB+OF models get flow (default: OpenCV DIS medium)')
  parser.add_argument('--flow-dir', default=None, help='flow files <frame name>.flo|.png')
  parser.add_argument('--score', type=float, default=0.3, help='minimum detection score')
  parser.add_argument('--fuse-iou', type=float, default=0.5,
                      help='mask IoU at which a semantic instance counts as moving')
  parser.add_argument('--show-flow', action='store_true', help='colour-coded flow beside overlays')
  parser.add_argument('--size', default=None,
                      help=f'network input HxW, sides multiples of {SIZE_MULTIPLE}, or auto (the '
                      f'frame\'s aspect ratio, longer side {AUTO_SCALE}x the training input\'s); '
                      'default: the training size')
  add_pair_gap_argument(parser)
  parser.add_argument('--prototypes', action='store_true',
                      help='write the prototype figure of one instance instead of overlays')
  parser.add_argument('--instance', type=int, default=0,
                      help='motion detection shown by --prototypes (0 = highest score)')
  parser.add_argument('--no-progress', action='store_true', help='no progress bar')
  return parser.parse_args(argv)


def add_pair_gap_argument(parser: argparse.ArgumentParser) -> None:
  """`--pair-gap K` of `infer` and `evaluate_video` (`open_input`)."""
  parser.add_argument('--pair-gap', type=int, default=1, metavar='K',
                      help='pair each frame of a video or directory with the frame K earlier, '
                      'so the flow spans K frames: for footage whose objects move less per frame '
                      'than the training scenes\' (high frame rate, slow or distant movers); '
                      'default 1')


def check_output(output: str, prototype_figure: bool) -> None:
  """UserError unless OUTPUT's extension says what to write: a folder (no extension, or an
  existing folder), a video (VIDEO_EXTENSIONS), or with --prototypes a .png; anything else would
  silently become a folder of that name."""
  ext = os.path.splitext(output)[1].lower()
  if prototype_figure:
    if ext != '.png':
      raise UserError(f'{output}: --prototypes writes one PNG; give --output a .png file')
  elif ext and ext not in VIDEO_EXTENSIONS and not os.path.isdir(output):
    raise UserError(f'{output}: unknown output extension {ext!r}; give a folder (no extension) '
                    f'or a video ({", ".join(VIDEO_EXTENSIONS)})')


@errors.command
def main(argv=None) -> int:
  args = parse_args(sys.argv[1:] if argv is None else argv)
  check_output(args.output, args.prototypes)
  size = parse_size(args.size)
  predictor = export.load_predictor(args.workdir, args.checkpoint, args.model, args.runtime,
                                    not args.no_progress)
  if args.prototypes:
    path = prototypes(predictor, args.input, args.output, instance=args.instance,
                      flow=args.flow, flow_dir=args.flow_dir, score=args.score, size=size,
                      pair_gap=args.pair_gap)
    print(f'wrote {path}')
    return 0
  summary = run(predictor, args.input, args.output, flow=args.flow, flow_dir=args.flow_dir,
                score=args.score, show_flow=args.show_flow, fuse_iou=args.fuse_iou,
                size=size, pair_gap=args.pair_gap, progress=not args.no_progress)
  height, width = summary['input_size']
  print(f"wrote {summary['frames']} frames to {summary['output']} and {summary['json']} "
        f"({summary['motion_detections']} motion, {summary['semantic_detections']} semantic "
        f'detections; model input {height}x{width})')
  return 0


if __name__ == '__main__':
  sys.exit(main())
