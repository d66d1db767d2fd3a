"""Colours of the ray-cast surfaces, free of aliasing so that both frames of a pair look alike:
periodic value noise and band-limited fractal noise (`_fbm`), box-filtered coverage of intervals and
stripes (painted edges), the asphalt, pavements (tinted with realism) and lane markings of the
ground, building facades with windows, the skyline, the sky, object paint with windows and lamps,
and ambient plus Lambert lighting (`_diffuse`).
"""

from __future__ import annotations

import numpy as np

_AMBIENT = 0.5
_EDGE_BLUR = 2.0               # painted edges are box-filtered over this many pixels (no aliasing)

_GLASS = np.array((0.1, 0.12, 0.15), np.float32)
_REAR_LAMP = np.array((0.8, 0.06, 0.05), np.float32)
_HEAD_LAMP = np.array((0.95, 0.93, 0.82), np.float32)
_MARKING = 0.85


def _value_noise(table: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
  """Smooth value noise in [-0.5, 0.5] at lattice coordinates (u, v); `table` [n + 1, n + 1] is a
  periodic lattice with its first row and column repeated at the end."""
  n = table.shape[0] - 1
  iu, iv = np.floor(u), np.floor(v)
  fu, fv = u - iu, v - iv
  fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
  base = (iv.astype(np.int32) & (n - 1)) * (n + 1) + (iu.astype(np.int32) & (n - 1))
  flat = table.reshape(-1)
  a, b = flat.take(base), flat.take(base + 1)
  c, d = flat.take(base + n + 1), flat.take(base + n + 2)
  top = a + (b - a) * fu
  bottom = c + (d - c) * fu
  return top + (bottom - top) * fv - 0.5


def _fbm(table, u, v, footprint, frequency: float, octaves: int, offset: float = 0.0) -> np.ndarray:
  """Band-limited fractal noise (about [-0.5, 0.5]) at surface coordinates (u, v) in metres:
  octaves whose lattice spacing is under 4 footprints (metres per pixel) fade out, so textures
  do not alias and look the same in both frames."""
  total = np.zeros_like(u)
  norm = 0.0
  for k in range(octaves):
    f = frequency * 2.0 ** k
    weight = np.clip(1.0 / (2.0 * f * footprint) - 1.0, 0.0, 1.0)
    norm += 0.5 ** k
    if weight.max() > 0:
      total += weight * 0.5 ** k * _value_noise(table, u * f + 31.7 * k + offset, v * f + 11.3 * k)
  return total / norm


def _interval_coverage(x, footprint, lo, hi):
  """Share of the filter [x - B/2, x + B/2] (B = _EDGE_BLUR pixel footprints) inside [lo, hi]."""
  width = _EDGE_BLUR * footprint
  return np.clip((np.minimum(x + width / 2, hi) - np.maximum(x - width / 2, lo)) / width, 0.0, 1.0)


def _stripe_coverage(x, footprint, period, duty, phase=0.0):
  """Share of the filter around x covered by the stripes [k period + phase, + duty period)."""
  def integral(s):
    s = s - phase
    k = np.floor(s / period)
    return k * duty * period + np.minimum(s - k * period, duty * period)
  width = _EDGE_BLUR * footprint
  return (integral(x + width / 2) - integral(x - width / 2)) / width


def _ground_colour(scene: dict, x, z, fx, fz) -> np.ndarray:
  """Asphalt, pavements, kerbs and lane markings at ground points (x, z) [N]; fx, fz are the
  pixel footprints across and along the street."""
  road, table = scene['road'], scene['noise']
  f = np.maximum(fx, fz)
  asphalt = road['asphalt'] * (1 + 0.5 * _fbm(table, x, z, f, 2.0, 4)
                               + 0.25 * _fbm(table, x, z, f, 0.2, 1, 57.0))
  tiles = _stripe_coverage(x, fx, 0.6, 0.9) * _stripe_coverage(z, fz, 0.6, 0.9)
  pavement = (road['pavement'] * (1 + 0.35 * _fbm(table, x, z, f, 1.5, 3, 91.0))
              * (0.88 + 0.12 * tiles))
  on_road = _interval_coverage(x, fx, road['left'], road['right'])
  lum = on_road * asphalt + (1 - on_road) * pavement
  kerb = (_interval_coverage(x, fx, road['left'] - 0.25, road['left']) +
          _interval_coverage(x, fx, road['right'], road['right'] + 0.25))
  lum = lum + kerb * (0.72 - lum)
  marks = [_interval_coverage(x, fx, road['left'] + 0.2, road['left'] + 0.35),
           _interval_coverage(x, fx, road['right'] - 0.35, road['right'] - 0.2)]
  for i in range(1, road['lanes']):
    line = _interval_coverage(x, fx, road['left'] + i * road['lane_width'] - 0.08,
                              road['left'] + i * road['lane_width'] + 0.08)
    if i != road['oncoming']:
      line = line * _stripe_coverage(z, fz, 9.0, 1 / 3, road['dash_phase'])
    marks.append(line)
  lum = lum + np.maximum.reduce(marks) * (_MARKING - lum)
  if 'tint' not in road:
    return lum[:, None] * np.array([1.0, 1.0, 1.03], np.float32)
  on_road = on_road[:, None]                              # realism: asphalt and pavement tints
  return lum[:, None] * (on_road * road['tint'] + (1 - on_road) * road['pavement_tint'])


def _facade_colour(scene: dict, side: int, z, height, fz, fy) -> np.ndarray:
  """Building walls with windows at wall points (z along the street, height above ground);
  neighbouring buildings blend over the edge filter so their border does not alias."""
  facade, table = scene['facades'][side], scene['noise']
  edges, last = facade['edges'], len(facade['heights']) - 1
  seg = np.clip(np.searchsorted(edges, z, 'right') - 1, 0, last)
  before = _interval_coverage(z, fz, -np.inf, edges[seg])[:, None]
  after = _interval_coverage(z, fz, edges[seg + 1], np.inf)[:, None]
  colours = facade['colours']
  base = ((1 - before - after) * colours[seg] + before * colours[np.maximum(seg - 1, 0)]
          + after * colours[np.minimum(seg + 1, last)])
  grain = _fbm(table, z, height, np.maximum(fz, fy), 1.5, 3, 17.0 + 40 * side)
  base = base * (1 + 0.3 * grain)[:, None]
  period, duty_x, floor = facade['period'][seg], facade['duty_x'][seg], facade['floor'][seg]
  windows = (_stripe_coverage(z - edges[seg], fz, period, duty_x, (1 - duty_x) * period / 2)
             * _stripe_coverage(height, fy, floor, facade['duty_y'][seg], 0.8)
             * _interval_coverage(height, fy, 1.0, facade['heights'][seg] - 0.8)
             * _interval_coverage(z, fz, edges[seg] + 0.3, edges[seg + 1] - 0.3))
  return base + windows[:, None] * (facade['window'][seg] - base)


def _skyline_colour(scene: dict, x, height) -> np.ndarray:
  skyline, table = scene['skyline'], scene['noise']
  seg = np.clip(np.searchsorted(skyline['edges'], x, 'right') - 1, 0, len(skyline['heights']) - 1)
  haze = scene['sky'] * 0.3 + 0.55
  grain = _value_noise(table, x * 0.5 + 3.0, height * 0.5 + 70.0)
  return (0.45 * skyline['colours'][seg] + 0.55 * haze) * (1 + 0.1 * grain)[:, None]


def _sky_colour(scene: dict, dx, dy, dz) -> np.ndarray:
  """Sky at infinity: a function of the ray direction only (it moves with the camera's rotation)."""
  elevation = -dy / np.sqrt(dx * dx + dy * dy + dz * dz)
  azimuth = np.arctan2(dx, dz)
  top, horizon = scene['sky'], np.array([0.8, 0.86, 0.93], np.float32)
  t = np.clip(elevation / 0.6, 0.0, 1.0)[:, None]
  clouds = _value_noise(scene['noise'], azimuth * 8 + 5.0, elevation * 14 + 50.0)
  clouds = np.clip(2.5 * clouds, 0, 1)
  return (horizon + t * (top - horizon)) * (1 - 0.3 * clouds[:, None]) + 0.3 * clouds[:, None]


def _object_colour(scene: dict, obj: dict, local, part, axis, sign, footprint) -> np.ndarray:
  """Colour of object points at local coordinates [N, 3], hit on `part` [N] through the face with
  normal axis `axis` [N] (0 x, 1 y, 2 z) and `sign` [N]."""
  parts = obj['parts']
  lo = np.stack([p['lo'] for p in parts]).astype(np.float32)[part]   # [N, 3]
  hi = np.stack([p['hi'] for p in parts]).astype(np.float32)[part]
  colour = np.stack([p['colour'] for p in parts]).astype(np.float32)[part]
  lx, ly, lz = local[:, 0], local[:, 1], local[:, 2]
  # Face-plane coordinates: across the face (u) and up it (v).
  u = np.where(axis == 0, lz, lx)
  v = np.where(axis == 1, lz, ly)
  grain = _fbm(scene['noise'], u + obj['texture'][0], v + obj['texture'][1], footprint, 3.0, 2)
  colour = colour * (1 + 0.12 * grain)[:, None]
  side = (axis != 1).astype(np.float32)
  u_lo = np.where(axis == 0, lo[:, 2], lo[:, 0])
  u_hi = np.where(axis == 0, hi[:, 2], hi[:, 0])
  glass = np.array([p['glass'] or (0.0, 0.0) for p in parts], np.float32)[part]
  is_glass = (side * _interval_coverage(u, footprint, u_lo + 0.07, u_hi - 0.07)
              * _interval_coverage(ly, footprint, glass[:, 0] + 0.05, glass[:, 1] - 0.02))
  reflection = np.clip((ly - glass[:, 0]) / np.maximum(glass[:, 1] - glass[:, 0], 1e-3), 0, 1)
  colour = colour + is_glass[:, None] * (_GLASS + 0.12 * reflection[:, None] - colour)
  lamps = np.array([p['lamps'] or (0.0, 0.0) for p in parts], np.float32)[part]
  is_lamp = ((axis == 2) * _interval_coverage(ly, footprint, lamps[:, 0], lamps[:, 1])
             * _interval_coverage(np.abs(lx), footprint, hi[:, 0] - 0.32, hi[:, 0] - 0.05))
  lamp = np.where((sign > 0)[:, None], _HEAD_LAMP, _REAR_LAMP)
  return colour + is_lamp[:, None] * (lamp - colour)


def _diffuse(sun: np.ndarray, normal_x, normal_y, normal_z):
  lambert = normal_x * sun[0] + normal_y * sun[1] + normal_z * sun[2]
  return _AMBIENT + (1 - _AMBIENT) * np.clip(lambert, 0.0, None)
