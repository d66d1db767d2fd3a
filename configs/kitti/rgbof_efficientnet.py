"""KITTI InstanceMotSeg: RGB+OF, two EfficientNet-B1 streams (paper: 21.2M; B1 fits).

Stochastic depth 0.2 in both streams (`model.drop_path_rate`, as torchvision trains B1).

  python -m imseg_jax.train --config configs/kitti/rgbof_efficientnet.py \
      --workdir workdirs/kitti/rgbof_efficientnet
  python -m imseg_jax.benchmark --config configs/kitti/rgbof_efficientnet.py
"""

from imseg_jax.presets import kitti_config


def get_config(arg=None):
  del arg
  return kitti_config('efficientnet_b1', 'rgb_of')
