"""Grain input pipeline: canonical roots or TFDS files to fixed-shape NumPy batches.

  loader = make_loader(root, 'train', cfg.data, cfg.model.motion_mode, batch_size=4,
                       train=True, seed=cfg.seed)
  it = iter(loader)
  batch = next(it)              # keys and shapes: docs/architecture.md, "Data layer"
  state = it.get_state()        # JSON-serialisable; `it.set_state(state)` resumes exactly

Training shuffles each process's shard anew every epoch from the seed and augments every sample
with a generator seeded by (seed, epoch, frame index), so order and augmentation depend only on the
seed and the position in the stream. Evaluation keeps the split's order, does not augment, and pads
the end with blank samples (`image_id` -1, no valid instances) so every batch is full. With worker
processes (`data.num_workers`) each worker prepares whole batches; the batches and the iterator's
state are the same whatever the number of workers.
"""

from __future__ import annotations

import functools
import os
import warnings

import grain
import jax
import numpy as np

from imseg_jax import masks as mask_lib
from imseg_jax.config import is_int
from imseg_jax.data import augment as augment_lib
from imseg_jax.data import files
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as fmt
from imseg_jax.data import inputs
from imseg_jax.data import paste
from imseg_jax.data import tfds_builder
from imseg_jax.errors import DataError


_READ_THREADS = 2        # threads preparing batches in each process
_PREFETCH_BATCHES = 2    # prepared batches buffered ahead


def _check_flow_source(flow_source: str) -> None:
  if flow_source != 'file' and flow_source not in flow_lib.FLOW_METHODS:
    raise ValueError(f'data.flow_source must be "file" or one of {flow_lib.FLOW_METHODS}, got '
                     f'{flow_source!r}')


def _labels(names, label_of: dict, where: str) -> np.ndarray:
  """Semantic labels [N] (1..C) of category names; 0 for a category not in data.categories.

  Such objects (e.g. KITTI's tram, or DAVIS's class-agnostic 'object') still count for the motion
  head, which reads only the moving flag; the semantic head treats them as ignore regions.
  """
  unknown = sorted({name for name in names if name not in label_of})
  if unknown and (where, tuple(unknown)) not in _WARNED:
    _WARNED.add((where, tuple(unknown)))
    warnings.warn(f'{where}: categories {unknown} are not in data.categories {list(label_of)}; '
                  'the semantic head ignores their objects', stacklevel=2)
  return np.array([label_of.get(name, 0) for name in names], np.int32)


_WARNED = set()


def _instance_fields(bboxes, classes, moving, crowd) -> dict:
  """Per-instance arrays of a raw sample; COCO [x, y, w, h] boxes become pixel corners [N, 4]."""
  xywh = np.asarray(bboxes, np.float64).reshape(-1, 4)
  return {
      'boxes': np.concatenate([xywh[:, :2], xywh[:, :2] + xywh[:, 2:]], 1).astype(np.float32),
      'classes': np.asarray(classes, np.int32).reshape(-1),
      'moving': np.asarray(moving, np.int32).reshape(-1),
      'crowd': np.asarray(crowd, bool).reshape(-1),
  }


