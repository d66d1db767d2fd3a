"""torchvision weights: the torch-free reader, the name mapping of every backbone, and equality
with torchvision's own features (fixtures written by tests/data/make_torchvision_fixtures.py)."""

import hashlib
import io
import json
import os
import pathlib
import pickle
import shutil
import sys
import types
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imseg_jax import config as config_lib
from imseg_jax import train_state
from imseg_jax.models import backbones
from imseg_jax.models import pretrained
from imseg_jax.models import yolact

DATA = pathlib.Path(__file__).parent / 'data'
# Set to a folder written with --full to check the published networks too (hundreds of MB).
FIXTURES = pathlib.Path(os.environ.get('IMSEG_JAX_TORCHVISION_FIXTURES', DATA / 'torchvision'))
with open(FIXTURES / 'fixtures.json') as _f:
  FIXTURE_MODELS = json.load(_f)
with open(DATA / 'torchvision_keys.json') as _f:
  TORCHVISION_KEYS = json.load(_f)


def _backbone_shapes(name, width=1.0, channels=3, size=64):
  model = backbones.get_backbone(name, width_multiplier=width)
  x = jax.ShapeDtypeStruct((1, size, size, channels), jnp.float32)
  return model, jax.eval_shape(model.init, jax.random.key(0), x)


@pytest.mark.parametrize('file', ['reader.pth', 'reader_legacy.pth'])
def test_reader_matches_torch(file):
  """Both torch.save formats: dtypes, a transposed view and an offset slice of one storage,
  under a 'state_dict' key."""
  state = pretrained.read_state_dict(str(DATA / 'torchvision' / file))
  with np.load(DATA / 'torchvision/reader.npz') as expected:
    assert set(state) == set(expected.files)
    for key in expected.files:
      if key == 'bfloat16':   # NumPy files have no bfloat16: stored as float32
        assert state[key].dtype.name == 'bfloat16'
        state[key] = state[key].astype(np.float32)
      assert state[key].dtype == expected[key].dtype, key
      np.testing.assert_array_equal(state[key], expected[key], err_msg=key)
  assert state['transposed'].shape == (4, 3, 2) and state['offset'].shape == (1, 2, 4)


def _crafted_zip(path, monkeypatch, size, stride, offset=0, storage_bytes=8):
  """A torch.save-like zip file whose one tensor has the given view of a 2-float storage."""
  torch_module, utils_module = types.ModuleType('torch'), types.ModuleType('torch._utils')

  class FloatStorage:
    pass

  def _rebuild_tensor_v2(*args):
    return args

  FloatStorage.__module__, FloatStorage.__qualname__ = 'torch', 'FloatStorage'
  _rebuild_tensor_v2.__module__, _rebuild_tensor_v2.__qualname__ = 'torch._utils', '_rebuild_tensor_v2'
  torch_module.FloatStorage, utils_module._rebuild_tensor_v2 = FloatStorage, _rebuild_tensor_v2
  monkeypatch.setitem(sys.modules, 'torch', torch_module)
  monkeypatch.setitem(sys.modules, 'torch._utils', utils_module)

  class Storage:
    pass

  class Tensor:
    pass

  class Pickler(pickle.Pickler):
    def persistent_id(self, obj):
      return ('storage', FloatStorage, '0', 'cpu', 2) if isinstance(obj, Storage) else None

    def reducer_override(self, obj):
      if isinstance(obj, Tensor):
        return _rebuild_tensor_v2, (Storage(), offset, size, stride, False, {})
      return NotImplemented

  buffer = io.BytesIO()
  Pickler(buffer, protocol=2).dump({'w': Tensor()})
  with zipfile.ZipFile(path, 'w') as z:
    z.writestr('archive/data.pkl', buffer.getvalue())
    z.writestr('archive/data/0', np.arange(2, dtype='<f4').tobytes()[:storage_bytes])
  return str(path)


def test_reader_refuses_views_outside_their_storage(tmp_path, monkeypatch):
  """A corrupt or crafted file must not read memory past its storage."""
  fits = _crafted_zip(tmp_path / 'fits.pth', monkeypatch, (2,), (1,))
  np.testing.assert_array_equal(pretrained.read_state_dict(fits)['w'], [0.0, 1.0])
  for name, size, stride, offset in (('long', (64,), (1,), 0), ('negative', (2,), (-1,), 1),
                                     ('offset', (2,), (1,), 1), ('ranks', (2, 1), (1,), 0)):
    path = _crafted_zip(tmp_path / f'{name}.pth', monkeypatch, size, stride, offset)
    with pytest.raises(ValueError, match=f'{name}.pth: tensor w .* does not fit its storage'):
      pretrained.read_state_dict(path)
  truncated = _crafted_zip(tmp_path / 'truncated.pth', monkeypatch, (2,), (1,), storage_bytes=6)
  with pytest.raises(ValueError, match='truncated.pth: storage 0 has 6 bytes.*truncated file'):
    pretrained.read_state_dict(truncated)


