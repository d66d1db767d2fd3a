"""The canonical dataset format: COCO instances JSON extended for motion, images, pairs and flow.

A root holds `annotations/<split>.json` and three file trees. Every file name in the JSON is
relative to its tree, as COCO's `file_name` is relative to the image folder:

  images[i].file_name       -> <root>/images/<file_name>       annotated frame (PNG/JPEG, 8-bit RGB)
  images[i].pair_file_name  -> <root>/pairs/<pair_file_name>   its paired frame (by default t-1)
  images[i].flow_file_name  -> <root>/flow/<flow_file_name>    optional flow (.flo or KITTI .png)

Images may also carry `sequence` (str) and `frame_index` (int >= 0), which the converters write
and nothing downstream needs; annotations carry `moving` (0 or 1). The rules every reader applies
to an entry (`image_problem`, `annotation_problems`, `mask_problems`) are the validator's rules
too, so a root `python -m imseg_jax.data.validate` passes is one every loader reads.
Flow convention: `flow[y, x] = (dx, dy)` means pixel (x, y) of the annotated frame is found at
(x + dx, y + dy) in the paired frame.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import pathlib
import shutil
import tempfile
from typing import Iterator

import cv2
import numpy as np
from pycocotools import mask as mask_util

from imseg_jax.config import is_int
from imseg_jax.data import files
from imseg_jax.data import flow as flow_lib
from imseg_jax.errors import DataError
from imseg_jax.errors import UserError

IMAGE_DIR = 'images'
PAIR_DIR = 'pairs'
FLOW_DIR = 'flow'
ANNOTATION_DIR = 'annotations'

IMAGE_KEYS = ('id', 'file_name', 'width', 'height', 'pair_file_name')
ANNOTATION_KEYS = ('id', 'image_id', 'category_id', 'bbox', 'segmentation', 'moving')
CATEGORY_KEYS = ('id', 'name')

# The rules of image and annotation entries (the validator reports them all, readers the first).

FILE_NAME_KEYS = ('file_name', 'pair_file_name', 'flow_file_name')
BBOX_TOLERANCE = 1e-3          # px: boxes may touch the border up to float rounding
AREA_TOLERANCE = 0.5           # an `area` further than this share from its mask's pixels is wrong
MIN_MASK_IN_BOX = 0.5          # a bbox must hold at least this share of its mask's pixels


def _is_number(value) -> bool:
  return (isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
          and bool(np.isfinite(value)))


def file_name_problem(name) -> str | None:
  """Why a file name of an image entry cannot be used, or None: it must be a non-empty relative
  path that stays inside its folder (no absolute path, no `..`), so a root never reads or a
  converter never writes outside itself."""
  if not isinstance(name, str) or not name:
    return 'must be a non-empty string'
  if name.startswith(('/', '\\')) or os.path.isabs(name) or (len(name) > 1 and name[1] == ':'):
    return 'must be relative to its folder, not absolute'
  if '..' in name.replace('\\', '/').split('/'):
    return 'must not leave its folder (..)'
  return None


def image_problem(image: dict) -> str | None:
  """Why an image entry is malformed (its keys, size, file names, sequence, frame_index), or
  None."""
  missing = [k for k in IMAGE_KEYS if k not in image]
  if missing:
    return f'lacks required keys {missing}'
  w, h = image['width'], image['height']
  if not (is_int(w) and is_int(h) and w > 0 and h > 0):
    return f'has bad width x height {w!r} x {h!r}'
  for key in FILE_NAME_KEYS:
    if key in image and not (key == 'flow_file_name' and image[key] in ('', None)):
      problem = file_name_problem(image[key])
      if problem:
        return f'{key} {image[key]!r} {problem}'
  if 'sequence' in image and not isinstance(image['sequence'], str):
    return f'sequence {image["sequence"]!r} is not a string'
  if 'frame_index' in image and not (is_int(image['frame_index']) and image['frame_index'] >= 0):
    return f'frame_index {image["frame_index"]!r} is not an integer >= 0'
  return None


def _bbox_problem(bbox, w: int, h: int) -> str | None:
  if not isinstance(bbox, (list, tuple)) or len(bbox) != 4 or not all(map(_is_number, bbox)):
    return f'bbox {bbox!r} must be 4 finite numbers [x, y, w, h]'
  x, y, bw, bh = bbox
  if bw <= 0 or bh <= 0:
    return f'bbox {list(bbox)} has a non-positive size'
  tol = BBOX_TOLERANCE
  if x < -tol or y < -tol or x + bw > w + tol or y + bh > h + tol:
    return f'bbox {list(bbox)} lies outside the {w}x{h} image'
  return None


def annotation_problems(ann: dict, width: int, height: int) -> list[str]:
  """The problems of an annotation's own fields on a `width` x `height` image (keys, moving,
  iscrowd, area, bbox, the segmentation's encoding); messages start with `annotation <id>`."""
  where = f'annotation {ann.get("id")!r}'
  problems = [f'{where} lacks required key {k!r}' for k in ANNOTATION_KEYS if k not in ann]
  problems += [f'{where}: {k} {ann[k]!r} is not an integer'
               for k in ('id', 'image_id', 'category_id') if k in ann and not is_int(ann[k])]
  if 'moving' in ann and (not is_int(ann['moving']) or ann['moving'] not in (0, 1)):
    problems.append(f'{where}: moving must be 0 or 1, got {ann["moving"]!r}')
  crowd = ann.get('iscrowd', 0)
  if not is_int(crowd) or crowd not in (0, 1):
    problems.append(f'{where}: iscrowd must be 0 or 1, got {crowd!r}')
  if 'area' in ann and not (_is_number(ann['area']) and ann['area'] >= 0):
    problems.append(f'{where}: area {ann["area"]!r} must be a finite number >= 0')
  if 'bbox' in ann:
    problem = _bbox_problem(ann['bbox'], width, height)
    if problem:
      problems.append(f'{where}: {problem}')
  if 'segmentation' in ann:
    try:
      check_segmentation(ann['segmentation'], height, width)
    except DataError as e:
      problems.append(f'{where}: malformed segmentation: {e}')
  return problems


