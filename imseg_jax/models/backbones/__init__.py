"""Backbones by name: each maps an NHWC input to the C3/C4/C5 feature dict the FPN reads.

`get_backbone(name)(x, train)` takes `x` [B, H, W, Cin] (any Cin: 3 for RGB, 2 for flow) and
returns `{'C3': [B, ceil(H/8), ceil(W/8), c3], 'C4': ... stride 16, 'C5': ... stride 32}`. Every
stride-2 layer pads symmetrically like PyTorch, so sizes halve with ceil and torchvision weights
import exactly.

Parameter trees are flat and uniform: the top-level keys are `stem` and `stage{i}_{j}` (block j of
stage i, i = 1, 2, ... from the input on), so `param_stage(key)` gives the stage index of any
top-level key (0 for the stem) and freezing the first n stages means freezing the keys whose
stage is below n.
"""

from __future__ import annotations

import re

import flax.linen as nn
import jax.numpy as jnp

from imseg_jax.models.backbones import efficientnet
from imseg_jax.models.backbones import mobilenet_v2
from imseg_jax.models.backbones import resnet
from imseg_jax.models.backbones import shufflenet_v2

BACKBONES = ('resnet50', 'resnet101', 'mobilenet_v2', 'shufflenet_v2', 'efficientnet_b0',
             'efficientnet_b1', 'efficientnet_b2', 'efficientnet_b3')


def _check_name(name: str) -> None:
  if name not in BACKBONES:
    raise ValueError(f'imseg_jax/models/backbones: unknown backbone {name!r}; '
                     f'valid names: {", ".join(BACKBONES)}')


def get_backbone(name: str, *, width_multiplier: float = 1.0, depth_multiplier: float = 1.0,
                 frozen_bn: bool = True, drop_path_rate: float = 0.0,
                 dtype=jnp.float32) -> nn.Module:
  """The backbone module `name` (see BACKBONES); width_multiplier < 1 gives thinner variants.

  depth_multiplier < 1: the first ceil(n x it) of each stage's n blocks (`layers.stage_blocks`), as
  in the tests' tiny model, whose compile time falls with the block count; no pretrained weights.
  drop_path_rate: stochastic depth, which only the EfficientNets have (see efficientnet.py).
  """
  _check_name(name)
  if width_multiplier <= 0:
    raise ValueError(f'imseg_jax/models/backbones: width_multiplier must be > 0, '
                     f'got {width_multiplier}')
  if not 0 <= drop_path_rate < 1:
    raise ValueError(f'imseg_jax/models/backbones: model.drop_path_rate must be in [0, 1), '
                     f'got {drop_path_rate}')
  if not 0 < depth_multiplier <= 1:
    raise ValueError(f'imseg_jax/models/backbones: model.depth_multiplier must be in (0, 1], '
                     f'got {depth_multiplier}')
  if drop_path_rate and not name.startswith('efficientnet'):
    raise ValueError(f'imseg_jax/models/backbones: model.drop_path_rate is {drop_path_rate}, but '
                     f'{name} has no stochastic depth (only the EfficientNets); set it to 0')
  common = dict(width_multiplier=width_multiplier, depth_multiplier=depth_multiplier,
                frozen_bn=frozen_bn, dtype=dtype)
  if name.startswith('resnet'):
    return resnet.ResNet(depth=int(name[len('resnet'):]), **common)
  if name == 'mobilenet_v2':
    return mobilenet_v2.MobileNetV2(**common)
  if name == 'shufflenet_v2':
    return shufflenet_v2.ShuffleNetV2(**common)
  return efficientnet.EfficientNet(variant=name[-2:], drop_path_rate=drop_path_rate, **common)


def feature_channels(name: str, width_multiplier: float = 1.0) -> tuple[int, int, int]:
  """(c3, c4, c5): the channel counts of the backbone's C3, C4, C5 outputs."""
  _check_name(name)
  if name.startswith('resnet'):
    return resnet.feature_channels(width_multiplier)
  if name == 'mobilenet_v2':
    return mobilenet_v2.feature_channels(width_multiplier)
  if name == 'shufflenet_v2':
    return shufflenet_v2.feature_channels(width_multiplier)
  return efficientnet.feature_channels(name[-2:], width_multiplier)


def param_block(key: str) -> tuple[int, int]:
  """(stage, block) of a backbone's top-level parameter key: (0, 0) for `stem`, (i, j) for
  `stage{i}_{j}`; sorting keys by it gives the network order."""
  if key == 'stem':
    return 0, 0
  match = re.fullmatch(r'stage(\d+)_(\d+)', key)
  if match is None:
    raise ValueError(f'imseg_jax/models/backbones: {key!r} is not a backbone parameter key '
                     "(expected 'stem' or 'stage{i}_{j}')")
  return int(match.group(1)), int(match.group(2))


def param_stage(key: str) -> int:
  """Stage index of a backbone's top-level parameter key: 0 for `stem`, i for `stage{i}_{j}`."""
  return param_block(key)[0]
