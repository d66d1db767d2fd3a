"""MobileNetV2 (torchvision layout) up to the 320-channel block; C3/C4/C5 at strides 8/16/32.

C3, C4, C5 are the outputs of the last inverted-residual block at strides 8, 16, 32 (32, 96,
320 channels at width 1.0); the final 1x1 conv to 1280 channels and the classifier are left out.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from imseg_jax.models import layers

# (expansion t, channels c, blocks n, first stride s) per stage, as in the paper and torchvision.
_SETTINGS = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1),
             (6, 160, 3, 2), (6, 320, 1, 1))
_STEM_CHANNELS = 32
_FEATURE_STAGES = {'C3': 3, 'C4': 5, 'C5': 7}  # last stage at strides 8, 16, 32


def _channels(channels: int, width_multiplier: float) -> int:
  return layers.make_divisible(channels * width_multiplier, 8)


def feature_channels(width_multiplier: float = 1.0) -> tuple[int, int, int]:
  """(c3, c4, c5) channel counts at the given width."""
  return tuple(_channels(_SETTINGS[s - 1][1], width_multiplier)
               for s in _FEATURE_STAGES.values())


class InvertedResidual(nn.Module):
  """1x1 expand + ReLU6, 3x3 depthwise + ReLU6, linear 1x1 project; residual when shapes match."""
  features: int
  strides: int
  expansion: int
  frozen_bn: bool = True
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    in_channels = x.shape[-1]
    hidden = int(round(in_channels * self.expansion))
    common = dict(frozen_bn=self.frozen_bn, dtype=self.dtype)
    y = x
    if self.expansion != 1:
      y = layers.ConvBN(hidden, 1, act=jax.nn.relu6, name='expand', **common)(y, train)
    y = layers.ConvBN(hidden, 3, self.strides, depthwise=True, act=jax.nn.relu6,
                      name='depthwise', **common)(y, train)
    y = layers.ConvBN(self.features, 1, name='project', **common)(y, train)
    if self.strides == 1 and in_channels == self.features:
      y = x + y
    return y


class MobileNetV2(nn.Module):
  """MobileNetV2 feature extractor: x [B, H, W, Cin] -> {'C3', 'C4', 'C5'}."""
  width_multiplier: float = 1.0
  depth_multiplier: float = 1.0
  frozen_bn: bool = True
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> dict[str, jax.Array]:
    common = dict(frozen_bn=self.frozen_bn, dtype=self.dtype)
    x = layers.ConvBN(_channels(_STEM_CHANNELS, self.width_multiplier), 3, 2, act=jax.nn.relu6,
                      name='stem', **common)(x, train)
    stage_outputs = {}
    for stage, (expansion, channels, blocks, strides) in enumerate(_SETTINGS, start=1):
      for block in range(layers.stage_blocks(blocks, self.depth_multiplier)):
        x = InvertedResidual(_channels(channels, self.width_multiplier),
                             strides if block == 0 else 1, expansion,
                             name=f'stage{stage}_{block}', **common)(x, train)
      stage_outputs[stage] = x
    return {level: stage_outputs[stage] for level, stage in _FEATURE_STAGES.items()}