def mask_problems(ann: dict, mask: np.ndarray) -> list[str]:
  """The problems of an annotation against its decoded mask [H, W] (fields already checked by
  `annotation_problems`): an empty mask of an object that is not a crowd region, an `area` far
  from the mask's pixel count, a bbox holding less than half of its mask."""
  where = f'annotation {ann.get("id")!r}'
  pixels = int(np.count_nonzero(mask))
  if not pixels:
    return [] if ann.get('iscrowd', 0) == 1 else [
        f'{where}: empty mask (an object without pixels; mark it iscrowd 1 or drop it)']
  problems = []
  area = ann.get('area')
  if area is not None and abs(area - pixels) > max(4.0, AREA_TOLERANCE * pixels):
    problems.append(f'{where}: area {area:g} is inconsistent with its mask of {pixels} pixels')
  if 'bbox' not in ann:                         # reported by `annotation_problems`
    return problems
  x, y, bw, bh = ann['bbox']
  x0, y0 = max(int(np.floor(x)), 0), max(int(np.floor(y)), 0)
  inside = int(np.count_nonzero(mask[y0:int(np.ceil(y + bh)), x0:int(np.ceil(x + bw))]))
  if inside < MIN_MASK_IN_BOX * pixels:
    problems.append(f'{where}: bbox {list(ann["bbox"])} holds only {inside} of its mask\'s '
                    f'{pixels} pixels (box far from its mask)')
  return problems


# Masks.


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float]:
  """The tight box (x0, y0, x1, y1) of a non-empty mask [H, W], in pixels, ends exclusive."""
  ys, xs = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
  return float(xs[0]), float(ys[0]), float(xs[-1] + 1), float(ys[-1] + 1)


