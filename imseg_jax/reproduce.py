"""`python -m imseg_jax.reproduce`: the paper's ablations in miniature, on the synthetic data set.

  python -m imseg_jax.reproduce --out DIR [--budget-minutes 120] [--steps N] [--runs a,b,...]
      [--tiny] [--plan-only] [--no-progress]

Trains one short run per ablation of the paper (`RUNS`): RGB-only vs RGB+RGB(t-1) vs RGB+OF
(and the weight-shared two-stream WS variant), the backbones (MobileNetV2, ShuffleNetV2,
EfficientNet-B0, ResNet50) at small widths, false-positive suppression on and off, and the
single-task (motion only, semantic only) vs multi-task models, each in `DIR/<run>` with
`trainer.train_and_evaluate` from the base config `configs/synthetic/road_scenes.py` (the original
road scenes, exact flow, no ego-motion compensation, so that every motion input sees the same
data; `--tiny`: `configs/synthetic/tiny.py`, for smoke tests; both from `imseg_jax.presets`).
Then it writes
`DIR/results.md` (one table per ablation: mask/box AP, AP50, AP75 and moving IoU of the motion
head, semantic AP, parameters, latency) and two plots drawn with OpenCV, `DIR/ap_vs_latency.png` and `DIR/training_curves.png`
(each run's training losses from its `metrics.jsonl`).

Every run trains the same number of steps, with the base config's learning-rate schedule scaled
to it, so the rows compare like with like. Without `--steps` that number comes from the budget:
one train step of every run still to do is timed after compilation (`measure_step_seconds`),
and the steps are what fits `--budget-minutes` after the estimated compile and evaluation time
(`steps_for_budget`). The plan is kept in `DIR/plan.json`, so running the command again resumes:
a finished run (its `final_metrics.json` exists) is not redone, an interrupted one continues from
its last checkpoint, and the table is rewritten from every run on disk.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import time

import jax
import numpy as np
import tqdm

from imseg_jax import charts
from imseg_jax import checkpoints
from imseg_jax import config as config_lib
from imseg_jax import errors
from imseg_jax import presets
from imseg_jax import trainer
from imseg_jax.data import datasets
from imseg_jax.data import files
from imseg_jax.models import yolact
from imseg_jax.train_state import init_state
from imseg_jax.train_state import make_setup

BASE_CONFIGS = {False: ('configs/synthetic/road_scenes.py', presets.road_scenes),
                True: ('configs/synthetic/tiny.py', presets.synthetic_tiny)}
TINY_STEPS = 4                    # tiny.py's own num_steps: its schedule stays as it is
MIN_STEPS = 20                    # fewer steps than this teach nothing; the budget is overrun
PLAN_FILE = 'plan.json'
RESULTS_FILE = 'results.md'
MOTION_INPUTS = {'rgb': 'RGB-only', 'rgb_rgb': 'RGB+RGB(t-1)', 'rgb_of': 'RGB+OF'}


@dataclasses.dataclass(frozen=True)
class Run:
  """One ablation run: config overrides on the base config and a backbone width factor."""
  label: str
  overrides: tuple[str, ...] = ()
  width_factor: float = 1.0       # backbone width multiplier relative to the base config's


RUNS = {
    'rgb': Run('RGB-only', ('model.motion_mode=rgb',)),
    'rgb_rgb': Run('RGB+RGB(t-1)', ('model.motion_mode=rgb_rgb',)),
    'rgb_of': Run('RGB+OF (the base config)'),
    'rgb_of_ws': Run('RGB+OF, shared streams (WS)', ('model.shared_streams=true',)),
    'shufflenet_v2': Run('RGB+OF ShuffleNetV2', ('model.backbone=shufflenet_v2',)),
    'efficientnet_b0': Run('RGB+OF EfficientNet-B0', ('model.backbone=efficientnet_b0',)),
    'resnet50': Run('RGB+OF ResNet50', ('model.backbone=resnet50',), width_factor=0.5),
    'no_fp_suppression': Run('RGB+OF without FP suppression', ('loss.fp_suppression=false',)),
    'semantic': Run('semantic head only', ('model.heads=semantic',)),
    'multitask': Run('motion + semantic heads', ('model.heads=motion,semantic',)),
}

# The tables of results.md: a title and the runs it compares (a run may appear in several).
GROUPS = (
    ('Motion input (paper: RGB-only vs RGB+RGB vs RGB+OF, WS)',
     ('rgb', 'rgb_rgb', 'rgb_of', 'rgb_of_ws')),
    ('Backbone (RGB+OF, two streams)', ('rgb_of', 'shufflenet_v2', 'efficientnet_b0', 'resnet50')),
    ('False-positive suppression on negative frames', ('rgb_of', 'no_fp_suppression')),
    ('Single-task vs multi-task', ('rgb_of', 'semantic', 'multitask')),
)

COLUMNS = ('Run', 'Input', 'Backbone', 'Heads', 'FP supp.', 'Steps', 'Params (M)', 'ms/frame',
           'Mask AP', 'AP50', 'AP75', 'Box AP', 'AP50', 'AP75', 'Moving IoU', 'Sem. mask AP',
           'Sem. box AP')
_METRIC_COLUMNS = ('motion/mask_AP', 'motion/mask_AP50', 'motion/mask_AP75', 'motion/box_AP',
                   'motion/box_AP50', 'motion/box_AP75', 'pixel/moving_iou', 'semantic/mask_AP',
                   'semantic/box_AP')


# ----------------------------------------------------------------------------- configs


def set_num_steps(cfg, steps: int) -> None:
  """Sets `train.num_steps` and scales the warm-up and the lr decay steps by the same factor.

  Short runs (ablations, a Colab session) then keep the shape of the config's schedule.
  """
  if steps < 1:
    raise ValueError(f'the number of steps must be >= 1, got {steps}')
  factor = steps / int(cfg.train.num_steps)
  warmup = int(cfg.train.warmup_steps)
  cfg.train.num_steps = int(steps)
  cfg.train.warmup_steps = max(1, round(warmup * factor)) if warmup > 0 else 0
  cfg.train.lr_steps = tuple(max(1, round(s * factor)) for s in cfg.train.lr_steps)


def run_config(name: str, steps: int, tiny: bool = False):
  """The config of run `name` (see RUNS): the base config, its overrides, `steps` steps."""
  if name not in RUNS:
    raise ValueError(f'unknown run {name!r}; valid: {", ".join(RUNS)}')
  run = RUNS[name]
  cfg = BASE_CONFIGS[tiny][1]()
  for override in run.overrides:
    config_lib.apply_override(cfg, override)
  cfg.model.width_multiplier = float(cfg.model.width_multiplier) * run.width_factor
  set_num_steps(cfg, steps)
  cfg.train.log_every = max(1, min(int(cfg.train.log_every), steps // 50))
  cfg.train.eval_every = 0
  cfg.train.num_overlays = 0
  return cfg


def param_count(cfg) -> int:
  """Parameters of the config's model without the auxiliary segmentation convs (shapes only)."""
  model = yolact.build_model(cfg.model, len(cfg.data.categories))
  init = functools.partial(yolact.init_variables, model, height=int(cfg.data.height),
                           width=int(cfg.data.width),
                           motion_channels=yolact.motion_channels(cfg.model))
  return yolact.count_params(jax.eval_shape(init, jax.random.key(0))['params'])


