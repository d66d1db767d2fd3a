"""The assembled YOLACT model: shapes, parameter trees and counts, one real forward, benchmark CLI.

Shapes and counts use jax.eval_shape (no compile); one tiny model is compiled and run for real.
"""

import functools
import json
import pathlib

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import random_tree
from imseg_jax import anchors as anchors_lib
from imseg_jax import benchmark
from imseg_jax import config as config_lib
from imseg_jax import losses
from imseg_jax import masks as mask_lib
from imseg_jax.models import layers
from imseg_jax.models import pretrained
from imseg_jax.models import two_stream
from imseg_jax.models import yolact

ROOT = pathlib.Path(__file__).resolve().parent.parent
TINY = str(ROOT / 'configs' / 'synthetic' / 'tiny.py')
H, W = 64, 96  # non-square on purpose


def _tiny_model_cfg(**changes):
  cfg = config_lib.load_config(TINY).model
  with cfg.unlocked():
    for key, value in changes.items():
      cfg[key] = value
  return cfg


def _variables(model_cfg, height=H, width=W, num_classes=5):
  """The model's variables as shape structs, without compiling."""
  model = yolact.build_model(model_cfg, num_classes)
  channels = yolact.motion_channels(model_cfg)
  return jax.eval_shape(
      lambda: yolact.init_variables(model, jax.random.key(0), height, width, channels))


def _shapes(model_cfg, height=H, width=W, batch=2, train=False, num_classes=5):
  """(variables, outputs) as shape structs, without compiling."""
  model = yolact.build_model(model_cfg, num_classes)
  channels = yolact.motion_channels(model_cfg)
  variables = _variables(model_cfg, height, width, num_classes)
  image = jax.ShapeDtypeStruct((batch, height, width, 3), jnp.float32)
  motion = jax.ShapeDtypeStruct((batch, height, width, channels), jnp.float32) if channels else None
  # Training with trainable BatchNorm updates its statistics: the outputs come with them.
  mutable = ['batch_stats'] if train and not model_cfg.frozen_bn else False
  apply = lambda v, i, m: model.apply(v, i, m, train=train, mutable=mutable)
  out = jax.eval_shape(apply, variables, image, motion)
  return variables, out[0] if mutable else out


def _check_outputs(out, model_cfg, height, width, batch, num_classes, train):
  num_anchors = anchors_lib.make_anchors(model_cfg, height, width).shape[0]
  k = model_cfg.num_prototypes
  upsample = yolact.protonet_upsample(model_cfg)
  assert out['prototypes'].shape == (batch, *yolact.prototype_shape(height, width, upsample), k)
  assert set(out) == {'prototypes', *model_cfg.heads}
  h3, w3 = yolact.level_shapes(height, width)[0]
  for head in model_cfg.heads:
    c = 1 if head == 'motion' else num_classes
    head_out = out[head]
    assert head_out['box_deltas'].shape == (batch, num_anchors, 4)
    assert head_out['class_logits'].shape == (batch, num_anchors, c + 1)
    assert head_out['mask_coeffs'].shape == (batch, num_anchors, k)
    if train and model_cfg.segm_aux:
      assert head_out['segm_logits'].shape == (batch, h3, w3, c)
    else:
      assert 'segm_logits' not in head_out


def test_sizes_at_550():
  assert yolact.level_shapes(550, 550) == [(69, 69), (35, 35), (18, 18), (9, 9), (5, 5)]
  assert yolact.prototype_shape(550, 550) == (138, 138)
  assert yolact.prototype_shape(64, 100) == (16, 26)
  assert yolact.prototype_shape(550, 550, 4) == (276, 276)