def mask_to_rle(mask: np.ndarray) -> dict:
  """Encodes a binary mask [H, W] as COCO compressed RLE with `counts` as str."""
  mask = np.asarray(mask)
  if mask.ndim != 2:
    raise ValueError(f'mask must be [H, W], got shape {mask.shape}')
  rle = mask_util.encode(np.asfortranarray(mask != 0, dtype=np.uint8))
  h, w = rle['size']
  return {'size': [int(h), int(w)], 'counts': rle['counts'].decode('ascii')}


def _compressed_counts(counts: str) -> np.ndarray:
  """Parses COCO's compressed RLE string (5 bits per char, continuation bit, deltas from i-2)."""
  if not counts:
    raise DataError('empty RLE counts string')
  if not counts.isascii():
    raise DataError('RLE counts string has characters outside the COCO alphabet')
  c = np.frombuffer(counts.encode('ascii'), np.uint8).astype(np.int64) - 48
  if c.min() < 0 or c.max() > 63:
    raise DataError('RLE counts string has characters outside the COCO alphabet')
  more = (c & 0x20) != 0
  if more[-1]:
    raise DataError('RLE counts string is truncated')
  ends = np.flatnonzero(~more)                 # last char of each number
  starts = np.concatenate([[0], ends[:-1] + 1])
  lengths = ends - starts + 1
  if lengths.max() > 12:
    raise DataError('RLE counts string has a number too long to be a pixel count')
  position = np.arange(c.size) - np.repeat(starts, lengths)
  values = np.add.reduceat((c & 0x1f) << (5 * position), starts)
  negative = (c[ends] & 0x10) != 0
  values = values - (negative.astype(np.int64) << (5 * lengths))
  values[1::2] = np.cumsum(values[1::2])       # counts[i] += counts[i - 2] for i > 2
  values[2::2] = np.cumsum(values[2::2])
  return values


def _rle_counts(segmentation: dict, h: int, w: int) -> np.ndarray:
  """Checks an RLE dict against the image size and returns its run lengths (int64)."""
  size = segmentation.get('size')
  if not isinstance(size, (list, tuple)) or list(size) != [h, w]:
    raise DataError(f'RLE size {size} does not match the image size [{h}, {w}]')
  counts = segmentation.get('counts')
  if isinstance(counts, bytes):
    counts = counts.decode('latin-1')
  if isinstance(counts, str):
    values = _compressed_counts(counts)
  elif isinstance(counts, (list, tuple)):
    if not all(is_int(v) for v in counts):
      raise DataError('uncompressed RLE counts must be integers')
    values = np.asarray(counts, np.int64).reshape(-1)
  else:
    raise DataError(f'RLE counts must be a str or a list, got {type(counts).__name__}')
  if values.size and values.min() < 0:
    raise DataError('RLE has negative run lengths')
  if int(values.sum()) != h * w:
    raise DataError(f'RLE run lengths cover {int(values.sum())} pixels, the image has {h * w}')
  return values


def _check_polygons(polygons: list) -> None:
  if not polygons:
    raise DataError('empty polygon list')
  for poly in polygons:
    if not isinstance(poly, (list, tuple)) or len(poly) < 6 or len(poly) % 2:
      raise DataError('a polygon must be a flat list of at least 3 (x, y) points')
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
               for v in poly):
      raise DataError('polygon coordinates must be finite numbers')


def check_segmentation(segmentation, h: int, w: int) -> None:
  """Raises DataError unless `segmentation` is an RLE of size [h, w] or a list of polygons."""
  if isinstance(segmentation, dict):
    _rle_counts(segmentation, h, w)
  elif isinstance(segmentation, list):
    _check_polygons(segmentation)
  else:
    raise DataError(
        f'segmentation must be an RLE dict or polygons, got {type(segmentation).__name__}')


