"""Fast CPU layers equal the reference XLA convolutions, in values and gradients."""

import functools
import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imseg_jax.models import cpu_kernels, layers


def _reference_conv(x, kernel, strides, padding, groups=1):
  return jax.lax.conv_general_dilated(
      x, kernel, (strides, strides), ((padding, padding), (padding, padding)),
      dimension_numbers=('NHWC', 'HWIO', 'NHWC'), feature_group_count=groups)


def _normal(shape, seed=0):
  return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


@functools.partial(jax.jit, static_argnums=0)
def _values_and_grads(fn, x, kernel):
  """fn(x, kernel), and the gradients of <fn(x, kernel), g> for a fixed random g."""
  out, vjp = jax.vjp(fn, x, kernel)
  return out, vjp(jnp.cos(jnp.arange(out.size, dtype=out.dtype)).reshape(out.shape))


def _assert_same(fast, reference, x, kernel):
  out, (gx, gk) = _values_and_grads(fast, x, kernel)
  ref, (rx, rk) = _values_and_grads(reference, x, kernel)
  assert out.shape == ref.shape
  np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(gx, rx, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(gk, rk, rtol=1e-5, atol=1e-4)
  return out.shape


@pytest.fixture(params=['cpu_kernel', 'xla'])
def kernel_grad(request, monkeypatch):
  """The depthwise kernel gradient by the project's CPU kernel (cpu_kernels.py), or as XLA ops
  in row blocks of a few rows, so several blocks (and a padded last one) are exercised on small
  inputs."""
  if request.param == 'xla':
    monkeypatch.setattr(cpu_kernels, 'available', lambda: False)
    monkeypatch.setattr(layers, '_GRAD_BLOCK_BYTES', 1000)
  else:
    assert cpu_kernels.available(), 'the CPU kernel did not build (see the warning)'
  return request.param


@pytest.mark.parametrize('size', [(11, 8), (10, 13)])
@pytest.mark.parametrize('kernel_size', [3, 5])
@pytest.mark.parametrize('strides', [1, 2])
def test_depthwise_matches_grouped_conv(size, kernel_size, strides, kernel_grad):
  channels = 11      # one block of 8 channels in the CPU kernel and 3 left over
  x = _normal((2, *size, channels))
  kernel = _normal((kernel_size, kernel_size, 1, channels), seed=1)
  pad = kernel_size // 2
  shape = _assert_same(lambda a, b: layers.depthwise_conv(a, b, strides),
                       lambda a, b: _reference_conv(a, b, strides, pad, channels), x, kernel)
  assert shape[1:3] == tuple(-(-n // strides) for n in size)  # ceil(n / strides)


def test_depthwise_explicit_padding():
  x = _normal((1, 9, 7, 4))
  kernel = _normal((3, 3, 1, 4), seed=1)
  _assert_same(lambda a, b: layers.depthwise_conv(a, b, 2, padding=0),
               lambda a, b: _reference_conv(a, b, 2, 0, 4), x, kernel)


@pytest.mark.parametrize('kernel_size, strides, padding', [(1, 1, 0), (7, 2, 3), (3, 2, 0)])
def test_cpu_kernel_grad_equals_the_float64_sum(kernel_size, strides, padding):
  """cpu_kernels.depthwise_kernel_grad against the definition: per tap, the sum over B, H, W of
  the padded input that tap sees times g, in float64."""
  assert cpu_kernels.available(), 'the CPU kernel did not build (see the warning)'
  x = _normal((2, 13, 10, 17))
  xp = np.pad(x, ((0, 0), (padding,) * 2, (padding,) * 2, (0, 0)))
  ho, wo = ((n - kernel_size) // strides + 1 for n in xp.shape[1:3])
  g = _normal((2, ho, wo, 17), seed=1)
  want = np.stack([(xp[:, i:i + strides * (ho - 1) + 1:strides,
                       j:j + strides * (wo - 1) + 1:strides].astype(np.float64) * g).sum((0, 1, 2))
                   for i in range(kernel_size) for j in range(kernel_size)])
  got = jax.jit(cpu_kernels.depthwise_kernel_grad, static_argnums=(2, 3))(
      xp, g, kernel_size, strides)
  assert got.shape == (kernel_size ** 2, 17) and got.dtype == jnp.float32
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match='kernel size 4'):
    cpu_kernels.depthwise_kernel_grad(xp, g, 4, strides)


def test_cpu_kernel_falls_back_with_a_reason(monkeypatch, tmp_path):
  """Switched off, without a compiler or with a failing one, `available()` is False, says why
  (but not when switched off) and leaves no file behind; the library's path follows
  $IMSEG_JAX_KERNEL_DIR and the compiler."""
  build = cpu_kernels.available.__wrapped__
  monkeypatch.setenv('IMSEG_JAX_KERNEL_DIR', str(tmp_path))
  monkeypatch.setenv('IMSEG_JAX_CPU_KERNELS', '0')
  assert build() is False
  monkeypatch.delenv('IMSEG_JAX_CPU_KERNELS')
  monkeypatch.setattr(cpu_kernels, '_compiler', lambda: None)
  with pytest.warns(UserWarning, match='no C\\+\\+ compiler'):
    assert build() is False
  monkeypatch.setattr(cpu_kernels, '_compiler', lambda: '/bin/false')
  with pytest.warns(UserWarning, match='could not build.*/bin/false'):
    assert build() is False
  assert list(tmp_path.iterdir()) == []
  assert cpu_kernels.library_path('/bin/false').parent == tmp_path
  assert cpu_kernels.library_path('/bin/false') != cpu_kernels.library_path('/usr/bin/g++')


@pytest.mark.parametrize('strides', [1, 2])
def test_pointwise_matches_conv(strides):
  x = _normal((2, 9, 6, 5))
  kernel = _normal((1, 1, 5, 7), seed=1)
  _assert_same(lambda a, b: layers.conv(a, b, strides),
               lambda a, b: _reference_conv(a, b, strides, 0), x, kernel)


def test_dense_conv_pads_symmetrically():
  x = _normal((1, 9, 8, 3))
  kernel = _normal((3, 3, 3, 4), seed=1)
  out = layers.conv(x, kernel, 2)
  assert out.shape == (1, 5, 4, 4)
  # Output (0, 0) sees input rows/cols -1..1: the top-left 2x2 of x with the kernel's last 2x2.
  expected = jnp.einsum('hwc,hwco->o', x[0, :2, :2], kernel[1:, 1:])
  np.testing.assert_allclose(out[0, 0, 0], expected, rtol=1e-5, atol=1e-5)


def test_param_shapes_match_flax_conv():
  x = jnp.zeros((1, 8, 8, 6))
  for ours, theirs in [
      (layers.Conv(5, 3, use_bias=True), nn.Conv(5, (3, 3), use_bias=True)),
      (layers.PointwiseConv(5), nn.Conv(5, (1, 1), use_bias=False)),
      (layers.DepthwiseConv(5), nn.Conv(6, (5, 5), feature_group_count=6, use_bias=False)),
  ]:
    a = jax.eval_shape(ours.init, jax.random.key(0), x)['params']
    b = jax.eval_shape(theirs.init, jax.random.key(0), x)['params']
    assert jax.tree.map(lambda s: s.shape, a) == jax.tree.map(lambda s: s.shape, b)


def test_max_pool_matches_flax():
  x = _normal((2, 11, 8, 3))
  out = layers.max_pool(x, 3, 2)
  ref = nn.max_pool(x, (3, 3), (2, 2), padding=((1, 1), (1, 1)))
  assert out.shape == (2, 6, 4, 3)
  np.testing.assert_array_equal(out, ref)


def _under(impl, fn):
  """fn traced with layer formulation `impl`."""
  def wrapped(*args):
    with layers.layer_impl(impl):
      return fn(*args)
  return wrapped


@pytest.mark.parametrize('op, kernel_shape', [
    (lambda x, k: layers.depthwise_conv(x, k, 1), (3, 3, 1, 4)),
    (lambda x, k: layers.depthwise_conv(x, k, 2), (5, 5, 1, 4)),
    (lambda x, k: layers.conv(x, k, 2), (1, 1, 4, 6)),
    (lambda x, k: layers.conv(x, k, 1), (3, 3, 4, 6)),
    (lambda x, k: layers.max_pool(x * k.sum(), 3, 2), (1, 1, 1, 1)),
])
def test_layer_impls_agree_in_values_and_gradients(op, kernel_shape):
  x = _normal((2, 9, 7, 4))
  kernel = _normal(kernel_shape, seed=1)
  _assert_same(_under('slices', op), _under('xla', op), x, kernel)
  with layers.layer_impl('auto'):
    assert layers._use_slices() == (jax.default_backend() == 'cpu')
  with pytest.raises(ValueError, match='layer_impl'):
    with layers.layer_impl('cudnn'):
      pass


def _batchnorm_train_step(frozen, x):
  """Init, set running statistics (mean 1, var 4), apply once in training mode."""
  bn = layers.BatchNorm(frozen=frozen)
  params = bn.init(jax.random.key(0), x)['params']
  stats = {'mean': jnp.ones(3), 'var': jnp.full(3, 4.0)}
  out, updates = jax.jit(lambda p, s, x: bn.apply(
      {'params': p, 'batch_stats': s}, x, train=True, mutable=['batch_stats']))(params, stats, x)
  return bn, params, out, updates['batch_stats']


def test_batchnorm_frozen_uses_running_stats_in_training():
  x = 3.0 + 2.0 * _normal((4, 5, 5, 3))
  _, _, out, stats = _batchnorm_train_step(True, x)
  np.testing.assert_array_equal(stats['mean'], np.ones(3))
  np.testing.assert_array_equal(stats['var'], np.full(3, 4.0))
  np.testing.assert_allclose(out, (x - 1) / np.sqrt(4 + 1e-5), rtol=1e-5, atol=1e-6)


def test_batchnorm_training_updates_running_stats():
  x = 3.0 + 2.0 * _normal((4, 5, 5, 3))
  count = x.size // 3
  bn, params, out, stats = _batchnorm_train_step(False, x)
  mean, var = x.mean(axis=(0, 1, 2)), x.var(axis=(0, 1, 2))
  np.testing.assert_allclose(stats['mean'], 0.9 + 0.1 * mean, rtol=1e-5)
  np.testing.assert_allclose(stats['var'], 3.6 + 0.1 * var * count / (count - 1), rtol=1e-5)
  np.testing.assert_allclose(out.mean(axis=(0, 1, 2)), 0.0, atol=1e-5)
  np.testing.assert_allclose(out.std(axis=(0, 1, 2)), 1.0, rtol=1e-3)
  # Not training: the running statistics normalise.
  eval_out = jax.jit(bn.apply)({'params': params, 'batch_stats': stats}, x)
  np.testing.assert_allclose(
      eval_out, (x - stats['mean']) / np.sqrt(stats['var'] + 1e-5), rtol=1e-5, atol=1e-5)


def test_batchnorm_training_gradients_equal_autodiff_of_the_batch_statistics():
  """The training BatchNorm's closed-form gradient against autodiff of the textbook layer."""
  x = 3.0 + 2.0 * _normal((4, 5, 6, 3))
  weights = _normal((4, 5, 6, 3))
  scale, bias = jnp.array([0.5, -1.5, 2.0]), jnp.array([0.1, 0.2, -0.3])

  def textbook(x, scale, bias):
    mean = x.mean(axis=(0, 1, 2))
    var = jnp.square(x - mean).mean(axis=(0, 1, 2))
    return (x - mean) / jnp.sqrt(var + 1e-5) * scale + bias

  bn = layers.BatchNorm(frozen=False)
  stats = bn.init(jax.random.key(0), x)['batch_stats']

  def ours(x, scale, bias):
    out, _ = bn.apply({'params': {'scale': scale, 'bias': bias}, 'batch_stats': stats}, x,
                      train=True, mutable=['batch_stats'])
    return out

  def loss(f):
    return lambda *args: jnp.sum(jnp.tanh(f(*args)) * weights)

  expected = jax.grad(loss(textbook), (0, 1, 2))(x, scale, bias)
  got = jax.jit(jax.grad(loss(ours), (0, 1, 2)))(x, scale, bias)
  for e, g in zip(expected, got):
    np.testing.assert_allclose(g, e, rtol=1e-4, atol=1e-5 * float(jnp.abs(e).max()))


def test_make_divisible():
  assert layers.make_divisible(32) == 32
  assert layers.make_divisible(32 * 0.35) == 16  # 8 would lose more than 10%
  assert layers.make_divisible(1280 * 1.1) == 1408
  assert layers.make_divisible(320 * 1.2) == 384
  assert layers.make_divisible(2) == 8


def test_compiler_options_move_dense_conv_gradients_off_ynnpack():
  """On XLA:CPU the model's jits keep YNNPACK for dots and reductions only: a dense convolution
  and its gradients then compile to XLA's own convolutions, with the same values."""
  options = layers.compiler_options()
  if jax.default_backend() != 'cpu':
    assert options is None
    return
  if options is None:   # (the None path itself: the test below)
    pytest.skip("this jaxlib's XLA:CPU does not know the YNN fusion option")
  assert options == layers._CPU_COMPILER_OPTIONS
  # 32 channels: jaxlib 0.10's YNNPACK takes convolutions of this size, not the smaller ones.
  x, kernel = _normal((1, 8, 10, 32)), _normal((3, 3, 32, 32), seed=1)

  def grads(x, kernel):
    def dot(x, k):
      y = layers.conv(x, k)
      return jnp.sum(y * jnp.cos(jnp.arange(y.size, dtype=y.dtype)).reshape(y.shape))
    return jax.grad(dot, argnums=(0, 1))(x, kernel)

  plain = jax.jit(grads).lower(x, kernel).compile()
  ours = jax.jit(grads, compiler_options=options).lower(x, kernel).compile()
  for a, b in zip(plain(x, kernel), ours(x, kernel)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * np.abs(b).max())
  # (Without the options jaxlib 0.10 puts these convolutions in YNNPACK fusions; whether it does
  # may depend on the CPU, so only the options' side is asserted.)
  assert _convolutions_in_ynn(ours.as_text()) == 0


def _convolutions_in_ynn(hlo_text: str) -> int:
  """How many YNNPACK fusions of an optimised HLO module compute a convolution."""
  bodies = dict(re.findall(r'\n%([\w.\-]+) [^\n]*\{\n(.*?)\n\}', hlo_text, re.S))
  called = re.findall(r'kind=kCustom, calls=%([\w.\-]+)[^\n]*__ynn_fusion', hlo_text)
  return sum(' convolution(' in bodies.get(name, '') for name in called)


def test_compiler_options_none_where_xla_lacks_the_option(monkeypatch):
  monkeypatch.setattr(layers, '_CPU_COMPILER_OPTIONS',
                      {'xla_cpu_experimental_ynn_fusion_type': 'NOT_A_FUSION_TYPE'})
  layers._cpu_compiler_options.cache_clear()
  try:
    assert layers._cpu_compiler_options() is None
  finally:
    layers._cpu_compiler_options.cache_clear()
