"""Functional training: TrainState, the pure train step, task alternation, checkpoints, logging.

The train step is one pure function `train_step(setup, state, batch, rng, task)`. The default runner jits
it with the batch sharded over a `data` mesh axis of every device (all hosts), so XLA averages the
gradients; `jax.pmap(functools.partial(train_step, ..., axis_name='data'), axis_name='data')` runs
the same function per device, its loss normalisers and gradients reduced over the named axis.

Multi-task training (the paper's alternation): `model.heads` lists the tasks in order; task `h`
runs `train.tasks.<h>.steps` consecutive steps on its dataset, then the next task. A step updates
the shared trunk and its own head only: the parameters are split into `trunk` and one part per
head, each with its own optimiser state, and the other head's part is not touched at all.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import signal
import time
from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers

from imseg_jax import anchors as anchors_lib
from imseg_jax import losses
from imseg_jax.models import pretrained
from imseg_jax.models import yolact

HEAD_PARTS = {'motion': 'motion_head', 'semantic': 'semantic_head'}


class TrainingError(RuntimeError):
  """A run that cannot go on (too many non-finite losses, bad config)."""


@flax.struct.dataclass
class TrainState:
  step: jax.Array               # int32 scalar
  params: Any                   # {'trunk': ..., 'motion_head': ..., 'semantic_head': ...}
  batch_stats: Any
  opt_state: Any                # one optax state per part of `params`
  rng: jax.Array                # base key; step keys are fold_in(rng, step)
  nonfinite_streak: jax.Array   # consecutive skipped (non-finite) steps


# ----------------------------------------------------------------------------- parameters


def split_params(params) -> dict:
  """Splits the model's parameter tree into the shared trunk and one part per head."""
  parts = {'trunk': {k: v for k, v in params.items() if k not in HEAD_PARTS.values()}}
  for part in HEAD_PARTS.values():
    if part in params:
      parts[part] = params[part]
  return parts


def merge_params(parts) -> dict:
  """Inverse of `split_params`: the tree `model.apply` takes."""
  merged = dict(parts['trunk'])
  merged.update({k: v for k, v in parts.items() if k != 'trunk'})
  return merged


def trainable_labels(trunk_params, model_cfg) -> Any:
  """'train' / 'frozen' label per trunk leaf.

  Frozen: the first `model.freeze_stages` backbone stages, and with `model.frozen_bn` every
  BatchNorm scale and bias too (as YOLACT freezes BatchNorm entirely: statistics and affine).
  """
  prefixes = yolact.frozen_stage_prefixes(model_cfg)

  def label(path, _):
    name = '/'.join(str(getattr(k, 'key', k)) for k in path)
    frozen = any(name.startswith(p) for p in prefixes) or (model_cfg.frozen_bn and '/bn/' in name)
    return 'frozen' if frozen else 'train'

  return jax.tree_util.tree_map_with_path(label, trunk_params)


# ----------------------------------------------------------------------------- optimiser


def lr_schedule(train_cfg) -> Callable[[jax.Array], jax.Array]:
  """Linear warm-up from `warmup_init` to `lr`, then /`1/lr_decay` at each of `lr_steps`."""
  boundaries = {int(s): float(train_cfg.lr_decay) for s in train_cfg.lr_steps}
  decay = optax.piecewise_constant_schedule(float(train_cfg.lr), boundaries)
  warmup = int(train_cfg.warmup_steps)
  if warmup <= 0:
    return decay
  ramp = optax.linear_schedule(float(train_cfg.warmup_init), float(train_cfg.lr), warmup)
  return lambda step: jnp.where(step < warmup, ramp(step), decay(step))


