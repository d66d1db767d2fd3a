"""FPN, protonet and prediction head on tiny shapes against an independent NumPy forward.

The reference follows YOLACT's layer order (1x1 laterals; bilinear upsampling with half-pixel
centres, as torch's `interpolate(align_corners=False)`, to the next lateral's size; 3x3 + ReLU on
P3-P5; stride-2 P6 from the post-ReLU P5 and P7 from P6, no ReLU; protonet 3 x (3x3 + ReLU),
x2 upsample, 3x3 + ReLU, 1x1, ReLU; head 3x3 + ReLU then three 3x3 convs, tanh on coefficients),
written with explicit NumPy convolutions in float64. Odd sizes make the top-down upsampling go
5 -> 9 and 3 -> 5 rows, 3 -> 5 and 2 -> 3 columns: no integer factor hides an off-by-one.
"""

import functools

import jax
import numpy as np

from imseg_jax.models.fpn import FPN
from imseg_jax.models.heads import PredictionHead
from imseg_jax.models.protonet import Protonet

SIZES = {'C3': (9, 5), 'C4': (5, 3), 'C5': (3, 2)}     # a 72 x 40 input at strides 8, 16, 32
CHANNELS = {'C3': 6, 'C4': 7, 'C5': 8}
FPN_CH, PROTO_CH, K, HEAD_CH, A, C = 4, 5, 3, 4, 3, 2


def conv_np(x, kernel, bias, stride=1):
  """Zero padding k // 2 on every side, like torch's Conv2d(padding=k // 2)."""
  k = kernel.shape[0]
  p = k // 2
  b, h, w, _ = x.shape
  xp = np.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
  ho, wo = (h + 2 * p - k) // stride + 1, (w + 2 * p - k) // stride + 1
  out = np.zeros((b, ho, wo, kernel.shape[-1]))
  for i in range(ho):
    for j in range(wo):
      window = xp[:, i * stride:i * stride + k, j * stride:j * stride + k, :]   # [B, k, k, Cin]
      out[:, i, j] = np.einsum('bxyc,xyco->bo', window, kernel)
  return out + bias


def _source(n_out, n_in):
  """torch bilinear, align_corners=False: source position of each output pixel, clamped at 0."""
  src = np.maximum((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0.0)
  low = np.minimum(np.floor(src).astype(int), n_in - 1)
  high = np.minimum(low + 1, n_in - 1)
  return low, high, src - low


def upsample_np(x, h, w):
  r0, r1, fr = _source(h, x.shape[1])
  c0, c1, fc = _source(w, x.shape[2])
  rows = x[:, r0] * (1 - fr)[None, :, None, None] + x[:, r1] * fr[None, :, None, None]
  return rows[:, :, c0] * (1 - fc)[None, None, :, None] + rows[:, :, c1] * fc[None, None, :, None]


def relu(x):
  return np.maximum(x, 0.0)


def fpn_np(p, feats):
  lat = {l: conv_np(feats[l], **p[f'lateral_{l}']) for l in ('C3', 'C4', 'C5')}
  x5 = lat['C5']
  x4 = lat['C4'] + upsample_np(x5, *SIZES['C4'])
  x3 = lat['C3'] + upsample_np(x4, *SIZES['C3'])
  out = {'P3': relu(conv_np(x3, **p['smooth_P3'])), 'P4': relu(conv_np(x4, **p['smooth_P4'])),
         'P5': relu(conv_np(x5, **p['smooth_P5']))}
  out['P6'] = conv_np(out['P5'], **p['downsample_P6'], stride=2)
  out['P7'] = conv_np(out['P6'], **p['downsample_P7'], stride=2)
  return out


def protonet_np(p, p3):
  x = p3
  for i in range(3):
    x = relu(conv_np(x, **p[f'conv{i}']))
  x = relu(upsample_np(x, 2 * x.shape[1], 2 * x.shape[2]))
  x = relu(conv_np(x, **p['conv3']))
  return relu(conv_np(x, **p['prototypes']))


def head_np(p, pyramid):
  out = {'box_deltas': [], 'class_logits': [], 'mask_coeffs': []}
  for level in ('P3', 'P4', 'P5', 'P6', 'P7'):
    u = relu(conv_np(pyramid[level], **p['upfeature']))
    b = u.shape[0]
    # Channel a * D + d of each cell is anchor a's d-th value: cells row-major, then anchors.
    out['box_deltas'].append(conv_np(u, **p['box']).reshape(b, -1, 4))
    out['class_logits'].append(conv_np(u, **p['cls']).reshape(b, -1, C + 1))
    out['mask_coeffs'].append(np.tanh(conv_np(u, **p['coeff']).reshape(b, -1, K)))
  out = {k: np.concatenate(v, axis=1) for k, v in out.items()}
  out['segm_logits'] = conv_np(pyramid['P3'], **p['segm_aux'])
  return out


def _random_params(variables, seed):
  """The init's tree (shapes: `jax.eval_shape` of the init, which compiles nothing) with every
  kernel and bias drawn here (non-zero biases catch a missing one)."""
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda v: rng.normal(0, 0.5, v.shape).astype(np.float32), variables)


