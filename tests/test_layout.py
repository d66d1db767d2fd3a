"""The package's layout: no import cycles, no module importing one of a higher layer, and an
installed (non-editable) package that trains the embedded default from any directory."""

import ast
import os
import pathlib
import subprocess
import sys


ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGE = ROOT / 'imseg_jax'

# Layers, lowest first (docs/architecture.md): a module may import its own layer and those below.
LAYERS = (
    ('imseg_jax.errors', 'imseg_jax.config', 'imseg_jax.exported', 'imseg_jax.hosts'),
    ('imseg_jax.data', 'imseg_jax.models', 'imseg_jax.boxes', 'imseg_jax.anchors',
     'imseg_jax.masks', 'imseg_jax.losses', 'imseg_jax.postprocess', 'imseg_jax.head_fusion',
     'imseg_jax.viz', 'imseg_jax.charts'),
    ('imseg_jax.presets', 'imseg_jax.train_state', 'imseg_jax.checkpoints', 'imseg_jax.predict'),
    ('imseg_jax.evaluate', 'imseg_jax.infer', 'imseg_jax.evaluate_video', 'imseg_jax.export',
     'imseg_jax.flow_baseline'),
    ('imseg_jax.trainer',),
    ('imseg_jax.train', 'imseg_jax.reproduce', 'imseg_jax.benchmark'),
)


def _module_name(path: pathlib.Path) -> str:
  parts = path.relative_to(ROOT).with_suffix('').parts
  return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


def _modules() -> dict[str, pathlib.Path]:
  return {_module_name(p): p for p in PACKAGE.rglob('*.py')}


def _imports(path: pathlib.Path, modules: dict) -> set[str]:
  """Every project module `path` imports, at top level or inside functions."""
  found = set()
  for node in ast.walk(ast.parse(path.read_text(), str(path))):
    if isinstance(node, ast.Import):
      names = [alias.name for alias in node.names]
    elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
      names = [f'{node.module}.{alias.name}' for alias in node.names] + [node.module]
    else:
      continue
    for name in names:
      while name and name not in modules:
        name = name.rpartition('.')[0]
      if name.startswith('imseg_jax.') or name == 'imseg_jax':
        found.add(name)
  found.discard(_module_name(path))
  return found


def _layer(module: str) -> int:
  for i, prefixes in enumerate(LAYERS):
    if any(module == p or module.startswith(p + '.') for p in prefixes):
      return i
  raise AssertionError(f'{module} is in no layer of tests/test_layout.py: add it there and to '
                       'docs/architecture.md')


def test_every_module_is_in_a_layer_and_imports_only_downwards():
  modules = _modules()
  upward = []
  for name, path in modules.items():
    if name == 'imseg_jax':
      continue
    for target in _imports(path, modules):
      if target != 'imseg_jax' and _layer(target) > _layer(name):
        upward.append(f'{name} (layer {_layer(name)}) imports {target} (layer {_layer(target)})')
  assert not upward, '\n'.join(upward)


def test_no_import_cycles():
  modules = _modules()
  graph = {name: _imports(path, modules) - {'imseg_jax'} for name, path in modules.items()}
  # A package imports its own submodules to re-export them: not a cycle of two modules.
  for name in graph:
    graph[name] = {t for t in graph[name] if not t.startswith(name + '.')}
  state, stack, cycles = {}, [], []

  def visit(node):
    state[node] = 'open'
    stack.append(node)
    for target in sorted(graph.get(node, ())):
      if state.get(target) == 'open':
        cycles.append(' -> '.join(stack[stack.index(target):] + [target]))
      elif target not in state:
        visit(target)
    stack.pop()
    state[node] = 'done'

  for node in sorted(graph):
    if node not in state:
      visit(node)
  assert not cycles, '\n'.join(cycles)


def test_evaluation_and_inference_never_import_training():
  modules = _modules()
  for name in ('imseg_jax.evaluate', 'imseg_jax.infer', 'imseg_jax.predict',
               'imseg_jax.checkpoints'):
    assert 'imseg_jax.trainer' not in _imports(modules[name], modules), name


def test_installed_wheel_trains_the_embedded_default(tmp_path):
  """`pip install .` (not editable) into a folder, then the default config trains 2 steps from
  another directory: the embedded default is found inside the installed package. RGB-only (one
  stream, no ego-motion fit, no pasted movers) with one backbone block per stage, which compiles
  faster than the default model: what is tested is the installation, not the model. The CPU
  kernel's source is in the wheel and builds."""
  wheels, target, work = tmp_path / 'wheels', tmp_path / 'site', tmp_path / 'elsewhere'
  work.mkdir()
  pip = [sys.executable, '-m', 'pip', '--disable-pip-version-check', '-q']
  subprocess.run(pip + ['wheel', '--no-deps', '-w', str(wheels), str(ROOT)], check=True)
  (wheel,) = wheels.glob('imseg_jax-*.whl')
  subprocess.run(pip + ['install', '--no-deps', '--target', str(target), str(wheel)], check=True)
  env = dict(os.environ, PYTHONPATH=str(target), IMSEG_JAX_CACHE=str(tmp_path / 'cache'))
  overrides = ['--config.train.num_steps=2', '--config.datasets.main.synthetic.num_train=4',
               '--config.datasets.main.synthetic.num_val=2', '--config.train.batch_size=2',
               '--config.eval.batch_size=2', '--config.train.num_overlays=1',
               '--config.model.motion_mode=rgb', '--config.model.ego_motion=none',
               '--config.data.augment.paste_prob=0', '--config.model.depth_multiplier=0.25']
  check = ('import imseg_jax, sys; from imseg_jax import train; '
           f'assert imseg_jax.__file__.startswith({str(target)!r}), imseg_jax.__file__; '
           'sys.exit(train.main(sys.argv[1:]))')
  result = subprocess.run([sys.executable, '-c', check, '--no-progress', '--workdir', 'run']
                          + overrides, cwd=work, env=env, capture_output=True, text=True,
                          timeout=900)
  assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
  assert 'final validation metrics' in result.stdout
  assert (work / 'run' / 'final_metrics.json').is_file()
  # The CPU kernel's source ships in the wheel and was built or loaded without a warning.
  assert (target / 'imseg_jax' / 'models' / 'depthwise_grad.cc').is_file()
  assert 'cpu_kernels' not in result.stderr, result.stderr[-3000:]