def part_optimizer(train_cfg) -> optax.GradientTransformation:
  """The per-part update direction (scaled by -lr outside, so lr follows the global step)."""
  name = train_cfg.optimizer
  if name == 'sgd':
    # torch.optim.SGD semantics: buf = momentum * buf + (g + wd * p); p -= lr * buf.
    return optax.chain(optax.add_decayed_weights(train_cfg.weight_decay),
                       optax.trace(decay=train_cfg.momentum))
  if name == 'adamw':
    return optax.chain(optax.scale_by_adam(), optax.add_decayed_weights(train_cfg.weight_decay))
  raise ValueError(f"train.optimizer must be 'sgd' or 'adamw', got {name!r}")


def _part_transforms(cfg, parts):
  """One optax transform per part; frozen trunk leaves get zero updates and no state."""
  base = part_optimizer(cfg.train)
  txs = {name: base for name in parts}
  txs['trunk'] = optax.multi_transform(
      {'train': base, 'frozen': optax.set_to_zero()},
      trainable_labels(parts['trunk'], cfg.model))
  return txs


# ----------------------------------------------------------------------------- setup


@dataclasses.dataclass(frozen=True)
class Setup:
  """Everything static a run needs: the config, the model, anchors and optimiser transforms."""
  cfg: ml_collections.ConfigDict
  model: Any
  anchors: np.ndarray
  txs: dict
  schedule: Callable


def num_semantic_classes(cfg) -> int:
  return len(cfg.data.categories)


def _init_variables(model, cfg, rng):
  return yolact.init_variables(model, rng, cfg.data.height, cfg.data.width,
                               yolact.motion_channels(cfg.model))


def make_setup(cfg) -> Setup:
  """Builds the model, anchors and optimiser transforms (from the parameter shapes alone)."""
  for head in cfg.model.heads:
    if head not in HEAD_PARTS:
      raise ValueError(f'model.heads has unknown head {head!r}; valid: {tuple(HEAD_PARTS)}')
  model = yolact.build_model(cfg.model, num_semantic_classes(cfg))
  anchors = anchors_lib.make_anchors(cfg.model, cfg.data.height, cfg.data.width)
  shapes = jax.eval_shape(functools.partial(_init_variables, model, cfg), jax.random.key(0))
  txs = _part_transforms(cfg, split_params(flax.core.unfreeze(shapes['params'])))
  return Setup(cfg=cfg, model=model, anchors=anchors, txs=txs, schedule=lr_schedule(cfg.train))


def init_state(setup: Setup, rng: jax.Array, load_pretrained: bool = True) -> TrainState:
  """Initialises parameters, batch statistics and the per-part optimiser states.

  With `model.pretrained` set (and `load_pretrained`), every backbone starts from those
  torchvision ImageNet weights (`models/pretrained.py`) instead of its random initialisation.
  """
  init_rng, state_rng = jax.random.split(rng)
  variables = _init_variables(setup.model, setup.cfg, init_rng)
  if load_pretrained and setup.cfg.model.pretrained:
    variables = pretrained.load_pretrained(variables, setup.cfg.model, setup.cfg.model.pretrained)
  parts = split_params(flax.core.unfreeze(variables['params']))
  opt_state = {name: setup.txs[name].init(p) for name, p in parts.items()}
  return TrainState(step=jnp.zeros((), jnp.int32), params=parts,
                    batch_stats=flax.core.unfreeze(variables.get('batch_stats', {})),
                    opt_state=opt_state, rng=state_rng,
                    nonfinite_streak=jnp.zeros((), jnp.int32))


def abstract_state(setup: Setup) -> TrainState:
  """Shapes and dtypes of the state, for restoring a checkpoint without initialising twice."""
  return jax.eval_shape(functools.partial(init_state, setup, load_pretrained=False),
                        jax.random.key(0))


# ----------------------------------------------------------------------------- train step