class FrameSource:
  """Random access to the raw samples of one split of a canonical root.

  A raw sample holds `image` and, when `need_pair`, `pair` (RGB uint8 [H, W, 3]), `flow`
  (float32 [H, W, 2], when `need_flow`: read from the frame's flow file for `flow_source` 'file',
  else computed with that method from the frame and its pair), pixel corner `boxes` [N, 4], `masks`
  uint8 [N, H, W], `classes` (1..C, the position of the category name in `categories`), `moving`,
  `crowd` and `image_id`. Files of arrays not asked for are not read: training RGB+OF or RGB
  decodes no pair. With a `frame_cache` folder, frames are decoded once (`files.DecodedCache`).
  """

  def __init__(self, root, split: str, categories, need_flow: bool, flow_source: str = 'file',
               need_pair: bool = True, frame_cache: str = ''):
    _check_flow_source(flow_source)
    self.root, self.split = str(root), split
    self._data = fmt.read_split(self.root, split)
    self._need_flow, self._flow_source, self._need_pair = need_flow, flow_source, need_pair
    self._frame_cache = frame_cache
    self._label_of = {name: i + 1 for i, name in enumerate(categories)}
    self._json_path = json_path = fmt.split_path(self.root, split)
    id_to_name = {c['id']: c['name'] for c in self._data.categories}
    self._classes = {}                          # image id -> labels [N]
    for image in self._data.images:
      anns = self._data.anns_by_image[image['id']]
      self._classes[image['id']] = _labels([id_to_name[ann['category_id']] for ann in anns],
                                           self._label_of, json_path)
      if need_flow and flow_source == 'file':
        self._check_flow_file(image, json_path)

  def _check_flow_file(self, image: dict, json_path: str) -> None:
    name = image.get('flow_file_name')
    path = os.path.join(self.root, fmt.FLOW_DIR, name) if name else None
    if path is None or not os.path.isfile(path):
      missing = path if path else 'no flow_file_name in the JSON'
      raise DataError(
          f'{json_path}: image {image["id"]} ({image["file_name"]}) has no flow file ({missing}); '
          f'compute flow with `python -m imseg_jax.data.precompute_flow {self.root}` or set '
          f'data.flow_source to a method such as dis-medium')

  def __len__(self) -> int:
    return len(self._data.images)

  def __getitem__(self, index: int) -> dict:
    image = self._data.images[index]
    h, w = image['height'], image['width']
    computed = self._need_flow and self._flow_source != 'file'
    sample = fmt.read_frame(self.root, image, self._need_flow and not computed,
                            self._need_pair or computed, self._frame_cache)
    if computed:
      sample['flow'] = flow_lib.compute_flow(sample['image'], sample['pair'], self._flow_source)
      if not self._need_pair:
        del sample['pair']
    anns = self._data.anns_by_image[image['id']]
    sample.update(_instance_fields(
        [ann['bbox'] for ann in anns], self._classes[image['id']],
        [int(fmt.is_moving(ann)) for ann in anns], [bool(ann.get('iscrowd', 0)) for ann in anns]))
    try:
      sample['masks'] = fmt.annotation_masks(anns, h, w)
    except DataError as e:
      raise DataError(f'{self._json_path}: image {image["id"]}: {e}') from e
    sample['image_id'] = int(image['id'])
    return sample


class TfdsFrameSource:
  """The raw samples of `FrameSource`, read from a `tfds_builder` dataset.

  `dataset` is a prepared builder or its directory (`data_dir/<name>/<version>`).
  """

  def __init__(self, dataset, split: str, categories, need_flow: bool, flow_source: str = 'file',
               need_pair: bool = True, frame_cache: str = ''):
    _check_flow_source(flow_source)
    builder, self._records = tfds_builder.open_split(dataset, split)
    self._where = f'{builder.data_dir} split {split}'
    if need_flow and flow_source == 'file' and 'flow' not in builder.info.features:
      raise DataError(
          f'{builder.data_dir}: built without flow (some frames had no flow file); compute flow '
          f'with `python -m imseg_jax.data.precompute_flow ROOT`, rebuild, or set '
          f'data.flow_source to a method such as dis-medium')
    self._need_flow, self._flow_source, self._need_pair = need_flow, flow_source, need_pair
    self._frame_cache = frame_cache
    self._label_of = {name: i + 1 for i, name in enumerate(categories)}

  def __len__(self) -> int:
    return len(self._records)

  def __getitem__(self, index: int) -> dict:
    record = self._records[index]
    where = f'{self._where} image {int(record["image_id"])}'
    image = files.decode_image(record['image'], where, self._frame_cache)
    computed = self._need_flow and self._flow_source != 'file'
    pair = (files.decode_image(record['pair'], where, self._frame_cache)
            if self._need_pair or computed else None)
    sample = {'image': image}
    if self._need_pair:
      sample['pair'] = pair
    if self._need_flow:
      sample['flow'] = (flow_lib.compute_flow(image, pair, self._flow_source) if computed else
                        flow_lib.check_flow_values(record['flow'], where))
    objects = record['objects']
    classes = _labels([name.decode() for name in objects['category']], self._label_of, where)
    sample.update(_instance_fields(objects['bbox'], classes, objects['moving'], objects['crowd']))
    h, w = image.shape[:2]
    masks = [fmt.decode_segmentation({'size': [h, w], 'counts': rle}, h, w)
             for rle in objects['rle']]
    sample['masks'] = np.stack(masks) if masks else np.zeros((0, h, w), np.uint8)
    sample['image_id'] = int(record['image_id'])
    return sample


def open_source(root_or_tfds, split: str, categories, need_flow: bool, flow_source: str,
                need_pair: bool = True, frame_cache: str = ''):
  """A `TfdsFrameSource` for a TFDS builder or dataset directory, else a `FrameSource`."""
  cls = TfdsFrameSource if tfds_builder.is_tfds(root_or_tfds) else FrameSource
  return cls(root_or_tfds, split, categories, need_flow, flow_source, need_pair, frame_cache)


