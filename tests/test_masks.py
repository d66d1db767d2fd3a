"""Mask assembly, crop, resize and detection masks against NumPy."""

import jax
import numpy as np

from imseg_jax import masks

ASSEMBLE_BATCH = jax.jit(jax.vmap(masks.assemble_masks))
CROP = jax.jit(masks.crop_masks, static_argnames='padding')
RESIZE = jax.jit(masks.resize_masks, static_argnums=1)
BOX_WINDOW = jax.jit(masks.box_window, static_argnums=(1, 2, 3))
DETECTION_MASKS = jax.jit(lambda prototypes, coeffs, boxes: masks.image_masks(
    masks.detection_masks(prototypes, coeffs, boxes), (12, 16), 0.5))


def _sigmoid(x):
  return 1 / (1 + np.exp(-x))


def _crop_np(mask, box, padding):
  """YOLACT's crop: keep pixel (i, j) when x1 W - padding <= j < x2 W + padding (floats)."""
  h, w = mask.shape
  x1, x2 = sorted([box[0] * w, box[2] * w])
  y1, y2 = sorted([box[1] * h, box[3] * h])
  out = np.zeros_like(mask)
  for i in range(h):
    for j in range(w):
      if y1 - padding <= i < y2 + padding and x1 - padding <= j < x2 + padding:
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
  window = BOX_WINDOW(np.array([[0.25, 0.25, 0.5, 0.5]], np.float32), 4, 4, 1)[0]
  expected = np.zeros((4, 4), bool)
  expected[0:3, 0:3] = True
  np.testing.assert_array_equal(window, expected)


def test_crop_window_with_fractional_edges_follows_yolact():
  # A 6 x 10 grid. Box x 0.27..0.63 -> 2.7..6.3 px, y 0.45..0.9 -> 2.7..5.4 px.
  # padding 1: columns with 1.7 <= j < 7.3 -> 2..7, rows with 1.7 <= i < 6.4 -> 2..5.
  # (Flooring the bounds would give columns 1..6 and rows 1..5: one pixel up-left.)
  # padding 0: columns with 2.7 <= j < 6.3 -> 3..6, rows with 2.7 <= i < 5.4 -> 3..5.
  # The same box given with swapped corners is sorted first; a box reaching outside the grid
  # (x -0.3..0.05 -> -3..0.5 px, y 0.5..1.4 -> 3..8.4 px) keeps columns 0..1 and rows 2..5.
  boxes = np.array([[0.27, 0.45, 0.63, 0.9], [0.63, 0.9, 0.27, 0.45], [-0.3, 0.5, 0.05, 1.4]],
                   np.float32)
  expected = np.zeros((3, 6, 10), bool)
  expected[0, 2:6, 2:8] = True
  expected[1, 2:6, 2:8] = True
  expected[2, 2:6, 0:2] = True
  np.testing.assert_array_equal(BOX_WINDOW(boxes, 6, 10, 1), expected)
  expected = np.zeros((6, 10), bool)
  expected[3:6, 3:7] = True
  np.testing.assert_array_equal(BOX_WINDOW(boxes[:1], 6, 10, 0)[0], expected)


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
