"""Model benchmark: parameters, FLOPs, anchors, output shapes and inference latency of a config.

  python -m imseg_jax.benchmark --config configs/kitti/rgbof_mobilenet_v2.py
  python -m imseg_jax.benchmark --config configs/synthetic/tiny.py:multitask --size 64x96 --json
  python -m imseg_jax.benchmark --exported model.onnx model.stablehlo [--repeats 20]

Parameters exclude the auxiliary segmentation convs (training only, as in the paper's counts).
FLOPs come from XLA's cost analysis of the jitted inference forward (network only). Latency is
the median and minimum over `--repeats` runs after compilation, on randomly initialised weights;
post-processing (Fast NMS and mask crops of every head) and end to end (the compiled network,
then the compiled post-processing) are timed the same way. Optical flow is an input, so its
computation is not included, as in the paper's FPS. `--config.a.b=value` overrides a config key.

  python -m imseg_jax.benchmark --config configs/synthetic/default.py --train --batch 8

`--train` times training instead (`run_train_benchmark`): on one fixed synthetic batch of the
config's shapes (`--size` overrides data.height x data.width), the train-mode forward of the
network, its forward + backward (backward = the difference), the loss of the first task alone and
with its gradient, the optimiser update and the whole jitted train step. `--profile` adds where
the forward + backward spends its time, per model part and layer, from XLA:CPU's per-op trace
(`profile_ops`). `--loop STEPS` adds the real training loop on the config's training data at
`--batch` (`run_loop_benchmark`): the loader's samples/s alone, the loop's images/s, the same
loop on one fixed batch (what the input costs it) and the time `train.num_steps` would take.

  python -m imseg_jax.benchmark --config configs/kitti/rgbof_mobilenet_v2.py --prepare

`--prepare` times the training input preparation instead (`run_prepare_benchmark`): decoding,
augmenting and fixing the shapes of one training sample, masks at the losses' sizes
(`pipeline._prepare`, what each training loader thread does per sample) on a synthetic root of
`--frame-size` frames (default KITTI's 375x1242) made on the fly, to the config's data.height x
data.width (`--size` overrides), single-threaded; it prints samples per second of CPU time (per
core) and of wall time.

`--exported` times files of `python -m imseg_jax.export` under every runtime of their format
(XLA for .stablehlo; onnxruntime and OpenVINO for .onnx) beside the project's own jitted predict
function (`predict.make_predict_fn`, random weights) of the config inside the first file, at its
input size and batch, on the same random inputs, in interleaved rounds (`time_rounds`).
"""

from __future__ import annotations

import argparse
import collections
import functools
import glob
import json
import os
import re
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import cv2
import ml_collections
import numpy as np

from imseg_jax import anchors as anchors_lib
from imseg_jax import config as config_lib
from imseg_jax import errors
from imseg_jax import exported as exported_lib
from imseg_jax import losses
from imseg_jax import masks as mask_lib
from imseg_jax import predict
from imseg_jax import train_state
from imseg_jax import trainer
from imseg_jax.data import datasets
from imseg_jax.data import pipeline
from imseg_jax.data.synthetic import dataset as synthetic
from imseg_jax.models import layers
from imseg_jax.models import yolact


def time_calls(fn, args, repeats: int) -> dict:
  """Median and minimum wall time in ms of `fn(*args)` (one untimed warm-up call first)."""
  jax.block_until_ready(fn(*args))
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append((time.perf_counter() - start) * 1e3)
  return {'median_ms': statistics.median(times), 'min_ms': min(times), 'repeats': repeats}


def time_rounds(calls: dict, repeats: int) -> dict:
  """`time_calls` of several functions in interleaved rounds (one call of each per round, after
  one warm-up call each), so a shared machine's changing load weighs on all of them alike."""
  for fn in calls.values():
    jax.block_until_ready(fn())
  times = {name: [] for name in calls}
  for _ in range(repeats):
    for name, fn in calls.items():
      start = time.perf_counter()
      jax.block_until_ready(fn())
      times[name].append((time.perf_counter() - start) * 1e3)
  return {name: {'median_ms': statistics.median(t), 'min_ms': min(t), 'repeats': repeats}
          for name, t in times.items()}


