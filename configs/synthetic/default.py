"""The embedded default: a small two-stream RGB+OF MobileNetV2 model on synthetic road scenes.

  python -m imseg_jax.train                      # this config, workdir workdirs/synthetic_default
  python -m imseg_jax.train --config configs/synthetic/default.py:rgb   # the RGB-only baseline
  python -m imseg_jax.train --config configs/synthetic/default.py:rgb_rgb

The synthetic set (generated once, cached) is seen by a moving camera; only motion tells moving
from static objects, so the RGB-only variant shows what motion input is worth. Sized to train,
evaluate and write overlays in under 20 minutes on 2 CPU cores. Trained from scratch (no
ImageNet weights), so unlike the paper's KITTI configs it uses trainable BatchNorm and AdamW, and
movers whose flow differs from the static world's by at least 3 px (at 256 px width).
"""

from imseg_jax import config

MOTION_MODES = ('rgb_of', 'rgb', 'rgb_rgb')


def get_config(arg=None):
  mode = arg or 'rgb_of'
  if mode not in MOTION_MODES:
    raise ValueError(f'configs/synthetic/default.py: arg must be one of {MOTION_MODES}, '
                     f'got {mode!r}')
  c = config.base_config()
  c.data.height = 128
  c.data.width = 160
  c.data.max_instances = 16
  c.data.flow_scale = 2.0
  c.data.augment.expand_prob = 0.0          # objects are already small at 128x160
  c.datasets.main.synthetic.num_train = 1000
  c.datasets.main.synthetic.num_val = 200
  c.datasets.main.synthetic.height = 128
  c.datasets.main.synthetic.width = 160
  c.datasets.main.synthetic.min_separation = 3.0

  c.model.backbone = 'mobilenet_v2'
  c.model.width_multiplier = 0.5
  c.model.motion_mode = mode
  c.model.fpn_channels = 64
  c.model.protonet_channels = 64
  c.model.head_channels = 64
  c.model.num_prototypes = 16
  c.model.frozen_bn = False
  c.model.anchors.scales = (12, 24, 48, 96, 192)
  c.model.anchors.reference_size = 128

  c.train.batch_size = 8
  c.train.num_steps = 2400
  c.train.optimizer = 'adamw'
  c.train.lr = 2e-3
  c.train.weight_decay = 1e-4
  c.train.warmup_steps = 100
  c.train.warmup_init = 1e-4
  c.train.lr_steps = (1900, 2250)
  c.train.grad_clip = 0.0
  c.train.log_every = 25
  c.train.ckpt_every = 500
  c.eval.batch_size = 8
  return c
