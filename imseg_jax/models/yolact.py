"""The InstanceMotSeg network: YOLACT with a two-stream encoder and one head per task.

image (+ motion) -> backbone(s) -> FPN(s) -> fused P3..P7 -> shared protonet on P3 and, per task,
a prediction head over P3..P7 (docs/reference.md §2; fusion variants in `two_stream.py`).

Parameter tree (top level):
- `backbone`, `fpn`: the image stream (the only stream for RGB-only and shared-stream WS models);
- `motion_backbone`: the motion stream of two unshared streams, and `motion_fpn` its FPN when the
  streams are fused after the FPNs;
- `fusion`: the 1x1 projections of the concatenation fusions;
- `protonet`;
- `motion_head`, `semantic_head`: everything of each head, its auxiliary segmentation conv too.
Everything but the heads is the shared trunk. Motion inputs: `motion_channels(model_cfg)`; with
`model.ego_motion = 'planar'` the flow first loses its robust planar fit (`ego_motion.py`); a WS
model extends a 2-channel flow with its magnitude internally (`two_stream.with_magnitude`).
`batch_stats` mirrors the backbones; a WS model with trainable BatchNorm adds
`motion_stream_statistics`, the motion stream's own statistics of the shared backbone
(`two_stream.MotionStreamStatistics`).
"""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from imseg_jax import anchors
from imseg_jax import config as config_lib
from imseg_jax.models import backbones
from imseg_jax.models import ego_motion as ego_motion_lib
from imseg_jax.models import layers
from imseg_jax.models import two_stream
from imseg_jax.models.fpn import FPN
from imseg_jax.models.heads import PredictionHead
from imseg_jax.models.heads import SEGM_AUX_NAME
from imseg_jax.models.protonet import Protonet

MOTION_CHANNELS = {'rgb': 0, 'rgb_rgb': 3, 'rgb_of': 2}
PROTONET_UPSAMPLES = (2, 4)   # prototypes at stride 4 (YOLACT) or 2 of the input

level_shapes = anchors.level_shapes


def prototype_shape(height: int, width: int, upsample: int = 2) -> tuple[int, int]:
  """Prototype resolution: `upsample` (`model.protonet_upsample`, YOLACT's 2) times P3's, i.e.
  2 ceil(n / 8) per side by default (138x138 at 550)."""
  h3, w3 = level_shapes(height, width)[0]
  return upsample * h3, upsample * w3


def protonet_upsample(model_cfg) -> int:
  """`model.protonet_upsample` checked: 2 (YOLACT) or 4; 2 for a config written before the key."""
  factor = model_cfg.get('protonet_upsample', 2)
  if factor not in PROTONET_UPSAMPLES:
    raise ValueError(f'imseg_jax/models/yolact.py: model.protonet_upsample must be one of '
                     f'{PROTONET_UPSAMPLES}, got {factor!r}')
  return int(factor)


def motion_channels(model_cfg) -> int:
  """Channels of the model's `motion` input: 0 (RGB-only), 3 (paired frame) or 2 (flow)."""
  if model_cfg.motion_mode not in MOTION_CHANNELS:
    raise ValueError(f'imseg_jax/models/yolact.py: unknown model.motion_mode '
                     f'{model_cfg.motion_mode!r}; valid: {", ".join(MOTION_CHANNELS)}')
  return MOTION_CHANNELS[model_cfg.motion_mode]


