"""python -m imseg_jax.export: a trained model as one file that runs without the training code.

  python -m imseg_jax.export --workdir W [--checkpoint STEP] --format stablehlo|onnx \
      --size HxW [--batch N] --out PATH [--config.eval.max_detections=50]
  python -m imseg_jax.export --config configs/kitti/rgbof_mobilenet_v2.py --format onnx \
      --size 550x550 --out rgbof_mobilenet_v2.onnx          # random weights (benchmarks)

The file holds the network and the post-processing of `predict.make_predict_fn` (boxes, scores,
classes, coefficients and masks of every head at `eval.max_detections` detections) for a fixed
input size and batch, its input/output signature and the config it came from
(`imseg_jax/exported.py` documents the contents and runs it):
- `stablehlo`: `jax.export` of the jitted function, lowered for the CPU and CUDA (`--platforms`);
  it runs with only jax installed (`exported.load(path)`), on any lowered platform.
- `onnx`: the same function converted by jax2onnx (onnxruntime and OpenVINO run it on the CPU).
  The network is traced with XLA's own operators (`model.layer_impl='xla'`): a depthwise
  convolution becomes one grouped `Conv` instead of the k*k shifted slices of `models/layers.py`.
  The graph is then simplified for the runtimes (`fuse_clips`, `optimize_graph`).

After writing, the command runs the file and the Flax model on the same random inputs and prints
their largest difference relative to the largest activation and whether the detections match
(`--no-verify` skips it). `infer --model PATH` and `benchmark --exported PATH` use the file.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import sys
import tempfile

from flax import traverse_util
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from imseg_jax import checkpoints
from imseg_jax import config as config_lib
from imseg_jax import errors
from imseg_jax import exported
from imseg_jax import head_fusion
from imseg_jax import predict
from imseg_jax.data import inputs as inputs_lib
from imseg_jax.errors import UserError
from imseg_jax.models import yolact

DEFAULT_PLATFORMS = ('cpu', 'cuda')
ONNX_OPSET = 23  # jax2onnx's default; onnxruntime 1.32 and OpenVINO 2026 read it


# ----------------------------------------------------------------------------- the function


def at_size(cfg, height: int, width: int) -> ml_collections.ConfigDict:
  """A copy of `cfg` whose network input (`data.height`, `data.width`) is height x width."""
  cfg = ml_collections.ConfigDict(cfg.to_dict())
  cfg.data.height, cfg.data.width = int(height), int(width)
  return cfg


def model_function(cfg, model, variables):
  """`fn(image[, motion]) -> {'prototypes': ..., 'motion/boxes': ..., ...}`: the predict function
  of `predict.make_predict_fn` with the weights inside, its outputs flattened to '/'-joined names
  (the motion argument only for two-stream models).

  `fn` is the Python function under the cached `jax.jit` (`__wrapped__`): every export traces it
  afresh, with the layers its config's `model.layer_impl` names.
  """
  predict_fn = predict.make_predict_fn(model, cfg).__wrapped__

  def fn(image, *motion):
    out = predict_fn(variables, image, motion[0] if motion else None)
    return {'/'.join(k.key for k in path): value
            for path, value in jax.tree_util.tree_leaves_with_path(out)}
  return fn


def input_specs(cfg, batch: int) -> list[jax.ShapeDtypeStruct]:
  """The exported inputs: image [B, H, W, 3] and, for two-stream models, motion [B, H, W, c]."""
  hw = (batch, int(cfg.data.height), int(cfg.data.width))
  specs = [jax.ShapeDtypeStruct(hw + (3,), jnp.float32)]
  channels = yolact.motion_channels(cfg.model)
  if channels:
    specs.append(jax.ShapeDtypeStruct(hw + (channels,), jnp.float32))
  return specs


def metadata(cfg, fmt: str, specs, fn, source: dict, **extra) -> dict:
  """The file's metadata: config, signature (outputs in jax's flattening order, the order of both
  formats' outputs), preprocessing and where the weights came from."""
  outputs = jax.eval_shape(fn, *specs)
  names = ['image', 'motion'][:len(specs)]
  return {
      'format_version': exported.FORMAT_VERSION,
      'format': fmt,
      'config': cfg.to_dict(),
      'inputs': [{'name': n, 'shape': list(s.shape), 'dtype': str(s.dtype)}
                 for n, s in zip(names, specs)],
      'outputs': [{'name': k, 'shape': list(outputs[k].shape), 'dtype': str(outputs[k].dtype)}
                  for k in sorted(outputs)],
      'preprocessing': {'motion_mode': cfg.model.motion_mode,
                        'mean_rgb': inputs_lib.MEAN_RGB.tolist(),
                        'std_rgb': inputs_lib.STD_RGB.tolist(),
                        'flow_scale': float(cfg.data.flow_scale)},
      'source': source,
      'jax_version': jax.__version__,
      **extra,
  }


