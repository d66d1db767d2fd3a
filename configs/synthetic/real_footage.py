"""The embedded default moved toward real footage: realism scenes and ego-motion compensation.

  python -m imseg_jax.train --config configs/synthetic/real_footage.py

The default's model, schedule and budget, trained on the realism scenes
(`datasets.main.synthetic.realism = 1.0`: fixed, pole and slow cameras, articulated walkers,
camera effects) with the flow minus its robust planar fit as the motion input
(`model.ego_motion = 'planar'`). Two runs of 2,400 steps on the 2-core CPU (training seeds 0 and
1) gave mask AP 37.44 / 34.45 on its own validation frames, 32.28 / 29.73 on the default's (29.73
for the default), 11.29 / 8.03 on the held-out layered family (3.90) and a moving IoU of 5.0 / 6.6
on OpenCV's vtest.avi at `--size auto` (0.2); docs/real_footage.md has the table and commands.
"""

from imseg_jax import presets


def get_config(arg=None):
  c = presets.synthetic_default(arg)
  c.datasets.main.synthetic.realism = 1.0
  c.model.ego_motion = 'planar'
  return c
