"""The embedded default: a small two-stream RGB+OF MobileNetV2 model on synthetic road scenes.

  python -m imseg_jax.train                      # this config, workdir workdirs/synthetic_default
  python -m imseg_jax.train --config configs/synthetic/default.py:rgb   # the RGB-only baseline

The synthetic set (generated once, cached) is seen by a moving camera; only motion tells moving
from static objects, so the RGB-only variant shows what motion input is worth. Sized to train,
evaluate and write overlays in under 20 minutes on 2 CPU cores.
"""

from imseg_jax import config


def get_config(arg=None):
  c = config.base_config()
  c.data.height = 128
  c.data.width = 160
  c.data.max_instances = 16
  c.datasets.main.synthetic.num_train = 1000
  c.datasets.main.synthetic.num_val = 200
  c.datasets.main.synthetic.height = 128
  c.datasets.main.synthetic.width = 160

  c.model.backbone = 'mobilenet_v2'
  c.model.width_multiplier = 0.5
  c.model.motion_mode = arg or 'rgb_of'
  c.model.fpn_channels = 64
  c.model.protonet_channels = 64
  c.model.head_channels = 64
  c.model.num_prototypes = 16
  c.model.anchors.scales = (12, 24, 48, 96, 192)
  c.model.anchors.reference_size = 128

  c.train.batch_size = 8
  c.train.num_steps = 1500
  c.train.optimizer = 'sgd'
  c.train.lr = 2e-2
  c.train.warmup_steps = 100
  c.train.warmup_init = 1e-3
  c.train.lr_steps = (1100, 1400)
  c.train.grad_clip = 10.0
  c.train.log_every = 25
  c.train.ckpt_every = 500
  c.eval.batch_size = 8
  return c