def run_exported_benchmark(paths: list[str], repeats: int) -> dict:
  """Latency of exported files under each runtime of their format and of the project's XLA predict
  function (random weights) for the config and input shapes of the first file."""
  models = {}
  for path in paths:
    for runtime in exported_lib.RUNTIMES[exported_lib.file_format(path)]:
      models[f'{runtime} ({path})'] = exported_lib.load(path, runtime)
  meta = next(iter(models.values())).metadata
  shapes = [spec['shape'] for spec in meta['inputs']]
  for name, model in models.items():
    if [spec['shape'] for spec in model.inputs] != shapes:
      raise ValueError(f'{name}: inputs {[s["shape"] for s in model.inputs]} differ from the '
                       f'first file\'s {shapes}; benchmark files of one size and batch')
  rng = np.random.default_rng(0)
  arrays = [rng.normal(size=shape).astype(np.float32) for shape in shapes]
  cfg = ml_collections.ConfigDict(meta['config'])
  model = yolact.build_model(cfg.model, len(cfg.data.categories))
  variables = yolact.init_variables(model, jax.random.key(cfg.seed), cfg.data.height,
                                    cfg.data.width, yolact.motion_channels(cfg.model))
  predict_fn = predict.make_predict_fn(model, cfg)
  motion = arrays[1] if len(arrays) > 1 else None
  calls = {'xla (imseg_jax.predict)': lambda: predict_fn(variables, arrays[0], motion)}
  calls.update({name: functools.partial(m, *arrays) for name, m in models.items()})
  device = jax.devices()[0]
  return {'input': shapes, 'device': f'{device.platform}:{device.device_kind}',
          'latency': time_rounds(calls, repeats)}


def format_exported_report(r: dict) -> str:
  """The table of `run_exported_benchmark`'s result, with each runtime's time relative to XLA."""
  base = r['latency']['xla (imseg_jax.predict)']['median_ms']
  width = max(map(len, r['latency']))
  lines = [f'inputs {r["input"]} on {r["device"]}',
           f'{"runtime":{width}}  median ms  min ms  vs XLA']
  for name, t in r['latency'].items():
    lines.append(f'{name:{width}}  {t["median_ms"]:9.1f}  {t["min_ms"]:6.1f}  '
                 f'{t["median_ms"] / base:5.2f}x')
  return '\n'.join(lines)


def param_counts(params) -> dict:
  """Parameters by part (aux segmentation convs excluded): total, trunk and each head."""
  heads = {k: yolact.count_params(params[k]) for k in map(config_lib.head_params_key,
                                                          config_lib.HEADS) if k in params}
  total = yolact.count_params(params)
  return {'total': total, 'trunk': total - sum(heads.values()), **heads,
          'aux': yolact.count_params(params, exclude_aux=False) - total}


def _flops(compiled) -> float | None:
  analysis = compiled.cost_analysis()
  if isinstance(analysis, (list, tuple)):
    analysis = analysis[0] if analysis else None
  return float(analysis['flops']) if analysis and 'flops' in analysis else None


def _jit(fn):
  """`fn` jitted with the model's compiler options (`layers.compiler_options`), as training and
  prediction jit it."""
  return jax.jit(fn, compiler_options=layers.compiler_options())


def run_benchmark(cfg, height: int, width: int, batch: int, repeats: int) -> dict:
  """Every measured number for config `cfg` at input height x width and batch size `batch`."""
  model = yolact.build_model(cfg.model, len(cfg.data.categories))
  channels = yolact.motion_channels(cfg.model)
  variables = yolact.init_variables(model, jax.random.key(cfg.seed), height, width, channels)
  anchors = anchors_lib.make_anchors(cfg.model, height, width)
  image_rng, motion_rng = jax.random.split(jax.random.key(1))
  image = jax.random.normal(image_rng, (batch, height, width, 3), jnp.float32)
  motion = (jax.random.normal(motion_rng, (batch, height, width, channels), jnp.float32)
            if channels else None)

  def network(variables, image, motion):
    return model.apply(variables, image, motion, train=False)

  forward = _jit(network).lower(variables, image, motion).compile()
  out = forward(variables, image, motion)
  post = _jit(functools.partial(predict.detect_heads, anchors=anchors, eval_cfg=cfg.eval,
                                heads=tuple(cfg.model.heads))).lower(out).compile()
  inputs = (variables, image, motion)
  latency = {
      'network': time_calls(forward, inputs, repeats),
      'postprocess': time_calls(post, (out,), repeats),
      'end_to_end': time_calls(lambda *args: post(forward(*args)), inputs, repeats),
  }
  device = jax.devices()[0]
  return {
      'model': {'backbone': cfg.model.backbone, 'width_multiplier': cfg.model.width_multiplier,
                'motion_mode': cfg.model.motion_mode, 'shared_streams': cfg.model.shared_streams,
                'fusion': cfg.model.fusion, 'heads': list(cfg.model.heads)},
      'input': {'batch': batch, 'height': height, 'width': width, 'motion_channels': channels},
      'device': f'{device.platform}:{device.device_kind}',
      'params': param_counts(variables['params']),
      'flops': _flops(forward),
      'anchors': int(anchors.shape[0]),
      'output_shapes': jax.tree.map(lambda x: list(x.shape), out),
      **latency,
      'fps': batch * 1e3 / latency['end_to_end']['median_ms'],
  }