def train_step(setup: Setup, state: TrainState, batch: dict, rng: jax.Array, task: str,
               axis_name: str | None = None) -> tuple[TrainState, dict]:
  """One SGD step of `task` on `batch`: updates the trunk and `task`'s head, nothing else.

  Pure: the same inputs give the same outputs. A non-finite loss or gradient leaves the state
  unchanged (the step counter still advances) and is counted in `nonfinite_streak`.
  """
  cfg = setup.cfg
  head_part = HEAD_PARTS[task]
  trained = ('trunk', head_part)
  mutable = [] if cfg.model.frozen_bn else ['batch_stats']

  def loss_fn(trained_params):
    params = merge_params({**state.params, **trained_params})
    variables = {'params': params, 'batch_stats': state.batch_stats}
    outputs, new_vars = setup.model.apply(variables, batch['image'], batch.get('motion'),
                                          train=True, mutable=mutable)
    targets = losses.task_targets(batch, task)
    loss, terms = losses.head_loss(outputs[task], outputs['prototypes'], targets, setup.anchors,
                                   cfg.loss, rng, axis_name=axis_name)
    return loss, (terms, new_vars.get('batch_stats', state.batch_stats))

  trained_params = {k: state.params[k] for k in trained}
  (loss, (terms, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(trained_params)
  if axis_name is not None:
    # Each device's loss is its share of the global loss (normalisers are global): sum them.
    grads = jax.lax.psum(grads, axis_name)
    batch_stats = jax.lax.pmean(batch_stats, axis_name)
    loss = jax.lax.psum(loss, axis_name)
    terms = jax.lax.psum(terms, axis_name)
  grad_norm = optax.tree.norm(grads)
  if cfg.train.grad_clip > 0:
    scale = jnp.where(grad_norm > cfg.train.grad_clip,
                      cfg.train.grad_clip / (grad_norm + 1e-12), 1.0)
    grads = jax.tree_util.tree_map(lambda g: g * scale, grads)

  lr = setup.schedule(state.step)
  new_params = dict(state.params)
  new_opt_state = dict(state.opt_state)
  for part in trained:
    updates, new_opt_state[part] = setup.txs[part].update(grads[part], state.opt_state[part],
                                                          state.params[part])
    new_params[part] = jax.tree_util.tree_map(lambda p, u: p - lr * u, state.params[part], updates)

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


class Runner:
  """Jits `train_step` once per task with the batch sharded over the mesh's `data` axis."""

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
    return jax.device_put(state, self.replicated)

  def step(self, state, batch, rng, task):
    if task not in self._steps:
      self._steps[task] = jax.jit(
          functools.partial(train_step, self.setup, task=task),
          in_shardings=(self.replicated, self.data_sharding, self.replicated),
          out_shardings=(self.replicated, self.replicated), donate_argnums=(0,))
    return self._steps[task](state, batch, rng)

  def step_at(self, state, iterators: dict, step: int):
    """Runs step `step` of the task schedule: its task's next batch from `iterators` (one per
    task), with the state's rng folded with the step. Returns (task, new state, metrics)."""
    task = self.cycle[step % len(self.cycle)]
    batch = self.shard_batch(model_batch(next(iterators[task])))
    state, metrics = self.step(state, batch, jax.random.fold_in(state.rng, step), task)
    return task, state, metrics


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


# ----------------------------------------------------------------------------- checkpoints


def _best_metric_key(cfg) -> str:
  head = 'motion' if 'motion' in cfg.model.heads else cfg.model.heads[0]
  return f'{head}/mask_AP50'


def checkpoint_manager(workdir: str, cfg, read_only: bool = False) -> ocp.CheckpointManager:
  """Keeps the last `keep_checkpoints` checkpoints plus the best one by validation mask AP50."""
  key = _best_metric_key(cfg)
  policy = checkpoint_managers.AnyPreservationPolicy([
      checkpoint_managers.LatestN(n=int(cfg.train.keep_checkpoints)),
      checkpoint_managers.BestN(get_metric_fn=lambda m: m[key], n=1,
                                keep_checkpoints_without_metrics=False),
  ])
  options = ocp.CheckpointManagerOptions(preservation_policy=policy, read_only=read_only,
                                         create=not read_only, cleanup_tmp_directories=True)
  return ocp.CheckpointManager(os.path.join(os.path.abspath(workdir), 'checkpoints'),
                               options=options, item_names=('state', 'data'))


def save_checkpoint(manager, state: TrainState, data_state: dict, metrics: dict | None = None):
  step = int(jax.device_get(state.step))
  manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                             data=ocp.args.JsonSave(data_state)),
               metrics=metrics, force=True)


