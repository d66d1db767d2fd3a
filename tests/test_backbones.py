"""Backbones: output levels, strides and channels, exact parameter counts, BatchNorm modes,
EfficientNet's stochastic depth."""

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imseg_jax.models import backbones
from imseg_jax.models.backbones import efficientnet

# torchvision's totals minus the excluded parts (classifier, final 1x1 conv + BN).
PARAM_COUNTS = {
    'resnet50': 23_508_032,         # 25,557,032 - fc
    'resnet101': 42_500_160,        # 44,549,160 - fc
    'mobilenet_v2': 1_811_712,      # 3,504,872 - 1x1 conv to 1280 + BN - classifier
    'shufflenet_v2': 776_420,       # 2,278,604 - conv5 + BN - fc
    'efficientnet_b0': 3_595_388,   # 5,288,548 - 320->1280 conv + BN - classifier
    'efficientnet_b1': 6_101_024,   # 7,794,184 - 320->1280 conv + BN - classifier
    'efficientnet_b2': 7_202_562,   # 9,109,994 - 352->1408 conv + BN - classifier
    'efficientnet_b3': 10_103_336,  # 12,233,232 - 384->1536 conv + BN - classifier
}
STRIDES = {'C3': 8, 'C4': 16, 'C5': 32}


def _shapes(name, input_shape, width_multiplier=1.0):
  """(output shapes, variable shapes) by abstract evaluation (nothing is compiled)."""
  model = backbones.get_backbone(name, width_multiplier=width_multiplier)
  x = jax.ShapeDtypeStruct(input_shape, jnp.float32)
  return jax.eval_shape(model.init_with_output, jax.random.key(0), x)


def _count(tree):
  return sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(tree))


def test_names():
  assert set(PARAM_COUNTS) == set(backbones.BACKBONES)
  with pytest.raises(ValueError, match='resnet101'):
    backbones.get_backbone('resnet18')
  with pytest.raises(ValueError, match='efficientnet_b0'):
    backbones.feature_channels('vgg16')
  with pytest.raises(ValueError, match='width_multiplier'):
    backbones.get_backbone('mobilenet_v2', width_multiplier=0.0)