def open_mode_source(root_or_tfds, split: str, data_cfg, motion_mode: str):
  """`open_source` of what `motion_mode` feeds the network: flow for 'rgb_of', the pair for
  'rgb_rgb', the frame alone for 'rgb'; frames decoded once into `data.frame_cache` if set."""
  return open_source(root_or_tfds, split, data_cfg.categories, motion_mode == 'rgb_of',
                     data_cfg.flow_source, need_pair=motion_mode == 'rgb_rgb',
                     frame_cache=os.path.expanduser(data_cfg.frame_cache))


def _blank_sample(out_hw: tuple[int, int]) -> dict:
  """A padding sample: black frames, zero flow, no instances, image_id -1."""
  h, w = out_hw
  return {
      'image': np.zeros((h, w, 3), np.uint8), 'pair': np.zeros((h, w, 3), np.uint8),
      'flow': np.zeros((h, w, 2), np.float32), 'boxes': np.zeros((0, 4), np.float32),
      'masks': np.zeros((0, h, w), np.uint8), 'classes': np.zeros(0, np.int32),
      'moving': np.zeros(0, np.int32), 'crowd': np.zeros(0, bool), 'image_id': -1,
  }


def _fixed_sample(s: dict, data_cfg, motion_mode: str, mask_sizes: dict | None = None) -> dict:
  """One element of a batch: normalised inputs and instances padded to `max_instances`; the masks
  at input resolution (`masks`), or under each key of `mask_sizes` at its (height, width)."""
  h, w = s['image'].shape[:2]
  m = data_cfg.max_instances
  n = min(len(s['boxes']), m)
  out = inputs.model_inputs(s, data_cfg, motion_mode)
  scale = np.array([w, h, w, h], np.float32)
  out['boxes'] = np.zeros((m, 4), np.float32)
  out['boxes'][:n] = np.clip(s['boxes'][:n] / scale, 0, 1)
  for key, dtype in (('classes', np.int32), ('moving', np.int32), ('crowd', bool)):
    out[key] = np.zeros(m, dtype)
    out[key][:n] = s[key][:n]
  for key, size in (mask_sizes or {'masks': (h, w)}).items():
    out[key] = np.zeros((m, *size), np.uint8)
    out[key][:n] = (s['masks'][:n] if tuple(size) == (h, w) else
                    mask_lib.image_masks(s['masks'][:n], size))
  out['valid'] = np.arange(m) < n
  out['image_id'] = np.int32(s['image_id'])
  return out


def _prepare(position: int, index: int, *, source, data_cfg, motion_mode: str, train: bool,
             seed: int, epoch_length: int, mask_sizes: dict | None) -> dict:
  """Reads frame `index` (training wraps past the end, evaluation gives a blank sample there),
  augments or resizes it and fixes its shapes; `position` is the place in this shard's stream."""
  out_hw = (data_cfg.height, data_cfg.width)
  if train:
    raw = source[index % len(source)]
  else:
    raw = source[index] if index < len(source) else _blank_sample(out_hw)
  if motion_mode != 'rgb_rgb':
    raw.pop('pair', None)
  if motion_mode != 'rgb_of':
    raw.pop('flow', None)
  if train:
    rng = np.random.default_rng((seed, position // epoch_length, index))
    sample = augment_lib.augment(raw, rng, data_cfg.augment, out_hw)
    if motion_mode == 'rgb_of':
      sample = paste.paste_movers(sample, rng, data_cfg.augment, data_cfg.max_instances)
      sample = augment_lib.degrade_flow(sample, rng, data_cfg.augment)
  else:
    sample = augment_lib.resize_sample(raw, out_hw)
  return _fixed_sample(sample, data_cfg, motion_mode, mask_sizes)


class Loader:
  """The batches of one split for this process: `iter(loader)` gives a `BatchIterator`."""

  def __init__(self, batches: grain.MapDataset, num_workers: int):
    self._batches, self._num_workers = batches, num_workers

  def __iter__(self) -> 'BatchIterator':
    return BatchIterator(self._batches, self._num_workers)


class BatchIterator:
  """An iterator over a loader's batches whose state is how many it has given.

  `get_state()` is `{'next_index': n}` whatever the number of worker processes (grain's own
  state of a worker pool has one entry per worker), so a training run resumes exactly with
  another `data.num_workers` (another machine, or auto on another backend); it is also the state
  grain gives without workers, which older checkpoints hold. `set_state` restarts the stream at
  batch n: the batches are a random-access grain dataset (`_prepare` depends only on the
  position), sliced there. Workers start at the first `next`.
  """

  def __init__(self, batches: grain.MapDataset, num_workers: int):
    self._batches, self._num_workers = batches, num_workers
    self._next, self._iterator = 0, None

  def __iter__(self):
    return self

  def __next__(self) -> dict:
    if self._iterator is None:
      ds = self._batches[self._next:].to_iter_dataset(
          grain.ReadOptions(num_threads=_READ_THREADS, prefetch_buffer_size=_PREFETCH_BATCHES))
      if self._num_workers:
        ds = ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=self._num_workers))
      self._iterator = iter(ds)
    batch = next(self._iterator)
    self._next += 1
    return batch

  def get_state(self) -> dict:
    return {'next_index': self._next}

  def set_state(self, state: dict) -> None:
    self.close()
    self._next = int(state['next_index'])

  def close(self) -> None:
    """Stops the worker processes, if any (the next `next` starts them again)."""
    if self._iterator is not None and hasattr(self._iterator, 'close'):
      self._iterator.close()
    self._iterator = None


