"""Inference on image pairs, frame directories and videos: overlays, fused labels and COCO JSON.

  python -m imseg_jax.infer --workdir DIR --input INPUT --output OUTPUT [--flow dis-medium]
      [--flow-dir DIR] [--score 0.3] [--show-flow] [--checkpoint STEP] [--prototypes --instance I]

INPUT is an image pair `frame.png,previous.png` (or the two paths as two arguments), a directory
of frames (sorted by name; each frame is paired with the previous one, the first with the next)
or a video file. OUTPUT is a directory of overlay PNGs, or a video if it ends in .mp4/.avi
(mp4v codec, the input's frame rate). Detections of both heads, fused, go to OUTPUT/detections.json
(or OUTPUT.json beside a video) in COCO results format with RLE masks. With `--prototypes` the
output is one PNG: the paper's prototype figure for detection `--instance` of the motion head.

The predict function (network, post-processing and masks, jitted once for a batch shape) and the
mapping back to a frame's original size live here; `evaluate.py` and the notebooks use them.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys

import cv2
import jax
import ml_collections
import numpy as np

from imseg_jax import anchors as anchors_lib
from imseg_jax import fusion
from imseg_jax import masks as masks_lib
from imseg_jax import postprocess
from imseg_jax import viz
from imseg_jax.data import augment
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as format_lib
from imseg_jax.data import pipeline

VIDEO_EXTENSIONS = ('.mp4', '.avi', '.mov', '.mkv', '.webm', '.m4v')
IMAGE_EXTENSIONS = ('.png', '.jpg', '.jpeg', '.bmp')
FLOW_CHOICES = ('dis-medium', 'dis-fast', 'dis-ultrafast', 'farneback', 'file')


class UserError(ValueError):
  """Bad input (files, frames, options): the command reports it as one message, exit code 2."""


# ----------------------------------------------------------------------------- prediction


def make_predict_fn(model, cfg):
  """Jitted `(variables, image [B, H, W, 3], motion [B, H, W, c] | None) -> outputs`.

  Outputs: `prototypes` [B, Hp, Wp, K] and, per head in `cfg.model.heads`, the detections of
  `postprocess.detect` (`boxes` [B, D, 4] normalised corner, `scores`, `classes`, `coeffs`,
  `valid`) with `masks` bool [B, D, H, W]: its soft masks resized to the input resolution and
  thresholded at `eval.mask_threshold`. Shapes are fixed, so it compiles once per batch size;
  the function is cached per (model, input size, model and eval config), so periodic validation
  and repeated predictors reuse its compilation.
  """
  key = json.dumps({'height': int(cfg.data.height), 'width': int(cfg.data.width),
                    'model': cfg.model.to_dict(), 'eval': cfg.eval.to_dict()}, sort_keys=True,
                   default=list)
  return _cached_predict_fn(model, key)


@functools.lru_cache(maxsize=8)
def _cached_predict_fn(model, key: str):
  cfg = ml_collections.ConfigDict(json.loads(key))
  height, width = cfg.height, cfg.width
  anchors = anchors_lib.make_anchors(cfg.model, height, width)
  heads = tuple(cfg.model.heads)
  eval_cfg = cfg.eval
  one_image_masks = functools.partial(masks_lib.image_masks, out_hw=(height, width),
                                      threshold=float(cfg.eval.mask_threshold))

  def predict(variables, image, motion):
    out = model.apply(variables, image, motion, train=False)
    result = {'prototypes': out['prototypes']}
    for head in heads:
      dets = postprocess.detect(out[head], out['prototypes'], anchors, eval_cfg,
                                class_agnostic=head == 'motion')
      dets['masks'] = jax.vmap(one_image_masks)(dets['masks'])
      result[head] = dets
    return result

  return jax.jit(predict)


def to_original(head_dets: dict, index: int, original_hw: tuple[int, int],
                min_score: float = 0.0) -> dict:
  """One image's valid detections of one head mapped to its original size (NumPy).

  `head_dets` is a head's entry of the predict function's outputs (batch arrays, already on the
  host); returns `boxes` [D, 4] corner pixels, `scores` [D], `classes` [D], `coeffs` [D, K] and
  `masks` bool [D, H, W], sorted by score.
  """
  h, w = original_hw
  scores = np.asarray(head_dets['scores'][index])
  keep = np.flatnonzero(np.asarray(head_dets['valid'][index]) & (scores >= min_score))
  keep = keep[np.argsort(-scores[keep], kind='stable')]
  boxes = np.asarray(head_dets['boxes'][index])[keep] * np.array([w, h, w, h], np.float32)
  boxes = np.clip(boxes, 0, np.array([w, h, w, h], np.float32))
  masks = np.asarray(head_dets['masks'][index], bool)[keep]          # [D, H_in, W_in]
  if masks.shape[1:] != (h, w):
    masks = augment.resize_binary_masks(masks, (h, w)).view(bool)
  return {
      'boxes': boxes.astype(np.float32),
      'scores': scores[keep].astype(np.float32),
      'classes': np.asarray(head_dets['classes'][index])[keep].astype(np.int32),
      'coeffs': np.asarray(head_dets['coeffs'][index])[keep].astype(np.float32),
      'masks': masks,
  }


class Predictor:
  """Runs a model on single frames of any size: `predictor(frame_rgb, motion_input)`.

  `motion_input` is the flow [H, W, 2] in the frame's pixels for RGB+OF models, the paired frame
  (RGB uint8 [H, W, 3]) for RGB+RGB models and ignored for RGB-only ones. Frames are resized to
  the model's input size and the detections mapped back to the frame's size.
  """

  def __init__(self, cfg, model, variables):
    self.cfg = cfg
    self.model = model
    self.variables = variables
    self.heads = tuple(cfg.model.heads)
    self.input_hw = (int(cfg.data.height), int(cfg.data.width))
    self.motion_mode = cfg.model.motion_mode
    self.class_names = tuple(cfg.data.categories)
    self.predict_fn = make_predict_fn(model, cfg)

  def prepare(self, frame_rgb: np.ndarray, motion_input=None):
    """Model inputs of one frame, resized as the evaluation pipeline resizes them.

    Returns image [1, H, W, 3] and motion [1, H, W, c] (None for RGB-only models).
    """
    frame_rgb = _check_rgb(frame_rgb, 'frame')
    raw = {'image': frame_rgb, 'boxes': np.zeros((0, 4), np.float32),
           'masks': np.zeros((0,) + frame_rgb.shape[:2], np.uint8)}
    if self.motion_mode == 'rgb_of':
      flow = None if motion_input is None else np.asarray(motion_input, np.float32)
      if flow is None or flow.shape != frame_rgb.shape[:2] + (2,):
        got = 'nothing' if flow is None else f'shape {flow.shape}'
        raise UserError(f'this RGB+OF model needs a flow field of the frame\'s size '
                        f'{frame_rgb.shape[:2] + (2,)} as motion input, got {got}')
      raw['flow'] = flow
    elif self.motion_mode == 'rgb_rgb':
      if motion_input is None:
        raise UserError('this RGB+RGB model needs the paired (previous) frame as motion input')
      raw['pair'] = _check_rgb(motion_input, 'paired frame')
      if raw['pair'].shape != frame_rgb.shape:
        raise UserError(f'paired frame {raw["pair"].shape} and frame {frame_rgb.shape} differ')
    s = augment.resize_sample(raw, self.input_hw)
    image = pipeline.normalize_image(s['image'])[None]
    if self.motion_mode == 'rgb_of':
      return image, (s['flow'] / np.float32(self.cfg.data.flow_scale))[None].astype(np.float32)
    if self.motion_mode == 'rgb_rgb':
      return image, pipeline.normalize_image(s['pair'])[None]
    return image, None

  def __call__(self, frame_rgb: np.ndarray, motion_input=None, min_score: float = 0.0) -> dict:
    """Detections per head (see `to_original`) and the frame's `prototypes` [Hp, Wp, K]."""
    image, motion = self.prepare(frame_rgb, motion_input)
    out = jax.device_get(self.predict_fn(self.variables, image, motion))
    original_hw = np.shape(frame_rgb)[:2]
    dets = {head: to_original(out[head], 0, original_hw, min_score) for head in self.heads}
    dets['prototypes'] = np.asarray(out['prototypes'][0])
    return dets


