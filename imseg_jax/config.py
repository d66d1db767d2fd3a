"""Experiment configuration: the base ConfigDict, config-file loading and command-line overrides.

Every experiment file under `configs/` defines `get_config(arg=None)` that starts from
`base_config()` and changes what the experiment changes, so every key below always exists and a
mistyped override fails with the list of valid keys.
"""

from __future__ import annotations

import argparse
import ast
import ctypes
import importlib.metadata
import importlib.util
import os
import pkgutil
import sys

import ml_collections
import numpy as np

CATEGORIES = ('car', 'van', 'truck', 'pedestrian', 'cyclist')
HEADS = ('motion', 'semantic')             # the model's heads; `model.heads` lists a subset
DTYPES = ('float32', 'bfloat16')           # `model.dtype`: what the network computes in
CROP_IOU_RULES = ('yolact', 'ssd')         # `data.augment.crop_iou_rule` (data/augment.py)


def is_int(value) -> bool:
  """An integer (NumPy's too), not a bool: what every count in a config, option or file must be."""
  return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def cache_dir() -> str:
  """Where the project caches what it makes: $IMSEG_JAX_CACHE or ~/.cache/imseg_jax (the
  generated synthetic data sets, compiled XLA programs)."""
  return os.environ.get('IMSEG_JAX_CACHE', os.path.join(os.path.expanduser('~'), '.cache',
                                                        'imseg_jax'))


def enable_compilation_cache() -> None:
  """Makes JAX keep the programs it compiles in `cache_dir()/xla` unless a compilation cache is
  already chosen (JAX_COMPILATION_CACHE_DIR), so running a command again skips its compiles
  (minutes on a CPU for the KITTI configs). Works before or after jax is imported."""
  path = os.path.join(cache_dir(), 'xla')
  if 'jax' not in sys.modules:
    os.environ.setdefault('JAX_COMPILATION_CACHE_DIR', path)
    return
  import jax  # pylint: disable=import-outside-toplevel  (already imported: no cost)
  if not jax.config.jax_compilation_cache_dir:
    jax.config.update('jax_compilation_cache_dir', path)


# glibc mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4


def reuse_host_memory() -> bool:
  """On a CPU-only run, makes glibc's malloc keep freed memory for reuse instead of giving it back
  to the system, so a jitted step does not page its temporary buffer in again on every call.
  Returns whether it applied: not where the C library is not glibc, an accelerator may run the
  computations (`_cpu_only`), or IMSEG_JAX_REUSE_MEMORY is 0.

  XLA:CPU allocates each executable's temporary buffer (about 250 MB for the default's train
  step) in the thread that runs it and frees it after. glibc serves a block that large with a
  fresh mmap and unmaps it on free, so every step faulted 60,000 zeroed pages in: about a
  quarter of the step's time on the 2-core Xeon. So this turns mmap off and trimming off, and
  turns JAX's asynchronous CPU dispatch off (`jax_cpu_enable_async_dispatch`): a program then runs
  from the calling thread, whose main heap grows for such a block and keeps it. A worker thread's
  heap cannot (glibc caps those at 64 MB and maps larger blocks whatever M_MMAP_MAX says); making
  every thread share the main heap (M_ARENA_MAX 1) also worked, but after a compile in the same
  process, whose freed memory then lies in that one heap, every step took twice as long.

  What the process freed stays with it, which added little to the peak resident size of the
  default's train step (2.35 GB against 2.39 without this, after a compile). It must run before
  the JAX backend starts; later it changes little.
  """
  if os.environ.get('IMSEG_JAX_REUSE_MEMORY', '1') == '0' or not _cpu_only():
    return False
  try:
    libc = ctypes.CDLL(None)
    libc.gnu_get_libc_version  # pylint: disable=pointless-statement  (glibc only)
  except (OSError, AttributeError):
    return False
  settings = ((_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, 2 ** 31 - 1))
  if not all(libc.mallopt(param, value) == 1 for param, value in settings):
    return False
  import jax  # pylint: disable=import-outside-toplevel  (starts no backend)
  jax.config.update('jax_cpu_enable_async_dispatch', False)   # read when the CPU client starts
  return True