class Yolact(nn.Module):
  """image [B, H, W, 3], motion [B, H, W, c] or None -> prototypes and one output dict per head.

  Every layer computes in `dtype` from float32 parameters (cast inside the layer, so one parameter
  tree serves both dtypes); BatchNorm statistics stay float32 and the outputs are float32.
  """
  backbone_name: str
  width_multiplier: float
  frozen_bn: bool
  drop_path_rate: float
  motion_mode: str
  shared_streams: bool
  fusion_name: str
  heads: tuple[str, ...]
  num_semantic_classes: int
  fpn_channels: int
  num_prototypes: int
  protonet_channels: int
  protonet_upsample: int
  head_channels: int
  num_anchors: int
  segm_aux: bool
  layer_impl: str = 'auto'   # `layers.layer_impl` of every layer (same parameters either way)
  ego_motion: str = 'none'   # 'planar': flow minus its robust planar fit (`ego_motion.py`)
  dtype: str = 'float32'     # what every layer computes in (config.DTYPES); parameters stay float32
  depth_multiplier: float = 1.0   # backbone blocks per stage x this (`backbones.get_backbone`)

  def setup(self):
    make_backbone = functools.partial(backbones.get_backbone, self.backbone_name,
                                      width_multiplier=self.width_multiplier,
                                      depth_multiplier=self.depth_multiplier,
                                      frozen_bn=self.frozen_bn,
                                      drop_path_rate=self.drop_path_rate, dtype=self.dtype)
    self.backbone = make_backbone()
    self.fpn = FPN(self.fpn_channels, dtype=self.dtype)
    if self.motion_mode != 'rgb':
      method, point = two_stream.parse_fusion(self.fusion_name)
      if not self.shared_streams:
        self.motion_backbone = make_backbone()
        if point == 'fpn':
          self.motion_fpn = FPN(self.fpn_channels, dtype=self.dtype)
      elif not self.frozen_bn:
        self.motion_stream_statistics = two_stream.MotionStreamStatistics()
      self.fusion = two_stream.Fusion(method, dtype=self.dtype)
    self.protonet = Protonet(self.protonet_channels, self.num_prototypes,
                             upsample=self.protonet_upsample, dtype=self.dtype)
    head = functools.partial(PredictionHead, num_prototypes=self.num_prototypes,
                             num_anchors=self.num_anchors, channels=self.head_channels,
                             segm_aux=self.segm_aux, dtype=self.dtype)
    if 'motion' in self.heads:
      self.motion_head = head(num_classes=1)
    if 'semantic' in self.heads:
      self.semantic_head = head(num_classes=self.num_semantic_classes)

  def _pyramid(self, image, motion, train):
    if self.motion_mode == 'rgb':
      return self.fpn(self.backbone(image, train))
    _, point = two_stream.parse_fusion(self.fusion_name)
    if self.ego_motion == 'planar':
      motion = ego_motion_lib.compensate(motion)
    if self.shared_streams:
      if motion.shape[-1] == 2:
        motion = two_stream.with_magnitude(motion)
      stream_backbones, stream_fpns = [self.backbone], [self.fpn]
      if not self.frozen_bn:
        stream_backbones.append(functools.partial(self.motion_stream_statistics, self.backbone))
    else:
      stream_backbones = [self.backbone, self.motion_backbone]
      stream_fpns = [self.fpn, self.motion_fpn] if point == 'fpn' else [self.fpn]
    return two_stream.fused_pyramid(image, motion, backbones=stream_backbones, fpns=stream_fpns,
                                    fusion=self.fusion, point=point, train=train)

  def _check_inputs(self, image, motion):
    if image.ndim != 4 or image.shape[-1] != 3:
      raise ValueError(f'imseg_jax/models/yolact.py: image must be [B, H, W, 3], '
                       f'got {image.shape}')
    channels = MOTION_CHANNELS[self.motion_mode]
    if channels == 0:
      if motion is not None:
        raise ValueError("imseg_jax/models/yolact.py: motion_mode 'rgb' takes no motion input")
      return
    if motion is None or motion.shape != image.shape[:3] + (channels,):
      got = None if motion is None else motion.shape
      raise ValueError(f'imseg_jax/models/yolact.py: motion_mode {self.motion_mode!r} needs '
                       f'motion {image.shape[:3] + (channels,)}, got {got}')

  def __call__(self, image: jax.Array, motion: jax.Array | None = None,
               train: bool = False) -> dict:
    self._check_inputs(image, motion)
    with layers.layer_impl(self.layer_impl):
      pyramid = self._pyramid(image, motion, train)                 # P3..P7
      out = {'prototypes': self.protonet(pyramid['P3'])}            # [B, Hp, Wp, K]
      if 'motion' in self.heads:
        out['motion'] = self.motion_head(pyramid, train)
      if 'semantic' in self.heads:
        out['semantic'] = self.semantic_head(pyramid, train)
    # Losses and post-processing take float32 whatever the network computed in.
    return jax.tree.map(lambda x: x.astype(jnp.float32), out)


