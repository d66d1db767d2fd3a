"""The motion head's non-learned baseline on a labelled root: thresholded residual flow.

  python -m imseg_jax.flow_baseline --data ROOT [--split val] [--threshold 1.5]
      [--ego-motion planar|none] [--min-area 0.0005] [--max-images N] [--out F.json]
      [--no-progress]

Each frame's stored flow, minus its robust planar fit (`models.ego_motion`, what a
`model.ego_motion = 'planar'` model's motion stream sees; `--ego-motion none` keeps the flow as it
is), is thresholded at `--threshold` pixels of magnitude, opened with a 3x3 kernel and split into
8-connected components of at least `--min-area` of the frame (`evaluate_video.clean_instances`,
no closing: objects a few pixels apart stay apart). Each component is a motion instance, its
box the component's, its score m / (m + threshold) for m the mean residual magnitude inside it
(0.5 where m equals the threshold, so every instance counts at the default `eval.moving_score`).
They are scored exactly as `python -m imseg_jax.evaluate` scores a model's motion head (COCO
mask and box AP, pixel moving IoU, the moving/static breakdown, recall at mask IoU 0.5): the same
tables, beside which a trained model's say what the network adds to the flow it is given.

It needs flow in the root (`flow/`, as the synthetic and layered generators and
`python -m imseg_jax.data.precompute_flow` write it). Exact flow makes it strong where static
objects lie on the dominant plane (the layered family, docs/heldout.md) and weak where they do
not (parallax of parked cars and facades in the road scenes); on estimated flow it inherits the
estimate's smoothing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np
import tqdm

from imseg_jax import config as config_lib
from imseg_jax import errors
from imseg_jax import evaluate
from imseg_jax.data import datasets
from imseg_jax.data import format as fmt
from imseg_jax.errors import DataError
from imseg_jax.evaluate_video import clean_instances
from imseg_jax.models import ego_motion as ego_motion_lib

THRESHOLD = 1.5       # px: above the planar fit's error on a homography, below a mover's 3 px
MIN_AREA = 0.0005     # share of the frame: 10 px at 128x160, 233 at KITTI's 375x1242
OPEN_KERNEL = 3


_compensate = jax.jit(ego_motion_lib.compensate)     # compiled once per frame size


def residual_flow(flow: np.ndarray, ego_motion: str = 'planar') -> np.ndarray:
  """flow [H, W, 2] minus its robust planar fit ('planar') or as it is ('none')."""
  if ego_motion == 'none':
    return np.asarray(flow, np.float32)
  return np.asarray(_compensate(flow[None]))[0]


def flow_detections(residual: np.ndarray, threshold: float = THRESHOLD,
                    min_area: float = MIN_AREA) -> dict:
  """The baseline's motion instances of one frame from its residual flow [H, W, 2]: `masks`
  bool [N, H, W], `boxes` [N, 4] corner pixels, `scores` [N], `classes` [N] (all 1)."""
  magnitude = np.linalg.norm(residual, axis=-1)
  masks = clean_instances(magnitude > threshold, min_area=min_area, open_kernel=OPEN_KERNEL,
                          close_kernel=1)
  boxes = [fmt.mask_box(mask) for mask in masks]
  means = [float(magnitude[mask].mean()) for mask in masks]
  scores = [mean / (mean + threshold) for mean in means]
  return {'masks': masks, 'boxes': np.array(boxes, np.float64).reshape(-1, 4),
          'scores': np.array(scores, np.float64), 'classes': np.ones(len(masks), np.int64)}


def evaluate_flow_baseline(root: str, split: str, *, threshold: float = THRESHOLD,
                           ego_motion: str = 'planar', min_area: float = MIN_AREA,
                           max_images: int = 0, progress: bool = True) -> dict:
  """`evaluate.evaluate_model`'s motion results for the baseline on split `split` of `root`."""
  ego_motion_lib.check_ego_motion(ego_motion)
  if threshold <= 0:
    raise ValueError(f'--threshold must be positive pixels, got {threshold}')
  data = datasets.load_split(root, split)
  images = data.images if max_images <= 0 else data.images[:max_images]
  if not images:
    raise DataError(f'{root}: split {split!r} has no frames')
  acc = evaluate.Accumulator(config_lib.base_config(), data)
  seconds = 0.0
  for image in tqdm.tqdm(images, desc=f'flow baseline {split}', disable=not progress,
                         dynamic_ncols=True):
    flow = fmt.read_frame(root, image, need_flow=True, need_pair=False)['flow']
    start = time.perf_counter()
    dets = flow_detections(residual_flow(flow, ego_motion), threshold, min_area)
    seconds += time.perf_counter() - start
    acc.add(image, {'motion': dets})
  results = acc.metrics()
  ms = seconds / len(images) * 1000.0
  results['latency'] = {'ms_per_frame': ms, 'fps': 1000.0 / ms if ms > 0 else 0.0,
                        'batch_size': 1, 'device': 'host'}
  results['data'] = {'root': str(root), 'split': split, 'num_images': len(images)}
  results['baseline'] = {'threshold': threshold, 'ego_motion': ego_motion, 'min_area': min_area,
                         'open_kernel': OPEN_KERNEL}
  return results


def parse_args(argv):
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  parser.add_argument('--data', required=True, help='canonical root with flow/')
  parser.add_argument('--split', default='val', help='split name (default val)')
  parser.add_argument('--threshold', type=float, default=THRESHOLD,
                      help=f'residual flow magnitude in pixels (default {THRESHOLD})')
  parser.add_argument('--ego-motion', default='planar', choices=ego_motion_lib.EGO_MOTIONS,
                      help='planar: subtract the robust planar fit first (default)')
  parser.add_argument('--min-area', type=float, default=MIN_AREA,
                      help=f'smallest instance, a share of the frame (default {MIN_AREA})')
  parser.add_argument('--max-images', type=int, default=0, help='only the first N frames')
  parser.add_argument('--out', default=None, help='JSON file of every number (default: none)')
  parser.add_argument('--no-progress', action='store_true', help='no progress bar')
  return parser.parse_args(argv)


@errors.command
def main(argv=None) -> int:
  args = parse_args(sys.argv[1:] if argv is None else argv)
  if not os.path.isdir(args.data):
    raise DataError(f'dataset root {args.data!r} is not a directory')
  results = evaluate_flow_baseline(args.data, args.split, threshold=args.threshold,
                                   ego_motion=args.ego_motion, min_area=args.min_area,
                                   max_images=args.max_images, progress=not args.no_progress)
  print(evaluate.format_tables(results))
  if args.out:
    with open(args.out, 'w') as f:
      json.dump(results, f, indent=2)
    print(f'\nwrote {args.out}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
