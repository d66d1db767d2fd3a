"""A tiny model on a tiny synthetic set, for tests and smoke runs (seconds on a CPU).

  python -m imseg_jax.train --config configs/synthetic/tiny.py --workdir /tmp/tiny
  python -m imseg_jax.benchmark --config configs/synthetic/tiny.py:multitask --json

Variants (the arg after ':'): 'rgb_of' (default), 'rgb', 'rgb_rgb', 'rgb_of_ws' (shared streams),
'multitask' (RGB+OF, motion and semantic heads), 'semantic' (RGB-only, semantic head).
"""

from imseg_jax import presets


def get_config(arg=None):
  return presets.synthetic_tiny(arg)
