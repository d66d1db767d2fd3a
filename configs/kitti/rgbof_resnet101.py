"""KITTI InstanceMotSeg: RGB+OF, two ResNet101 streams, P3-P7 summed (paper: 95.9M).

  python -m imseg_jax.train --config configs/kitti/rgbof_resnet101.py \
      --workdir workdirs/kitti/rgbof_resnet101
  python -m imseg_jax.benchmark --config configs/kitti/rgbof_resnet101.py
"""

from imseg_jax.presets import kitti_config


def get_config(arg=None):
  del arg
  return kitti_config('resnet101', 'rgb_of')
