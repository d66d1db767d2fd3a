"""Functional training: the pure train step, data parallelism, task alternation and the loop.

The train step is one pure function `train_step(setup, state, batch, rng, task)` of the state in
`train_state.py`. With `axis_name` it runs per device on that device's shard of the batch, its
loss normalisers, BatchNorm statistics and gradients reduced over the named axis, so it equals
the one-device step on the global batch. The runner maps it with `jax.shard_map` over a `data`
mesh axis of every device of every host; `jax.pmap(functools.partial(train_step, ...,
axis_name='data'), axis_name='data')` runs the same function. The reductions are explicit rather
than left to XLA's partitioner: under two CPU processes the partitioned step (which all-gathers
the batch for OHEM's top-k) gave gradients that differed from one device's by up to 6% and from
run to run, the mapped one equals one device to 4e-6 (tests/test_multihost.py).

Multi-task training (the paper's alternation): `model.heads` lists the tasks in order; task `h`
runs `train.tasks.<h>.steps` consecutive steps on its dataset, then the next task. A step updates
the shared trunk and its own head only: the parameters are split into `trunk` and one part per
head, each with its own optimiser state, and the other head's part is not touched at all.

`train_and_evaluate` is the loop: it resolves the data sets (`data/datasets.py`), resumes from the
workdir's checkpoints (`checkpoints.py`), logs to `metrics.jsonl` and TensorBoard, validates every
`train.eval_every` steps and at the end (`evaluate.validation_metrics`) and draws overlays.

The final state is saved before the final evaluation, and `final_metrics.json` is written last,
after the overlays: a run stopped during its final evaluation keeps every step, and running the
same command again evaluates and draws without training. The best checkpoint (kept besides the
latest ones) is the best by the periodic validations (`train.eval_every`); the final state is
saved without a metric, is always the latest checkpoint, and its metrics are `final_metrics.json`.
"""

from __future__ import annotations

import collections
import functools
import json
import os
import signal
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import tensorboardX
import tqdm

from imseg_jax import checkpoints
from imseg_jax import config as config_lib
from imseg_jax import evaluate
from imseg_jax import hosts
from imseg_jax import losses
from imseg_jax.data import datasets
from imseg_jax.data import files
from imseg_jax.data import pipeline
from imseg_jax.errors import RunError
from imseg_jax.models import layers
from imseg_jax.errors import TrainingError
from imseg_jax.train_state import init_state
from imseg_jax.train_state import make_setup
from imseg_jax.train_state import merge_params
from imseg_jax.train_state import Setup
from imseg_jax.train_state import TrainState
from imseg_jax.train_state import variables



# ----------------------------------------------------------------------------- train step


def update_parts(setup: Setup, state: TrainState, grads: dict,
                 parts) -> tuple[dict, dict, jax.Array]:
  """The optimiser step of the parameter parts `parts` from their `grads`, at the learning rate of
  the state's step: (new params, new optimiser states, lr); the other parts are passed through."""
  lr = setup.schedule(state.step)
  new_params, new_opt_state = dict(state.params), dict(state.opt_state)
  for part in parts:
    updates, new_opt_state[part] = setup.txs[part].update(grads[part], state.opt_state[part],
                                                          state.params[part])
    new_params[part] = jax.tree_util.tree_map(lambda p, u: p - lr * u, state.params[part], updates)
  return new_params, new_opt_state, lr


