"""`python -m imseg_jax.train`: trains (and then evaluates) a model from a config file.

  python -m imseg_jax.train [--config configs/....py[:arg]] [--workdir DIR] [--config.a.b=v ...]

With no `--config` it runs the embedded default (`imseg_jax.presets.synthetic_default`, also
`configs/synthetic/default.py`): it makes the synthetic road-scene data set (cached), trains a
small RGB+OF model on the CPU, evaluates it and writes sample overlays. With no `--workdir` it uses
`workdirs/<config folder>_<config name>[-<arg>]` (`workdirs/synthetic_default` for the default).
Running again with the same workdir resumes from its latest checkpoint (a config changed in more
than its length, logging, checkpoint, evaluation or loader settings is an error naming the keys).
With the JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID variables (or in a
multi-task SLURM step) it is one of several processes training one model (`imseg_jax.hosts`,
docs/multihost.md).
Bad input (a config key, a data file) ends with one error line and exit code 2, a run that cannot
go on with exit code 1.
"""

from __future__ import annotations

import argparse
import os
import sys

from imseg_jax import config as config_lib
from imseg_jax import errors
from imseg_jax import presets

DEFAULT_WORKDIR = os.path.join('workdirs', 'synthetic_default')


def parse_args(argv):
  """(--config/--workdir/--no-progress arguments, `key=value` config overrides)."""
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--config', default=None,
                      help='config file, optionally with :arg (default: the embedded default)')
  parser.add_argument('--workdir', default=None, help='output directory (checkpoints, logs)')
  parser.add_argument('--no-progress', action='store_true', help='no progress bars')
  args, rest = parser.parse_known_args(argv)
  try:
    overrides = config_lib.split_overrides(rest)
  except ValueError as e:
    parser.error(str(e))
  return args, overrides


def default_workdir(config_spec: str | None) -> str:
  """`workdirs/<folder>_<name>[-<arg>]` of a config spec; the default config's for None."""
  if config_spec is None:
    return DEFAULT_WORKDIR
  path, _, arg = config_spec.partition(':')
  name = os.path.splitext(os.path.basename(path))[0]
  parent = os.path.basename(os.path.dirname(os.path.abspath(path)))
  return os.path.join('workdirs', f'{parent}_{name}' + (f'-{arg}' if arg else ''))


def load(config_spec: str | None, overrides: list[str]):
  """The config of a spec (None: the embedded default) with the overrides applied."""
  if config_spec is None:
    cfg = presets.synthetic_default()
    cfg.lock()
  else:
    cfg = config_lib.load_config(config_spec)
  config_lib.apply_overrides(cfg, overrides)
  return cfg


@errors.command
def main(argv=None) -> int:
  args, overrides = parse_args(sys.argv[1:] if argv is None else argv)
  cfg = load(args.config, overrides)
  workdir = args.workdir or default_workdir(args.config)
  # pylint: disable=import-outside-toplevel  (JAX starts here, after the arguments are checked)
  import jax
  from imseg_jax import hosts
  from imseg_jax import trainer
  hosts.initialize_from_env()
  if hosts.is_primary():
    print(f'config: {args.config or "the embedded default (configs/synthetic/default.py)"}\n'
          f'workdir: {os.path.abspath(workdir)}\n'
          f'devices: {jax.device_count()} over {jax.process_count()} process(es)')
  results = trainer.train_and_evaluate(cfg, workdir, progress=not args.no_progress)
  if results and hosts.is_primary():
    print('final validation metrics:')
    for key in sorted(results):
      print(f'  {key}: {results[key]:.4g}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