def test_reader_errors(tmp_path):
  with pytest.raises(FileNotFoundError, match='missing.pth'):
    pretrained.read_state_dict(str(tmp_path / 'missing.pth'))
  garbage = tmp_path / 'garbage.pth'
  garbage.write_bytes(b'\x80\x02not a zip file at all')
  with pytest.raises(ValueError, match='garbage.pth: not a torch.save file'):
    pretrained.read_state_dict(str(garbage))
  empty = tmp_path / 'empty.pth'
  with zipfile.ZipFile(empty, 'w') as z:
    z.writestr('archive/version', '3')
  with pytest.raises(ValueError, match='empty.pth: not a torch.save file'):
    pretrained.read_state_dict(str(empty))
  # A pickle naming any other class (code a file could run) is refused, not imported.
  hostile = tmp_path / 'hostile.pth'
  with zipfile.ZipFile(hostile, 'w') as z:
    z.writestr('archive/data.pkl', pickle.dumps({'x': io.BytesIO}))
  with pytest.raises(pickle.UnpicklingError, match='hostile.pth: holds a _io.BytesIO'):
    pretrained.read_state_dict(str(hostile))
  npz = tmp_path / 'weights.npz'
  np.savez(npz, **{'module.conv1.weight': np.ones((2, 3, 1, 1), np.float32)})
  assert list(pretrained.read_state_dict(str(npz))) == ['conv1.weight']


@pytest.mark.parametrize('torch_name', sorted(TORCHVISION_KEYS))
def test_mapping_covers_the_published_networks(torch_name):
  """Every leaf of our backbone comes from a torchvision tensor of the right shape, and every
  torchvision tensor but the classifier's is used (a stand-in state dict of zeros)."""
  _, variables = _backbone_shapes(torch_name)
  keys = TORCHVISION_KEYS[torch_name]
  state = {k: np.broadcast_to(np.float32(0), shape) for k, shape in keys.items()}
  params, stats = pretrained.load_backbone(torch_name, variables['params'],
                                           variables['batch_stats'], state)
  for ours, loaded in ((variables['params'], params), (variables['batch_stats'], stats)):
    assert (jax.tree.structure(jax.tree.map(lambda x: 0, ours))
            == jax.tree.structure(jax.tree.map(lambda x: 0, loaded)))
    assert all(a.shape == b.shape for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(loaded)))
  used = set(pretrained.backbone_tensor_map(torch_name, variables['params']).values())
  unused = {k.split('.')[0] + ('.' + k.split('.')[1] if k.startswith('features') else '')
            for k in set(keys) - used if not k.endswith('num_batches_tracked')}
  assert unused <= {'fc', 'classifier', 'conv5', 'features.18', 'features.8'}, unused


@pytest.mark.parametrize('name', sorted(FIXTURE_MODELS))
def test_features_equal_torchvision(name):
  """C3/C4/C5 of our backbone with the imported weights equal torchvision's (eval mode)."""
  info = FIXTURE_MODELS[name]
  model, variables = _backbone_shapes(name, info['width_multiplier'], size=info['size'])
  state = pretrained.read_state_dict(str(FIXTURES / f'{name}.pth'))
  params, stats = pretrained.load_backbone(name, variables['params'], variables['batch_stats'],
                                           state)
  with np.load(FIXTURES / f'{name}.npz') as expected:
    out = jax.jit(model.apply)({'params': params, 'batch_stats': stats}, expected['image'])
    for level in ('C3', 'C4', 'C5'):
      scale = np.abs(expected[level]).max()
      np.testing.assert_allclose(out[level], expected[level], atol=1e-4 * scale, rtol=0,
                                 err_msg=f'{name} {level}')


def _tiny_cfg(motion_mode='rgb_of', backbone='mobilenet_v2'):
  cfg = config_lib.load_config(str(pathlib.Path(__file__).parents[1] / 'configs/synthetic/tiny.py'))
  cfg.model.backbone = backbone
  cfg.model.width_multiplier = FIXTURE_MODELS['mobilenet_v2']['width_multiplier']
  cfg.model.depth_multiplier = 1.0                  # the fixtures have every block
  cfg.model.motion_mode = motion_mode
  return cfg


def test_two_streams_and_flow_stem():
  """Both streams get the weights; the 2-channel flow stem gets the RGB kernel's channel mean."""
  cfg = _tiny_cfg()
  model = yolact.build_model(cfg.model, len(cfg.data.categories))
  shapes = jax.eval_shape(lambda r: yolact.init_variables(model, r, 64, 64, 2), jax.random.key(0))
  path = str(FIXTURES / 'mobilenet_v2.pth')
  loaded = pretrained.load_pretrained(shapes, cfg.model, path)
  kernel = pretrained.read_state_dict(path)['features.0.0.weight'].astype(np.float32).transpose(
      2, 3, 1, 0)
  image_stem = loaded['params']['backbone']['stem']['conv']['kernel']
  flow_stem = loaded['params']['motion_backbone']['stem']['conv']['kernel']
  np.testing.assert_array_equal(image_stem, kernel)
  assert flow_stem.shape == kernel.shape[:2] + (2,) + kernel.shape[3:]
  np.testing.assert_allclose(flow_stem, np.repeat(kernel.mean(2, keepdims=True), 2, 2), rtol=1e-6)
  np.testing.assert_array_equal(loaded['params']['motion_backbone']['stage4_0']['project']['conv']
                                ['kernel'], loaded['params']['backbone']['stage4_0']['project']
                                ['conv']['kernel'])
  assert loaded['params']['fpn'] is shapes['params']['fpn']   # the rest keeps its init