def synthetic_train_batch(cfg, batch: int, seed: int = 0, mask_sizes: dict | None = None) -> dict:
  """A fixed pipeline-like batch of the config's shapes: random normal image (and motion), and
  frame i with i % 4 moving instances (frame 0 has none, so the false-positive term runs too),
  each a random box with a filled ellipse as its mask: at the input size under `masks`, or, as
  the training loader ships them, under each key of `mask_sizes` at its (height, width)."""
  rng = np.random.default_rng(seed)
  height, width, slots = cfg.data.height, cfg.data.width, cfg.data.max_instances
  channels = yolact.motion_channels(cfg.model)
  out = {'image': rng.standard_normal((batch, height, width, 3), np.float32),
         'boxes': np.zeros((batch, slots, 4), np.float32),
         'masks': np.zeros((batch, slots, height, width), np.uint8),
         'classes': np.zeros((batch, slots), np.int32),
         'moving': np.zeros((batch, slots), np.int32),
         'crowd': np.zeros((batch, slots), bool), 'valid': np.zeros((batch, slots), bool)}
  if channels:
    out['motion'] = rng.standard_normal((batch, height, width, channels), np.float32)
  rows, cols = (np.arange(height)[:, None] + 0.5) / height, (np.arange(width)[None] + 0.5) / width
  for f in range(batch):
    for n in range(min(f % 4, slots)):
      low = rng.uniform(0.0, 0.6, 2)
      box = np.concatenate([low, low + rng.uniform(0.1, 0.4, 2)]).clip(0, 1).astype(np.float32)
      centre, half = (box[:2] + box[2:]) / 2, (box[2:] - box[:2]) / 2
      out['masks'][f, n] = (((cols - centre[0]) / half[0]) ** 2 +
                            ((rows - centre[1]) / half[1]) ** 2 <= 1)
      out['boxes'][f, n] = box
      out['classes'][f, n] = 1 + n % len(cfg.data.categories)
      out['moving'][f, n] = 1
      out['valid'][f, n] = True
  if mask_sizes:
    full = out.pop('masks').reshape(batch * slots, height, width)
    for key, size in mask_sizes.items():
      out[key] = np.asarray(mask_lib.image_masks(full, size), np.uint8).reshape(batch, slots, *size)
  return out


def _op_sources(hlo_text: str) -> dict[str, str]:
  """{instruction name: the `op_name` of the JAX code that emitted it} for every instruction of
  an optimised HLO module's text that runs as an op of its own: those of the entry computation
  and of the loop bodies and branches it runs (the depthwise kernel gradients' row loops), a
  fusion taking its fused root's (XLA-made instructions, like the kernel gradients of dense
  convolutions, have none: ''). Control flow (while, conditional, call) is left out: its trace
  event spans the ops of its body, which count themselves."""
  roots, insts, fused, current = {}, {}, set(), None
  for line in hlo_text.splitlines():
    header = re.match(r'(?:ENTRY )?%([\w.\-]+) ', line)
    if header and not line.startswith(' '):
      current = header.group(1)
      continue
    inst = re.match(r'\s+(ROOT )?%([\w.\-]+) = ', line)
    if not inst:
      continue
    name = re.search(r'op_name="([^"]*)"', line)
    name = name.group(1) if name else ''
    called = re.search(r' fusion\(.*calls=%([\w.\-]+)', line)
    if called:
      fused.add(called.group(1))
    if inst.group(1):
      roots[current] = name
    if not re.search(r' (while|conditional|call)\(', line):
      insts[inst.group(2)] = (current, called.group(1) if called else None, name)
  # Fused computations come before their callers in the text, so they are dropped at the end.
  return {inst: roots.get(called, '') if called else name
          for inst, (computation, called, name) in insts.items() if computation not in fused}


def _op_part(op_name: str) -> tuple[str, str, str]:
  """(direction, model part, layer) of an op from its `op_name`: 'backward' for ops of the
  transposed (reverse-mode) computation; the part is the first module below the model (e.g.
  'motion_backbone'), the layer the last one or two ('depthwise/bn'), without stage indices;
  direction '?' for ops XLA made without a source (e.g. dense convolutions' kernel gradients)."""
  if not op_name:
    return '?', '(no source)', ''
  direction = 'backward' if 'transpose(' in op_name else 'forward'
  path = op_name.split('/')
  model = [i for i, p in enumerate(path) if 'Yolact' in p]
  modules = []
  for p in path[model[-1] + 1:-1] if model else []:
    if '(' in p or p in ('while', 'body', 'cond', 'closed_call'):  # transforms, loops
      break
    modules.append(p)
  if not modules:
    return direction, '(outside the modules)', ''
  layer = [m for m in modules[1:] if not re.fullmatch(r'(stage|block|layer)\d+(_\d+)?', m)]
  return direction, modules[0], '/'.join(layer[-2:])


