"""ImageNet-pretrained backbones: torchvision state dicts into the backbone parameter trees.

The paper trains from ImageNet-pretrained backbones. The backbones here use torchvision's layouts,
padding and channel rounding (see `backbones/__init__.py`), so a torchvision classification
checkpoint maps onto them one tensor for one tensor, with no PyTorch installed:

- `read_state_dict(path)` reads a `torch.save` file (.pth/.pt, in the zip format PyTorch writes
  since 1.6 or the legacy format before it) with a restricted unpickler that only rebuilds
  tensors (nothing else in the file can run) and bounds-checks every tensor view against its
  storage, or a NumPy .npz of name -> array.
- `backbone_tensor_map(name, params)` names, for each leaf of one of our backbone trees, the
  torchvision tensor it comes from; `load_backbone` converts them (conv kernels
  [out, in, kh, kw] -> [kh, kw, in, out]; BatchNorm weight/bias/running_mean/running_var ->
  scale/bias/mean/var) and checks every shape.
- `load_pretrained(variables, model_cfg, path)` fills every backbone of the model (the image
  stream and the motion stream of an unshared two-stream model) from one file.
- `fetch_torchvision_weights(backbone)` downloads torchvision's file (`TORCHVISION_WEIGHTS`) into
  `weights/`, where the KITTI configs look, and checks its hash; on the command line
  `python -m imseg_jax.models.pretrained resnet101 mobilenet_v2 [--dir weights]`.

A stem that reads other than 3 channels (the 2-channel flow stream) is initialised the
cross-modality way of two-stream networks (Wang et al., TSN, 2016): the RGB kernel averaged over
its input channels and repeated for each input channel. The classifier layers (`fc`,
`classifier`, ShuffleNet's `conv5`, MobileNet/EfficientNet's last 1x1 conv) are not used.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import hashlib
import os
import pickle
import re
import shutil
import sys
import urllib.parse
import urllib.request
import zipfile

import numpy as np
from flax import traverse_util

from imseg_jax import errors
from imseg_jax.models import backbones
from imseg_jax.models import yolact

# torchvision's ImageNet weights (IMAGENET1K_V1) for each backbone at width 1.0.
_URL = 'https://download.pytorch.org/models/'
TORCHVISION_WEIGHTS = {
    'resnet50': _URL + 'resnet50-0676ba61.pth',
    'resnet101': _URL + 'resnet101-63fe2227.pth',
    'mobilenet_v2': _URL + 'mobilenet_v2-b0353104.pth',
    'shufflenet_v2': _URL + 'shufflenetv2_x1-5666bf0f80.pth',
    'efficientnet_b0': _URL + 'efficientnet_b0_rwightman-7f5810bc.pth',
    'efficientnet_b1': _URL + 'efficientnet_b1_rwightman-bac287d4.pth',
    'efficientnet_b2': _URL + 'efficientnet_b2_rwightman-c35c1473.pth',
    'efficientnet_b3': _URL + 'efficientnet_b3_rwightman-b3899882.pth',
}

WEIGHTS_DIR = 'weights'   # where fetch_torchvision_weights puts them and the KITTI configs look

# Top-level torchvision modules the feature extractors do not use, per backbone family.
_UNUSED = {
    'resnet': (r'fc\.',),
    'mobilenet_v2': (r'features\.18\.', r'classifier\.'),
    'shufflenet_v2': (r'conv5\.', r'fc\.'),
    'efficientnet': (r'features\.8\.', r'classifier\.'),
}

# torch storage class names -> NumPy dtypes (bfloat16 comes from ml_dtypes, a JAX dependency).
_STORAGE_DTYPES = {
    'DoubleStorage': 'float64', 'FloatStorage': 'float32', 'HalfStorage': 'float16',
    'BFloat16Storage': 'bfloat16', 'LongStorage': 'int64', 'IntStorage': 'int32',
    'ShortStorage': 'int16', 'CharStorage': 'int8', 'ByteStorage': 'uint8', 'BoolStorage': 'bool',
}


def _family(name: str) -> str:
  for family in _UNUSED:
    if name.startswith(family):
      return family
  raise ValueError(f'imseg_jax/models/pretrained.py: no torchvision layout for backbone {name!r}')


# ----------------------------------------------------------------------------- reading files

# The first pickle of a file in PyTorch's legacy (pre-1.6) format.
_LEGACY_MAGIC = 0x1950a86a20f9469cfc6c


@dataclasses.dataclass(frozen=True)
class _Storage:
  """A storage record of the pickle: its key in the file, element dtype and size, and the
  element offset of a storage view (legacy files)."""
  key: str
  dtype: np.dtype
  numel: int
  view_offset: int = 0


@dataclasses.dataclass(frozen=True)
class _Tensor:
  """A tensor record: a strided view of a storage, materialised once the storages are read."""
  storage: _Storage
  offset: int
  size: tuple
  stride: tuple


def _rebuild_tensor(storage, offset, size, stride, *unused):
  """Stands for torch._utils._rebuild_tensor_v2: records the view."""
  del unused
  return _Tensor(storage, offset, tuple(size), tuple(stride))


def _rebuild_parameter(data, *unused):
  """Stands for torch._utils._rebuild_parameter: a parameter is its tensor."""
  del unused
  return data


class _TorchUnpickler(pickle.Unpickler):
  """Unpickles torch.save's pickles into records; refuses every class but tensors, storages and
  ordered dicts, so nothing in the file can run."""

  _ALLOWED = {('collections', 'OrderedDict'): collections.OrderedDict,
              ('torch._utils', '_rebuild_tensor_v2'): _rebuild_tensor,
              ('torch._utils', '_rebuild_parameter'): _rebuild_parameter}

  def __init__(self, file, path: str, byteorder: str = 'little'):
    super().__init__(file)
    self._path, self._byteorder = path, '<' if byteorder == 'little' else '>'
    self.storages = {}   # key -> _Storage: every storage the pickle's tensors reference

  def find_class(self, module, name):
    if (module, name) in self._ALLOWED:
      return self._ALLOWED[(module, name)]
    if module == 'torch' and name.endswith('Storage'):
      if name not in _STORAGE_DTYPES:
        raise pickle.UnpicklingError(f'{self._path}: holds tensors of unsupported type {name}')
      dtype = np.dtype(_STORAGE_DTYPES[name])
      return dtype.newbyteorder(self._byteorder) if dtype.itemsize > 1 else dtype
    raise pickle.UnpicklingError(
        f'{self._path}: holds a {module}.{name}, which is not a tensor or a dict of tensors; '
        'save the state dict alone (torch.save(model.state_dict(), path))')

  def persistent_load(self, pid):
    # zip format: ('storage', type, key, location, numel); legacy adds a view (key, offset, size).
    if (not isinstance(pid, tuple) or len(pid) not in (5, 6) or pid[0] != 'storage'
        or not isinstance(pid[1], np.dtype)):
      raise pickle.UnpicklingError(f'{self._path}: unsupported storage record {pid!r:.80}')
    view = pid[5] if len(pid) == 6 else None
    storage = _Storage(str(pid[2]), pid[1], int(pid[4]), int(view[1]) if view else 0)
    self.storages[storage.key] = storage
    return storage


def _materialise(obj, storages: dict[str, np.ndarray], path: str, name: str = ''):
  """`obj` with every tensor record replaced by a copy of its view of `storages` (bounds checked:
  a corrupt or crafted record must not read outside its storage)."""
  if isinstance(obj, dict):
    return type(obj)((k, _materialise(v, storages, path, f'{name}{k}.')) for k, v in obj.items())
  if not isinstance(obj, _Tensor):
    return obj
  data = storages[obj.storage.key]
  offset, size, stride = obj.offset + obj.storage.view_offset, obj.size, obj.stride
  last = offset + sum((n - 1) * s for n, s in zip(size, stride))
  if (len(size) != len(stride) or offset < 0 or min(stride, default=0) < 0
      or min(size, default=1) < 0 or (min(size, default=1) > 0 and last >= data.size)):
    raise ValueError(f'{path}: tensor {name[:-1]} (size {size}, stride {stride}, offset '
                     f'{offset}) does not fit its storage of {data.size} elements (corrupt file)')
  if min(size, default=1) == 0:
    return np.zeros(size, data.dtype)
  view = np.lib.stride_tricks.as_strided(data[offset:], shape=size,
                                         strides=tuple(s * data.itemsize for s in stride))
  return np.array(view)


def _storage_array(buffer: bytes, storage: _Storage, path: str) -> np.ndarray:
  if len(buffer) < storage.numel * storage.dtype.itemsize:
    raise ValueError(f'{path}: storage {storage.key} has {len(buffer)} bytes, its record says '
                     f'{storage.numel} elements of {storage.dtype.itemsize} bytes (truncated file)')
  return np.frombuffer(buffer, storage.dtype, count=storage.numel)


def _read_torch_zip(path: str):
  """The object of a torch.save zip file (PyTorch >= 1.6): data.pkl plus one file per storage."""
  with zipfile.ZipFile(path) as archive:
    pickles = [n for n in archive.namelist() if n.endswith('data.pkl')]
    if len(pickles) != 1:
      raise ValueError(f'{path}: not a torch.save file (expected one data.pkl, found '
                       f'{len(pickles)})')
    prefix = pickles[0][:-len('data.pkl')]
    byteorder = (archive.read(prefix + 'byteorder').decode().strip()
                 if prefix + 'byteorder' in archive.namelist() else 'little')
    with archive.open(pickles[0]) as f:
      unpickler = _TorchUnpickler(f, path, byteorder)
      obj = unpickler.load()
    storages = {key: _storage_array(archive.read(f'{prefix}data/{key}'), record, path)
                for key, record in unpickler.storages.items()}
  return _materialise(obj, storages, path)


def _read_torch_legacy(path: str):
  """The object of a file in PyTorch's legacy format (< 1.6, e.g. torchvision's MobileNetV2 and
  ShuffleNetV2 weights): magic, protocol and system-info pickles, the object's pickle, the list of
  storage keys, then per storage its element count (int64) and its bytes, little-endian."""
  with open(path, 'rb') as f:
    try:
      magic = _TorchUnpickler(f, path).load()
    except (pickle.UnpicklingError, EOFError, ValueError, IndexError):
      magic = None
    if magic != _LEGACY_MAGIC:
      raise ValueError(f'{path}: not a torch.save file (zip or legacy format) nor a .npz file')
    for _ in range(2):                # the protocol version and the system info
      _TorchUnpickler(f, path).load()
    unpickler = _TorchUnpickler(f, path)
    obj, records = unpickler.load(), unpickler.storages
    keys = _TorchUnpickler(f, path).load()
    storages = {}
    for key in keys:
      numel = int(np.frombuffer(f.read(8), '<i8')[0])
      record = records.get(str(key))      # its dtype is little-endian: the unpickler's default
      buffer = f.read(numel * (record.dtype.itemsize if record else 1))
      if record:
        storages[record.key] = _storage_array(buffer, record, path)
  missing = sorted(set(records) - set(storages))
  if missing:
    raise ValueError(f'{path}: storages {missing[:4]} are referenced but not stored (corrupt file)')
  return _materialise(obj, storages, path)


def read_state_dict(path: str) -> dict[str, np.ndarray]:
  """{name: array} from a torch.save file (zip or legacy format) or a .npz file.

  A checkpoint that wraps the state dict under 'state_dict' or 'model' is unwrapped, and a
  'module.' prefix (DataParallel) is dropped.
  """
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{path}: no such pretrained weights file')
  try:
    if path.endswith('.npz'):
      with np.load(path) as f:
        state = {k: f[k] for k in f.files}
    elif zipfile.is_zipfile(path):
      state = _read_torch_zip(path)
    else:
      state = _read_torch_legacy(path)
  except (zipfile.BadZipFile, KeyError, EOFError, IndexError, pickle.UnpicklingError,
          ValueError) as e:
    if str(e).startswith(path):
      raise
    raise ValueError(f'{path}: unreadable weights file ({type(e).__name__}: {e})') from e
  for key in ('state_dict', 'model'):
    if isinstance(state, dict) and isinstance(state.get(key), dict):
      state = state[key]
  if not isinstance(state, dict):
    raise ValueError(f'{path}: holds a {type(state).__name__}, not a state dict')
  return {k[len('module.'):] if k.startswith('module.') else k: np.asarray(v)
          for k, v in state.items()}


# ----------------------------------------------------------------------------- name mapping


def _blocks(params: dict) -> list[tuple[str, int, int]]:
  """(key, stage, block) of our `stage{i}_{j}` blocks, in network order."""
  return sorted(((k, *backbones.param_block(k)) for k in params if k != 'stem'),
                key=lambda item: item[1:])


def _convbn_prefixes(name: str, params: dict) -> dict[tuple[str, ...], tuple[str, str]]:
  """{our ConvBN path: (torch conv prefix, torch BatchNorm prefix)}, plus squeeze-excitation
  paths mapped to (torch SE prefix, '')."""
  family = _family(name)
  out = {}
  if family == 'resnet':
    out[('stem',)] = ('conv1', 'bn1')
    for key, stage, block in _blocks(params):
      torch_block = f'layer{stage}.{block}'
      for n in (1, 2, 3):
        out[(key, f'conv{n}')] = (f'{torch_block}.conv{n}', f'{torch_block}.bn{n}')
      if 'downsample' in params[key]:
        out[(key, 'downsample')] = (f'{torch_block}.downsample.0', f'{torch_block}.downsample.1')
  elif family == 'shufflenet_v2':
    out[('stem',)] = ('conv1.0', 'conv1.1')
    parts = {'branch1_depthwise': ('branch1.0', 'branch1.1'),
             'branch1_pointwise': ('branch1.2', 'branch1.3'),
             'branch2_reduce': ('branch2.0', 'branch2.1'),
             'branch2_depthwise': ('branch2.3', 'branch2.4'),
             'branch2_pointwise': ('branch2.5', 'branch2.6')}
    for key, stage, block in _blocks(params):
      for part in params[key]:
        conv, bn = parts[part]
        out[(key, part)] = (f'stage{stage + 1}.{block}.{conv}', f'stage{stage + 1}.{block}.{bn}')
  else:  # mobilenet_v2 and efficientnet: sequential blocks, modules numbered in order
    out[('stem',)] = ('features.0.0', 'features.0.1')
    for index, (key, stage, block) in enumerate(_blocks(params), start=1):
      if family == 'mobilenet_v2':
        torch_block = f'features.{index}.conv'
        order = ['expand', 'depthwise', 'project'] if 'expand' in params[key] else [
            'depthwise', 'project']
      else:
        torch_block = f'features.{stage}.{block}.block'
        order = ['expand', 'depthwise', 'se', 'project'] if 'expand' in params[key] else [
            'depthwise', 'se', 'project']
      for i, part in enumerate(order):
        if part == 'se':
          out[(key, part)] = (f'{torch_block}.{i}', '')
        elif family == 'mobilenet_v2' and part == 'project':  # a bare conv, then the BN
          out[(key, part)] = (f'{torch_block}.{i}', f'{torch_block}.{i + 1}')
        else:
          out[(key, part)] = (f'{torch_block}.{i}.0', f'{torch_block}.{i}.1')
  return out


def backbone_tensor_map(name: str, params: dict) -> dict[tuple[str, str, ...], str]:
  """{(collection, *path): torchvision key} for every leaf of backbone `name`'s variables, where
  `params` is its parameter tree (arrays or shape structs) and collection is 'params' or
  'batch_stats'."""
  out = {}
  for path, (conv, bn) in _convbn_prefixes(name, params).items():
    if not bn:  # squeeze-excitation: two biased 1x1 convs
      for fc in ('fc1', 'fc2'):
        out[('params', *path, fc, 'kernel')] = f'{conv}.{fc}.weight'
        out[('params', *path, fc, 'bias')] = f'{conv}.{fc}.bias'
      continue
    out[('params', *path, 'conv', 'kernel')] = f'{conv}.weight'
    out[('params', *path, 'bn', 'scale')] = f'{bn}.weight'
    out[('params', *path, 'bn', 'bias')] = f'{bn}.bias'
    out[('batch_stats', *path, 'bn', 'mean')] = f'{bn}.running_mean'
    out[('batch_stats', *path, 'bn', 'var')] = f'{bn}.running_var'
  return out


# ----------------------------------------------------------------------------- loading


def _convert(tensor: np.ndarray, shape: tuple[int, ...], key: str, path: str) -> np.ndarray:
  """A torch tensor in our layout and `shape`; a stem kernel for other than 3 input channels is
  the RGB kernel averaged over its inputs and repeated (TSN's cross-modality initialisation)."""
  tensor = tensor.astype(np.float32)
  if tensor.ndim == 4:  # [out, in, kh, kw] -> [kh, kw, in, out]
    tensor = tensor.transpose(2, 3, 1, 0)
    if (tensor.shape[2] == 3 and len(shape) == 4 and shape[2] != 3
        and tensor.shape[:2] + tensor.shape[3:] == shape[:2] + shape[3:]):
      tensor = np.repeat(tensor.mean(axis=2, keepdims=True), shape[2], axis=2)
  if tensor.shape != tuple(shape):
    raise ValueError(f'{path}: {key} has shape {tensor.shape} in our layout, the model needs '
                     f'{tuple(shape)} (another backbone or width? the file must hold '
                     'torchvision\'s network of the same name and width)')
  return np.ascontiguousarray(tensor)


def load_backbone(name: str, params: dict, batch_stats: dict, state: dict[str, np.ndarray],
                  path: str = '<state dict>') -> tuple[dict, dict]:
  """(params, batch_stats) of backbone `name` taken from torchvision state dict `state`.

  `params` and `batch_stats` give the target shapes (arrays or shape structs). Every leaf must
  come from the file, and every tensor of the file must be used, apart from the classifier
  layers and BatchNorm's num_batches_tracked; otherwise the error names the file and the keys.
  """
  mapping = backbone_tensor_map(name, params)
  targets = traverse_util.flatten_dict({'params': params, 'batch_stats': batch_stats})
  unmapped = sorted('/'.join(leaf) for leaf in set(targets) ^ set(mapping))
  if unmapped:
    raise ValueError(f'imseg_jax/models/pretrained.py: {len(unmapped)} variables of backbone '
                     f'{name} have no torchvision tensor (first: {", ".join(unmapped[:4])})')
  missing = sorted(key for key in mapping.values() if key not in state)
  unused_patterns = _UNUSED[_family(name)] + (r'.*num_batches_tracked$',)
  extra = sorted(set(state) - set(mapping.values()) - {
      k for k in state if any(re.match(p, k) for p in unused_patterns)})
  if missing or extra:
    problems = []
    if missing:
      problems.append(f'{len(missing)} tensors are missing (first: {", ".join(missing[:4])})')
    if extra:
      problems.append(f'{len(extra)} tensors are not part of {name} (first: '
                      f'{", ".join(extra[:4])})')
    raise ValueError(f'{path}: not torchvision {name} weights: {"; ".join(problems)}')
  out = traverse_util.unflatten_dict({
      leaf: _convert(state[key], targets[leaf].shape, key, path) for leaf, key in mapping.items()})
  return out.get('params', {}), out.get('batch_stats', {})


def load_pretrained(variables: dict, model_cfg, path: str) -> dict:
  """`variables` ({'params', 'batch_stats'} of the whole model) with every backbone replaced by
  the torchvision weights in `path`; the FPN, protonet and heads keep their initialisation."""
  if model_cfg.depth_multiplier != 1:
    raise ValueError(f'model.pretrained: the torchvision weights are for the whole network; '
                     f'model.depth_multiplier is {model_cfg.depth_multiplier}: set it to 1')
  try:
    state = read_state_dict(path)
  except FileNotFoundError as e:
    raise FileNotFoundError(
        f'{e} (model.pretrained); torchvision\'s ImageNet weights for {model_cfg.backbone}: '
        f'{TORCHVISION_WEIGHTS[model_cfg.backbone]}') from e
  params = dict(variables['params'])
  batch_stats = dict(variables.get('batch_stats', {}))
  for key in yolact.backbone_keys(model_cfg):
    params[key], batch_stats[key] = load_backbone(model_cfg.backbone, params[key],
                                                  batch_stats.get(key, {}), state, path)
  return {**variables, 'params': params, 'batch_stats': batch_stats}


# ----------------------------------------------------------------------------- downloading


def default_weights_path(backbone: str, folder: str = WEIGHTS_DIR) -> str:
  """Where `fetch_torchvision_weights` puts `backbone`'s file: `folder/<torchvision file name>`."""
  if backbone not in TORCHVISION_WEIGHTS:
    raise ValueError(f'no torchvision weights for backbone {backbone!r}; known: '
                     f'{", ".join(TORCHVISION_WEIGHTS)}')
  return os.path.join(folder, _file_name(TORCHVISION_WEIGHTS[backbone]))


def _file_name(url: str) -> str:
  return os.path.basename(urllib.parse.urlparse(url).path)


def fetch_torchvision_weights(backbone: str, folder: str = WEIGHTS_DIR,
                              url: str | None = None) -> str:
  """The path of torchvision's ImageNet weights for `backbone` in `folder`, downloaded first if
  absent (`url` defaults to TORCHVISION_WEIGHTS[backbone]).

  The download goes to a temporary name and is kept only if its SHA-256 starts with the hex
  digits in the file name (torchvision's `name-<hash>.pth` convention) and it reads as a state
  dict, so an interrupted or corrupt download never sits where training looks.
  """
  default = default_weights_path(backbone, folder)
  url = url or TORCHVISION_WEIGHTS[backbone]
  name = _file_name(url)
  path = os.path.join(folder, name)
  if os.path.isfile(path):
    return path
  os.makedirs(folder, exist_ok=True)
  partial = path + '.partial'
  print(f'downloading {url} to {path}')
  try:
    try:
      with urllib.request.urlopen(url, timeout=60) as response, open(partial, 'wb') as f:
        shutil.copyfileobj(response, f)
    except OSError as e:
      raise OSError(f'{url}: download failed ({e}); download it by hand to {path} (the configs '
                    f'look for {default})') from e
    digest = hashlib.sha256()
    with open(partial, 'rb') as f:
      for chunk in iter(lambda: f.read(1 << 20), b''):
        digest.update(chunk)
    expected = re.search(r'-([0-9a-f]{6,})\.', name)
    if expected and not digest.hexdigest().startswith(expected.group(1)):
      raise ValueError(f'{url}: the download\'s SHA-256 {digest.hexdigest()[:12]}... does not '
                       f'start with {expected.group(1)} (corrupt download); nothing was kept')
    read_state_dict(partial)
    os.replace(partial, path)
  finally:
    if os.path.exists(partial):
      os.remove(partial)
  return path


@errors.command
def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
      prog='python -m imseg_jax.models.pretrained',
      description="Downloads torchvision's ImageNet weights of the named backbones.")
  parser.add_argument('backbones', nargs='+', choices=sorted(TORCHVISION_WEIGHTS))
  parser.add_argument('--dir', default=WEIGHTS_DIR, help=f'target folder (default {WEIGHTS_DIR})')
  args = parser.parse_args(argv)
  for backbone in args.backbones:
    print(f'{backbone}: {fetch_torchvision_weights(backbone, args.dir)}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