def _cpu_only() -> bool:
  """Whether JAX can only run on the CPU, found without starting a backend: JAX_PLATFORMS is
  'cpu', or it is unset and no accelerator plugin (a `jax_plugins` module or entry point, such as
  the CUDA plugin, or libtpu) is installed."""
  platforms = os.environ.get('JAX_PLATFORMS', '')
  if platforms:
    return platforms == 'cpu'
  if importlib.util.find_spec('libtpu') is not None:
    return False
  if importlib.util.find_spec('jax_plugins') is not None:
    import jax_plugins  # pylint: disable=import-outside-toplevel  (a namespace package)
    if any(pkgutil.iter_modules(jax_plugins.__path__)):
      return False
  return not importlib.metadata.entry_points(group='jax_plugins')


def head_params_key(head: str) -> str:
  """The top-level parameter entry of a head: 'motion' -> 'motion_head'."""
  if head not in HEADS:
    raise ValueError(f'unknown head {head!r}; valid: {HEADS}')
  return f'{head}_head'


def base_config() -> ml_collections.ConfigDict:
  """Every key of an experiment with its default (the paper's YOLACT settings at 550x550)."""
  c = ml_collections.ConfigDict()
  c.seed = 0

  # Data. `datasets` maps a name to a canonical root; tasks name the dataset they train on.
  c.data = ml_collections.ConfigDict()
  c.data.height = 550
  c.data.width = 550
  c.data.categories = CATEGORIES           # semantic labels 1..C follow this order (by name)
  c.data.flow_scale = 8.0                  # model sees flow (px at input resolution) / flow_scale
  c.data.max_instances = 32                # instances padded/truncated to this per frame
  # 'file' (flow_file_name) or a compute method, e.g. 'dis-medium'
  c.data.flow_source = 'file'
  # Grain worker processes: -1 auto (none on a CPU-only run, else half the cores up to 8), 0
  # in-process, or a count.
  c.data.num_workers = -1
  # Folder keeping decoded frames (3 bytes a pixel) so later epochs skip the PNG/JPEG decode;
  # '' decodes every time. Keyed by the files' contents: never stale, deletable at any time.
  c.data.frame_cache = ''
  c.data.augment = ml_collections.ConfigDict()
  c.data.augment.enabled = True
  c.data.augment.photometric_prob = 0.5    # each photometric change (RGB only) with this chance
  c.data.augment.expand_prob = 0.5
  c.data.augment.expand_max_ratio = 4.0
  c.data.augment.crop_prob = 1.0           # SSD random crop tried (YOLACT: always)
  c.data.augment.crop_iou_rule = 'yolact'  # 'yolact': its inert IoU check | 'ssd': min IoU applies
  c.data.augment.mirror_prob = 0.5
  c.data.augment.min_box_px = 4 / 550      # drop boxes not wider and taller (input px; YOLACT's)
  # Zoom of the whole sample by s, log-uniform in scale_range, with probability scale_prob, after
  # expand and before the crop: s > 1 shows a 1/s window of it, s < 1 puts it in a mean-colour
  # canvas 1/s its size. Not YOLACT's; off by default (prob 0 draws nothing: the same samples).
  c.data.augment.scale_range = (1.0, 1.0)  # (lo, hi), 0 < lo <= hi
  c.data.augment.scale_prob = 0.0
  # Flow degradation (motion input 'rgb_of'; not YOLACT's): with probability flow_blur_prob a
  # training sample's final flow (resized, with its pasted movers) is smoothed by a Gaussian of
  # sigma uniform in flow_blur_sigma (output px) and gets per-pixel Gaussian noise of std uniform
  # in [0, flow_noise] px, as estimated flow (DIS) smooths small movers into their surroundings
  # and is noisy where the frame lacks texture.
  # Off by default (prob 0 draws nothing: the same samples).
  c.data.augment.flow_blur_prob = 0.0
  c.data.augment.flow_blur_sigma = (0.5, 2.0)  # (lo, hi), 0 < lo <= hi
  c.data.augment.flow_noise = 0.3
  # Frame-rate change (motion input 'rgb_of'; not YOLACT's): with probability flow_speed_prob the
  # whole flow is multiplied by v, log-uniform in flow_speed_range: the same scene filmed at 1/v
  # times the frame rate, so movers (and the camera) move v times as far per frame. Off by
  # default (prob 0 draws nothing: the same samples).
  c.data.augment.flow_speed_range = (1.0, 1.0)  # (lo, hi), 0 < lo <= hi
  c.data.augment.flow_speed_prob = 0.0
  # Camouflaged movers (motion input 'rgb_of'; not YOLACT's; data/paste.py): with probability
  # paste_prob, 1..paste_max patches of the frame's own pixels pasted elsewhere in it move at a
  # speed log-uniform in paste_speed (output px per frame) and are labelled moving, and
  # 0..paste_max decoys drawn the same way keep the flow under them: only motion tells them
  # apart. Off by default (prob 0 draws nothing: the same samples).
  c.data.augment.paste_prob = 0.0
  c.data.augment.paste_max = 2
  c.data.augment.paste_speed = (1.0, 6.0)  # (lo, hi), 0 < lo <= hi
  c.datasets = ml_collections.ConfigDict()
  c.datasets.main = ml_collections.ConfigDict()
  c.datasets.main.root = ''                # '' = generate the synthetic set into the cache dir
  c.datasets.main.train_split = 'train'
  c.datasets.main.val_split = 'val'
  c.datasets.main.synthetic = ml_collections.ConfigDict()
  c.datasets.main.synthetic.num_train = 1000
  c.datasets.main.synthetic.num_val = 200
  c.datasets.main.synthetic.height = 256
  c.datasets.main.synthetic.width = 256
  c.datasets.main.synthetic.seed = 0
  c.datasets.main.synthetic.negative_fraction = 0.2
  c.datasets.main.synthetic.min_separation = 1.0   # px at 256 px width: how visibly movers move
  # Flow files: 'exact' (the renderer's) or a method infer computes flow with on real frames
  # ('dis-medium', infer's default, 'dis-fast', ...), run on the rendered (frame, previous) pair.
  c.datasets.main.synthetic.flow = 'exact'
  # 0..1: scenes closer to real footage (fixed/pole/slow cameras, articulated walkers in groups,
  # sensor noise, blur, gain change, vignetting, JPEG); 0 = the original scenes (docs/datasets.md).
  c.datasets.main.synthetic.realism = 0.0

  # Model.
  c.model = ml_collections.ConfigDict()
  # resnet50 | resnet101 | mobilenet_v2 | shufflenet_v2 | efficientnet_b0..b3
  c.model.backbone = 'resnet101'
  c.model.width_multiplier = 1.0           # backbone width (1.0 = the published network)
  c.model.depth_multiplier = 1.0           # backbone blocks per stage x this (rounded up)
  # 'rgb' (RGB-only) | 'rgb_rgb' (frame + paired frame) | 'rgb_of'
  c.model.motion_mode = 'rgb_of'
  c.model.shared_streams = False           # WS: both inputs through one backbone and FPN
  # 'sum_fpn' | 'concat_fpn' | 'sum_features' | 'concat_features'
  c.model.fusion = 'sum_fpn'
  # 'planar': the flow stream sees the flow minus the camera's motion
  c.model.ego_motion = 'none'
  c.model.heads = ('motion',)              # subset of HEADS, in training order
  c.model.fpn_channels = 256
  c.model.num_prototypes = 32
  c.model.protonet_channels = 256
  c.model.protonet_upsample = 2            # prototypes at 2x P3 (YOLACT, stride 4) or 4x (stride 2)
  c.model.head_channels = 256
  c.model.segm_aux = True                  # semantic-segmentation auxiliary conv on P3 (training)
  c.model.frozen_bn = True                 # BatchNorm keeps its pretrained statistics and affine
  c.model.freeze_stages = 0                # backbone stages (from the stem) excluded from training
  c.model.drop_path_rate = 0.0             # EfficientNet stochastic depth (torchvision: 0.2)
  # 'slices' (XLA:CPU: shifted slices, 1x1 matmuls) | 'xla' | 'auto'
  c.model.layer_impl = 'auto'
  # 'float32' | 'bfloat16' compute; the parameters, BatchNorm statistics and losses stay float32
  c.model.dtype = 'float32'
  # torchvision ImageNet weights (.pth/.npz) for every backbone; '' = random initialisation
  c.model.pretrained = ''
  c.model.anchors = ml_collections.ConfigDict()
  c.model.anchors.scales = (24, 48, 96, 192, 384)   # px at the reference size, P3..P7
  c.model.anchors.reference_size = 550              # scales are relative to this input size
  c.model.anchors.aspect_ratios = (1.0, 0.5, 2.0)
  c.model.anchors.square_quirk = False     # True: YOLACT's h = w bug (three squares per location)
  c.model.anchors.size_rule = 'min_side'   # 'min_side' | 'max_size' (YOLACT): equal on square input

  # Loss (YOLACT weights; false-positive suppression on frames with no positives).
  c.loss = ml_collections.ConfigDict()
  c.loss.pos_iou = 0.5
  c.loss.neg_iou = 0.4
  c.loss.crowd_ioa = 0.7
  c.loss.neg_pos_ratio = 3
  c.loss.conf_weight = 1.0
  c.loss.box_weight = 1.5
  c.loss.mask_weight = 6.125
  c.loss.segm_weight = 1.0
  c.loss.max_masks = 100
  c.loss.fp_suppression = True             # negative frames push down their most confident anchors
  c.loss.fp_num_negatives = 16             # hardest negatives kept per frame with no positives
  c.loss.fp_max_share = 0.5                # cap on negative frames' share of the confidence loss

  # Training.
  c.train = ml_collections.ConfigDict()
  c.train.batch_size = 4                   # global batch
  c.train.num_steps = 800_000
  c.train.optimizer = 'sgd'
  c.train.lr = 1e-4
  c.train.momentum = 0.9
  c.train.weight_decay = 5e-4
  c.train.warmup_steps = 500
  c.train.warmup_init = 1e-5
  c.train.lr_steps = (280_000, 600_000)
  c.train.lr_decay = 0.1
  c.train.grad_clip = 0.0                  # global-norm clip (0 = off)
  # Per motion-task sample, probability that its frame is replaced by the mean colour (RGB+OF):
  # the motion head must then find the movers in the motion input alone (trainer.train_step).
  c.train.frame_dropout = 0.0
  c.train.tasks = ml_collections.ConfigDict()  # one entry per head in model.heads
  c.train.tasks.motion = ml_collections.ConfigDict(dict(dataset='main', steps=1))
  c.train.tasks.semantic = ml_collections.ConfigDict(dict(dataset='main', steps=1))
  c.train.max_nonfinite = 10               # consecutive non-finite losses before the run stops
  c.train.log_every = 20
  c.train.prefetch = 2                     # batches read and put on the devices ahead of the step
  c.train.ckpt_every = 1000
  c.train.keep_checkpoints = 3
  c.train.eval_every = 0                   # 0 = only at the end
  c.train.eval_max_images = 0              # 0 = whole split
  c.train.num_overlays = 8                 # sample overlays written after training

  # Post-processing and evaluation.
  c.eval = ml_collections.ConfigDict()
  c.eval.score_threshold = 0.05            # candidates: anchors whose best class score is above
  c.eval.second_threshold = False          # True: drop detections scoring under it after NMS too
  c.eval.nms_iou = 0.5
  c.eval.nms_top_k = 200
  c.eval.max_detections = 100
  c.eval.mask_threshold = 0.5
  c.eval.moving_score = 0.5                # motion instances above this form the pixel moving mask
  c.eval.batch_size = 4
  return c


