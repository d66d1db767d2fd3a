"""Mask assembly, crop, resize and detection masks against NumPy."""

import jax
import numpy as np

from imseg_jax import masks

ASSEMBLE_BATCH = jax.jit(jax.vmap(masks.assemble_masks))
CROP = jax.jit(masks.crop_masks, static_argnames='padding')
RESIZE = jax.jit(masks.resize_masks, static_argnums=1)
DETECTION_MASKS = jax.jit(lambda prototypes, coeffs, boxes: masks.image_masks(
    masks.detection_masks(prototypes, coeffs, boxes), (12, 16), 0.5))


def _sigmoid(x):
  return 1 / (1 + np.exp(-x))


def _crop_np(mask, box, padding):
  h, w = mask.shape
  x1, x2 = sorted([box[0] * w, box[2] * w])
  y1, y2 = sorted([box[1] * h, box[3] * h])
  out = np.zeros_like(mask)
  for i in range(h):
    for j in range(w):
      if np.floor(y1 - padding) <= i < np.floor(y2 + padding) and (
          np.floor(x1 - padding) <= j < np.floor(x2 + padding)):
        out[i, j] = mask[i, j]
  return out


def _upsample2_np(mask):
  """Bilinear x2, half-pixel centres, edges clamped."""
  h, w = mask.shape

  def taps(n_out, n_in):
    src = np.clip((np.arange(n_out) + 0.5) / 2 - 0.5, 0, n_in - 1)
    low = np.floor(src).astype(int)
    high = np.minimum(low + 1, n_in - 1)
    return low, high, src - low

  r0, r1, fr = taps(2 * h, h)
  c0, c1, fc = taps(2 * w, w)
  rows = mask[r0] * (1 - fr)[:, None] + mask[r1] * fr[:, None]
  return rows[:, c0] * (1 - fc) + rows[:, c1] * fc


def _inputs(seed):
  rng = np.random.default_rng(seed)
  prototypes = np.maximum(rng.normal(0, 1, (2, 6, 8, 3)), 0).astype(np.float32)
  coeffs = np.tanh(rng.normal(0, 1, (2, 5, 3))).astype(np.float32)
  boxes = rng.uniform(-0.2, 1.2, (5, 4)).astype(np.float32)   # some outside, some inverted
  return prototypes, coeffs, boxes


def test_assemble_matches_numpy_and_vmaps():
  prototypes, coeffs, _ = _inputs(0)
  batched = ASSEMBLE_BATCH(prototypes, coeffs)
  assert batched.shape == (2, 5, 6, 8)
  for b in range(2):
    expected = _sigmoid(np.einsum('hwk,dk->dhw', prototypes[b], coeffs[b]))
    np.testing.assert_allclose(batched[b], expected, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(jax.jit(masks.mask_logits)(prototypes[0], coeffs[0]),
                             np.einsum('hwk,dk->dhw', prototypes[0], coeffs[0]), rtol=1e-5)


def test_crop_matches_numpy():
  prototypes, coeffs, boxes = _inputs(1)
  soft = np.asarray(ASSEMBLE_BATCH(prototypes, coeffs))[0]
  for padding in (0, 1):
    cropped = CROP(soft, boxes, padding=padding)
    expected = [_crop_np(soft[d], boxes[d], padding) for d in range(5)]
    np.testing.assert_allclose(cropped, expected, rtol=1e-6)
  # Hand case on a 4 x 4 grid: box covering pixel (1, 1) only, grown by one pixel.
  window = jax.jit(masks.box_window, static_argnums=(1, 2, 3))(
      np.array([[0.25, 0.25, 0.5, 0.5]], np.float32), 4, 4, 1)[0]
  expected = np.zeros((4, 4), bool)
  expected[0:3, 0:3] = True
  np.testing.assert_array_equal(window, expected)


def test_resize_and_binarize():
  soft = np.random.default_rng(2).uniform(size=(3, 4, 5)).astype(np.float32)
  up = RESIZE(soft, (8, 10))
  np.testing.assert_allclose(up, [_upsample2_np(m) for m in soft], atol=1e-6)
  for shape, out_hw in (((2, 23, 17), (8, 5)), ((1, 5, 6), (13, 4))):
    x = np.random.default_rng(3).uniform(size=shape).astype(np.float32)
    reference = jax.image.resize(x, shape[:1] + out_hw, 'bilinear', antialias=False)
    np.testing.assert_allclose(RESIZE(x, out_hw), reference, atol=1e-5)
  ones = RESIZE(np.ones((1, 7, 9), np.uint8), (3, 4))
  assert ones.dtype == np.float32
  np.testing.assert_allclose(ones, 1.0)
  binary = jax.jit(masks.binarize)(np.array([0.2, 0.5, 0.51], np.float32), 0.5)
  np.testing.assert_array_equal(binary, [False, False, True])


def test_detection_masks_pipeline():
  rng = np.random.default_rng(3)
  prototypes = rng.normal(0, 2, (6, 8, 3)).astype(np.float32)
  coeffs = rng.normal(0, 1, (4, 3)).astype(np.float32)
  boxes = np.array([[0.1, 0.1, 0.6, 0.7], [0.0, 0.0, 1.0, 1.0], [0.5, 0.2, 0.9, 0.4],
                    [0.3, 0.3, 0.3, 0.3]], np.float32)
  out = DETECTION_MASKS(prototypes, coeffs, boxes)
  out = np.asarray(out)
  assert out.shape == (4, 12, 16) and out.dtype == np.bool_
  soft = _sigmoid(np.einsum('hwk,dk->dhw', prototypes, coeffs))
  expected = [_upsample2_np(_crop_np(soft[d], boxes[d], 1)) > 0.5 for d in range(4)]
  np.testing.assert_array_equal(out, expected)
  assert out[1].any() and not out[1].all()
