"""TFDS builder turning a canonical root into array_record files, usable without TensorFlow.

Every feature is a `Tensor` (the `Image` feature needs TensorFlow): frames and pairs are their
PNG/JPEG file bytes, flow (when every frame has a flow file) a zlib-compressed float32 [H, W, 2],
and per instance the COCO fields with the mask as a compressed RLE string; the metadata keeps each
split's category list. Records keep the JSON order. Read back with `builder.as_data_source(split)`
or `tfds.builder_from_directory(dir)`; the input pipeline's `TfdsFrameSource` decodes a record into
the same raw sample as its canonical `FrameSource`, and `read_tfds_split` gives the split's
entries as `format.read_split` does (for evaluation).

  builder = build_tfds('/data/kitti_canonical', '/data/tfds', name='kitti_instancemotseg')
  source = builder.as_data_source('train')

Dataset-specific builders convert their release into a canonical root and then either call
`build_tfds` with their own name or subclass `CanonicalBuilder` with a `name` attribute.
"""

from __future__ import annotations

import os

import numpy as np
import tensorflow_datasets as tfds

from imseg_jax.data import files
from imseg_jax.data import format as fmt
from imseg_jax.errors import DataError


def is_tfds(root_or_tfds) -> bool:
  """True for a TFDS builder or a built dataset's directory, False for a canonical root."""
  return (isinstance(root_or_tfds, tfds.core.DatasetBuilder)
          or os.path.isfile(os.path.join(root_or_tfds, 'dataset_info.json')))


def _image_bytes(path: str) -> bytes:
  """The file's bytes, once checked to decode as `files.read_image` (and so `TfdsFrameSource`)
  decodes them."""
  raw = files.read_bytes(path)
  files.decode_image(raw, path)
  return raw


def _string():
  return tfds.features.Tensor(shape=(), dtype=np.object_)


class CanonicalBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
  """Array_record TFDS dataset of every (or the chosen) split of one canonical root."""

  name = 'canonical'
  VERSION = tfds.core.Version('1.0.0')
  RELEASE_NOTES = {'1.0.0': 'Canonical imseg-jax root as array_record Tensor features.'}

  def __init__(self, *, root, splits=None, **kwargs):
    self._root = str(root)
    names = list(splits) if splits else fmt.list_splits(self._root)
    if not names:
      raise DataError(f'{self._root}: no annotations/<split>.json files')
    self._splits = {name: fmt.read_split(self._root, name) for name in names}
    self._with_flow = all(image.get('flow_file_name')
                          for split in self._splits.values() for image in split.images)
    kwargs.setdefault('file_format', 'array_record')
    super().__init__(**kwargs)

  def _info(self) -> tfds.core.DatasetInfo:
    features = {
        'image': _string(),                     # PNG/JPEG bytes of the annotated frame
        'pair': _string(),                      # PNG/JPEG bytes of its paired frame
        'image_id': tfds.features.Tensor(shape=(), dtype=np.int64),
        'file_name': _string(),
        'height': tfds.features.Tensor(shape=(), dtype=np.int64),
        'width': tfds.features.Tensor(shape=(), dtype=np.int64),
        'objects': tfds.features.Sequence({
            'id': tfds.features.Tensor(shape=(), dtype=np.int64),
            'bbox': tfds.features.Tensor(shape=(4,), dtype=np.float64),   # COCO [x, y, w, h] px
            'category': _string(),              # category name
            'moving': tfds.features.Tensor(shape=(), dtype=np.int64),
            'crowd': tfds.features.Tensor(shape=(), dtype=np.bool_),
            'rle': _string(),                   # COCO compressed RLE counts at [height, width]
        }),
    }
    if self._with_flow:
      features['flow'] = tfds.features.Tensor(shape=(None, None, 2), dtype=np.float32,
                                              encoding=tfds.features.Encoding.ZLIB)
    return tfds.core.DatasetInfo(
        builder=self, description=f'Canonical imseg-jax dataset built from {self._root}.',
        features=tfds.features.FeaturesDict(features), disable_shuffling=True,
        metadata=tfds.core.MetadataDict(categories={
            name: split.categories for name, split in self._splits.items()}))

  def _split_generators(self, dl_manager):
    del dl_manager                              # everything is local
    return {name: self._generate_examples(split) for name, split in self._splits.items()}

  def _generate_examples(self, split: fmt.Split):
    from imseg_jax.data import flow as flow_lib
    categories = {c['id']: c['name'] for c in split.categories}
    for key, image in enumerate(split.images):
      h, w = image['height'], image['width']
      anns = split.anns_by_image[image['id']]
      masks = fmt.annotation_masks(anns, h, w)
      example = {
          'image': _image_bytes(fmt.image_path(split.root, image)),
          'pair': _image_bytes(fmt.pair_path(split.root, image)),
          'image_id': image['id'],
          'file_name': image['file_name'],
          'height': h,
          'width': w,
          'objects': {
              'id': [ann['id'] for ann in anns],
              'bbox': np.array([ann['bbox'] for ann in anns], np.float64).reshape(-1, 4),
              'category': [categories[ann['category_id']] for ann in anns],
              'moving': [int(fmt.is_moving(ann)) for ann in anns],
              'crowd': [bool(ann.get('iscrowd', 0)) for ann in anns],
              'rle': [fmt.mask_to_rle(mask)['counts'] for mask in masks],
          },
      }
      if self._with_flow:
        example['flow'] = flow_lib.read_flow(fmt.flow_path(split.root, image))
      yield key, example


