"""Checks a canonical root (docs/datasets.md) and summarises it: every problem, with its file.

  python -m imseg_jax.data.validate ROOT [--splits train val] [--no-check-images]

Prints per split the frames, objects per class (moving/static; crowd/void ignore regions are
counted apart), negative frames (no moving object) and frames with flow, then every error and
warning, each naming its file (or the split JSON and the image or annotation id). A root with
errors is bad input: the command exits with code 2 (as every command does for bad input), 0 when
there are none. A root without any frame is an error, a single empty split a warning. The rules
of image and annotation entries are `format`'s, the ones every loader applies.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import dataclasses
import os
import sys

from imseg_jax import errors as errors_lib
from imseg_jax.config import is_int
from imseg_jax.data import files
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as fmt
from imseg_jax.errors import DataError


@dataclasses.dataclass
class Report:
  """Validation result: `summary[split]` holds the counts printed by the CLI."""
  errors: list[str] = dataclasses.field(default_factory=list)
  warnings: list[str] = dataclasses.field(default_factory=list)
  summary: dict = dataclasses.field(default_factory=dict)


def _size(array) -> str:
  return f'{array.shape[1]}x{array.shape[0]}'


def _check_files(root: str, image: dict, check_images: bool) -> list[str]:
  """Problems with one frame's image, pair and flow files (each decoded once if checked)."""
  where = f'(image {image["id"]})'
  paths = {'image': fmt.image_path(root, image), 'pair': fmt.pair_path(root, image)}
  if image.get('flow_file_name'):
    paths['flow'] = fmt.flow_path(root, image)
  present = {kind: path for kind, path in paths.items() if os.path.isfile(path)}
  errors = [f'{path}: missing {kind} file {where}' for kind, path in paths.items()
            if kind not in present]
  if not check_images:
    return errors
  arrays = {}
  for kind, path in present.items():
    try:
      arrays[kind] = flow_lib.read_flow(path) if kind == 'flow' else files.read_image(path)
    except DataError as e:
      errors.append(f'{e} {where}')
  frame = arrays.get('image')
  if frame is not None and frame.shape[:2] != (image['height'], image['width']):
    errors.append(f'{paths["image"]}: size {_size(frame)} differs from the JSON width x height '
                  f'{image["width"]}x{image["height"]} {where}')
  for kind in ('pair', 'flow'):
    other = arrays.get(kind)
    if frame is not None and other is not None and other.shape[:2] != frame.shape[:2]:
      errors.append(f'{paths["image"]} ({_size(frame)}) and its {kind} {paths[kind]} '
                    f'({_size(other)}) differ in size {where}')
  return errors


def _entries(data: dict, key: str, json_file: str, errors: list[str]) -> list:
  entries = data.get(key)
  if not isinstance(entries, list):
    errors.append(f'{json_file}: "{key}" must be a list of objects')
    return []
  good = [e for e in entries if isinstance(e, dict)]
  if len(good) != len(entries):
    errors.append(f'{json_file}: "{key}" has {len(entries) - len(good)} entries that are not '
                  'objects')
  return good


def _check_categories(categories: list[dict], json_file: str, report: Report) -> dict[int, str]:
  names, seen_names = {}, set()
  for cat in categories:
    if not is_int(cat.get('id')) or not isinstance(cat.get('name'), str):
      report.errors.append(f'{json_file}: category {cat!r} needs an integer id and a string name')
      continue
    if cat['id'] in names:
      report.errors.append(f'{json_file}: duplicate category id {cat["id"]}')
    if cat['name'] in seen_names:
      report.warnings.append(f'{json_file}: category name {cat["name"]!r} used twice')
    names[cat['id']] = cat['name']
    seen_names.add(cat['name'])
  return names


def _check_images(images: list[dict], json_file: str, report: Report) -> dict[int, dict | None]:
  """Checks image entries; returns them by id, None for a malformed entry with a valid id."""
  by_id = {}
  for image in images:
    ident = image.get('id')
    if not is_int(ident):
      report.errors.append(f'{json_file}: image id {ident!r} is not an integer')
      continue
    if ident in by_id:
      report.errors.append(f'{json_file}: duplicate image id {ident}')
      continue
    problem = fmt.image_problem(image)
    if problem:
      report.errors.append(f'{json_file}: image {ident} {problem}')
    by_id[ident] = None if problem else image
  return by_id


def _check_annotation(ann: dict, images: dict, categories: dict) -> list[str]:
  """Problems of one annotation entry (without the JSON file name): its references, then
  `format`'s rules of its fields and of its decoded mask."""
  where = f'annotation {ann.get("id")!r}'
  problems = []
  if is_int(ann.get('category_id')) and ann['category_id'] not in categories:
    problems.append(f'{where} has unknown category {ann["category_id"]}')
  image_id = ann.get('image_id')
  if is_int(image_id) and image_id not in images:
    problems.append(f'{where} points to unknown image {image_id}')
  image = images.get(image_id) if is_int(image_id) else None
  if image is None:              # unknown, or an image entry reported as malformed already
    return problems
  w, h = image['width'], image['height']
  field_problems = fmt.annotation_problems(ann, w, h)
  if field_problems:
    return problems + field_problems
  return problems + fmt.mask_problems(ann, fmt.decode_segmentation(ann['segmentation'], h, w))


