"""`model.dtype`: bfloat16 compute from the float32 parameters of the float32 model, float32
outputs, a forward and a few training steps close to float32's; the key's validation and default.

The tiny config (mobilenet_v2 at width 0.25) runs everything on a 64x64 input.
"""

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imseg_jax import config as config_lib
from imseg_jax import train_state
from imseg_jax import trainer
from imseg_jax.data import datasets
from imseg_jax.models import layers
from imseg_jax.models import yolact
from imseg_jax.models.fpn import XavierConv

TINY = 'configs/synthetic/tiny.py'
H = W = 64


def _config(repo_root, dtype, variant=''):
  cfg = config_lib.load_config(str(repo_root / TINY) + variant)
  config_lib.apply_override(cfg, f'model.dtype={dtype}')
  return cfg


def _inputs(batch=2):
  rng = np.random.default_rng(0)
  image = jnp.asarray(rng.normal(size=(batch, H, W, 3)), jnp.float32)
  motion = jnp.asarray(rng.normal(size=(batch, H, W, 2)), jnp.float32)
  return image, motion


def test_parameters_do_not_depend_on_dtype(repo_root):
  """One variable tree (structure, shapes, float32 everywhere) for both dtypes, so checkpoints and
  pretrained weights serve either."""
  trees = {}
  for dtype in config_lib.DTYPES:
    model = yolact.build_model(_config(repo_root, dtype).model, 5)
    trees[dtype] = jax.eval_shape(
        lambda m=model: yolact.init_variables(m, jax.random.key(0), H, W, 2))
  f32, bf16 = trees['float32'], trees['bfloat16']
  assert jax.tree.structure(f32) == jax.tree.structure(bf16)
  assert jax.tree.leaves(f32) == jax.tree.leaves(bf16)          # ShapeDtypeStructs compare
  assert {leaf.dtype for leaf in jax.tree.leaves(bf16)} == {jnp.dtype(jnp.float32)}


def test_bfloat16_forward_is_float32_out_and_close(repo_root):
  """The float32 model's variables run the bfloat16 model: every convolution and matmul takes
  bfloat16 operands, the outputs are float32 and within bfloat16 error of float32's.

  Inference mode: with training-mode BatchNorm a random tiny network on a batch of 2 is chaotic
  (a 4e-3 relative input perturbation moves float32's own outputs by 10-70%).
  """
  image, motion = _inputs()
  models = {d: yolact.build_model(_config(repo_root, d).model, 5) for d in config_lib.DTYPES}
  variables = yolact.init_variables(models['float32'], jax.random.key(0), H, W, 2)
  forward = {d: jax.jit(functools.partial(m.apply, train=False)) for d, m in models.items()}

  hlo = forward['bfloat16'].lower(variables, image, motion).as_text()
  products = [line for line in hlo.splitlines()
              if re.search(r'stablehlo\.(convolution|dot_general)', line)]
  assert products and all('f32' not in line for line in products), products[:3]

  out_f32 = forward['float32'](variables, image, motion)
  out_bf16 = forward['bfloat16'](variables, image, motion)
  assert jax.tree.structure(out_f32) == jax.tree.structure(out_bf16)
  for a, b in zip(jax.tree.leaves(out_f32), jax.tree.leaves(out_bf16)):
    assert b.dtype == jnp.float32
    np.testing.assert_allclose(b, a, atol=5e-2 * float(jnp.max(jnp.abs(a))))


