"""The command line of the generator, `python -m imseg_jax.data.synthetic --out ROOT ...`: parses
the arguments, writes the root with `generate` and prints its per-split counts.
"""

from __future__ import annotations

import argparse
import sys

from imseg_jax.data.synthetic.dataset import FLOWS, _default_workers, generate
from imseg_jax.data.synthetic.scene import MIN_SEPARATION


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog='python -m imseg_jax.data.synthetic',
                                   description='Generate the synthetic road-scene data set.')
  parser.add_argument('--out', required=True, help='root to write (replaced if synthetic)')
  parser.add_argument('--num-train', type=int, default=1000)
  parser.add_argument('--num-val', type=int, default=200)
  parser.add_argument('--height', type=int, default=256)
  parser.add_argument('--width', type=int, default=256)
  parser.add_argument('--seed', type=int, default=0)
  parser.add_argument('--negative-fraction', type=float, default=0.2,
                      help='share of frames with static objects only')
  parser.add_argument('--min-separation', type=float, default=MIN_SEPARATION,
                      help='px (at 256 px width) by which a mover\'s flow must differ from the '
                      'static flow at its ground point')
  parser.add_argument('--flow', default='exact', choices=FLOWS,
                      help='flow files: the renderer\'s exact flow, or the flow the method '
                      '(python -m imseg_jax.infer --flow) estimates on the rendered pair')
  parser.add_argument('--realism', type=float, default=0.0,
                      help='0-1: scenes and camera closer to real footage (fixed, pole and slow '
                      'cameras, articulated walkers, groups, sensor noise, blur, gain, vignetting, '
                      'JPEG); 0 = the original scenes')
  parser.add_argument('--workers', type=int, default=_default_workers())
  parser.add_argument('--no-progress', action='store_true')
  a = parser.parse_args(argv)
  try:
    summary = generate(a.out, a.num_train, a.num_val, a.height, a.width, a.seed,
                       a.negative_fraction, a.workers, progress=not a.no_progress,
                       min_separation=a.min_separation, flow=a.flow, realism=a.realism)
  except ValueError as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  for split, s in summary['splits'].items():
    print(f'{split}: {s["frames"]} frames, {s["annotations"]} objects ({s["moving"]} moving), '
          f'{s["negative_frames"]} negative frames')
  print(f'wrote {summary["root"]} in {summary["seconds"]:.1f} s '
        f'({summary["frames_per_second"]:.1f} frames/s with {a.workers} workers)')
  return 0
