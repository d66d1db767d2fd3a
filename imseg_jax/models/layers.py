"""Convolution, pooling and BatchNorm layers with fast XLA:CPU formulations.

On XLA:CPU a grouped `conv_general_dilated` is very slow for depthwise convolutions (77 ms for
1x138x138x144, backward ~11x forward) and a 1x1 convolution is 2.5x faster as a matmul
(docs/reference.md §6). So depthwise convolutions and max pooling are computed as k*k shifted
(strided) slices of the padded input, and 1x1 convolutions as `x @ W`; dense k x k convolutions
stay on `conv_general_dilated`, which runs near the machine's peak. The depthwise and 1x1 layers
have custom gradients (`jax.custom_vjp`, so reverse mode only) for the kernel, and the depthwise
layer for its input too: autodiff's formulations of those are 3-10x slower on XLA:CPU than the
forward pass warrants. On XLA:CPU the depthwise kernel gradient is the project's own C++ kernel
(cpu_kernels.py; 2-9x faster than the XLA ops, which remain where it cannot be built).
`compiler_options()` is what the model's jits compile with.

Those formulations pay off on XLA:CPU only; on GPU/TPU the library convolutions are faster. The
formulation is chosen at trace time by `layer_impl` (`model.layer_impl`, which `Yolact` sets
around its whole forward): 'slices' (the above), 'xla' (depthwise as a grouped
`conv_general_dilated`, 1x1 as a plain convolution, max pooling as `reduce_window`) or 'auto'
(the default: 'slices' on the CPU backend, 'xla' elsewhere). Both compute the same function from
the same parameters, so checkpoints and pretrained weights serve either.

Padding is always explicit and symmetric like PyTorch (k // 2 on each side by default, never flax
'SAME', which pads stride-2 layers bottom/right), so an odd kernel with stride 2 maps n pixels to
ceil(n / 2) and PyTorch weights give PyTorch's outputs. Parameters have flax `nn.Conv` shapes
(kernel [kh, kw, in / groups, out], bias [out]) and `nn.BatchNorm` names (params `scale`, `bias`;
batch_stats `mean`, `var`), so one init and one weight-import path serve every backbone.

Each layer computes in its `dtype` (float32, or bfloat16 for `model.dtype='bfloat16'`): the
parameters stay float32 and are cast inside the layer, so their gradients come back float32 and
one checkpoint serves both. BatchNorm (statistics and normalisation) and bias additions run in
float32 and the custom kernel gradients accumulate in float32, because these sum over every pixel.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import math
from typing import Callable, Iterator

import flax.linen as nn
import jax
import jax.numpy as jnp

from imseg_jax.models import cpu_kernels

# torchvision's conv init: kaiming_normal_(mode='fan_out', nonlinearity='relu').
KERNEL_INIT = nn.initializers.variance_scaling(2.0, 'fan_out', 'normal')
# Size of the row blocks of g in the depthwise kernel gradient (fastest of 64 KiB..4 MiB measured).
_GRAD_BLOCK_BYTES = 1 << 16
LAYER_IMPLS = ('auto', 'slices', 'xla')
_LAYER_IMPL = contextvars.ContextVar('layer_impl', default='auto')
_BATCH_AXIS = contextvars.ContextVar('batch_axis', default=None)


def check_layer_impl(name: str) -> str:
  """`name` if it is one of LAYER_IMPLS, else a ValueError naming the valid ones."""
  if name not in LAYER_IMPLS:
    raise ValueError(f'imseg_jax/models/layers.py: unknown model.layer_impl {name!r}; '
                     f'valid: {", ".join(LAYER_IMPLS)}')
  return name


@contextlib.contextmanager
def layer_impl(name: str):
  """Layers traced inside this context use formulation `name` (one of LAYER_IMPLS)."""
  token = _LAYER_IMPL.set(check_layer_impl(name))
  try:
    yield
  finally:
    _LAYER_IMPL.reset(token)


@contextlib.contextmanager
def batch_axis(axis_name: str | None):
  """BatchNorm layers traced inside this context (in training mode) average their batch
  statistics over the named mapped axis, so under `jax.pmap`/`shard_map` every device normalises
  with the statistics of the whole global batch, as one device would; None: this device's."""
  token = _BATCH_AXIS.set(axis_name)
  try:
    yield
  finally:
    _BATCH_AXIS.reset(token)