def num_workers(data_cfg) -> int:
  """Worker processes of a loader: `data.num_workers`, or for -1 (auto, the default) none on a
  CPU-only run (the train step uses every core) and otherwise half the cores, at most 8, leaving
  the rest to the main process's reading threads and the accelerator's host side."""
  value = data_cfg.num_workers
  if not is_int(value) or value < -1:
    raise ValueError(f'data.num_workers must be -1 (auto) or an integer >= 0, got {value!r}')
  if value == -1:
    return 0 if jax.default_backend() == 'cpu' else min((os.cpu_count() or 1) // 2, 8)
  return value


def make_loader(root_or_tfds, split: str, data_cfg, motion_mode: str, batch_size: int, *,
                train: bool, seed: int, shard_index: int | None = None,
                shard_count: int | None = None, num_epochs: int | None = None,
                mask_sizes: dict | None = None) -> Loader:
  """The batches of one split for this process (iterate it; its iterator has get/set_state).

  Args:
    root_or_tfds: a canonical root, a `tfds_builder` dataset directory, or a prepared builder.
    split: split name.
    data_cfg: `config.data` (sizes, categories, flow, augmentation, max_instances, workers).
    motion_mode: 'rgb' (no `motion`), 'rgb_rgb' (the paired frame) or 'rgb_of' (flow).
    batch_size: samples per batch on this process.
    train: shuffle, augment, repeat and drop the last partial batch; otherwise one pass in
      order with the last batch padded by blank samples.
    seed: shuffle and augmentation seed (0 <= seed < 2**32).
    shard_index, shard_count: this process's shard; default `jax.process_index()` and
      `jax.process_count()`. Every shard gets the same number of frames: training wraps around
      the split (up to shard_count - 1 frames twice per epoch), evaluation pads with blanks.
    num_epochs: training passes over the shard (None: forever); evaluation makes one pass.
    mask_sizes: the instance masks under each key at its (height, width), e.g. the losses' sizes
      {'masks': prototype size, 'segm_masks': P3 size}: downsampled here (`masks.image_masks`,
      the losses' own resize and threshold) instead of shipping input-size masks to the device.
      Default: `masks` at the input size.
  """
  if motion_mode not in inputs.MOTION_MODES:
    raise ValueError(f'motion_mode must be one of {inputs.MOTION_MODES}, got {motion_mode!r}')
  shard_index = jax.process_index() if shard_index is None else shard_index
  shard_count = jax.process_count() if shard_count is None else shard_count
  if not 0 <= shard_index < shard_count:
    raise ValueError(f'shard_index {shard_index} is not in [0, {shard_count})')
  source = open_mode_source(root_or_tfds, split, data_cfg, motion_mode)
  if train:
    if not len(source):
      raise DataError(f'{root_or_tfds} split {split}: no frames to train on')
    per_shard = -(-len(source) // shard_count)
    ds = grain.MapDataset.range(per_shard * shard_count)[shard_index::shard_count]
    ds = ds.shuffle(seed=seed).repeat(num_epochs)
  else:
    block = batch_size * shard_count
    per_shard = -(-len(source) // block) * block // shard_count
    ds = grain.MapDataset.range(per_shard * shard_count)[shard_index::shard_count]
  ds = ds.map_with_index(functools.partial(
      _prepare, source=source, data_cfg=data_cfg, motion_mode=motion_mode, train=train,
      seed=seed, epoch_length=per_shard, mask_sizes=mask_sizes))
  return Loader(ds.batch(batch_size, drop_remainder=train), num_workers(data_cfg))
