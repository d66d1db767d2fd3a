"""Realism's camera effects on a rendered pair (`degrade`): the same optics, vignetting, JPEG
quality and base gain for both frames, as one camera films both, but each frame its own sensor
noise and a small gain change between them (auto exposure). Only the images change: the exact
flow, labels and depth are the renderer's, and an estimated flow (`dataset.stored_flow`) is
computed from the degraded images, as on real video.

Strengths scale with `realism` r in (0, 1]: defocus blur sigma up to 1.2 r px and, in half the
pairs, a linear motion blur up to 1 + 3 r px long (both at 256 px width, scaled with the width),
vignetting darkening the corners by up to 40 r %, base gain exp(N(0, 0.15 r)) and a frame-to-frame
change exp(N(0, 0.03 r)), Gaussian noise of sigma 0.5 + U(0, 3.5 r) (of 255), JPEG quality
drawn in [95 - 60 r, 95].
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from imseg_jax.data.synthetic.scene import REFERENCE_WIDTH


def _blur_kernel(rng: np.random.Generator, realism: float, width: int) -> np.ndarray:
  """One normalised 2-D kernel: a Gaussian (defocus) convolved, in half the cases, with a short
  line at a random angle (motion blur)."""
  scale = width / REFERENCE_WIDTH
  sigma = rng.uniform(0.0, 1.2 * realism) * scale
  length = (1.0 + rng.uniform(0.0, 3.0 * realism)) * scale if rng.random() < 0.5 else 0.0
  angle = rng.uniform(0.0, math.pi)
  radius = int(math.ceil(3 * sigma + length / 2)) + 1
  k = np.zeros((2 * radius + 1, 2 * radius + 1), np.float32)
  steps = max(int(math.ceil(length * 4)), 1)
  for s in np.linspace(-length / 2, length / 2, steps):       # the line, drawn sub-pixel
    x, y = radius + s * math.cos(angle), radius + s * math.sin(angle)
    x0, y0 = int(math.floor(x)), int(math.floor(y))
    fx, fy = x - x0, y - y0
    k[y0, x0] += (1 - fx) * (1 - fy)
    k[y0, x0 + 1] += fx * (1 - fy)
    k[y0 + 1, x0] += (1 - fx) * fy
    k[y0 + 1, x0 + 1] += fx * fy
  if sigma > 0:
    k = cv2.GaussianBlur(k, (2 * radius + 1, 2 * radius + 1), sigma,
                         borderType=cv2.BORDER_CONSTANT)
  return k / k.sum()


def degrade(rng: np.random.Generator, views: dict, realism: float) -> dict:
  """A copy of rendered `views` whose `image` and `pair` went through one camera (module
  docstring), drawn from `rng`; every other entry is the same array."""
  height, width = views['image'].shape[:2]
  kernel = _blur_kernel(rng, realism, width)
  ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
  radius2 = (((xs - (width - 1) / 2) / (width / 2)) ** 2
             + ((ys - (height - 1) / 2) / (height / 2)) ** 2) / 2   # 1 at the corners
  vignette = (1 - rng.uniform(0.0, 0.4 * realism) * radius2)[..., None]
  gain = math.exp(rng.normal(0.0, 0.15 * realism))
  change = math.exp(rng.normal(0.0, 0.03 * realism))
  noise = 0.5 + rng.uniform(0.0, 3.5 * realism)
  quality = int(rng.integers(round(95 - 60 * realism), 96))
  out = dict(views)
  for key, frame_gain in (('image', gain), ('pair', gain * change)):
    x = cv2.filter2D(views[key].astype(np.float32), -1, kernel, borderType=cv2.BORDER_REFLECT)
    x = x * (vignette * np.float32(frame_gain))
    x = x + rng.normal(0.0, noise, x.shape).astype(np.float32)
    x = np.clip(x + 0.5, 0, 255).astype(np.uint8)
    _, data = cv2.imencode('.jpg', np.ascontiguousarray(x[..., ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    out[key] = np.ascontiguousarray(cv2.imdecode(data, cv2.IMREAD_COLOR)[..., ::-1])
  return out
