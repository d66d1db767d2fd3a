"""Where the data sets of a config come from: the synthetic cache, canonical roots, TFDS files.

A dataset whose `root` is '' is the synthetic road-scene set its `synthetic` keys describe: it is
generated once into the cache directory (`$IMSEG_JAX_CACHE`, default `~/.cache/imseg_jax`) under
a name made of those keys, and reused by every later run with the same keys. `load_split` reads a
split's entries from either storage a root can have (a canonical root or a built TFDS dataset).
"""

from __future__ import annotations

import os

import ml_collections

from imseg_jax import config as config_lib
from imseg_jax.data import format as fmt
from imseg_jax.data import synthetic
from imseg_jax.data import tfds_builder


def resolve_datasets(cfg, progress: bool = True) -> ml_collections.ConfigDict:
  """Returns a copy of `cfg` whose datasets all have a root; '' makes the synthetic set (cached)."""
  cfg = ml_collections.ConfigDict(cfg.to_dict())
  for name in cfg.datasets:
    ds = cfg.datasets[name]
    if ds.root:
      if not os.path.isdir(ds.root):
        raise FileNotFoundError(f'datasets.{name}.root {ds.root!r} is not a directory')
      continue
    s = ds.synthetic
    key = (f'{s.num_train}-{s.num_val}-{s.height}x{s.width}-seed{s.seed}-neg{s.negative_fraction}'
           f'-sep{s.min_separation}-flow{s.flow}')
    realism = s.get('realism', 0.0)
    if realism:                                  # off: the cache name from before the key
      key += f'-realism{realism}'
    root = os.path.join(config_lib.cache_dir(), 'synthetic', key)
    synthetic.ensure_synthetic(root, num_train=s.num_train, num_val=s.num_val, height=s.height,
                               width=s.width, seed=s.seed, negative_fraction=s.negative_fraction,
                               min_separation=s.min_separation, flow=s.flow, realism=realism,
                               progress=progress)
    ds.root = root
  return cfg


def load_split(root_or_tfds, split: str) -> fmt.Split:
  """The image entries and annotations of a split of a canonical root or a TFDS dataset."""
  if tfds_builder.is_tfds(root_or_tfds):
    return tfds_builder.read_tfds_split(root_or_tfds, split)
  return fmt.read_split(root_or_tfds, split)
