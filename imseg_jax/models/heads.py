"""YOLACT's prediction head, one per task (motion, semantic), shared across P3..P7.

Per level: 3x3 conv + ReLU, then three 3x3 convs giving A*4 box deltas, A*(C+1) class logits and
A*K mask coefficients (tanh). Outputs are flattened level by level (P3..P7), then row, column,
anchor: the order of `imseg_jax.anchors.make_anchors`. The head also owns its auxiliary semantic
segmentation conv (1x1 on P3 to C channels), so everything a task trains alone lives in its
parameter subtree.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from imseg_jax.models.fpn import PYRAMID_LEVELS
from imseg_jax.models.fpn import XavierConv

SEGM_AUX_NAME = 'segm_aux'  # parameter name of the auxiliary segmentation conv


class PredictionHead(nn.Module):
  """{'P3', ..., 'P7'} -> box_deltas [B, A, 4], class_logits [B, A, C+1], mask_coeffs [B, A, K].

  num_classes is C, the foreground classes (1 for the class-agnostic motion head).
  `segm_logits` [B, h3, w3, C] is added when `segm_aux` and `train`; its conv is created at init
  in either mode, so the parameter tree does not depend on `train`. Computed in dtype (the model
  casts its outputs back to float32).
  """
  num_classes: int
  num_prototypes: int = 32
  num_anchors: int = 3
  channels: int = 256
  segm_aux: bool = True
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, pyramid: dict[str, jax.Array], train: bool = False) -> dict[str, jax.Array]:
    upfeature = XavierConv(self.channels, 3, dtype=self.dtype, name='upfeature')
    outputs = {
        'box_deltas': XavierConv(self.num_anchors * 4, 3, dtype=self.dtype, name='box'),
        'class_logits': XavierConv(self.num_anchors * (self.num_classes + 1), 3,
                                   dtype=self.dtype, name='cls'),
        'mask_coeffs': XavierConv(self.num_anchors * self.num_prototypes, 3,
                                  dtype=self.dtype, name='coeff'),
    }
    per_level = {key: [] for key in outputs}
    for level in PYRAMID_LEVELS:
      x = nn.relu(upfeature(pyramid[level]))
      for key, conv in outputs.items():
        y = conv(x)                                                  # [B, h, w, A * D]
        per_level[key].append(y.reshape(y.shape[0], -1, y.shape[-1] // self.num_anchors))
    out = {key: jnp.concatenate(v, axis=1) for key, v in per_level.items()}  # [B, A_total, D]
    out['mask_coeffs'] = jnp.tanh(out['mask_coeffs'])
    if self.segm_aux and (train or self.is_initializing()):
      segm = XavierConv(self.num_classes, 1, dtype=self.dtype, name=SEGM_AUX_NAME)(pyramid['P3'])
      if train:
        out['segm_logits'] = segm                                    # [B, h3, w3, C]
    return out
