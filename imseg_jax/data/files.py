"""File I/O shared by the data layer: whole-file reads, atomic writes, JSON and image codecs.

Every error names the file (or the record the bytes came from) in a `DataError`. Writes go to a
temporary file in the target's folder that is renamed into place, so an interrupted write never
leaves a half-written file where a reader looks.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import pathlib
import threading

import cv2
import numpy as np

from imseg_jax.errors import DataError

_JPEG_QUALITY = 95

# OpenCV logs its own "[ERROR] ... can't read header" lines for undecodable buffers; every such
# failure is reported once as a DataError naming the file (`imdecode`), so its log stays quiet.
cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)


def read_bytes(path) -> bytes:
  """Reads a whole file; a missing or unreadable file is a DataError naming it."""
  try:
    with open(path, 'rb') as f:
      return f.read()
  except OSError as e:
    raise DataError(f'{path}: cannot read file ({e.strerror or e})') from e


def write_bytes(path, data: bytes) -> None:
  """Writes a file atomically (temporary file in the same folder, then rename), making parents."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f'.{path.name}.{os.getpid()}.{threading.get_ident()}.tmp')
  try:
    tmp.write_bytes(data)
    os.replace(tmp, path)
  except BaseException:
    tmp.unlink(missing_ok=True)
    raise


# JSON.


def to_json(value):
  """`json.dumps` default for NumPy scalars and arrays."""
  if isinstance(value, np.integer):
    return int(value)
  if isinstance(value, np.floating):
    return float(value)
  if isinstance(value, np.ndarray):
    return value.tolist()
  raise TypeError(f'{type(value).__name__} is not JSON serialisable')


def read_json(path):
  """Parses a JSON file; DataError naming it if missing, unreadable or not valid JSON."""
  try:
    return json.loads(read_bytes(path))
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise DataError(f'{path}: not valid JSON ({e})') from e


def write_json(path, data) -> None:
  """Writes an indented JSON report file atomically."""
  write_bytes(path, json.dumps(data, indent=1, default=to_json).encode('utf-8'))


# Images.


def write_image(path, rgb: np.ndarray) -> None:
  """Writes an 8-bit RGB image as PNG or JPEG (by extension); PNG bytes depend only on pixels."""
  rgb = np.asarray(rgb)
  if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
    raise ValueError(f'{path}: expected uint8 [H, W, 3] RGB, got {rgb.dtype} {rgb.shape}')
  ext = pathlib.Path(path).suffix.lower()
  if ext == '.png':
    params = [cv2.IMWRITE_PNG_COMPRESSION, 3]
  elif ext in ('.jpg', '.jpeg'):
    params = [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY]
  else:
    raise ValueError(f'{path}: image extension must be .png, .jpg or .jpeg')
  ok, data = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
  if not ok:
    raise DataError(f'{path}: OpenCV could not encode the image')
  write_bytes(path, data.tobytes())


def imdecode(data: bytes, flags: int, what) -> np.ndarray:
  """`cv2.imdecode` of an encoded image with every failure a DataError naming `what`.

  OpenCV returns None for most undecodable buffers but raises `cv2.error` for some (an empty
  buffer, some truncated headers); both, and a 0-byte file, end here as one message.
  """
  if not data:
    raise DataError(f'{what}: empty image file (0 bytes)')
  try:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
  except cv2.error as e:
    raise DataError(f'{what}: corrupt or unsupported image file (OpenCV: '
                    f'{str(e).strip().splitlines()[-1]})') from None
  if image is None:
    raise DataError(f'{what}: corrupt or unsupported image file')
  return image


def decode_image(data: bytes, what) -> np.ndarray:
  """Decodes PNG/JPEG bytes of an 8-bit 3-channel image (alpha dropped) to RGB uint8 [H, W, 3].

  `what` (the file, or the record the bytes come from) names the source in errors.
  """
  image = imdecode(data, cv2.IMREAD_UNCHANGED, what)
  if image.dtype != np.uint8:
    raise DataError(f'{what}: image must be 8-bit, got {image.dtype}')
  if image.ndim != 3 or image.shape[2] not in (3, 4):
    channels = 1 if image.ndim == 2 else image.shape[2]
    raise DataError(f'{what}: image must have 3 channels (RGB), got {channels}')
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB if image.shape[2] == 3 else cv2.COLOR_BGRA2RGB)


def read_image(path) -> np.ndarray:
  """Reads an 8-bit 3-channel image (alpha dropped) as RGB uint8 [H, W, 3]."""
  return decode_image(read_bytes(path), path)


def ordered_map(fn, tasks: list, workers: int):
  """Yields `fn(task)` for every task, in order: in this process when `workers` is 1, else in
  `workers` spawned processes (spawned, not forked: safe beside JAX's threads; a calling script
  needs the `if __name__ == '__main__':` guard)."""
  if workers == 1:
    yield from map(fn, tasks)
    return
  with multiprocessing.get_context('spawn').Pool(workers) as pool:
    yield from pool.imap(fn, tasks, chunksize=4)
