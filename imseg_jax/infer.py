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
import json
import os
import sys

import cv2
import jax
import numpy as np
from pycocotools import mask as mask_util

from imseg_jax import anchors as anchors_lib
from imseg_jax import fusion
from imseg_jax import masks as masks_lib
from imseg_jax import postprocess
from imseg_jax import viz
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as format_lib
from imseg_jax.data import pipeline
from imseg_jax.models import yolact

VIDEO_EXTENSIONS = ('.mp4', '.avi', '.mov', '.mkv', '.webm', '.m4v')
IMAGE_EXTENSIONS = ('.png', '.jpg', '.jpeg', '.bmp')
FLOW_CHOICES = ('dis-medium', 'dis-fast', 'dis-ultrafast', 'farneback', 'file')


class UserError(Exception):
  """Bad input from the command line: reported as one message with exit code 2."""


# ----------------------------------------------------------------------------- prediction


def make_predict_fn(model, cfg):
  """Jitted `(variables, image [B, H, W, 3], motion [B, H, W, c] | None) -> outputs`.

  Outputs: `prototypes` [B, Hp, Wp, K] and, per head in `cfg.model.heads`, the detections of
  `postprocess.detect` (`boxes` [B, D, 4] normalised corner, `scores`, `classes`, `coeffs`,
  `valid`) plus `masks` bool [B, D, H, W] at input resolution. Shapes are fixed, so it compiles
  once per batch size.
  """
  height, width = int(cfg.data.height), int(cfg.data.width)
  anchors = anchors_lib.make_anchors(cfg.model, height, width)
  heads = tuple(cfg.model.heads)
  eval_cfg = cfg.eval
  threshold = float(cfg.eval.mask_threshold)

  def one_image_masks(prototypes, coeffs, boxes):
    return masks_lib.detection_masks(prototypes, coeffs, boxes, (height, width), threshold)

  def predict(variables, image, motion):
    out = model.apply(variables, image, motion, train=False)
    result = {'prototypes': out['prototypes']}
    for head in heads:
      dets = postprocess.detect(out[head], out['prototypes'], anchors, eval_cfg,
                                class_agnostic=head == 'motion')
      dets['masks'] = jax.vmap(one_image_masks)(out['prototypes'], dets['coeffs'], dets['boxes'])
      result[head] = dets
    return result

  return jax.jit(predict)


def resize_bool_masks(masks: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
  """Bilinear resize of binary masks [D, H, W] to [D, oh, ow], thresholded at one half."""
  masks = np.asarray(masks, bool)
  out_h, out_w = out_hw
  if masks.shape[1:] == (out_h, out_w):
    return masks
  out = np.zeros((masks.shape[0], out_h, out_w), bool)
  for start in range(0, masks.shape[0], 128):                    # OpenCV's channel limit
    chunk = np.ascontiguousarray(masks[start:start + 128].transpose(1, 2, 0)).astype(np.uint8)
    resized = cv2.resize(chunk * 255, (out_w, out_h), interpolation=cv2.INTER_LINEAR)
    out[start:start + 128] = resized.reshape(out_h, out_w, -1).transpose(2, 0, 1) >= 128
  return out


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
  return {
      'boxes': boxes.astype(np.float32),
      'scores': scores[keep].astype(np.float32),
      'classes': np.asarray(head_dets['classes'][index])[keep].astype(np.int32),
      'coeffs': np.asarray(head_dets['coeffs'][index])[keep].astype(np.float32),
      'masks': resize_bool_masks(np.asarray(head_dets['masks'][index])[keep], (h, w)),
  }


def resize_flow(flow: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
  """Resizes flow [H, W, 2] (pixels) to `out_hw`, scaling (dx, dy) with the image."""
  h, w = flow.shape[:2]
  out_h, out_w = out_hw
  if (h, w) == (out_h, out_w):
    return flow.astype(np.float32)
  resized = cv2.resize(flow.astype(np.float32), (out_w, out_h), interpolation=cv2.INTER_LINEAR)
  return resized * np.array([out_w / w, out_h / h], np.float32)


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
    """Model inputs of one frame: image [1, H, W, 3] and motion [1, H, W, c] or None."""
    h, w = self.input_hw
    frame_rgb = _check_rgb(frame_rgb, 'frame')
    image = pipeline.normalize_image(cv2.resize(frame_rgb, (w, h), interpolation=cv2.INTER_LINEAR))
    motion = None
    if self.motion_mode == 'rgb_of':
      if motion_input is None or np.ndim(motion_input) != 3 or np.shape(motion_input)[2] != 2:
        raise UserError('this RGB+OF model needs a flow field [H, W, 2] as motion input')
      if np.shape(motion_input)[:2] != frame_rgb.shape[:2]:
        raise UserError(f'flow {np.shape(motion_input)[:2]} and frame {frame_rgb.shape[:2]} '
                        'differ in size')
      motion = resize_flow(np.asarray(motion_input), (h, w)) / float(self.cfg.data.flow_scale)
    elif self.motion_mode == 'rgb_rgb':
      if motion_input is None:
        raise UserError('this RGB+RGB model needs the paired (previous) frame as motion input')
      pair = _check_rgb(motion_input, 'paired frame')
      motion = pipeline.normalize_image(cv2.resize(pair, (w, h), interpolation=cv2.INTER_LINEAR))
    image = np.asarray(image, np.float32)[None]
    return image, None if motion is None else np.asarray(motion, np.float32)[None]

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
  if len(masks) == 0:
    return []
  rles = mask_util.encode(np.asfortranarray(np.asarray(masks, np.uint8).transpose(1, 2, 0)))
  return [{'size': [int(r['size'][0]), int(r['size'][1])], 'counts': r['counts'].decode('ascii')}
          for r in rles]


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