# ----------------------------------------------------------------------------- the budget


def measure_step_seconds(cfg, repeats: int = 3, progress: bool = True) -> tuple[float, float]:
  """(seconds per train step, seconds of the first steps, compilation included) of `cfg`.

  Runs one task cycle to compile every task's step, then times `repeats` steps (at least one
  cycle) with their data loading, as the training loop runs them.
  """
  cfg = datasets.resolve_datasets(cfg, progress)
  setup = make_setup(cfg)
  runner = trainer.Runner(setup)
  state = runner.replicate(init_state(setup, jax.random.key(cfg.seed)))
  cycle = len(runner.cycle)
  timed = max(repeats, cycle)
  batches = trainer.DeviceBatches(runner, trainer.make_train_iterators(cfg), 0,
                                  int(cfg.train.prefetch), cycle + timed)

  def run_steps(start: int, count: int) -> float:
    nonlocal state
    begin = time.perf_counter()
    for step in range(start, start + count):
      _, state, metrics = runner.step_at(state, batches, step)
    jax.block_until_ready(metrics)
    return time.perf_counter() - begin

  compile_seconds = run_steps(0, cycle)
  return run_steps(cycle, timed) / timed, compile_seconds


def steps_for_budget(budget_seconds: float, step_seconds: dict, overhead_seconds: dict) -> int:
  """The steps per run that fit the budget: (budget - sum of overheads) / sum of step times."""
  if not step_seconds:
    raise ValueError('no runs to plan')
  left = budget_seconds - sum(overhead_seconds.values())
  return max(MIN_STEPS, int(left / sum(step_seconds.values())))


