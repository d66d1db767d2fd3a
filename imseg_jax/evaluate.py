"""Evaluation: COCO box/mask AP of both heads, pixel moving IoU, moving/static breakdown, latency.

  python -m imseg_jax.evaluate --workdir DIR [--checkpoint STEP] [--data ROOT --split val]
      [--out F.json] [--max-images N] [--no-progress]

Instance metrics use faster-coco-eval's COCOeval (the same numbers as pycocotools' COCOeval,
several times faster; the tests check the equality) on COCO ground truth built from the split's
annotations (iscrowd honoured; ROOT is a canonical root or a TFDS dataset directory) and detections
in COCO results format with RLE masks, at each frame's original size. Every frame of the split
counts, with or without ground truth or detections.

- motion head: class-agnostic; the ground truth is the moving objects only, one category 'moving'.
- semantic head: the dataset's categories that the config's `data.categories` names, overall and
  per class.
- pixels: one 2-class confusion matrix (background, moving) over every pixel of the split but the
  crowd (ignore) regions, such as DAVIS's void, outside the moving objects; the predicted moving
  mask is the union of motion instances scoring >= `eval.moving_score`, the ground truth the union
  of moving non-crowd instances. IoU = TP / (TP + FP + FN) per class, mIoU their mean.
- moving/static breakdown per class: how many static objects the motion head fires on (a motion
  instance scoring >= `eval.moving_score` with mask IoU >= 0.5) and how many moving ones it finds.
- `recall_at_50`: moving-object instance recall at mask IoU 0.5 per ground-truth category (every
  category of the root, also those the semantic head was not trained on) and over all: at
  `eval.moving_score`, and at any score post-processing keeps (a low score, or no mask at all).
- latency: milliseconds per frame of the jitted network + post-processing + masks at the
  evaluation batch size (compile excluded).

Training calls `validation_metrics` (periodic and final validation) and `write_overlays` (sample
pictures of the validation split) with the state it has in memory.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time

import jax
import numpy as np
import tqdm
from faster_coco_eval import COCO
from faster_coco_eval import COCOeval_faster
from pycocotools import mask as mask_util

from imseg_jax import checkpoints
from imseg_jax import config as config_lib
from imseg_jax import errors
from imseg_jax import head_fusion
from imseg_jax import hosts
from imseg_jax import predict as predict_lib
from imseg_jax import viz
from imseg_jax.data import datasets
from imseg_jax.data import files
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as fmt
from imseg_jax.data import pipeline
from imseg_jax.errors import DataError

MOVING_CATEGORY = {'id': 1, 'name': 'moving'}
BREAKDOWN_IOU = 0.5
_SUMMARY = ('AP', 'AP50', 'AP75', 'APs', 'APm', 'APl')


# ----------------------------------------------------------------------------- COCO metrics


def coco_metrics(gt_coco_dict: dict, detections: list[dict], iou_type: str) -> dict:
  """COCO AP of `detections` (COCO results) on `gt_coco_dict` (COCO instances) for 'bbox'/'segm'.

  Returns AP, AP50, AP75, APs, APm, APl (0..100; -1 where no ground truth exists) and
  `per_category` {category id: {AP, AP50, AP75}}.
  """
  if iou_type not in ('bbox', 'segm'):
    raise ValueError(f"iou_type must be 'bbox' or 'segm', got {iou_type!r}")
  drop = 'segmentation' if iou_type == 'bbox' else 'bbox'         # areas from the evaluated shape
  results = [{k: v for k, v in d.items() if k != drop} for d in detections]
  with contextlib.redirect_stdout(io.StringIO()):
    gt = COCO()
    gt.dataset = {'images': gt_coco_dict['images'], 'annotations': gt_coco_dict['annotations'],
                  'categories': gt_coco_dict['categories']}
    gt.createIndex()
    dt = gt.loadRes(results)
    evaluator = COCOeval_faster(gt, dt, iou_type)
    evaluator.evaluate()
    evaluator.accumulate()
    evaluator.summarize()
  stats = np.asarray(evaluator.stats, np.float64)
  out = {name: _percent(stats[i]) for i, name in enumerate(_SUMMARY)}
  precision = evaluator.eval['precision']                        # [T, R, K, A, M]
  per_category = {}
  for k, cat_id in enumerate(evaluator.params.catIds):
    p = precision[:, :, k, 0, -1]                                 # all areas, 100 detections
    per_category[int(cat_id)] = {'AP': _mean_valid(p), 'AP50': _mean_valid(p[0]),
                                 'AP75': _mean_valid(p[5])}
  out['per_category'] = per_category
  return out


def _percent(value: float) -> float:
  return float(value) * 100.0 if value >= 0 else -1.0


def _mean_valid(precision: np.ndarray) -> float:
  valid = precision[precision > -1]
  return float(valid.mean()) * 100.0 if valid.size else -1.0


# ----------------------------------------------------------------------------- pixel metrics


def confusion_update(confusion: np.ndarray, gt_moving: np.ndarray, pred_moving: np.ndarray):
  """Adds one frame's pixels to the [2, 2] matrix (rows: ground truth, columns: prediction)."""
  gt_moving = np.asarray(gt_moving, bool)
  pred_moving = np.asarray(pred_moving, bool)
  if gt_moving.shape != pred_moving.shape:
    raise ValueError(f'ground truth {gt_moving.shape} and prediction {pred_moving.shape} differ')
  codes = gt_moving.reshape(-1).astype(np.int64) * 2 + pred_moving.reshape(-1)
  confusion += np.bincount(codes, minlength=4).reshape(2, 2)
  return confusion


