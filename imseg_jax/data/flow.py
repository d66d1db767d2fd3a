"""Optical flow: Middlebury .flo and KITTI 16-bit PNG I/O, OpenCV flow, warping, colour coding.

Convention (docs/datasets.md): `flow[y, x] = (dx, dy)` means pixel (x, y) of the annotated frame is
found at (x + dx, y + dy) in the paired frame, so `warp(pair, flow)` reproduces the annotated frame.

`python -m imseg_jax.data.precompute_flow` computes flow files for a whole canonical root.
"""

from __future__ import annotations

import os
import pathlib

import cv2
import numpy as np

from imseg_jax.data import files
from imseg_jax.errors import DataError

FLOW_METHODS = ('dis-ultrafast', 'dis-fast', 'dis-medium', 'farneback')

_FLO_MAGIC = np.float32(202021.25)
_DIS_PRESETS = {
    'dis-ultrafast': cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    'dis-fast': cv2.DISOPTICAL_FLOW_PRESET_FAST,
    'dis-medium': cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}
# Flow larger than this many times the image's larger side moves a pixel far outside the frame:
# no real motion between neighbouring frames does, so such a file is corrupt (or stores a sentinel
# such as Middlebury's 1e9 "unknown" value, which the canonical format does not use).
MAX_FLOW_FACTOR = 2.0
_KITTI_OFFSET = 2.0**15
_KITTI_SCALE = 64.0

# Middlebury colour wheel: segment lengths red->yellow->green->cyan->blue->magenta->red.
_WHEEL_SEGMENTS = (15, 6, 4, 11, 13, 6)
_WHEEL_STOPS = ((1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 1, 1), (0, 0, 1), (1, 0, 1), (1, 0, 0))


def _check_flow(flow, what) -> np.ndarray:
  flow = np.asarray(flow)
  if flow.ndim != 3 or flow.shape[2] != 2:
    raise ValueError(f'{what}: flow must be [H, W, 2], got shape {flow.shape}')
  return flow.astype(np.float32, copy=False)


# Middlebury .flo.


def read_flo(path) -> np.ndarray:
  """Reads a Middlebury .flo file: float32 [H, W, 2] (read straight into the array)."""
  try:
    with open(path, 'rb') as f:
      header = f.read(12)
      size = os.fstat(f.fileno()).st_size
      if len(header) < 12 or np.frombuffer(header, '<f4', 1)[0] != _FLO_MAGIC:
        raise DataError(f'{path}: not a .flo file (bad magic number)')
      width, height = (int(v) for v in np.frombuffer(header, '<i4', 2, offset=4))
      if width <= 0 or height <= 0:
        raise DataError(f'{path}: bad .flo size {width}x{height}')
      expected = 12 + width * height * 8
      if size != expected:
        raise DataError(f'{path}: .flo of {width}x{height} needs {expected} bytes, file has '
                        f'{size} (truncated or corrupt)')
      flow = np.empty((height, width, 2), '<f4')
      if f.readinto(memoryview(flow).cast('B')) != flow.nbytes:
        raise DataError(f'{path}: .flo file changed while it was read')
  except OSError as e:
    raise DataError(f'{path}: cannot read file ({e.strerror or e})') from e
  return flow


def write_flo(path, flow) -> None:
  """Writes float32 [H, W, 2] flow as a Middlebury .flo file."""
  flow = _check_flow(flow, path)
  h, w = flow.shape[:2]
  header = np.array([_FLO_MAGIC], '<f4').tobytes() + np.array([w, h], '<i4').tobytes()
  files.write_bytes(path, header + flow.astype('<f4').tobytes())


# KITTI 16-bit PNG.


def read_kitti_flow(path) -> tuple[np.ndarray, np.ndarray]:
  """Reads a KITTI flow PNG: (flow float32 [H, W, 2], valid bool [H, W]); invalid flow is 0."""
  image = files.imdecode(files.read_bytes(path), cv2.IMREAD_UNCHANGED, path)
  if image.dtype != np.uint16 or image.ndim != 3 or image.shape[2] != 3:
    raise DataError(f'{path}: KITTI flow must be a 16-bit 3-channel PNG, got {image.dtype} '
                    f'{image.shape}')
  bgr = image.astype(np.float32)                # OpenCV order on disk: B = valid, G = v, R = u
  valid = image[..., 0] > 0
  flow = (bgr[..., [2, 1]] - _KITTI_OFFSET) / _KITTI_SCALE  # [H, W, 2]
  flow[~valid] = 0.0
  return flow, valid


def write_kitti_flow(path, flow, valid=None) -> None:
  """Writes flow as a KITTI PNG (1/64 px steps, +-512 px range); `valid` defaults to finite
  pixels."""
  if pathlib.Path(path).suffix.lower() != '.png':
    raise ValueError(f'{path}: KITTI flow files must end in .png')
  flow = _check_flow(flow, path)
  valid = np.isfinite(flow).all(-1) if valid is None else np.asarray(valid, bool)
  if valid.shape != flow.shape[:2]:
    raise ValueError(f'{path}: valid mask {valid.shape} does not match flow {flow.shape[:2]}')
  coded = np.nan_to_num(flow) * _KITTI_SCALE + _KITTI_OFFSET
  coded = np.clip(np.rint(coded), 0, 65535).astype(np.uint16)
  bgr = np.stack([valid.astype(np.uint16), coded[..., 1], coded[..., 0]], axis=-1)
  ok, data = cv2.imencode('.png', bgr)
  if not ok:
    raise DataError(f'{path}: OpenCV could not encode the flow PNG')
  files.write_bytes(path, data.tobytes())


