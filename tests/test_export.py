"""Export: StableHLO and ONNX files of a tiny random-weight multi-task workdir, their parity with
the Flax model under every runtime, the standalone loader, inference and benchmarks on the files,
the command's errors, and the embedded default's ego-motion compensation converted on its own
(jax2onnx's conversion time grows with the square of the graph: inside the model the fit's
solves made the module's ONNX export take four minutes on the 2-core CPU)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from helpers import make_workdir
from imseg_jax import benchmark
from imseg_jax import checkpoints
from imseg_jax import export
from imseg_jax import exported
from imseg_jax import infer
from imseg_jax import predict
from imseg_jax.data import format as fmt
from imseg_jax.models import ego_motion
from imseg_jax.models import yolact

TOLERANCE = 1e-4  # largest difference relative to the largest activation (docs/export.md)


@pytest.fixture(scope='module')
def tiny(tmp_path_factory, repo_root):
  """(workdir, root, (cfg, model, variables)) of a random-weight tiny multi-task checkpoint."""
  workdir, root = make_workdir(tmp_path_factory.mktemp('export'), repo_root)
  return workdir, root, checkpoints.load_for_inference(workdir)


@pytest.fixture(scope='module')
def files(tiny, tmp_path_factory):
  """{'stablehlo': path, 'onnx': path}: the workdir exported by the command at 64x64, batch 1."""
  workdir, _, _ = tiny
  out = tmp_path_factory.mktemp('files')
  paths = {}
  for fmt_name in export.EXPORTERS:
    paths[fmt_name] = str(out / f'tiny.{fmt_name}')
    assert export.main(['--workdir', workdir, '--format', fmt_name, '--size', '64x64',
                        '--out', paths[fmt_name], '--no-verify']) == 0
  return paths


@pytest.mark.parametrize('fmt_name,runtime', [('stablehlo', 'xla'), ('onnx', 'onnxruntime'),
                                              ('onnx', 'openvino')])
def test_exported_outputs_match_the_flax_model(tiny, files, fmt_name, runtime):
  _, _, (cfg, model, variables) = tiny
  result = export.verify(files[fmt_name], export.at_size(cfg, 64, 64), model, variables, runtime)
  assert result['relative_diff'] < TOLERANCE
  for head in cfg.model.heads:
    assert result[head]['detections_equal'], result
    assert result[head]['detections'] > 0
    assert result[head]['box_diff'] < 1e-4 and result[head]['mask_iou'] > 0.98


def test_metadata_and_signature(tiny, files):
  _, _, (cfg, _, _) = tiny
  for fmt_name, path in files.items():
    model = exported.load(path)
    meta = model.metadata
    assert meta['format'] == fmt_name
    assert meta['config']['model'] == json.loads(json.dumps(cfg.model.to_dict()))
    assert [(i['name'], i['shape']) for i in meta['inputs']] == [
        ('image', [1, 64, 64, 3]), ('motion', [1, 64, 64, 2])]
    d = cfg.eval.max_detections
    shapes = {o['name']: o['shape'] for o in meta['outputs']}
    proto_hw = list(yolact.prototype_shape(64, 64))       # soft masks at prototype resolution
    assert shapes['motion/masks'] == [1, d, *proto_hw] and shapes['semantic/boxes'] == [1, d, 4]
    assert meta['preprocessing']['flow_scale'] == cfg.data.flow_scale
  assert exported.read_stablehlo(files['stablehlo'])[0]['platforms'] == ['cpu', 'cuda']


def test_onnx_depthwise_convolutions_are_grouped_convs(tiny, files):
  import jax  # pylint: disable=import-outside-toplevel
  import onnx  # pylint: disable=import-outside-toplevel
  _, _, (_, _, variables) = tiny
  depthwise = [leaf.shape[-1] for leaf in jax.tree.leaves(variables['params'])
               if leaf.ndim == 4 and leaf.shape[0] > 1 and leaf.shape[2] == 1]
  graph = onnx.load(files['onnx']).graph
  groups = [a.i for n in graph.node if n.op_type == 'Conv' for a in n.attribute
            if a.name == 'group' and a.i > 1]
  assert sorted(groups) == sorted(depthwise) and depthwise
  # ReLU6 is one Clip (export.fuse_clips), not a Max/Min pair.
  assert any(n.op_type == 'Clip' for n in graph.node)
  # jax2onnx puts two Transposes around each Conv; export.optimize_graph cancels those between
  # convolutions and folds the batch norms' Mul/Add (and their square roots) into them.
  ops = [n.op_type for n in graph.node]
  assert ops.count('Transpose') < ops.count('Conv')
  assert 'Sqrt' not in ops


def test_ego_motion_compensation_converts_to_onnx(tmp_path):
  """The planar fit (unrolled Cholesky solves, explicit dot_generals) as jax2onnx converts it,
  simplified like a model export, under onnxruntime and OpenVINO: the same residual flow."""
  import jax  # pylint: disable=import-outside-toplevel
  import jax2onnx  # pylint: disable=import-outside-toplevel
  import onnxruntime  # pylint: disable=import-outside-toplevel
  import openvino  # pylint: disable=import-outside-toplevel
  y, x = np.mgrid[:16, :20].astype(np.float32)
  flow = np.stack([0.3 + 0.02 * x - 0.01 * y, -0.2 + 0.015 * y], -1)[None]
  flow[0, 4:8, 5:9] += 2.0                                    # a mover
  expected = np.asarray(jax.jit(ego_motion.compensate)(flow))
  # A fresh jit, as export.export_onnx does: jax2onnx traces with its own primitives.
  proto = export.optimize_graph(jax2onnx.to_onnx(
      jax.jit(ego_motion.compensate), [jax.ShapeDtypeStruct(flow.shape, np.float32)],
      model_name='ego_motion', opset=export.ONNX_OPSET))
  path = tmp_path / 'ego_motion.onnx'
  path.write_bytes(proto.SerializeToString())
  assert np.abs(expected[0, 4:8, 5:9]).min() > 1.0 > np.abs(expected[0, 10:]).max()
  session = onnxruntime.InferenceSession(str(path), providers=['CPUExecutionProvider'])
  compiled = openvino.Core().compile_model(str(path), 'CPU')
  for got in (session.run(None, {session.get_inputs()[0].name: flow})[0],
              compiled(flow)[compiled.output(0)]):
    np.testing.assert_allclose(got, expected, atol=1e-4 * np.abs(expected).max())


def test_loader_runs_stablehlo_without_flax_or_the_package(files):
  """The loader file on its own, with flax and every other package module unimportable."""
  script = (
      'import importlib.util, sys\n'
      'sys.modules["flax"] = None\n'
      f'spec = importlib.util.spec_from_file_location("loader", {exported.__file__!r})\n'
      'loader = importlib.util.module_from_spec(spec); spec.loader.exec_module(loader)\n'
      'import numpy as np\n'
      f'model = loader.load({files["stablehlo"]!r})\n'
      'out = model(*[np.zeros(i["shape"], np.float32) for i in model.inputs])\n'
      'assert out["motion"]["masks"].shape == (1, 20, 16, 16)\n'   # prototype resolution
      'bad = sorted(m for m in sys.modules if m.startswith(("imseg_jax", "flax")) and '
      'sys.modules[m] is not None)\n'
      'print("loaded", bad)\n')
  env = {**os.environ, 'PYTHONPATH': ''}
  done = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True, env=env,
                        cwd='/', check=False)
  assert done.returncode == 0, done.stderr[-2000:]
  assert 'loaded []' in done.stdout


def test_exported_predictor_gives_the_workdir_predictors_detections(tiny, files):
  _, root, loaded = tiny
  image = fmt.read_split(root, 'val').images[0]
  frame = fmt.read_frame(root, image, need_flow=True)
  reference = predict.Predictor(*loaded)(frame['image'], frame['flow'])
  for path in files.values():
    dets = export.ExportedPredictor(path)(frame['image'], frame['flow'])
    for head in loaded[0].model.heads:
      assert dets[head]['masks'].shape[1:] == frame['image'].shape[:2]
      np.testing.assert_array_equal(dets[head]['classes'], reference[head]['classes'])
      np.testing.assert_allclose(dets[head]['boxes'], reference[head]['boxes'], atol=1e-2)
      assert (dets[head]['masks'] != reference[head]['masks']).mean() < 1e-3


def test_infer_command_with_an_exported_model(tiny, files, tmp_path):
  workdir, root, _ = tiny
  split = fmt.read_split(root, 'val')
  pair = ','.join(fmt.image_path(root, image) for image in split.images[:2])
  counts = {}
  for name, source in [('workdir', ['--workdir', workdir]),
                       ('onnx', ['--model', files['onnx'], '--runtime', 'openvino'])]:
    out = str(tmp_path / name)
    assert infer.main(source + ['--input', pair, '--output', out, '--score', '0.0',
                                '--flow', 'dis-ultrafast', '--no-progress']) == 0
    with open(os.path.join(out, 'detections.json')) as f:
      record = json.load(f)
    counts[name] = (len(record['motion']), len(record['semantic']))
    assert os.path.isfile(os.path.join(out, os.path.splitext(os.path.basename(
        split.images[0]['file_name']))[0] + '.png'))
  assert counts['onnx'] == counts['workdir'] and counts['onnx'][0] > 0


def test_benchmark_times_every_runtime(files, capsys):
  assert benchmark.main(['--exported', files['stablehlo'], files['onnx'], '--repeats', '1']) == 0
  table = capsys.readouterr().out
  for runtime in ('xla (imseg_jax.predict)', 'xla (', 'onnxruntime (', 'openvino ('):
    assert runtime in table


def test_command_errors(tiny, files, tmp_path, capsys):
  workdir, _, _ = tiny
  cases = [
      (export.main, ['--workdir', workdir, '--format', 'onnx', '--out', str(tmp_path / 'm.bin')],
       'ends in'),
      (export.main, ['--workdir', workdir, '--format', 'onnx', '--out', str(tmp_path / 'm.onnx'),
                     '--config.model.fpn_channels=8'], 'only --config.eval.* overrides'),
      (infer.main, ['--model', str(tmp_path / 'none.onnx'), '--input', 'x', '--output', 'y'],
       'no such model file'),
      (infer.main, ['--model', files['stablehlo'], '--runtime', 'openvino', '--input', 'x',
                    '--output', 'y'], 'runs under xla'),
      (infer.main, ['--model', files['onnx'], '--checkpoint', '1', '--input', 'x', '--output',
                    'y'], '--checkpoint needs --workdir'),
  ]
  for main, argv, message in cases:
    assert main(argv) == 2
    assert message in capsys.readouterr().err
  not_a_model = tmp_path / 'bad.stablehlo'
  not_a_model.write_bytes(b'not a zip')
  with pytest.raises(ValueError, match='not a model file'):
    exported.load(str(not_a_model))
  model = exported.load(files['onnx'])
  with pytest.raises(ValueError, match=r'input image must be \[1, 64, 64, 3\]'):
    model(np.zeros((1, 32, 32, 3), np.float32), np.zeros((1, 32, 32, 2), np.float32))
