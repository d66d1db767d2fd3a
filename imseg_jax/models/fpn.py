"""YOLACT's feature pyramid: C3..C5 of a backbone to P3..P7 with `channels` channels each.

Laterals are 1x1 convs (with bias); the top-down path upsamples bilinearly (half-pixel centres) to
the exact size of the next lateral and adds; P3..P5 go through 3x3 convs + ReLU; P6 is a stride-2
3x3 conv on the post-ReLU P5 and P7 a stride-2 3x3 conv on P6, both without ReLU. Each level has
ceil(n / 2**l) pixels (69, 35, 18, 9, 5 at 550).
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from imseg_jax.models import layers

BACKBONE_LEVELS = ('C3', 'C4', 'C5')
PYRAMID_LEVELS = ('P3', 'P4', 'P5', 'P6', 'P7')


class XavierConv(nn.Module):
  """A k x k conv with bias as YOLACT initialises its non-backbone layers (Xavier-uniform, bias 0).

  Runs on `layers.conv` (symmetric PyTorch padding, 1x1 as a matmul) in `dtype`; the parameters
  stay float32.
  """
  features: int
  kernel_size: int = 3
  strides: int = 1
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    kernel = self.param('kernel', nn.initializers.xavier_uniform(),
                        (self.kernel_size, self.kernel_size, x.shape[-1], self.features))
    bias = self.param('bias', nn.initializers.zeros, (self.features,))
    return layers.add_bias(
        layers.conv(x.astype(self.dtype), kernel.astype(self.dtype), self.strides), bias)


def resize_to(x: jax.Array, height: int, width: int) -> jax.Array:
  """Bilinear resize of [B, h, w, C] to [B, height, width, C] with half-pixel centres.

  The network only upsamples with it (top-down FPN, protonet), where antialiasing changes nothing;
  `antialias=False` says so, which ONNX export (jax2onnx) needs.
  """
  return jax.image.resize(x, (x.shape[0], height, width, x.shape[-1]), 'bilinear',
                          antialias=False)


class FPN(nn.Module):
  """{'C3', 'C4', 'C5'} -> {'P3', ..., 'P7'}, each [B, h_l, w_l, channels], computed in dtype."""
  channels: int = 256
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, features: dict[str, jax.Array]) -> dict[str, jax.Array]:
    missing = [k for k in BACKBONE_LEVELS if k not in features]
    if missing:
      raise ValueError(f'imseg_jax/models/fpn.py: backbone features lack {missing}')
    conv = functools.partial(XavierConv, self.channels, dtype=self.dtype)
    laterals = [conv(1, name=f'lateral_{level}')(features[level]) for level in BACKBONE_LEVELS]
    top_down = [laterals[-1]]
    for lateral in reversed(laterals[:-1]):
      top_down.insert(0, lateral + resize_to(top_down[0], lateral.shape[1], lateral.shape[2]))
    pyramid = {level: nn.relu(conv(3, name=f'smooth_{level}')(x))
               for level, x in zip(PYRAMID_LEVELS, top_down)}
    pyramid['P6'] = conv(3, 2, name='downsample_P6')(pyramid['P5'])
    pyramid['P7'] = conv(3, 2, name='downsample_P7')(pyramid['P6'])
    return pyramid