# ----------------------------------------------------------------------------- formats


def export_stablehlo(cfg, model, variables, batch: int, path: str, source: dict,
                     platforms=DEFAULT_PLATFORMS) -> dict:
  """Writes `path` (.stablehlo): `jax.export` of the model function lowered for `platforms`."""
  fn = model_function(cfg, model, variables)
  specs = input_specs(cfg, batch)
  try:
    exp = jax.export.export(jax.jit(fn), platforms=tuple(platforms))(*specs)
  except ValueError as e:
    raise UserError(f'jax.export cannot lower the model for {",".join(platforms)}: {e}') from e
  meta = metadata(cfg, 'stablehlo', specs, fn, source, platforms=list(exp.platforms))
  exported.write_stablehlo(path, meta, exp.serialize())
  return meta


def fuse_clips(graph) -> int:
  """Rewrites each `Min(Max(x, a), b)` of scalar constants a <= b (ReLU6 as jax2onnx writes it)
  as `Clip(x, a, b)` in place; returns how many.

  onnxruntime fuses a `Clip` into the convolution before it and keeps the blocked NCHWc layout
  across it, where a `Max`/`Min` pair costs two layout reorders per MobileNetV2 activation; the
  values are the same.
  """
  from onnx import numpy_helper  # pylint: disable=import-outside-toplevel
  scalars = {i.name: float(numpy_helper.to_array(i)) for i in graph.initializer if not i.dims}
  producer = {out: node for node in graph.node for out in node.output}
  uses = collections.Counter(name for node in graph.node for name in node.input)
  uses.update(out.name for out in graph.output)
  fused = set()
  for node in graph.node:
    inner = producer.get(node.input[0]) if node.op_type == 'Min' else None
    if (inner is None or inner.op_type != 'Max' or uses[node.input[0]] != 1
        or len(node.input) != 2 or len(inner.input) != 2
        or node.input[1] not in scalars or inner.input[1] not in scalars
        or scalars[inner.input[1]] > scalars[node.input[1]]):
      continue
    clip_inputs = [inner.input[0], inner.input[1], node.input[1]]
    node.op_type = 'Clip'
    del node.input[:]
    node.input.extend(clip_inputs)
    fused.add(id(inner))
  kept = [node for node in graph.node if id(node) not in fused]
  del graph.node[:]
  graph.node.extend(kept)
  return len(fused)


def optimize_graph(proto):
  """The ONNX model `proto` after onnxruntime's basic graph optimizations, as plain ONNX.

  jax2onnx keeps jax's NHWC layout and wraps every `Conv` (NCHW in ONNX) in a pair of
  `Transpose`s, with the batch norm's scale and shift as `Mul`/`Add` of constants computed in the
  graph between them. The basic level (constant folding, cancelling transposes through
  element-wise ops, folding `Mul`/`Add` of constants into the `Conv` before them) is
  hardware-independent and writes only standard ONNX operators. OpenVINO does not cancel those
  transposes itself: they took a third of its time on MobileNetV2 (docs/export.md, latency).
  The values are the same up to float rounding.
  """
  import onnx  # pylint: disable=import-outside-toplevel
  import onnxruntime  # pylint: disable=import-outside-toplevel
  options = onnxruntime.SessionOptions()
  options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_BASIC
  options.log_severity_level = 3                 # its notes on initialisers it drops
  with tempfile.TemporaryDirectory() as tmp:
    options.optimized_model_filepath = os.path.join(tmp, 'optimized.onnx')
    onnxruntime.InferenceSession(proto.SerializeToString(), options,
                                 providers=['CPUExecutionProvider'])
    optimized = onnx.load(options.optimized_model_filepath)
  # onnxruntime declares every opset it knows; keep those the graph uses.
  used = {node.domain for node in optimized.graph.node}
  kept = [o for o in optimized.opset_import if o.domain in used]
  del optimized.opset_import[:]
  optimized.opset_import.extend(kept)
  return optimized


