"""Helpers shared by several test files (pytest puts tests/ on sys.path: `import helpers`)."""

import os

import jax
import numpy as np

from imseg_jax import checkpoints
from imseg_jax import config as config_lib
from imseg_jax import train_state
from imseg_jax.data import synthetic

ROOT_HW = (48, 64)          # differs from the model's 64x64 input: results are mapped back
NUM_VAL = 3                 # with eval batch 2: the last batch is padded


def random_tree(abstract, seed: int = 0):
  """Concrete arrays for a tree of shapes: fan-in scaled normal kernels, unit BN scale/variance."""
  rng = np.random.default_rng(seed)

  def fill(path, leaf):
    name = jax.tree_util.keystr(path)
    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
      return jax.random.key(seed)
    if name.endswith(("['var']", "['scale']")):
      return np.ones(leaf.shape, leaf.dtype)
    if 'params' in name.split(']')[0] and len(leaf.shape) >= 2:
      fan_in = int(np.prod(leaf.shape[:-1]))
      return (rng.normal(size=leaf.shape) / np.sqrt(fan_in)).astype(leaf.dtype)
    return np.zeros(leaf.shape, leaf.dtype)

  return jax.tree_util.tree_map_with_path(fill, abstract)


def make_workdir(base, repo_root, overrides=()):
  """(workdir, root): a synthetic root at ROOT_HW and a workdir with a random-weight checkpoint
  of the tiny multi-task config, with `overrides` ('key=value') applied."""
  root = os.path.join(base, 'root')
  synthetic.generate(root, num_train=1, num_val=NUM_VAL, height=ROOT_HW[0], width=ROOT_HW[1],
                     seed=0, workers=1, progress=False)
  cfg = config_lib.load_config(str(repo_root / 'configs/synthetic/tiny.py') + ':multitask')
  with cfg.unlocked():
    cfg.datasets.main.root = root
  config_lib.apply_overrides(cfg, list(overrides))
  workdir = os.path.join(base, 'workdir')
  os.makedirs(workdir)
  checkpoints.write_config(workdir, cfg)
  setup = train_state.make_setup(cfg)
  manager = checkpoints.checkpoint_manager(workdir, cfg)
  checkpoints.save_checkpoint(manager, random_tree(train_state.abstract_state(setup)), {})
  manager.wait_until_finished()
  return workdir, root


def iou_np(a, b) -> float:
  """IoU of two corner boxes written out by hand (0 for an empty union)."""
  iw = max(min(a[2], b[2]) - max(a[0], b[0]), 0.0)
  ih = max(min(a[3], b[3]) - max(a[1], b[1]), 0.0)
  inter = iw * ih
  union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
  return inter / union if union > 0 else 0.0


def assert_paper_proportions(counts) -> None:
  """Counts {(category, moving): n} of sampled scenes follow PAPER_COUNTS: each class's share of
  the objects within 0.03, its moving share within 0.15."""
  total = sum(counts.values())
  paper_total = sum(sum(c) for c in synthetic.PAPER_COUNTS.values())
  for name, (static, moving) in synthetic.PAPER_COUNTS.items():
    n = counts[(name, False)] + counts[(name, True)]
    assert abs(n / total - (static + moving) / paper_total) < 0.03, name
    assert abs(counts[(name, True)] / n - moving / (static + moving)) < 0.15, name
