"""KITTI InstanceMotSeg / KITTI MoSeg Extended release -> canonical root (docs/datasets.md).

  python -m imseg_jax.data.kitti_moseg SRC DST [--kitti-raw RAW] [--test-fraction 0.2]
      [--seed 0] [--scale 0.5] [--image-format png] [--class-channels 1,2,3,4,5,6,7] [--workers 1]

SRC holds the extracted per-drive folders (`2011_09_26_drive_NNNN_sync_output_Data`, drive 0070
spelled `_syn_`, found at any depth), each with `rgb_img_Output`, `binary_img_Output`,
`np_array_moving_Output`, `np_array_All_classes_Output` and `Text_data_Output`. Every frame with a
text file is an annotated frame, frames with no moving object included (negatives). The release
is at twice KITTI's resolution; `--scale 0.5` (default) writes native 375x1242 frames with boxes
and masks scaled alike. What the converter assumes about the undocumented parts of the release,
and how it decides each label, is in docs/datasets.md; anything it skips is listed with its reason
in DST/conversion_report.json, and the split by drive in DST/splits.json.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import math
import os
import pathlib
import re
import sys
import zipfile

import cv2
import numpy as np
from scipy import optimize
import tqdm

from imseg_jax import errors
from imseg_jax.data import files
from imseg_jax.data import format as fmt
from imseg_jax.errors import DataError

# Class ids of the release's text files. Ids 1-4 and 6 are the paper's five classes; sitter, tram
# and misc are kept as categories of their own (semantic training uses `data.categories`).
RELEASE_CLASSES = {1: 'car', 2: 'van', 3: 'truck', 4: 'pedestrian', 5: 'sitter', 6: 'cyclist',
                   7: 'tram', 8: 'misc'}
CATEGORIES = [{'id': i, 'name': name} for i, name in RELEASE_CLASSES.items()]
# Class id held by each channel of the one-hot class maps (0 would be a background channel).
DEFAULT_CLASS_CHANNELS = (1, 2, 3, 4, 5, 6, 7)
RELEASE_FACTOR = 2            # the release is at twice KITTI raw's resolution
MIN_MATCH_IOU = 0.5           # an instance mask's box must overlap its text box at least this
MOVING_BONUS = 0.5            # matching prefers moving text lines (the masks are the moving ones)
UNCOVERED_WARNING = 0.2       # warn when this share of binary moving pixels has no moving object

SUBDIRS = {'rgb': 'rgb_img_Output', 'binary': 'binary_img_Output',
           'moving': 'np_array_moving_Output', 'classes': 'np_array_All_classes_Output',
           'text': 'Text_data_Output'}
_SUFFIXES = {'rgb': ('.jpg', '.jpeg', '.png'), 'binary': ('.png',), 'moving': ('.npz',),
             'classes': ('.npz',), 'text': ('.txt',)}
_TEXT_FIELDS = 'instance_id moving y0 x0 y1 x1 class'
_DRIVE_RE = re.compile(r'(\d{4}_\d{2}_\d{2})_drive_(\d{4})_syn')
_BOX_TOLERANCE = 2.0          # px (release resolution) a box may exceed the frame before clipping


# Reading the release.


def find_drives(src) -> dict[str, pathlib.Path]:
  """Maps drive names (`2011_09_26_drive_0001`) to their folders: those holding Text_data_Output."""
  src = pathlib.Path(src)
  if not src.is_dir():
    raise DataError(f'{src}: not a directory')
  drives = {}
  for text_dir in sorted(src.glob(f'**/{SUBDIRS["text"]}')):
    folder = text_dir.parent
    matches = _DRIVE_RE.findall(str(folder.resolve()))
    if not matches:
      raise DataError(f'{folder}: cannot tell the drive from the folder name (expected '
                      f'2011_09_26_drive_NNNN_sync_output_Data)')
    name = f'{matches[-1][0]}_drive_{matches[-1][1]}'
    if name in drives:
      raise DataError(f'drive {name} found twice: {drives[name]} and {folder}')
    drives[name] = folder
  if not drives:
    raise DataError(f'{src}: no drive folders (folders with {SUBDIRS["text"]}/) found')
  return drives


def frame_files(folder, suffixes) -> dict[int, str]:
  """Maps frame numbers (the last digits of each file stem) to the files of a folder."""
  folder = pathlib.Path(folder)
  if not folder.is_dir():
    return {}
  files = {}
  for path in sorted(folder.iterdir()):
    match = re.search(r'(\d+)$', path.stem)
    if path.suffix.lower() not in suffixes or not match:
      continue
    index = int(match.group(1))
    if index in files:
      raise DataError(f'{folder}: two files for frame {index}: {files[index]} and {path}')
    files[index] = str(path)
  return files


def raw_frame_dir(raw, drive: str) -> pathlib.Path:
  """KITTI raw's left colour camera folder of a drive: RAW/<date>/<drive>_sync/image_02/data."""
  return pathlib.Path(raw, drive[:10], f'{drive}_sync', 'image_02', 'data')


