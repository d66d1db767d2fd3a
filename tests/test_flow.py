"""Tests of flow file I/O, OpenCV flow under the project's convention and colour coding."""

import cv2
import numpy as np
import pytest

from imseg_jax.data import files
from imseg_jax.data import flow
from imseg_jax.errors import DataError

SHIFT = (3.0, -2.0)  # (dx, dy): frame pixel (x, y) is at (x + 3, y - 2) in the pair


def _random_flow(h=9, w=13, seed=0):
  """Random flow within `flow.check_flow_values`' limit (twice the larger side)."""
  return np.random.default_rng(seed).uniform(-2 * w, 2 * w, (h, w, 2)).astype(np.float32)


def _texture_pair(h=64, w=80, seed=0):
  """A smooth random texture and the same texture moved by SHIFT."""
  rng = np.random.default_rng(seed)
  m = 8
  big = cv2.GaussianBlur(rng.integers(0, 256, (h + 2 * m, w + 2 * m, 3)).astype(np.uint8),
                         (5, 5), 1.5)
  dx, dy = int(SHIFT[0]), int(SHIFT[1])
  frame = big[m:m + h, m:m + w]
  pair = big[m - dy:m - dy + h, m - dx:m - dx + w]  # pair[y + dy, x + dx] = frame[y, x]
  return np.ascontiguousarray(frame), np.ascontiguousarray(pair)


def test_flo_round_trip_is_exact(tmp_path):
  f = _random_flow()
  flow.write_flo(tmp_path / 'a' / 'f.flo', f)
  raw = (tmp_path / 'a' / 'f.flo').read_bytes()
  assert np.frombuffer(raw, '<f4', 1)[0] == np.float32(202021.25)
  assert tuple(np.frombuffer(raw, '<i4', 2, offset=4)) == (13, 9)  # width, height
  out = flow.read_flo(tmp_path / 'a' / 'f.flo')
  assert out.dtype == np.float32
  np.testing.assert_array_equal(out, f)
  np.testing.assert_array_equal(flow.read_flow(tmp_path / 'a' / 'f.flo'), f)


@pytest.mark.parametrize('damage, reason', [
    (lambda raw: b'NOPE' + raw[4:], 'magic'),  # 'PIEH' is the magic
    (lambda raw: raw[:-5], 'truncated'),
    (lambda raw: raw[:8], 'magic'),
    (lambda raw: raw[:4] + np.array([0, 9], '<i4').tobytes() + raw[12:], 'size'),
])
def test_corrupt_flo_names_the_file(tmp_path, damage, reason):
  path = tmp_path / 'f.flo'
  flow.write_flo(path, _random_flow())
  path.write_bytes(damage(path.read_bytes()))
  with pytest.raises(DataError, match=reason) as e:
    flow.read_flo(path)
  assert str(path) in str(e.value)


def test_kitti_round_trip_and_layout(tmp_path):
  f = _random_flow()
  valid = np.random.default_rng(1).random(f.shape[:2]) < 0.8
  path = tmp_path / 'f.png'
  flow.write_kitti_flow(path, f, valid)
  out, out_valid = flow.read_kitti_flow(path)
  assert out.dtype == np.float32 and out_valid.dtype == bool
  np.testing.assert_array_equal(out_valid, valid)
  assert np.abs(out[valid] - f[valid]).max() <= 1 / 64
  assert (out[~valid] == 0).all()
  # On disk (OpenCV's BGR order): R = u * 64 + 2^15, G = v * 64 + 2^15, B = valid.
  raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
  assert raw.dtype == np.uint16
  np.testing.assert_allclose(raw[..., 2], np.rint(f[..., 0] * 64 + 2**15))
  np.testing.assert_allclose(raw[..., 1], np.rint(f[..., 1] * 64 + 2**15))
  np.testing.assert_array_equal(raw[..., 0], valid)


@pytest.mark.parametrize('value, reason', [
    (np.nan, '1 pixels with NaN or infinite'), (-np.inf, '1 pixels with NaN or infinite'),
    (1e9, 'value 1e\\+09 px is beyond 2x the 13x9 image')])
