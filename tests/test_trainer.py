"""Training: loss goes down, task alternation and head isolation, NaN skipping, exact resume and
checkpoint robustness (a checkpoint of 4 fake CPU devices restores on one). Data-parallel
equality, jit sharding and pmap, is in test_multihost: four devices over two processes."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imseg_jax import checkpoints
from imseg_jax import config as config_lib
from imseg_jax import errors
from imseg_jax import train_state
from imseg_jax import trainer
from imseg_jax.data import datasets

TINY = 'configs/synthetic/tiny.py'


def tiny_config(repo_root, arg='rgb_of', **overrides):
  cfg = config_lib.load_config(str(repo_root / TINY) + ':' + arg)
  for key, value in overrides.items():
    config_lib.apply_override(cfg, f'{key}={value}')
  return cfg


@pytest.fixture(scope='module')
def multitask(repo_root, cache):
  """A resolved multi-task config with frozen BatchNorm, its setup, runner and a batch per task."""
  cfg = datasets.resolve_datasets(tiny_config(repo_root, 'multitask', **{
      'train.lr': 0.05, 'train.warmup_steps': 0, 'model.frozen_bn': True}))
  setup = train_state.make_setup(cfg)
  runner = trainer.Runner(setup)
  iterators = trainer.make_train_iterators(cfg)
  batches = {h: runner.shard_batch(trainer.model_batch(next(it))) for h, it in iterators.items()}
  return cfg, setup, runner, batches


def _leaves_equal(a, b):
  return all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a),
                                                  jax.tree_util.tree_leaves(b)))


def test_task_schedule_alternates_k_steps(repo_root):
  cfg = tiny_config(repo_root, 'multitask')
  cfg.model.heads = ('semantic', 'motion')
  cfg.train.tasks.semantic.steps = 2
  cfg.train.tasks.motion.steps = 3
  assert trainer.task_schedule(cfg) == ['semantic'] * 2 + ['motion'] * 3
  cfg.train.tasks.motion.steps = 0
  with pytest.raises(ValueError, match='steps must be >= 1'):
    trainer.task_schedule(cfg)


def test_runs_of_one_config_share_the_jitted_step(repo_root):
  mesh = trainer.make_mesh()
  step = lambda cfg, task='motion': trainer.jitted_step(train_state.make_setup(cfg), mesh, task)
  first = step(tiny_config(repo_root))
  assert step(tiny_config(repo_root)) is first                # an equal config, another setup
  assert step(tiny_config(repo_root, **{'train.lr': 0.5})) is not first
  assert step(tiny_config(repo_root, 'multitask'), 'semantic') is not first


def test_lr_schedule_warmup_and_decay():
  cfg = config_lib.base_config().train
  cfg.lr, cfg.warmup_init, cfg.warmup_steps, cfg.lr_steps = 1e-3, 1e-4, 10, (20, 30)
  lr = train_state.lr_schedule(cfg)
  assert np.isclose(lr(0), 1e-4) and np.isclose(lr(5), 5.5e-4)
  assert np.isclose(lr(15), 1e-3) and np.isclose(lr(25), 1e-4) and np.isclose(lr(35), 1e-5)


def test_step_updates_trunk_and_own_head_only(multitask):
  cfg, setup, runner, batches = multitask
  for task, other in (('motion', 'semantic_head'), ('semantic', 'motion_head')):
    state = train_state.init_state(setup, jax.random.key(0))
    before = jax.device_get(state)
    new_state, metrics = runner.step(runner.replicate(state), batches[task], jax.random.key(1),
                                     task)
    after = jax.device_get(new_state)
    assert int(metrics['nonfinite']) == 0
    own = config_lib.head_params_key(task)
    assert not _leaves_equal(after.params['trunk'], before.params['trunk'])
    assert not _leaves_equal(after.params[own], before.params[own])
    # The other head: parameters and optimiser state (momentum, weight decay) exactly unchanged.
    assert _leaves_equal(after.params[other], before.params[other])
    assert _leaves_equal(after.opt_state[other], before.opt_state[other])
    assert int(after.step) == 1
    # Frozen BatchNorm: its scale and bias stay fixed too; the convs around them train.
    paths = jax.tree_util.tree_leaves_with_path(before.params['trunk'])
    new_leaves = jax.tree_util.tree_leaves(after.params['trunk'])
    bn = [np.array_equal(v, w) for (p, v), w in zip(paths, new_leaves) if '/bn/' in
          '/'.join(str(k.key) for k in p)]
    assert bn and all(bn)


def test_nonfinite_loss_skips_update(multitask):
  cfg, setup, runner, batches = multitask
  state = runner.replicate(train_state.init_state(setup, jax.random.key(0)))
  before = jax.device_get(state)
  bad = dict(batches['motion'])
  bad['image'] = bad['image'] * jnp.nan
  new_state, metrics = runner.step(state, runner.shard_batch(jax.device_get(bad)),
                                   jax.random.key(1), 'motion')
  after = jax.device_get(new_state)
  assert int(metrics['nonfinite']) == 1 and int(after.nonfinite_streak) == 1
  assert _leaves_equal(after.params, before.params)
  assert _leaves_equal(after.opt_state, before.opt_state)


def test_loss_goes_down_on_repeated_batch(multitask):
  cfg, setup, runner, batches = multitask
  state = runner.replicate(train_state.init_state(setup, jax.random.key(0)))
  losses = []
  for i in range(12):
    state, metrics = runner.step(state, batches['motion'], jax.random.key(i), 'motion')
    losses.append(float(metrics['loss']))
  assert np.all(np.isfinite(losses))
  assert np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3]), losses


def test_frame_dropout_shows_motion_steps_the_mean_colour_and_leaves_semantic_steps(multitask):
  """With train.frame_dropout 1 a motion step is the plain step on frames of the mean colour (0
  after normalisation); a semantic step is the plain step."""
  cfg, setup, runner, batches = multitask
  dropping = cfg.copy_and_resolve_references()
  dropping.train.frame_dropout = 1.0
  drop_runner = trainer.Runner(train_state.make_setup(dropping))
  state = lambda: train_state.init_state(setup, jax.random.key(0))  # a step donates its state
  for task in ('motion', 'semantic'):
    plain = dict(batches[task])
    if task == 'motion':
      plain['image'] = jnp.zeros_like(plain['image'])
    expected, _ = runner.step(runner.replicate(state()),
                              runner.shard_batch(jax.device_get(plain)), jax.random.key(1), task)
    got, _ = drop_runner.step(drop_runner.replicate(state()), batches[task], jax.random.key(1),
                              task)
    assert _leaves_equal(jax.device_get(got.params), jax.device_get(expected.params)), task


def test_frame_dropout_is_checked(repo_root):
  cfg = tiny_config(repo_root, 'rgb_rgb', **{'train.frame_dropout': 0.5})
  with pytest.raises(ValueError, match="frame_dropout is 0.5 but model.motion_mode is 'rgb_rgb'"):
    config_lib.check_config(cfg)
  cfg = tiny_config(repo_root, **{'train.frame_dropout': 1.5})
  with pytest.raises(ValueError, match=r'frame_dropout must be a probability in \[0, 1\]'):
    config_lib.check_config(cfg)


class _Wrapped:
  """A training iterator that calls `hook(n, batch)` on its n-th batch (from 1)."""

  def __init__(self, it, hook):
    self.it, self.hook, self.n = it, hook, 0

  def __next__(self):
    self.n += 1
    return self.hook(self.n, next(self.it))

  def get_state(self):
    return self.it.get_state()

  def set_state(self, state):
    self.it.set_state(state)


def _hook_iterators(monkeypatch, hook):
  make = trainer.make_train_iterators
  monkeypatch.setattr(trainer, 'make_train_iterators',
                      lambda cfg: {h: _Wrapped(it, hook) for h, it in make(cfg).items()})


def test_sigint_checkpoints_and_resume_equals_uninterrupted(repo_root, cache, tmp_path,
                                                            monkeypatch):
  overrides = {'train.num_steps': 6, 'train.ckpt_every': 100, 'train.eval_max_images': 2}
  full = tiny_config(repo_root, **overrides)
  trainer.train_and_evaluate(full, str(tmp_path / 'full'), progress=False)

  def interrupt(n, batch):
    # Batch n feeds step n - 1 and is read (train.prefetch = 2 ahead) while step n - 3 runs:
    # SIGINT then, and the run saves after that step (3 steps done) and stops.
    if n == 5:
      os.kill(os.getpid(), signal.SIGINT)
    return batch

  with monkeypatch.context() as patch:
    _hook_iterators(patch, interrupt)
    interrupted = tiny_config(repo_root, **overrides)
    assert trainer.train_and_evaluate(interrupted, str(tmp_path / 'resumed'), progress=False) == {}
  manager = checkpoints.checkpoint_manager(str(tmp_path / 'resumed'), interrupted, read_only=True)
  assert manager.all_steps() == [3]
  results = trainer.train_and_evaluate(interrupted, str(tmp_path / 'resumed'), progress=False)
  assert 'motion/mask_AP50' in results
  _, _, full_vars = checkpoints.load_for_inference(str(tmp_path / 'full'))
  _, _, resumed_vars = checkpoints.load_for_inference(str(tmp_path / 'resumed'))
  for a, b in zip(jax.tree_util.tree_leaves(full_vars), jax.tree_util.tree_leaves(resumed_vars)):
    np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)
  lines = (tmp_path / 'resumed' / 'metrics.jsonl').read_text().splitlines()
  assert any('val/motion/mask_AP50' in json.loads(line) for line in lines)
  config = json.loads((tmp_path / 'resumed' / 'config.json').read_text())
  assert config['datasets']['main']['root'].startswith(str(cache))
  assert len(list((tmp_path / 'resumed' / 'overlays').glob('*.png'))) == 2

  # Resuming under another learning rate and model is refused, naming the keys, before anything
  # is written; a longer run with other logging is a resume.
  changed = tiny_config(repo_root, **overrides, **{'train.lr': 0.5, 'model.num_prototypes': 4})
  with pytest.raises(errors.UserError, match=r"trained with another config: "
                     r"model.num_prototypes: 8 -> 4; train.lr: 0.001 -> 0.5\. Resume"):
    trainer.train_and_evaluate(changed, str(tmp_path / 'resumed'), progress=False)
  assert json.loads((tmp_path / 'resumed' / 'config.json').read_text()) == config
  checkpoints.check_resume_config(str(tmp_path / 'resumed'), tiny_config(
      repo_root, **dict(overrides, **{'train.num_steps': 9, 'train.log_every': 3})))


def test_consecutive_nonfinite_losses_stop_the_run(repo_root, cache, tmp_path, monkeypatch):
  cfg = tiny_config(repo_root, **{'train.num_steps': 6, 'train.max_nonfinite': 2})
  _hook_iterators(monkeypatch, lambda n, b: dict(b, image=b['image'] * np.nan) if n > 1 else b)
  with pytest.raises(errors.TrainingError, match='2 consecutive steps had a non-finite loss'):
    trainer.train_and_evaluate(cfg, str(tmp_path / 'nan'), progress=False)
  # The checkpoint written on the way out holds the last finite parameters.
  _, _, variables = checkpoints.load_for_inference(str(tmp_path / 'nan'))
  assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(variables))


def test_interrupted_save_leaves_previous_checkpoint_loadable(repo_root, cache, tmp_path):
  cfg = tiny_config(repo_root, **{'train.num_steps': 2, 'train.eval_max_images': 1})
  workdir = tmp_path / 'run'
  trainer.train_and_evaluate(cfg, str(workdir), progress=False)
  # A save killed before its atomic rename leaves only a temporary directory behind.
  partial = workdir / 'checkpoints' / '7.orbax-checkpoint-tmp-1234'
  (partial / 'state').mkdir(parents=True)
  (partial / 'state' / 'garbage').write_bytes(b'\0' * 10)
  _, _, variables = checkpoints.load_for_inference(str(workdir))
  assert jax.tree_util.tree_leaves(variables)
  manager = checkpoints.checkpoint_manager(str(workdir), checkpoints.read_config(str(workdir)),
                                           read_only=True)
  assert manager.latest_step() == 2


def test_load_for_inference_errors(tmp_path):
  with pytest.raises(FileNotFoundError, match='config.json'):
    checkpoints.load_for_inference(str(tmp_path))


SAVE_ON_FOUR_DEVICES = textwrap.dedent('''
    import sys
    import jax
    jax.config.update('jax_num_cpu_devices', 4)
    from imseg_jax import checkpoints, config as config_lib, train_state, trainer
    cfg = config_lib.load_config(sys.argv[1])
    workdir = sys.argv[2]
    checkpoints.write_config(workdir, cfg)
    setup = train_state.make_setup(cfg)
    state = trainer.Runner(setup).replicate(train_state.init_state(setup, jax.random.key(0)))
    assert len(state.step.sharding.device_set) == 4
    manager = checkpoints.checkpoint_manager(workdir, cfg)
    checkpoints.save_checkpoint(manager, state, {'motion': {}})
    manager.wait_until_finished()
''')


def test_a_checkpoint_written_on_four_devices_restores_on_one(repo_root, tmp_path):
  script, workdir = tmp_path / 'save.py', tmp_path / 'workdir'
  script.write_text(SAVE_ON_FOUR_DEVICES)
  workdir.mkdir()
  env = dict(os.environ, PYTHONPATH=str(repo_root))
  out = subprocess.run([sys.executable, str(script), str(repo_root / TINY), str(workdir)],
                       capture_output=True, text=True, env=env, cwd=repo_root, timeout=600)
  assert out.returncode == 0, out.stderr[-3000:]
  assert len(jax.devices()) == 1
  cfg, _, variables = checkpoints.load_for_inference(str(workdir))
  setup = train_state.make_setup(cfg)
  expected = train_state.variables(train_state.init_state(setup, jax.random.key(0)))
  for a, b in zip(jax.tree_util.tree_leaves(variables), jax.tree_util.tree_leaves(expected)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_global_batch_must_split_over_every_device():
  assert trainer.local_batch_size(8, devices=4, processes=2) == 4
  assert trainer.local_batch_size(4, devices=1, processes=1) == 4
  with pytest.raises(ValueError, match='batch_size 4 does not split evenly over the 8 devices'):
    trainer.local_batch_size(4, devices=8, processes=1)


class _Counter:
  """An iterator of batches {'image': [k]} whose state is the number given."""

  def __init__(self):
    self.k = 0

  def __next__(self):
    self.k += 1
    return {'image': np.array([self.k]), 'image_id': np.array([self.k])}

  def get_state(self):
    return {'next_index': self.k}


def test_device_batches_read_ahead_and_checkpoint_the_batches_taken():
  runner = types.SimpleNamespace(cycle=['semantic', 'semantic', 'motion'],
                                 shard_batch=lambda batch: batch)
  iterators = {'semantic': _Counter(), 'motion': _Counter()}
  batches = trainer.DeviceBatches(runner, iterators, 4, depth=2, end=7)
  task, batch = batches.take(4)              # step 4: cycle[1]
  assert task == 'semantic' and batch.keys() == {'image'} and batch['image'][0] == 1
  batches.read_ahead()                       # steps 5 (motion) and 6 (semantic) read ahead
  assert iterators['semantic'].k == 2 and iterators['motion'].k == 1
  assert batches.get_states() == {'semantic': {'next_index': 1}, 'motion': {'next_index': 0}}
  assert batches.take(5)[0] == 'motion'
  batches.read_ahead()                       # nothing at or past `end`
  assert iterators['semantic'].k == 2
  assert batches.get_states() == {'semantic': {'next_index': 1}, 'motion': {'next_index': 1}}
  with pytest.raises(ValueError, match='step 7'):
    batches.take(7)
  with pytest.raises(ValueError, match='train.prefetch'):
    trainer.DeviceBatches(runner, iterators, 0, depth=-1, end=1)