def train_step(setup: Setup, state: TrainState, batch: dict, rng: jax.Array, task: str,
               axis_name: str | None = None) -> tuple[TrainState, dict]:
  """One SGD step of `task` on `batch`: updates the trunk and `task`'s head, nothing else.

  Pure: the same inputs give the same outputs. A non-finite loss or gradient leaves the state
  unchanged (the step counter still advances) and is counted in `nonfinite_streak`. With
  `train.frame_dropout` p, a motion step shows each sample's frame as the mean colour with
  probability p (drawn from `rng`), so the head learns to find movers from the flow alone.
  """
  cfg = setup.cfg
  head_part = config_lib.head_params_key(task)
  trained = ('trunk', head_part)
  mutable = [] if cfg.model.frozen_bn else ['batch_stats']
  # Stochastic depth (model.drop_path_rate) draws its own keys; the loss keeps `rng` as it was.
  dropout_rng = jax.random.fold_in(rng, 1)
  if axis_name is not None:
    dropout_rng = jax.random.fold_in(dropout_rng, jax.lax.axis_index(axis_name))
  image = batch['image']
  if task == 'motion' and cfg.train.frame_dropout:
    # The mean colour is 0 after normalisation; each device draws for its own samples.
    dropped = jax.random.bernoulli(jax.random.fold_in(dropout_rng, 1), cfg.train.frame_dropout,
                                   image.shape[:1])
    image = jnp.where(dropped[:, None, None, None], jnp.zeros((), image.dtype), image)

  def loss_fn(trained_params):
    params = merge_params({**state.params, **trained_params})
    variables = {'params': params, 'batch_stats': state.batch_stats}
    with layers.batch_axis(axis_name):      # BatchNorm: the global batch's statistics
      outputs, new_vars = setup.model.apply(variables, image, batch.get('motion'),
                                            train=True, mutable=mutable,
                                            rngs={'dropout': dropout_rng})
    targets = losses.task_targets(batch, task)
    loss, terms = losses.head_loss(outputs[task], outputs['prototypes'], targets, setup.anchors,
                                   cfg.loss, rng, axis_name=axis_name)
    return loss, (terms, new_vars.get('batch_stats', state.batch_stats))

  trained_params = {k: state.params[k] for k in trained}
  (loss, (terms, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(trained_params)
  if axis_name is not None:
    # Each device's loss is its share of the global loss (normalisers are global): sum them.
    grads = jax.lax.psum(grads, axis_name)
    loss = jax.lax.psum(loss, axis_name)
    terms = jax.lax.psum(terms, axis_name)
  grad_norm = optax.tree.norm(grads)
  if cfg.train.grad_clip > 0:
    scale = jnp.where(grad_norm > cfg.train.grad_clip,
                      cfg.train.grad_clip / (grad_norm + 1e-12), 1.0)
    grads = jax.tree_util.tree_map(lambda g: g * scale, grads)

  new_params, new_opt_state, lr = update_parts(setup, state, grads, trained)

  finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
  keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)
  new_state = state.replace(
      step=state.step + 1,
      params=keep(new_params, state.params),
      opt_state=keep(new_opt_state, state.opt_state),
      batch_stats=keep(batch_stats, state.batch_stats),
      nonfinite_streak=jnp.where(finite, 0, state.nonfinite_streak + 1))
  metrics = dict(terms, loss=loss, lr=lr, grad_norm=grad_norm,
                 nonfinite=1 - finite.astype(jnp.int32))
  return new_state, metrics


# ----------------------------------------------------------------------------- data parallelism


def make_mesh() -> jax.sharding.Mesh:
  """A 1-D `data` mesh over every device of every host."""
  return jax.sharding.Mesh(np.array(jax.devices()), ('data',))


# The jitted steps made in this process, by (config, mesh, task): a later run of the same config
# in the process (tests, notebooks, an interrupted run resumed) reuses the trace and compilation
# instead of tracing, lowering and loading them from the persistent cache again.
_JITTED_STEPS: dict = {}
_MAX_JITTED_STEPS = 8


def jitted_step(setup: Setup, mesh: jax.sharding.Mesh, task: str):
  """`train_step` of `task` jitted over `mesh`'s `data` axis (the state donated); one per
  config, mesh and task in a process."""
  key = (setup.cfg.to_json(sort_keys=True), mesh, task)
  if key not in _JITTED_STEPS:
    step = functools.partial(train_step, setup, task=task)
    if mesh.size > 1:
      # The outputs are replicated because every value in them is reduced over `data`
      # (`train_step`); tests/test_trainer.py and test_multihost.py check them against one
      # device. One device runs the step unmapped: the same values, 12% faster (measured).
      spec, data = jax.sharding.PartitionSpec(), jax.sharding.PartitionSpec('data')
      step = jax.shard_map(functools.partial(step, axis_name='data'), mesh=mesh,
                           in_specs=(spec, data, spec), out_specs=(spec, spec), check_vma=False)
    if len(_JITTED_STEPS) >= _MAX_JITTED_STEPS:
      del _JITTED_STEPS[next(iter(_JITTED_STEPS))]    # the oldest
    _JITTED_STEPS[key] = jax.jit(step, donate_argnums=(0,),
                                 compiler_options=layers.compiler_options())
  return _JITTED_STEPS[key]


class Runner:
  """Jits `train_step` once per task, mapped over the mesh's `data` axis: the state replicated,
  the batch sharded over the devices of every process."""

  def __init__(self, setup: Setup, mesh: jax.sharding.Mesh | None = None):
    self.setup = setup
    self.mesh = mesh or make_mesh()
    self.replicated = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec())
    self.data_sharding = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec('data'))
    self.cycle = task_schedule(setup.cfg)
    self._steps = {}

  def shard_batch(self, local_batch: dict) -> dict:
    """Assembles each host's local batch into global arrays sharded over `data`."""
    return {k: jax.make_array_from_process_local_data(self.data_sharding, np.asarray(v))
            for k, v in local_batch.items()}

  def replicate(self, state: TrainState) -> TrainState:
    """The state (the same values on every process) replicated over the mesh's devices; built
    from each process's copy, since no process can place arrays on another's devices."""
    return jax.tree_util.tree_map(
        lambda x: jax.make_array_from_callback(x.shape, self.replicated, lambda index: x[index]),
        state)

  def step(self, state, batch, rng, task):
    if task not in self._steps:
      self._steps[task] = jitted_step(self.setup, self.mesh, task)
      if not self.replicated.is_fully_addressable:   # the mesh spans processes: compiled
        # first, then run together (gloo's 30 s, imseg_jax/hosts.py)
        self._steps[task] = self._steps[task].lower(state, batch, rng).compile()
        hosts.barrier(f'imseg_jax.trainer.step.{task}')
    return self._steps[task](state, batch, rng)

  def step_at(self, state, batches: 'DeviceBatches', step: int):
    """Runs step `step` of the task schedule on its batch from `batches`, with the state's rng
    folded with the step, then reads the next batches onto the devices while it runs. Returns
    (task, new state, metrics)."""
    task, batch = batches.take(step)
    state, metrics = self.step(state, batch, jax.random.fold_in(state.rng, step), task)
    batches.read_ahead()
    return task, state, metrics


