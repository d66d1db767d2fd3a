"""Frames and roots: `make_frame` draws, renders and annotates one frame from its own RNG stream
(COCO annotations of the visible objects), and `generate` writes a canonical root of such frames
(optionally in worker processes, renamed into place when complete) that `ensure_synthetic`
reuses while its recorded arguments and VERSION match. A root stores the renderer's exact flow or,
with `flow` set to a method of `flow_lib.FLOW_METHODS`, the flow that method estimates on the
rendered pair (`stored_flow`): the flow `python -m imseg_jax.infer` gives a model on real video.
`realism` > 0 draws scenes closer to real footage (`scene`) and passes both frames through a
camera (`sensor.degrade`); at 0 (the default) the frames, files and recorded arguments are those
of the generator before the key existed, so older roots and caches stay valid.
"""

from __future__ import annotations

import json
import os
import pathlib
import time

import numpy as np
import tqdm

from imseg_jax.config import CATEGORIES
from imseg_jax.config import is_int
from imseg_jax.data import files
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as fmt
from imseg_jax.data.synthetic.raycast import OBJECT_BASE, render
from imseg_jax.data.synthetic.scene import MIN_SEPARATION, is_negative, sample_scene
from imseg_jax.data.synthetic.sensor import degrade

VERSION = 1  # bump whenever the output changes, so cached roots are regenerated

SPLITS = ('train', 'val')
FLOWS = ('exact',) + flow_lib.FLOW_METHODS   # values of `flow`: the renderer's, or estimated
MIN_AREA = 20                  # px: less visible objects are not annotated (they still occlude)
_MAX_ATTEMPTS = 8              # scenes drawn for a frame before a positive frame gives up a mover


def object_annotations(objects: list[dict], labels: np.ndarray, first_label: int,
                       categories=CATEGORIES) -> list[dict]:
  """COCO annotations (without ids) of the `objects` (each with `category` and `moving`) with at
  least MIN_AREA visible pixels, object k being label `first_label + k` of the `labels` image;
  `object_index` is k. Both synthetic families annotate their renders with it."""
  out = []
  for k, obj in enumerate(objects):
    mask = labels == first_label + k
    area = int(mask.sum())
    if area < MIN_AREA:
      continue
    x0, y0, x1, y1 = (int(v) for v in fmt.mask_box(mask))
    out.append({'category_id': categories.index(obj['category']) + 1,
                'bbox': [x0, y0, x1 - x0, y1 - y0],
                'area': area, 'iscrowd': 0, 'segmentation': fmt.mask_to_rle(mask),
                'moving': int(obj['moving']), 'object_index': k})
  return out


def make_frame(seed: int, split: str, index: int, height: int, width: int,
               negative_fraction: float = 0.2, min_separation: float = MIN_SEPARATION,
               realism: float = 0.0) -> tuple[dict, dict, list[dict]]:
  """(scene, render(...), annotations) of frame `index` of `split`, from its own RNG stream.

  A positive frame whose movers all end up hidden (or under MIN_AREA) is drawn again, up to
  _MAX_ATTEMPTS scenes; the last one is kept whatever it holds. With `realism` the returned
  `image` and `pair` are the camera's (`sensor.degrade`), the rest the renderer's.
  """
  if split not in SPLITS:
    raise ValueError(f'synthetic data: split must be one of {SPLITS}, got {split!r}')
  rng = np.random.default_rng([seed, SPLITS.index(split), index])
  negative = is_negative(index, negative_fraction)
  for _ in range(_MAX_ATTEMPTS):
    scene = sample_scene(rng, negative, negative_fraction, min_separation, realism)
    views = render(scene, height, width)
    anns = object_annotations(scene['objects'], views['labels'], OBJECT_BASE)
    if negative or any(a['moving'] for a in anns):
      break
  if realism > 0:
    views = degrade(rng, views, realism)
  return scene, views, anns