def test_protonet_upsample_4_gives_prototypes_at_stride_2_and_the_loss_masks_follow():
  cfg = _tiny_model_cfg(protonet_upsample=4)
  variables, out = _shapes(cfg, train=True)
  _check_outputs(out, cfg, H, W, 2, 5, train=True)
  assert out['prototypes'].shape[1:3] == (32, 48)                  # 64x96 input: stride 2
  assert losses.mask_sizes(cfg, H, W) == {'masks': (32, 48), 'segm_masks': (8, 12)}
  # The factor changes no parameter: a checkpoint's tree fits either model.
  assert (jax.tree.map(jnp.shape, variables)
          == jax.tree.map(jnp.shape, _variables(_tiny_model_cfg())))
  with pytest.raises(ValueError, match='protonet_upsample must be one of'):
    yolact.build_model(_tiny_model_cfg(protonet_upsample=3), 5)


@pytest.mark.parametrize('backbone', ['resnet50', 'mobilenet_v2', 'shufflenet_v2',
                                      'efficientnet_b0'])
def test_output_shapes_per_backbone(backbone):
  cfg = _tiny_model_cfg(backbone=backbone, heads=('motion', 'semantic'))
  _, out = _shapes(cfg, train=True)
  _check_outputs(out, cfg, H, W, 2, 5, train=True)


FUSION_CASES = [
    ('rgb', False, 'sum_fpn'),
    *(('rgb_of', False, f) for f in ('sum_fpn', 'concat_fpn', 'sum_features', 'concat_features')),
    ('rgb_of', True, 'sum_fpn'),
    ('rgb_of', True, 'concat_features'),
    ('rgb_rgb', False, 'sum_fpn'),
    ('rgb_rgb', True, 'concat_fpn'),
]


@pytest.mark.parametrize('mode,shared,fusion', FUSION_CASES)
def test_modes_and_fusions(mode, shared, fusion):
  cfg = _tiny_model_cfg(motion_mode=mode, shared_streams=shared, fusion=fusion)
  variables, out = _shapes(cfg, batch=1)
  _check_outputs(out, cfg, H, W, 1, 5, train=False)
  params = variables['params']
  two_streams = mode != 'rgb' and not shared
  expected = {'backbone', 'fpn', 'protonet', 'motion_head'}
  if two_streams:
    expected.add('motion_backbone')
    if fusion.endswith('_fpn'):
      expected.add('motion_fpn')
  if mode != 'rgb' and fusion.startswith('concat'):
    expected.add('fusion')
  assert set(params) == expected
  assert set(yolact.backbone_keys(cfg)) == expected & {'backbone', 'motion_backbone'}
  assert params['backbone']['stem']['conv']['kernel'].shape[2] == 3
  if two_streams:
    stem = params['motion_backbone']['stem']['conv']['kernel']
    assert stem.shape[2] == yolact.motion_channels(cfg)


def test_param_tree_does_not_depend_on_train_and_holds_aux_in_heads():
  cfg = _tiny_model_cfg(heads=('motion', 'semantic'))
  model = yolact.build_model(cfg, 5)
  image = jnp.zeros((1, H, W, 3))
  motion = jnp.zeros((1, H, W, 2))
  trees = [jax.eval_shape(lambda train=train: model.init(jax.random.key(0), image, motion,
                                                         train=train))
           for train in (False, True)]
  assert jax.tree.structure(trees[0]) == jax.tree.structure(trees[1])
  params = trees[0]['params']
  fpn, k = cfg.fpn_channels, cfg.num_prototypes
  assert params['motion_head']['segm_aux']['kernel'].shape == (1, 1, fpn, 1)
  assert params['semantic_head']['segm_aux']['kernel'].shape == (1, 1, fpn, 5)
  assert params['semantic_head']['cls']['kernel'].shape == (3, 3, cfg.head_channels, 3 * 6)
  assert params['motion_head']['coeff']['kernel'].shape == (3, 3, cfg.head_channels, 3 * k)
  aux = (fpn + 1) + (fpn * 5 + 5)
  assert yolact.count_params(params, exclude_aux=False) - yolact.count_params(params) == aux
  no_aux = yolact.build_model(_tiny_model_cfg(segm_aux=False), 5)
  tree = jax.eval_shape(lambda: no_aux.init(jax.random.key(0), image, motion, train=True))
  assert 'segm_aux' not in tree['params']['motion_head']