def export_onnx(cfg, model, variables, batch: int, path: str, source: dict,
                opset: int = ONNX_OPSET) -> dict:
  """Writes `path` (.onnx): the model function (with `model.layer_impl='xla'`) converted by
  jax2onnx and simplified by `fuse_clips` and `optimize_graph`, the metadata in
  `metadata_props`."""
  try:
    import jax2onnx  # pylint: disable=import-outside-toplevel
    import onnxruntime  # pylint: disable=import-outside-toplevel,unused-import  # optimize_graph
  except ImportError as e:
    raise UserError(f'--format onnx needs {e.name}: pip install "imseg-jax[export]"') from e
  # jax2onnx imports every plugin and warns about those of libraries this jax does not match.
  for name in ('jax2onnx', 'onnx_ir'):
    logging.getLogger(name).setLevel(logging.ERROR)
  specs = input_specs(cfg, batch)
  # XLA's plain operators instead of the XLA:CPU formulations (`model.layer_impl='xla'`): a
  # depthwise convolution becomes one grouped `Conv`, not k*k Slice/Mul/Add, and a 1x1 one a
  # `Conv` too, so runtimes keep one layout. Same parameters, same values up to rounding.
  traced = ml_collections.ConfigDict(cfg.to_dict())
  traced.model.layer_impl = 'xla'
  model = yolact.build_model(traced.model, len(traced.data.categories))
  fn = model_function(traced, model, variables)
  meta = metadata(cfg, 'onnx', specs, fn, source, opset=opset, layer_impl='xla')
  # A fresh jit, so jax2onnx gets the vmapped post-processing as jax's own jaxpr.
  proto = jax2onnx.to_onnx(jax.jit(fn), specs, model_name='imseg_jax', opset=opset,
                           input_names=[i['name'] for i in meta['inputs']],
                           output_names=[o['name'] for o in meta['outputs']])
  fuse_clips(proto.graph)
  proto = optimize_graph(proto)
  entry = proto.metadata_props.add()
  entry.key, entry.value = exported.METADATA_KEY, json.dumps(meta, sort_keys=True)
  with open(path, 'wb') as f:
    f.write(proto.SerializeToString())
  return meta


EXPORTERS = {'stablehlo': export_stablehlo, 'onnx': export_onnx}


# ----------------------------------------------------------------------------- parity


def compare(reference: dict, candidate: dict, heads) -> dict:
  """How far exported outputs are from the Flax model's (both nested dicts of one batch).

  `relative_diff`: the largest |candidate - reference| over every float output divided by the
  largest |reference| of that output (the worst output's); per head, `detections_equal` (the same
  valid detections with the same classes), `box_diff` (largest corner difference, normalised) and
  `mask_iou` (the smallest mask IoU of two corresponding valid detections with a non-empty mask, 1.0
  without any).
  """
  worst = 0.0
  flat_ref = traverse_util.flatten_dict(reference, sep='/')
  for name, cand in traverse_util.flatten_dict(candidate, sep='/').items():
    ref = np.asarray(flat_ref[name])
    if np.issubdtype(ref.dtype, np.floating):
      scale = max(float(np.abs(ref).max(initial=0.0)), np.finfo(np.float32).tiny)
      worst = max(worst, float(np.abs(np.asarray(cand, np.float32) - ref).max(initial=0.0))
                  / scale)
  result = {'relative_diff': worst}
  for head in heads:
    ref, cand = reference[head], candidate[head]
    valid = np.asarray(ref['valid'], bool)
    equal = bool(np.array_equal(valid, np.asarray(cand['valid'], bool)) and np.array_equal(
        np.asarray(ref['classes'])[valid], np.asarray(cand['classes'])[valid]))
    box_diff = float(np.abs(np.asarray(ref['boxes']) - np.asarray(cand['boxes'])).max())
    pairs = zip(np.asarray(ref['masks'], bool)[valid], np.asarray(cand['masks'], bool)[valid])
    ious = [float(head_fusion.mask_iou(r[None], c[None])[0, 0]) for r, c in pairs
            if r.any() or c.any()]
    result[head] = {'detections_equal': equal, 'detections': int(valid.sum()),
                    'box_diff': box_diff, 'mask_iou': min(ious, default=1.0)}
  return result