def moving_ground_truth(anns: list[dict], gt_masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """One frame's pixel ground truth from its annotations and their masks [N, H, W].

  Returns (moving, counted), bool [H, W]: the union of the moving non-crowd instances, and the
  pixels the confusion matrix counts (all but crowd regions outside `moving`: a crowd is an
  ignore region, e.g. DAVIS's void, never moving or background ground truth).
  """
  gt_masks = np.asarray(gt_masks, bool)
  crowd = np.array([bool(a.get('iscrowd', 0)) for a in anns], bool)
  moving = np.array([fmt.is_moving(a) for a in anns], bool)
  moving_union = gt_masks[moving & ~crowd].any(0)
  return moving_union, ~(gt_masks[crowd].any(0) & ~moving_union)


def confusion_iou(confusion: np.ndarray) -> dict:
  """Background IoU, moving IoU and their mean (0..100) from a [2, 2] confusion matrix."""
  confusion = np.asarray(confusion, np.float64)
  tp = np.diag(confusion)
  union = confusion.sum(0) + confusion.sum(1) - tp
  iou = np.where(union > 0, tp / np.maximum(union, 1), 0.0) * 100.0
  return {'moving_iou': float(iou[1]), 'background_iou': float(iou[0]), 'miou': float(iou.mean())}


# ----------------------------------------------------------------------------- ground truth


def _gt_annotation(ann: dict, category_id: int, h: int, w: int) -> dict:
  segmentation = ann['segmentation']
  area = ann.get('area')
  if area is None:
    area = float(fmt.decode_segmentation(segmentation, h, w).sum())
  return {'id': ann['id'], 'image_id': ann['image_id'], 'category_id': int(category_id),
          'bbox': [float(v) for v in ann['bbox']], 'area': float(area),
          'iscrowd': int(ann.get('iscrowd', 0)), 'segmentation': segmentation}


def coco_ground_truth(split: fmt.Split, image_ids, category_ids=None) -> dict:
  """COCO GT of the images `image_ids`: the motion GT (moving objects as one category 'moving')
  if `category_ids` is None, else the semantic GT of those dataset categories."""
  images = {im['id']: im for im in split.images}
  gt_images, annotations = [], []
  for image_id in image_ids:
    im = images[image_id]
    gt_images.append({'id': im['id'], 'width': im['width'], 'height': im['height'],
                      'file_name': im['file_name']})
    for ann in split.anns_by_image[image_id]:
      if category_ids is None and fmt.is_moving(ann):
        annotations.append(_gt_annotation(ann, MOVING_CATEGORY['id'], im['height'], im['width']))
      elif category_ids is not None and ann['category_id'] in category_ids:
        annotations.append(_gt_annotation(ann, ann['category_id'], im['height'], im['width']))
  if category_ids is None:
    categories = [MOVING_CATEGORY]
  else:
    categories = [c for c in split.categories if c['id'] in category_ids]
  return {'images': gt_images, 'annotations': annotations, 'categories': categories}


def semantic_category_ids(cfg, split: fmt.Split) -> list[int | None]:
  """Dataset category id of each semantic label 1..C (matched by name; None if absent)."""
  by_name = {c['name']: c['id'] for c in split.categories}
  return [by_name.get(name) for name in cfg.data.categories]


# ----------------------------------------------------------------------------- evaluation


class Accumulator:
  """Host-side per-frame bookkeeping: COCO results, pixel confusion, moving/static counts."""

  def __init__(self, cfg, split: fmt.Split):
    self.split = split
    self.heads = tuple(cfg.model.heads)
    self.moving_score = float(cfg.eval.moving_score)
    self.semantic_ids = semantic_category_ids(cfg, split)
    self.results = {head: [] for head in self.heads}
    self.confusion = np.zeros((2, 2), np.int64)
    self.names = {c['id']: c['name'] for c in split.categories}
    self.breakdown = {c['name']: {'static': 0, 'static_fired': 0, 'moving': 0, 'moving_found': 0,
                                  'moving_found_any': 0} for c in split.categories}
    self.image_ids = []

  def add(self, image: dict, dets: dict) -> None:
    """Adds one frame's detections (per head, at the frame's original size)."""
    image_id, h, w = image['id'], image['height'], image['width']
    self.image_ids.append(image_id)
    anns = self.split.anns_by_image[image_id]
    gt_masks = fmt.annotation_masks(anns, h, w)            # [N, H, W]
    moving_gt = np.array([fmt.is_moving(a) for a in anns], bool)
    if 'semantic' in self.heads:
      ids = self.semantic_ids
      sem = dets['semantic']
      known = np.array([ids[c - 1] is not None for c in sem['classes']], bool)
      sem = {k: v[known] for k, v in sem.items()}
      self.results['semantic'] += predict_lib.coco_results(sem, image_id, ids)
    if 'motion' not in self.heads:
      return
    motion = dets['motion']
    rles = predict_lib.encode_masks(motion['masks'])
    self.results['motion'] += predict_lib.coco_results(motion, image_id,
                                                       [MOVING_CATEGORY['id']], rles)
    fired = motion['scores'] >= self.moving_score
    gt_union, counted = moving_ground_truth(anns, gt_masks)
    pred_union = motion['masks'][fired].any(0) if fired.any() else np.zeros((h, w), bool)
    confusion_update(self.confusion, gt_union[counted], pred_union[counted])
    if not anns:
      return
    best = best_any = np.zeros(len(anns))       # per GT: best mask IoU of a fired / any instance
    if rles:
      iou = mask_util.iou(rles, predict_lib.encode_masks(gt_masks), [0] * len(anns))  # [D, N]
      best_any = iou.max(0)
      if fired.any():
        best = iou[fired].max(0)
    for ann, is_moving, iou, iou_any in zip(anns, moving_gt, best, best_any):
      if ann.get('iscrowd', 0):
        continue
      counts = self.breakdown[self.names[ann['category_id']]]
      hit = bool(iou >= BREAKDOWN_IOU)
      if is_moving:
        counts['moving'] += 1
        counts['moving_found'] += hit
        counts['moving_found_any'] += bool(iou_any >= BREAKDOWN_IOU)
      else:
        counts['static'] += 1
        counts['static_fired'] += hit

  def gather(self) -> None:
    """Adds every other process's frames (each evaluated its shard of the split), so the metrics
    cover the whole split on every process; a no-op on one process."""
    mine = {'results': self.results, 'confusion': self.confusion.tolist(),
            'breakdown': self.breakdown, 'image_ids': self.image_ids}
    states = hosts.allgather_json(mine)
    if len(states) == 1:
      return
    self.results = {h: [r for s in states for r in s['results'][h]] for h in self.heads}
    self.confusion = np.sum([s['confusion'] for s in states], axis=0).astype(np.int64)
    self.breakdown = {name: {k: sum(s['breakdown'][name][k] for s in states) for k in counts}
                      for name, counts in self.breakdown.items()}
    self.image_ids = [i for s in states for i in s['image_ids']]

  def metrics(self) -> dict:
    out = {}
    if 'motion' in self.heads:
      gt = coco_ground_truth(self.split, self.image_ids, None)
      out['motion'] = {kind: _summary(coco_metrics(gt, self.results['motion'], iou_type))
                       for kind, iou_type in (('mask', 'segm'), ('box', 'bbox'))}
      out['motion']['num_gt'] = len(gt['annotations'])
      out['pixel'] = {**confusion_iou(self.confusion), 'confusion': self.confusion.tolist()}
      out['moving_static'] = {name: _rates(c) for name, c in self.breakdown.items()}
      out['recall_at_50'] = recall_at_50(self.breakdown, self.moving_score)
    category_ids = {i for i in self.semantic_ids if i is not None}
    if 'semantic' in self.heads and category_ids:
      out['semantic'] = self._semantic(category_ids)
    return out

  def _semantic(self, category_ids: set) -> dict:
    gt = coco_ground_truth(self.split, self.image_ids, category_ids)
    out, per_class = {'num_gt': len(gt['annotations'])}, {}
    for kind, iou_type in (('mask', 'segm'), ('box', 'bbox')):
      m = coco_metrics(gt, self.results['semantic'], iou_type)
      out[kind] = _summary(m)
      for cat_id, values in m['per_category'].items():
        per_class.setdefault(self.names[cat_id], {})[kind] = values
    out['per_class'] = per_class
    return out


def _summary(m: dict) -> dict:
  return {k: m[k] for k in _SUMMARY}


def _rates(c: dict) -> dict:
  return {**c,
          'static_fired_rate': c['static_fired'] / c['static'] * 100.0 if c['static'] else -1.0,
          'moving_recall': c['moving_found'] / c['moving'] * 100.0 if c['moving'] else -1.0}


def _recall(moving: int, found: int, found_any: int) -> dict:
  percent = lambda n: n / moving * 100.0 if moving else -1.0
  return {'moving': moving, 'found': found, 'recall': percent(found), 'found_any_score': found_any,
          'recall_any_score': percent(found_any)}


def recall_at_50(breakdown: dict, moving_score: float) -> dict:
  """Moving-object instance recall at mask IoU `BREAKDOWN_IOU` from the per-category counts of
  `Accumulator`: `per_class` (the categories with moving ground truth) and `all`; `found` counts
  the moving objects some motion instance scoring >= `moving_score` covers, `found_any_score`
  those any kept instance covers (not one-to-one, as in the breakdown)."""
  keys = ('moving', 'moving_found', 'moving_found_any')
  per_class = {name: _recall(*(c[k] for k in keys)) for name, c in breakdown.items()
               if c['moving']}
  total = _recall(*(sum(c[k] for c in breakdown.values()) for k in keys))
  return {'iou': BREAKDOWN_IOU, 'score': moving_score, 'all': total, 'per_class': per_class}


def evaluate_model(model, variables, cfg, root: str, split: str, *, max_images: int = 0,
                   progress: bool = True) -> dict:
  """Runs `model` over split `split` of `root` (a canonical root or a TFDS dataset directory) and
  returns every metric (module docstring).

  `max_images` > 0 evaluates only the first that many frames (the metrics then cover those).
  Under several processes each evaluates its shard of the frames on its own devices and the
  detections are gathered before scoring: every process returns the metrics of the whole split.
  """
  data = datasets.load_split(root, split)
  total = len(data.images) if max_images <= 0 else min(max_images, len(data.images))
  images = {im['id']: (index, im) for index, im in enumerate(data.images)}
  variables = hosts.local_copy(variables)
  predict = predict_lib.make_predict_fn(model, cfg)
  loader = pipeline.make_loader(root, split, cfg.data, cfg.model.motion_mode,
                                int(cfg.eval.batch_size), train=False, seed=0)
  acc = Accumulator(cfg, data)
  threshold = float(cfg.eval.mask_threshold)
  seconds, timed_frames, compiled = 0.0, 0, False
  with tqdm.tqdm(total=total, desc=f'evaluate {split}', disable=not progress,
                 dynamic_ncols=True) as bar:
    for batch in loader:
      wanted = [(b, images[int(i)][1]) for b, i in enumerate(np.asarray(batch['image_id']))
                if i >= 0 and images[int(i)][0] < total]
      if not wanted:               # the shard's frames come in split order: the rest are past
        break
      image, motion = batch['image'], batch.get('motion')
      if not compiled:
        jax.block_until_ready(predict(variables, image, motion))
        compiled = True
      start = time.perf_counter()
      out = jax.block_until_ready(predict(variables, image, motion))
      seconds += time.perf_counter() - start
      timed_frames += len(image)
      out = jax.device_get(out)
      for b, im in wanted:
        hw = (im['height'], im['width'])
        acc.add(im, {head: predict_lib.to_original(out[head], b, hw,
                                                  mask_threshold=threshold)
                     for head in cfg.model.heads})
      bar.update(len(wanted) * jax.process_count())
  acc.gather()
  results = acc.metrics()
  ms = seconds / max(timed_frames, 1) * 1000.0
  results['latency'] = {'ms_per_frame': ms, 'fps': 1000.0 / ms if ms > 0 else 0.0,
                        'batch_size': int(cfg.eval.batch_size),
                        'device': jax.devices()[0].device_kind}
  results['data'] = {'root': str(root), 'split': split, 'num_images': len(acc.image_ids)}
  return results


def flatten_metrics(results: dict) -> dict:
  """Scalar metrics as a flat dict: 'motion/mask_AP50', 'semantic/car/box_AP', 'pixel/miou', ..."""
  flat = {}
  for head in ('motion', 'semantic'):
    if head not in results:
      continue
    for kind in ('mask', 'box'):
      for key, value in results[head][kind].items():
        flat[f'{head}/{kind}_{key}'] = value
    for name, kinds in results[head].get('per_class', {}).items():
      for kind, values in kinds.items():
        for key, value in values.items():
          flat[f'{head}/{name}/{kind}_{key}'] = value
  for key in ('moving_iou', 'background_iou', 'miou'):
    if 'pixel' in results:
      flat[f'pixel/{key}'] = results['pixel'][key]
  flat['latency/ms_per_frame'] = results['latency']['ms_per_frame']
  return flat


# ----------------------------------------------------------------------------- during training


def validation_metrics(model, variables, cfg, progress: bool) -> dict:
  """The flat metrics (`flatten_metrics`) of the validated task's validation split (its first
  `train.eval_max_images` frames; all if 0): what training logs and picks checkpoints by."""
  _, ds = config_lib.validation_task(cfg)
  results = evaluate_model(model, variables, cfg, ds.root, ds.val_split,
                           max_images=cfg.train.eval_max_images, progress=progress)
  return flatten_metrics(results)


def write_overlays(model, variables, cfg, out_dir: str, progress: bool) -> list:
  """Draws the first `train.num_overlays` frames of the validated task's validation split:
  prediction overlay | ground-truth moving mask | flow (RGB+OF models). Returns the PNG paths."""
  _, ds = config_lib.validation_task(cfg)
  mode = cfg.model.motion_mode
  source = pipeline.open_mode_source(ds.root, ds.val_split, cfg.data, mode)
  predictor = predict_lib.Predictor(cfg, model, hosts.local_copy(variables))
  os.makedirs(out_dir, exist_ok=True)
  paths = []
  for i in tqdm.tqdm(range(min(int(cfg.train.num_overlays), len(source))), desc='overlays',
                     disable=not progress):
    raw = source[i]
    motion = {'rgb_of': raw.get('flow'), 'rgb_rgb': raw.get('pair')}.get(mode)
    dets = predictor(raw['image'], motion, min_score=cfg.eval.moving_score)
    fused = (head_fusion.fuse(dets['semantic'], dets['motion'])
             if 'semantic' in dets and 'motion' in dets else None)
    moving = raw['masks'][(raw['moving'] == 1) & ~raw['crowd']].any(axis=0)
    panels = [viz.overlay(raw['image'], dets, predictor.class_names, fused),
              np.where(moving[..., None], np.array([255, 64, 64], np.uint8),
                       (raw['image'] * 0.4).astype(np.uint8))]
    if 'flow' in raw:
      panels.append(flow_lib.flow_to_color(raw['flow']))
    path = os.path.join(out_dir, f'{int(raw["image_id"]):06d}.png')
    files.write_image(path, np.concatenate(panels, axis=1))
    paths.append(path)
  return paths


# ----------------------------------------------------------------------------- tables and CLI


def _row(cells, widths) -> str:
  return '| ' + ' | '.join(str(c).ljust(w) for c, w in zip(cells, widths)) + ' |'


def _table(header, rows) -> str:
  widths = [max(len(str(r[i])) for r in [header] + rows) for i in range(len(header))]
  lines = [_row(header, widths), '|' + '|'.join('-' * (w + 2) for w in widths) + '|']
  return '\n'.join(lines + [_row(r, widths) for r in rows])


def _fmt(value: float) -> str:
  return f'{value:.2f}' if value >= 0 else 'n/a'


def format_tables(results: dict) -> str:
  """The paper-shaped tables of `evaluate_model`'s results, as Markdown."""
  parts = []
  fps = _fmt(results['latency']['fps'])
  ap_header = ['Mask AP', 'AP50', 'AP75', 'Box AP', 'AP50', 'AP75']

  def ap_cells(m):
    return [_fmt(m['mask'][k]) for k in ('AP', 'AP50', 'AP75')] + [
        _fmt(m['box'][k]) for k in ('AP', 'AP50', 'AP75')]

  if 'motion' in results:
    parts.append('Motion instance segmentation (class-agnostic)\n' + _table(
        ['FPS'] + ap_header, [[fps] + ap_cells(results['motion'])]))
    p = results['pixel']
    parts.append('Pixel-level motion segmentation\n' + _table(
        ['Moving IoU', 'Background IoU', 'mIoU', 'FPS'],
        [[_fmt(p['moving_iou']), _fmt(p['background_iou']), _fmt(p['miou']), fps]]))
    rows = [[name, c['static'], c['static_fired'], _fmt(c['static_fired_rate'])]
            for name, c in results['moving_static'].items()]
    parts.append('Motion head on static objects per class (fired on: mask IoU >= 0.5)\n' + _table(
        ['Class', 'Static', 'Fired on', '%'], rows))
    recall = results['recall_at_50']
    rows = [[name, r['moving'], r['found'], _fmt(r['recall']), r['found_any_score'],
             _fmt(r['recall_any_score'])]
            for name, r in [*recall['per_class'].items(), ('all', recall['all'])]]
    parts.append('Moving objects found per class (mask IoU >= 0.5)\n' + _table(
        ['Class', 'Moving', f'Score >= {recall["score"]:g}', '%', 'Any score', '%'], rows))
  if 'semantic' in results:
    sem = results['semantic']
    rows = [['all'] + ap_cells(sem)]
    rows += [[name] + ap_cells(m) for name, m in sem['per_class'].items()]
    parts.append('Semantic instance segmentation\n' + _table(['Class'] + ap_header, rows))
  lat = results['latency']
  parts.append(f"Latency: {lat['ms_per_frame']:.1f} ms per frame ({lat['fps']:.1f} FPS) at batch "
               f"{lat['batch_size']} on {lat['device']}; network + post-processing, flow excluded")
  return '\n\n'.join(parts)


def parse_args(argv):
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  parser.add_argument('--workdir', required=True,
                      help='training workdir (config.json, checkpoints)')
  parser.add_argument('--checkpoint', type=int, default=None, help='step (default: the latest)')
  parser.add_argument('--data', default=None,
                      help='canonical root or TFDS dataset directory (default: the config)')
  parser.add_argument('--split', default=None, help='split name (default: the config val split)')
  parser.add_argument('--out', default=None, help='JSON file (default: WORKDIR/eval_<split>.json)')
  parser.add_argument('--max-images', type=int, default=0, help='evaluate only the first N frames')
  parser.add_argument('--no-progress', action='store_true', help='no progress bar')
  return parser.parse_args(argv)


@errors.command
def main(argv=None) -> int:
  args = parse_args(sys.argv[1:] if argv is None else argv)
  with errors.quiet_absl():                    # orbax's "read only" notes
    cfg, model, variables = checkpoints.load_for_inference(args.workdir, args.checkpoint)
  _, ds = config_lib.validation_task(cfg)
  root = args.data or ds.root
  split = args.split or ds.val_split
  if not root or not os.path.isdir(root):
    raise DataError(f'dataset root {root!r} is not a directory (pass --data ROOT)')
  results = evaluate_model(model, variables, cfg, root, split, max_images=args.max_images,
                           progress=not args.no_progress)
  results['checkpoint'] = {'workdir': args.workdir,
                           'step': 'latest' if args.checkpoint is None else args.checkpoint}
  out = args.out or os.path.join(args.workdir, f'eval_{split}.json')
  with open(out, 'w') as f:
    json.dump(results, f, indent=2)
  print(format_tables(results))
  print(f'\nwrote {out}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