def test_shared_streams_have_single_stream_parameters():
  counts = {}
  for name, changes in {'rgb': dict(motion_mode='rgb'),
                        'ws_of': dict(motion_mode='rgb_of', shared_streams=True),
                        'ws_rgb': dict(motion_mode='rgb_rgb', shared_streams=True),
                        'two': dict(motion_mode='rgb_of')}.items():
    counts[name] = yolact.count_params(_variables(_tiny_model_cfg(**changes))['params'])
  assert counts['ws_of'] == counts['ws_rgb'] == counts['rgb']
  assert counts['two'] > 1.5 * counts['rgb']


# (config file, paper's count in M, the fitted design's count in M); docs/reference.md §1.
PAPER_COUNTS = [
    ('rgb_resnet101', 49.6, 49.59),
    ('rgbrgb_resnet101', 95.9, 95.96),
    ('rgbof_resnet101', 95.9, 95.96),
    ('rgbof_ws_resnet101', 49.6, 49.59),
    ('rgbof_efficientnet', 21.2, 21.57),
    ('rgbof_mobilenet_v2', 12.9, 12.98),
    ('rgbof_shufflenet_v2', 11.1, 11.09),
]


@pytest.mark.parametrize('name,paper,fitted', PAPER_COUNTS)
def test_parameter_counts_match_the_paper(name, paper, fitted):
  cfg = config_lib.load_config(str(ROOT / 'configs' / 'kitti' / f'{name}.py'))
  assert (cfg.data.height, cfg.data.width) == (550, 550) and cfg.model.heads == ('motion',)
  variables = _variables(cfg.model, 550, 550, len(cfg.data.categories))
  millions = yolact.count_params(variables['params']) / 1e6
  print(f'{name}: {millions:.3f}M (paper {paper}M)')
  assert abs(millions - paper) / paper < 0.05
  assert abs(millions - fitted) < 0.01


def test_kitti_configs_share_the_paper_settings():
  names = sorted(p.stem for p in (ROOT / 'configs' / 'kitti').glob('*.py')
                 if p.stem != 'kitti_common')
  assert len(names) == 11
  for name in names:
    cfg = config_lib.load_config(str(ROOT / 'configs' / 'kitti' / f'{name}.py'))
    assert cfg.datasets.main.root == 'data/kitti_instancemotseg'
    assert (cfg.train.batch_size, cfg.train.lr, cfg.train.lr_steps) == (4, 1e-4, (280_000, 600_000))
    assert cfg.train.weight_decay == 5e-4 and cfg.train.momentum == 0.9
    assert cfg.model.pretrained == pretrained.default_weights_path(cfg.model.backbone)
    assert cfg.train.num_steps == 388_000                      # 150 epochs of 10,335 frames / 4
    assert cfg.model.anchors.square_quirk and cfg.model.anchors.size_rule == 'max_size'
    efficientnet = cfg.model.backbone.startswith('efficientnet')
    assert cfg.model.drop_path_rate == (0.2 if efficientnet else 0.0)
    config_lib.check_config(cfg)
    if name == 'rgbof_resnet101':
      assert cfg.model.pretrained == 'weights/resnet101-63fe2227.pth'
    expected_heads = {'multitask': ('semantic', 'motion'), 'semantic': ('semantic',)}
    assert cfg.model.heads == expected_heads.get(name.split('_')[0], ('motion',))
    if name.startswith(('semantic', 'rgb_')):
      assert cfg.model.motion_mode == 'rgb'
    if name.startswith('multitask'):
      davis = config_lib.load_config(str(ROOT / 'configs' / 'kitti' / f'{name}.py') + ':davis')
      assert davis.train.tasks.motion.dataset == 'davis'
      assert davis.train.tasks.semantic.dataset == 'main'
      assert davis.datasets.davis.root == 'data/davis2017_motion'


