"""Settings shared by every KITTI InstanceMotSeg experiment (the paper's training setup).

Not an experiment itself: each `configs/kitti/<row>.py` calls `kitti_config(...)` with what its
row of the paper's tables changes. Input 550x550, batch 4, SGD (momentum 0.9, weight decay 5e-4),
lr 1e-4 divided by 10 at 280k steps, frozen BatchNorm (batch below 6), precomputed flow,
ImageNet-pretrained backbones, YOLACT's yolact_base anchors. The dataset root is the converted
release (`python -m imseg_jax.data.kitti_moseg`); the backbone weights are torchvision's ImageNet
files, downloaded into `weights/` by `python -m imseg_jax.models.pretrained <backbone>`. To train
from scratch, BatchNorm has to train too (`config.check_config` refuses frozen BatchNorm without
pretrained statistics):

  python -m imseg_jax.train --config configs/kitti/<row>.py \
      --config.model.pretrained= --config.model.frozen_bn=false

Choices where the paper and YOLACT's code leave room:
- Schedule: 150 epochs, as the paper trains. With ~10.3k training frames (80% of 12,919) at
  batch 4 that is 150 * 10,335 / 4 = 387.6k steps, so `train.num_steps` = 388,000 (for another
  split: ceil(150 * training frames / 4)). The paper also lists lr steps at 280k and 600k, which
  are YOLACT's (YOLACT runs 800k steps, with further steps at 700k and 750k); both are kept as
  stated, so only the 280k step falls inside the 150 epochs, and a run with
  `--config.train.num_steps=800000` gets YOLACT's length with the paper's two steps. The 150
  epochs win over YOLACT's 800k because they are what the paper says it trained; that its 600k
  step lies beyond them suggests the step values were carried over from YOLACT's config.
- Anchors: three squares per location of side s, s / sqrt(2) and s sqrt(2)
  (`model.anchors.square_quirk`), sized by YOLACT's rule (`model.anchors.size_rule='max_size'`):
  YOLACT's released yolact_base config, which the paper builds on, makes its 1:2 and 2:1 anchors
  square by a bug it keeps for its trained models. Set square_quirk=false for true rectangles
  (YOLACT++ and mmdetection). At 550x550 both size rules give the same anchors.
- EfficientNet backbones train with stochastic depth 0.2 (`model.drop_path_rate`), the rate
  torchvision trains its ImageNet EfficientNet-B0..B3 with; the other backbones have none.
"""

import ml_collections

from imseg_jax import config
from imseg_jax.models import pretrained

KITTI_ROOT = 'data/kitti_instancemotseg'
DAVIS_ROOT = 'data/davis2017_motion'


def kitti_config(backbone: str, motion_mode: str = 'rgb_of', *, shared_streams: bool = False,
                 heads: tuple[str, ...] = ('motion',)):
  """The base config with the paper's KITTI settings (module docstring) and the model variant."""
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
  c.model.anchors.square_quirk = True
  c.model.anchors.size_rule = 'max_size'
  if backbone.startswith('efficientnet'):
    c.model.drop_path_rate = 0.2

  c.train.batch_size = 4
  c.train.optimizer = 'sgd'
  c.train.lr = 1e-4
  c.train.momentum = 0.9
  c.train.weight_decay = 5e-4
  c.train.lr_steps = (280_000, 600_000)
  c.train.lr_decay = 0.1
  c.train.num_steps = 388_000                 # 150 epochs of ~10.3k frames at batch 4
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