def stored_flow(views: dict, flow: str = 'exact') -> np.ndarray:
  """The flow a root stores for rendered `views`: 'exact', the renderer's; else `flow`'s estimate
  (`flow_lib.compute_flow`, the function `infer` calls) from the frame towards its previous frame,
  the direction of the exact flow and of `infer`'s flow (each frame paired with the previous)."""
  if flow == 'exact':
    return views['flow']
  return flow_lib.compute_flow(views['image'], views['pair'], flow)


# ----------------------------------------------------------------------------- writing a root


def _frame_task(task: tuple) -> tuple:
  """Renders and writes one frame (worker side); returns (split, index, image entry, anns)."""
  root, split, index, seed, height, width, negative_fraction, min_separation, flow, realism = task
  _, views, anns = make_frame(seed, split, index, height, width, negative_fraction, min_separation,
                              realism)
  sequence = f'{split}_{index:06d}'
  image = {'id': index + 1, 'file_name': f'{sequence}/000001.png',
           'pair_file_name': f'{sequence}/000000.png', 'flow_file_name': f'{sequence}/000001.flo',
           'width': width, 'height': height, 'sequence': sequence, 'frame_index': 1}
  files.write_image(os.path.join(root, fmt.IMAGE_DIR, image['file_name']), views['image'])
  files.write_image(os.path.join(root, fmt.PAIR_DIR, image['pair_file_name']), views['pair'])
  flow_lib.write_flow(os.path.join(root, fmt.FLOW_DIR, image['flow_file_name']),
                      stored_flow(views, flow))
  for ann in anns:
    del ann['object_index']
  return split, index, image, anns


def root_arguments(family: str, num_train, num_val, height, width, seed, negative_fraction,
                   min_separation, flow) -> dict:
  """The checked arguments a synthetic root records (both families: `family` is 'synthetic' or
  'layered', the start of every error); ValueError naming a bad one."""
  for name, value, low in (('num_train', num_train, 0), ('num_val', num_val, 0),
                           ('height', height, 16), ('width', width, 16), ('seed', seed, 0)):
    if not is_int(value) or value < low:
      raise ValueError(f'{family} data: {name} must be an integer >= {low}, got {value!r}')
  if num_train + num_val == 0:
    raise ValueError(f'{family} data: num_train + num_val must be positive')
  if not 0.0 <= float(negative_fraction) <= 1.0:
    raise ValueError(f'{family} data: negative_fraction must be in [0, 1], '
                     f'got {negative_fraction}')
  if not float(min_separation) > 0.0:
    raise ValueError(f'{family} data: min_separation must be > 0, got {min_separation}')
  if flow not in FLOWS:
    raise ValueError(f'{family} data: flow must be one of {", ".join(FLOWS)}, got {flow!r}')
  return {'num_train': int(num_train), 'num_val': int(num_val), 'height': int(height),
          'width': int(width), 'seed': int(seed), 'negative_fraction': float(negative_fraction),
          'min_separation': float(min_separation), 'flow': flow}


def _arguments(num_train, num_val, height, width, seed, negative_fraction, min_separation,
               flow, realism=0.0) -> dict:
  """`root_arguments` of a road-scene root; `realism` is recorded only when on, so a root made
  with it off has the arguments (and cache key) of the generator before the key existed."""
  args = root_arguments('synthetic', num_train, num_val, height, width, seed, negative_fraction,
                        min_separation, flow)
  if (isinstance(realism, bool) or not isinstance(realism, (int, float, np.number))
      or not 0.0 <= float(realism) <= 1.0):
    raise ValueError(f'synthetic data: realism must be a number in [0, 1], got {realism!r}')
  if realism > 0:
    args['realism'] = float(realism)
  return args


