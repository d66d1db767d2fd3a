"""The original synthetic road scenes with exact flow: the embedded default before realism.

  python -m imseg_jax.train --config configs/synthetic/road_scenes.py [--config configs/...:rgb]

The default's model, schedule and budget on the road scenes as first rendered (a camera always
driving, rigid movers, no camera effects) with the flow as it is (`model.ego_motion = 'none'`).
`python -m imseg_jax.reproduce` runs its ablations from this config, and the README's numbers for
it stand as measured; docs/real_footage.md compares it with the default.
"""

from imseg_jax import presets


def get_config(arg=None):
  return presets.road_scenes(arg)
