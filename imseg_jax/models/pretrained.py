"""ImageNet-pretrained backbones: torchvision state dicts into the backbone parameter trees.

The paper trains from ImageNet-pretrained backbones. The backbones here use torchvision's layouts,
padding and channel rounding (see `backbones/__init__.py`), so a torchvision classification
checkpoint maps onto them one tensor for one tensor, with no PyTorch installed:

- `read_state_dict(path)` reads a `torch.save` file (.pth/.pt: the zip format PyTorch writes
  since 1.6, which is what torchvision's weight URLs serve) with a restricted unpickler that only
  rebuilds tensors (nothing else in the file can run), or a NumPy .npz of name -> array.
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
`classifier`, ResNet/ShuffleNet's `conv5`, MobileNet/EfficientNet's last 1x1 conv) are not used.
"""

from __future__ import annotations

import argparse
import collections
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


class _StorageType:
  """Stands for a torch storage class in the pickle: only its element dtype matters."""

  def __init__(self, dtype: str):
    self.dtype = dtype


def _rebuild_tensor(storage, offset, size, stride, *unused):
  """torch._utils._rebuild_tensor_v2 for NumPy: a (strided) view of the storage, copied."""
  del unused
  itemsize = storage.dtype.itemsize
  view = np.lib.stride_tricks.as_strided(storage[offset:], shape=tuple(size),
                                         strides=tuple(s * itemsize for s in stride))
  return np.array(view)


def _rebuild_parameter(data, *unused):
  del unused
  return data


class _TorchUnpickler(pickle.Unpickler):
  """Unpickles the data.pkl of a torch zip file, reading storages from the archive; refuses
  every class but tensors, storages and ordered dicts."""

  _ALLOWED = {('collections', 'OrderedDict'): collections.OrderedDict,
              ('torch._utils', '_rebuild_tensor_v2'): _rebuild_tensor,
              ('torch._utils', '_rebuild_parameter'): _rebuild_parameter}

  def __init__(self, file, archive: zipfile.ZipFile, prefix: str, byteorder: str, path: str):
    super().__init__(file)
    self._archive, self._prefix, self._path = archive, prefix, path
    self._byteorder = '<' if byteorder == 'little' else '>'
    self._storages = {}

  def find_class(self, module, name):
    if (module, name) in self._ALLOWED:
      return self._ALLOWED[(module, name)]
    if module == 'torch' and name in _STORAGE_DTYPES:
      return _StorageType(_STORAGE_DTYPES[name])
    raise pickle.UnpicklingError(
        f'{self._path}: holds a {module}.{name}, which is not a tensor or a dict of tensors; '
        'save the state dict alone (torch.save(model.state_dict(), path))')

  def persistent_load(self, pid):
    kind, storage_type, key, _, numel = pid
    if kind != 'storage' or not isinstance(storage_type, _StorageType):
      raise pickle.UnpicklingError(f'{self._path}: unsupported storage record {pid[:2]}')
    if key not in self._storages:
      dtype = np.dtype(storage_type.dtype)
      if dtype.itemsize > 1:
        dtype = dtype.newbyteorder(self._byteorder)
      data = self._archive.read(f'{self._prefix}data/{key}')
      self._storages[key] = np.frombuffer(data, dtype, count=numel)
    return self._storages[key]


def _read_torch_zip(path: str) -> dict:
  with zipfile.ZipFile(path) as archive:
    pickles = [n for n in archive.namelist() if n.endswith('data.pkl')]
    if len(pickles) != 1:
      raise ValueError(f'{path}: not a torch.save file (expected one data.pkl, found '
                       f'{len(pickles)})')
    prefix = pickles[0][:-len('data.pkl')]
    names = set(archive.namelist())
    byteorder = (archive.read(prefix + 'byteorder').decode().strip()
                 if prefix + 'byteorder' in names else 'little')
    with archive.open(pickles[0]) as f:
      return _TorchUnpickler(f, archive, prefix, byteorder, path).load()


