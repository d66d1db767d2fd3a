"""Two-stream fusion of the image stream and the motion stream (paired frame or optical flow).

`model.fusion` says where the streams meet and how:

- 'sum_fpn' (default): each stream has its own backbone and FPN; P3..P7 are summed. This is the
  design whose parameter counts match the paper's two-stream rows (docs/reference.md §1).
- 'concat_fpn': own backbones and FPNs; P3..P7 concatenated, then a 1x1 conv per level back to
  the FPN width.
- 'sum_features': own backbones; C3..C5 summed, then one FPN.
- 'concat_features': own backbones; C3..C5 concatenated, a 1x1 conv per level back to the
  backbone's width, then one FPN.

With `model.shared_streams` (the paper's WS) one backbone (and, when fusing after the FPN, one
FPN) serves both inputs. One stem then has to take both, so a 2-channel flow input is given its
magnitude as a third channel: (dx, dy, sqrt(dx^2 + dy^2)). With frozen BatchNorm the two inputs
run stacked as one batch; with trainable BatchNorm one BN would normalise images and flow with
their mixed statistics, so the motion stream runs on its own with its own statistics
(`MotionStreamStatistics`), the weights staying shared.
"""

from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from imseg_jax.models.fpn import XavierConv

FUSIONS = ('sum_fpn', 'concat_fpn', 'sum_features', 'concat_features')

Features = dict[str, jax.Array]


def parse_fusion(fusion: str) -> tuple[str, str]:
  """'sum_fpn' -> ('sum', 'fpn'): the merge method and where it happens ('fpn' or 'features')."""
  if fusion not in FUSIONS:
    raise ValueError(f'imseg_jax/models/two_stream.py: unknown model.fusion {fusion!r}; '
                     f'valid: {", ".join(FUSIONS)}')
  method, point = fusion.split('_')
  return method, point


def with_magnitude(flow: jax.Array) -> jax.Array:
  """[B, H, W, 2] flow -> [B, H, W, 3] (dx, dy, |flow|), so a 3-channel stem can take it."""
  magnitude = jnp.sqrt(jnp.sum(jnp.square(flow), axis=-1, keepdims=True))
  return jnp.concatenate([flow, magnitude], axis=-1)


class Fusion(nn.Module):
  """Merges two level dicts: 'sum' adds them; 'concat' concatenates channels and projects each
  level back to one stream's width with a 1x1 conv (`proj_<level>`, computed in dtype)."""
  method: str
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, a: Features, b: Features) -> Features:
    if self.method == 'sum':
      return {k: a[k] + b[k] for k in a}
    return {k: XavierConv(a[k].shape[-1], 1, dtype=self.dtype, name=f'proj_{k}')(
        jnp.concatenate([a[k], b[k]], axis=-1)) for k in a}


class MotionStreamStatistics(nn.Module):
  """Runs a weight-shared backbone on the motion stream with the stream's own BatchNorm statistics.

  Holds a copy of the backbone's `batch_stats` tree for the motion stream (under this module's
  name; it starts from the backbone's initial statistics) and applies the backbone functionally
  with its parameters and these statistics. So both streams share every weight, BatchNorm scale
  and bias included, which get the gradients of both; each stream normalises with, and keeps the
  running averages of, its own batch statistics. The shared backbone must have run (on the image
  stream) before this is called.
  """

  @nn.compact
  def __call__(self, backbone: nn.Module, x: jax.Array, train: bool) -> Features:
    shared = backbone.variables
    stats = {key: self.variable('batch_stats', key, lambda v=value: v)
             for key, value in shared['batch_stats'].items()}
    rngs = {'dropout': self.make_rng('dropout')} if self.has_rng('dropout') else {}
    out, updates = backbone.clone(parent=None).apply(
        {'params': shared['params'], 'batch_stats': {k: v.value for k, v in stats.items()}},
        x, train, mutable=['batch_stats'], rngs=rngs)
    if train and not self.is_initializing():
      for key, variable in stats.items():
        variable.value = updates['batch_stats'][key]
    return out


def _run_streams(modules: Sequence[Callable], a, b, *args):
  """Stream a through modules[0], then b through modules[-1]; one module runs both as a batch."""
  if len(modules) == 2:
    return modules[0](a, *args), modules[1](b, *args)
  batch = jax.tree.map(lambda x, y: jnp.concatenate([x, y], axis=0), a, b)
  out = modules[0](batch, *args)
  n = jax.tree.leaves(a)[0].shape[0]
  return jax.tree.map(lambda x: x[:n], out), jax.tree.map(lambda x: x[n:], out)


def fused_pyramid(image: jax.Array, motion: jax.Array, *, backbones: Sequence[Callable],
                  fpns: Sequence[Callable], fusion: Fusion, point: str,
                  train: bool) -> Features:
  """P3..P7 of the image and motion streams fused at `point` ('features' or 'fpn').

  backbones: (image, motion) backbones, or one shared backbone (WS; both inputs as one batch);
  fpns likewise (one FPN when fusing the features).
  """
  c_image, c_motion = _run_streams(backbones, image, motion, train)
  if point == 'features':
    return fpns[0](fusion(c_image, c_motion))
  p_image, p_motion = _run_streams(fpns, c_image, c_motion)
  return fusion(p_image, p_motion)