def profile_ops(fn, args, repeats: int) -> dict:
  """Where jitted `fn(*args)` spends its time on XLA:CPU: every op's trace-event time, summed over
  the threads that ran it (an op split over cores counts each core's share; a thread waiting
  inside an op counts too, so it is not pure CPU work), over `repeats` profiled calls, per call,
  by (direction, model part, layer) of `_op_part`.

  The ops are traced with `jax.profiler` on an executable compiled with XLA:CPU's per-op trace
  events on; their sources come from the HLO's metadata (`_op_sources`).
  """
  if jax.default_backend() != 'cpu':
    raise errors.UserError('--profile reads XLA:CPU\'s per-op trace events; on '
                           f'{jax.default_backend()} profile with jax.profiler and TensorBoard')
  compiled = fn.lower(*args).compile(compiler_options={**(layers.compiler_options() or {}),
                                                       'xla_cpu_enable_xprof_traceme': True})
  jax.block_until_ready(compiled(*args))
  with tempfile.TemporaryDirectory() as trace_dir:
    jax.profiler.start_trace(trace_dir)
    start = time.perf_counter()
    for _ in range(repeats):
      jax.block_until_ready(compiled(*args))
    wall_ms = (time.perf_counter() - start) * 1e3 / repeats
    jax.profiler.stop_trace()
    trace = glob.glob(os.path.join(trace_dir, '**', '*.xplane.pb'), recursive=True)
    data = jax.profiler.ProfileData.from_file(trace[0])
  sources = _op_sources(compiled.as_text())
  ms = collections.Counter()
  for plane in data.planes:
    for line in plane.lines:
      for event in line.events:
        if event.name in sources:
          ms[_op_part(sources[event.name])] += event.duration_ns / 1e6 / repeats
  rows = [{'direction': d, 'part': p, 'layer': l, 'thread_ms': t} for (d, p, l), t in ms.items()]
  return {'rows': sorted(rows, key=lambda r: -r['thread_ms']),
          'total_thread_ms': sum(ms.values()), 'wall_ms': wall_ms, 'repeats': repeats}


def format_profile_report(profile: dict, top: int = 20) -> str:
  """Per model part: forward and backward ms (summed over threads) and their ratio; then the
  `top` layers."""
  parts = collections.defaultdict(collections.Counter)
  for r in profile['rows']:
    parts[r['part']][r['direction']] += r['thread_ms']
  total = profile['total_thread_ms']
  lines = [f'forward + backward by model part (ms per call, summed over threads; '
           f'{total:.1f} in all, in {profile["wall_ms"]:.1f} ms of wall time per traced call; '
           '"?": ops without a source, forward or backward):',
           f'  {"part":<22}{"forward":>9}{"backward":>10}{"ratio":>7}{"share":>7}']
  for part, t in sorted(parts.items(), key=lambda kv: -kv[1].total()):
    fwd, bwd = (f'{t[k]:.1f}' if k in t else '-' for k in ('forward', 'backward'))
    if '?' in t:
      fwd = f'? {t["?"]:.1f}'
    ratio = f'{t["backward"] / t["forward"]:.2f}' if t['forward'] else '-'
    lines.append(f'  {part:<22}{fwd:>9}{bwd:>10}{ratio:>7}{100 * t.total() / total:6.1f}%')
  lines.append(f'largest {top} (direction, part, layer):')
  for r in profile['rows'][:top]:
    lines.append(f'  {r["thread_ms"]:7.1f} ms  {r["direction"]:<9}{r["part"]:<22}{r["layer"]}')
  return '\n'.join(lines)


