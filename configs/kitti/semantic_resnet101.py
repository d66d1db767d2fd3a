"""KITTI InstanceMotSeg: semantic instance segmentation only, RGB-only ResNet101.

  python -m imseg_jax.train --config configs/kitti/semantic_resnet101.py \
      --workdir workdirs/kitti/semantic_resnet101
  python -m imseg_jax.benchmark --config configs/kitti/semantic_resnet101.py
"""

from imseg_jax.presets import kitti_config


def get_config(arg=None):
  del arg
  return kitti_config('resnet101', 'rgb', heads=('semantic',))