def test_frozen_stage_prefixes_name_real_parameters():
  cfg = _tiny_model_cfg(freeze_stages=2)
  assert yolact.frozen_stage_prefixes(cfg) == (
      'backbone/stem/', 'backbone/stage1_', 'motion_backbone/stem/', 'motion_backbone/stage1_')
  variables = _variables(cfg)
  paths = ['/'.join(k.key for k in path)
           for path, _ in jax.tree_util.tree_leaves_with_path(variables['params'])]
  for prefix in yolact.frozen_stage_prefixes(cfg):
    assert any(p.startswith(prefix) for p in paths), prefix
  assert yolact.frozen_stage_prefixes(_tiny_model_cfg(freeze_stages=0)) == ()


def test_bad_inputs_and_configs_are_rejected():
  with pytest.raises(ValueError, match='motion_mode'):
    yolact.build_model(_tiny_model_cfg(motion_mode='flow'), 5)
  with pytest.raises(ValueError, match='fusion'):
    yolact.build_model(_tiny_model_cfg(fusion='max_fpn'), 5)
  with pytest.raises(ValueError, match='heads'):
    yolact.build_model(_tiny_model_cfg(heads=('depth',)), 5)
  model = yolact.build_model(_tiny_model_cfg(), 5)
  image = jnp.zeros((1, H, W, 3))
  for motion in (None, jnp.zeros((1, H, W, 3))):
    with pytest.raises(ValueError, match='needs motion'):
      jax.eval_shape(lambda m=motion: model.init(jax.random.key(0), image, m))


def test_layer_impls_share_parameters_and_agree():
  """'slices' and 'xla' models: one parameter tree, the same outputs and gradients. One stream
  (RGB-only): the layers are the same in both, and one stream compiles faster."""
  rgb = dict(backbone='shufflenet_v2', motion_mode='rgb')  # depthwise, 1x1, dense and max pooling
  cfg = _tiny_model_cfg(**rgb)
  models = {impl: yolact.build_model(_tiny_model_cfg(**rgb, layer_impl=impl), 5)
            for impl in ('slices', 'xla')}
  shapes = {impl: jax.eval_shape(lambda m=m: yolact.init_variables(m, jax.random.key(0), 32, 32,
                                                                   0)) for impl, m in models.items()}
  assert jax.tree.structure(shapes['slices']) == jax.tree.structure(shapes['xla'])
  variables = random_tree(shapes['xla'])        # any values: both impls get the same
  rng = np.random.default_rng(0)
  image = jnp.asarray(rng.normal(size=(2, 32, 32, 3)), jnp.float32)

  def loss(model, params):
    out = model.apply({**variables, 'params': params}, image, None)
    return sum(jnp.sum(jnp.sin(x)) for x in jax.tree.leaves(out)), out

  results = {impl: jax.jit(jax.value_and_grad(functools.partial(loss, m), has_aux=True))(
      variables['params']) for impl, m in models.items()}
  (_, out_a), grad_a = results['slices']
  (_, out_b), grad_b = results['xla']
  for a, b in zip(jax.tree.leaves((out_a, grad_a)), jax.tree.leaves((out_b, grad_b))):
    np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-4)
  assert cfg.layer_impl == 'auto'
  with pytest.raises(ValueError, match='layer_impl'):
    yolact.build_model(_tiny_model_cfg(layer_impl='cudnn'), 5)


@pytest.fixture(scope='module')
def tiny_multitask():
  """A real init and a compiled inference forward of the tiny multi-task model, with shared
  streams (one backbone: half the compile time of two)."""
  cfg = config_lib.load_config(f'{TINY}:multitask')
  config_lib.apply_override(cfg, 'model.shared_streams=true')
  model = yolact.build_model(cfg.model, len(cfg.data.categories))
  variables = yolact.init_variables(model, jax.random.key(0), H, W, 2)
  forward = jax.jit(lambda v, i, m: model.apply(v, i, m))
  rng = np.random.default_rng(0)
  image = jnp.asarray(rng.normal(size=(2, H, W, 3)), jnp.float32)
  motion = jnp.asarray(rng.normal(size=(2, H, W, 2)), jnp.float32)
  return cfg, variables, forward, image, motion


