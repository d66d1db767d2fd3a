"""Notebooks: quickstart runs top to bottom on its tiny setting, your_video runs on the checkpoint
it trained, and every notebook is clean, valid nbformat whose code compiles with Colab-only code
guarded."""

import ast
import json
import os

import cv2
import nbclient
import nbformat
import pytest

from imseg_jax.data import files

NOTEBOOKS = ('quickstart', 'train_kitti_instancemotseg', 'davis_multitask', 'your_video')


def _read(repo_root, name):
  return nbformat.read(str(repo_root / 'colab' / f'{name}.ipynb'), as_version=4)


def _execute(nb, cwd):
  nbclient.NotebookClient(nb, timeout=600, kernel_name='python3',
                          resources={'metadata': {'path': str(cwd)}}).execute()


def _text(nb) -> str:
  """Everything the executed cells printed or returned as text."""
  parts = []
  for cell in nb.cells:
    for out in cell.get('outputs', []):
      parts.append(out.get('text', ''))
      parts.append(out.get('data', {}).get('text/plain', ''))
  return '\n'.join(parts)


def _pngs_displayed(nb) -> int:
  return sum('image/png' in out.get('data', {}) for cell in nb.cells
             for out in cell.get('outputs', []))


def _python_source(cell) -> str:
  """A code cell without IPython magics and shell escapes (lines starting with % or !)."""
  return '\n'.join('' if line.lstrip().startswith(('%', '!')) else line
                   for line in cell.source.splitlines())


@pytest.fixture(scope='module')
def kernel_env(repo_root, tmp_path_factory):
  """Environment the kernels inherit: the tiny setting, a private data cache, this checkout."""
  work = tmp_path_factory.mktemp('notebooks')
  patch = pytest.MonkeyPatch()
  patch.setenv('IMSEG_QUICKSTART_TINY', '1')
  patch.setenv('IMSEG_JAX_CACHE', str(work / 'cache'))
  patch.setenv('PYTHONPATH', os.pathsep.join(
      p for p in (str(repo_root), os.environ.get('PYTHONPATH')) if p))
  yield work
  patch.undo()


@pytest.fixture(scope='module')
def quickstart(repo_root, kernel_env):
  """The quickstart notebook executed in a fresh folder: (notebook, its workdir)."""
  nb = _read(repo_root, 'quickstart')
  cwd = kernel_env / 'quickstart'
  cwd.mkdir()
  _execute(nb, cwd)
  return nb, cwd / 'workdirs' / 'quickstart'


def test_quickstart_trains_evaluates_and_draws(quickstart):
  nb, workdir = quickstart
  text = _text(nb)
  for table in ('Motion instance segmentation (class-agnostic)', 'Pixel-level motion segmentation',
                'Semantic instance segmentation', 'Latency:'):
    assert table in text
  with open(workdir / 'final_metrics.json') as f:
    metrics = json.load(f)
  assert {'motion/mask_AP', 'semantic/mask_AP', 'pixel/moving_iou'} <= set(metrics)
  overlays = sorted((workdir / 'overlays').glob('*.png'))
  assert len(overlays) == 2                                     # tiny.py's train.num_overlays
  for path in overlays:
    assert files.read_image(path).shape == (64, 3 * 64, 3)        # prediction | GT | flow
  prototypes = files.read_image(workdir / 'figures' / 'prototypes.png')
  assert prototypes.shape[0] > 64 and prototypes.shape[1] > 64
  assert files.read_image(workdir / 'figures' / 'sample.png').shape == (64, 4 * 64, 3)
  assert _pngs_displayed(nb) == 4                               # sample, 2 overlays, prototypes


def test_your_video_runs_on_the_quickstart_checkpoint(repo_root, kernel_env, quickstart):
  _, workdir = quickstart
  cwd = kernel_env / 'video'
  cwd.mkdir()
  root = next((kernel_env / 'cache' / 'synthetic').iterdir())
  frames = [files.read_image(p) for p in sorted((root / 'images').rglob('*.png'))[:5]]
  video = str(cwd / 'clip.avi')
  writer = cv2.VideoWriter(video, cv2.VideoWriter_fourcc(*'MJPG'), 5, (64, 64))
  for frame in frames:
    writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
  writer.release()
  nb = _read(repo_root, 'your_video')
  nb.cells[1].source += f'\nWORKDIR = {str(workdir)!r}\nVIDEO = {video!r}\nSCORE = 0.05\n'
  _execute(nb, cwd)
  with open(cwd / 'overlays.json') as f:
    record = json.load(f)
  assert len(record['images']) == len(frames)
  assert {'motion', 'semantic'} <= set(record)
  capture = cv2.VideoCapture(str(cwd / 'overlays.mp4'))
  count = 0
  while capture.read()[0]:
    count += 1
  capture.release()
  assert count == len(frames)
  assert files.read_image(cwd / 'first_overlay.png').shape == (64, 2 * 64, 3)  # overlay | flow
  assert str(cwd / 'overlays.json') in _text(nb)


def _colab_imports_guarded(tree) -> bool:
  """Whether every `google.colab` import sits inside an `if IN_COLAB` (or `if not IN_COLAB`)."""

  def visit(node, guarded):
    if isinstance(node, (ast.Import, ast.ImportFrom)):
      names = [node.module or ''] if isinstance(node, ast.ImportFrom) else [
          a.name for a in node.names]
      if any(n.startswith('google.colab') for n in names) and not guarded:
        return False
    inside = guarded or (isinstance(node, ast.If) and 'IN_COLAB' in ast.unparse(node.test))
    return all(visit(child, inside) for child in ast.iter_child_nodes(node))

  return visit(tree, False)


@pytest.mark.parametrize('name', NOTEBOOKS)
def test_notebook_is_valid_clean_and_compiles(repo_root, name):
  nb = _read(repo_root, name)
  nbformat.validate(nb)
  assert nb.metadata.kernelspec.name == 'python3'
  assert nb.cells[0].cell_type == 'markdown'
  code = [c for c in nb.cells if c.cell_type == 'code']
  assert code[0].source.startswith('# Parameters')
  assert sum(c.cell_type == 'markdown' for c in nb.cells) >= len(code) // 2
  for i, cell in enumerate(code):
    assert cell.outputs == [] and cell.execution_count is None, f'{name}: cell {i} has outputs'
    tree = compile(_python_source(cell), f'{name}.ipynb[{i}]', 'exec', ast.PyCF_ONLY_AST)
    assert _colab_imports_guarded(tree), f'{name}: cell {i} imports google.colab unguarded'


def test_colab_guard_check_detects_unguarded_import():
  assert not _colab_imports_guarded(ast.parse('from google.colab import files'))
  assert _colab_imports_guarded(ast.parse('if IN_COLAB:\n  from google.colab import files'))
  assert _colab_imports_guarded(ast.parse('import os'))