class DeviceBatches:
  """The batches of the coming steps, each put on the devices while an earlier step runs.

  Step s reads the next batch of its task's iterator (`iterators`, one per task; the task is the
  schedule's, `task_schedule`). `take(s)` hands out step s's batch; `read_ahead()` then reads and
  copies (asynchronously) the batches of up to `depth` further steps, before `end`, so an
  accelerator finds its next batch there and does not wait for the host. `get_states()` is every
  iterator's state as of the batches taken, not those read ahead: a checkpoint resumes exactly.
  """

  def __init__(self, runner: Runner, iterators: dict, step: int, depth: int, end: int):
    if not config_lib.is_int(depth) or depth < 0:
      raise ValueError(f'train.prefetch must be an integer >= 0, got {depth!r}')
    self._runner, self._iterators, self._depth, self._end = runner, iterators, depth, end
    self._ahead = collections.deque()   # (step, task, batch, its iterator's state before it)
    self._next = step                   # the step whose batch is read next

  def _read(self) -> None:
    task = self._runner.cycle[self._next % len(self._runner.cycle)]
    iterator = self._iterators[task]
    before = iterator.get_state()
    batch = self._runner.shard_batch(model_batch(next(iterator)))
    self._ahead.append((self._next, task, batch, before))
    self._next += 1

  def take(self, step: int) -> tuple[str, dict]:
    """(task, batch on the devices) of step `step`, the step after the last one taken."""
    if not self._ahead:
      self._read()
    taken, task, batch, _ = self._ahead.popleft()
    if taken != step:
      raise ValueError(f'DeviceBatches: asked for step {step}, the next batch is step {taken}\'s')
    return task, batch

  def read_ahead(self) -> None:
    while len(self._ahead) < self._depth and self._next < self._end:
      self._read()

  def get_states(self) -> dict:
    states = {task: iterator.get_state() for task, iterator in self._iterators.items()}
    for _, task, _, before in reversed(self._ahead):   # the earliest unread batch's state wins
      states[task] = before
    return states


