"""The training state and everything static a run needs: parameters, optimiser, schedule, setup.

The parameters are split into the shared `trunk` and one part per head (`motion_head`,
`semantic_head`), each with its own optimiser state, so a step of one task updates the trunk and
its own head and leaves the other head's part untouched. `make_setup` builds the model, anchors
and optimiser transforms from the config alone (parameter shapes via `jax.eval_shape`);
`init_state` initialises a state, `abstract_state` gives its shapes for restoring a checkpoint,
and `variables(state)` the `{'params', 'batch_stats'}` tree that `model.apply` takes.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from imseg_jax import anchors as anchors_lib
from imseg_jax import config as config_lib
from imseg_jax.models import pretrained
from imseg_jax.models import yolact

HEAD_PARTS = tuple(config_lib.head_params_key(head) for head in config_lib.HEADS)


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
  parts = {'trunk': {k: v for k, v in params.items() if k not in HEAD_PARTS}}
  for part in HEAD_PARTS:
    if part in params:
      parts[part] = params[part]
  return parts


def merge_params(parts) -> dict:
  """Inverse of `split_params`: the tree `model.apply` takes."""
  merged = dict(parts['trunk'])
  merged.update({k: v for k, v in parts.items() if k != 'trunk'})
  return merged


def variables(state: TrainState) -> dict:
  """The `{'params', 'batch_stats'}` tree of a state, as `model.apply` takes it."""
  return {'params': merge_params(state.params), 'batch_stats': state.batch_stats}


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
    if head not in config_lib.HEADS:
      raise ValueError(f'model.heads has unknown head {head!r}; valid: {config_lib.HEADS}')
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
