"""The project's preset experiments, importable from the installed package.

`configs/` holds one small file per experiment (the paper's table rows and the synthetic runs);
each calls a function here with what its experiment changes, so the embedded default that
`python -m imseg_jax.train` runs without `--config` is found the same way from a source checkout
and from an installed wheel.

- `synthetic_default`: the embedded default (`configs/synthetic/default.py`): `road_scenes` on
  the realism scenes, with ego-motion compensation.
- `road_scenes`: the original road scenes with the renderer's exact flow
  (`configs/synthetic/road_scenes.py`; the default until it moved toward real footage), the base
  of `python -m imseg_jax.reproduce`.
- `synthetic_tiny`: the tiny config of the tests and smoke runs (`configs/synthetic/tiny.py`).
- `kitti_config`, `multitask_config`: the paper's KITTI InstanceMotSeg training setup, shared by
  every `configs/kitti/<row>.py`: input 550x550, batch 4, SGD (momentum 0.9, weight decay 5e-4),
  lr 1e-4 divided by 10 at 280k steps, frozen BatchNorm (batch below 6), precomputed flow,
  ImageNet-pretrained backbones, YOLACT's yolact_base anchors. The dataset root is the converted
  release (`python -m imseg_jax.data.kitti_moseg`); the backbone weights are torchvision's
  ImageNet files, downloaded into `weights/` by `python -m imseg_jax.models.pretrained
  <backbone>`. To train from scratch, BatchNorm has to train too (`config.check_config` refuses
  frozen BatchNorm without pretrained statistics):

    python -m imseg_jax.train --config configs/kitti/<row>.py \
        --config.model.pretrained= --config.model.frozen_bn=false

Choices where the paper and YOLACT's code leave room (KITTI):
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

from __future__ import annotations

import ml_collections

from imseg_jax import config as config_lib
from imseg_jax.data import inputs
from imseg_jax.models import pretrained

KITTI_ROOT = 'data/kitti_instancemotseg'
DAVIS_ROOT = 'data/davis2017_motion'
TINY_VARIANTS = {
    'rgb_of': dict(motion_mode='rgb_of'),
    'rgb': dict(motion_mode='rgb'),
    'rgb_rgb': dict(motion_mode='rgb_rgb'),
    'rgb_of_ws': dict(motion_mode='rgb_of', shared_streams=True),
    'multitask': dict(motion_mode='rgb_of', heads=('motion', 'semantic')),
    'semantic': dict(motion_mode='rgb', heads=('semantic',)),
}


def synthetic_default(motion_mode: str | None = None) -> ml_collections.ConfigDict:
  """The embedded default: `road_scenes`' model, schedule and budget, trained on the realism
  scenes (`datasets.main.synthetic.realism = 1.0`: fixed, pole-mounted and slow cameras, walkers
  with swinging limbs, camera effects), the RGB+OF model's motion stream seeing the flow minus
  its robust planar fit (`model.ego_motion = 'planar'`) and every sample given camouflaged
  movers and decoys (`data.augment.paste_prob = 1.0`; movers from 0.5 px a frame, `paste_speed
  = (0.5, 6.0)`), the flow blurred and noisy on half the samples as estimated flow is
  (`data.augment.flow_blur_prob = 0.5`), anchors matched at IoU 0.3 for its small movers and
  prototypes at stride 2 (`model.protonet_upsample = 4`) for its thin ones. Against
  `road_scenes` it keeps more of its AP off its renderer and finds movers in real video
  (docs/real_footage.md).
  `motion_mode` 'rgb' or 'rgb_rgb' gives the baselines on the same scenes and budget.
  """
  c = road_scenes(motion_mode)
  c.datasets.main.synthetic.realism = 1.0
  if c.model.motion_mode == 'rgb_of':            # the compensation and the pasted movers need flow
    c.model.ego_motion = 'planar'
    # Movers whose look is the frame's own background, beside decoys of the same look: only the
    # flow tells them apart. In two seeds the held-out family's movers found at the threshold rose
    # from 38% to 45-46% (the unseen animal from 13% to 21-25%) and vtest's walkers at the
    # training size from 8% to 17-21% (docs/real_footage.md), with them on half the samples. On
    # every sample, with the matching and prototypes below, in two seeds against half: the unseen
    # animal 43-56% -> 52-57%, vtest's walkers at the training size 28.5-30.7% -> 32.3-34.2%.
    c.data.augment.paste_prob = 1.0
    # Pasted movers from 0.5 input px a frame, not 1: vtest's walkers move a median 0.7 px a frame
    # at 160 px width. In two seeds against (1, 6): vtest's walkers at the training size 32.3-34.2%
    # -> 38.0-39.4% (moving IoU 41.3-42.2 -> 43.6-44.8), the unseen animal 52-57% -> 57-61%, own
    # val 50.37-50.63 -> 49.18-51.74, held-out 20.31-21.19 -> 19.56-20.35 (docs/real_footage.md).
    c.data.augment.paste_speed = (0.5, 6.0)
    # The flow blurred (sigma 0.5-2 px) and noisy (std up to 0.3 px) on half the samples, after
    # the pasted movers, as DIS smooths and perturbs it. In two seeds against three runs without:
    # held-out AP 19.56-21.67 -> 22.99-23.79 (38-42% -> 47-48% of its own), vtest's walkers at
    # the training size 38.0-42.4% -> 41.3-44.3% (moving IoU 43.6-44.8 -> 44.1-45.7), own val
    # 49.18-51.74 -> 48.79-49.67 (docs/real_footage.md).
    c.data.augment.flow_blur_prob = 0.5
  # Anchors match at IoU 0.3 (neutral from 0.2) instead of YOLACT's 0.5 / 0.4: at 128x160 half
  # the movers have no anchor at IoU 0.5 (the 12 px P3 anchors sit 8 px apart) and trained on
  # the one anchor the matching forces on them. With more positives the default's scores on
  # small movers rose: at IoU 0.4 / 0.3, vtest moving IoU 2.8 -> 24.5-30.1 and held-out AP
  # 9.46 -> 13.47-14.06 in two seeds (docs/heldout.md); at 0.3 / 0.2 with the camouflaged
  # movers, against 0.4 / 0.3, in two seeds the held-out movers found at the threshold
  # 44.6-45.9% -> 50.8-52.8%, vtest's walkers 17.1-21.2% -> 25.8-30.4% and its own mask AP
  # 39.85-40.79 -> 42.51-43.35 (docs/real_footage.md).
  c.loss.pos_iou = 0.3
  c.loss.neg_iou = 0.2
  # Prototypes at stride 2 (64x80), not YOLACT's 4: at stride 4 a walker's legs or an animal are a
  # prototype pixel or two wide. With the matching above, in two seeds the held-out movers found
  # at the threshold rose from 50.8-52.8% to 61.3-63.7%, the unseen animal from 23-25% to 43-56%,
  # for about 1.3 times the step (docs/real_footage.md).
  c.model.protonet_upsample = 4
  return c


def road_scenes(motion_mode: str | None = None) -> ml_collections.ConfigDict:
  """A small two-stream RGB+OF MobileNetV2 on the original synthetic road scenes (exact flow,
  a camera always driving) with the flow as it is: the base of the ablations in miniature.

  Input 128x160, MobileNetV2 x0.5, 64-channel FPN/protonet/heads, 16 prototypes, batch 8, 2,400
  AdamW steps. Trained from scratch (no ImageNet weights), so unlike the KITTI configs it uses
  trainable BatchNorm. `motion_mode` 'rgb' or 'rgb_rgb' gives the baselines with the same budget.
  """
  mode = motion_mode or 'rgb_of'
  if mode not in inputs.MOTION_MODES:
    raise ValueError(f'synthetic road scenes: motion mode must be one of {inputs.MOTION_MODES}, '
                     f'got {mode!r}')
  c = config_lib.base_config()
  c.data.height = 128
  c.data.width = 160
  c.data.max_instances = 16
  c.data.flow_scale = 2.0
  c.data.augment.expand_prob = 0.0          # objects are already small at 128x160
  # The SSD crop rule, tried on half the samples, and the 4 px box discard, not YOLACT's
  # always-crop with its inert IoU check and keep-every-box rule (the base defaults): with movers
  # of a few pixels at 128x160, YOLACT's rules gave this run motion mask AP 10.5 and moving IoU 0,
  # against 29.7 and 42.1 with these (same code and 2,400 steps; README).
  c.data.augment.crop_prob = 0.5
  c.data.augment.crop_iou_rule = 'ssd'
  c.data.augment.min_box_px = 4.0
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


def synthetic_tiny(variant: str | None = None) -> ml_collections.ConfigDict:
  """A tiny model on a tiny synthetic set for tests and smoke runs (seconds on a CPU).

  Variants: 'rgb_of' (default), 'rgb', 'rgb_rgb', 'rgb_of_ws' (shared streams), 'multitask'
  (RGB+OF, motion and semantic heads), 'semantic' (RGB-only, semantic head).
  """
  variant = variant or 'rgb_of'
  if variant not in TINY_VARIANTS:
    raise ValueError(f'tiny synthetic config: unknown variant {variant!r}; '
                     f'valid: {", ".join(TINY_VARIANTS)}')
  c = config_lib.base_config()
  c.data.height = 64
  c.data.width = 64
  c.data.max_instances = 8
  c.datasets.main.synthetic.num_train = 16
  c.datasets.main.synthetic.num_val = 8
  c.datasets.main.synthetic.height = 64
  c.datasets.main.synthetic.width = 64

  c.model.backbone = 'mobilenet_v2'
  c.model.width_multiplier = 0.25
  c.model.depth_multiplier = 0.25         # one block per stage: 7 of 17, compiles ~25% faster
  c.model.fpn_channels = 16
  c.model.protonet_channels = 16
  c.model.head_channels = 16
  c.model.num_prototypes = 8
  c.model.frozen_bn = False                # from scratch: BatchNorm trains (config.check_config)
  c.model.anchors.scales = (8, 16, 32, 64, 128)
  c.model.anchors.reference_size = 64
  for key, value in TINY_VARIANTS[variant].items():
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


def kitti_config(backbone: str, motion_mode: str = 'rgb_of', *, shared_streams: bool = False,
                 heads: tuple[str, ...] = ('motion',)):
  """The base config with the paper's KITTI settings (module docstring) and the model variant."""
  c = config_lib.base_config()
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