def model_batch(batch: dict) -> dict:
  """The arrays of a pipeline batch the train step reads (drops host-only keys)."""
  return {k: v for k, v in batch.items() if k != 'image_id'}


# ----------------------------------------------------------------------------- task schedule


def task_schedule(cfg) -> list[str]:
  """One cycle of tasks, e.g. ['semantic']*k + ['motion']*k; step s runs cycle[s % len]."""
  cycle = []
  for head in cfg.model.heads:
    steps = int(cfg.train.tasks[head].steps)
    if steps < 1:
      raise ValueError(f'train.tasks.{head}.steps must be >= 1, got {steps}')
    cycle += [head] * steps
  return cycle


# ----------------------------------------------------------------------------- the training loop


def local_batch_size(batch_size: int, devices: int | None = None,
                     processes: int | None = None) -> int:
  """This process's share of the global `train.batch_size`, which every device must split evenly
  (default: `jax.device_count()` devices over `jax.process_count()` processes)."""
  devices = jax.device_count() if devices is None else devices
  processes = jax.process_count() if processes is None else processes
  if batch_size < 1 or batch_size % devices:
    raise ValueError(
        f'train.batch_size {batch_size} does not split evenly over the {devices} devices: set '
        f'--config.train.batch_size to a multiple of {devices} (and scale train.lr with it: the '
        'learning rate is linear in the batch size)')
  return batch_size // processes


def make_train_iterators(cfg) -> dict:
  """One deterministic, checkpointable training iterator per task (this host's shard), its masks
  at the losses' sizes."""
  local_batch = local_batch_size(int(cfg.train.batch_size))
  sizes = losses.mask_sizes(cfg.model, cfg.data.height, cfg.data.width)
  iterators = {}
  for i, head in enumerate(cfg.model.heads):
    ds = cfg.datasets[cfg.train.tasks[head].dataset]
    loader = pipeline.make_loader(ds.root, ds.train_split, cfg.data, cfg.model.motion_mode,
                                  local_batch, train=True, seed=cfg.seed + 1000 * i,
                                  mask_sizes=sizes)
    iterators[head] = iter(loader)
  return iterators


class _StopFlag:
  """Turns SIGINT/SIGTERM into a request to checkpoint and stop.

  One process stops after the current step. Several stop together: every `every` steps they
  agree (one small collective) whether any of them got a signal, so a signal on one host stops
  all of them at the same step, within `every` steps, with one checkpoint.
  """

  def __init__(self, every: int):
    self.requested = False
    self.every = max(int(every), 1)
    self._previous = {}

  def agreed(self, step: int) -> bool:
    """Whether the run stops before step `step` (the same answer on every process)."""
    if jax.process_count() == 1:
      return self.requested
    return step % self.every == 0 and hosts.any_process(self.requested)

  def __enter__(self):
    for sig in (signal.SIGINT, signal.SIGTERM):
      self._previous[sig] = signal.signal(sig, self._handle)
    return self

  def _handle(self, signum, _):
    self.requested = True
    print(f'\nreceived {signal.Signals(signum).name}: saving a checkpoint and stopping')

  def __exit__(self, *exc):
    for sig, handler in self._previous.items():
      signal.signal(sig, handler)


class _InputWatch:
  """A training iterator that records, per batch, whether its float inputs were all finite, so
  a run stopped by non-finite losses can say whether the data or the optimisation was at fault.
  Delegates `get_state`/`set_state` (checkpoints) to the wrapped iterator."""

  def __init__(self, iterator, flags: list):
    self._iterator, self._flags = iterator, flags

  def __next__(self):
    batch = next(self._iterator)
    self._flags.append(all(np.isfinite(v).all() for v in batch.values()
                           if np.issubdtype(np.asarray(v).dtype, np.floating)))
    return batch

  def get_state(self):
    return self._iterator.get_state()

  def set_state(self, state):
    self._iterator.set_state(state)


