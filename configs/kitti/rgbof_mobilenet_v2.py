"""KITTI InstanceMotSeg: RGB+OF, two MobileNetV2 streams (paper: 12.9M).

  python -m imseg_jax.train --config configs/kitti/rgbof_mobilenet_v2.py \
      --workdir workdirs/kitti/rgbof_mobilenet_v2
  python -m imseg_jax.benchmark --config configs/kitti/rgbof_mobilenet_v2.py
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from kitti_common import kitti_config  # pylint: disable=wrong-import-position


def get_config(arg=None):
  del arg
  return kitti_config('mobilenet_v2', 'rgb_of')