def _check_rgb(array, what: str) -> np.ndarray:
  array = np.asarray(array)
  if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
    raise UserError(f'{what} must be RGB uint8 [H, W, 3], got {array.dtype} {array.shape}')
  return array


# ----------------------------------------------------------------------------- COCO results


def encode_masks(masks: np.ndarray) -> list[dict]:
  """COCO compressed RLEs (counts as str) of binary masks [D, H, W]."""
  return [format_lib.mask_to_rle(mask) for mask in masks]


def coco_results(dets: dict, image_id: int, category_ids, rles: list[dict] | None = None
                 ) -> list[dict]:
  """One head's detections of one image as COCO results (bbox from the predicted box, RLE mask).

  `category_ids[label - 1]` is the category id of label `label`.
  """
  rles = encode_masks(dets['masks']) if rles is None else rles
  results = []
  for box, score, label, rle in zip(dets['boxes'], dets['scores'], dets['classes'], rles):
    x1, y1, x2, y2 = (float(v) for v in box)
    results.append({'image_id': int(image_id), 'category_id': int(category_ids[label - 1]),
                    'bbox': [x1, y1, x2 - x1, y2 - y1], 'score': float(score),
                    'segmentation': rle})
  return results


def fused_results(dets: dict, image_id: int, class_names, fused: dict | None, first_id: int
                  ) -> dict:
  """COCO results of both heads of one frame with ids and the fusion's cross-references.

  Semantic entries get `label` ("car (moving)"), `moving`, `motion_iou` and `motion_id`; motion
  entries get `label` ("moving" or "unknown (moving)"), `unknown` and `semantic_id` (-1: none).
  """
  out = {}
  next_id = first_id
  for head in ('motion', 'semantic'):
    if head in dets:
      category_ids = [1] if head == 'motion' else range(1, len(class_names) + 1)
      out[head] = coco_results(dets[head], image_id, category_ids)
      for r in out[head]:
        r['id'] = next_id
        next_id += 1
  for i, r in enumerate(out.get('semantic', [])):
    r['label'] = class_names[r['category_id'] - 1]
    if fused is not None:
      j = int(fused['semantic_motion_index'][i])
      r['moving'] = bool(fused['semantic_moving'][i])
      r['motion_iou'] = float(fused['semantic_motion_iou'][i])
      r['motion_id'] = out['motion'][j]['id'] if r['moving'] else -1
      r['label'] += ' (moving)' if r['moving'] else ' (static)'
  for j, r in enumerate(out.get('motion', [])):
    r['label'] = 'moving'
    if fused is not None:
      i = int(fused['motion_semantic_index'][j])
      r['unknown'] = bool(fused['motion_unknown'][j])
      r['semantic_id'] = out['semantic'][i]['id'] if i >= 0 else -1
      r['label'] = 'unknown (moving)' if r['unknown'] else class_names[
          out['semantic'][i]['category_id'] - 1] + ' (moving)'
  return out