def test_wrong_file_errors(tmp_path):
  cfg = _tiny_cfg()
  shapes = {'params': {'backbone': {}}, 'batch_stats': {}}
  with pytest.raises(FileNotFoundError, match=r'nope.pth.*mobilenet_v2-b0353104.pth'):
    pretrained.load_pretrained(shapes, cfg.model, str(tmp_path / 'nope.pth'))
  _, variables = _backbone_shapes('mobilenet_v2', FIXTURE_MODELS['mobilenet_v2']['width_multiplier'])
  shufflenet = pretrained.read_state_dict(str(FIXTURES / 'shufflenet_v2.pth'))
  with pytest.raises(ValueError, match='not torchvision mobilenet_v2 weights: .* missing'):
    pretrained.load_backbone('mobilenet_v2', variables['params'], variables['batch_stats'],
                             shufflenet, 'shufflenet_v2.pth')
  extra = dict(variables['params'],
               stage1_0=dict(variables['params']['stage1_0'], odd={'kernel': np.zeros(3)}))
  with pytest.raises(ValueError, match='1 variables of backbone mobilenet_v2 have no torchvision '
                     r'tensor \(first: params/stage1_0/odd/kernel'):
    pretrained.load_backbone('mobilenet_v2', extra, variables['batch_stats'], {})
  _, wide = _backbone_shapes('mobilenet_v2', 0.5)
  mobilenet = pretrained.read_state_dict(str(FIXTURES / 'mobilenet_v2.pth'))
  with pytest.raises(ValueError, match=r'mobilenet_v2.pth: features.0.0.weight has shape'):
    pretrained.load_backbone('mobilenet_v2', wide['params'], wide['batch_stats'], mobilenet,
                             'mobilenet_v2.pth')


def test_weights_need_the_whole_depth():
  cfg = _tiny_cfg()
  cfg.model.depth_multiplier = 0.5
  with pytest.raises(ValueError, match='model.depth_multiplier is 0.5: set it to 1'):
    pretrained.load_pretrained({'params': {}}, cfg.model, str(FIXTURES / 'mobilenet_v2.pth'))


def test_init_state_loads_model_pretrained():
  cfg = _tiny_cfg(motion_mode='rgb')
  cfg.model.pretrained = str(FIXTURES / 'mobilenet_v2.pth')
  state = train_state.init_state(train_state.make_setup(cfg), jax.random.key(0))
  expected = pretrained.read_state_dict(cfg.model.pretrained)
  np.testing.assert_array_equal(state.params['trunk']['backbone']['stage2_1']['expand']['conv']
                                ['kernel'],
                                expected['features.3.conv.0.0.weight'].transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(state.batch_stats['backbone']['stem']['bn']['var'],
                                expected['features.0.1.running_var'])


def test_fetch_checks_the_hash(tmp_path, capsys):
  source = FIXTURES / 'mobilenet_v2.pth'
  digest = hashlib.sha256(source.read_bytes()).hexdigest()
  good = tmp_path / 'server' / f'mobilenet_v2-{digest[:8]}.pth'
  bad = tmp_path / 'server' / 'mobilenet_v2-00000000.pth'
  good.parent.mkdir()
  shutil.copy(source, good)
  shutil.copy(source, bad)
  weights = tmp_path / 'weights'
  path = pretrained.fetch_torchvision_weights('mobilenet_v2', str(weights), good.as_uri())
  assert path == str(weights / good.name) and pathlib.Path(path).read_bytes() == source.read_bytes()
  good.unlink()    # present now: not downloaded again
  assert pretrained.fetch_torchvision_weights('mobilenet_v2', str(weights), good.as_uri()) == path
  with pytest.raises(ValueError, match='does not start with 00000000'):
    pretrained.fetch_torchvision_weights('mobilenet_v2', str(weights), bad.as_uri())
  assert sorted(p.name for p in weights.iterdir()) == [good.name]
  with pytest.raises(OSError, match=r'download failed .* by hand to .*gone-1234abcd.pth'):
    pretrained.fetch_torchvision_weights('mobilenet_v2', str(weights),
                                         (tmp_path / 'gone-1234abcd.pth').as_uri())
  assert sorted(p.name for p in weights.iterdir()) == [good.name]
  with pytest.raises(ValueError, match='no torchvision weights for backbone'):
    pretrained.fetch_torchvision_weights('vgg16', str(weights))