def plan_steps(names, budget_seconds: float, tiny: bool = False, progress: bool = True) -> dict:
  """Times a step of each run in `names` and returns the plan: steps per run and the estimates.

  A run's overhead is its measured compile time plus its evaluation, estimated as one train
  step per training batch's worth of validation frames.
  """
  start = time.perf_counter()
  step_seconds, overhead_seconds = {}, {}
  for name in tqdm.tqdm(names, desc='timing a step of each run', disable=not progress):
    cfg = run_config(name, TINY_STEPS if tiny else MIN_STEPS, tiny)
    step, compile_seconds = measure_step_seconds(cfg, progress=progress)
    num_val = int(cfg.datasets.main.synthetic.num_val)
    step_seconds[name] = step
    overhead_seconds[name] = compile_seconds + num_val / int(cfg.train.batch_size) * step
    print(f'{name}: {step:.2f} s per step, {compile_seconds:.0f} s to compile')
  budget_left = budget_seconds - (time.perf_counter() - start)
  steps = steps_for_budget(budget_left, step_seconds, overhead_seconds)
  estimate = sum(overhead_seconds.values()) + steps * sum(step_seconds.values())
  if steps == MIN_STEPS and estimate > budget_left:
    print(f'warning: the budget is too small for {len(names)} runs: training {MIN_STEPS} steps '
          f'each takes about {estimate / 60:.0f} minutes')
  return {'steps': steps, 'step_seconds': step_seconds, 'overhead_seconds': overhead_seconds,
          'estimated_minutes': estimate / 60}


# ----------------------------------------------------------------------------- running


def is_finished(workdir: str) -> bool:
  return os.path.isfile(os.path.join(workdir, 'final_metrics.json'))


def _check_resumable(workdir: str, cfg) -> None:
  """Refuses to continue an unfinished run that was started with another number of steps."""
  if not os.path.isfile(os.path.join(workdir, 'config.json')):
    return
  before = int(checkpoints.read_config(workdir).train.num_steps)
  if before != int(cfg.train.num_steps):
    raise ValueError(f'{workdir} holds an unfinished run of {before} steps, this one has '
                     f'{cfg.train.num_steps}: rerun with --steps {before} or delete {workdir}')


def run_ablations(out_dir: str, runs, steps: int, *, tiny: bool = False,
                  progress: bool = True) -> list[dict]:
  """Trains and evaluates each run of `runs` (names in RUNS) in `out_dir/<name>` unless finished,
  then writes results.md and the plots from every finished run; returns the table rows."""
  runs = list(runs)
  for name in runs:
    if name not in RUNS:
      raise ValueError(f'unknown run {name!r}; valid: {", ".join(RUNS)}')
  os.makedirs(out_dir, exist_ok=True)
  failures = {}
  for name in tqdm.tqdm(runs, desc='ablations', disable=not progress):
    workdir = os.path.join(out_dir, name)
    if is_finished(workdir):
      print(f'{name}: finished earlier, reusing {workdir}')
      continue
    cfg = run_config(name, steps, tiny)
    _check_resumable(workdir, cfg)
    print(f'{name}: {RUNS[name].label}, {steps} steps in {workdir}')
    try:
      trainer.train_and_evaluate(cfg, workdir, progress=progress)
    except errors.TrainingError as e:
      failures[name] = str(e)
      print(f'{name}: failed: {e}')
  rows = [collect_row(out_dir, name) for name in runs if is_finished(os.path.join(out_dir, name))]
  write_report(out_dir, rows, tiny, failures)
  return rows


# ----------------------------------------------------------------------------- the report


def _read_jsonl(path: str) -> list[dict]:
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]