def read_state_dict(path: str) -> dict[str, np.ndarray]:
  """{name: array} from a torch.save file (zip format) or a .npz file.

  A checkpoint that wraps the state dict under 'state_dict' or 'model' is unwrapped, and a
  'module.' prefix (DataParallel) is dropped.
  """
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{path}: no such pretrained weights file')
  if path.endswith('.npz'):
    with np.load(path) as f:
      state = {k: f[k] for k in f.files}
  elif zipfile.is_zipfile(path):
    try:
      state = _read_torch_zip(path)
    except (zipfile.BadZipFile, KeyError, EOFError) as e:
      raise ValueError(f'{path}: corrupt torch.save file ({e})') from e
  else:
    raise ValueError(f'{path}: not a .npz file nor a torch.save zip file (files saved by '
                     'PyTorch < 1.6 use an older format: load and save them again with a newer '
                     'PyTorch)')
  for key in ('state_dict', 'model'):
    if isinstance(state, dict) and isinstance(state.get(key), dict):
      state = state[key]
  if not isinstance(state, dict):
    raise ValueError(f'{path}: holds a {type(state).__name__}, not a state dict')
  return {k[len('module.'):] if k.startswith('module.') else k: np.asarray(v)
          for k, v in state.items()}


# ----------------------------------------------------------------------------- name mapping


def _block_order(keys) -> list[str]:
  """Our `stage{i}_{j}` keys in network order."""
  blocks = [k for k in keys if k != 'stem']
  return sorted(blocks, key=lambda k: tuple(map(int, re.fullmatch(r'stage(\d+)_(\d+)',
                                                                    k).groups())))


def _convbn_prefixes(name: str, params: dict) -> dict[tuple[str, ...], tuple[str, str]]:
  """{our ConvBN path: (torch conv prefix, torch BatchNorm prefix)}, plus squeeze-excitation
  paths mapped to (torch SE prefix, '')."""
  family = _family(name)
  out = {}
  if family == 'resnet':
    out[('stem',)] = ('conv1', 'bn1')
    for key in _block_order(params):
      stage, block = re.fullmatch(r'stage(\d+)_(\d+)', key).groups()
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
    for key in _block_order(params):
      stage, block = re.fullmatch(r'stage(\d+)_(\d+)', key).groups()
      for part in params[key]:
        conv, bn = parts[part]
        out[(key, part)] = (f'stage{int(stage) + 1}.{block}.{conv}',
                            f'stage{int(stage) + 1}.{block}.{bn}')
  else:  # mobilenet_v2 and efficientnet: sequential blocks, modules numbered in order
    out[('stem',)] = ('features.0.0', 'features.0.1')
    for index, key in enumerate(_block_order(params), start=1):
      if family == 'mobilenet_v2':
        torch_block = f'features.{index}.conv'
        order = ['expand', 'depthwise', 'project'] if 'expand' in params[key] else [
            'depthwise', 'project']
      else:
        stage, block = re.fullmatch(r'stage(\d+)_(\d+)', key).groups()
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
    module = params
    for p in path:
      module = module[p]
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
  if tensor.ndim == 4:  # [out, in, kh, kw] -> [kh, kw, in, out]
    tensor = tensor.transpose(2, 3, 1, 0)
    if (tensor.shape[2] == 3 and len(shape) == 4 and shape[2] != 3
        and tensor.shape[:2] + tensor.shape[3:] == shape[:2] + shape[3:]):
      tensor = np.repeat(tensor.mean(axis=2, keepdims=True), shape[2], axis=2)
  if tensor.shape != tuple(shape):
    raise ValueError(f'{path}: {key} has shape {tensor.shape} in our layout, the model needs '
                     f'{tuple(shape)} (another backbone or width? the file must be the '
                     'torchvision model of the same name at width_multiplier 1.0)')
  return tensor.astype(np.float32)


