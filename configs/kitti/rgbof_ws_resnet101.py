"""KITTI InstanceMotSeg: RGB+OF, one weight-shared ResNet101 for both (WS; paper: 49.6M).

BatchNorm is frozen, so both streams use the ImageNet statistics; with trainable BatchNorm
(`--config.model.frozen_bn=false`) each stream keeps its own statistics, the weights shared.

  python -m imseg_jax.train --config configs/kitti/rgbof_ws_resnet101.py \
      --workdir workdirs/kitti/rgbof_ws_resnet101
  python -m imseg_jax.benchmark --config configs/kitti/rgbof_ws_resnet101.py
"""

from imseg_jax.presets import kitti_config


def get_config(arg=None):
  del arg
  return kitti_config('resnet101', 'rgb_of', shared_streams=True)