def decode_segmentation(segmentation, h: int, w: int) -> np.ndarray:
  """Decodes an RLE (str or list counts) or polygon segmentation to a uint8 {0, 1} mask [H, W]."""
  if isinstance(segmentation, list):
    _check_polygons(segmentation)
    rle = mask_util.merge(mask_util.frPyObjects([list(map(float, p)) for p in segmentation], h, w))
    segmentation = {'size': [h, w], 'counts': rle['counts']}
  if not isinstance(segmentation, dict):
    raise DataError(
        f'segmentation must be an RLE dict or polygons, got {type(segmentation).__name__}')
  counts = _rle_counts(segmentation, h, w)
  values = (np.arange(counts.size) % 2).astype(np.uint8)
  # RLE is column-major; OpenCV's transpose is a few times faster than a NumPy copy of `.T`.
  return cv2.transpose(np.repeat(values, counts).reshape(w, h)).reshape(h, w)


def annotation_masks(anns: list[dict], h: int, w: int) -> np.ndarray:
  """Decodes every annotation's segmentation: uint8 [N, H, W]; DataError on the first
  `mask_problems` (an empty object mask, an inconsistent area, a box far from its mask)."""
  masks = np.zeros((len(anns), h, w), np.uint8)
  for i, ann in enumerate(anns):
    try:
      masks[i] = decode_segmentation(ann['segmentation'], h, w)
    except (DataError, KeyError) as e:
      raise DataError(f'annotation {ann.get("id")}: bad segmentation: {e}') from e
    problems = mask_problems(ann, masks[i])
    if problems:
      raise DataError(problems[0])
  return masks


def is_moving(ann: dict) -> bool:
  """True for an independently moving object (`moving == 1`); DataError unless 0 or 1."""
  value = ann.get('moving')
  if not is_int(value) or value not in (0, 1):
    raise DataError(f'annotation {ann.get("id")}: moving must be 0 or 1, got {value!r}')
  return value == 1


# Split JSON files.


@dataclasses.dataclass
class Split:
  """One split of a canonical root, with annotations grouped by image (every image present)."""
  root: str
  split: str
  images: list[dict]
  anns_by_image: dict[int, list[dict]]
  categories: list[dict]


def split_path(root, split: str) -> str:
  return os.path.join(root, ANNOTATION_DIR, f'{split}.json')


def _entry_path(root, folder: str, image: dict, key: str) -> str:
  """`root/folder/image[key]`; DataError naming the image if the name breaks
  `file_name_problem`."""
  problem = file_name_problem(image.get(key))
  if problem:
    raise DataError(f'image {image.get("id")}: {key} {image.get(key)!r} {problem}')
  return os.path.join(root, folder, image[key])


def image_path(root, image: dict) -> str:
  return _entry_path(root, IMAGE_DIR, image, 'file_name')


def pair_path(root, image: dict) -> str:
  return _entry_path(root, PAIR_DIR, image, 'pair_file_name')


def flow_path(root, image: dict) -> str:
  """Path of the image's flow file; DataError if the image has no `flow_file_name`."""
  if not image.get('flow_file_name'):
    raise DataError(f'image {image.get("id")} ({image.get("file_name")}): no flow_file_name')
  return _entry_path(root, FLOW_DIR, image, 'flow_file_name')


def list_splits(root) -> list[str]:
  """Names of the splits of a root (the stems of annotations/*.json), sorted."""
  folder = pathlib.Path(root, ANNOTATION_DIR)
  return sorted(p.stem for p in folder.glob('*.json')) if folder.is_dir() else []


def read_split_json(root, split: str) -> dict:
  """The raw JSON object of a split; DataError naming the file if missing or unparsable."""
  path = split_path(root, split)
  data = files.read_json(path)
  if not isinstance(data, dict):
    raise DataError(f'{path}: top level must be a JSON object')
  return data


def write_split_json(root, split: str, data: dict) -> str:
  """Writes a split's JSON object deterministically (sorted keys, compact) and atomically."""
  path = split_path(root, split)
  text = json.dumps(data, sort_keys=True, separators=(',', ':'), default=files.to_json)
  files.write_bytes(path, text.encode('utf-8'))
  return path


def _check_keys(path: str, kind: str, items, keys: tuple[str, ...]) -> None:
  if not isinstance(items, list):
    raise DataError(f'{path}: "{kind}" must be a list')
  for item in items:
    missing = [k for k in keys if not isinstance(item, dict) or k not in item]
    if missing:
      ident = item.get('id') if isinstance(item, dict) else item
      raise DataError(f'{path}: {kind} entry {ident!r} lacks required keys {missing}')


