"""File I/O shared by the data layer: whole-file reads, atomic writes, JSON and image codecs.

Every error names the file (or the record the bytes came from) in a `DataError`. Writes go to a
temporary file in the target's folder that is renamed into place, so an interrupted write never
leaves a half-written file where a reader looks.
"""

from __future__ import annotations

import hashlib
import io
import json
import multiprocessing
import os
import pathlib
import threading
import warnings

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


def decode_image(data: bytes, what, cache_dir: str = '') -> np.ndarray:
  """Decodes PNG/JPEG bytes of an 8-bit 3-channel image (alpha dropped) to RGB uint8 [H, W, 3].

  `what` (the file, or the record the bytes come from) names the source in errors. With a
  `cache_dir` the decoded pixels are kept there (`DecodedCache`) and later calls with the same
  bytes read them back instead of decoding again.
  """
  if cache_dir:
    return DecodedCache(cache_dir).image(data, what)
  image = imdecode(data, cv2.IMREAD_UNCHANGED, what)
  if image.dtype != np.uint8:
    raise DataError(f'{what}: image must be 8-bit, got {image.dtype}')
  if image.ndim != 3 or image.shape[2] not in (3, 4):
    channels = 1 if image.ndim == 2 else image.shape[2]
    raise DataError(f'{what}: image must have 3 channels (RGB), got {channels}')
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB if image.shape[2] == 3 else cv2.COLOR_BGRA2RGB)


def read_image(path, cache_dir: str = '') -> np.ndarray:
  """Reads an 8-bit 3-channel image (alpha dropped) as RGB uint8 [H, W, 3] (`decode_image`)."""
  return decode_image(read_bytes(path), path, cache_dir)


class DecodedCache:
  """Decoded frames kept on disk as .npy files, named by the SHA-256 of the encoded bytes (and
  the OpenCV version, whose JPEG decoder may change): `data.frame_cache`.

  A KITTI-size PNG frame takes ~6 ms to decode and ~0.3 ms to hash and read back, so from the
  second epoch on a training sample costs a third less host time. Keyed by content, an entry can
  never be stale: an edited frame gets a new name, and the folder may be deleted at any time.
  Entries are written atomically, so concurrent loader workers and an interrupted run leave only
  whole files; one that fails to load (damaged on disk) is decoded and written again. A failed
  write (disk full, read-only folder) is reported once per process and the frame is used as
  decoded. Costs 3 bytes a pixel on disk: 1.4 MB a KITTI frame.
  """
  _write_failed = False

  def __init__(self, root: str):
    self.root = str(root)

  def path(self, data: bytes) -> str:
    key = hashlib.sha256(cv2.__version__.encode() + b'\0' + data).hexdigest()
    return os.path.join(self.root, key[:2], key + '.npy')

  def image(self, data: bytes, what) -> np.ndarray:
    """`decode_image(data, what)`, read from the cache when it holds these bytes."""
    path = self.path(data)
    try:
      image = np.load(path, allow_pickle=False)
      if image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3:
        return image
    except (OSError, ValueError, EOFError):    # none yet, or damaged: decoded and written below
      pass
    image = decode_image(data, what)
    self._store(path, image)
    return image

  def _store(self, path: str, image: np.ndarray) -> None:
    buffer = io.BytesIO()
    np.save(buffer, image, allow_pickle=False)
    try:
      write_bytes(path, buffer.getvalue())
    except OSError as e:
      if not DecodedCache._write_failed:
        DecodedCache._write_failed = True
        warnings.warn(f'data.frame_cache: cannot write {path} ({e.strerror or e}); frames are '
                      'decoded every time', stacklevel=2)


def ordered_map(fn, tasks: list, workers: int):
  """Yields `fn(task)` for every task, in order: in this process when `workers` is 1, else in
  `workers` spawned processes (spawned, not forked: safe beside JAX's threads; a calling script
  needs the `if __name__ == '__main__':` guard)."""
  if workers == 1:
    yield from map(fn, tasks)
    return
  with multiprocessing.get_context('spawn').Pool(workers) as pool:
    yield from pool.imap(fn, tasks, chunksize=4)