def test_real_forward_is_finite(tiny_multitask):
  cfg, variables, forward, image, motion = tiny_multitask
  out = forward(variables, image, motion)
  _check_outputs(out, cfg.model, H, W, 2, 5, train=False)
  for leaf in jax.tree.leaves(out):
    assert np.all(np.isfinite(leaf))
  assert float(out['prototypes'].min()) >= 0.0 and float(out['prototypes'].max()) > 0.0
  coeffs = np.asarray(out['motion']['mask_coeffs'])
  assert np.abs(coeffs).max() <= 1.0 and np.abs(coeffs).max() > 0.0
  # The two images of the batch differ, and so do their predictions.
  assert not np.allclose(out['motion']['class_logits'][0], out['motion']['class_logits'][1])


def test_heads_are_isolated_in_the_param_tree(tiny_multitask):
  _, variables, forward, image, motion = tiny_multitask
  params = dict(variables['params'])
  params['semantic_head'] = jax.tree.map(lambda x: x + 0.5, params['semantic_head'])
  base = forward(variables, image, motion)
  changed = forward({**variables, 'params': params}, image, motion)
  for key in ('box_deltas', 'class_logits', 'mask_coeffs'):
    np.testing.assert_array_equal(base['motion'][key], changed['motion'][key])
    assert not np.allclose(base['semantic'][key], changed['semantic'][key])
  np.testing.assert_array_equal(base['prototypes'], changed['prototypes'])


def test_benchmark_cli_prints_json(tiny_multitask, capsys):
  """Runs on the fixture's model and size, so the jitted init is reused."""
  assert benchmark.main(['--config', f'{TINY}:multitask', '--size', f'{H}x{W}', '--repeats', '1',
                         '--json', '--config.model.shared_streams=true']) == 0
  result = json.loads(capsys.readouterr().out)
  cfg, variables, *_ = tiny_multitask
  out = jax.eval_shape(lambda v: yolact.build_model(cfg.model, 5).apply(
      v, jnp.zeros((1, H, W, 3)), jnp.zeros((1, H, W, 2))), variables)
  params = result['params']
  assert params['total'] == yolact.count_params(variables['params'])
  assert params['trunk'] + params['motion_head'] + params['semantic_head'] == params['total']
  assert params['semantic_head'] == yolact.count_params(variables['params']['semantic_head'])
  assert result['anchors'] == anchors_lib.make_anchors(cfg.model, H, W).shape[0]
  assert result['output_shapes']['motion']['box_deltas'] == list(out['motion']['box_deltas'].shape)
  assert result['flops'] > 0
  for key in ('network', 'postprocess', 'end_to_end'):
    assert result[key]['median_ms'] > 0 and result[key]['min_ms'] <= result[key]['median_ms']
  assert result['fps'] > 0


