"""`python -m imseg_jax.train`: trains (and then evaluates) a model from a config file.

  python -m imseg_jax.train [--config configs/....py[:arg]] [--workdir DIR] [--config.a.b=v ...]

With no `--config` it runs the embedded default, `configs/synthetic/default.py`: it makes the
synthetic road-scene data set (cached), trains a small RGB+OF model on the CPU, evaluates it and
writes sample overlays. With no `--workdir` it uses `workdirs/<config name>[-<arg>]`. Running again
with the same workdir resumes from its latest checkpoint.
"""

from __future__ import annotations

import argparse
import os
import sys

from imseg_jax import config as config_lib

DEFAULT_CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                              'configs', 'synthetic', 'default.py')


def parse_args(argv):
  """Parses --config/--workdir; every `--config.key=value` (or `--config.key value`) is an override."""
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--config', default=DEFAULT_CONFIG,
                      help='config file, optionally with :arg (default: the synthetic default)')
  parser.add_argument('--workdir', default=None, help='output directory (checkpoints, logs)')
  parser.add_argument('--no-progress', action='store_true', help='no progress bars')
  args, rest = parser.parse_known_args(argv)
  overrides, i = [], 0
  while i < len(rest):
    item = rest[i]
    if not item.startswith('--config.'):
      parser.error(f'unrecognized argument {item!r}')
    if '=' in item:
      overrides.append(item[2:])
      i += 1
    elif i + 1 < len(rest):
      overrides.append(f'{item[2:]}={rest[i + 1]}')
      i += 2
    else:
      parser.error(f'{item} needs a value')
  return args, overrides


def default_workdir(config_spec: str) -> str:
  path, _, arg = config_spec.partition(':')
  name = os.path.splitext(os.path.basename(path))[0]
  parent = os.path.basename(os.path.dirname(os.path.abspath(path)))
  return os.path.join('workdirs', f'{parent}_{name}' + (f'-{arg}' if arg else ''))


def main(argv=None) -> int:
  args, overrides = parse_args(sys.argv[1:] if argv is None else argv)
  try:
    cfg = config_lib.load_config(args.config)
    for override in overrides:
      config_lib.apply_override(cfg, override)
  except (FileNotFoundError, KeyError, ValueError) as e:
    print(f'error: {e.args[0] if e.args else e}', file=sys.stderr)
    return 2
  workdir = args.workdir or default_workdir(args.config)
  print(f'config: {args.config}\nworkdir: {os.path.abspath(workdir)}')
  from imseg_jax import trainer
  try:
    results = trainer.train_and_evaluate(cfg, workdir, progress=not args.no_progress)
  except trainer.TrainingError as e:
    print(f'error: {e}', file=sys.stderr)
    return 1
  if results:
    print('final validation metrics:')
    for key in sorted(results):
      print(f'  {key}: {results[key]:.4g}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