def collect_row(out_dir: str, name: str) -> dict:
  """One finished run's table row: its model, parameters, latency and metrics."""
  workdir = os.path.join(out_dir, name)
  cfg = checkpoints.read_config(workdir)
  with open(os.path.join(workdir, 'final_metrics.json')) as f:
    metrics = json.load(f)
  m = cfg.model
  return {
      'name': name,
      'input': MOTION_INPUTS[m.motion_mode] + (' WS' if m.shared_streams else ''),
      'backbone': f'{m.backbone} x{m.width_multiplier:g}',
      'heads': '+'.join(m.heads),
      'fp_suppression': (f'{int(cfg.loss.fp_num_negatives)} hardest, cap {cfg.loss.fp_max_share:g}'
                         if cfg.loss.fp_suppression else 'off'),
      'steps': int(cfg.train.num_steps),
      'params': param_count(cfg),
      'ms_per_frame': metrics['latency/ms_per_frame'],
      'eval_batch': int(cfg.eval.batch_size),
      'metrics': {k: metrics[k] for k in _METRIC_COLUMNS if k in metrics},
      'curves': training_curves(os.path.join(workdir, 'metrics.jsonl')),
  }


def training_curves(path: str) -> dict:
  """{head: (steps, losses)} of the training losses logged in a run's metrics.jsonl."""
  curves = {}
  for entry in _read_jsonl(path):
    for key, value in entry.items():
      head, _, term = key.partition('/')
      if term == 'loss' and head != 'val':
        steps, losses = curves.setdefault(head, ([], []))
        steps.append(entry['step'])
        losses.append(value)
  return curves


def _cell(value) -> str:
  return 'n/a' if value is None or value < 0 else f'{value:.2f}'


def table_cells(row: dict) -> list[str]:
  """The row's cells in COLUMNS order (n/a for metrics a run lacks)."""
  metrics = row['metrics']
  return [row['name'], row['input'], row['backbone'], row['heads'],
          row['fp_suppression'], str(row['steps']),
          f'{row["params"] / 1e6:.3f}', f'{row["ms_per_frame"]:.1f}'] + [
              _cell(metrics.get(key)) for key in _METRIC_COLUMNS]


def markdown_table(rows: list[dict]) -> str:
  lines = ['| ' + ' | '.join(COLUMNS) + ' |', '|' + '---|' * len(COLUMNS)]
  lines += ['| ' + ' | '.join(table_cells(r)) + ' |' for r in rows]
  return '\n'.join(lines)


def write_report(out_dir: str, rows: list[dict], tiny: bool, failures: dict | None = None) -> str:
  """Writes results.md (one table per ablation group) and the two plots; returns its path."""
  by_name = {r['name']: r for r in rows}
  base = BASE_CONFIGS[tiny][0]
  batches = sorted({r['eval_batch'] for r in rows})
  device = jax.devices()[0]
  parts = [
      '# InstanceMotSeg ablations in miniature (synthetic road scenes)',
      f'Every run starts from `{base}` and changes only what its row names; '
      'each trains the same number of steps (the schedule scaled to it) and is evaluated on the '
      'validation split. Mask/box AP, AP50, AP75 and moving IoU are the motion head\'s '
      '(class-agnostic); Sem. columns are the semantic head\'s. The multi-task run alternates '
      'one motion step and one semantic step, so each head sees half of its steps. '
      'FP supp.: the false-positive suppression term\'s hardest negatives per negative frame '
      '(`loss.fp_num_negatives`) and its cap as a share of the confidence loss '
      '(`loss.fp_max_share`), this project\'s choices (README). '
      f'ms/frame: network + post-processing at evaluation batch {", ".join(map(str, batches))} '
      f'on {device.platform}:{device.device_kind}, flow excluded, measured during evaluation '
      '(a shared machine is noisy: compare rows of one report).',
  ]
  for title, names in GROUPS:
    present = [by_name[n] for n in names if n in by_name]
    if present:
      parts.append(f'## {title}\n\n{markdown_table(present)}')
  if failures:
    parts.append('## Failed runs\n\n' + '\n'.join(f'- `{n}`: {e}' for n, e in failures.items()))
  parts.append('## Plots\n\n![mask AP vs latency](ap_vs_latency.png)\n\n'
               '![training curves](training_curves.png)')
  path = os.path.join(out_dir, RESULTS_FILE)
  with open(path, 'w') as f:
    f.write('\n\n'.join(parts) + '\n')
  files.write_image(os.path.join(out_dir, 'ap_vs_latency.png'), ap_latency_chart(rows))
  files.write_image(os.path.join(out_dir, 'training_curves.png'), loss_chart(rows))
  return path