def train_parts(cfg, batch: int) -> tuple[str, dict]:
  """The parts of config `cfg`'s train step that `run_train_benchmark` times, on one fixed batch
  of `batch` frames (`synthetic_train_batch`, masks at the losses' sizes as the training loader
  ships them), first task of the schedule: (task, {name: (function, arguments)}), unjitted.

  forward: the network in train mode (batch statistics updated when BatchNorm is trainable);
  forward_backward: the network's VJP of a fixed cotangent w.r.t. the trained parameters (no loss);
  loss: `losses.head_loss` on fixed network outputs; loss_grad: its value and gradient w.r.t.
  those outputs; optimizer: the update of the trained parts from fixed gradients (as in
  `trainer.train_step`); optimizer_call: a function of the optimizer's arguments that returns
  arrays of its results' structure without computing (the parameters and optimiser states
  passed through), the cost of calling a jitted function with that many arrays, which the step
  pays once for the whole state; step: `trainer.train_step` itself. Every part takes the state, the
  batch and the cotangent as arguments, as the step does: as compile-time constants XLA folds
  what depends on them alone (the loss's anchor matching) out of the timed part.
  """
  setup = train_state.make_setup(cfg)
  task = trainer.task_schedule(cfg)[0]
  trained = ('trunk', config_lib.head_params_key(task))
  state = train_state.init_state(setup, jax.random.key(cfg.seed), load_pretrained=False)
  data = jax.device_put(synthetic_train_batch(
      cfg, batch, mask_sizes=losses.mask_sizes(cfg.model, cfg.data.height, cfg.data.width)))
  mutable = [] if cfg.model.frozen_bn else ['batch_stats']
  rng = jax.random.key(1)

  def network(trained_params, state, data):
    params = train_state.merge_params({**state.params, **trained_params})
    outputs, _ = setup.model.apply({'params': params, 'batch_stats': state.batch_stats},
                                   data['image'], data.get('motion'), train=True, mutable=mutable)
    return {'prototypes': outputs['prototypes'], **outputs[task]}

  def forward_backward(trained_params, state, data, cotangent):
    return jax.vjp(lambda p: network(p, state, data), trained_params)[1](cotangent)

  def loss(outputs, data, rng):
    head_out = {k: v for k, v in outputs.items() if k != 'prototypes'}
    return losses.head_loss(head_out, outputs['prototypes'], losses.task_targets(data, task),
                            setup.anchors, cfg.loss, rng)

  def optimizer(grads, state):
    return trainer.update_parts(setup, state, grads, trained)

  def optimizer_call(grads, state):
    return dict(state.params), dict(state.opt_state), jnp.zeros((), jnp.float32)

  trained_params = {k: state.params[k] for k in trained}
  network_args = (trained_params, state, data)
  outputs = _jit(network)(*network_args)
  cotangent = jax.tree.map(lambda x: jnp.cos(jnp.arange(x.size, dtype=x.dtype)).reshape(x.shape),
                           outputs)
  backward_args = (*network_args, cotangent)
  grads = _jit(forward_backward)(*backward_args)[0]
  return task, {
      'forward': (network, network_args),
      'forward_backward': (forward_backward, backward_args),
      'loss': (loss, (outputs, data, rng)),
      'loss_grad': (jax.value_and_grad(loss, has_aux=True), (outputs, data, rng)),
      'optimizer': (optimizer, (grads, state)),
      'optimizer_call': (optimizer_call, (grads, state)),
      'step': (functools.partial(trainer.train_step, setup, task=task), (state, data, rng)),
  }


def run_train_benchmark(cfg, batch: int, repeats: int, profile: bool = False) -> dict:
  """Training times in ms (median and min over `repeats`) of the jitted `train_parts` of config
  `cfg` at batch `batch`, timed in interleaved rounds (`time_rounds`: on a shared machine a part
  timed alone can meet another load than the step it is compared with); backward is
  forward_backward minus forward. With `profile`, also `profile_ops` of forward_backward (key
  'profile').
  """
  task, parts = train_parts(cfg, batch)
  jitted = {name: (_jit(fn), args) for name, (fn, args) in parts.items()}
  times = time_rounds({name: functools.partial(fn, *args) for name, (fn, args) in jitted.items()},
                      repeats)
  ms = {k: v['median_ms'] for k, v in times.items()}
  ms['backward'] = ms['forward_backward'] - ms['forward']
  device = jax.devices()[0]
  extra = {'profile': profile_ops(*jitted['forward_backward'], repeats)
           } if profile else {}
  return {
      'task': task,
      'input': {'batch': batch, 'height': cfg.data.height, 'width': cfg.data.width,
                'motion_channels': yolact.motion_channels(cfg.model)},
      'device': f'{device.platform}:{device.device_kind}',
      'times': times,
      'median_ms': ms,
      'backward_over_forward': ms['backward'] / ms['forward'],
      'loss_optimizer_share': (ms['loss_grad'] + ms['optimizer']) / ms['step'],
      'loss_optimizer_share_beyond_call': (
          ms['loss_grad'] + ms['optimizer'] - ms['optimizer_call']) / ms['step'],
      'images_per_s': batch * 1e3 / ms['step'],
      **extra,
  }