def write_split(root, split: str, images: list[dict], annotations: list[dict],
                categories: list[dict]) -> str:
  """Writes `root/annotations/<split>.json` (COCO instances + motion fields); returns its path."""
  path = split_path(root, split)
  _check_keys(path, 'images', images, IMAGE_KEYS)
  _check_keys(path, 'annotations', annotations, ANNOTATION_KEYS)
  _check_keys(path, 'categories', categories, CATEGORY_KEYS)
  return write_split_json(root, split, {
      'images': list(images), 'annotations': list(annotations), 'categories': list(categories)})


def write_frame_splits(root, frames: dict, categories: list[dict]) -> dict:
  """Writes each split of `frames` ({split: [(image, its annotations without ids), ...]}) with
  `write_split`, numbering the annotations from 1 in order; returns {split: (images, anns)}."""
  written = {}
  for split, items in frames.items():
    images, anns = [], []
    for image, frame_anns in items:
      images.append(image)
      anns += [{'id': len(anns) + j + 1, 'image_id': image['id'], **ann}
               for j, ann in enumerate(frame_anns)]
    write_split(root, split, images, anns, categories)
    written[split] = images, anns
  return written


@contextlib.contextmanager
def new_root(root, marker: str) -> Iterator[pathlib.Path]:
  """A folder beside `root` to write a whole new root into, renamed onto `root` when the block
  ends (replacing an older root there) or removed if it raises: an interrupted writer never
  leaves a half-written root. A non-empty `root` without the file `marker` (the writer's own
  summary, e.g. synthetic.json) is other data: UserError, nothing touched."""
  root = pathlib.Path(root)
  if root.exists() and not (root / marker).is_file() and any(root.iterdir()):
    raise UserError(f'{root}: exists and is not a root of this kind (no {marker}); refusing to '
                    'replace it')
  root.parent.mkdir(parents=True, exist_ok=True)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix=f'.{root.name}.tmp-', dir=root.parent))
  try:
    yield tmp
    if root.exists():
      old = pathlib.Path(tempfile.mkdtemp(prefix=f'.{root.name}.old-', dir=root.parent))
      os.replace(root, old / 'root')
      os.replace(tmp, root)
      shutil.rmtree(old)
    else:
      os.replace(tmp, root)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise


def read_split(root, split: str) -> Split:
  """Reads one split; DataError with the JSON path on missing keys, duplicate or dangling ids
  (an annotation's image or category that the split does not list)."""
  path = split_path(root, split)
  data = read_split_json(root, split)
  images = data.get('images')
  annotations = data.get('annotations')
  categories = data.get('categories')
  _check_keys(path, 'images', images, IMAGE_KEYS)
  _check_keys(path, 'annotations', annotations, ANNOTATION_KEYS)
  _check_keys(path, 'categories', categories, CATEGORY_KEYS)
  anns_by_image, by_id = {}, {}
  for image in images:
    if image['id'] in anns_by_image:
      raise DataError(f'{path}: duplicate image id {image["id"]}')
    problem = image_problem(image)
    if problem:
      raise DataError(f'{path}: image {image["id"]!r} {problem}')
    anns_by_image[image['id']], by_id[image['id']] = [], image
  category_ids = {c['id'] for c in categories}
  for ann in annotations:
    if ann['image_id'] not in anns_by_image:
      raise DataError(f'{path}: annotation {ann["id"]} points to unknown image {ann["image_id"]}')
    if ann['category_id'] not in category_ids:
      raise DataError(f'{path}: annotation {ann["id"]} has unknown category_id '
                      f'{ann["category_id"]}')
    image = by_id[ann['image_id']]
    problems = annotation_problems(ann, image['width'], image['height'])
    if problems:
      raise DataError(f'{path}: {problems[0]}')
    anns_by_image[ann['image_id']].append(ann)
  return Split(root=str(root), split=split, images=images, anns_by_image=anns_by_image,
               categories=categories)


