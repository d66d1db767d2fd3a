"""Settings shared by every KITTI InstanceMotSeg experiment (the paper's training setup).

Not an experiment itself: each `configs/kitti/<row>.py` calls `kitti_config(...)` with what its
row of the paper's tables changes. Input 550x550, batch 4, SGD (momentum 0.9, weight decay 5e-4),
lr 1e-4 divided by 10 at 280k and 600k steps, frozen BatchNorm (batch below 6), precomputed flow,
ImageNet-pretrained backbones. The dataset root is the converted release
(`python -m imseg_jax.data.kitti_moseg`); the backbone weights are torchvision's ImageNet files,
downloaded into `weights/` by `python -m imseg_jax.models.pretrained <backbone>`
(`--config.model.pretrained=''` trains from scratch instead).
"""

import ml_collections

from imseg_jax import config
from imseg_jax.models import pretrained

KITTI_ROOT = 'data/kitti_instancemotseg'
DAVIS_ROOT = 'data/davis2017_motion'


def kitti_config(backbone: str, motion_mode: str = 'rgb_of', *, shared_streams: bool = False,
                 heads: tuple[str, ...] = ('motion',)):
  """The base config with the paper's KITTI settings and the given model variant."""
  c = config.base_config()
  c.data.height = 550
  c.data.width = 550
  c.data.flow_source = 'file'
  c.datasets.main.root = KITTI_ROOT

  c.model.backbone = backbone
  c.model.motion_mode = motion_mode
  c.model.shared_streams = shared_streams
  c.model.fusion = 'sum_fpn'
  c.model.heads = heads
  c.model.frozen_bn = True
  c.model.pretrained = pretrained.default_weights_path(backbone)

  c.train.batch_size = 4
  c.train.optimizer = 'sgd'
  c.train.lr = 1e-4
  c.train.momentum = 0.9
  c.train.weight_decay = 5e-4
  c.train.lr_steps = (280_000, 600_000)
  c.train.lr_decay = 0.1
  c.train.num_steps = 800_000
  return c


def multitask_config(backbone: str, arg=None):
  """Motion + semantic heads; arg 'davis' trains the motion head on DAVIS'17 instead.

  The paper alternates k steps on semantic labels and k steps on motion labels, the latter from
  InstanceMotSeg itself (default) or DAVIS'17 (converted with `python -m imseg_jax.data.davis`,
  flow precomputed with `python -m imseg_jax.data.flow`).
  """
  if arg not in (None, 'davis'):
    raise ValueError(f"multi-task configs take no arg or 'davis', got {arg!r}")
  c = kitti_config(backbone, 'rgb_of', heads=('semantic', 'motion'))
  if arg == 'davis':
    c.datasets.davis = ml_collections.ConfigDict(c.datasets.main.to_dict())
    c.datasets.davis.root = DAVIS_ROOT
    c.train.tasks.motion.dataset = 'davis'
  return c
