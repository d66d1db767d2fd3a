"""YOLACT's protonet: P3 -> K prototype masks at twice P3's resolution (138x138x32 at 550), or
at `upsample` times it.

YOLACT's factor 2 puts the prototypes at stride 4 of the input. At a small input a pedestrian or
a bicycle frame is then a pixel or two of prototype wide, and no coefficient vector can draw it:
factor 4 (stride 2) costs a 3x3 convolution at four times the pixels and lets the masks follow
thin movers (docs/heldout.md).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from imseg_jax.models.fpn import XavierConv
from imseg_jax.models.fpn import resize_to


class Protonet(nn.Module):
  """3 x (3x3 conv + ReLU), bilinear x`upsample` + ReLU, 3x3 conv + ReLU, 1x1 conv to K, ReLU.

  [B, h3, w3, C] -> [B, u h3, u w3, num_prototypes] (u = `upsample`, YOLACT's 2); the prototypes
  are non-negative. Computed in dtype (the model casts its outputs back to float32).
  """
  channels: int = 256
  num_prototypes: int = 32
  upsample: int = 2
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, p3: jax.Array) -> jax.Array:
    x = p3
    for i in range(3):
      x = nn.relu(XavierConv(self.channels, 3, dtype=self.dtype, name=f'conv{i}')(x))
    x = nn.relu(resize_to(x, self.upsample * x.shape[1], self.upsample * x.shape[2]))
    x = nn.relu(XavierConv(self.channels, 3, dtype=self.dtype, name='conv3')(x))
    return nn.relu(XavierConv(self.num_prototypes, 1, dtype=self.dtype, name='prototypes')(x))