def run_loop_benchmark(cfg, steps: int, block: int = 5) -> dict:
  """Rates of the real training loop on the config's training data (`datasets.resolve_datasets`:
  a synthetic set is read from its cache or generated first; a data set on disk must be there).

  loader: samples/s of the training iterators alone (`trainer.make_train_iterators`, with their
  reading threads and prefetch): `steps` batches of the task schedule, timed from the iterators'
  creation, so no batch is read before the clock starts.
  loop: images/s of `steps` steps as `trainer.train_and_evaluate` runs them (the jitted, donated
  step of `trainer.Runner` on the batches of `trainer.DeviceBatches`, metrics read every step),
  after one cycle of the task schedule to warm up (the compiles). fixed: the same steps on one
  fixed batch per task, so the loader's threads have nothing to do: the loop without the cost of
  its input.
  The two alternate in blocks of `block` steps, so a shared machine's changing load weighs on
  both alike. loader_share: the share of the loop's time that the input costs it.
  """
  cfg = datasets.resolve_datasets(cfg)          # a progress bar while a set is generated
  setup = train_state.make_setup(cfg)
  runner = trainer.Runner(setup)
  cycle = runner.cycle
  batch = int(cfg.train.batch_size)
  local = trainer.local_batch_size(batch)
  start = time.perf_counter()                 # before any batch can be read ahead
  iterators = trainer.make_train_iterators(cfg)
  for s in range(steps):
    next(iterators[cycle[s % len(cycle)]])
  loader_s = time.perf_counter() - start
  for iterator in iterators.values():
    iterator.close()

  iterators = trainer.make_train_iterators(cfg)
  fixed = {task: runner.shard_batch(trainer.model_batch(next(iterators[task])))
           for task in set(cycle)}
  state = runner.replicate(train_state.init_state(setup, jax.random.key(cfg.seed),
                                                  load_pretrained=False))
  warm = len(cycle)
  batches = trainer.DeviceBatches(runner, iterators, 0, int(cfg.train.prefetch), warm + steps)
  for step in range(warm):
    _, state, metrics = runner.step_at(state, batches, step)
    jax.device_get(metrics)
  times = {'loop': [], 'fixed': []}
  while len(times['fixed']) < steps:
    for kind, done in times.items():
      for _ in range(min(block, steps - len(done))):
        begin = time.perf_counter()
        if kind == 'loop':
          _, state, metrics = runner.step_at(state, batches, warm + len(done))
        else:
          task = cycle[len(done) % len(cycle)]
          rng = jax.random.fold_in(state.rng, len(done))
          state, metrics = runner.step(state, fixed[task], rng, task)
        jax.device_get(metrics)
        done.append(time.perf_counter() - begin)
  for iterator in iterators.values():
    iterator.close()
  rates = {kind: batch * len(t) / sum(t) for kind, t in times.items()}
  return {
      'steps': steps, 'batch': batch, 'tasks': cycle,
      'loader_samples_per_s': steps * local / loader_s,
      'loop_images_per_s': rates['loop'], 'fixed_images_per_s': rates['fixed'],
      'loop_step_ms': 1e3 * statistics.median(times['loop']),
      'fixed_step_ms': 1e3 * statistics.median(times['fixed']),
      'loader_share': 1 - rates['loop'] / rates['fixed'],
      'train_minutes': int(cfg.train.num_steps) * batch / rates['loop'] / 60,
  }


def format_train_report(spec: str, r: dict) -> str:
  """The human-readable table of `run_train_benchmark`'s result."""
  i, ms = r['input'], r['median_ms']
  lines = [f'config            {spec} (task {r["task"]})',
           f'input             {i["batch"]} x {i["height"]} x {i["width"]} (motion channels '
           f'{i["motion_channels"]}) on {r["device"]}']
  for key in ('forward', 'forward_backward', 'backward', 'loss', 'loss_grad', 'optimizer',
              'optimizer_call', 'step'):
    extra = f', min {r["times"][key]["min_ms"]:.1f} ms' if key in r['times'] else ''
    lines.append(f'{key:<17} median {ms[key]:.1f} ms{extra}')
  lines += [f'backward/forward  {r["backward_over_forward"]:.2f}',
            f'loss+optimizer    {100 * r["loss_optimizer_share"]:.1f}% of the step '
            f'({100 * r["loss_optimizer_share_beyond_call"]:.1f}% beyond optimizer_call)',
            f'throughput        {r["images_per_s"]:.1f} images/s (batch / step median)']
  if 'profile' in r:
    lines.append(format_profile_report(r['profile']))
  if 'loop' in r:
    lines.append(format_loop_report(r['loop']))
  return '\n'.join(lines)