def restore_checkpoint(manager, setup: Setup, step: int | None = None):
  """Returns (state, data_state) of `step` (default: the latest)."""
  step = manager.latest_step() if step is None else step
  if step is None:
    raise FileNotFoundError(f'no checkpoint in {manager.directory}')
  target = abstract_state(setup)
  restored = manager.restore(step, args=ocp.args.Composite(
      state=ocp.args.StandardRestore(target), data=ocp.args.JsonRestore()))
  return restored.state, restored.data


def write_config(workdir: str, cfg) -> str:
  path = os.path.join(workdir, 'config.json')
  with open(path, 'w') as f:
    f.write(cfg.to_json(indent=2, sort_keys=True))
  return path


def read_config(workdir: str) -> ml_collections.ConfigDict:
  path = os.path.join(workdir, 'config.json')
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{workdir} has no config.json: not a training workdir')
  with open(path) as f:
    return ml_collections.ConfigDict(json.load(f))


def load_for_inference(workdir: str, step: int | None = None):
  """Loads (cfg, model, variables) from a training workdir for evaluation and inference."""
  cfg = read_config(workdir)
  setup = make_setup(cfg)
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
  variables = {'params': merge_params(state.params), 'batch_stats': state.batch_stats}
  return cfg, setup.model, variables


# ----------------------------------------------------------------------------- the training loop


def cache_dir() -> str:
  """Where generated data sets are cached: $IMSEG_JAX_CACHE or ~/.cache/imseg_jax."""
  return os.environ.get('IMSEG_JAX_CACHE', os.path.join(os.path.expanduser('~'), '.cache',
                                                        'imseg_jax'))


def resolve_datasets(cfg, progress: bool = True) -> ml_collections.ConfigDict:
  """Returns a copy of `cfg` whose datasets all have a root; '' makes the synthetic set (cached)."""
  from imseg_jax.data import synthetic
  cfg = ml_collections.ConfigDict(cfg.to_dict())
  for name in cfg.datasets:
    ds = cfg.datasets[name]
    if ds.root:
      if not os.path.isdir(ds.root):
        raise FileNotFoundError(f'datasets.{name}.root {ds.root!r} is not a directory')
      continue
    s = ds.synthetic
    key = (f'{s.num_train}-{s.num_val}-{s.height}x{s.width}-seed{s.seed}-neg{s.negative_fraction}'
           f'-sep{s.min_separation}')
    root = os.path.join(cache_dir(), 'synthetic', key)
    synthetic.ensure_synthetic(root, num_train=s.num_train, num_val=s.num_val, height=s.height,
                               width=s.width, seed=s.seed, negative_fraction=s.negative_fraction,
                               min_separation=s.min_separation, progress=progress)
    ds.root = root
  return cfg


def make_train_iterators(cfg) -> dict:
  """One deterministic, checkpointable training iterator per task (this host's shard)."""
  from imseg_jax.data import pipeline
  if cfg.train.batch_size % jax.process_count():
    raise ValueError(f'train.batch_size {cfg.train.batch_size} is not divisible by the '
                     f'{jax.process_count()} processes')
  local_batch = cfg.train.batch_size // jax.process_count()
  iterators = {}
  for i, head in enumerate(cfg.model.heads):
    ds = cfg.datasets[cfg.train.tasks[head].dataset]
    loader = pipeline.make_loader(ds.root, ds.train_split, cfg.data, cfg.model.motion_mode,
                                  local_batch, train=True, seed=cfg.seed + 1000 * i)
    iterators[head] = iter(loader)
  return iterators