def test_train_benchmark_cli_prints_json(capsys, cache):
  """The train benchmark's times; with --profile the forward + backward's op time by model part
  and direction: every part is there both ways and the rows add up to the total; with --loop
  the real loop's rates on the config's (generated) training data."""
  assert benchmark.main(['--config', TINY + ':rgb', '--train', '--size', '32x32', '--batch', '2',
                         '--repeats', '1', '--json', '--profile', '--loop', '2']) == 0
  result = json.loads(capsys.readouterr().out)
  loop = result['loop']
  assert loop['steps'] == 2 and loop['batch'] == 2 and loop['tasks'] == ['motion']
  for key in ('loader_samples_per_s', 'loop_images_per_s', 'fixed_images_per_s', 'loop_step_ms',
              'fixed_step_ms'):
    assert loop[key] > 0
  assert loop['loader_share'] == pytest.approx(
      1 - loop['loop_images_per_s'] / loop['fixed_images_per_s'])
  assert loop['train_minutes'] == pytest.approx(4 * 2 / loop['loop_images_per_s'] / 60)
  assert 'images/s' in benchmark.format_loop_report(loop)
  profile = result['profile']
  rows = profile['rows']
  assert sum(r['thread_ms'] for r in rows) == pytest.approx(profile['total_thread_ms'])
  assert profile['total_thread_ms'] > 0 and profile['wall_ms'] > 0
  seen = {(r['direction'], r['part']) for r in rows}
  for part in ('backbone', 'fpn', 'protonet', 'motion_head'):
    assert {('forward', part), ('backward', part)} <= seen
  layers = {r['layer'] for r in rows if r['part'] == 'backbone'}
  assert {'depthwise/conv', 'depthwise/bn', 'expand/conv', 'project/conv'} <= layers
  report = benchmark.format_profile_report(profile)
  assert 'by model part' in report and 'protonet' in report
  ms = result['median_ms']
  assert result['task'] == 'motion' and result['input']['height'] == 32
  for key in ('forward', 'forward_backward', 'loss', 'loss_grad', 'optimizer', 'optimizer_call',
              'step'):
    assert ms[key] > 0 and result['times'][key]['min_ms'] <= ms[key]
  assert ms['backward'] == pytest.approx(ms['forward_backward'] - ms['forward'])
  assert result['backward_over_forward'] == pytest.approx(ms['backward'] / ms['forward'])
  assert 0 < result['loss_optimizer_share']
  assert result['loss_optimizer_share_beyond_call'] == pytest.approx(
      (ms['loss_grad'] + ms['optimizer'] - ms['optimizer_call']) / ms['step'])


def test_benchmark_op_sources_and_parts():
  """A fusion takes its fused root's source, XLA-made ops have none, a loop body's ops count (the
  depthwise kernel gradients' row loops) but not the loop itself, the fused computations'
  instructions do not, and a loop ends an op's module path."""
  hlo = """HloModule m
%fused_computation.1 (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %n = f32[4] negate(%p), metadata={op_name="f/transpose(jvp(Yolact))/protonet/conv3/neg"}
}
%body.5 (t: f32[4]) -> f32[4] {
  %t = f32[4]{0} parameter(0)
  ROOT %b.6 = f32[4]{0} exp(%t), metadata={op_name="Yolact/motion_backbone/dw/while/body/exp"}
}
%cond.7 (u: f32[4]) -> pred[] {
  %u = f32[4]{0} parameter(0)
  ROOT %k.8 = pred[] constant(false)
}
ENTRY %main.2 (a: f32[4]) -> f32[4] {
  %a = f32[4]{0} parameter(0)
  %fusion.1 = f32[4]{0} fusion(%a), kind=kLoop, calls=%fused_computation.1
  %c.3 = f32[4]{0} copy(%fusion.1)
  %while.4 = f32[4]{0} while(%c.3), condition=%cond.7, body=%body.5, metadata={op_name="x"}
  ROOT %w = f32[4] add(%while.4, %a), metadata={op_name="Yolact/backbone/stage2_0/depthwise/conv/while"}
}
"""
  sources = benchmark._op_sources(hlo)
  assert sources['fusion.1'].endswith('protonet/conv3/neg') and sources['c.3'] == ''
  assert 'n' not in sources and 'p' not in sources          # fused computations' instructions
  assert 'while.4' not in sources                           # the loop: its body's ops count
  assert benchmark._op_part(sources['b.6']) == ('forward', 'motion_backbone', 'dw')
  assert benchmark._op_part(sources['fusion.1']) == ('backward', 'protonet', 'conv3')
  assert benchmark._op_part(sources['w']) == ('forward', 'backbone', 'depthwise/conv')
  assert benchmark._op_part('') == ('?', '(no source)', '')


def test_prepare_benchmark_cli_prints_json(capsys, tmp_path):
  args = ['--config', TINY, '--prepare', '--frame-size', '48x64', '--size', '32x32',
          '--frames', '2', '--repeats', '2', '--json']
  assert benchmark.main(args) == 0
  result = json.loads(capsys.readouterr().out)
  assert result['frame'] == [48, 64] and result['output'] == [32, 32] and result['samples'] == 4
  assert result['per_core_samples_per_s'] > 0 and result['wall_samples_per_s'] > 0
  assert result['frame_cache'] == ''
  # With a frame cache the untimed pass decodes the two frames into it.
  assert benchmark.main(args + [f'--config.data.frame_cache={tmp_path}']) == 0
  assert json.loads(capsys.readouterr().out)['frame_cache'] == str(tmp_path)
  assert len(list(tmp_path.glob('*/*.npy'))) == 2