def build_model(model_cfg, num_semantic_classes: int) -> Yolact:
  """The network described by `config.model`; num_semantic_classes is C of the semantic head."""
  motion_channels(model_cfg)
  two_stream.parse_fusion(model_cfg.fusion)
  heads = tuple(model_cfg.heads)
  if (not heads or any(h not in config_lib.HEADS for h in heads)
      or len(set(heads)) != len(heads)):
    raise ValueError(f'imseg_jax/models/yolact.py: model.heads must be distinct names from '
                     f'{config_lib.HEADS}, got {heads}')
  # Configs written before a key existed (a workdir's config.json) mean its default.
  ego_motion = ego_motion_lib.check_ego_motion(model_cfg.get('ego_motion', 'none'))
  if ego_motion != 'none' and model_cfg.motion_mode != 'rgb_of':
    raise ValueError(f'imseg_jax/models/yolact.py: model.ego_motion {ego_motion!r} compensates '
                     f"optical flow: it needs model.motion_mode 'rgb_of', got "
                     f'{model_cfg.motion_mode!r}')
  if 'semantic' in heads and num_semantic_classes < 1:
    raise ValueError(f'imseg_jax/models/yolact.py: the semantic head needs at least one class, '
                     f'got num_semantic_classes={num_semantic_classes}')
  return Yolact(
      backbone_name=model_cfg.backbone,
      width_multiplier=float(model_cfg.width_multiplier),
      depth_multiplier=float(model_cfg.depth_multiplier),
      frozen_bn=bool(model_cfg.frozen_bn),
      drop_path_rate=float(model_cfg.drop_path_rate),
      motion_mode=model_cfg.motion_mode,
      shared_streams=bool(model_cfg.shared_streams),
      fusion_name=model_cfg.fusion,
      heads=heads,
      num_semantic_classes=int(num_semantic_classes),
      fpn_channels=int(model_cfg.fpn_channels),
      num_prototypes=int(model_cfg.num_prototypes),
      protonet_channels=int(model_cfg.protonet_channels),
      protonet_upsample=protonet_upsample(model_cfg),
      head_channels=int(model_cfg.head_channels),
      num_anchors=len(model_cfg.anchors.aspect_ratios),
      segm_aux=bool(model_cfg.segm_aux),
      layer_impl=layers.check_layer_impl(model_cfg.get('layer_impl', 'auto')),
      ego_motion=ego_motion,
      dtype=config_lib.check_dtype(model_cfg.get('dtype', 'float32')))


def backbone_keys(model_cfg) -> tuple[str, ...]:
  """Top-level parameter keys holding a backbone: 'backbone' and, for two unshared streams,
  'motion_backbone'."""
  if motion_channels(model_cfg) and not model_cfg.shared_streams:
    return ('backbone', 'motion_backbone')
  return ('backbone',)


def frozen_stage_prefixes(model_cfg) -> tuple[str, ...]:
  """'/'-joined parameter path prefixes of the first `model.freeze_stages` backbone stages (the
  stem is stage 0, `stage{i}_{j}` is stage i; see `backbones.param_stage`) of every backbone."""
  n = int(model_cfg.freeze_stages)
  if n <= 0:
    return ()
  prefixes = []
  for key in backbone_keys(model_cfg):
    prefixes.append(f'{key}/stem/')
    prefixes.extend(f'{key}/stage{i}_' for i in range(1, n))
  return tuple(prefixes)


def init_variables(model: Yolact, rng: jax.Array, height: int, width: int,
                   motion_channels: int) -> dict:
  """{'params', 'batch_stats'} for inputs of height x width (jitted; wrap in jax.eval_shape for
  shapes only).

  The initialisers draw from an 'rbg' key derived from `rng` (deterministically): XLA:CPU compiles
  the hundreds of per-parameter draws of the default partitionable threefry ~2.5x slower.
  """
  init_rng = jax.random.wrap_key_data(jax.random.bits(rng, (4,), jnp.uint32), impl='rbg')
  image = jnp.zeros((1, height, width, 3), jnp.float32)
  motion = jnp.zeros((1, height, width, motion_channels), jnp.float32) if motion_channels else None
  return _jitted_init(model)(init_rng, image, motion)


@functools.lru_cache(maxsize=8)
def _jitted_init(model: Yolact):
  """One jitted init per model (modules compare by their fields), so repeated inits of the same
  architecture reuse the compilation."""
  return jax.jit(functools.partial(model.init, train=False))


def count_params(params, exclude_aux: bool = True) -> int:
  """Number of parameters in a tree (arrays or shape structs), by default without the auxiliary
  segmentation convs (they only serve training, as in YOLACT's published counts)."""
  total = 0
  for path, leaf in jax.tree_util.tree_leaves_with_path(params):
    if exclude_aux and any(getattr(k, 'key', None) == SEGM_AUX_NAME for k in path):
      continue
    total += math.prod(leaf.shape)
  return total
