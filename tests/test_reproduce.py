"""The ablation report: run configs, schedule scaling, the step budget, and a tiny two-run
reproduction that writes the tables and plots and, run again, reuses its finished runs."""

import os

import numpy as np
import pytest

from imseg_jax import charts
from imseg_jax import checkpoints
from imseg_jax import config as config_lib
from imseg_jax import reproduce
from imseg_jax import trainer
from imseg_jax.data import files

RUNS = ['rgb', 'multitask']


def _table(markdown: str, title: str) -> list[list[str]]:
  """Rows (header first, separator dropped) of the table under `## title`."""
  section = markdown.split(f'## {title}\n', 1)[1].split('\n## ', 1)[0]
  lines = [l for l in section.splitlines() if l.startswith('|') and not l.startswith('|---')]
  return [[c.strip() for c in l.strip('|').split('|')] for l in lines]


@pytest.fixture(scope='module')
def ablation(tmp_path_factory):
  work = tmp_path_factory.mktemp('reproduce')
  patch = pytest.MonkeyPatch()
  patch.setenv('IMSEG_JAX_CACHE', str(work / 'cache'))
  out = work / 'runs'
  rows = reproduce.run_ablations(str(out), RUNS, reproduce.TINY_STEPS, tiny=True, progress=False)
  yield out, rows
  patch.undo()


def test_set_num_steps_scales_the_schedule(repo_root):
  cfg = config_lib.load_config(str(repo_root / 'configs/synthetic/default.py'))
  assert (cfg.train.num_steps, cfg.train.warmup_steps, cfg.train.lr_steps) == (2400, 100,
                                                                               (1900, 2250))
  reproduce.set_num_steps(cfg, 600)
  assert (cfg.train.num_steps, cfg.train.warmup_steps, cfg.train.lr_steps) == (600, 25, (475, 562))
  tiny = reproduce.run_config('rgb_of', reproduce.TINY_STEPS, tiny=True)
  base = config_lib.load_config(str(repo_root / 'configs/synthetic/tiny.py'))
  assert (tiny.train.warmup_steps, tiny.train.lr_steps) == (base.train.warmup_steps,
                                                            base.train.lr_steps)
  with pytest.raises(ValueError, match='>= 1'):
    reproduce.set_num_steps(cfg, 0)


def test_each_run_changes_only_its_ablation():
  base = checkpoints.flat_config(reproduce.run_config('rgb_of', 100))
  expected = {
      'rgb': {'model.motion_mode'}, 'rgb_rgb': {'model.motion_mode'}, 'rgb_of': set(),
      'rgb_of_ws': {'model.shared_streams'}, 'shufflenet_v2': {'model.backbone'},
      'efficientnet_b0': {'model.backbone'},
      'resnet50': {'model.backbone', 'model.width_multiplier'},
      'no_fp_suppression': {'loss.fp_suppression'}, 'semantic': {'model.heads'},
      'multitask': {'model.heads'},
  }
  assert set(expected) == set(reproduce.RUNS)
  for name, keys in expected.items():
    flat = checkpoints.flat_config(reproduce.run_config(name, 100))
    assert {k for k in flat if flat[k] != base[k]} == keys, name
  assert base['train.num_steps'] == 100 and base['train.num_overlays'] == 0
  resnet = checkpoints.flat_config(reproduce.run_config('resnet50', 100))
  assert resnet['model.width_multiplier'] == 0.25
  assert {n for _, names in reproduce.GROUPS for n in names} == set(reproduce.RUNS)
  with pytest.raises(ValueError, match='unknown run'):
    reproduce.run_config('rgb_of_xl', 100)


def test_steps_for_budget():
  assert reproduce.steps_for_budget(1000, {'a': 1.0, 'b': 0.5}, {'a': 100, 'b': 50}) == 566
  assert reproduce.steps_for_budget(10, {'a': 1.0}, {'a': 100}) == reproduce.MIN_STEPS
  with pytest.raises(ValueError):
    reproduce.steps_for_budget(10, {}, {})


