"""KITTI InstanceMotSeg: RGB-only baseline, ResNet101 (paper: 49.6M parameters).

  python -m imseg_jax.train --config configs/kitti/rgb_resnet101.py \
      --workdir workdirs/kitti/rgb_resnet101
  python -m imseg_jax.benchmark --config configs/kitti/rgb_resnet101.py
"""

from imseg_jax.presets import kitti_config


def get_config(arg=None):
  del arg
  return kitti_config('resnet101', 'rgb')