def _np_params(params):
  """{layer: {'kernel', 'bias'}} in float64, the keyword names of conv_np."""
  return jax.tree.map(lambda v: np.asarray(v, np.float64), params)


def test_fpn_protonet_head_against_numpy():
  rng = np.random.default_rng(0)
  feats = {l: rng.normal(0, 1, (2, *SIZES[l], CHANNELS[l])).astype(np.float32) for l in SIZES}
  fpn, protonet = FPN(FPN_CH), Protonet(PROTO_CH, K)
  head = PredictionHead(num_classes=C, num_prototypes=K, num_anchors=A, channels=HEAD_CH)
  fpn_vars = _random_params(jax.eval_shape(fpn.init, jax.random.key(0), feats), 1)
  pyramid = jax.jit(fpn.apply)(fpn_vars, feats)
  proto_vars = _random_params(jax.eval_shape(protonet.init, jax.random.key(0), pyramid['P3']), 2)
  head_vars = _random_params(
      jax.eval_shape(functools.partial(head.init, train=True), jax.random.key(0), pyramid), 3)
  prototypes = jax.jit(protonet.apply)(proto_vars, pyramid['P3'])
  head_out = jax.jit(lambda v, p: head.apply(v, p, train=True))(head_vars, pyramid)

  feats64 = {l: f.astype(np.float64) for l, f in feats.items()}
  ref_pyramid = fpn_np(_np_params(fpn_vars['params']), feats64)
  assert {l: x.shape[1:3] for l, x in ref_pyramid.items()} == {
      'P3': (9, 5), 'P4': (5, 3), 'P5': (3, 2), 'P6': (2, 1), 'P7': (1, 1)}
  for level, ref in ref_pyramid.items():
    np.testing.assert_allclose(pyramid[level], ref, rtol=1e-4, atol=1e-4, err_msg=level)
  # The protonet and head references run on the reference pyramid: nothing is shared.
  ref_protos = protonet_np(_np_params(proto_vars['params']), ref_pyramid['P3'])
  assert ref_protos.shape == (2, 18, 10, K)
  np.testing.assert_allclose(prototypes, ref_protos, rtol=1e-4, atol=1e-4)
  ref_head = head_np(_np_params(head_vars['params']), ref_pyramid)
  num_anchors = A * (9 * 5 + 5 * 3 + 3 * 2 + 2 * 1 + 1 * 1)
  assert ref_head['box_deltas'].shape == (2, num_anchors, 4)
  for key, ref in ref_head.items():
    np.testing.assert_allclose(head_out[key], ref, rtol=1e-4, atol=1e-4, err_msg=key)