def test_bfloat16_training_steps_track_float32(repo_root, cache):
  """Three steps of the tiny config from one initial state on one synthetic batch: finite in
  bfloat16, loss and gradient norm close to float32's, the state float32 throughout.

  Frozen BatchNorm, as with pretrained weights: with trainable BatchNorm the random tiny network
  on a batch of 2 is chaotic (a 4e-3 relative input perturbation already moves float32's third
  loss by 8%); `test_bfloat16_layers_keep_float32_statistics_and_gradients` covers trainable
  BatchNorm. The RGB-only model (its step compiles in less time than two streams'); the
  forward test above covers the two-stream one.
  """
  configs = {}
  for dtype in config_lib.DTYPES:
    cfg = _config(repo_root, dtype, ':rgb')
    config_lib.apply_override(cfg, 'model.frozen_bn=true')
    configs[dtype] = datasets.resolve_datasets(cfg)
  batch = trainer.model_batch(next(trainer.make_train_iterators(configs['float32'])['motion']))
  metrics, states = {}, {}
  for dtype, cfg in configs.items():
    setup = train_state.make_setup(cfg)
    state = train_state.init_state(setup, jax.random.key(0))
    step = jax.jit(functools.partial(trainer.train_step, setup, task='motion'))
    metrics[dtype] = []
    for i in range(3):
      state, step_metrics = step(state, batch, jax.random.key(i))
      metrics[dtype].append(jax.device_get(step_metrics))
    states[dtype] = state
  for key, rtol in (('loss', 1e-2), ('grad_norm', 1e-1)):
    np.testing.assert_allclose([m[key] for m in metrics['bfloat16']],
                               [m[key] for m in metrics['float32']], rtol=rtol)
  assert all(int(m['nonfinite']) == 0 for m in metrics['bfloat16'])
  trained = states['bfloat16']
  assert {leaf.dtype for leaf in jax.tree.leaves((trained.params, trained.batch_stats))} == {
      jnp.dtype(jnp.float32)}


_BLOCKS = {
    'pointwise_bn': lambda dtype: layers.ConvBN(16, 1, frozen_bn=False, dtype=dtype),
    'depthwise_bn': lambda dtype: layers.ConvBN(16, 3, depthwise=True, frozen_bn=False,
                                                dtype=dtype),
    'conv_bias': lambda dtype: XavierConv(16, 3, dtype=dtype),
}


@pytest.mark.parametrize('name', list(_BLOCKS))
def test_bfloat16_layers_keep_float32_statistics_and_gradients(name):
  """Training-mode layers in bfloat16 (1x1 matmul and depthwise shifted slices with their custom
  kernel gradients, trainable BatchNorm, a biased conv): bfloat16 output; float32 batch statistics
  and parameter gradients, all close to float32's (a bias or BatchNorm gradient summed in
  bfloat16 would be off by tens of percent)."""
  x = jnp.asarray(np.random.default_rng(0).normal(1.0, 1.0, size=(2, 16, 16, 16)), jnp.float32)
  args = (x,) if name == 'conv_bias' else (x, True)   # BatchNorm in training mode
  results = {}
  for dtype in (jnp.float32, jnp.bfloat16):
    block = _BLOCKS[name](dtype)
    variables = block.init(jax.random.key(0), x)

    def loss(params, block=block, variables=variables):
      y, updates = block.apply({**variables, 'params': params}, *args, mutable=['batch_stats'])
      return jnp.sum(jnp.sin(y.astype(jnp.float32))), (y, updates)

    with layers.layer_impl('slices'):
      (_, (y, stats)), grads = jax.value_and_grad(loss, has_aux=True)(variables['params'])
    results[dtype] = y, stats, grads
  (y32, stats32, grads32), (y16, stats16, grads16) = results[jnp.float32], results[jnp.bfloat16]
  assert y16.dtype == jnp.bfloat16
  np.testing.assert_allclose(y16.astype(jnp.float32), y32, atol=3e-2 * float(jnp.max(jnp.abs(y32))))
  assert jax.tree.structure((stats32, grads32)) == jax.tree.structure((stats16, grads16))
  for a, b in zip(jax.tree.leaves((stats32, grads32)), jax.tree.leaves((stats16, grads16))):
    assert b.dtype == jnp.float32
    np.testing.assert_allclose(b, a, atol=3e-2 * float(jnp.max(jnp.abs(a))))


def test_dtype_key_is_validated_and_defaults_to_float32(repo_root):
  assert config_lib.base_config().model.dtype == 'float32'
  # A saved config from before the key existed loads with the default.
  saved = config_lib.base_config().to_dict()
  del saved['model']['dtype']
  assert config_lib.with_defaults(saved).model.dtype == 'float32'
  cfg = _config(repo_root, 'float16')
  with pytest.raises(ValueError, match=r"model\.dtype 'float16'; valid: float32, bfloat16"):
    config_lib.check_config(cfg)
  with pytest.raises(ValueError, match=r'model\.dtype'):
    yolact.build_model(cfg.model, 5)