def _validate_split(root: str, split: str, check_images: bool, pool, checked: set,
                    report: Report) -> None:
  """Checks one split JSON and its frames (skipping frames in `checked`, then adding them)."""
  json_file = fmt.split_path(root, split)
  try:
    data = fmt.read_split_json(root, split)
  except DataError as e:
    report.errors.append(str(e))
    return
  errors = report.errors
  categories = _check_categories(_entries(data, 'categories', json_file, errors), json_file, report)
  entries = _check_images(_entries(data, 'images', json_file, errors), json_file, report)
  images = {ident: image for ident, image in entries.items() if image is not None}
  annotations = _entries(data, 'annotations', json_file, errors)

  seen, good = set(), []
  for ann in annotations:
    ident = ann.get('id')
    if is_int(ident):
      if ident in seen:
        errors.append(f'{json_file}: duplicate annotation id {ident}')
      seen.add(ident)
    problems = _check_annotation(ann, entries, categories)
    errors.extend(f'{json_file}: {p}' for p in problems)
    if not problems:
      good.append(ann)
  frames = {}                                   # one check per frame, even if in several splits
  for image in images.values():
    key = (image['file_name'], image['pair_file_name'], image.get('flow_file_name'),
           image['width'], image['height'])
    if key not in checked:
      checked.add(key)
      frames[key] = image
  for file_errors in pool.map(lambda im: _check_files(root, im, check_images), frames.values()):
    errors.extend(file_errors)

  classes = {name: collections.Counter() for name in categories.values()}
  moving_frames, ignore_regions = set(), 0
  for ann in good:
    if ann.get('iscrowd', 0):                   # a crowd/void ignore region is not an object
      ignore_regions += 1
      continue
    state = 'moving' if fmt.is_moving(ann) else 'static'
    classes[categories[ann['category_id']]].update(['objects', state])
    if state == 'moving':
      moving_frames.add(ann['image_id'])
  with_flow = sum(1 for image in images.values() if image.get('flow_file_name'))
  report.summary[split] = {
      'frames': len(images),
      'annotations': len(annotations),
      'ignore_regions': ignore_regions,
      'negative_frames': len(images.keys() - moving_frames),
      'frames_with_flow': with_flow,
      'classes': {name: {k: c[k] for k in ('objects', 'moving', 'static')}
                  for name, c in classes.items()},
  }
  if not images:
    report.warnings.append(f'{json_file}: the split has no frames')
  if 0 < with_flow < len(images):
    report.warnings.append(f'{json_file}: only {with_flow} of {len(images)} frames have flow')


def validate_root(root, splits=None, check_images: bool = True) -> Report:
  """Validates the splits (default: all) of a canonical root; `check_images` decodes every file."""
  root = str(root)
  report = Report()
  splits = list(splits) if splits else fmt.list_splits(root)
  if not splits:
    report.errors.append(f'{os.path.join(root, fmt.ANNOTATION_DIR)}: no split JSON files found')
  checked = set()
  # Decoding releases the GIL, so threads read several frames at once.
  with concurrent.futures.ThreadPoolExecutor(min(8, os.cpu_count() or 1)) as pool:
    for split in splits:
      _validate_split(root, split, check_images, pool, checked, report)
  if splits and report.summary and not any(s['frames'] for s in report.summary.values()):
    report.errors.append(f'{root}: no frames in any split ({", ".join(report.summary)}): an empty '
                         'data set (did the conversion skip every frame? see its '
                         'conversion_report.json)')
  return report


def format_summary(summary: dict) -> str:
  """The per-split counts as a readable table."""
  lines = []
  for split, s in summary.items():
    objects = s['annotations'] - s['ignore_regions']
    lines.append(f'split {split}: {s["frames"]} frames, {objects} objects, '
                 f'{s["ignore_regions"]} ignore regions (crowd/void), '
                 f'{s["negative_frames"]} negative frames (no moving object), '
                 f'{s["frames_with_flow"]} with flow')
    lines.append(f'  {"class":<16}{"objects":>9}{"moving":>9}{"static":>9}')
    for name, c in s['classes'].items():
      lines.append(f'  {name:<16}{c["objects"]:>9}{c["moving"]:>9}{c["static"]:>9}')
  return '\n'.join(lines)


@errors_lib.command
def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog='python -m imseg_jax.data.validate',
                                   description='Validate a canonical dataset root.')
  parser.add_argument('root')
  parser.add_argument('--splits', nargs='+', help='default: every split of the root')
  parser.add_argument('--check-images', action=argparse.BooleanOptionalAction, default=True,
                      help='decode every image, pair and flow file (default) or only check '
                      'they exist')
  args = parser.parse_args(argv)
  report = validate_root(args.root, args.splits, args.check_images)
  if report.summary:
    print(format_summary(report.summary))
  for warning in report.warnings:
    print(f'warning: {warning}')
  for error in report.errors:
    print(f'error: {error}')
  print(f'{len(report.errors)} errors, {len(report.warnings)} warnings')
  return errors_lib.EXIT_BAD_INPUT if report.errors else 0


if __name__ == '__main__':
  sys.exit(main())