class MetricLogger:
  """Appends metrics to workdir/metrics.jsonl and writes TensorBoard events (no TensorFlow); on
  the primary process only (the others' metrics are the same replicated values)."""

  def __init__(self, workdir: str):
    self.path = os.path.join(workdir, 'metrics.jsonl')
    self.tb = (tensorboardX.SummaryWriter(os.path.join(workdir, 'tensorboard'))
               if hosts.is_primary() else None)

  def write(self, step: int, metrics: dict):
    if self.tb is None:
      return
    scalars = {k: float(v) for k, v in metrics.items()}
    with open(self.path, 'a') as f:
      f.write(json.dumps({'step': step, **scalars}) + '\n')
    for k, v in scalars.items():
      self.tb.add_scalar(k, v, step)
    self.tb.flush()

  def close(self):
    if self.tb is not None:
      self.tb.close()


def _gathered_data_state(batches: DeviceBatches) -> dict:
  """The checkpoint's `data` item: every process's pipeline states, in process order."""
  return {'processes': hosts.allgather_json(batches.get_states())}


def _own_data_state(saved: dict, workdir: str) -> dict:
  """This process's pipeline states from a checkpoint's `data` item; RunError if the checkpoint
  was written by another number of processes (their shards of the data differ)."""
  states = saved['processes'] if 'processes' in saved else [saved]   # older one-process format
  if len(states) != jax.process_count():
    raise RunError(f'{workdir}: its latest checkpoint was written by {len(states)} processes; '
                   f'resume it with {len(states)} (now {jax.process_count()}), or train in a new '
                   'workdir')
  return states[jax.process_index()]


