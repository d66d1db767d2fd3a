"""Config loading, command-line overrides and the training-config check."""

import ctypes
import json
import os
import pathlib
import subprocess
import sys

import pytest

from imseg_jax import config as config_lib
from imseg_jax import train

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _write_config(tmp_path):
  path = tmp_path / 'exp.py'
  path.write_text(
      'from imseg_jax import config\n'
      'def get_config(arg=None):\n'
      '  c = config.base_config()\n'
      '  c.model.backbone = arg or "mobilenet_v2"\n'
      '  return c\n')
  return str(path)


def test_load_config_with_arg(tmp_path):
  path = _write_config(tmp_path)
  assert config_lib.load_config(path).model.backbone == 'mobilenet_v2'
  assert config_lib.load_config(path + ':resnet50').model.backbone == 'resnet50'


def test_missing_config_file(tmp_path):
  with pytest.raises(FileNotFoundError, match='does not exist'):
    config_lib.load_config(str(tmp_path / 'nope.py'))


def test_overrides_parse_types():
  cfg = config_lib.base_config()
  config_lib.apply_override(cfg, 'train.lr=0.01')
  config_lib.apply_override(cfg, 'config.train.batch_size=8')
  config_lib.apply_override(cfg, 'model.heads=motion,semantic')
  config_lib.apply_override(cfg, 'model.frozen_bn=false')
  config_lib.apply_override(cfg, 'model.backbone=shufflenet_v2')
  config_lib.apply_override(cfg, 'train.lr_steps=(10, 20)')
  assert cfg.train.lr == 0.01 and cfg.train.batch_size == 8
  assert cfg.model.heads == ('motion', 'semantic')
  assert cfg.model.frozen_bn is False
  assert cfg.model.backbone == 'shufflenet_v2'
  assert cfg.train.lr_steps == (10, 20)


def test_unknown_key_lists_valid_keys():
  cfg = config_lib.base_config()
  with pytest.raises(KeyError) as info:
    config_lib.apply_override(cfg, 'train.learning_rate=0.1')
  message = info.value.args[0]
  assert "unknown config key 'train.learning_rate'" in message
  assert 'train.lr' in message and 'model.backbone' in message


def test_bad_value_type():
  cfg = config_lib.base_config()
  with pytest.raises(ValueError, match='train.batch_size'):
    config_lib.apply_override(cfg, 'train.batch_size=abc')


def test_cli_parses_overrides_in_both_forms():
  args, overrides = train.parse_args(['--config', 'x.py:a', '--config.train.lr=0.1',
                                      '--config.model.backbone', 'resnet50'])
  assert args.config == 'x.py:a'
  assert overrides == ['config.train.lr=0.1', 'config.model.backbone=resnet50']


def test_cli_reports_mistyped_key(capsys):
  assert train.main(['--config.train.lrr=1']) == 2
  assert 'valid keys' in capsys.readouterr().err


def test_default_workdir():
  assert train.default_workdir('configs/kitti/rgbof_mobilenet_v2.py:fast') == (
      'workdirs/kitti_rgbof_mobilenet_v2-fast')


def test_check_config_refuses_frozen_batch_norm_without_weights():
  cfg = config_lib.load_config(str(ROOT / 'configs' / 'kitti' / 'rgbof_resnet101.py'))
  config_lib.check_config(cfg)                   # ImageNet weights: frozen BatchNorm is fine
  config_lib.apply_override(cfg, 'model.pretrained=')
  with pytest.raises(ValueError, match='set model.frozen_bn=false'):
    config_lib.check_config(cfg)
  config_lib.apply_override(cfg, 'model.frozen_bn=false')
  config_lib.check_config(cfg)
  config_lib.apply_override(cfg, 'model.freeze_stages=2')
  with pytest.raises(ValueError, match='set model.freeze_stages=0'):
    config_lib.check_config(cfg)
  config_lib.check_config(config_lib.load_config(str(ROOT / 'configs' / 'synthetic' /
                                                     'default.py')))