# ----------------------------------------------------------------------------- plots


def ap_latency_chart(rows: list[dict]) -> np.ndarray:
  """Motion mask AP against ms per frame, one labelled point per run with a motion head."""
  series = [(r['name'], [r['ms_per_frame']], [r['metrics']['motion/mask_AP']]) for r in rows
            if r['metrics'].get('motion/mask_AP', -1) >= 0]
  return charts.draw_chart(series, 'Motion mask AP vs latency', 'ms per frame', 'mask AP',
                    scatter=True)


def loss_chart(rows: list[dict]) -> np.ndarray:
  """Training loss against step, one line per run and head."""
  series = [(f'{r["name"]} {head}' if len(r['curves']) > 1 else r['name'], steps, losses)
            for r in rows for head, (steps, losses) in r['curves'].items()]
  return charts.draw_chart(series, 'Training loss', 'step', 'loss', log_y=True)


# ----------------------------------------------------------------------------- command line


def _read_plan(out_dir: str) -> dict | None:
  path = os.path.join(out_dir, PLAN_FILE)
  if not os.path.isfile(path):
    return None
  with open(path) as f:
    return json.load(f)


def parse_args(argv):
  parser = argparse.ArgumentParser(prog='python -m imseg_jax.reproduce',
                                   description=__doc__.split('\n\n')[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--out', required=True, help='output folder (one workdir per run)')
  parser.add_argument('--budget-minutes', type=float, default=120.0,
                      help='time for all runs still to do; sets the steps per run (default 120)')
  parser.add_argument('--steps', type=int, default=None,
                      help='steps per run (default: from DIR/plan.json, else from the budget)')
  parser.add_argument('--runs', default=','.join(RUNS),
                      help=f'comma-separated runs (default: all of {",".join(RUNS)})')
  parser.add_argument('--tiny', action='store_true',
                      help=f'the tiny config with {TINY_STEPS} steps per run (a smoke test)')
  parser.add_argument('--plan-only', action='store_true',
                      help='time the runs, print and save the plan, train nothing')
  parser.add_argument('--no-progress', action='store_true', help='no progress bars')
  args = parser.parse_args(argv)
  names = [n for n in args.runs.split(',') if n]
  unknown = [n for n in names if n not in RUNS]
  if unknown or not names:
    parser.error(f'--runs: unknown {unknown or "(none given)"}; valid: {", ".join(RUNS)}')
  if args.steps is not None and args.steps < 1:
    parser.error('--steps must be >= 1')
  args.runs = names
  return args


@errors.command
def main(argv=None) -> int:
  args = parse_args(sys.argv[1:] if argv is None else argv)
  progress = not args.no_progress
  plan = _read_plan(args.out)
  if plan is not None and plan['tiny'] != args.tiny:
    raise errors.UserError(f'{args.out} holds a {"--tiny" if plan["tiny"] else "full"} '
                           'reproduction; use another --out')
  todo = [n for n in args.runs if not is_finished(os.path.join(args.out, n))]
  if args.steps is not None:
    plan = {'tiny': args.tiny, 'steps': args.steps}
  elif args.tiny:
    plan = {'tiny': True, 'steps': TINY_STEPS}
  elif plan is not None and not args.plan_only:
    print(f'{os.path.join(args.out, PLAN_FILE)}: {plan["steps"]} steps per run')
  elif todo:
    plan = {'tiny': False, 'budget_minutes': args.budget_minutes,
            **plan_steps(todo, args.budget_minutes * 60, progress=progress)}
    print(f'plan: {plan["steps"]} steps for each of {len(todo)} runs, about '
          f'{plan["estimated_minutes"]:.0f} minutes of training and evaluation')
  if plan is not None:
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, PLAN_FILE), 'w') as f:
      json.dump(plan, f, indent=2, sort_keys=True)
  if args.plan_only:
    return 0
  # Without a plan every run is finished: only the report is written.
  run_ablations(args.out, args.runs, plan['steps'] if plan else MIN_STEPS, tiny=args.tiny,
                progress=progress)
  print(f'wrote {os.path.join(args.out, RESULTS_FILE)}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
