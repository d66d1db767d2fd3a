"""Precomputes optical flow for every frame of a canonical root (parallel, resumable) and records
each frame's `flow_file_name` in its split JSON:

  python -m imseg_jax.data.precompute_flow ROOT [--method dis-medium] [--workers N]
      [--splits train val] [--format flo|png]

Frames whose flow file already exists with the right size are kept, so an interrupted run resumes
where it stopped. Frames that fail (an unreadable image, a size mismatch) are listed with their
file, the flow of the others is still recorded, and the command exits 2, as for any bad input
(no split JSON, a broken JSON, a root without frames).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import os
import pathlib
import sys
import time

import cv2
import tqdm

from imseg_jax import errors
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as fmt
from imseg_jax.errors import DataError


def _flow_job(job: tuple) -> tuple:
  """Computes (or keeps) one frame's flow file; returns (keys, flow_file_name, status, seconds)."""
  root, keys, image, method, flow_name = job
  target = os.path.join(root, fmt.FLOW_DIR, flow_name)
  start = time.perf_counter()
  try:
    if os.path.exists(target):
      try:
        if flow_lib.read_flow(target).shape[:2] == (image['height'], image['width']):
          return keys, flow_name, 'skipped', 0.0
      except DataError:
        pass                                    # unreadable leftover: compute it again
    frames = fmt.read_frame(root, image)
    flow_lib.write_flow(target, flow_lib.compute_flow(frames['image'], frames['pair'], method))
  except (DataError, ValueError) as e:
    return keys, None, str(e), 0.0
  return keys, flow_name, 'computed', time.perf_counter() - start


def _init_worker() -> None:
  cv2.setNumThreads(1)                          # parallelism comes from the processes


def precompute_flow(root, method: str = 'dis-medium', workers: int = 1, splits=None,
                    file_format: str = 'flo') -> dict:
  """Computes flow for every frame of the splits and records `flow_file_name` in their JSON.

  Frames whose flow file exists with the right size are kept (so an interrupted run resumes).
  Returns counts of computed, skipped and failed frames, the errors and compute seconds per frame.
  """
  flow_lib.check_method(method)
  root = str(root)
  splits = list(splits) if splits else fmt.list_splits(root)
  if not splits:
    raise DataError(f'{os.path.join(root, fmt.ANNOTATION_DIR)}: no split JSON files found')
  for split in splits:
    fmt.read_split(root, split)                 # fails early, naming the file, on a bad JSON
  data = {split: fmt.read_split_json(root, split) for split in splits}  # rewritten with all keys
  if not any(data[split]['images'] for split in splits):
    raise DataError(f'{root}: no frames in any split ({", ".join(splits)}): nothing to compute')
  jobs = {}                                     # flow file -> job; a frame in two splits once
  for split in splits:
    for i, image in enumerate(data[split]['images']):
      flow_name = str(pathlib.PurePosixPath(image['file_name']).with_suffix('.' + file_format))
      jobs.setdefault(flow_name, (root, [], image, method, flow_name))[1].append((split, i))
  jobs = list(jobs.values())
  progress = dict(total=len(jobs), desc='flow', unit='frame')
  if workers > 1:
    # Spawned workers hold no copy of the caller's threads (e.g. JAX's); a dead worker raises.
    with concurrent.futures.ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context('spawn'), initializer=_init_worker) as pool:
      results = list(tqdm.tqdm(pool.map(_flow_job, jobs, chunksize=4), **progress))
  else:
    results = [_flow_job(job) for job in tqdm.tqdm(jobs, **progress)]
  errors, seconds, counts = [], 0.0, {'computed': 0, 'skipped': 0}
  for keys, flow_name, status, elapsed in results:
    if flow_name is None:
      errors.append(status)
      continue
    counts[status] += 1
    seconds += elapsed
    for split, i in keys:
      data[split]['images'][i]['flow_file_name'] = flow_name
  for split in splits:
    fmt.write_split_json(root, split, data[split])
  return {**counts, 'failed': len(errors), 'errors': errors,
          'seconds_per_frame': seconds / max(counts['computed'], 1)}


@errors.command
def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
      prog='python -m imseg_jax.data.precompute_flow',
      description='Precompute optical flow for a canonical root and record it in the split JSON.')
  parser.add_argument('root')
  parser.add_argument('--method', default='dis-medium', choices=flow_lib.FLOW_METHODS)
  parser.add_argument('--workers', type=int, default=os.cpu_count() or 1)
  parser.add_argument('--splits', nargs='+', help='default: every split of the root')
  parser.add_argument('--format', default='flo', choices=('flo', 'png'),
                      help='flo: exact float32; png: KITTI 16-bit (1/64 px, smaller)')
  args = parser.parse_args(argv)
  start = time.perf_counter()
  result = precompute_flow(args.root, args.method, args.workers, args.splits, args.format)
  for error in result['errors']:
    print(f'error: {error}', file=sys.stderr)
  print(f'computed {result["computed"]}, skipped {result["skipped"]}, failed {result["failed"]} '
        f'frames in {time.perf_counter() - start:.1f} s; '
        f'{1000 * result["seconds_per_frame"]:.1f} ms per computed frame ({args.method})')
  return errors.EXIT_BAD_INPUT if result['failed'] else 0


if __name__ == '__main__':
  sys.exit(main())