def test_the_default_is_the_road_scenes_config_with_realism_ego_motion_paste_blur_and_matching():
  synthetic = ROOT / 'configs' / 'synthetic'
  for arg, ego, paste in ((None, 'planar', 1.0), ('rgb', 'none', 0.0), ('rgb_rgb', 'none', 0.0)):
    spec = '' if arg is None else f':{arg}'
    road = config_lib.load_config(str(synthetic / 'road_scenes.py') + spec)
    cfg = config_lib.load_config(str(synthetic / 'default.py') + spec)
    config_lib.check_config(cfg)
    assert cfg.datasets.main.synthetic.realism == 1.0 and cfg.model.ego_motion == ego
    assert cfg.data.augment.paste_prob == paste and road.data.augment.paste_prob == 0.0
    assert cfg.data.augment.paste_speed == ((0.5, 6.0) if paste else (1.0, 6.0))
    assert road.data.augment.paste_speed == (1.0, 6.0)
    assert cfg.data.augment.flow_blur_prob == paste / 2 and road.data.augment.flow_blur_prob == 0
    assert (cfg.loss.pos_iou, cfg.loss.neg_iou) == (0.3, 0.2)
    assert (cfg.model.protonet_upsample, road.model.protonet_upsample) == (4, 2)
    assert road.datasets.main.synthetic.realism == 0.0 and road.model.ego_motion == 'none'
    assert (road.loss.pos_iou, road.loss.neg_iou) == (0.5, 0.4)      # YOLACT's, the ablations'
    cfg.datasets.main.synthetic.realism = 0.0
    cfg.model.ego_motion = 'none'
    cfg.data.augment.paste_prob = 0.0
    cfg.data.augment.paste_speed = (1.0, 6.0)
    cfg.data.augment.flow_blur_prob = 0.0
    cfg.loss.pos_iou, cfg.loss.neg_iou = 0.5, 0.4
    cfg.model.protonet_upsample = 2
    assert cfg.to_dict() == road.to_dict()


def test_training_refuses_frozen_batch_norm_without_weights(repo_root, tmp_path, capsys):
  tiny = str(repo_root / 'configs' / 'synthetic' / 'tiny.py')
  assert train.main(['--config', tiny, '--workdir', str(tmp_path / 'w'),
                     '--config.model.frozen_bn=true']) == 2
  assert 'set model.frozen_bn=false' in capsys.readouterr().err
  assert not (tmp_path / 'w').exists()           # refused before anything is written


def test_a_saved_config_without_newer_keys_loads_with_their_defaults(repo_root, tmp_path):
  from imseg_jax import checkpoints
  cfg = config_lib.load_config(str(repo_root / 'configs' / 'synthetic' / 'tiny.py'))
  saved = cfg.to_dict()
  del saved['model']['drop_path_rate'], saved['eval']['second_threshold']  # keys added later
  del saved['datasets']['main']['synthetic']['flow']
  saved['datasets']['davis'] = dict(saved['datasets']['main'], root='/data/davis')
  (tmp_path / 'config.json').write_text(json.dumps(saved))
  loaded = checkpoints.read_config(str(tmp_path))
  assert loaded.model.drop_path_rate == 0.0 and loaded.eval.second_threshold is False
  assert loaded.datasets.main.synthetic.flow == 'exact'
  assert loaded.datasets.davis.root == '/data/davis'
  assert loaded.model.heads == cfg.model.heads and isinstance(loaded.model.heads, tuple)
  assert loaded.model.anchors.scales == cfg.model.anchors.scales


_STEADY_FAULTS = '''
import resource
from imseg_jax import config
applied = config.reuse_host_memory()
import jax, jax.numpy as jnp

def loss(w, x):
  for _ in range(3):
    x = jax.nn.relu(jax.lax.conv_general_dilated(x, w, (1, 1), 'SAME'))
  return x.sum()

grad = jax.jit(jax.grad(loss))                     # 80 MiB of temporaries in every call
w, x = jnp.full((16, 16, 3, 3), 0.01), jnp.ones((8, 16, 128, 160))
faults = []
for _ in range(30):
  before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
  grad(w, x).block_until_ready()
  faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(applied, sorted(faults[-15:])[7])             # the median of the last 15 calls
'''


@pytest.mark.skipif(not hasattr(ctypes.CDLL(None), 'gnu_get_libc_version'), reason='glibc only')
def test_reuse_host_memory_stops_a_steps_temporaries_faulting_in_on_every_call():
  """A jitted gradient's 80 MiB of temporaries come from mmap and go back on free, so every call
  faults them in again (20,480 pages of 4 KiB); after `reuse_host_memory` (mmap off, and the
  program run from the calling thread, whose heap can hold them) the heap keeps them, and once it
  holds enough blocks (a few calls) most calls fault nothing in."""
  faults = {}
  for value in ('1', '0'):
    env = {**os.environ, 'IMSEG_JAX_REUSE_MEMORY': value, 'JAX_PLATFORMS': 'cpu'}
    out = subprocess.run([sys.executable, '-c', _STEADY_FAULTS], env=env, check=True,
                         capture_output=True, text=True).stdout.split()
    assert out[0] == str(value == '1')
    faults[value] = int(out[1])
  assert faults['1'] < 100, faults
  thp = pathlib.Path('/sys/kernel/mm/transparent_hugepage/enabled')
  if not thp.exists() or '[always]' not in thp.read_text():  # 4 KiB pages, not 2 MiB ones
    assert faults['0'] > 10_000, faults