# ----------------------------------------------------------------------------- inputs


def _is_video(path: str) -> bool:
  return os.path.splitext(path)[1].lower() in VIDEO_EXTENSIONS


def _stem(path: str) -> str:
  return os.path.splitext(os.path.basename(path))[0]


def _image_frames(items: list[tuple[str, str | None, bool]]):
  """Yields (name, frame, pair, pair_is_next) for (frame file, pair file, pair is next) items."""
  for frame_file, pair_file, is_next in items:
    pair = format_lib.read_image(pair_file) if pair_file else None
    yield _stem(frame_file), format_lib.read_image(frame_file), pair, is_next


def _video_frames(path: str):
  """Yields (name, frame, pair, pair_is_next): each frame with the previous, the first the next."""
  capture = cv2.VideoCapture(path)
  try:
    ok, bgr = capture.read()
    if not ok:
      raise UserError(f'{path}: cannot read any frame (not a video OpenCV can decode)')
    current = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    ok, bgr = capture.read()
    following = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if ok else None
    yield 'frame_000000', current, following, following is not None
    index = 1
    while following is not None:
      previous, current = current, following
      ok, bgr = capture.read()
      following = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if ok else None
      yield f'frame_{index:06d}', current, previous, False
      index += 1
  finally:
    capture.release()


def open_input(inputs: list[str]):
  """(frames iterator, number of frames or None, frames per second) of the command's INPUT.

  INPUT: `frame,pair` or [frame, pair] (a pair), one image, a directory of frames or a video.
  """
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
    items = [(f, files[i - 1], False) for i, f in enumerate(files) if i]
    items.insert(0, (files[0], files[1] if len(files) > 1 else None, len(files) > 1))
    return _image_frames(items), len(files), 10.0
  if _is_video(path):
    capture = cv2.VideoCapture(path)
    if not capture.isOpened():
      raise UserError(f'{path}: OpenCV cannot open the video')
    fps = capture.get(cv2.CAP_PROP_FPS) or 10.0
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    capture.release()
    return _video_frames(path), count, fps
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
      format_lib.write_image(os.path.join(self.output, f'{name}.png'), rgb)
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