def _use_slices() -> bool:
  """Whether the current `layer_impl` means the shifted-slice / matmul formulations."""
  name = _LAYER_IMPL.get()
  return jax.default_backend() == 'cpu' if name == 'auto' else name == 'slices'


# YNNPACK, XLA:CPU's default library for dots, convolutions and reductions, computes the
# gradients of dense convolutions 3-4x slower than XLA's own (Eigen) convolution kernels: the
# default's protonet 3x3 kernel gradient at 8x32x40x64 took 41 ms against 11 ms on the 2-core
# Xeon (AVX-512F). Keeping YNNPACK for dots and reductions only, the forward convolutions run as
# fast as before and the default's train step takes less time (README, "Speed").
_CPU_COMPILER_OPTIONS = {'xla_cpu_experimental_ynn_fusion_type':
                         'LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT,LIBRARY_FUSION_TYPE_REDUCE'}


def compiler_options() -> dict | None:
  """`compiler_options` for jitting the model: on XLA:CPU, dense convolutions run on XLA's own
  kernels instead of YNNPACK (_CPU_COMPILER_OPTIONS); None on other backends, or where this
  jaxlib's XLA:CPU does not know the option (checked once by compiling a tiny function)."""
  return _cpu_compiler_options() if jax.default_backend() == 'cpu' else None


@functools.lru_cache(maxsize=1)
def _cpu_compiler_options() -> dict | None:
  try:
    jax.jit(jnp.negative).lower(jnp.zeros(1)).compile(compiler_options=_CPU_COMPILER_OPTIONS)
  except jax.errors.JaxRuntimeError:      # an older XLA:CPU: unknown option or value
    return None
  return dict(_CPU_COMPILER_OPTIONS)


def stage_blocks(blocks: int, depth_multiplier: float) -> int:
  """A stage's block count in a shallower backbone: ceil(blocks x depth_multiplier), at least 1
  (`model.depth_multiplier`; 1 is the published network)."""
  return max(1, math.ceil(blocks * depth_multiplier))


def make_divisible(value: float, divisor: int = 8) -> int:
  """torchvision's channel rounding: nearest multiple of divisor, at least divisor, >= 90%."""
  rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
  if rounded < 0.9 * value:
    rounded += divisor
  return rounded


def _pad_hw(x: jax.Array, padding: int, value: float = 0.0) -> jax.Array:
  return jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)),
                 constant_values=value)


def _out_size(size: int, kernel_size: int, strides: int, padding: int) -> int:
  out = (size + 2 * padding - kernel_size) // strides + 1
  if out < 1:
    raise ValueError(f'imseg_jax/models/layers.py: input size {size} is too small for a '
                     f'{kernel_size}x{kernel_size} window with padding {padding}')
  return out


def _shifted_windows(x: jax.Array, kernel_size: int, strides: int, padding: int,
                     pad_value: float = 0.0) -> Iterator[tuple[int, int, jax.Array]]:
  """Yields (i, j, x_ij) with x_ij [B, Ho, Wo, C] the input seen by kernel tap (i, j)."""
  b, h, w, c = x.shape
  ho = _out_size(h, kernel_size, strides, padding)
  wo = _out_size(w, kernel_size, strides, padding)
  xp = _pad_hw(x, padding, pad_value)
  for i in range(kernel_size):
    for j in range(kernel_size):
      yield i, j, jax.lax.slice(
          xp, (0, i, j, 0), (b, i + strides * (ho - 1) + 1, j + strides * (wo - 1) + 1, c),
          (1, strides, strides, 1))