def _integer(value: float, what: str, where: str) -> int:
  if not value.is_integer():
    raise DataError(f'{where}: {what} must be an integer, got {value}')
  return int(value)


def parse_text(path, height: int, width: int) -> list[dict]:
  """Objects of a text file (`instance_id moving y0 x0 y1 x1 class` per line, release pixels).

  Returns dicts with `instance_id`, `moving`, `class_id` and `box` (x0, y0, x1, y1) clipped to
  the frame. A malformed line is a DataError naming the file and line.
  """
  text = files.read_bytes(path).decode('utf-8', 'replace')
  objects = []
  for number, line in enumerate(text.splitlines(), 1):
    fields = line.replace(',', ' ').split()
    if not fields:
      continue
    where = f'{path}:{number}'
    if len(fields) != 7:
      raise DataError(f'{where}: {len(fields)} fields, expected 7 ({_TEXT_FIELDS})')
    try:
      values = [float(v) for v in fields]
    except ValueError:
      raise DataError(f'{where}: non-numeric field in {line.strip()!r}') from None
    if not all(map(math.isfinite, values)):
      raise DataError(f'{where}: non-finite field in {line.strip()!r}')
    instance_id = _integer(values[0], 'instance_id', where)
    moving = _integer(values[1], 'the moving flag', where)
    class_id = _integer(values[6], 'the class', where)
    y0, x0, y1, x1 = values[2:6]
    if moving not in (0, 1):
      raise DataError(f'{where}: moving flag must be 0 or 1, got {moving}')
    if class_id not in RELEASE_CLASSES:
      raise DataError(f'{where}: unknown class id {class_id} (known: 1-8)')
    tol = _BOX_TOLERANCE
    if min(x0, y0) < -tol or x1 > width + tol or y1 > height + tol:
      raise DataError(f'{where}: box y0 x0 y1 x1 = {y0:g} {x0:g} {y1:g} {x1:g} lies outside '
                      f'the {width}x{height} frame (fields must be {_TEXT_FIELDS})')
    box = (max(x0, 0.0), max(y0, 0.0), min(x1, float(width)), min(y1, float(height)))
    if box[2] <= box[0] or box[3] <= box[1]:
      raise DataError(f'{where}: empty box y0 x0 y1 x1 = {y0:g} {x0:g} {y1:g} {x1:g}')
    objects.append({'instance_id': instance_id, 'moving': moving, 'class_id': class_id,
                    'box': box, 'line': number})
  return objects