def format_loop_report(r: dict) -> str:
  """The human-readable lines of `run_loop_benchmark`'s result."""
  return '\n'.join([
      f'training loop     {r["steps"]} steps at batch {r["batch"]} on the training data '
      f'(tasks {", ".join(sorted(set(r["tasks"])))})',
      f'loader            {r["loader_samples_per_s"]:.1f} samples/s (the training iterators '
      'alone)',
      f'loop              {r["loop_images_per_s"]:.1f} images/s (step median '
      f'{r["loop_step_ms"]:.1f} ms)',
      f'loop, one batch   {r["fixed_images_per_s"]:.1f} images/s (step median '
      f'{r["fixed_step_ms"]:.1f} ms): no input to prepare',
      f'input cost        {100 * r["loader_share"]:.1f}% of the loop\'s time',
      f'train.num_steps   {r["train_minutes"]:.1f} min at the loop\'s rate'])


KITTI_HW = (375, 1242)


def run_prepare_benchmark(cfg, frame_hw: tuple[int, int], frames: int, repeats: int) -> dict:
  """Rate of `pipeline._prepare` on training samples of config `cfg` (its motion mode, data and
  augmentation settings): `frames` synthetic frames of `frame_hw` (a root written to a temporary
  folder), each prepared `repeats` times at successive stream positions (so with new
  augmentation draws) after one untimed pass. OpenCV runs on one thread, so CPU time is one
  core's; `per_core_samples_per_s` is samples per CPU second of this process. With
  `data.frame_cache` set, the untimed pass fills it and the timed ones read the decoded frames
  back: the rate from a training run's second epoch on.
  """
  threads = cv2.getNumThreads()
  cv2.setNumThreads(1)
  mode = cfg.model.motion_mode
  try:
    with tempfile.TemporaryDirectory() as tmp:
      root = os.path.join(tmp, 'root')
      synthetic.generate(root, frames, 1, *frame_hw, seed=cfg.seed, workers=1, progress=False)
      source = pipeline.open_mode_source(root, 'train', cfg.data, mode)
      prepare = functools.partial(pipeline._prepare, source=source, data_cfg=cfg.data,
                                  motion_mode=mode, train=True, seed=cfg.seed,
                                  epoch_length=frames,
                                  mask_sizes=losses.mask_sizes(cfg.model, cfg.data.height,
                                                               cfg.data.width))
      for position in range(frames):
        prepare(position, position)
      count = frames * repeats
      cpu, wall = time.process_time(), time.perf_counter()
      for position in range(frames, frames + count):
        prepare(position, position % frames)
      cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
  finally:
    cv2.setNumThreads(threads)
  return {'motion_mode': mode, 'frame': list(frame_hw), 'frame_cache': cfg.data.frame_cache,
          'output': [cfg.data.height, cfg.data.width], 'samples': count, 'cpu_s': cpu,
          'wall_s': wall, 'per_core_samples_per_s': count / cpu,
          'wall_samples_per_s': count / wall}


def format_prepare_report(spec: str, r: dict) -> str:
  """The human-readable lines of `run_prepare_benchmark`'s result."""
  (fh, fw), (oh, ow) = r['frame'], r['output']
  return '\n'.join([
      f'config            {spec} ({r["motion_mode"]}, training augmentation)',
      f'prepare           {r["samples"]} samples of {fh}x{fw} frames to {oh}x{ow} '
      f'(decode, augment, fixed shapes), one thread',
      f'frame cache       {r["frame_cache"] or "none (data.frame_cache unset)"}',
      f'per core          {r["per_core_samples_per_s"]:.1f} samples/s '
      f'({1e3 * r["cpu_s"] / r["samples"]:.1f} ms CPU per sample)',
      f'wall              {r["wall_samples_per_s"]:.1f} samples/s'])


def _flatten_shapes(tree, prefix='') -> list[str]:
  if isinstance(tree, dict):
    return [s for k in sorted(tree) for s in _flatten_shapes(tree[k], f'{prefix}{k}.')]
  return [f'{prefix[:-1]} {tree}']