def check_dtype(name: str) -> str:
  """`name` if it is one of DTYPES (a `model.dtype`), else a ValueError naming the valid ones."""
  if name not in DTYPES:
    raise ValueError(f'unknown model.dtype {name!r}; valid: {", ".join(DTYPES)}')
  return name


def check_augment(aug: ml_collections.ConfigDict) -> None:
  """Refuses `data.augment` (`aug`) values the augmentation cannot use: a ValueError naming the
  key. `data/augment.py` checks on every sample, `check_config` before a run starts."""
  if aug.crop_iou_rule not in CROP_IOU_RULES:
    raise ValueError(f'data.augment.crop_iou_rule must be one of {CROP_IOU_RULES}, '
                     f'got {aug.crop_iou_rule!r}')
  for key in ('scale_range', 'flow_blur_sigma', 'flow_speed_range', 'paste_speed'):
    value = aug[key]
    if (not isinstance(value, (tuple, list)) or len(value) != 2
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
      raise ValueError(f'data.augment.{key} must be two numbers (lo, hi), got {value!r}')
    if not 0 < value[0] <= value[1]:
      raise ValueError(f'data.augment.{key} (lo, hi) must have 0 < lo <= hi, got {tuple(value)}')
  for key in ('scale_prob', 'flow_blur_prob', 'flow_speed_prob', 'paste_prob'):
    if not 0 <= aug[key] <= 1:
      raise ValueError(f'data.augment.{key} must be in [0, 1], got {aug[key]!r}')
  if not aug.flow_noise >= 0:
    raise ValueError(f'data.augment.flow_noise must be >= 0 (px), got {aug.flow_noise!r}')
  if not is_int(aug.paste_max) or aug.paste_max < 1:
    raise ValueError(f'data.augment.paste_max must be an integer >= 1, got {aug.paste_max!r}')


def check_config(cfg: ml_collections.ConfigDict) -> None:
  """Refuses a training config that would not train the model it describes; raises ValueError.

  The `data.augment` keys must pass `check_augment`. `model.dtype` must be one of DTYPES.
  `train.frame_dropout` must be a probability, and above 0 only with RGB+OF input. Frozen
  BatchNorm (`model.frozen_bn`) and frozen backbone stages (`model.freeze_stages`) keep what the
  backbone starts with, which is only worth keeping when it is pretrained (`model.pretrained`).
  A randomly initialised BatchNorm is the identity (mean 0, variance 1, scale 1, bias 0): frozen,
  the network would train without any normalisation; frozen random stages would never learn.
  """
  check_augment(cfg.data.augment)
  model = cfg.model
  check_dtype(model.dtype)
  dropout = cfg.train.frame_dropout
  if not 0 <= dropout <= 1:
    raise ValueError(f'train.frame_dropout must be a probability in [0, 1], got {dropout!r}')
  if dropout and model.motion_mode != 'rgb_of':
    raise ValueError(
        f'train.frame_dropout is {dropout} but model.motion_mode is {model.motion_mode!r}: '
        'without the frame only optical flow (rgb_of) still shows what moves; the RGB-only model '
        'has nothing else and the paired frame alone shows no motion.')
  if cfg.data.augment.paste_prob and model.motion_mode != 'rgb_of':
    raise ValueError(
        f'data.augment.paste_prob is {cfg.data.augment.paste_prob} but model.motion_mode is '
        f'{model.motion_mode!r}: a pasted mover moves only in the optical flow (rgb_of); without '
        'it nothing tells a mover from a decoy.')
  if model.pretrained:
    return
  if model.frozen_bn:
    raise ValueError(
        'model.frozen_bn is true but model.pretrained is empty: without pretrained statistics '
        'every BatchNorm is the identity and would stay frozen, so the network would train with no '
        'normalisation. To train from scratch set model.frozen_bn=false '
        '(--config.model.frozen_bn=false); to keep BatchNorm frozen, name the ImageNet weights in '
        'model.pretrained.')
  if model.freeze_stages > 0:
    raise ValueError(
        f'model.freeze_stages is {model.freeze_stages} but model.pretrained is empty: the frozen '
        'backbone stages would keep their random initialisation. To train from scratch set '
        'model.freeze_stages=0; to freeze pretrained stages, name the weights in model.pretrained.')


def with_defaults(values: dict) -> ml_collections.ConfigDict:
  """`base_config()` with a saved config's `values` laid over it.

  Keys a later version added get their defaults, so a workdir written before them still loads;
  keys the base config lacks (a config's extra datasets) are kept. JSON lists become tuples where
  the base value is a tuple.
  """
  def merge(node, items):
    for key, value in items.items():
      current = node.get(key) if key in node else None
      if isinstance(value, dict) and isinstance(current, ml_collections.ConfigDict):
        merge(current, value)
      else:
        as_tuple = isinstance(current, tuple) and isinstance(value, list)
        node[key] = tuple(value) if as_tuple else value

  cfg = base_config()
  merge(cfg, values)
  return cfg


def load_config(spec: str) -> ml_collections.ConfigDict:
  """Loads `path/to/config.py[:arg]` by calling its `get_config(arg)`."""
  path, _, arg = spec.partition(':')
  if not os.path.isfile(path):
    raise FileNotFoundError(f'config file {path!r} does not exist')
  module_spec = importlib.util.spec_from_file_location('_imseg_config', path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  if not hasattr(module, 'get_config'):
    raise ValueError(f'config file {path!r} defines no get_config(arg)')
  cfg = module.get_config(arg or None)
  cfg.lock()
  return cfg


def _leaf_keys(cfg, prefix=''):
  for key, value in cfg.items():
    if isinstance(value, ml_collections.ConfigDict):
      yield from _leaf_keys(value, f'{prefix}{key}.')
    else:
      yield f'{prefix}{key}'


def _parse_value(text: str, current):
  if isinstance(current, str):
    return text
  if isinstance(current, bool):
    if text.lower() in ('true', '1', 'yes'):
      return True
    if text.lower() in ('false', '0', 'no'):
      return False
    raise ValueError(f'expected a boolean, got {text!r}')
  try:
    value = ast.literal_eval(text)
  except (ValueError, SyntaxError) as e:
    if not isinstance(current, tuple):
      raise ValueError(f'cannot parse {text!r}') from e
    value = tuple(item.strip() for item in text.strip('()[]').split(',') if item.strip())
  if isinstance(current, float) and isinstance(value, int):
    value = float(value)
  if isinstance(current, tuple) and isinstance(value, (list, tuple)):
    value = tuple(value)
  if isinstance(current, tuple) and isinstance(value, (str, int, float)):
    value = (value,)
  if current is not None and not isinstance(value, type(current)):
    raise ValueError(f'expected {type(current).__name__}, got {text!r}')
  return value


def apply_override(cfg: ml_collections.ConfigDict, assignment: str) -> None:
  """Applies `a.b.c=value` in place; an unknown key raises with the list of valid keys."""
  key, sep, text = assignment.partition('=')
  if not sep:
    raise ValueError(f'override {assignment!r} is not of the form key=value')
  key = key.removeprefix('config.')
  node = cfg
  parts = key.split('.')
  for part in parts[:-1]:
    child = node.get(part) if isinstance(node, ml_collections.ConfigDict) else None
    if not isinstance(child, ml_collections.ConfigDict):
      node = None
      break
    node = child
  if node is None or parts[-1] not in node:
    valid = '\n  '.join(_leaf_keys(cfg))
    raise KeyError(f'unknown config key {key!r}; valid keys:\n  {valid}')
  current = node[parts[-1]]
  try:
    value = _parse_value(text, current)
  except ValueError as e:
    raise ValueError(f'config key {key!r}: {e}') from None
  with node.unlocked():
    node[parts[-1]] = value


def validation_task(cfg) -> tuple[str, ml_collections.ConfigDict]:
  """(head, dataset config) that validation, the best checkpoint and overlays use: the motion
  head's task if the model has one, else its first head's."""
  head = 'motion' if 'motion' in cfg.model.heads else cfg.model.heads[0]
  return head, cfg.datasets[cfg.train.tasks[head].dataset]


def best_metric_key(cfg) -> str:
  """The validation metric that picks the best checkpoint: the validated head's mask AP50."""
  return f'{validation_task(cfg)[0]}/mask_AP50'


def split_overrides(args: list[str]) -> list[str]:
  """`key=value` overrides from command-line arguments `--config.key=value` or `--config.key value`.

  Raises ValueError naming the first argument that is not a config override.
  """
  overrides, i = [], 0
  while i < len(args):
    item = args[i]
    if not item.startswith('--config.'):
      raise ValueError(f'unrecognized argument {item!r} (config overrides are --config.a.b=value)')
    if '=' in item:
      overrides.append(item[2:])
      i += 1
    elif i + 1 < len(args):
      overrides.append(f'{item[2:]}={args[i + 1]}')
      i += 2
    else:
      raise ValueError(f'{item} needs a value')
  return overrides


def apply_overrides(cfg: ml_collections.ConfigDict, overrides: list[str]) -> None:
  """Applies every `key=value` of `overrides` in order (`apply_override`)."""
  for override in overrides:
    apply_override(cfg, override)


def parse_size(text: str) -> tuple[int, int]:
  """'550x550' or '550' -> (height, width)."""
  parts = text.lower().split('x')
  try:
    sizes = [int(p) for p in parts]
  except ValueError:
    sizes = []
  if len(sizes) not in (1, 2) or min(sizes) < 1:
    raise argparse.ArgumentTypeError(f'--size must be HxW or N, got {text!r}')
  return (sizes[0], sizes[-1])