@pytest.mark.parametrize('name', backbones.BACKBONES)
def test_levels_params_and_stages(name):
  outputs, variables = _shapes(name, (2, 33, 47, 3))
  assert _count(variables['params']) == PARAM_COUNTS[name]
  channels = dict(zip(('C3', 'C4', 'C5'), backbones.feature_channels(name)))
  assert set(outputs) == set(STRIDES)
  for level, stride in STRIDES.items():
    assert outputs[level].shape == (2, -(-33 // stride), -(-47 // stride), channels[level])
  # Top-level keys are the stem and stages 1, 2, ... with no gap.
  stages = {backbones.param_stage(key) for key in variables['params']}
  assert stages == set(range(len(stages)))


@pytest.mark.parametrize('name', ['resnet50', 'mobilenet_v2', 'shufflenet_v2', 'efficientnet_b2'])
def test_thin_variant_with_flow_input_and_frozen_bn(name):
  model = backbones.get_backbone(name, width_multiplier=0.25, frozen_bn=True)
  x = jax.ShapeDtypeStruct((1, 65, 40, 2), jnp.float32)
  variables = jax.eval_shape(model.init, jax.random.key(0), x)
  # Training with frozen BatchNorm writes no batch_stats (flax would raise: they are immutable).
  outputs = jax.eval_shape(lambda v, x: model.apply(v, x, train=True), variables, x)
  stem_kernels = [leaf for leaf in jax.tree.leaves(variables['params']['stem']) if leaf.ndim == 4]
  assert stem_kernels[0].shape[2] == 2
  assert _count(variables['params']) < PARAM_COUNTS[name] / 4
  c3, c4, c5 = backbones.feature_channels(name, 0.25)
  assert outputs['C3'].shape == (1, 9, 5, c3)
  assert outputs['C4'].shape == (1, 5, 3, c4)
  assert outputs['C5'].shape == (1, 3, 2, c5)


def test_feature_channels_scale():
  assert backbones.feature_channels('mobilenet_v2', 0.5) == (16, 48, 160)
  assert backbones.feature_channels('resnet50', 0.25) == (128, 256, 512)
  assert backbones.feature_channels('shufflenet_v2', 0.5) == (58, 116, 232)
  assert backbones.feature_channels('efficientnet_b1') == (40, 112, 320)


def test_param_stage():
  assert backbones.param_stage('stem') == 0
  assert backbones.param_stage('stage12_3') == 12
  with pytest.raises(ValueError, match='stage'):
    backbones.param_stage('fpn')


def _random_variables(shapes):
  """Variables for `shapes` without compiling an init: He-scaled kernels, unit BN statistics."""
  rng = np.random.default_rng(0)

  def fill(path, leaf):
    name = path[-1].key
    if name == 'kernel':
      fan_in = math.prod(leaf.shape[:-1])
      return rng.standard_normal(leaf.shape).astype(np.float32) * np.sqrt(2 / fan_in)
    return np.ones(leaf.shape, np.float32) if name in ('scale', 'var') else np.zeros(
        leaf.shape, np.float32)

  return jax.tree_util.tree_map_with_path(fill, shapes)


@pytest.mark.parametrize('name,frozen', [('mobilenet_v2', True), ('shufflenet_v2', False)])
def test_tiny_forward_and_batch_stats(name, frozen):
  """A real training-mode forward: finite outputs; batch_stats updated unless BN is frozen."""
  model = backbones.get_backbone(name, width_multiplier=0.25, frozen_bn=frozen)
  x = np.random.default_rng(1).standard_normal((2, 32, 32, 3)).astype(np.float32)
  variables = _random_variables(jax.eval_shape(model.init, jax.random.key(0), x))
  outputs, updates = jax.jit(
      lambda v, x: model.apply(v, x, train=True, mutable=['batch_stats']))(variables, x)
  for level, stride in STRIDES.items():
    assert outputs[level].shape[1:3] == (32 // stride, 32 // stride)
    assert np.isfinite(outputs[level]).all() and np.abs(outputs[level]).max() > 0
  changed = jax.tree.leaves(jax.tree.map(lambda a, b: bool(np.any(a != b)),
                                         variables['batch_stats'], updates['batch_stats']))
  assert not any(changed) if frozen else all(changed)


def test_depth_multiplier_keeps_the_first_blocks_of_each_stage():
  x = jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32)
  blocks = lambda name, depth: sorted(k for k in jax.eval_shape(
      backbones.get_backbone(name, width_multiplier=0.25, depth_multiplier=depth).init,
      jax.random.key(0), x)['params'] if k.startswith('stage'))
  assert len(blocks('mobilenet_v2', 1.0)) == 17              # 1 + 2 + 3 + 4 + 3 + 3 + 1
  assert blocks('mobilenet_v2', 0.25) == [f'stage{s}_0' for s in range(1, 8)]
  assert len(blocks('mobilenet_v2', 0.5)) == 1 + 1 + 2 + 2 + 2 + 2 + 1    # ceil(n / 2)
  assert len(blocks('resnet50', 0.5)) == 2 + 2 + 3 + 2          # 3, 4, 6, 3 blocks
  assert len(blocks('shufflenet_v2', 0.25)) == 1 + 2 + 1        # 4, 8, 4 blocks
  assert len(blocks('efficientnet_b1', 0.5)) == 1 + 2 + 2 + 2 + 2 + 3 + 1   # of 2, 3, 3, 4, 4, 5, 2
  with pytest.raises(ValueError, match=r'depth_multiplier must be in \(0, 1\]'):
    backbones.get_backbone('mobilenet_v2', depth_multiplier=0)


def _drop_path_rates(name, rate):
  """{block name: stochastic depth rate} of every MBConv of an EfficientNet, read while it runs."""
  rates = {}

  def record(next_fun, args, kwargs, context):
    if isinstance(context.module, efficientnet.MBConv) and context.method_name == '__call__':
      rates[context.module.name] = context.module.drop_path
    return next_fun(*args, **kwargs)

  model = backbones.get_backbone(name, width_multiplier=0.25, drop_path_rate=rate)
  with nn.intercept_methods(record):
    jax.eval_shape(model.init, jax.random.key(0), jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32))
  return rates


def test_efficientnet_drop_path_rates_grow_linearly_over_blocks():
  # B0 has 1 + 2 + 2 + 3 + 3 + 4 + 1 = 16 blocks; block i (from 0, over all stages) gets 0.2 i / 16.
  rates = _drop_path_rates('efficientnet_b0', 0.2)
  assert len(rates) == 16
  assert rates['stage1_0'] == 0.0
  assert rates['stage2_1'] == pytest.approx(0.2 * 2 / 16)
  assert rates['stage6_3'] == pytest.approx(0.2 * 14 / 16)
  assert rates['stage7_0'] == pytest.approx(0.2 * 15 / 16)
  # B1 (depth x1.1, ceil): 2 + 3 + 3 + 4 + 4 + 5 + 2 = 23 blocks; its last is block 22.
  rates = _drop_path_rates('efficientnet_b1', 0.2)
  assert len(rates) == 23 and rates['stage7_1'] == pytest.approx(0.2 * 22 / 23)


def test_mbconv_drop_path_drops_whole_samples_and_rescales():
  block = efficientnet.MBConv(8, 3, 1, 2, drop_path=0.5, frozen_bn=True)
  x = jnp.asarray(np.random.default_rng(0).standard_normal((8, 4, 4, 8)), jnp.float32)
  variables = _random_variables(jax.eval_shape(block.init, jax.random.key(0), x))
  branch = block.apply(variables, x) - x                          # inference: x + branch
  out = block.apply(variables, x, train=True, rngs={'dropout': jax.random.key(1)})
  dropped = [bool(np.allclose(out[i], x[i], atol=1e-6)) for i in range(8)]
  for i in range(8):                                              # kept: x + branch / (1 - 0.5)
    if not dropped[i]:
      np.testing.assert_allclose(out[i], x[i] + 2 * branch[i], rtol=1e-5, atol=1e-5)
  assert 0 < sum(dropped) < 8
  assert np.abs(branch).max() > 0


def test_drop_path_needs_efficientnet_and_a_dropout_rng():
  with pytest.raises(ValueError, match='model.drop_path_rate'):
    backbones.get_backbone('resnet50', drop_path_rate=0.2)
  with pytest.raises(ValueError, match='model.drop_path_rate'):
    backbones.get_backbone('efficientnet_b0', drop_path_rate=1.0)
  model = backbones.get_backbone('efficientnet_b0', width_multiplier=0.25, drop_path_rate=0.2)
  x = jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32)
  variables = jax.eval_shape(model.init, jax.random.key(0), x)
  with pytest.raises(ValueError, match="'dropout' rng"):
    jax.eval_shape(lambda v, x: model.apply(v, x, train=True), variables, x)
  jax.eval_shape(lambda v, x: model.apply(v, x, train=False), variables, x)