def _load_npz(path, hw: tuple[int, int], channels: int | None) -> np.ndarray:
  """The single array of an npz file as bool [H, W, k]; k must equal `channels` when given."""
  try:
    with np.load(path, allow_pickle=False) as data:
      arrays = {key: data[key] for key in data.keys()}
  except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
    raise DataError(f'{path}: cannot read npz ({e})') from e
  if len(arrays) != 1:
    raise DataError(f'{path}: expected one array, found {sorted(arrays)}')
  array = next(iter(arrays.values()))
  if array.ndim == 2:
    array = array[..., None]
  if array.ndim != 3 or array.shape[:2] != hw or (channels and array.shape[2] != channels):
    want = f'{hw[0]} x {hw[1]} x {channels or "k"}'
    raise DataError(f'{path}: array of shape {array.shape}, expected {want} (the frame size)')
  return array > 0.5


def _read_binary(path, hw: tuple[int, int]) -> np.ndarray:
  image = files.imdecode(files.read_bytes(path), cv2.IMREAD_GRAYSCALE, path)
  if image.shape != hw:
    raise DataError(f'{path}: size {image.shape[1]}x{image.shape[0]} differs from the frame '
                    f'{hw[1]}x{hw[0]}')
  return image > 127


# Labels.


def _box_slices(box) -> tuple[slice, slice]:
  x0, y0, x1, y1 = box
  return slice(int(y0), math.ceil(y1)), slice(int(x0), math.ceil(x1))


def _box_iou(a, b) -> float:
  w = min(a[2], b[2]) - max(a[0], b[0])
  h = min(a[3], b[3]) - max(a[1], b[1])
  if w <= 0 or h <= 0:
    return 0.0
  inter = w * h
  return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def match_instance_masks(mask_boxes: list, objects: list[dict]) -> dict[int, int]:
  """Assigns instance masks to text lines: {object index: mask index}, one-to-one.

  The release does not say in which order, or for which objects, the npz holds masks, so they are
  matched by the IoU of the mask's bounding box with each text box (Hungarian, pairs under
  MIN_MATCH_IOU excluded), moving lines preferred. A DataError if a mask matches no line.
  """
  if not mask_boxes:
    return {}
  iou = np.array([[_box_iou(m, o['box']) for o in objects] for m in mask_boxes]).reshape(
      len(mask_boxes), len(objects))
  score = iou + MOVING_BONUS * np.array([o['moving'] for o in objects], float)[None]
  score = np.where(iou >= MIN_MATCH_IOU, score, -1e6)
  rows, cols = optimize.linear_sum_assignment(score, maximize=True) if objects else ([], [])
  assigned = {int(r): int(c) for r, c in zip(rows, cols) if iou[r, c] >= MIN_MATCH_IOU}
  for k, box in enumerate(mask_boxes):
    if k not in assigned:
      best = float(iou[k].max()) if objects else 0.0
      raise DataError(f'instance mask {k} (box x0 y0 x1 y1 = {[round(v) for v in box]}) '
                      f'matches no text line (best box IoU {best:.2f} < {MIN_MATCH_IOU})')
  return {c: r for r, c in assigned.items()}


