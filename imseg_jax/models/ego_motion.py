"""Ego-motion compensation of the flow input: the flow minus a robust fit of the camera's motion.

A static scene seen by a moving camera, or the ground plane of any scene, moves in the image as
a planar flow field, the 8-parameter model of a plane's instantaneous motion (x, y in [-1, 1]):

  u = a0 + a1 x + a2 y + a6 x^2 + a7 x y
  v = a3 + a4 x + a5 y + a6 x y + a7 y^2

It is linear in a0..a7, so iteratively reweighted least squares fits it: a plain least-squares
fit on a grid of pixels, then `iterations` refits with Cauchy weights 1 / (1 + r^2 / c^2), c^2
the mean squared residual of the previous fit, which push the independently moving pixels out.
With `model.ego_motion = 'planar'` the motion stream sees the residual flow - fit: independent
movers stand out whatever the camera does (zero for a fixed camera, a homography-like field for
a driving one), and the background's flow, which differs between renderers and real video, is
mostly gone. Parallax of structure off the dominant plane (buildings, poles) stays in the
residual: the model learns that it is static from the labels. Padding of a letterboxed input
has zero flow and enters the fit like any pixel; the reweighting discounts it when it is a small
part of the frame.

Pure jnp, float32, no linear-algebra primitives (the 8x8 normal equations are solved by an
unrolled Cholesky factorisation), so it jits, shards and exports like the rest of the network.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

EGO_MOTIONS = ('none', 'planar')
NUM_PARAMS = 8


def check_ego_motion(name: str) -> str:
  """`name` if it is one of EGO_MOTIONS; ValueError naming the valid ones otherwise."""
  if name not in EGO_MOTIONS:
    raise ValueError(f'model.ego_motion must be one of {", ".join(EGO_MOTIONS)}, got {name!r}')
  return name


def _design(height: int, width: int, stride: int = 1):
  """The planar model's rows at the pixel centres of every `stride`-th pixel: [N, 2, 8], the u
  row then the v row of each."""
  ys = (jnp.arange(height, dtype=jnp.float32)[::stride] + 0.5) / height * 2 - 1
  xs = (jnp.arange(width, dtype=jnp.float32)[::stride] + 0.5) / width * 2 - 1
  y, x = [a.reshape(-1) for a in jnp.meshgrid(ys, xs, indexing='ij')]
  one, zero = jnp.ones_like(x), jnp.zeros_like(x)
  u_row = _stack_last([one, x, y, zero, zero, zero, x * x, x * y])
  v_row = _stack_last([zero, zero, zero, one, x, y, x * y, y * y])
  return _stack_last([u_row, v_row]).transpose(0, 2, 1)


def _stack_last(arrays) -> jax.Array:
  """`jnp.stack(arrays, axis=-1)` as a concatenate: the ONNX exporter has no rule for the
  `stack` primitive of recent JAX versions."""
  return jnp.concatenate([a[..., None] for a in arrays], axis=-1)


def _cholesky_solve(a: jax.Array, b: jax.Array) -> jax.Array:
  """x of a x = b for symmetric positive definite a [B, n, n], b [B, n], n small.

  Unrolled over the n columns of the Cholesky factor L, each a vector operation over its rows,
  and the two triangular solves likewise (column j of L is zero above row j): a few operations
  per column, so the traced function stays small (ONNX conversion time grows with the square of
  the number of operations; the element-by-element factorisation made the 5 solves of a fit
  2,600 of them).
  """
  n = a.shape[-1]
  below = jnp.tril(jnp.ones((n, n), a.dtype))         # below[:, j]: rows j..n-1 of column j
  cols, diags = [], []                                # columns of L [B, n], L_jj [B, 1]
  for j in range(n):
    v = a[:, :, j]
    for col in cols:
      v = v - col * col[:, j:j + 1]
    diags.append(jnp.sqrt(jnp.maximum(v[:, j:j + 1], 1e-12)))
    cols.append(v / diags[j] * below[:, j])
  r, z = b, []                                        # L z = b, column by column
  for j, col in enumerate(cols):
    z.append(r[:, j:j + 1] / diags[j])
    r = r - col * z[j]
  low = _stack_last(cols)                             # [B, n, n]
  r, x = jnp.concatenate(z, axis=-1), [None] * n       # L^T x = z: row j of L is column j of L^T
  for j in reversed(range(n)):
    x[j] = r[:, j:j + 1] / diags[j]
    r = r - low[:, j] * x[j]
  return jnp.concatenate(x, axis=-1)


def planar_fit(flow: jax.Array, *, stride: int = 4, iterations: int = 4) -> jax.Array:
  """The robust planar fit of flow [B, H, W, 2]: the fitted field [B, H, W, 2] (module doc).

  The fit uses every `stride`-th pixel in each direction; the field is evaluated at every pixel.
  """
  batch, height, width, _ = flow.shape
  flow = flow.astype(jnp.float32)
  design = _design(height, width, stride)                             # [N, 2, 8]
  target = flow[:, ::stride, ::stride].reshape(batch, -1, 2)          # [B, N, 2]
  ridge = 1e-6 * jnp.eye(NUM_PARAMS, dtype=jnp.float32)
  weights = jnp.ones(target.shape[:2], jnp.float32)                    # [B, N]
  # The products as explicit dot_generals, in the order jnp.einsum chose for the default's
  # shapes (so its training is unchanged) at every shape: for others jnp.einsum would also make
  # products without a contraction, which the ONNX exporter writes as invalid Einsum equations.
  outer = jax.lax.dot_general(design, design, (((1,), (1,)), ((0,), (0,))))   # [N, 8, 8]
  for i in range(iterations + 1):
    normal = jax.lax.dot_general(outer, weights, (((0,), (1,)), ((), ())))     # [8, 8, B]
    normal = normal.transpose(2, 1, 0) + ridge
    weighted = weights[..., None] * target                                     # [B, N, 2]
    params = _cholesky_solve(
        normal, jax.lax.dot_general(weighted, design, (((2, 1), (1, 0)), ((), ()))))
    if i < iterations:
      residual2 = jnp.sum((target - jnp.einsum('nci,bi->bnc', design, params)) ** 2, axis=-1)
      scale2 = jnp.mean(residual2, axis=1, keepdims=True) + 1e-12
      weights = 1.0 / (1.0 + residual2 / scale2)
  field = jnp.einsum('nci,bi->bnc', _design(height, width), params)
  return field.reshape(batch, height, width, 2)


def compensate(flow: jax.Array, **fit_options) -> jax.Array:
  """flow [B, H, W, 2] minus its robust planar fit: the motion the camera does not explain."""
  return (flow.astype(jnp.float32) - planar_fit(flow, **fit_options)).astype(flow.dtype)