def verify(path: str, cfg, model, variables, runtime: str | None = None, seed: int = 0) -> dict:
  """`compare` of the file at `path` (under `runtime`) and the Flax model on random inputs of the
  exported shapes (normal images; flow of a few pixels)."""
  model_file = exported.load(path, runtime)
  rng = np.random.default_rng(seed)
  arrays = [rng.normal(size=spec['shape']).astype(np.float32) for spec in model_file.inputs]
  fn = model_function(cfg, model, variables)
  reference = exported.unflatten(jax.device_get(jax.jit(fn)(*arrays)))
  return compare(reference, model_file(*arrays), tuple(cfg.model.heads))


def format_parity(runtime: str, result: dict, heads) -> str:
  """One line of `verify`'s result."""
  parts = [f'{runtime}: max |diff| / max |activation| {result["relative_diff"]:.2e}']
  for head in heads:
    r = result[head]
    parts.append(f'{head} {r["detections"]} detections '
                 f'{"equal" if r["detections_equal"] else "DIFFER"}, box diff '
                 f'{r["box_diff"]:.1e}, min mask IoU {r["mask_iou"]:.4f}')
  return '; '.join(parts)


# ----------------------------------------------------------------------------- the predictor


class ExportedPredictor(predict.Predictor):
  """`predict.Predictor` over an exported file: the same call, inputs and outputs, no workdir.

  The config inside the file gives the input size, motion mode, heads and class names; frames are
  prepared and detections mapped back by `Predictor`'s own methods. A file exported with batch N
  gets each frame in the first batch slot (the rest zeros).
  """

  def __init__(self, path: str, runtime: str | None = None):
    self.model_file = exported.load(path, runtime)
    cfg = ml_collections.ConfigDict(self.model_file.metadata['config'])
    super().__init__(cfg, None, None, predict_fn=self._run)

  def _run(self, variables, image, motion):
    del variables
    arrays = [image] if motion is None else [image, motion]
    padded = [np.concatenate([a, np.zeros([spec['shape'][0] - len(a)] + list(a.shape[1:]),
                                          a.dtype)])
              for a, spec in zip(arrays, self.model_file.inputs)]
    return self.model_file(*padded)


def load_predictor(workdir: str | None = None, checkpoint: int | None = None,
                   model: str | None = None, runtime: str | None = None,
                   progress: bool = True) -> predict.Predictor:
  """The predictor a command's options name: a training `workdir` (at `checkpoint`, default the
  latest), an exported `model` file (run under `runtime`), or with neither the embedded default
  model (`checkpoints.default_model_workdir`, trained once); UserError for a mixed choice."""
  if model:
    if checkpoint is not None:
      raise UserError('--checkpoint needs --workdir (an exported model has its weights inside)')
    return ExportedPredictor(model, runtime)
  if runtime:
    raise UserError('--runtime needs --model')
  if workdir is None:
    if checkpoint is not None:
      raise UserError('--checkpoint needs --workdir')
    workdir = checkpoints.default_model_workdir(progress)
  with errors.quiet_absl():                      # orbax's "read only" notes
    return predict.Predictor(*checkpoints.load_for_inference(workdir, checkpoint))