def object_masks(objects: list[dict], hw: tuple[int, int], instance_masks, class_map, binary,
                 class_channels) -> tuple[list, list[str], np.ndarray]:
  """One mask (bool [H, W] at release resolution, or None) and its source per text object.

  Matched instance masks are used as they are ('instance'). Any other object gets the pixels of
  its class channel in `class_map` inside its box ('class_map'), restricted to the binary moving
  mask for moving objects and to its complement for static ones, minus pixels already owned by
  an instance mask or by a nearer object (objects are taken bottom edge first: in a road scene
  the lower box is the nearer one). None when nothing is left, or there is no class map.
  Also returns the class-map pixel counts under instance masks by class id, [9, channels], which
  test the channel-order assumption.
  """
  confusion = np.zeros((len(RELEASE_CLASSES) + 1, len(class_channels)), np.int64)
  masks = [None] * len(objects)
  sources = ['none'] * len(objects)
  if instance_masks is not None:
    stack = np.ascontiguousarray(np.moveaxis(instance_masks, -1, 0))   # [k, H, W]
    kept = [mask for mask in stack if mask.any()]
    boxes = [fmt.mask_box(mask) for mask in kept]
    for i, j in match_instance_masks(boxes, objects).items():
      masks[i], sources[i] = kept[j], 'instance'
      if class_map is not None:
        ys, xs = _box_slices(boxes[j])
        confusion[objects[i]['class_id']] += class_map[ys, xs][masks[i][ys, xs]].sum(0)
  if class_map is None:
    return masks, sources, confusion
  claimed = np.zeros(hw, bool)
  for mask in masks:
    if mask is not None:
      claimed |= mask
  order = sorted((i for i in range(len(objects)) if masks[i] is None),
                 key=lambda i: -objects[i]['box'][3])
  for i in order:
    obj = objects[i]
    channels = [c for c, cid in enumerate(class_channels) if cid == obj['class_id']]
    ys, xs = _box_slices(obj['box'])
    region = class_map[ys, xs][..., channels].any(-1) & ~claimed[ys, xs]
    if binary is not None:
      region &= binary[ys, xs] if obj['moving'] else ~binary[ys, xs]
    if region.any():
      masks[i] = np.zeros(hw, bool)
      masks[i][ys, xs] = region
      claimed[ys, xs] |= region
      sources[i] = 'class_map'
  return masks, sources, confusion


def shared_class_pixel_notes(objects: list[dict], sources: list[str], text) -> list[str]:
  """One note per pair of same-class objects whose boxes overlap and whose masks both come from
  the class map (no instance mask): the class map cannot tell whose the shared pixels are, and
  `object_masks` gives them to the object with the lower bottom edge (the nearer one)."""
  notes = []
  candidates = [i for i, source in enumerate(sources) if source != 'instance']
  for a, i in enumerate(candidates):
    for j in candidates[a + 1:]:
      bi, bj = objects[i]['box'], objects[j]['box']
      if objects[i]['class_id'] != objects[j]['class_id']:
        continue
      if min(bi[2], bj[2]) <= max(bi[0], bj[0]) or min(bi[3], bj[3]) <= max(bi[1], bj[1]):
        continue
      nearer = i if bi[3] >= bj[3] else j       # `object_masks`' order: bottom edge first
      notes.append(
          f'{text}:{objects[i]["line"]} and :{objects[j]["line"]}: two '
          f'{RELEASE_CLASSES[objects[i]["class_id"]]} boxes without instance masks overlap; '
          f'their shared class-map pixels go to line {objects[nearer]["line"]} (lower bottom '
          f'edge, the nearer object)')
  return notes


