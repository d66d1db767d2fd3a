"""The network's inputs: YOLACT's image normalisation and the motion input of each motion mode.

`model_inputs` is the one place a (resized) sample becomes what the model sees, so training,
evaluation and inference on single frames feed the network identically:
- `image`: RGB normalised with YOLACT's ImageNet statistics in RGB order (`normalize_image`);
- `motion`: for 'rgb_of' the flow in input pixels divided by `data.flow_scale`, for 'rgb_rgb' the
  normalised paired frame, absent for 'rgb'.
"""

from __future__ import annotations

import cv2
import numpy as np

MOTION_MODES = ('rgb', 'rgb_rgb', 'rgb_of')
MEAN_RGB = np.array((123.68, 116.78, 103.94), np.float32)   # also expand's fill (augment.py)
STD_RGB = np.array((58.40, 57.12, 57.38), np.float32)
# (v - mean) / std of every uint8 value v per channel, as cv2.LUT's table [256, 1, 3].
_NORMALIZED = ((np.arange(256, dtype=np.float32)[:, None] - MEAN_RGB) / STD_RGB).reshape(256, 1, 3)


def normalize_image(rgb: np.ndarray) -> np.ndarray:
  """RGB uint8 [..., 3] -> float32 with YOLACT's mean and std (RGB order).

  A table lookup of the same float32 arithmetic: equal values in a tenth of the time.
  """
  rgb = np.ascontiguousarray(rgb)
  if rgb.dtype != np.uint8 or rgb.shape[-1] != 3:
    raise ValueError(f'normalize_image takes RGB uint8 [..., 3], got {rgb.dtype} {rgb.shape}')
  return cv2.LUT(rgb.reshape(-1, 1, 3), _NORMALIZED).reshape(rgb.shape)


def denormalize_image(image: np.ndarray) -> np.ndarray:
  """Inverse of `normalize_image`, rounded and clipped to RGB uint8."""
  rgb = np.asarray(image, np.float32) * STD_RGB + MEAN_RGB
  return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def model_inputs(sample: dict, data_cfg, motion_mode: str) -> dict:
  """`{'image': [H, W, 3], 'motion': [H, W, c]}` (float32; no 'motion' for RGB-only) of a sample
  already at the network's input size: `image` RGB uint8, `flow` [H, W, 2] px for 'rgb_of',
  `pair` RGB uint8 for 'rgb_rgb'."""
  if motion_mode not in MOTION_MODES:
    raise ValueError(f'motion_mode must be one of {MOTION_MODES}, got {motion_mode!r}')
  out = {'image': normalize_image(sample['image'])}
  if motion_mode == 'rgb_of':
    out['motion'] = np.asarray(sample['flow'], np.float32) / np.float32(data_cfg.flow_scale)
  elif motion_mode == 'rgb_rgb':
    out['motion'] = normalize_image(sample['pair'])
  return out
