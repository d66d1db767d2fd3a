"""KITTI InstanceMotSeg: multi-task RGB+OF ResNet101, motion and semantic heads.

With ':davis' the motion head trains on DAVIS'17 while the semantic head trains on
InstanceMotSeg (the paper's semantic + DAVIS alternation).

  python -m imseg_jax.train --config configs/kitti/multitask_resnet101.py \
      --workdir workdirs/kitti/multitask_resnet101
  python -m imseg_jax.train --config configs/kitti/multitask_resnet101.py:davis \
      --config.datasets.davis.root=data/davis2017_motion
  python -m imseg_jax.benchmark --config configs/kitti/multitask_resnet101.py
"""

from imseg_jax.presets import multitask_config


def get_config(arg=None):
  return multitask_config('resnet101', arg)