def test_tables_have_the_runs_and_columns(ablation):
  out, rows = ablation
  assert [r['name'] for r in rows] == RUNS
  markdown = (out / 'results.md').read_text()
  assert '## Backbone' not in markdown and '## False-positive' not in markdown  # no rows run
  motion = _table(markdown, 'Motion input (paper: RGB-only vs RGB+RGB vs RGB+OF, WS)')
  multi = _table(markdown, 'Single-task vs multi-task')
  header = list(reproduce.COLUMNS)
  assert motion[0] == header and multi[0] == header and len(motion) == len(multi) == 2
  rgb = dict(zip(header[:8], motion[1][:8]))
  mt = dict(zip(header[:8], multi[1][:8]))
  assert (rgb['Run'], rgb['Input'], rgb['Heads'], rgb['Steps']) == ('rgb', 'RGB-only', 'motion',
                                                                    '4')
  assert (mt['Input'], mt['Heads'], mt['FP supp.']) == ('RGB+OF', 'motion+semantic',
                                                       '16 hardest, cap 0.5')
  assert float(mt['Params (M)']) > float(rgb['Params (M)']) > 0        # two streams, two heads
  assert float(rgb['ms/frame']) > 0
  assert motion[1][-2:] == ['n/a', 'n/a']                               # no semantic head
  for cell in multi[1][8:]:
    assert 0 <= float(cell) <= 100
  assert rows[1]['metrics']['semantic/mask_AP'] == pytest.approx(float(multi[1][-2]), abs=0.01)


def test_plots_are_drawn(ablation):
  out, rows = ablation
  curves = files.read_image(out / 'training_curves.png')
  points = files.read_image(out / 'ap_vs_latency.png')
  assert curves.shape == points.shape == (600, 1000, 3)
  assert set(rows[1]['curves']) == {'motion', 'semantic'}
  steps, losses = rows[0]['curves']['motion']
  assert steps == [1, 2, 3, 4] and all(v > 0 for v in losses)
  for image, n in ((curves, 3), (points, 2)):                  # lines per run and head; points
    for color in charts.PALETTE[:n]:
      assert np.all(image[:, :770] == color, axis=-1).sum() > 50   # inside the axes
  empty = reproduce.loss_chart([])
  assert empty.shape == (600, 1000, 3)


def test_chart_ticks_and_colours():
  # Every series of a full report (ten runs, the multi-task run with two heads) has its colour.
  assert len(set(charts.PALETTE)) >= len(reproduce.RUNS) + 1
  np.testing.assert_allclose(10 ** charts.log_ticks(np.log10(6), np.log10(40)),
                             [6, 7, 8, 9, 10, 20, 30, 40])
  np.testing.assert_allclose(10 ** charts.log_ticks(np.log10(0.3), np.log10(60)),
                             [0.5, 1, 2, 5, 10, 20, 50])
  assert len(charts.log_ticks(np.log10(1.2), np.log10(1.3))) >= 2


def test_rerun_reuses_finished_runs(ablation, monkeypatch):
  out, _ = ablation

  def no_training(*args, **kwargs):
    raise AssertionError('a finished run was trained again')

  monkeypatch.setattr(trainer, 'train_and_evaluate', no_training)
  os.remove(out / 'results.md')
  assert reproduce.main(['--out', str(out), '--tiny', '--runs', ','.join(RUNS),
                         '--no-progress']) == 0
  assert (out / 'results.md').is_file()
  assert reproduce._read_plan(str(out)) == {'tiny': True, 'steps': reproduce.TINY_STEPS}
  assert reproduce.main(['--out', str(out), '--runs', 'rgb']) == 2      # not a --tiny folder
  with pytest.raises(SystemExit):
    reproduce.main(['--out', str(out), '--runs', 'rgb,nope'])


def test_unfinished_run_with_other_steps_is_refused(tmp_path):
  workdir = tmp_path / 'rgb'
  workdir.mkdir()
  checkpoints.write_config(str(workdir), reproduce.run_config('rgb', 4, tiny=True))
  with pytest.raises(ValueError, match='unfinished run of 4 steps'):
    reproduce.run_ablations(str(tmp_path), ['rgb'], 8, tiny=True, progress=False)


def test_plan_times_a_step(ablation):
  plan = reproduce.plan_steps(['rgb'], budget_seconds=600, tiny=True, progress=False)
  assert plan['step_seconds']['rgb'] > 0
  assert plan['overhead_seconds']['rgb'] > plan['step_seconds']['rgb']
  assert plan['steps'] >= reproduce.MIN_STEPS
