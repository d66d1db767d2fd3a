"""Two processes training one model on the CPU (jax.distributed with gloo collectives).

Each test launches two local processes that find each other through JAX_COORDINATOR_ADDRESS /
JAX_NUM_PROCESSES / JAX_PROCESS_ID, as two hosts would: a step on a global batch split over their
four devices (two each) equals the one-device step and the `jax.pmap` step; `python -m
imseg_jax.train` run by both writes one set of logs, evaluates over the whole split (the same AP
as a one-process `evaluate`), and a SIGINT to one of them stops both with one checkpoint.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import pytest

from imseg_jax import config as config_lib
from imseg_jax import errors
from imseg_jax import evaluate
from imseg_jax import hosts
from imseg_jax.data import datasets

# The RGB-only tiny model: its train step lowers and compiles in a little less time than the
# two-stream one's (25 against 27 s on the 2-core Xeon), and these jobs compile in every process.
TINY = 'configs/synthetic/tiny.py:rgb'

EQUALITY_SCRIPT = textwrap.dedent('''
    import functools, json, sys, time
    import jax
    jax.config.update('jax_num_cpu_devices', 2)           # two devices per process: four in all
    from imseg_jax import hosts
    hosts.initialize_from_env()
    import jax.numpy as jnp
    import numpy as np
    from imseg_jax import config as config_lib, train_state, trainer
    from imseg_jax.data import datasets, pipeline
    cfg = config_lib.load_config(sys.argv[1])
    cfg.train.batch_size = 4
    cfg = datasets.resolve_datasets(cfg, progress=False)
    assert not cfg.model.frozen_bn            # BatchNorm trains: its statistics are global too
    setup = train_state.make_setup(cfg)
    ds = cfg.datasets.main
    loader = pipeline.make_loader(ds.root, ds.train_split, cfg.data, cfg.model.motion_mode, 4,
                                  train=True, seed=1, shard_index=0, shard_count=1)
    batch = trainer.model_batch(next(iter(loader)))       # the global batch, on both processes
    fresh = lambda: train_state.init_state(setup, jax.random.key(0))   # steps donate their state
    rng = jax.random.key(3)
    i = jax.process_index()
    result = lambda state, metrics: jax.device_get((state.params, state.batch_stats,
                                                    metrics['loss']))
    if i == 1:         # a host that starts its step later than gloo's 30 s connection timeout
      time.sleep(35)
    runner = trainer.Runner(setup)                         # the four devices of both processes
    local = {k: v[2 * i:2 * i + 2] for k, v in batch.items()}
    four = result(*runner.step(runner.replicate(fresh()), runner.shard_batch(local), rng, 'motion'))
    if i == 0:         # the whole batch on one device
      alone = trainer.Runner(setup, jax.sharding.Mesh(np.array(jax.local_devices()[:1]), ('data',)))
      other = result(*alone.step(alone.replicate(fresh()), alone.shard_batch(batch), rng, 'motion'))
    else:              # meanwhile, the whole batch over this process's two devices with jax.pmap
      step = jax.pmap(functools.partial(trainer.train_step, setup, task='motion', axis_name='data'),
                      axis_name='data', devices=jax.local_devices())
      stack = lambda t: jax.tree_util.tree_map(lambda x: jnp.stack([x] * 2), t)
      halves = jax.tree_util.tree_map(lambda x: x.reshape((2, -1) + x.shape[1:]), batch)
      other = jax.tree_util.tree_map(lambda x: x[0], result(*step(stack(fresh()), halves,
                                                                  jnp.stack([rng] * 2))))
    # Largest difference relative to the largest value, over leaves.
    leaves = jax.tree_util.tree_leaves
    err = lambda a, b: max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))
                                 / max(float(np.max(np.abs(np.asarray(x)))), 1.0))
                           for x, y in zip(leaves(a), leaves(b)))
    print(json.dumps({'devices': jax.device_count(), 'processes': jax.process_count(),
                      'params': err(other[0], four[0]), 'batch_stats': err(other[1], four[1]),
                      'loss': err(other[2], four[2]),
                      'moved': err(other[0], jax.device_get(fresh().params))}))
''')


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(('localhost', 0))
    return s.getsockname()[1]


def _launch(argv, repo_root, cache, log_dir, count=2):
  """Starts `count` processes of `argv` as one distributed job; returns (Popen, log path) pairs."""
  address = f'localhost:{_free_port()}'
  procs = []
  for i in range(count):
    env = dict(os.environ, IMSEG_JAX_CACHE=str(cache), PYTHONPATH=str(repo_root),
               JAX_COORDINATOR_ADDRESS=address, JAX_NUM_PROCESSES=str(count),
               JAX_PROCESS_ID=str(i))
    log = log_dir / f'process{i}.log'
    with open(log, 'w') as out:
      procs.append((subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env,
                                     cwd=repo_root), log))
  return procs


# Generous: a guard against a hung job, not a speed check. Sharing the two cores of a Xeon with
# the other pytest worker, the equality launch took 213 s; slower machines need a margin.
LAUNCH_TIMEOUT = 1500


def _wait(procs, timeout=LAUNCH_TIMEOUT):
  """The processes' (return code, output) once all have ended."""
  deadline = time.time() + timeout
  for proc, _ in procs:
    try:
      proc.wait(max(deadline - time.time(), 1))
    except subprocess.TimeoutExpired:
      for p, _ in procs:
        p.kill()
      raise
  return [(proc.returncode, log.read_text()) for proc, log in procs]


