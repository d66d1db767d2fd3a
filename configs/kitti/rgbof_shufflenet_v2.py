"""KITTI InstanceMotSeg: RGB+OF, two ShuffleNetV2 x1.0 streams (paper: 11.1M).

  python -m imseg_jax.train --config configs/kitti/rgbof_shufflenet_v2.py \
      --workdir workdirs/kitti/rgbof_shufflenet_v2
  python -m imseg_jax.benchmark --config configs/kitti/rgbof_shufflenet_v2.py
"""

from imseg_jax.presets import kitti_config


def get_config(arg=None):
  del arg
  return kitti_config('shufflenet_v2', 'rgb_of')
