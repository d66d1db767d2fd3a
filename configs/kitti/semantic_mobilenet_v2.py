"""KITTI InstanceMotSeg: semantic instance segmentation only, RGB-only MobileNetV2.

  python -m imseg_jax.train --config configs/kitti/semantic_mobilenet_v2.py \
      --workdir workdirs/kitti/semantic_mobilenet_v2
  python -m imseg_jax.benchmark --config configs/kitti/semantic_mobilenet_v2.py
"""

from imseg_jax.presets import kitti_config


def get_config(arg=None):
  del arg
  return kitti_config('mobilenet_v2', 'rgb', heads=('semantic',))