@pytest.fixture(scope='module')
def tiny_data(cache, repo_root):
  """The module's cache with the tiny synthetic set made (the processes then only read it)."""
  datasets.resolve_datasets(config_lib.load_config(str(repo_root / TINY)), progress=False)
  return cache


def test_a_step_over_two_processes_equals_one_device_and_pmap(repo_root, tiny_data, tmp_path):
  """Four devices in two processes take one step on a global batch, process 1 starting 35 s
  after process 0. Process 0 compares it with the step on one device and process 1 with
  `jax.pmap` over its two devices, at the same time."""
  script = tmp_path / 'equality.py'
  script.write_text(EQUALITY_SCRIPT)
  results = _wait(_launch([sys.executable, str(script), str(repo_root / TINY)], repo_root,
                          tiny_data, tmp_path))
  for rc, out in results:
    assert rc == 0, out[-3000:]
  for _, out in results:
    result = json.loads(out.strip().splitlines()[-1])
    assert result['devices'] == 4 and result['processes'] == 2
    assert result['moved'] > 1e-4, result          # the step really changed the parameters
    assert result['params'] < 1e-5 and result['batch_stats'] < 1e-5, result
    assert result['loss'] < 1e-5, result


def _train_argv(workdir, *extra):
  return [sys.executable, '-m', 'imseg_jax.train', '--config', TINY, '--workdir', str(workdir),
          '--no-progress', *extra]


def test_two_processes_stop_together_log_once_and_evaluate_the_whole_split(repo_root, tiny_data,
                                                                           tmp_path):
  cache = tiny_data
  workdir = tmp_path / 'work'
  # A SIGINT to process 1 alone, once training runs, stops both at one step with one checkpoint.
  procs = _launch(_train_argv(workdir, '--config.train.num_steps=1000',
                              '--config.train.ckpt_every=1000'), repo_root, cache, tmp_path)
  deadline = time.time() + LAUNCH_TIMEOUT
  while not (workdir / 'metrics.jsonl').exists() and time.time() < deadline:
    assert all(p.poll() is None for p, _ in procs), [log.read_text()[-2000:] for _, log in procs]
    time.sleep(0.5)
  procs[1][0].send_signal(signal.SIGINT)
  results = _wait(procs)
  for rc, out in results:
    assert rc == 0, out[-3000:]
  assert 'received SIGINT' in results[1][1]
  steps = sorted(int(p.name) for p in (workdir / 'checkpoints').iterdir() if p.name.isdigit())
  assert len(steps) == 1 and 0 < steps[0] < 1000, steps
  assert not (workdir / 'final_metrics.json').exists()

  # Resumed by both to a few more steps: trains, evaluates over both shards, and logs once.
  last = steps[0] + 2
  results = _wait(_launch(_train_argv(workdir, f'--config.train.num_steps={last}'), repo_root,
                          cache, tmp_path))
  for rc, out in results:
    assert rc == 0, out[-3000:]
  assert 'final validation metrics' in results[0][1]
  assert 'final validation metrics' not in results[1][1] and 'workdir' not in results[1][1]
  lines = [json.loads(line) for line in (workdir / 'metrics.jsonl').read_text().splitlines()]
  train_steps = [line['step'] for line in lines if not any(k.startswith('val/') for k in line)]
  assert train_steps == list(range(1, last + 1)), train_steps    # one writer: no step twice
  assert [line['step'] for line in lines if 'val/motion/mask_AP' in line] == [last]
  final = json.loads((workdir / 'final_metrics.json').read_text())

  # The AP is over the whole validation split: a one-process evaluation gives the same.
  out = tmp_path / 'eval.json'        # in this process: no interpreter to start
  assert evaluate.main(['--workdir', str(workdir), '--out', str(out), '--no-progress']) == 0
  alone = json.loads(out.read_text())
  assert alone['data']['num_images'] == 8
  for key in ('mask', 'box'):
    for name in ('AP', 'AP50'):
      assert final[f'motion/{key}_{name}'] == pytest.approx(alone['motion'][key][name], abs=1e-9)
  assert final['pixel/moving_iou'] == pytest.approx(alone['pixel']['moving_iou'], abs=1e-9)


@pytest.mark.parametrize('environ, message', [
    ({'JAX_COORDINATOR_ADDRESS': 'localhost:1234'}, 'JAX_NUM_PROCESSES, JAX_PROCESS_ID not'),
    ({'JAX_COORDINATOR_ADDRESS': 'h:1', 'JAX_NUM_PROCESSES': '2', 'JAX_PROCESS_ID': 'x'},
     'must be integers'),
    ({'JAX_COORDINATOR_ADDRESS': 'h:1', 'JAX_NUM_PROCESSES': '2', 'JAX_PROCESS_ID': '2'},
     r'not in \[0, JAX_NUM_PROCESSES=2\)'),
])
def test_a_partial_environment_is_a_clear_error(environ, message):
  with pytest.raises(errors.UserError, match=message):
    hosts.initialize_from_env(environ)


def test_no_environment_is_one_process():
  assert hosts.initialize_from_env({'SLURM_NTASKS': '1', 'SLURM_STEP_NODELIST': 'n1'}) is False
