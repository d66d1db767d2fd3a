"""The embedded default: a small two-stream RGB+OF MobileNetV2 model on synthetic road scenes.

  python -m imseg_jax.train                      # this config, workdir workdirs/synthetic_default
  python -m imseg_jax.train --config configs/synthetic/default.py:rgb   # the RGB-only baseline
  python -m imseg_jax.train --config configs/synthetic/default.py:rgb_rgb

The synthetic set (generated once, cached) holds the realism scenes: fixed, pole-mounted, slow and
driving cameras, walkers and riders with swinging limbs, camera effects. Only motion tells moving
from static objects, so the RGB-only variant shows what motion input is worth; the RGB+OF model's
motion stream sees the flow minus a robust fit of the camera's planar motion, every sample gets
camouflaged movers (patches of the frame's own background that move in the flow, from 0.5 px a
frame, beside decoys that do not), half the samples' flow is blurred and noisy as estimated flow
is, anchors match at IoU 0.3 rather than YOLACT's 0.5 (its movers are a few pixels) and its
prototypes are at stride 2 rather than 4 (its thin movers). Sized for 2 CPU cores: data,
training, evaluation and overlays took 11-12 minutes on a 2-core AMD EPYC (AVX2) with the
depthwise layers' CPU kernel, 27-30 minutes on a 2-core Xeon without AMX before it (README,
Results). Trained from
scratch (no ImageNet weights), so unlike the paper's KITTI configs it uses trainable BatchNorm and
AdamW, and movers whose flow differs from the static world's by at least 3 px (at 256 px width).
`configs/synthetic/road_scenes.py` is the same model on the original scenes, without the
compensation.

The settings live in `imseg_jax.presets.synthetic_default`, so `python -m imseg_jax.train` finds
them in an installed package too.
"""

from imseg_jax import presets


def get_config(arg=None):
  return presets.synthetic_default(arg)