def check_flow_values(flow: np.ndarray, what) -> np.ndarray:
  """Returns `flow` [H, W, 2]; a DataError naming `what` if any value is NaN or infinite, or
  larger than MAX_FLOW_FACTOR times the image's larger side (the one rule for the validator, the
  loaders and the TFDS records: such flow would silently change training and the metrics)."""
  high, low = float(flow.max(initial=0.0)), float(flow.min(initial=0.0))   # NaN if any is NaN
  if not np.isfinite(high) or not np.isfinite(low):
    bad = int((~np.isfinite(flow).all(-1)).sum())
    raise DataError(f'{what}: flow has {bad} pixels with NaN or infinite values')
  limit = MAX_FLOW_FACTOR * max(flow.shape[:2])
  largest = max(high, -low)
  if largest > limit:
    raise DataError(f'{what}: flow value {largest:.4g} px is beyond {MAX_FLOW_FACTOR:g}x the '
                    f'{flow.shape[1]}x{flow.shape[0]} image (corrupt file?)')
  return flow


def read_flow(path) -> np.ndarray:
  """Reads .flo or KITTI .png flow: float32 [H, W, 2], checked by `check_flow_values`."""
  ext = pathlib.Path(path).suffix.lower()
  if ext == '.flo':
    return check_flow_values(read_flo(path), path)
  if ext == '.png':
    return check_flow_values(read_kitti_flow(path)[0], path)
  raise DataError(f'{path}: unknown flow file type (expected .flo or .png)')


def write_flow(path, flow) -> None:
  """Writes flow as .flo or KITTI .png, by extension."""
  ext = pathlib.Path(path).suffix.lower()
  if ext == '.flo':
    write_flo(path, flow)
  elif ext == '.png':
    write_kitti_flow(path, flow)
  else:
    raise ValueError(f'{path}: unknown flow file type (expected .flo or .png)')


# Computing, warping and showing flow.


def check_method(method: str) -> None:
  if method not in FLOW_METHODS:
    raise ValueError(f'unknown flow method {method!r}; choose one of {", ".join(FLOW_METHODS)}')


def compute_flow(frame_rgb: np.ndarray, pair_rgb: np.ndarray, method: str = 'dis-medium'
                 ) -> np.ndarray:
  """Dense flow from the annotated frame to its pair: float32 [H, W, 2] in the convention of
  docs/datasets.md."""
  check_method(method)
  for name, rgb in (('frame', frame_rgb), ('pair', pair_rgb)):
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
      raise ValueError(f'{name} must be uint8 [H, W, 3] RGB, got {rgb.dtype} {rgb.shape}')
  if frame_rgb.shape != pair_rgb.shape:
    raise ValueError(f'frame {frame_rgb.shape} and pair {pair_rgb.shape} differ in shape')
  frame = cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2GRAY)
  pair = cv2.cvtColor(pair_rgb, cv2.COLOR_RGB2GRAY)
  # Both OpenCV methods return flow with prev(y, x) ~ next(y + v, x + u): our convention.
  if method == 'farneback':
    flow = cv2.calcOpticalFlowFarneback(frame, pair, None, pyr_scale=0.5, levels=5, winsize=15,
                                        iterations=3, poly_n=5, poly_sigma=1.2, flags=0)
  else:
    flow = cv2.DISOpticalFlow_create(_DIS_PRESETS[method]).calc(frame, pair, None)
  return flow.astype(np.float32, copy=False)


def warp(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
  """Backward warp: out[y, x] = image[y + dy, x + dx] (bilinear, edges replicated)."""
  flow = _check_flow(flow, 'warp')
  h, w = flow.shape[:2]
  if image.shape[:2] != (h, w):
    raise ValueError(f'image {image.shape[:2]} and flow {(h, w)} differ in size')
  ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
  return cv2.remap(image, xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REPLICATE)


def _colour_wheel() -> np.ndarray:
  """The Middlebury wheel, float [55, 3] RGB in [0, 1]: linear ramps between the hue stops."""
  segments = []
  for n, start, end in zip(_WHEEL_SEGMENTS, _WHEEL_STOPS[:-1], _WHEEL_STOPS[1:]):
    t = np.arange(n)[:, None] / n                 # [n, 1]
    segments.append((1 - t) * np.array(start) + t * np.array(end))
  return np.concatenate(segments)


def flow_to_color(flow: np.ndarray, max_magnitude: float | None = None) -> np.ndarray:
  """Middlebury colour coding (hue = direction, saturation = magnitude): uint8 RGB [H, W, 3].

  Magnitudes at or above `max_magnitude` (default: the field's largest) are fully saturated;
  non-finite flow is black.
  """
  flow = _check_flow(flow, 'flow_to_color')
  finite = np.isfinite(flow).all(-1)
  u = np.where(finite, flow[..., 0], 0.0)
  v = np.where(finite, flow[..., 1], 0.0)
  magnitude = np.hypot(u, v)
  if max_magnitude is None:
    max_magnitude = float(magnitude.max(initial=0.0))
  radius = np.clip(magnitude / max(max_magnitude, 1e-9), 0.0, 1.0)[..., None]
  wheel = _colour_wheel()
  n = len(wheel)
  position = (np.arctan2(-v, -u) / np.pi + 1) / 2 * (n - 1)   # 0 .. n-1 around the wheel
  k0 = np.floor(position).astype(np.int64)
  frac = (position - k0)[..., None]
  colour = (1 - frac) * wheel[k0 % n] + frac * wheel[(k0 + 1) % n]
  colour = 1 - radius * (1 - colour)            # white at zero motion
  rgb = np.floor(255 * colour).astype(np.uint8)
  rgb[~finite] = 0
  return rgb
