"""DAVIS 2017 (semi-supervised, train/val) -> canonical root, as a class-agnostic motion dataset.

  python -m imseg_jax.data.davis SRC DST [--resolution 480p]

SRC is the extracted `DAVIS` folder (or the folder holding it): `JPEGImages/<res>/<seq>/*.jpg`,
`Annotations/<res>/<seq>/*.png` (palette PNGs: pixel = object id, 0 background, 255 void) and
`ImageSets/2017/{train,val}.txt`. Every annotated frame becomes an image paired with its previous
frame (the first frame of a sequence with the next; `frame_index` is the position in the
sequence); every object is `moving` and of the one category `object`; each connected void region
of at least MIN_VOID_AREA pixels becomes a crowd annotation (iscrowd=1, an ignore region).
Frames are copied byte for byte; the report of skipped sequences and frames is
DST/conversion_report.json. Details in docs/datasets.md.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import zlib

import cv2
import numpy as np
import tqdm

from imseg_jax import errors
from imseg_jax.data import files
from imseg_jax.data import format as fmt
from imseg_jax.errors import DataError

CATEGORIES = [{'id': 1, 'name': 'object'}]
SPLITS = ('train', 'val')
VOID = 255
MIN_VOID_AREA = 64            # px: smaller void specks are left as background
_PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


def find_root(src) -> pathlib.Path:
  """The DAVIS folder: `src` itself or `src/DAVIS`, whichever holds ImageSets/2017."""
  for root in (pathlib.Path(src), pathlib.Path(src, 'DAVIS')):
    if (root / 'ImageSets' / '2017').is_dir():
      return root
  raise DataError(f'{src}: no ImageSets/2017 folder here or in {src}/DAVIS (extract '
                  f'DAVIS-2017-trainval-<res>.zip here)')


def _with_index_palette(data: bytes, path) -> bytes:
  """PNG bytes whose PLTE chunk is replaced by the grey ramp index i -> (i, i, i).

  Decoding those bytes gives every pixel's palette index as its colour, so object ids never go
  through the file's colours (which may repeat: DAVIS-like palettes often list unused entries
  all black).
  """
  offset = len(_PNG_SIGNATURE)
  while offset + 8 <= len(data):
    length = int.from_bytes(data[offset:offset + 4], 'big')
    kind = data[offset + 4:offset + 8]
    if kind == b'PLTE':
      if length % 3 or not 0 < length <= 3 * 256:
        raise DataError(f'{path}: PNG palette of {length} bytes (expected 3 per entry, at most '
                        '256 entries)')
      ramp = np.repeat(np.arange(length // 3, dtype=np.uint8), 3).tobytes()
      chunk = b'PLTE' + ramp
      return (data[:offset] + length.to_bytes(4, 'big') + chunk +
              zlib.crc32(chunk).to_bytes(4, 'big') + data[offset + 12 + length:])
    if kind in (b'IDAT', b'IEND'):
      break
    offset += length + 12
  raise DataError(f'{path}: palette PNG without a PLTE chunk')


def read_index_png(path) -> np.ndarray:
  """Object ids of a palette (or 8-bit grey) PNG, uint8 [H, W]: each pixel's palette index.

  OpenCV expands a palette to colours, so the palette is first replaced by one where index i has
  colour (i, i, i) (`_with_index_palette`); the decoded grey level is then the index itself.
  """
  data = files.read_bytes(path)
  if data[:8] != _PNG_SIGNATURE or len(data) < 26:
    raise DataError(f'{path}: not a PNG file')
  bit_depth, color_type = data[24], data[25]
  if color_type == 0 and bit_depth == 8:
    return files.imdecode(data, cv2.IMREAD_UNCHANGED, path)
  if color_type != 3:
    raise DataError(f'{path}: expected a palette PNG of object ids, got PNG colour type '
                    f'{color_type}')
  image = files.imdecode(_with_index_palette(data, path), cv2.IMREAD_UNCHANGED, path)
  return np.ascontiguousarray(image[..., 0]) if image.ndim == 3 else image


def frame_annotations(ids: np.ndarray) -> list[dict]:
  """Annotations (without ids) of an object-id map [H, W]: one per object id, then one crowd
  region per connected void component of at least MIN_VOID_AREA pixels."""
  anns = []
  for object_id in np.unique(ids):
    if object_id in (0, VOID):
      continue
    mask = ids == object_id
    x0, y0, x1, y1 = fmt.mask_box(mask)
    anns.append({'category_id': 1, 'moving': 1, 'iscrowd': 0, 'instance_id': int(object_id),
                 'bbox': [x0, y0, x1 - x0, y1 - y0],
                 'area': float(mask.sum()), 'segmentation': fmt.mask_to_rle(mask)})
  num, labels, stats, _ = cv2.connectedComponentsWithStats((ids == VOID).astype(np.uint8),
                                                           connectivity=8)
  for c in range(1, num):
    x, y, w, h, area = (int(v) for v in stats[c])
    if area >= MIN_VOID_AREA:
      anns.append({'category_id': 1, 'moving': 1, 'iscrowd': 1, 'instance_id': VOID,
                   'bbox': [float(x), float(y), float(w), float(h)], 'area': float(area),
                   'segmentation': fmt.mask_to_rle(labels == c)})
  return anns


def _sequences(root: pathlib.Path) -> dict[str, list[str]]:
  """Sequence names of each split's ImageSets/2017 list; a sequence in two lists is an error."""
  splits, seen = {}, {}
  for split in SPLITS:
    path = root / 'ImageSets' / '2017' / f'{split}.txt'
    names = files.read_bytes(path).decode('utf-8', 'replace').split()
    for name in names:
      if name in seen:
        raise DataError(f'{path}: sequence {name!r} is also in the {seen[name]} list')
      seen[name] = split
    splits[split] = names
  return splits


