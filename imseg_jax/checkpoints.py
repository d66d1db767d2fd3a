"""A training workdir on disk: orbax checkpoints, its config.json, and loading it for inference.

A workdir holds `config.json` (the resolved config of the run) and `checkpoints/<step>/` with two
items: `state` (the `TrainState`) and `data` (every process's input pipeline states as JSON,
`{'processes': [...]}` in process order, so a resumed run continues the same data streams). The
manager keeps the last `train.keep_checkpoints` steps and the best one by the validated head's mask
AP50. Evaluation and inference load a workdir through `load_for_inference` and never import the
training loop.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import subprocess
import sys

from flax import traverse_util
import jax
import ml_collections
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers

from imseg_jax import config as config_lib
from imseg_jax import presets
from imseg_jax import train_state
from imseg_jax.errors import RunError
from imseg_jax.errors import UserError

# Where `default_model_workdir` keeps the embedded default model, under `config.cache_dir()`.
DEFAULT_MODEL_DIR = 'default_model'


def checkpoint_manager(workdir: str, cfg, read_only: bool = False) -> ocp.CheckpointManager:
  """Keeps the last `keep_checkpoints` checkpoints plus the best one by validation mask AP50."""
  key = config_lib.best_metric_key(cfg)
  policy = checkpoint_managers.AnyPreservationPolicy([
      checkpoint_managers.LatestN(n=int(cfg.train.keep_checkpoints)),
      checkpoint_managers.BestN(get_metric_fn=lambda m: m[key], n=1,
                                keep_checkpoints_without_metrics=False),
  ])
  options = ocp.CheckpointManagerOptions(preservation_policy=policy, read_only=read_only,
                                         create=not read_only, cleanup_tmp_directories=True)
  return ocp.CheckpointManager(os.path.join(os.path.abspath(workdir), 'checkpoints'),
                               options=options, item_names=('state', 'data'))


def save_checkpoint(manager, state: train_state.TrainState, data_state: dict,
                    metrics: dict | None = None) -> None:
  """Saves `state` and the pipelines' `data_state` at the state's step (with `metrics` for the
  best-checkpoint policy); returns once the save has started (`manager.wait_until_finished`)."""
  step = int(jax.device_get(state.step))
  manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                             data=ocp.args.JsonSave(data_state)),
               metrics=metrics, force=True)


def restore_checkpoint(manager, setup: train_state.Setup, step: int | None = None,
                       sharding: jax.sharding.Sharding | None = None):
  """Returns (state, data_state) of `step` (default: the latest), every array placed with
  `sharding` (default: this process's first device).

  The target names the placement, so a checkpoint written on any device layout (8 GPUs, 4 fake
  CPU devices) restores on the current one; the state is replicated, so only the placement
  differs between layouts.
  """
  step = manager.latest_step() if step is None else step
  if step is None:
    raise FileNotFoundError(f'no checkpoint in {manager.directory}')
  sharding = sharding or jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  target = jax.tree_util.tree_map(
      lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding),
      train_state.abstract_state(setup))
  restored = manager.restore(step, args=ocp.args.Composite(
      state=ocp.args.StandardRestore(target), data=ocp.args.JsonRestore()))
  return restored.state, restored.data


def write_config(workdir: str, cfg) -> str:
  """Writes the run's resolved config as `workdir/config.json`; returns its path."""
  path = os.path.join(workdir, 'config.json')
  with open(path, 'w') as f:
    f.write(cfg.to_json(indent=2, sort_keys=True))
  return path


# What a resumed run may change (a key, or a prefix ending in '.'): how long it trains, how often
# it logs, saves and evaluates, how it evaluates, its loader workers; the data sets' roots may
# move too. Any other change would go on training the checkpoints under a config they were not
# trained with.
RESUMABLE_KEYS = ('train.num_steps', 'train.log_every', 'train.ckpt_every', 'train.eval_every',
                  'train.eval_max_images', 'train.keep_checkpoints', 'train.num_overlays',
                  'train.prefetch', 'train.max_nonfinite', 'data.num_workers', 'data.frame_cache',
                  'eval.')


def flat_config(cfg: ml_collections.ConfigDict) -> dict:
  """{'a.b': value} of a config, values as JSON gives them back (tuples as lists)."""
  return traverse_util.flatten_dict(json.loads(cfg.to_json()), sep='.')


def model_differences(saved, cfg) -> dict[str, tuple]:
  """{key: (value in `saved`, value in `cfg`)} of the keys in which config `cfg` trains another
  model than config `saved`: every differing key but RESUMABLE_KEYS and the data sets' roots
  (sorted; None for a key one of them lacks)."""
  saved, new = flat_config(saved), flat_config(cfg)
  return {key: (saved.get(key), new.get(key)) for key in sorted(set(saved) | set(new))
          if saved.get(key) != new.get(key) and not key.startswith(RESUMABLE_KEYS)
          and not (key.startswith('datasets.') and key.endswith('.root'))}


def check_resume_config(workdir: str, cfg) -> None:
  """UserError if `cfg` (resolved) differs from the config `workdir`'s checkpoints were trained
  with (its config.json) in a key a resumed run may not change (RESUMABLE_KEYS), naming each."""
  changed = model_differences(read_config(workdir), cfg)
  if changed:
    shown = '; '.join(f'{key}: {old!r} -> {new!r}'
                      for key, (old, new) in list(changed.items())[:5])
    more = f' (and {len(changed) - 5} more)' if len(changed) > 5 else ''
    raise UserError(f'{workdir} holds checkpoints trained with another config: {shown}{more}. '
                    'Resume with the config it was trained with (only the training length, '
                    'logging, checkpoint, evaluation and loader settings may change) or train '
                    'in a new workdir')


def read_config(workdir: str) -> ml_collections.ConfigDict:
  """The config a workdir was trained with (keys added since get their defaults);
  FileNotFoundError if it is not a training workdir."""
  path = os.path.join(workdir, 'config.json')
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{workdir} has no config.json: not a training workdir')
  with open(path) as f:
    return config_lib.with_defaults(json.load(f))


def load_for_inference(workdir: str, step: int | None = None):
  """Loads (cfg, model, variables) from a training workdir for evaluation and inference."""
  cfg = read_config(workdir)
  setup = train_state.make_setup(cfg)
  manager = checkpoint_manager(workdir, cfg, read_only=True)
  available = manager.all_steps()
  if not available:
    raise FileNotFoundError(f'no checkpoint in {workdir}/checkpoints')
  if step is not None and step not in available:
    raise FileNotFoundError(f'no checkpoint for step {step} in {workdir}; have {available}')
  try:
    state, _ = restore_checkpoint(manager, setup, step)
  except (ValueError, KeyError, TypeError) as e:
    raise ValueError(f'checkpoint in {workdir} does not match its config.json: {e}') from e
  return cfg, setup.model, train_state.variables(state)


def default_model_dir() -> str:
  """`config.cache_dir()/default_model-<hash>`, the hash (8 hex digits) of the embedded default's
  config: where a changed default trains a model of its own instead of resuming an older one."""
  digest = hashlib.sha256(presets.synthetic_default().to_json(sort_keys=True).encode())
  return os.path.join(config_lib.cache_dir(), f'{DEFAULT_MODEL_DIR}-{digest.hexdigest()[:8]}')


def _trained_default_model() -> str | None:
  """A finished `default_model-*` workdir of the cache whose config trains the embedded
  default's model (`model_differences` empty; keys added since it trained get their defaults,
  so a new option that is off keeps it), `default_model_dir()` first; None if there is none."""
  wanted = presets.synthetic_default()
  first = default_model_dir()
  others = sorted(glob.glob(os.path.join(config_lib.cache_dir(), f'{DEFAULT_MODEL_DIR}-*')))
  for workdir in [first] + [w for w in others if w != first]:
    if not os.path.isfile(os.path.join(workdir, 'final_metrics.json')):
      continue
    try:
      if not model_differences(read_config(workdir), wanted):
        return workdir
    except (OSError, ValueError, KeyError):   # an unreadable config.json: not this model
      continue
  return None


def default_model_workdir(progress: bool = True) -> str:
  """The workdir of the embedded default model, trained first if the cache has none
  (`_trained_default_model`): what `infer` and `evaluate_video` run without --workdir/--model.

  Training is `python -m imseg_jax.train --workdir default_model_dir()` in a child process (its
  progress bar shows; 15 to 40 minutes on a 2-core CPU, measured); a run stopped halfway resumes
  the next time. A workdir counts as trained once it has `final_metrics.json`, which training
  writes last.
  """
  trained = _trained_default_model()
  if trained:
    return trained
  workdir = default_model_dir()
  command = [sys.executable, '-m', 'imseg_jax.train', '--workdir', workdir]
  if not progress:
    command.append('--no-progress')
  print(f'no --workdir or --model given: training the embedded default model once into {workdir} '
        '(15 to 40 minutes on a 2-core CPU; later runs reuse it, and a stopped run resumes)',
        flush=True)
  done = subprocess.run(command, check=False)
  if done.returncode or not os.path.isfile(os.path.join(workdir, 'final_metrics.json')):
    raise RunError(f'training the default model into {workdir} did not finish (exit code '
                   f'{done.returncode}); run the same command again to resume it')
  return workdir