def add_model_arguments(parser) -> None:
  """The options `load_predictor` takes (--workdir | --model, --runtime, --checkpoint), for the
  commands that run a trained model on frames (infer, evaluate_video)."""
  source = parser.add_mutually_exclusive_group()
  source.add_argument('--workdir', help='training workdir (config.json, checkpoints); with '
                      'neither --workdir nor --model: the embedded default model, trained once '
                      'into the cache')
  source.add_argument('--model', help='exported model file (.onnx or .stablehlo; imseg_jax.export)')
  parser.add_argument('--runtime', default=None, choices=exported.RUNTIME_NAMES,
                      help='with --model: the runtime (default: xla for .stablehlo, onnxruntime '
                      'for .onnx)')
  parser.add_argument('--checkpoint', type=int, default=None, help='step (default: the latest)')


# ----------------------------------------------------------------------------- command line


def parse_args(argv):
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  source = parser.add_mutually_exclusive_group(required=True)
  source.add_argument('--workdir', help='training workdir (config.json, checkpoints)')
  source.add_argument('--config', help='path/to/config.py[:arg]: random weights (benchmarks)')
  parser.add_argument('--checkpoint', type=int, default=None, help='step (default: the latest)')
  parser.add_argument('--format', required=True, choices=tuple(EXPORTERS))
  parser.add_argument('--size', type=config_lib.parse_size, default=None,
                      help='input HxW (default: the config\'s data.height x data.width)')
  parser.add_argument('--batch', type=int, default=1)
  parser.add_argument('--out', required=True, help='the file: PATH.stablehlo or PATH.onnx')
  parser.add_argument('--platforms', default=','.join(DEFAULT_PLATFORMS),
                      help='stablehlo: platforms to lower for (default: cpu,cuda)')
  parser.add_argument('--opset', type=int, default=ONNX_OPSET, help='onnx: the opset')
  parser.add_argument('--no-verify', action='store_true',
                      help='do not compare the file with the Flax model after writing it')
  args, rest = parser.parse_known_args(argv)
  if args.batch < 1:
    parser.error('--batch must be >= 1')
  if args.config and args.checkpoint is not None:
    parser.error('--checkpoint needs --workdir')
  try:
    args.overrides = config_lib.split_overrides(rest)
  except ValueError as e:
    parser.error(str(e))
  return args


@errors.command
def main(argv=None) -> int:
  args = parse_args(sys.argv[1:] if argv is None else argv)
  if exported.file_format(args.out) != args.format:
    raise UserError(f'--out {args.out}: a {args.format} file ends in '
                    f'.{args.format}')
  if args.workdir:
    not_eval = [o for o in args.overrides if not o.startswith('eval.')]
    if not_eval:
      raise UserError(f'--config.{not_eval[0]}: a workdir\'s model is fixed by its checkpoint; '
                      'only --config.eval.* overrides apply')
    cfg, model, variables = checkpoints.load_for_inference(args.workdir, args.checkpoint)
    source = {'workdir': os.path.abspath(args.workdir), 'checkpoint': args.checkpoint}
  else:
    cfg = config_lib.load_config(args.config)
    source = {'config': args.config, 'weights': 'random init (seed from the config)'}
  config_lib.apply_overrides(cfg, args.overrides)
  height, width = args.size or (cfg.data.height, cfg.data.width)
  cfg = at_size(cfg, height, width)
  if args.workdir is None:
    model = yolact.build_model(cfg.model, len(cfg.data.categories))
    variables = yolact.init_variables(model, jax.random.key(cfg.seed), height, width,
                                      yolact.motion_channels(cfg.model))
  options = ({'platforms': [p for p in args.platforms.split(',') if p]}
             if args.format == 'stablehlo' else {'opset': args.opset})
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  EXPORTERS[args.format](cfg, model, variables, args.batch, args.out, source, **options)
  print(f'wrote {args.out} ({os.path.getsize(args.out) / 2**20:.1f} MiB, {args.format}, '
        f'{args.batch}x{height}x{width})')
  if not args.no_verify:
    for runtime in exported.RUNTIMES[args.format]:
      try:
        result = verify(args.out, cfg, model, variables, runtime)
      except ImportError as e:
        print(f'{runtime}: not installed ({e.name}), not verified')
        continue
      print(format_parity(runtime, result, cfg.model.heads))
  return 0


if __name__ == '__main__':
  sys.exit(main())