def test_synthetic_train_batch_has_positive_and_negative_frames():
  """Frame i has i % 4 movers; with the losses' mask sizes the masks are the input-size ones
  resized as the training loader resizes them."""
  cfg = config_lib.load_config(TINY)
  batch = benchmark.synthetic_train_batch(cfg, 5)
  assert batch['masks'].shape == (5, cfg.data.max_instances, 64, 64)
  np.testing.assert_array_equal(batch['valid'].sum(axis=1), [0, 1, 2, 3, 0])
  assert (batch['masks'].sum(axis=(2, 3)) > 0).sum() == 6 and batch['moving'].sum() == 6
  sizes = {'masks': (16, 16), 'segm_masks': (8, 8)}
  small = benchmark.synthetic_train_batch(cfg, 5, mask_sizes=sizes)
  for key, size in sizes.items():
    full = batch['masks'].reshape(-1, 64, 64)
    np.testing.assert_array_equal(small[key], np.asarray(mask_lib.image_masks(full, size))
                                  .reshape(5, cfg.data.max_instances, *size))
  np.testing.assert_array_equal(small['image'], batch['image'])


def test_train_parts_take_the_batch_as_arguments():
  """No timed part of the train benchmark closes over the batch, the state or the cotangent (XLA
  would fold what depends on them alone out of the timing): each one's largest constant is at
  most the anchors, which the train step holds as a constant too."""
  cfg = config_lib.load_config(TINY)
  cfg.data.height = cfg.data.width = 32
  task, parts = benchmark.train_parts(cfg, 2)
  assert task == 'motion' and set(parts) == {'forward', 'forward_backward', 'loss', 'loss_grad',
                                             'optimizer', 'optimizer_call', 'step'}
  # optimizer_call gives arrays of the optimizer's results' structure, shapes and dtypes.
  shapes = {name: jax.eval_shape(parts[name][0], *parts[name][1])
            for name in ('optimizer', 'optimizer_call')}
  assert shapes['optimizer'] == shapes['optimizer_call']
  anchors = anchors_lib.make_anchors(cfg.model, 32, 32)
  for name, (fn, args) in parts.items():
    consts = jax.make_jaxpr(fn)(*args).consts
    assert max((np.size(c) for c in consts), default=0) <= anchors.size, name


def test_benchmark_cli_config_errors(tmp_path, capsys):
  assert benchmark.main(['--config', str(tmp_path / 'missing.py')]) == 2
  assert 'missing.py' in capsys.readouterr().err
  assert benchmark.main(['--config', TINY, '--config.model.no_such_key=1']) == 2
  err = capsys.readouterr().err
  assert 'no_such_key' in err and 'valid keys' in err
  with pytest.raises(SystemExit):
    benchmark.main(['--config', TINY, '--profile'])
  assert '--profile profiles the training forward + backward' in capsys.readouterr().err
  with pytest.raises(SystemExit):
    benchmark.main(['--config', TINY, '--loop', '3'])
  assert '--loop STEPS (>= 1) times the training loop: add --train' in capsys.readouterr().err


class _BatchNormOnly(nn.Module):
  """A 'backbone' that is one trainable BatchNorm, so its statistics can be worked out by hand."""

  @nn.compact
  def __call__(self, x, train=False):
    return layers.BatchNorm(frozen=False, name='bn')(x, train)


class _SharedStreams(nn.Module):
  def setup(self):
    self.backbone = _BatchNormOnly()
    self.motion_stream_statistics = two_stream.MotionStreamStatistics()

  def __call__(self, image, motion, train=False):
    return self.backbone(image, train), self.motion_stream_statistics(self.backbone, motion, train)