def format_report(spec: str, r: dict) -> str:
  """The human-readable table of `run_benchmark`'s result."""
  m, p, i = r['model'], r['params'], r['input']
  heads = ', '.join(f'{k} {v / 1e6:.3f}M' for k, v in p.items() if k.endswith('_head'))

  def timing(t):
    return f'median {t["median_ms"]:.1f} ms, min {t["min_ms"]:.1f} ms'

  flops = 'n/a' if r['flops'] is None else f'{r["flops"] / 1e9:.2f} GFLOP per batch'
  lines = [
      f'config       {spec}',
      f'model        {m["backbone"]} x{m["width_multiplier"]} {m["motion_mode"]}'
      f'{" WS" if m["shared_streams"] else ""} fusion={m["fusion"]} heads={",".join(m["heads"])}',
      f'input        {i["batch"]} x {i["height"]} x {i["width"]} (motion channels '
      f'{i["motion_channels"]}) on {r["device"]}',
      f'params       {p["total"] / 1e6:.3f}M (trunk {p["trunk"] / 1e6:.3f}M, {heads}; '
      f'aux segmentation convs {p["aux"]} not counted)',
      f'FLOPs        {flops}',
      f'anchors      {r["anchors"]}',
      *(f'output       {s}' for s in _flatten_shapes(r['output_shapes'])),
      f'network      {timing(r["network"])} ({r["network"]["repeats"]} runs)',
      f'postprocess  {timing(r["postprocess"])}',
      f'end-to-end   {timing(r["end_to_end"])}, {r["fps"]:.2f} FPS',
  ]
  return '\n'.join(lines)


@errors.command
def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  source = parser.add_mutually_exclusive_group(required=True)
  source.add_argument('--config', help='path/to/config.py[:arg]')
  source.add_argument('--exported', nargs='+', metavar='PATH',
                      help='files of imseg_jax.export: time them under each runtime beside XLA')
  parser.add_argument('--size', type=config_lib.parse_size, default=None,
                      help='input HxW (default: the config\'s data.height x data.width)')
  parser.add_argument('--batch', type=int, default=1)
  parser.add_argument('--repeats', type=int, default=10)
  parser.add_argument('--json', action='store_true', help='print one JSON object')
  parser.add_argument('--train', action='store_true',
                      help='time the train step and its parts (`run_train_benchmark`) instead')
  parser.add_argument('--profile', action='store_true',
                      help='--train: also where the forward + backward spends its time, per '
                           'model part and layer (XLA:CPU)')
  parser.add_argument('--loop', type=int, default=0, metavar='STEPS',
                      help='--train: also time STEPS steps of the real training loop on the '
                           'config\'s training data, at --batch (`run_loop_benchmark`)')
  parser.add_argument('--prepare', action='store_true',
                      help='time the training input preparation (`run_prepare_benchmark`) instead')
  parser.add_argument('--frame-size', type=config_lib.parse_size, default=KITTI_HW,
                      help='--prepare: the synthetic frames\' HxW (default 375x1242, KITTI)')
  parser.add_argument('--frames', type=int, default=8,
                      help='--prepare: synthetic frames, each prepared --repeats times')
  args, rest = parser.parse_known_args(argv)
  if args.batch < 1 or args.repeats < 1 or args.frames < 1:
    parser.error('--batch, --repeats and --frames must be >= 1')
  if args.train and args.prepare:
    parser.error('--train and --prepare time different things; choose one')
  if args.profile and not args.train:
    parser.error('--profile profiles the training forward + backward: add --train')
  if args.loop < 0 or args.loop and not args.train:
    parser.error('--loop STEPS (>= 1) times the training loop: add --train')
  try:
    overrides = config_lib.split_overrides(rest)
  except ValueError as e:
    parser.error(str(e))
  if args.exported:
    if overrides or args.size or args.batch != 1 or args.train or args.prepare:
      parser.error('--exported takes the size, batch and config inside the files (no --train '
                   'or --prepare)')
    result = run_exported_benchmark(args.exported, args.repeats)
    print(json.dumps(result) if args.json else format_exported_report(result))
    return 0
  cfg = config_lib.load_config(args.config)
  config_lib.apply_overrides(cfg, overrides)
  if (args.train or args.prepare) and args.size:
    with cfg.unlocked():
      cfg.data.height, cfg.data.width = args.size
  if args.prepare:
    result = run_prepare_benchmark(cfg, args.frame_size, args.frames, args.repeats)
    print(json.dumps({'config': args.config, **result}) if args.json
          else format_prepare_report(args.config, result))
    return 0
  if args.train:
    result = run_train_benchmark(cfg, args.batch, args.repeats, args.profile)
    if args.loop:
      with cfg.unlocked():
        cfg.train.batch_size = args.batch
      result['loop'] = run_loop_benchmark(cfg, args.loop)
    print(json.dumps({'config': args.config, **result}) if args.json
          else format_train_report(args.config, result))
    return 0
  height, width = args.size or (cfg.data.height, cfg.data.width)
  result = run_benchmark(cfg, height, width, args.batch, args.repeats)
  if args.json:
    print(json.dumps({'config': args.config, **result}))
  else:
    print(format_report(args.config, result))
  return 0


if __name__ == '__main__':
  sys.exit(main())
