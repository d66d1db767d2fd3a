"""EfficientNet-B0..B3 (torchvision layout): MBConv blocks with squeeze-excitation and SiLU.

C3/C4/C5 are the outputs of stages 3, 5 and 7, the last stages at strides 8, 16 and 32 (40/112/320
channels for B0 and B1); the 1x1 head conv and the classifier are left out. Stage i of the
parameter tree is torchvision's features[i]. BatchNorm epsilon is 1e-5, as torchvision's B0..B4
(only its B5..B7 and V2 models use 1e-3). Stochastic depth as torchvision trains it (0.2 for
B0..B3): in training, the residual branch of MBConv block i of n (counted over every stage from
0) is dropped per sample with probability drop_path_rate * i / n, kept branches scaled by
1 / (1 - that rate); it draws from the 'dropout' rng and is the identity at inference.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from imseg_jax.models import layers

# (width coefficient, depth coefficient) per variant.
_VARIANTS = {'b0': (1.0, 1.0), 'b1': (1.0, 1.1), 'b2': (1.1, 1.2), 'b3': (1.2, 1.4)}
# (expansion, kernel, first stride, channels, blocks) per stage at width and depth 1.0.
_STAGES = ((1, 3, 1, 16, 1), (6, 3, 2, 24, 2), (6, 5, 2, 40, 2), (6, 3, 2, 80, 3),
           (6, 5, 1, 112, 3), (6, 5, 2, 192, 4), (6, 3, 1, 320, 1))
_STEM_CHANNELS = 32
_FEATURE_STAGES = {'C3': 3, 'C4': 5, 'C5': 7}  # last stage at strides 8, 16, 32


def _coefficients(variant: str, width_multiplier: float) -> tuple[float, float]:
  if variant not in _VARIANTS:
    raise ValueError(f'imseg_jax/models/backbones/efficientnet.py: unknown variant {variant!r}; '
                     f'valid: {", ".join(_VARIANTS)}')
  width, depth = _VARIANTS[variant]
  return width * width_multiplier, depth


def feature_channels(variant: str, width_multiplier: float = 1.0) -> tuple[int, int, int]:
  """(c3, c4, c5) channel counts of variant 'b0'..'b3' at the given width."""
  width, _ = _coefficients(variant, width_multiplier)
  return tuple(layers.make_divisible(_STAGES[s - 1][3] * width)
               for s in _FEATURE_STAGES.values())


class SqueezeExcitation(nn.Module):
  """Global average pool, 1x1 to `squeeze` + SiLU, 1x1 back + sigmoid, rescale the input."""
  squeeze: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    s = x.mean(axis=(1, 2), keepdims=True)  # [B, 1, 1, C]
    s = nn.silu(layers.PointwiseConv(self.squeeze, use_bias=True, dtype=self.dtype,
                                     name='fc1')(s))
    s = layers.PointwiseConv(x.shape[-1], use_bias=True, dtype=self.dtype, name='fc2')(s)
    return x * nn.sigmoid(s)


class MBConv(nn.Module):
  """1x1 expand + SiLU, k x k depthwise + SiLU, SE, linear 1x1 project; residual if shapes match.

  drop_path: the stochastic depth rate of the residual branch (blocks without residual have none).
  """
  features: int
  kernel_size: int
  strides: int
  expansion: int
  drop_path: float = 0.0
  frozen_bn: bool = True
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    in_channels = x.shape[-1]
    hidden = layers.make_divisible(in_channels * self.expansion)
    common = dict(frozen_bn=self.frozen_bn, dtype=self.dtype)
    y = x
    if hidden != in_channels:
      y = layers.ConvBN(hidden, 1, act=nn.silu, name='expand', **common)(y, train)
    y = layers.ConvBN(hidden, self.kernel_size, self.strides, depthwise=True, act=nn.silu,
                      name='depthwise', **common)(y, train)
    y = SqueezeExcitation(max(1, in_channels // 4), dtype=self.dtype, name='se')(y)
    y = layers.ConvBN(self.features, 1, name='project', **common)(y, train)
    if self.strides == 1 and in_channels == self.features:
      # torchvision's StochasticDepth(p, 'row'): one keep/drop draw per sample.
      y = x + nn.Dropout(self.drop_path, broadcast_dims=(1, 2, 3), deterministic=not train,
                         name='drop_path')(y)
    return y


class EfficientNet(nn.Module):
  """EfficientNet feature extractor: x [B, H, W, Cin] -> {'C3', 'C4', 'C5'}.

  drop_path_rate: the stochastic depth rate p (torchvision: 0.2) of which block i of n gets p i / n;
  0 turns it off. When it is on, training needs a 'dropout' rng
  (`apply(..., rngs={'dropout': key})`).
  """
  variant: str = 'b0'
  width_multiplier: float = 1.0
  depth_multiplier: float = 1.0
  drop_path_rate: float = 0.0
  frozen_bn: bool = True
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> dict[str, jax.Array]:
    if train and self.drop_path_rate > 0 and not self.has_rng('dropout'):
      raise ValueError("imseg_jax/models/backbones/efficientnet.py: model.drop_path_rate > 0 needs "
                       "a 'dropout' rng in training: model.apply(..., rngs={'dropout': key})")
    width, depth = _coefficients(self.variant, self.width_multiplier)
    common = dict(frozen_bn=self.frozen_bn, dtype=self.dtype)
    x = layers.ConvBN(layers.make_divisible(_STEM_CHANNELS * width), 3, 2, act=nn.silu,
                      name='stem', **common)(x, train)
    depths = [layers.stage_blocks(math.ceil(stage[-1] * depth), self.depth_multiplier)
              for stage in _STAGES]
    index = 0                                  # the block's position over all stages
    stage_outputs = {}
    for stage, (expansion, kernel, strides, channels, _) in enumerate(_STAGES, start=1):
      for block in range(depths[stage - 1]):
        x = MBConv(layers.make_divisible(channels * width), kernel, strides if block == 0 else 1,
                   expansion, drop_path=self.drop_path_rate * index / sum(depths),
                   name=f'stage{stage}_{block}', **common)(x, train)
        index += 1
      stage_outputs[stage] = x
    return {level: stage_outputs[stage] for level, stage in _FEATURE_STAGES.items()}