def split_counts(images: list[dict], anns: list[dict], categories=CATEGORIES) -> dict:
  """A written split's counts for its summary file: frames, annotations, movers, negative frames
  and static/moving objects per class (`categories`, in category-id order)."""
  classes = {name: {'static': 0, 'moving': 0} for name in categories}
  for ann in anns:
    classes[categories[ann['category_id'] - 1]]['moving' if ann['moving'] else 'static'] += 1
  with_moving = {ann['image_id'] for ann in anns if ann['moving']}
  return {'frames': len(images), 'annotations': len(anns),
          'moving': sum(c['moving'] for c in classes.values()),
          'negative_frames': len(images) - len(with_moving), 'classes': classes}


def _default_workers() -> int:
  return max(1, min(2, os.cpu_count() or 1))


def generate(root, num_train: int, num_val: int, height: int, width: int, seed: int,
             negative_fraction: float = 0.2, workers: int | None = None,
             progress: bool = True, min_separation: float = MIN_SEPARATION,
             flow: str = 'exact', realism: float = 0.0) -> dict:
  """Writes a canonical synthetic root (replacing an older synthetic root there) and returns its
  summary: `arguments`, per-split `splits` counts, `seconds`, `frames_per_second`.

  Frames are rendered into a temporary folder beside `root` that is renamed into place at the end,
  so an interrupted run never leaves a half-written root. With `workers` > 1 frames render in
  spawned processes (safe beside JAX's threads), so a calling script needs the usual
  `if __name__ == '__main__':` guard.
  """
  args = _arguments(num_train, num_val, height, width, seed, negative_fraction, min_separation,
                    flow, realism)
  workers = _default_workers() if workers is None else int(workers)
  if workers < 1:
    raise ValueError(f'synthetic data: workers must be >= 1, got {workers}')
  start = time.perf_counter()
  with fmt.new_root(root, 'synthetic.json') as tmp:
    sizes = {'train': args['num_train'], 'val': args['num_val']}
    tasks = [(str(tmp), split, i, args['seed'], args['height'], args['width'],
              args['negative_fraction'], args['min_separation'], args['flow'],
              args.get('realism', 0.0))
             for split in SPLITS for i in range(sizes[split])]
    results = {split: [] for split in SPLITS}
    with tqdm.tqdm(total=len(tasks), desc='synthetic frames', unit='frame',
                   disable=not progress) as bar:
      for split, _, image, anns in files.ordered_map(_frame_task, tasks, workers):
        results[split].append((image, anns))
        bar.update()
    categories = [{'id': i + 1, 'name': name} for i, name in enumerate(CATEGORIES)]
    splits = {split: split_counts(*written) for split, written in
              fmt.write_frame_splits(tmp, results, categories).items()}
    info = {'version': VERSION, 'arguments': args, 'splits': splits}
    files.write_bytes(tmp / 'synthetic.json', json.dumps(info, indent=1, sort_keys=True).encode())
  seconds = time.perf_counter() - start
  return {'root': str(root), **info, 'generated': True, 'seconds': seconds,
          'frames_per_second': len(tasks) / seconds}


def ensure_synthetic(root, num_train: int, num_val: int, height: int, width: int, seed: int,
                     negative_fraction: float = 0.2, workers: int | None = None,
                     progress: bool = True, min_separation: float = MIN_SEPARATION,
                     flow: str = 'exact', realism: float = 0.0) -> dict:
  """Generates the root unless `root/synthetic.json` records these arguments and this VERSION;
  returns the summary (`generated` False when the root was already there)."""
  args = _arguments(num_train, num_val, height, width, seed, negative_fraction, min_separation,
                    flow, realism)
  try:
    info = json.loads(pathlib.Path(root, 'synthetic.json').read_text())
  except (OSError, ValueError):
    info = None
  if (isinstance(info, dict) and info.get('version') == VERSION and info.get('arguments') == args
      and all(os.path.isfile(fmt.split_path(root, s)) for s in ('train', 'val'))):
    return {'root': str(root), **info, 'generated': False}
  return generate(root, **args, workers=workers, progress=progress)