def train_and_evaluate(cfg, workdir: str, *, progress: bool = True) -> dict:
  """Trains `cfg` in `workdir` (resuming if it holds checkpoints), then evaluates it.

  SIGINT/SIGTERM stop the run with a checkpoint (`_StopFlag`). Returns the final validation
  metrics, or {} when the run was stopped early. Under several processes (`hosts`) every process
  calls this with the same arguments; the primary alone prints, logs and writes the files.
  """
  config_lib.check_config(cfg)
  primary = hosts.is_primary()
  progress = progress and primary
  os.makedirs(workdir, exist_ok=True)
  cfg = hosts.primary_first(lambda: datasets.resolve_datasets(cfg, progress))
  manager = checkpoints.checkpoint_manager(workdir, cfg)
  if manager.latest_step() is not None:
    checkpoints.check_resume_config(workdir, cfg)
  hosts.barrier('imseg_jax.trainer.config_checked')     # every process read it before it is new
  if primary:
    checkpoints.write_config(workdir, cfg)
  setup = make_setup(cfg)
  runner = Runner(setup)
  finite_inputs = []                           # per batch of this run: were its inputs finite?
  iterators = {head: _InputWatch(it, finite_inputs)
               for head, it in make_train_iterators(cfg).items()}
  if manager.latest_step() is not None:
    state, saved_data = checkpoints.restore_checkpoint(manager, setup,
                                                       sharding=runner.replicated)
    for head, state_of_head in _own_data_state(saved_data, workdir).items():
      iterators[head].set_state(state_of_head)
    if primary:
      print(f'resumed from {workdir} at step {int(state.step)}')
  else:
    state = runner.replicate(init_state(setup, jax.random.key(cfg.seed)))
  logger = MetricLogger(workdir)
  step = first_step = int(jax.device_get(state.step))
  streak = int(jax.device_get(state.nonfinite_streak))
  num_steps = int(cfg.train.num_steps)
  history, pending = [], None
  last_time, last_step = time.time(), step
  batches = DeviceBatches(runner, iterators, step, int(cfg.train.prefetch), num_steps)
  save = lambda metrics=None: checkpoints.save_checkpoint(
      manager, state, _gathered_data_state(batches), metrics)
  best_key = config_lib.best_metric_key(cfg)

  def finish_pending():
    """Reads the metrics of the step dispatched before the last one (so the device is never
    idle waiting for the host), tracks the non-finite streak and logs every `log_every` steps."""
    nonlocal history, last_time, last_step, streak
    if pending is None:
      return
    done_step, task, metrics = pending
    metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
    streak = streak + 1 if metrics['nonfinite'] else 0
    if streak >= cfg.train.max_nonfinite:
      known = finite_inputs[max(done_step - first_step - streak, 0):done_step - first_step]
      bad_inputs = known.count(False)
      cause = (f'{bad_inputs} of them had non-finite inputs (image or motion): check the data '
               '(python -m imseg_jax.data.validate ROOT) and data.flow_scale' if bad_inputs else
               'their inputs were finite: lower train.lr or enable train.grad_clip')
      raise TrainingError(
          f'{streak} consecutive steps had a non-finite loss (the last at step {done_step}, task '
          f'{task!r}); {cause}. The last finite state is in {workdir}/checkpoints.')
    history.append({f'{task}/{k}': v for k, v in metrics.items()})
    if done_step % cfg.train.log_every == 0 or done_step == num_steps:
      now = time.time()
      values = {}
      for h in history:                    # tasks log different keys: average each over its steps
        for k, v in h.items():
          values.setdefault(k, []).append(v)
      logged = {k: float(np.mean(v)) for k, v in values.items()}
      logged['images_per_s'] = (done_step - last_step) * cfg.train.batch_size / max(now - last_time,
                                                                                     1e-9)
      logger.write(done_step, logged)
      bar.set_postfix({k.split('/')[-1]: f'{v:.3g}' for k, v in logged.items()
                       if k.split('/')[-1] in ('loss', 'conf', 'box', 'mask', 'fp', 'lr',
                                               'images_per_s')})
      history, last_time, last_step = [], now, done_step

  bar = tqdm.tqdm(total=num_steps, initial=step, desc='train', disable=not progress,
                  dynamic_ncols=True)
  try:
    with _StopFlag(cfg.train.log_every) as stop:
      while step < num_steps and not stop.agreed(step):
        task, state, metrics = runner.step_at(state, batches, step)
        finish_pending()
        pending = (step + 1, task, metrics)
        step += 1
        bar.update(1)
        if cfg.train.eval_every and step % cfg.train.eval_every == 0 and step < num_steps:
          finish_pending()
          pending = None
          results = evaluate.validation_metrics(setup.model, variables(state), cfg,
                                                progress=False)
          logger.write(step, {f'val/{k}': v for k, v in results.items()})
          save({best_key: results.get(best_key, 0.0)})
        elif step % cfg.train.ckpt_every == 0:
          save()
      finish_pending()
  except TrainingError:
    # Non-finite steps never changed the state: it is the last finite one.
    save()
    raise
  finally:
    bar.close()
    manager.wait_until_finished()
  if step < num_steps:
    save()
    manager.wait_until_finished()
    return {}
  if step not in manager.all_steps():          # before evaluating: a stop now loses no step
    save()
    manager.wait_until_finished()
  results = _final_evaluation(setup, state, cfg, workdir, logger, step, progress)
  hosts.barrier('imseg_jax.trainer.done')      # the primary's files are written
  return results


def _final_evaluation(setup, state, cfg, workdir: str, logger, step: int, progress: bool) -> dict:
  """Validates the trained state, draws the overlays and writes `final_metrics.json` last, so a
  workdir without it (a run stopped while evaluating) is evaluated again by the next run; with
  it, its metrics are returned as they are. Every process validates its shard (the metrics are
  gathered); the primary draws and writes."""
  final_path = os.path.join(workdir, 'final_metrics.json')
  if hosts.any_process(os.path.isfile(final_path)):
    logger.close()
    with open(final_path) as f:
      return json.load(f)
  results = evaluate.validation_metrics(setup.model, variables(state), cfg, progress=progress)
  logger.write(step, {f'val/{k}': v for k, v in results.items()})
  logger.close()
  if not hosts.is_primary():
    return results
  if cfg.train.num_overlays:
    paths = evaluate.write_overlays(setup.model, variables(state), cfg,
                                   os.path.join(workdir, 'overlays'), progress)
    print(f'wrote {len(paths)} overlays (prediction | GT moving mask | flow) to '
          f'{os.path.join(workdir, "overlays")}')
  files.write_json(final_path, results)
  return results
