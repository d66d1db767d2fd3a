"""A tiny model on a tiny synthetic set, for tests and smoke runs (seconds on a CPU).

  python -m imseg_jax.train --config configs/synthetic/tiny.py --workdir /tmp/tiny
  python -m imseg_jax.benchmark --config configs/synthetic/tiny.py:multitask --json

Variants (the arg after ':'): 'rgb_of' (default), 'rgb', 'rgb_rgb', 'rgb_of_ws' (shared streams),
'multitask' (RGB+OF, motion and semantic heads), 'semantic' (RGB-only, semantic head).
"""

from imseg_jax import config

VARIANTS = {
    'rgb_of': dict(motion_mode='rgb_of'),
    'rgb': dict(motion_mode='rgb'),
    'rgb_rgb': dict(motion_mode='rgb_rgb'),
    'rgb_of_ws': dict(motion_mode='rgb_of', shared_streams=True),
    'multitask': dict(motion_mode='rgb_of', heads=('motion', 'semantic')),
    'semantic': dict(motion_mode='rgb', heads=('semantic',)),
}


def get_config(arg=None):
  variant = arg or 'rgb_of'
  if variant not in VARIANTS:
    raise ValueError(f'configs/synthetic/tiny.py: unknown variant {variant!r}; '
                     f'valid: {", ".join(VARIANTS)}')
  c = config.base_config()
  c.data.height = 64
  c.data.width = 64
  c.data.max_instances = 8
  c.datasets.main.synthetic.num_train = 16
  c.datasets.main.synthetic.num_val = 8
  c.datasets.main.synthetic.height = 64
  c.datasets.main.synthetic.width = 64

  c.model.backbone = 'mobilenet_v2'
  c.model.width_multiplier = 0.25
  c.model.fpn_channels = 16
  c.model.protonet_channels = 16
  c.model.head_channels = 16
  c.model.num_prototypes = 8
  c.model.anchors.scales = (8, 16, 32, 64, 128)
  c.model.anchors.reference_size = 64
  for key, value in VARIANTS[variant].items():
    c.model[key] = value

  c.train.batch_size = 2
  c.train.num_steps = 4
  c.train.lr = 1e-3
  c.train.warmup_steps = 2
  c.train.warmup_init = 1e-4
  c.train.lr_steps = (3,)
  c.train.log_every = 1
  c.train.ckpt_every = 2
  c.train.num_overlays = 2
  c.eval.batch_size = 2
  c.eval.max_detections = 20
  return c