# Frames.


def read_frame(root, image: dict, need_flow: bool = False, need_pair: bool = True,
               frame_cache: str = '') -> dict:
  """Reads an image entry's frame, its pair unless `need_pair` is False (RGB uint8 [H, W, 3])
  and, if asked, its flow; what is not asked for is not read (a PNG decode at KITTI size takes
  several milliseconds). Frames go through `files.DecodedCache` in `frame_cache`, if given.

  Flow is float32 [H, W, 2]; a DataError names the file of any size mismatch.
  """
  frame_file = image_path(root, image)
  frame = files.read_image(frame_file, frame_cache)
  expected = (image['height'], image['width'])
  if frame.shape[:2] != expected:
    raise DataError(f'{frame_file}: size {frame.shape[1]}x{frame.shape[0]} differs from the JSON '
                    f'width x height {expected[1]}x{expected[0]} of image {image["id"]}')
  out = {'image': frame}
  if need_pair:
    pair_file = pair_path(root, image)
    pair = files.read_image(pair_file, frame_cache)
    if pair.shape != frame.shape:
      raise DataError(f'{frame_file} ({frame.shape[1]}x{frame.shape[0]}) and its pair {pair_file} '
                      f'({pair.shape[1]}x{pair.shape[0]}) differ in size')
    out['pair'] = pair
  if need_flow:
    flow_file = flow_path(root, image)
    flow = flow_lib.read_flow(flow_file)
    if flow.shape[:2] != frame.shape[:2]:
      raise DataError(f'{frame_file} ({frame.shape[1]}x{frame.shape[0]}) and its flow {flow_file} '
                      f'({flow.shape[1]}x{flow.shape[0]}) differ in size')
    out['flow'] = flow
  return out


# Conversion reports (written by the dataset converters).


def format_conversion_report(report: dict, max_lines: int = 10) -> str:
  """A readable summary of a converter's `conversion_report.json` (KITTI or DAVIS): per split the
  frames and objects, the optional summaries present, and the first `max_lines` of each list."""
  lines = []
  for split, c in report['counts'].items():
    lines.append(f'{split}: {c["frames"]} frames, {c["negative_frames"]} without moving objects')
    lines += [f'  {name:<12} moving {n.get("moving", 0):>7}  static {n.get("static", 0):>7}'
              for name, n in c['objects'].items()]
  for key in ('mask_sources', 'pairs', 'class_map_check'):
    if report.get(key):
      lines.append(f'{key.replace("_", " ")}: {report[key]}')
  for key in ('skipped_frames', 'warnings', 'notes'):
    items = report.get(key) or []
    if items:
      lines.append(f'{len(items)} {key.replace("_", " ")} (all in conversion_report.json):')
      lines += [f'  {item}' for item in items[:max_lines]]
  return '\n'.join(lines)


MAX_SKIPPED_SHARE = 0.05       # converters: default share of skipped frames that fails a run


def check_conversion(report: dict, report_path, max_skipped_share: float = MAX_SKIPPED_SHARE
                     ) -> None:
  """DataError unless a converter's run wrote frames and skipped at most `max_skipped_share` of
  the frames it tried (skips of whole sequences, e.g. a listed sequence without frames, are
  reported but not counted). Called after the root and its report are written, so nothing is
  lost: the message points at the report, which lists every skipped frame and its reason."""
  written = sum(c['frames'] for c in report['counts'].values())
  skipped = [s for s in report['skipped_frames'] if s.get('frame') is not None]
  tried = written + len(skipped)
  first = f'; first: {skipped[0]["reason"]}' if skipped else ''
  if not written:
    raise DataError(f'{report_path}: the conversion wrote no frame ({len(skipped)} skipped'
                    f'{first})')
  if len(skipped) > max_skipped_share * tried:
    raise DataError(f'{report_path}: {len(skipped)} of {tried} frames skipped '
                    f'({len(skipped) / tried:.0%} > {max_skipped_share:.0%}; allow more with '
                    f'--max-skipped){first}')