def _depthwise_forward(x: jax.Array, kernel: jax.Array, strides: int,
                       padding: int) -> jax.Array:
  out = None
  for i, j, window in _shifted_windows(x, kernel.shape[0], strides, padding):
    term = window * kernel[i, j, 0]
    out = term if out is None else out + term
  return out


def _depthwise_kernel_grad(x: jax.Array, g: jax.Array, kernel_size: int, strides: int,
                           padding: int) -> jax.Array:
  """Gradient w.r.t. the kernel [k, k, 1, C]: per tap, the sum of input window times g over B,
  H, W. On the CPU, the project's kernel (cpu_kernels.py) where it is built, else
  `_depthwise_kernel_grad_xla`."""
  if (jax.default_backend() == 'cpu' and kernel_size in cpu_kernels.KERNEL_SIZES
      and cpu_kernels.available()):
    grad = cpu_kernels.depthwise_kernel_grad(_pad_hw(x, padding), g, kernel_size, strides)
    return grad.reshape(kernel_size, kernel_size, 1, g.shape[-1])
  return _depthwise_kernel_grad_xla(x, g, kernel_size, strides, padding)


def _depthwise_kernel_grad_xla(x: jax.Array, g: jax.Array, kernel_size: int, strides: int,
                               padding: int) -> jax.Array:
  """`_depthwise_kernel_grad` as XLA ops. On the CPU it runs in blocks of output rows so each
  block's windows stay in cache: as k*k whole-image reductions (what autodiff gives) XLA:CPU
  copies every window out first, 3-4x slower. Other backends take the whole image as one block.
  """
  b, ho, wo, c = g.shape
  rows = ho
  if jax.default_backend() == 'cpu':
    rows = max(1, min(ho, _GRAD_BLOCK_BYTES // (b * wo * c * g.dtype.itemsize)))
  blocks = -(-ho // rows)
  in_rows = strides * (rows - 1) + kernel_size  # input rows read by one block of output rows
  g = jnp.pad(g, ((0, 0), (0, blocks * rows - ho), (0, 0), (0, 0)))
  xp = _pad_hw(x, padding)
  extra = strides * (blocks * rows - 1) + kernel_size - xp.shape[1]
  xp = jnp.pad(xp, ((0, 0), (0, max(0, extra)), (0, 0), (0, 0)))

  def block(r, acc):
    xs = jax.lax.dynamic_slice_in_dim(xp, r * rows * strides, in_rows, axis=1)
    gs = jax.lax.dynamic_slice_in_dim(g, r * rows, rows, axis=1)
    taps = [jnp.sum(window * gs, axis=(0, 1, 2), dtype=jnp.float32)
            for _, _, window in _shifted_windows(xs, kernel_size, strides, 0)]
    return acc + jnp.stack(taps)  # [k * k, C]

  grad = jax.lax.fori_loop(0, blocks, block, jnp.zeros((kernel_size ** 2, c), jnp.float32))
  return grad.reshape(kernel_size, kernel_size, 1, c)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _depthwise(x: jax.Array, kernel: jax.Array, strides: int, padding: int) -> jax.Array:
  return _depthwise_forward(x, kernel, strides, padding)


def _depthwise_fwd(x, kernel, strides, padding):
  return _depthwise_forward(x, kernel, strides, padding), (x, kernel)


def _depthwise_input_grad(g: jax.Array, kernel: jax.Array, in_hw: tuple[int, int],
                          strides: int, padding: int) -> jax.Array:
  """Gradient w.r.t. the input [B, H, W, C] of the output gradient g [B, Ho, Wo, C].

  Padded input row u = s * t + r receives g[t - m] * k[r + s * m] for every tap r + s * m < k,
  so each of the s * s phases (r, r') is a small stride-1 sum of shifted slices of g (9 slices
  in all for a 3x3 kernel, whatever the stride), and the phases interleave into the rows and
  columns. Autodiff's transpose of the strided slices instead pads each tap's product with
  interior zeros, and XLA:CPU fuses the computation of g into each of the k * k pads (for the
  default's stride-2 layers: 15 ms where this takes a few). g is materialised once
  (`optimization_barrier`) for the same reason.
  """
  g = jax.lax.optimization_barrier(g)
  k, s = kernel.shape[0], strides
  b, ho, wo, c = g.shape
  taps = -(-k // s)                                  # most taps per phase
  t_h, t_w = (-(-(n + 2 * padding) // s) for n in in_hw)  # rows/cols per phase
  gp = jnp.pad(g, ((0, 0), (taps - 1, max(0, t_h - ho)), (taps - 1, max(0, t_w - wo)), (0, 0)))
  phases = []
  for r in range(s):
    for q in range(s):
      acc = jnp.zeros((b, t_h, t_w, c), g.dtype)
      for m in range((k - r + s - 1) // s):
        for n in range((k - q + s - 1) // s):
          start = (0, taps - 1 - m, taps - 1 - n, 0)
          acc = acc + jax.lax.slice(gp, start, (b, start[1] + t_h, start[2] + t_w, c)) * (
              kernel[r + s * m, q + s * n, 0])
      phases.append(acc)
  grad = jnp.stack(phases).reshape(s, s, b, t_h, t_w, c).transpose(2, 3, 0, 4, 1, 5)
  grad = grad.reshape(b, s * t_h, s * t_w, c)
  return grad[:, padding:padding + in_hw[0], padding:padding + in_hw[1]]


def _depthwise_bwd(strides, padding, residuals, g):
  x, kernel = residuals
  grad_x = _depthwise_input_grad(g, kernel, x.shape[1:3], strides, padding)
  grad_kernel = _depthwise_kernel_grad(x, g, kernel.shape[0], strides, padding)
  return grad_x, grad_kernel.astype(kernel.dtype)


_depthwise.defvjp(_depthwise_fwd, _depthwise_bwd)


def _lax_conv(x: jax.Array, kernel: jax.Array, strides: int, padding: int,
              groups: int = 1) -> jax.Array:
  return jax.lax.conv_general_dilated(
      x, kernel, (strides, strides), ((padding, padding), (padding, padding)),
      dimension_numbers=('NHWC', 'HWIO', 'NHWC'), feature_group_count=groups)


def depthwise_conv(x: jax.Array, kernel: jax.Array, strides: int = 1,
                   padding: int | None = None) -> jax.Array:
  """[B, H, W, C] depthwise-convolved with kernel [k, k, 1, C]: k*k shifted multiply-adds, or a
  grouped convolution under layer_impl 'xla'."""
  padding = kernel.shape[0] // 2 if padding is None else padding
  if not _use_slices():
    return _lax_conv(x, kernel, strides, padding, groups=x.shape[-1])
  return _depthwise(x, kernel, strides, padding)


def max_pool(x: jax.Array, kernel_size: int = 3, strides: int = 2,
             padding: int | None = None) -> jax.Array:
  """PyTorch MaxPool2d (padding with -inf, k // 2 by default) as a max over shifted slices, or
  `reduce_window` under layer_impl 'xla'."""
  padding = kernel_size // 2 if padding is None else padding
  if not _use_slices():
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, kernel_size, kernel_size, 1),
                                 (1, strides, strides, 1),
                                 ((0, 0), (padding, padding), (padding, padding), (0, 0)))
  out = None
  for _, _, window in _shifted_windows(x, kernel_size, strides, padding, -jnp.inf):
    out = window if out is None else jnp.maximum(out, window)
  return out


@jax.custom_vjp
def _matmul(x: jax.Array, w: jax.Array) -> jax.Array:
  """[..., Cin] @ [Cin, Cout]."""
  return x @ w


def _matmul_fwd(x, w):
  return x @ w, (x, w)


def _matmul_bwd(residuals, g):
  # Autodiff contracts g with x and transposes the result, which makes XLA:CPU copy a transposed
  # g first (10x slower for big images); contracting x with g gives [Cin, Cout] directly. The sum
  # over every pixel accumulates in float32 also for bfloat16 inputs.
  x, w = residuals
  grad_w = jax.lax.dot_general(x.reshape(-1, w.shape[0]), g.reshape(-1, w.shape[1]),
                               (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32)
  return g @ w.T, grad_w.astype(w.dtype)


_matmul.defvjp(_matmul_fwd, _matmul_bwd)


def conv(x: jax.Array, kernel: jax.Array, strides: int = 1,
         padding: int | None = None) -> jax.Array:
  """Dense convolution of [B, H, W, Cin] with kernel [k, k, Cin, Cout]; 1x1 runs as a matmul
  (a plain convolution under layer_impl 'xla')."""
  kernel_size = kernel.shape[0]
  padding = kernel_size // 2 if padding is None else padding
  if kernel_size == 1 and _use_slices():
    x = _pad_hw(x, padding)[:, ::strides, ::strides]
    return _matmul(x, kernel[0, 0])
  return _lax_conv(x, kernel, strides, padding)


def add_bias(y: jax.Array, bias: jax.Array) -> jax.Array:
  """y + bias, added in float32 and returned in y's dtype: the bias gradient sums the output
  gradient over every pixel, which a bfloat16 sum gets wrong by tens of percent."""
  return (y.astype(jnp.float32) + bias).astype(y.dtype)


class Conv(nn.Module):
  """Dense k x k convolution with symmetric padding (default k // 2); 1x1 runs as a matmul."""
  features: int
  kernel_size: int = 3
  strides: int = 1
  padding: int | None = None
  use_bias: bool = False
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    kernel = self.param('kernel', KERNEL_INIT,
                        (self.kernel_size, self.kernel_size, x.shape[-1], self.features))
    y = conv(x.astype(self.dtype), kernel.astype(self.dtype), self.strides, self.padding)
    if self.use_bias:
      y = add_bias(y, self.param('bias', nn.initializers.zeros, (self.features,)))
    return y


class PointwiseConv(Conv):
  """1x1 convolution as `x @ W` (strides subsample the input first, as PyTorch's 1x1 does)."""
  kernel_size: int = 1


class DepthwiseConv(nn.Module):
  """Depthwise k x k convolution (groups = channels) as k*k shifted multiply-adds."""
  kernel_size: int = 3
  strides: int = 1
  padding: int | None = None
  use_bias: bool = False
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    channels = x.shape[-1]
    kernel = self.param('kernel', KERNEL_INIT, (self.kernel_size, self.kernel_size, 1, channels))
    y = depthwise_conv(x.astype(self.dtype), kernel.astype(self.dtype), self.strides,
                       self.padding)
    if self.use_bias:
      y = add_bias(y, self.param('bias', nn.initializers.zeros, (channels,)))
    return y


class BatchNorm(nn.Module):
  """BatchNorm over [B, H, W, C] with a frozen switch.

  frozen: always normalise with the running statistics and never update them (train or not).
  Otherwise training normalises with the batch statistics and updates `batch_stats` (the caller
  passes mutable=['batch_stats']) like PyTorch: running = momentum * running + (1 - momentum) *
  batch, with the unbiased batch variance; momentum 0.9 here is PyTorch's 0.1. Inside
  `batch_axis(name)` the batch is the global one over that mapped axis (equal shards).
  """
  frozen: bool = True
  momentum: float = 0.9
  epsilon: float = 1e-5
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    channels = x.shape[-1]
    scale = self.param('scale', nn.initializers.ones, (channels,))
    bias = self.param('bias', nn.initializers.zeros, (channels,))
    running_mean = self.variable('batch_stats', 'mean', jnp.zeros, (channels,), jnp.float32)
    running_var = self.variable('batch_stats', 'var', jnp.ones, (channels,), jnp.float32)
    # In float32 also for bfloat16 x: the gradients of the statistics and of scale and bias sum
    # over every pixel, which bfloat16 sums get wrong by tens of percent.
    if train and not self.frozen:
      axis = _BATCH_AXIS.get()
      y, mean, var = _train_norm(x, scale, bias, self.epsilon, axis)
      if not self.is_initializing():
        count = x.size // channels * (1 if axis is None else jax.lax.axis_size(axis))
        unbiased = var * (count / max(count - 1, 1))
        running_mean.value = self.momentum * running_mean.value + (1 - self.momentum) * mean
        running_var.value = self.momentum * running_var.value + (1 - self.momentum) * unbiased
    else:
      y = _normalise(x, scale, bias, running_mean.value, running_var.value, self.epsilon)
    return y.astype(self.dtype)


def _normalise(x, scale, bias, mean, var, epsilon):
  """(x - mean) / sqrt(var + epsilon) * scale + bias in float32, as one multiply-add."""
  mul = scale * jax.lax.rsqrt(var + epsilon)  # [C]
  return x.astype(jnp.float32) * mul + (bias - mean * mul)


def _average(axis: str | None) -> Callable[[jax.Array], jax.Array]:
  """The mean over the mapped axis (identity for None)."""
  return (lambda v: v) if axis is None else (lambda v: jax.lax.pmean(v, axis))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _train_norm(x, scale, bias, epsilon, axis):
  """Training-mode BatchNorm of x [B, H, W, C]: (float32 output, batch mean, batch variance),
  the statistics over the mapped `axis` too.

  Its gradient is the closed form dx = scale / sigma * (g - mean(g) - xhat * mean(g * xhat)),
  dscale = sum(g * xhat), dbias = sum(g): two per-channel sums and one elementwise pass, where
  autodiff of the two-pass statistics gave XLA:CPU more reductions and broadcasts per layer (the
  default's train step 4% faster, README "Speed"). The statistics' own cotangents are dropped:
  they feed only the running statistics, never the loss.
  """
  return _train_norm_fwd(x, scale, bias, epsilon, axis)[0]


def _train_norm_fwd(x, scale, bias, epsilon, axis):
  xf = x.astype(jnp.float32)
  mean = _average(axis)(xf.mean(axis=(0, 1, 2)))
  var = _average(axis)(jnp.square(xf - mean).mean(axis=(0, 1, 2)))
  y = _normalise(x, scale, bias, mean, var, epsilon)
  return (y, mean, var), (x, scale, mean, jax.lax.rsqrt(var + epsilon))


def _train_norm_bwd(epsilon, axis, residuals, cotangents):
  del epsilon
  x, scale, mean, inv = residuals
  g = cotangents[0]
  xhat = (x.astype(jnp.float32) - mean) * inv
  sum_g, sum_gx = g.sum(axis=(0, 1, 2)), (g * xhat).sum(axis=(0, 1, 2))
  # Mapped, as autodiff of the pmean'd statistics gives: the input gradient uses the whole
  # batch's sums (the gradient of the sum of every device's loss), scale's and bias's are this
  # device's own (the train step sums the parameters' gradients over devices).
  count = x.size // x.shape[-1]
  grad_x = (scale * inv) * (g - _average(axis)(sum_g) / count
                            - xhat * (_average(axis)(sum_gx) / count))
  return grad_x.astype(x.dtype), sum_gx, sum_g


_train_norm.defvjp(_train_norm_fwd, _train_norm_bwd)


class ConvBN(nn.Module):
  """Conv (dense, or depthwise when `depthwise`) + BatchNorm + optional activation."""
  features: int
  kernel_size: int = 3
  strides: int = 1
  depthwise: bool = False
  act: Callable[[jax.Array], jax.Array] | None = None
  frozen_bn: bool = True
  bn_epsilon: float = 1e-5
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    if self.depthwise:
      if self.features != x.shape[-1]:
        raise ValueError(f'imseg_jax/models/layers.py: depthwise ConvBN keeps channels, got '
                         f'{x.shape[-1]} in and {self.features} out')
      x = DepthwiseConv(self.kernel_size, self.strides, dtype=self.dtype, name='conv')(x)
    else:
      x = Conv(self.features, self.kernel_size, self.strides, dtype=self.dtype, name='conv')(x)
    x = BatchNorm(self.frozen_bn, epsilon=self.bn_epsilon, dtype=self.dtype, name='bn')(x, train)
    return x if self.act is None else self.act(x)