class _StopFlag:
  """Turns SIGINT/SIGTERM into a request to checkpoint and stop after the current step."""

  def __init__(self):
    self.requested = False
    self._previous = {}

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


class MetricLogger:
  """Appends metrics to workdir/metrics.jsonl and writes TensorBoard events (no TensorFlow)."""

  def __init__(self, workdir: str):
    import tensorboardX
    self.path = os.path.join(workdir, 'metrics.jsonl')
    self.tb = tensorboardX.SummaryWriter(os.path.join(workdir, 'tensorboard'))

  def write(self, step: int, metrics: dict):
    scalars = {k: float(v) for k, v in metrics.items()}
    with open(self.path, 'a') as f:
      f.write(json.dumps({'step': step, **scalars}) + '\n')
    for k, v in scalars.items():
      self.tb.add_scalar(k, v, step)
    self.tb.flush()

  def close(self):
    self.tb.close()


def validate(setup: Setup, state: TrainState, cfg, progress: bool) -> dict:
  """Runs the evaluator on the motion (else first) task's validation split; flat metric dict."""
  from imseg_jax import evaluate
  head = 'motion' if 'motion' in cfg.model.heads else cfg.model.heads[0]
  ds = cfg.datasets[cfg.train.tasks[head].dataset]
  variables = {'params': merge_params(state.params), 'batch_stats': state.batch_stats}
  results = evaluate.evaluate_model(setup.model, variables, cfg, ds.root, ds.val_split,
                                    max_images=cfg.train.eval_max_images, progress=progress)
  return evaluate.flatten_metrics(results)


def write_overlays(setup: Setup, state: TrainState, cfg, out_dir: str, progress: bool) -> list:
  """Draws the first `train.num_overlays` validation frames: overlay | GT moving mask | flow."""
  import tqdm
  from imseg_jax import fusion, infer, viz
  from imseg_jax.data import flow as flow_lib
  from imseg_jax.data import format as fmt
  from imseg_jax.data import pipeline
  head = 'motion' if 'motion' in cfg.model.heads else cfg.model.heads[0]
  ds = cfg.datasets[cfg.train.tasks[head].dataset]
  mode = cfg.model.motion_mode
  source = pipeline.open_source(ds.root, ds.val_split, cfg.data.categories, mode == 'rgb_of',
                                cfg.data.flow_source)
  variables = {'params': merge_params(state.params), 'batch_stats': state.batch_stats}
  predictor = infer.Predictor(cfg, setup.model, variables)
  os.makedirs(out_dir, exist_ok=True)
  paths = []
  for i in tqdm.tqdm(range(min(int(cfg.train.num_overlays), len(source))), desc='overlays',
                     disable=not progress):
    raw = source[i]
    motion = {'rgb_of': raw.get('flow'), 'rgb_rgb': raw['pair']}.get(mode)
    dets = predictor(raw['image'], motion, min_score=cfg.eval.moving_score)
    fused = (fusion.fuse(dets['semantic'], dets['motion'])
             if 'semantic' in dets and 'motion' in dets else None)
    moving = raw['masks'][(raw['moving'] == 1) & ~raw['crowd']].any(axis=0)
    panels = [viz.overlay(raw['image'], dets, predictor.class_names, fused),
              np.where(moving[..., None], np.array([255, 64, 64], np.uint8),
                       (raw['image'] * 0.4).astype(np.uint8))]
    if 'flow' in raw:
      panels.append(flow_lib.flow_to_color(raw['flow']))
    path = os.path.join(out_dir, f'{int(raw["image_id"]):06d}.png')
    fmt.write_image(path, np.concatenate(panels, axis=1))
    paths.append(path)
  return paths


