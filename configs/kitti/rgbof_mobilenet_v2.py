"""KITTI InstanceMotSeg: RGB+OF, two MobileNetV2 streams (paper: 12.9M).

  python -m imseg_jax.train --config configs/kitti/rgbof_mobilenet_v2.py \
      --workdir workdirs/kitti/rgbof_mobilenet_v2
  python -m imseg_jax.benchmark --config configs/kitti/rgbof_mobilenet_v2.py
"""

from imseg_jax.presets import kitti_config


def get_config(arg=None):
  del arg
  return kitti_config('mobilenet_v2', 'rgb_of')
