"""ResNet-50/101 (torchvision layout: Bottleneck, stride on the 3x3); C3/C4/C5 = layer2/3/4.

The 7x7 stem, max pool and layer1 (C2) run but only layer2..layer4 outputs are returned; there is
no fc. Stage i of the parameter tree is torchvision's layer{i}.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from imseg_jax.models import layers

_BLOCKS = {50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}
_EXPANSION = 4


def _base_width(width_multiplier: float) -> int:
  return layers.make_divisible(64 * width_multiplier, 8)


def feature_channels(width_multiplier: float = 1.0) -> tuple[int, int, int]:
  """(c3, c4, c5) channel counts at the given width (512, 1024, 2048 at 1.0)."""
  base = _base_width(width_multiplier) * _EXPANSION
  return base * 2, base * 4, base * 8


class Bottleneck(nn.Module):
  """1x1 reduce, 3x3 (carries the stride), 1x1 expand x4; projection shortcut when shapes change."""
  width: int
  strides: int
  frozen_bn: bool = True
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    common = dict(frozen_bn=self.frozen_bn, dtype=self.dtype)
    out_channels = self.width * _EXPANSION
    y = layers.ConvBN(self.width, 1, act=nn.relu, name='conv1', **common)(x, train)
    y = layers.ConvBN(self.width, 3, self.strides, act=nn.relu, name='conv2', **common)(y, train)
    y = layers.ConvBN(out_channels, 1, name='conv3', **common)(y, train)
    if self.strides != 1 or x.shape[-1] != out_channels:
      x = layers.ConvBN(out_channels, 1, self.strides, name='downsample', **common)(x, train)
    return nn.relu(x + y)


class ResNet(nn.Module):
  """ResNet feature extractor: x [B, H, W, Cin] -> {'C3', 'C4', 'C5'} (strides 8, 16, 32)."""
  depth: int = 101
  width_multiplier: float = 1.0
  depth_multiplier: float = 1.0
  frozen_bn: bool = True
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> dict[str, jax.Array]:
    if self.depth not in _BLOCKS:
      raise ValueError(f'imseg_jax/models/backbones/resnet.py: depth must be one of '
                       f'{sorted(_BLOCKS)}, got {self.depth}')
    common = dict(frozen_bn=self.frozen_bn, dtype=self.dtype)
    base = _base_width(self.width_multiplier)
    x = layers.ConvBN(base, 7, 2, act=nn.relu, name='stem', **common)(x, train)
    x = layers.max_pool(x, 3, 2)
    outputs = {}
    for stage, blocks in enumerate(_BLOCKS[self.depth], start=1):
      for block in range(layers.stage_blocks(blocks, self.depth_multiplier)):
        strides = 2 if stage > 1 and block == 0 else 1
        x = Bottleneck(base * 2 ** (stage - 1), strides, name=f'stage{stage}_{block}',
                       **common)(x, train)
      outputs[stage] = x
    return {'C3': outputs[2], 'C4': outputs[3], 'C5': outputs[4]}