def test_shared_streams_keep_their_own_batch_norm_statistics():
  net = _SharedStreams()
  image = jnp.array([1.0, 3.0]).reshape(2, 1, 1, 1)     # mean 2, variance 1 (unbiased 2)
  motion = jnp.array([10.0, 30.0]).reshape(2, 1, 1, 1)  # mean 20, variance 100 (unbiased 200)
  variables = net.init(jax.random.key(0), image, motion)
  assert set(variables['batch_stats']) == {'backbone', 'motion_stream_statistics'}
  assert set(variables['params']) == {'backbone'}       # one set of weights

  def loss(params):
    (a, b), updates = net.apply({**variables, 'params': params}, image, motion, train=True,
                                mutable=['batch_stats'])
    return jnp.sum(a[:, 0, 0, 0] * jnp.array([1.0, 2.0]) + b[:, 0, 0, 0] * jnp.array([3.0, 5.0])), (
        a, b, updates)

  grads, (a, b, updates) = jax.grad(loss, has_aux=True)(variables['params'])
  # Each stream normalised by its own batch: both give (-1, 1) (eps 1e-5 aside).
  np.testing.assert_allclose(a.ravel(), [-1, 1], rtol=1e-4)
  np.testing.assert_allclose(b.ravel(), [-1, 1], rtol=1e-4)
  # Running statistics, momentum 0.1 from (0, 1): image 0.1 * 2 and 0.9 + 0.1 * 2; motion
  # 0.1 * 20 and 0.9 + 0.1 * 200. One BatchNorm over both batches would give mean 1.1 in both.
  stats = updates['batch_stats']
  np.testing.assert_allclose(stats['backbone']['bn']['mean'], [0.2], rtol=1e-6)
  np.testing.assert_allclose(stats['backbone']['bn']['var'], [1.1], rtol=1e-6)
  np.testing.assert_allclose(stats['motion_stream_statistics']['bn']['mean'], [2.0], rtol=1e-6)
  np.testing.assert_allclose(stats['motion_stream_statistics']['bn']['var'], [20.9], rtol=1e-6)
  # The shared scale and bias get both streams' gradients: scale -1 + 2 - 3 + 5, bias 1 + 2 + 3 + 5.
  np.testing.assert_allclose(grads['backbone']['bn']['scale'], [3.0], rtol=1e-4)
  np.testing.assert_allclose(grads['backbone']['bn']['bias'], [11.0], rtol=1e-6)
  # Inference normalises each stream with its own running statistics.
  a, b = net.apply({**variables, 'batch_stats': stats}, image, motion)
  np.testing.assert_allclose(a.ravel(), (np.array([1, 3]) - 0.2) / np.sqrt(1.1 + 1e-5), rtol=1e-5)
  np.testing.assert_allclose(b.ravel(), (np.array([10, 30]) - 2.0) / np.sqrt(20.9 + 1e-5),
                             rtol=1e-5)


@pytest.mark.parametrize('shared,frozen', [(True, False), (True, True), (False, False)])
def test_batch_stats_per_stream(shared, frozen):
  cfg = _tiny_model_cfg(shared_streams=shared, frozen_bn=frozen)
  variables, out = _shapes(cfg, batch=1, train=False)
  stats = variables['batch_stats']
  expected = {'backbone'} | ({'motion_stream_statistics'} if shared and not frozen else set()) | (
      set() if shared else {'motion_backbone'})
  assert set(stats) == expected
  for key in expected - {'backbone'}:
    assert jax.tree.structure(stats[key]) == jax.tree.structure(stats['backbone'])
  assert 'motion_stream_statistics' not in variables['params']
  model = yolact.build_model(cfg, 5)
  image = jax.ShapeDtypeStruct((2, H, W, 3), jnp.float32)
  motion = jax.ShapeDtypeStruct((2, H, W, 2), jnp.float32)
  _, updates = jax.eval_shape(lambda v, i, m: model.apply(v, i, m, train=True,
                                                          mutable=['batch_stats']),
                              variables, image, motion)
  assert set(updates['batch_stats']) == expected