def test_read_flow_rejects_nonfinite_and_absurd_values(tmp_path, value, reason):
  f = _random_flow()
  f[2, 3, 1] = value
  flow.write_flo(tmp_path / 'f.flo', f)
  np.testing.assert_array_equal(flow.read_flo(tmp_path / 'f.flo'), f)   # the raw reader
  with pytest.raises(DataError, match=f'f.flo: flow .*{reason}'):
    flow.read_flow(tmp_path / 'f.flo')


def test_write_flow_dispatches_by_extension(tmp_path):
  f = _random_flow()
  f[0, 0] = np.nan
  flow.write_flow(tmp_path / 'f.png', f)
  out, valid = flow.read_kitti_flow(tmp_path / 'f.png')
  assert not valid[0, 0] and valid.sum() == valid.size - 1
  assert np.abs(flow.read_flow(tmp_path / 'f.png')[valid] - f[valid]).max() <= 1 / 64
  with pytest.raises(ValueError, match='.flo or .png'):
    flow.write_flow(tmp_path / 'f.npy', f)
  with pytest.raises(DataError, match='.flo or .png'):
    flow.read_flow(tmp_path / 'f.npy')
  files.write_image(tmp_path / 'rgb.png', np.zeros((4, 4, 3), np.uint8))
  with pytest.raises(DataError, match='16-bit'):
    flow.read_flow(tmp_path / 'rgb.png')


@pytest.mark.parametrize('method', ['dis-medium', 'farneback'])
def test_compute_flow_recovers_shift_with_the_convention(method):
  frame, pair = _texture_pair()
  f = flow.compute_flow(frame, pair, method)
  assert f.shape == frame.shape[:2] + (2,) and f.dtype == np.float32
  inner = f[12:-12, 12:-12]
  np.testing.assert_allclose(np.median(inner.reshape(-1, 2), axis=0), SHIFT, atol=0.25)
  # Backward warping the pair with the flow gives back the annotated frame.
  warped = flow.warp(pair, f).astype(np.float32)
  error = np.abs(warped - frame)[12:-12, 12:-12].mean()
  assert error < 3.0 and error < np.abs(pair.astype(np.float32) - frame)[12:-12, 12:-12].mean() / 5


def test_compute_flow_fast_presets_run():
  frame, pair = _texture_pair(seed=1)
  for method in ('dis-ultrafast', 'dis-fast'):
    assert flow.compute_flow(frame, pair, method).shape == (64, 80, 2)
  with pytest.raises(ValueError, match='dis-ultrafast, dis-fast, dis-medium, farneback'):
    flow.compute_flow(frame, pair, 'raft')


def test_warp_integer_shift():
  image = np.arange(20, dtype=np.float32).reshape(4, 5)
  shifted = flow.warp(image, np.full((4, 5, 2), (1.0, 0.0), np.float32))
  np.testing.assert_array_equal(shifted[:, :4], image[:, 1:])


def test_flow_to_color():
  f = np.zeros((2, 3, 2), np.float32)
  f[0, 0] = (5, 0)      # +x
  f[0, 1] = (-5, 0)     # -x
  f[0, 2] = (0, 5)      # +y (down)
  f[1, 1] = (1, 0)      # small +x
  f[1, 2] = np.nan
  rgb = flow.flow_to_color(f)
  assert rgb.shape == (2, 3, 3) and rgb.dtype == np.uint8
  np.testing.assert_array_equal(rgb[0, 0], (255, 0, 0))        # +x is red on the wheel
  assert rgb[0, 1, 2] == 255 and rgb[0, 1, 0] < 60             # -x is cyan/blue
  assert rgb[0, 2, 0] == 255 and 150 < rgb[0, 2, 1] < 255 and rgb[0, 2, 2] == 0  # +y: orange
  np.testing.assert_array_equal(rgb[1, 0], (255, 255, 255))    # no motion is white
  assert rgb[1, 1, 0] == 255 and rgb[1, 1, 1] > 180            # weak motion is pale
  np.testing.assert_array_equal(rgb[1, 2], (0, 0, 0))          # unknown flow is black
  # A larger max magnitude desaturates; beyond it the colour saturates.
  assert flow.flow_to_color(f, max_magnitude=10.0)[0, 0, 1] > 100
  np.testing.assert_array_equal(flow.flow_to_color(f, max_magnitude=1.0)[1, 1], (255, 0, 0))
  assert len(flow._colour_wheel()) == 55