def convert(src, dst, resolution: str = '480p', progress: bool = True) -> dict:
  """Converts DAVIS 2017 at `src` into the canonical root `dst`; returns the report written to
  `dst/conversion_report.json`."""
  root = find_root(src)
  splits = _sequences(root)
  frame_dir, label_dir = root / 'JPEGImages' / resolution, root / 'Annotations' / resolution
  skipped, plans, unannotated = [], {}, 0
  for split, names in splits.items():
    for seq in names:
      frames = sorted(p.name for p in (frame_dir / seq).glob('*.jpg'))
      labels = {p.stem for p in (label_dir / seq).glob('*.png')}
      if not frames or not labels:
        missing = frame_dir / seq if not frames else label_dir / seq
        skipped.append({'sequence': seq, 'frame': None,
                        'reason': f'{missing}: no {"frames" if not frames else "annotations"}'})
        continue
      stems = {pathlib.Path(f).stem for f in frames}
      unannotated += len(stems - labels)
      skipped += [{'sequence': seq, 'frame': stem, 'reason': f'{label_dir / seq / stem}.png has '
                   f'no JPEG frame'} for stem in sorted(labels - stems)]
      if len(frames) < 2:
        skipped.append({'sequence': seq, 'frame': None,
                        'reason': 'a single-frame sequence has nothing to pair with'})
        continue
      plans[seq] = (split, frames, labels)

  images = {split: [] for split in SPLITS}
  annotations = {split: [] for split in SPLITS}
  image_id, ann_id, written = 0, 0, set()
  total = sum(len(labels) for _, _, labels in plans.values())
  with tqdm.tqdm(total=total, desc='davis frames', disable=not progress) as bar:
    for seq, (split, frames, labels) in plans.items():
      for i, name in enumerate(frames):
        stem = pathlib.Path(name).stem
        if stem not in labels:
          continue
        bar.update()
        pair = frames[i - 1] if i > 0 else frames[i + 1]
        frame_path = frame_dir / seq / name
        label_path = label_dir / seq / f'{stem}.png'
        try:
          ids = read_index_png(label_path)
          h, w = files.read_image(frame_path).shape[:2]
          if ids.shape != (h, w):
            raise DataError(f'{label_path}: size {ids.shape[1]}x{ids.shape[0]} differs from '
                            f'its frame {frame_path} ({w}x{h})')
        except DataError as e:
          skipped.append({'sequence': seq, 'frame': stem, 'reason': str(e)})
          continue
        for out in (os.path.join(dst, fmt.IMAGE_DIR, seq, name),
                    os.path.join(dst, fmt.PAIR_DIR, seq, pair)):
          if out not in written:
            files.write_bytes(out, files.read_bytes(frame_dir / seq / os.path.basename(out)))
            written.add(out)
        image_id += 1
        images[split].append({
            'id': image_id, 'file_name': f'{seq}/{name}', 'width': w, 'height': h,
            'pair_file_name': f'{seq}/{pair}', 'sequence': seq, 'frame_index': i,
            'pair_frame_index': i - 1 if i > 0 else i + 1})
        for ann in frame_annotations(ids):
          ann_id += 1
          annotations[split].append(dict(ann, id=ann_id, image_id=image_id))

  counts = {}
  for split in SPLITS:
    fmt.write_split(dst, split, images[split], annotations[split], CATEGORIES)
    with_objects = {a['image_id'] for a in annotations[split] if not a['iscrowd']}
    counts[split] = {
        'sequences': len({im['sequence'] for im in images[split]}), 'frames': len(images[split]),
        'negative_frames': len(images[split]) - len(with_objects),
        'objects': {'object': {'moving': sum(1 for a in annotations[split] if not a['iscrowd'])}},
        'void_regions': sum(1 for a in annotations[split] if a['iscrowd'])}
  report = {'source': str(root), 'resolution': resolution, 'counts': counts,
            'unannotated_frames': unannotated, 'skipped_frames': skipped}
  files.write_json(os.path.join(dst, 'conversion_report.json'), report)
  return report


@errors.command
def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog='python -m imseg_jax.data.davis',
                                   description=__doc__.split('\n\n')[0])
  parser.add_argument('src', help='the extracted DAVIS folder (or the folder holding it)')
  parser.add_argument('dst', help='canonical root to write')
  parser.add_argument('--resolution', default='480p', help='480p or Full-Resolution')
  parser.add_argument('--max-skipped', type=float, default=fmt.MAX_SKIPPED_SHARE,
                      help='share of skipped frames above which the run fails (exit code 2)')
  args = parser.parse_args(argv)
  report = convert(args.src, args.dst, args.resolution)
  print(fmt.format_conversion_report(report))
  fmt.check_conversion(report, os.path.join(args.dst, 'conversion_report.json'),
                       args.max_skipped)
  return 0


if __name__ == '__main__':
  sys.exit(main())
