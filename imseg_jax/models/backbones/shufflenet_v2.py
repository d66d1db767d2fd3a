"""ShuffleNetV2 x1.0 (torchvision layout); C3/C4/C5 = stage2/3/4 outputs (116/232/464 channels).

conv5 and fc are left out. Stage i of the parameter tree is torchvision's stage{i+1}.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from imseg_jax.models import layers

_STEM_CHANNELS = 24
_STAGE_CHANNELS = (116, 232, 464)
_STAGE_BLOCKS = (4, 8, 4)


def _stage_channels(width_multiplier: float) -> tuple[int, int, int]:
  # Even, so each block can split its channels into two halves.
  return tuple(2 * max(1, round(c * width_multiplier / 2)) for c in _STAGE_CHANNELS)


def feature_channels(width_multiplier: float = 1.0) -> tuple[int, int, int]:
  """(c3, c4, c5) channel counts at the given width (the stem keeps 24 channels)."""
  return _stage_channels(width_multiplier)


def channel_shuffle(x: jax.Array, groups: int = 2) -> jax.Array:
  """PyTorch's channel shuffle on NHWC: channel g * (C / groups) + i moves to i * groups + g."""
  *lead, channels = x.shape
  x = x.reshape(*lead, groups, channels // groups)
  return jnp.swapaxes(x, -1, -2).reshape(*lead, channels)


class ShuffleUnit(nn.Module):
  """ShuffleNetV2 unit: split (stride 1) or two stride-2 branches, then concat and shuffle."""
  features: int
  strides: int
  frozen_bn: bool = True
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    common = dict(frozen_bn=self.frozen_bn, dtype=self.dtype)
    branch = self.features // 2
    if self.strides == 1:
      shortcut, x = jnp.split(x, 2, axis=-1)
    else:
      shortcut = layers.ConvBN(x.shape[-1], 3, self.strides, depthwise=True,
                               name='branch1_depthwise', **common)(x, train)
      shortcut = layers.ConvBN(branch, 1, act=nn.relu, name='branch1_pointwise',
                               **common)(shortcut, train)
    y = layers.ConvBN(branch, 1, act=nn.relu, name='branch2_reduce', **common)(x, train)
    y = layers.ConvBN(branch, 3, self.strides, depthwise=True, name='branch2_depthwise',
                      **common)(y, train)
    y = layers.ConvBN(branch, 1, act=nn.relu, name='branch2_pointwise', **common)(y, train)
    return channel_shuffle(jnp.concatenate([shortcut, y], axis=-1))


class ShuffleNetV2(nn.Module):
  """ShuffleNetV2 feature extractor: x [B, H, W, Cin] -> {'C3', 'C4', 'C5'}."""
  width_multiplier: float = 1.0
  depth_multiplier: float = 1.0
  frozen_bn: bool = True
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> dict[str, jax.Array]:
    common = dict(frozen_bn=self.frozen_bn, dtype=self.dtype)
    x = layers.ConvBN(_STEM_CHANNELS, 3, 2, act=nn.relu, name='stem', **common)(x, train)
    x = layers.max_pool(x, 3, 2)
    outputs = []
    stages = zip(_stage_channels(self.width_multiplier), _STAGE_BLOCKS)
    for stage, (channels, blocks) in enumerate(stages, start=1):
      for block in range(layers.stage_blocks(blocks, self.depth_multiplier)):
        x = ShuffleUnit(channels, 2 if block == 0 else 1, name=f'stage{stage}_{block}',
                        **common)(x, train)
      outputs.append(x)
    return dict(zip(('C3', 'C4', 'C5'), outputs))
