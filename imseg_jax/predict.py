"""Prediction: the jitted predict function, detections at a frame's size, COCO-format results.

- `make_predict_fn(model, cfg)`: network, post-processing of every head and masks at the input
  resolution in one jitted function, compiled once per batch shape and cached per model and
  config, so periodic validation and repeated predictors reuse its compilation.
- `to_original`: one image's detections mapped back to its original size.
- `Predictor`: a model run on single frames of any size (the notebooks and `infer` use it).
- `coco_results` / `fused_results`: detections as COCO results (RLE masks), with the head
  fusion's cross-references for the two-head models.

Evaluation (`evaluate.py`) and inference (`infer.py`) both build on this module.
"""

from __future__ import annotations

import functools
import json

import cv2
import jax
import ml_collections
import numpy as np

from imseg_jax import anchors as anchors_lib
from imseg_jax import postprocess
from imseg_jax.data import augment as augment_lib
from imseg_jax.data import format as fmt
from imseg_jax.data import inputs
from imseg_jax.errors import UserError
from imseg_jax.models import layers


def make_predict_fn(model, cfg):
  """Jitted `(variables, image [B, H, W, 3], motion [B, H, W, c] | None) -> outputs`.

  Outputs: `prototypes` [B, Hp, Wp, K] and, per head in `cfg.model.heads`, the detections of
  `postprocess.detect`: `boxes` [B, D, 4] normalised corner, `scores`, `classes`, `coeffs`,
  `valid`, and `masks` float [B, D, Hp, Wp], the soft masks cropped to their boxes at prototype
  resolution. As in YOLACT they are resized straight to each frame's own size and only then
  thresholded (`to_original`), never binarised at the input size first and stretched again.
  Shapes are fixed, so it compiles once per batch size;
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

  def predict(variables, image, motion):
    out = model.apply(variables, image, motion, train=False)
    return {'prototypes': out['prototypes'], **detect_heads(out, anchors, eval_cfg, heads)}

  return jax.jit(predict, compiler_options=layers.compiler_options())


def detect_heads(out: dict, anchors, eval_cfg, heads) -> dict:
  """`postprocess.detect` of every head in `heads` on the network outputs `out` (the motion head
  class-agnostic): {head: detections with soft masks at prototype resolution}."""
  return {head: postprocess.detect(out[head], out['prototypes'], anchors, eval_cfg,
                                   class_agnostic=head == 'motion') for head in heads}


def to_original(head_dets: dict, index: int, original_hw: tuple[int, int],
                min_score: float = 0.0, mask_threshold: float = 0.5) -> dict:
  """One image's valid detections of one head mapped to its original size (NumPy).

  `head_dets` is a head's entry of the predict function's outputs (batch arrays, already on the
  host); returns `boxes` [D, 4] corner pixels, `scores` [D], `classes` [D], `coeffs` [D, K] and
  `masks` bool [D, H, W], sorted by score: the soft prototype-resolution masks resized
  bilinearly (half-pixel centres, as YOLACT's interpolation) to H x W, then thresholded at
  `mask_threshold` (`eval.mask_threshold`).
  """
  h, w = original_hw
  scores = np.asarray(head_dets['scores'][index])
  keep = np.flatnonzero(np.asarray(head_dets['valid'][index]) & (scores >= min_score))
  keep = keep[np.argsort(-scores[keep], kind='stable')]
  boxes = np.asarray(head_dets['boxes'][index])[keep] * np.array([w, h, w, h], np.float32)
  boxes = np.clip(boxes, 0, np.array([w, h, w, h], np.float32))
  masks = resize_soft_masks(np.asarray(head_dets['masks'][index], np.float32)[keep], (h, w))
  return {
      'boxes': boxes.astype(np.float32),
      'scores': scores[keep].astype(np.float32),
      'classes': np.asarray(head_dets['classes'][index])[keep].astype(np.int32),
      'coeffs': np.asarray(head_dets['coeffs'][index])[keep].astype(np.float32),
      'masks': masks > mask_threshold,
  }


def resize_soft_masks(masks: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
  """Bilinear resize (half-pixel centres, no antialiasing) of soft masks [D, h, w] to [D, H, W]."""
  h, w = out_hw
  if not len(masks):
    return np.zeros((0, h, w), np.float32)
  if masks.shape[1:] == (h, w):
    return masks
  # cv2 resizes up to 512 channels in one call: the detections become the channels.
  chunks = np.array_split(masks, -(-len(masks) // 512))
  out = [cv2.resize(np.ascontiguousarray(c.transpose(1, 2, 0)), (w, h),
                    interpolation=cv2.INTER_LINEAR).reshape(h, w, -1) for c in chunks]
  return np.concatenate(out, axis=-1).transpose(2, 0, 1)


class Predictor:
  """Runs a model on single frames of any size: `predictor(frame_rgb, motion_input)`.

  `motion_input` is the flow [H, W, 2] in the frame's pixels for RGB+OF models, the paired frame
  (RGB uint8 [H, W, 3]) for RGB+RGB models and ignored for RGB-only ones. Frames are resized to
  the model's input size and the detections mapped back to the frame's size.
  """

  def __init__(self, cfg, model, variables, predict_fn=None):
    """`predict_fn(variables, image, motion)` defaults to `make_predict_fn(model, cfg)`; an
    exported file's runner (`export.ExportedPredictor`) takes its place."""
    self.cfg = cfg
    self.model = model
    self.variables = variables
    self.heads = tuple(cfg.model.heads)
    self.input_hw = (int(cfg.data.height), int(cfg.data.width))
    self.motion_mode = cfg.model.motion_mode
    self.class_names = tuple(cfg.data.categories)
    self.predict_fn = predict_fn or make_predict_fn(model, cfg)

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
    x = inputs.model_inputs(augment_lib.resize_sample(raw, self.input_hw), self.cfg.data,
                            self.motion_mode)
    return x['image'][None], x['motion'][None] if 'motion' in x else None

  def __call__(self, frame_rgb: np.ndarray, motion_input=None, min_score: float = 0.0) -> dict:
    """Detections per head (see `to_original`) and the frame's `prototypes` [Hp, Wp, K]."""
    image, motion = self.prepare(frame_rgb, motion_input)
    out = jax.device_get(self.predict_fn(self.variables, image, motion))
    original_hw = np.shape(frame_rgb)[:2]
    threshold = float(self.cfg.eval.mask_threshold)
    dets = {head: to_original(out[head], 0, original_hw, min_score, threshold)
            for head in self.heads}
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
  return [fmt.mask_to_rle(mask) for mask in masks]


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