def open_split(dataset, split: str):
  """(builder, random-access records of `split`) of a prepared builder or its directory
  (`data_dir/<name>/<version>`); DataError naming the directory for a split it lacks."""
  builder = (tfds.builder_from_directory(os.fspath(dataset))
             if isinstance(dataset, (str, os.PathLike)) else dataset)
  if split not in builder.info.splits:
    raise DataError(f'{builder.data_dir}: no split {split!r}; it has '
                    f'{sorted(builder.info.splits)}')
  return builder, builder.as_data_source(split)


def read_tfds_split(dataset, split: str) -> fmt.Split:
  """A built split as a `fmt.Split`, so code written for canonical roots (the evaluator) reads
  built datasets too: image entries hold `id`, `file_name`, `width` and `height`, annotations the
  COCO fields with RLE segmentations, categories those of the root's JSON (kept in the dataset's
  metadata).
  """
  builder, records = open_split(dataset, split)
  categories = (builder.info.metadata or {}).get('categories', {}).get(split)
  if categories is None:
    raise DataError(f'{builder.data_dir}: built without the category list (metadata.json); '
                    'delete the folder and build it again')
  category_id = {c['name']: c['id'] for c in categories}
  images, anns_by_image = [], {}
  for record in records:
    image_id, h, w = int(record['image_id']), int(record['height']), int(record['width'])
    images.append({'id': image_id, 'file_name': record['file_name'].decode(), 'width': w,
                   'height': h})
    objects = record['objects']
    anns_by_image[image_id] = [
        {'id': int(ident), 'image_id': image_id, 'category_id': category_id[name.decode()],
         'bbox': [float(v) for v in bbox], 'iscrowd': int(crowd), 'moving': int(moving),
         'segmentation': {'size': [h, w], 'counts': rle.decode()}}
        for ident, bbox, name, crowd, moving, rle in zip(
            objects['id'], objects['bbox'], objects['category'], objects['crowd'],
            objects['moving'], objects['rle'])]
  return fmt.Split(root=str(builder.data_dir), split=split, images=images,
                   anns_by_image=anns_by_image, categories=list(categories))


def build_tfds(root, data_dir, name: str = CanonicalBuilder.name, splits=None
               ) -> CanonicalBuilder:
  """Builds (or reuses, if already prepared) `data_dir/<name>/<version>` from a canonical root.

  Flow is stored only when every frame of the chosen splits has a flow file. A prepared dataset
  is reused as it is: delete its folder to rebuild after the root changed.
  """
  cls = CanonicalBuilder
  if name != cls.name:
    cls = type(f'{name}_builder', (CanonicalBuilder,), {'name': name}, skip_registration=True)
  builder = cls(root=root, splits=splits, data_dir=os.fspath(data_dir))
  builder.download_and_prepare()
  return builder
