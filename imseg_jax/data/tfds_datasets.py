"""TFDS datasets for KITTI InstanceMotSeg and DAVIS 2017, from manually downloaded releases.

  python -m imseg_jax.data.tfds_datasets kitti_instancemotseg [--data-dir DIR] [--manual-dir M]
      [--work-dir W]
  python -m imseg_jax.data.tfds_datasets davis2017_motion [--data-dir DIR] ...

TFDS's manual-download convention: neither release can be fetched by a script, so the user
extracts it into the manual directory (`<data_dir>/downloads/manual/` unless given). The builder
converts it into a canonical root in a work directory (`<data_dir>/downloads/extracted/
<name>_canonical/` unless given) with the dataset's converter, then the generic
`tfds_builder.CanonicalBuilder` writes array_record files, `<data_dir>/<name>/1.0.0/`, without
TensorFlow. A prepared dataset is reused as it is (delete its folder to rebuild; delete the work
directory to convert again). Read with `builder.as_data_source('train')`.
"""

from __future__ import annotations

import argparse
import os
import sys

import tensorflow_datasets as tfds

from imseg_jax import errors
from imseg_jax.data import davis
from imseg_jax.data import format as fmt
from imseg_jax.data import kitti_moseg
from imseg_jax.data import tfds_builder
from imseg_jax.errors import DataError


class KittiInstanceMotSeg(tfds_builder.CanonicalBuilder, skip_registration=True):
  """KITTI InstanceMotSeg (KITTI MoSeg Extended): moving/static instances of 8 classes."""

  name = 'kitti_instancemotseg'
  MANUAL_DOWNLOAD_INSTRUCTIONS = """
  Get the KITTI InstanceMotSeg release from https://sites.google.com/view/instancemotseg/ and
  extract every per-drive archive (2011_09_26_drive_NNNN_sync_output_Data, drive 0070 spelled
  _syn_) into the manual directory, so that it holds
  <drive folder>/{rgb_img_Output,binary_img_Output,np_array_moving_Output,
  np_array_All_classes_Output,Text_data_Output}/. Optionally put KITTI raw's synced drives under
  <manual dir>/kitti_raw/2011_09_26/<drive>_sync/image_02/data/ (original frames and previous
  frames) or pass kitti_raw.
  """


class Davis2017Motion(tfds_builder.CanonicalBuilder, skip_registration=True):
  """DAVIS 2017 train/val as class-agnostic moving-object instances."""

  name = 'davis2017_motion'
  MANUAL_DOWNLOAD_INSTRUCTIONS = """
  Download DAVIS-2017-trainval-480p.zip from https://davischallenge.org/davis2017/code.html and
  extract it into the manual directory, so that it holds DAVIS/JPEGImages/480p/,
  DAVIS/Annotations/480p/ and DAVIS/ImageSets/2017/{train,val}.txt.
  """


def _prepare(cls, convert, data_dir, manual_dir, work_dir):
  """Reuses `<data_dir>/<name>/<version>` if prepared; else converts (unless the work root holds
  splits already) and builds it with `cls`."""
  data_dir = os.path.expanduser(os.fspath(data_dir or tfds.core.constants.DATA_DIR))
  prepared = os.path.join(data_dir, cls.name, str(cls.VERSION))
  if os.path.isfile(os.path.join(prepared, 'dataset_info.json')):
    return tfds.builder_from_directory(prepared)
  manual_dir = os.fspath(manual_dir or os.path.join(data_dir, 'downloads', 'manual'))
  root = os.fspath(work_dir or os.path.join(data_dir, 'downloads', 'extracted',
                                            f'{cls.name}_canonical'))
  if not fmt.list_splits(root):
    if not os.path.isdir(manual_dir):
      raise DataError(f'{manual_dir}: manual directory missing.'
                      f'{cls.MANUAL_DOWNLOAD_INSTRUCTIONS}')
    convert(manual_dir, root)
  builder = cls(root=root, data_dir=data_dir)
  builder.download_and_prepare()
  return builder


def build_kitti_instancemotseg(data_dir=None, manual_dir=None, work_dir=None, kitti_raw=None,
                               **options):
  """Prepares (or reuses) the KITTI InstanceMotSeg TFDS dataset; returns its builder.

  `kitti_raw` defaults to `<manual_dir>/kitti_raw` when that exists; `options` go to
  `kitti_moseg.convert` (test_fraction, seed, scale, image_format, class_channels, workers).
  """
  def convert(manual, root):
    raw = kitti_raw or os.path.join(manual, 'kitti_raw')
    kitti_moseg.convert(manual, root, raw if os.path.isdir(raw) else None, **options)
  return _prepare(KittiInstanceMotSeg, convert, data_dir, manual_dir, work_dir)


def build_davis2017_motion(data_dir=None, manual_dir=None, work_dir=None,
                           resolution: str = '480p'):
  """Prepares (or reuses) the DAVIS 2017 motion TFDS dataset; returns its builder."""
  def convert(manual, root):
    davis.convert(manual, root, resolution)
  return _prepare(Davis2017Motion, convert, data_dir, manual_dir, work_dir)


BUILDERS = {KittiInstanceMotSeg.name: build_kitti_instancemotseg,
            Davis2017Motion.name: build_davis2017_motion}


@errors.command
def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog='python -m imseg_jax.data.tfds_datasets',
                                   description=__doc__.split('\n\n')[0])
  parser.add_argument('name', choices=sorted(BUILDERS))
  parser.add_argument('--data-dir', help=f'TFDS data dir (default {tfds.core.constants.DATA_DIR})')
  parser.add_argument('--manual-dir',
                      help='the extracted release (default <data_dir>/downloads/manual)')
  parser.add_argument('--work-dir', help='canonical root to convert into (default '
                      '<data_dir>/downloads/extracted/<name>_canonical)')
  args = parser.parse_args(argv)
  builder = BUILDERS[args.name](args.data_dir, args.manual_dir, args.work_dir)
  print(f'{args.name}: {builder.data_dir}')
  for split, info in builder.info.splits.items():
    print(f'  {split}: {info.num_examples} examples')
  return 0


if __name__ == '__main__':
  sys.exit(main())