def _set(tree: dict, path: tuple[str, ...], value) -> None:
  for p in path[:-1]:
    tree = tree.setdefault(p, {})
  tree[path[-1]] = value


def _get(tree: dict, path: tuple[str, ...]):
  for p in path:
    tree = tree[p]
  return tree


def load_backbone(name: str, params: dict, batch_stats: dict, state: dict[str, np.ndarray],
                  path: str = '<state dict>') -> tuple[dict, dict]:
  """(params, batch_stats) of backbone `name` taken from torchvision state dict `state`.

  `params` and `batch_stats` give the target shapes (arrays or shape structs). Every leaf must
  come from the file, and every tensor of the file must be used, apart from the classifier
  layers and BatchNorm's num_batches_tracked; otherwise the error names the file and the keys.
  """
  mapping = backbone_tensor_map(name, params)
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
  trees = {'params': params, 'batch_stats': batch_stats}
  out = {'params': {}, 'batch_stats': {}}
  for (collection, *leaf), key in mapping.items():
    target = _get(trees[collection], tuple(leaf))
    _set(out[collection], tuple(leaf), _convert(state[key], target.shape, key, path))
  return out['params'], out['batch_stats']


def load_pretrained(variables: dict, model_cfg, path: str) -> dict:
  """`variables` ({'params', 'batch_stats'} of the whole model) with every backbone replaced by
  the torchvision weights in `path`; the FPN, protonet and heads keep their initialisation."""
  if not os.path.isfile(path):
    raise FileNotFoundError(
        f'{path}: no such pretrained weights file (model.pretrained); torchvision\'s ImageNet '
        f'weights for {model_cfg.backbone}: {TORCHVISION_WEIGHTS[model_cfg.backbone]}')
  state = read_state_dict(path)
  params = dict(variables['params'])
  batch_stats = dict(variables.get('batch_stats', {}))
  for key in yolact.backbone_keys(model_cfg):
    params[key], batch_stats[key] = load_backbone(model_cfg.backbone, params[key],
                                                  batch_stats.get(key, {}), state, path)
  return {**variables, 'params': params, 'batch_stats': batch_stats}


# ----------------------------------------------------------------------------- downloading


def fetch_torchvision_weights(backbone: str, folder: str = WEIGHTS_DIR,
                              url: str | None = None) -> str:
  """The path of torchvision's ImageNet weights for `backbone` in `folder`, downloaded first if
  absent (`url` defaults to TORCHVISION_WEIGHTS[backbone]).

  The download goes to a temporary name and is kept only if its SHA-256 starts with the hex
  digits in the file name (torchvision's `name-<hash>.pth` convention) and it reads as a state
  dict, so an interrupted or corrupt download never sits where training looks.
  """
  if url is None:
    if backbone not in TORCHVISION_WEIGHTS:
      raise ValueError(f'no torchvision weights for backbone {backbone!r}; known: '
                       f'{", ".join(TORCHVISION_WEIGHTS)}')
    url = TORCHVISION_WEIGHTS[backbone]
  name = os.path.basename(urllib.parse.urlparse(url).path)
  path = os.path.join(folder, name)
  if os.path.isfile(path):
    return path
  os.makedirs(folder, exist_ok=True)
  partial = path + '.partial'
  print(f'downloading {url} to {path}')
  with urllib.request.urlopen(url) as response, open(partial, 'wb') as f:
    shutil.copyfileobj(response, f)
  digest = hashlib.sha256()
  with open(partial, 'rb') as f:
    for chunk in iter(lambda: f.read(1 << 20), b''):
      digest.update(chunk)
  expected = re.search(r'-([0-9a-f]{6,})\.', name)
  if expected and not digest.hexdigest().startswith(expected.group(1)):
    os.remove(partial)
    raise ValueError(f'{url}: the download\'s SHA-256 {digest.hexdigest()[:12]}... does not start '
                     f'with {expected.group(1)} (corrupt download); nothing was kept')
  read_state_dict(partial)
  os.replace(partial, path)
  return path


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