def train_and_evaluate(cfg, workdir: str, *, progress: bool = True) -> dict:
  """Trains `cfg` in `workdir` (resuming if it holds checkpoints), then evaluates it.

  SIGINT/SIGTERM stop the run after the current step with a checkpoint. Returns the final
  validation metrics, or {} when the run was stopped early.
  """
  import tqdm
  os.makedirs(workdir, exist_ok=True)
  cfg = resolve_datasets(cfg, progress)
  write_config(workdir, cfg)
  setup = make_setup(cfg)
  runner = Runner(setup)
  iterators = make_train_iterators(cfg)
  manager = checkpoint_manager(workdir, cfg)
  if manager.latest_step() is not None:
    state, data_state = restore_checkpoint(manager, setup)
    for head, it in iterators.items():
      it.set_state(data_state[head])
    print(f'resumed from {workdir} at step {int(state.step)}')
  else:
    state = init_state(setup, jax.random.key(cfg.seed))
  state = runner.replicate(state)
  logger = MetricLogger(workdir)
  step = int(jax.device_get(state.step))
  num_steps = int(cfg.train.num_steps)
  history, pending = [], None
  last_time, last_step = time.time(), step
  data_state = lambda: {h: it.get_state() for h, it in iterators.items()}
  best_key = _best_metric_key(cfg)

  def finish_pending():
    nonlocal history, last_time, last_step
    if pending is None:
      return
    done_step, task, metrics = pending
    metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
    if int(jax.device_get(state.nonfinite_streak)) >= cfg.train.max_nonfinite:
      raise TrainingError(
          f'{cfg.train.max_nonfinite} consecutive steps had a non-finite loss (last at step '
          f'{done_step}, task {task!r}); the last finite state is in {workdir}/checkpoints. '
          'Lower train.lr, enable train.grad_clip or check the data.')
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
      if bar is not None:
        bar.set_postfix({k.split('/')[-1]: f'{v:.3g}' for k, v in logged.items()
                         if k.split('/')[-1] in ('loss', 'conf', 'box', 'mask', 'fp', 'lr',
                                                 'images_per_s')})
      history, last_time, last_step = [], now, done_step

  bar = tqdm.tqdm(total=num_steps, initial=step, desc='train', disable=not progress,
                  dynamic_ncols=True)
  try:
    with _StopFlag() as stop:
      while step < num_steps and not stop.requested:
        task, state, metrics = runner.step_at(state, iterators, step)
        finish_pending()
        pending = (step + 1, task, metrics)
        step += 1
        bar.update(1)
        if cfg.train.eval_every and step % cfg.train.eval_every == 0 and step < num_steps:
          finish_pending()
          pending = None
          results = validate(setup, state, cfg, progress=False)
          logger.write(step, {f'val/{k}': v for k, v in results.items()})
          save_checkpoint(manager, state, data_state(), {best_key: results.get(best_key, 0.0)})
        elif step % cfg.train.ckpt_every == 0:
          save_checkpoint(manager, state, data_state())
      finish_pending()
  except TrainingError:
    save_checkpoint(manager, state, data_state())   # non-finite steps never changed the state
    raise
  finally:
    bar.close()
    manager.wait_until_finished()
  if step < num_steps:
    save_checkpoint(manager, state, data_state())
    manager.wait_until_finished()
    return {}

  results = validate(setup, state, cfg, progress=progress)
  if step not in manager.all_steps():
    save_checkpoint(manager, state, data_state(), {best_key: results.get(best_key, 0.0)})
    manager.wait_until_finished()
  logger.write(step, {f'val/{k}': v for k, v in results.items()})
  logger.close()
  with open(os.path.join(workdir, 'final_metrics.json'), 'w') as f:
    json.dump(results, f, indent=2, sort_keys=True)
  if cfg.train.num_overlays:
    paths = write_overlays(setup, state, cfg, os.path.join(workdir, 'overlays'), progress)
    print(f'wrote {len(paths)} overlays (prediction | GT moving mask | flow) to '
          f'{os.path.join(workdir, "overlays")}')
  return results