def _resize_mask(mask: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
  """Area-resamples a bool mask to `hw` and thresholds at one half."""
  if mask.shape == hw:
    return mask
  return cv2.resize(mask.astype(np.float32), (hw[1], hw[0]), interpolation=cv2.INTER_AREA) >= 0.5


def _annotation(obj: dict, mask, source: str, sx: float, sy: float, hw) -> dict:
  """Canonical annotation (without ids) at output resolution; no mask -> a crowd box region."""
  x0, y0, x1, y1 = obj['box']
  bx0, by0 = x0 * sx, y0 * sy
  bx1, by1 = min(x1 * sx, hw[1]), min(y1 * sy, hw[0])
  if mask is not None:
    mask = _resize_mask(mask, hw)
  if mask is None or not mask.any():
    mask = np.zeros(hw, bool)
    mask[int(by0):math.ceil(by1), int(bx0):math.ceil(bx1)] = True
    source = 'box'
  return {'category_id': obj['class_id'], 'bbox': [bx0, by0, bx1 - bx0, by1 - by0],
          'area': float(mask.sum()), 'iscrowd': int(source == 'box'),
          'segmentation': fmt.mask_to_rle(mask), 'moving': obj['moving'],
          'instance_id': obj['instance_id'], 'mask_source': source}


# Frames.


def _read_frame(entry: dict) -> tuple[np.ndarray, str, tuple[int, int]]:
  """RGB frame from KITTI raw (preferred: the original) or the release, its source, and the size
  of the release's label grid for it (twice a raw frame's size)."""
  if entry['raw']:
    image = files.read_image(entry['raw'])
    return image, 'kitti_raw', (image.shape[0] * RELEASE_FACTOR, image.shape[1] * RELEASE_FACTOR)
  image = files.read_image(entry['rgb'])
  return image, 'release', image.shape[:2]


def _resize_image(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
  if image.shape[:2] == hw:
    return image
  return cv2.resize(image, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def _write_copy(src: str, dst: str) -> None:
  """Hard-links `dst` to `src` (same bytes, no extra space), copying where links fail."""
  os.makedirs(os.path.dirname(dst), exist_ok=True)
  if os.path.lexists(dst):
    os.unlink(dst)
  try:
    os.link(src, dst)
  except OSError:
    files.write_bytes(dst, files.read_bytes(src))


def convert_frame(job: dict) -> dict:
  """Converts one annotated frame and writes its image and the pair frames assigned to it.

  Returns {'image': entry or None, 'annotations', 'skip': reason or None, 'notes', 'stats'}; a
  DataError inside the frame becomes its `skip` reason.
  """
  result = {'drive': job['drive'], 'frame': job['frame'], 'image': None, 'annotations': [],
            'skip': None, 'notes': [], 'stats': collections.Counter(), 'confusion': None}
  try:
    _convert_frame(job, result)
  except DataError as e:
    result['skip'] = str(e)
  return result


def _frame_labels(job: dict, src_hw, out_hw, result: dict) -> None:
  """Fills `result` with the frame's annotations at `out_hw`, notes and statistics."""
  objects = parse_text(job['text'], *src_hw)
  channels = job['class_channels']
  instance = _load_npz(job['moving_npz'], src_hw, None) if job['moving_npz'] else None
  class_map = _load_npz(job['classes_npz'], src_hw, len(channels)) if job['classes_npz'] else None
  binary = _read_binary(job['binary'], src_hw) if job['binary'] else None
  if instance is None and any(o['moving'] for o in objects):
    result['notes'].append(f'no {SUBDIRS["moving"]} file: moving masks from the class maps')
  if class_map is None and objects:
    result['notes'].append(f'no {SUBDIRS["classes"]} file: objects without an instance mask '
                           f'become crowd box regions')
  try:
    masks, sources, result['confusion'] = object_masks(objects, src_hw, instance, class_map,
                                                       binary, channels)
  except DataError as e:
    raise DataError(f'{job["moving_npz"]}: {e} of {job["text"]}') from None
  if class_map is not None:
    result['notes'] += shared_class_pixel_notes(objects, sources, job['text'])
  if binary is not None and binary.any():
    covered = np.zeros(src_hw, bool)
    for obj, mask in zip(objects, masks):
      if obj['moving'] and mask is not None:
        covered |= mask
    share = float((binary & ~covered).sum() / binary.sum())
    if share > UNCOVERED_WARNING:
      result['notes'].append(f'{share:.0%} of the binary moving mask belongs to no moving object')

  sx, sy = out_hw[1] / src_hw[1], out_hw[0] / src_hw[0]
  for obj, mask, source in zip(objects, masks, sources):
    ann = _annotation(obj, mask, source, sx, sy, out_hw)
    result['annotations'].append(ann)
    result['stats'][f'mask_{ann["mask_source"]}'] += 1
    if ann['mask_source'] == 'box':
      result['notes'].append(f'{job["text"]}:{obj["line"]}: no mask, kept as a crowd box region')
    if source == 'instance' and not obj['moving']:
      result['stats']['instance_masks_on_static_objects'] += 1
    if source != 'instance' and obj['moving'] and instance is not None:
      result['stats']['moving_objects_without_instance_mask'] += 1


def _convert_frame(job: dict, result: dict) -> None:
  image, image_source, src_hw = _read_frame(job)
  out_hw = (round(src_hw[0] * job['scale']), round(src_hw[1] * job['scale']))
  image = _resize_image(image, out_hw)
  for pair in job['extra_pairs']:                # unannotated frames that only this job pairs with
    files.write_image(os.path.join(job['dst'], fmt.PAIR_DIR, pair['file_name']),
                    _resize_image(_read_frame(pair)[0], out_hw))
  pair_path = os.path.join(job['dst'], fmt.PAIR_DIR, job['file_name'])
  try:
    _frame_labels(job, src_hw, out_hw, result)
  except DataError:
    if job['pair_self']:                         # a neighbouring frame still pairs with this one
      files.write_image(pair_path, image)
    raise
  image_path = os.path.join(job['dst'], fmt.IMAGE_DIR, job['file_name'])
  files.write_image(image_path, image)
  if job['pair_self']:
    _write_copy(image_path, pair_path)
  pair = job['pair']
  result['image'] = {
      'file_name': job['file_name'], 'width': out_hw[1], 'height': out_hw[0],
      'pair_file_name': pair['file_name'], 'sequence': job['drive'], 'frame_index': job['frame'],
      'pair_frame_index': pair['frame'], 'image_source': image_source,
      'pair_source': 'kitti_raw' if pair['raw'] else 'release'}


# Planning, splitting, writing.


def split_drives(frames_per_drive: dict[str, int], test_fraction: float, seed: int
                 ) -> dict[str, list[str]]:
  """Deterministic split by drive: in a seeded random order, a drive goes to `val` when that
  brings val's share of the frames closer to `test_fraction`; `train` keeps at least one drive."""
  names = sorted(frames_per_drive)
  target = test_fraction * sum(frames_per_drive.values())
  val, count = [], 0
  for i in np.random.default_rng(seed).permutation(len(names)):
    n = frames_per_drive[names[i]]
    if len(val) < len(names) - 1 and abs(count + n - target) < abs(count - target):
      val.append(names[i])
      count += n
  return {'train': sorted(set(names) - set(val)), 'val': sorted(val)}


def plan_drive(drive: str, folder, raw, dst, options: dict) -> tuple[list[dict], list[dict], int]:
  """Jobs of one drive's annotated frames, the frames skipped already, and unannotated frames."""
  files = {kind: frame_files(os.path.join(folder, sub), _SUFFIXES[kind])
           for kind, sub in SUBDIRS.items()}
  raw_files = frame_files(raw_frame_dir(raw, drive), ('.png',)) if raw else {}
  available = set(files['rgb']) | set(raw_files)
  ext = options['image_format']

  def frame(n):
    return {'frame': n, 'rgb': files['rgb'].get(n), 'raw': raw_files.get(n),
            'file_name': f'{drive}/{n:010d}.{ext}'}

  jobs, skipped = {}, []
  for n, text in sorted(files['text'].items()):
    if n not in available:
      where = f'{SUBDIRS["rgb"]}' + (' or KITTI raw' if raw else '')
      skipped.append({'drive': drive, 'frame': n, 'file': text,
                      'reason': f'no image of frame {n} in {where}'})
      continue
    m = n - 1 if n - 1 in available else n + 1 if n + 1 in available else None
    if m is None:
      skipped.append({'drive': drive, 'frame': n, 'file': text,
                      'reason': 'no previous or next frame to pair with'})
      continue
    jobs[n] = dict(frame(n), drive=drive, text=text, moving_npz=files['moving'].get(n),
                   classes_npz=files['classes'].get(n), binary=files['binary'].get(n),
                   pair=frame(m), pair_self=False, extra_pairs=[], dst=str(dst), **options)
  extra = set()
  for job in jobs.values():
    m = job['pair']['frame']
    if m in jobs:
      jobs[m]['pair_self'] = True
    elif m not in extra:
      extra.add(m)
      job['extra_pairs'].append(job['pair'])
  return list(jobs.values()), skipped, len(set(files['rgb']) - set(files['text']))


def _class_channel_check(confusion: np.ndarray, class_channels) -> tuple[dict, list[str]]:
  """Per class, the share of its instance-mask pixels in each class-map channel, and warnings
  where the dominant channel is not the one assumed for it."""
  table, warnings = {}, []
  for class_id, name in RELEASE_CLASSES.items():
    counts = confusion[class_id]
    if counts.sum() == 0:
      continue
    table[name] = [round(float(c) / float(counts.sum()), 3) for c in counts]
    dominant = int(counts.argmax())
    if class_channels[dominant] != class_id:
      warnings.append(f'{name} instance-mask pixels fall mostly in class-map channel {dominant}, '
                      f'assumed to hold class id {class_channels[dominant]}: check '
                      f'--class-channels')
  return table, warnings


def convert(src, dst, kitti_raw=None, test_fraction: float = 0.2, seed: int = 0,
            scale: float = 0.5, image_format: str = 'png',
            class_channels=DEFAULT_CLASS_CHANNELS, workers: int = 1, progress: bool = True
            ) -> dict:
  """Converts the release at `src` into the canonical root `dst`; returns the report written to
  `dst/conversion_report.json` (the split by drive is in `dst/splits.json`)."""
  if not 0 <= test_fraction < 1:
    raise ValueError(f'test_fraction must be in [0, 1), got {test_fraction}')
  if scale <= 0:
    raise ValueError(f'scale must be positive, got {scale}')
  if image_format not in ('png', 'jpg'):
    raise ValueError(f'image_format must be png or jpg, got {image_format!r}')
  class_channels = tuple(int(c) for c in class_channels)
  drives = find_drives(src)
  options = {'scale': scale, 'image_format': image_format, 'class_channels': class_channels}
  jobs, skipped, warnings, unannotated = [], [], [], 0
  for drive, folder in drives.items():
    if kitti_raw and not raw_frame_dir(kitti_raw, drive).is_dir():
      warnings.append(f'{raw_frame_dir(kitti_raw, drive)}: missing, drive {drive} uses the '
                      f'release frames only')
    drive_jobs, drive_skipped, drive_unannotated = plan_drive(drive, folder, kitti_raw, dst,
                                                              options)
    jobs += drive_jobs
    skipped += drive_skipped
    unannotated += drive_unannotated
  annotated = len(jobs) + len(skipped)
  per_drive = collections.Counter(job['drive'] for job in jobs)
  splits = split_drives({d: per_drive[d] for d in drives}, test_fraction, seed)

  bar = {'total': len(jobs), 'desc': 'kitti frames', 'disable': not progress}
  if workers > 1:
    with concurrent.futures.ProcessPoolExecutor(workers) as pool:
      results = list(tqdm.tqdm(pool.map(convert_frame, jobs, chunksize=4), **bar))
  else:
    results = [convert_frame(job) for job in tqdm.tqdm(jobs, **bar)]

  stats, notes, kept = collections.Counter(), [], []
  confusion = np.zeros((len(RELEASE_CLASSES) + 1, len(class_channels)), np.int64)
  for r in results:
    where = {'drive': r['drive'], 'frame': r['frame']}
    if r['image'] and not os.path.isfile(fmt.pair_path(dst, r['image'])):
      r['skip'] = f'its pair frame {r["image"]["pair_frame_index"]} could not be converted'
    if r['skip']:
      skipped.append(dict(where, file=None, reason=r['skip']))
      continue
    kept.append(r)
    notes += [dict(where, note=n) for n in r['notes']]
    stats.update(r['stats'])
    if r['confusion'] is not None:
      confusion += r['confusion']
  channel_table, channel_warnings = _class_channel_check(confusion, class_channels)

  counts, image_id, ann_id = {}, 0, 0
  for split, names in splits.items():
    images, annotations, negatives = [], [], 0
    objects = {name: collections.Counter() for name in RELEASE_CLASSES.values()}
    for r in (r for r in kept if r['drive'] in names):
      image_id += 1
      images.append(dict(r['image'], id=image_id))
      negatives += not any(ann['moving'] for ann in r['annotations'])
      for ann in r['annotations']:
        ann_id += 1
        annotations.append(dict(ann, id=ann_id, image_id=image_id))
        objects[RELEASE_CLASSES[ann['category_id']]]['moving' if ann['moving'] else 'static'] += 1
    fmt.write_split(dst, split, images, annotations, CATEGORIES)
    counts[split] = {'drives': len(names), 'frames': len(images), 'negative_frames': negatives,
                     'objects': {name: dict(c) for name, c in objects.items() if c}}
  pairs = collections.Counter(
      f'{"previous" if r["image"]["pair_frame_index"] < r["frame"] else "next"} frame from '
      f'{r["image"]["pair_source"]}' for r in kept)
  report = {
      'source': str(src), 'kitti_raw': str(kitti_raw) if kitti_raw else None, 'scale': scale,
      'class_channels': list(class_channels), 'counts': counts, 'annotated_frames': annotated,
      'unannotated_frames': unannotated,
      'skipped_frames': sorted(skipped, key=lambda s: (s['drive'], s['frame'])),
      'mask_sources': {k[5:]: v for k, v in sorted(stats.items()) if k.startswith('mask_')},
      'instance_masks_on_static_objects': stats['instance_masks_on_static_objects'],
      'moving_objects_without_instance_mask': stats['moving_objects_without_instance_mask'],
      'pairs': dict(sorted(pairs.items())), 'class_map_check': channel_table,
      'warnings': warnings + channel_warnings, 'notes': notes}
  files.write_json(os.path.join(dst, 'splits.json'),
                 {'seed': seed, 'test_fraction': test_fraction, **splits})
  files.write_json(os.path.join(dst, 'conversion_report.json'), report)
  return report


@errors.command
def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog='python -m imseg_jax.data.kitti_moseg',
                                   description=__doc__.split('\n\n')[0])
  parser.add_argument('src', help='folder holding the extracted per-drive folders')
  parser.add_argument('dst', help='canonical root to write')
  parser.add_argument('--kitti-raw', help='KITTI raw root (RAW/2011_09_26/<drive>_sync/...)')
  parser.add_argument('--test-fraction', type=float, default=0.2,
                      help='share of the annotated frames whose drives go to the val split')
  parser.add_argument('--seed', type=int, default=0, help='seed of the split by drive')
  parser.add_argument('--scale', type=float, default=0.5,
                      help='output size / release size (0.5: native KITTI 375x1242)')
  parser.add_argument('--image-format', choices=('png', 'jpg'), default='png')
  parser.add_argument('--class-channels', default=','.join(map(str, DEFAULT_CLASS_CHANNELS)),
                      help='class id held by each channel of the class maps (0: background)')
  parser.add_argument('--workers', type=int, default=1, help='processes converting frames')
  parser.add_argument('--max-skipped', type=float, default=fmt.MAX_SKIPPED_SHARE,
                      help='share of skipped frames above which the run fails (exit code 2)')
  args = parser.parse_args(argv)
  report = convert(args.src, args.dst, args.kitti_raw, args.test_fraction, args.seed, args.scale,
                   args.image_format, [int(c) for c in args.class_channels.split(',')],
                   args.workers)
  print(fmt.format_conversion_report(report))
  fmt.check_conversion(report, os.path.join(args.dst, 'conversion_report.json'),
                       args.max_skipped)
  return 0


if __name__ == '__main__':
  sys.exit(main())
