"""The embedded default: a small two-stream RGB+OF MobileNetV2 model on synthetic road scenes.

  python -m imseg_jax.train                      # this config, workdir workdirs/synthetic_default
  python -m imseg_jax.train --config configs/synthetic/default.py:rgb   # the RGB-only baseline
  python -m imseg_jax.train --config configs/synthetic/default.py:rgb_rgb

The synthetic set (generated once, cached) is seen by a moving camera; only motion tells moving
from static objects, so the RGB-only variant shows what motion input is worth. Sized to train,
evaluate and write overlays in under 20 minutes on 2 CPU cores. Trained from scratch (no ImageNet
weights), so unlike the paper's KITTI configs it uses trainable BatchNorm and AdamW, and movers
whose flow differs from the static world's by at least 3 px (at 256 px width).

The settings live in `imseg_jax.presets.synthetic_default`, so `python -m imseg_jax.train` finds
them in an installed package too.
"""

from imseg_jax import presets


def get_config(arg=None):
  return presets.synthetic_default(arg)