def _motion_input(predictor: Predictor, frame, pair, is_next, name, flow_method, flow_dir):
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
        fuse_iou: float = 0.5, progress: bool = True) -> dict:
  """Runs `predictor` over INPUT, writes the overlays and the detections JSON; returns a summary.

  Detections scoring below `score` are dropped; with both heads the frame's instances are fused
  (`fusion.fuse` at `fuse_iou`). `show_flow` puts the colour-coded flow beside each overlay.
  """
  import tqdm
  frames, count, fps = open_input(inputs)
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
      motion, used_flow = _motion_input(predictor, frame, pair, is_next, name, flow, flow_dir)
      dets = predictor(frame, motion, min_score=score)
      fused = (fusion.fuse(dets['semantic'], dets['motion'], fuse_iou)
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
          'motion_detections': len(record['motion']),
          'semantic_detections': len(record['semantic'])}


def prototypes(predictor: Predictor, inputs: list[str], output: str, *, instance: int = 0,
               flow: str = 'dis-medium', flow_dir: str | None = None, score: float = 0.3) -> str:
  """Writes the prototype figure (PNG) of motion detection `instance` on INPUT's first frame.

  The semantic coefficients shown are those of the semantic detection overlapping it most.
  """
  if 'motion' not in predictor.heads:
    raise UserError('--prototypes shows motion-head instances; this model has no motion head')
  frames, _, _ = open_input(inputs)
  name, frame, pair, is_next = next(iter(frames))
  motion, _ = _motion_input(predictor, frame, pair, is_next, name, flow, flow_dir)
  dets = predictor(frame, motion, min_score=score)
  found = len(dets['motion']['scores'])
  if not 0 <= instance < found:
    raise UserError(f'--instance {instance}: frame {name} has {found} motion detections scoring '
                    f'>= {score} (lower --score)')
  mask = dets['motion']['masks'][instance]
  semantic_coeffs = None
  if 'semantic' in dets and len(dets['semantic']['scores']):
    iou = fusion.mask_iou(mask[None], dets['semantic']['masks'])[0]
    if iou.max() > 0:
      semantic_coeffs = dets['semantic']['coeffs'][int(iou.argmax())]
  picture = viz.prototype_figure(
      frame, dets['prototypes'], dets['motion']['coeffs'][instance], semantic_coeffs, mask,
      dets['motion']['boxes'][instance], f'moving {dets["motion"]["scores"][instance]:.2f}')
  format_lib.write_image(output, picture)
  return output


# ----------------------------------------------------------------------------- command line


def parse_args(argv):
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  parser.add_argument('--workdir', required=True,
                      help='training workdir (config.json, checkpoints)')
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
  parser.add_argument('--checkpoint', type=int, default=None, help='step (default: the latest)')
  parser.add_argument('--prototypes', action='store_true',
                      help='write the prototype figure of one instance instead of overlays')
  parser.add_argument('--instance', type=int, default=0,
                      help='motion detection shown by --prototypes (0 = highest score)')
  parser.add_argument('--no-progress', action='store_true', help='no progress bar')
  return parser.parse_args(argv)


def main(argv=None) -> int:
  from imseg_jax import trainer
  args = parse_args(sys.argv[1:] if argv is None else argv)
  try:
    cfg, model, variables = trainer.load_for_inference(args.workdir, args.checkpoint)
    predictor = Predictor(cfg, model, variables)
    if args.prototypes:
      path = prototypes(predictor, args.input, args.output, instance=args.instance,
                        flow=args.flow, flow_dir=args.flow_dir, score=args.score)
      print(f'wrote {path}')
      return 0
    summary = run(predictor, args.input, args.output, flow=args.flow, flow_dir=args.flow_dir,
                  score=args.score, show_flow=args.show_flow, fuse_iou=args.fuse_iou,
                  progress=not args.no_progress)
  except (UserError, FileNotFoundError, ValueError, format_lib.DataError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(f"wrote {summary['frames']} frames to {summary['output']} and {summary['json']} "
        f"({summary['motion_detections']} motion, {summary['semantic_detections']} semantic "
        'detections)')
  return 0


if __name__ == '__main__':
  sys.exit(main())
