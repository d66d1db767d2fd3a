"""Sampling a scene without rendering it: the class and moving statistics of KITTI InstanceMotSeg
(`PAPER_COUNTS`, turned into per-object probabilities by `cell_probabilities`, with the schedule
of negative frames in `is_negative`), the street, buildings, skyline, light and ego-motion of a
world, each class's boxes and colours, the motion kinds and speeds, and placements that are
checked (ahead of the camera, not hidden, movers visibly moving relative to the ground) before an
object joins the scene (`sample_scene`).

`realism` r in [0, 1] (0: the original scenes, drawn from the same random numbers) makes a share
of the scenes closer to real footage: a fixed camera (share r/2; half of those a pole camera
raised 3-7 m and pitched down 8-22 degrees) or slow ego-motion (share r/4); walkers and riders
with articulated legs and arms swinging with a gait phase (`_part_pose`); walkers in groups; slow
movers (a share 0.3 r of the movers draws a speed under the usual range; the min_separation
rule still decides whether they move); occluders allowed to hide more of an object; more facade,
pavement, asphalt and sky colours.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from imseg_jax.config import CATEGORIES
from imseg_jax.data.synthetic.camera import FOCAL, rotation, to_camera
from imseg_jax.data.synthetic.shading import _AMBIENT

# (static, moving) object counts per class in KITTI InstanceMotSeg.
PAPER_COUNTS = {'car': (29656, 8788), 'van': (3388, 1382), 'truck': (542, 1117),
                'pedestrian': (927, 1358), 'cyclist': (243, 1292)}
OBJECTS_PER_FRAME = (2, 8)     # objects drawn per frame: 2 + Binomial(6, 0.45)
_OBJECTS_P = 0.45
STATIONARY_FRACTION = 0.15     # frames without ego-motion

FAR_DISTANCE = 110.0           # m: the distant skyline plane
REFERENCE_WIDTH = 256          # px: the separation thresholds are measured at this width
MIN_SEPARATION = 1.0
MIN_SEPARATION_WITH_EGO = 0.3
MAX_CONTACT_FLOW = 40.0        # px at REFERENCE_WIDTH: faster-looking placements are redrawn

_NOISE_SIZE = 128              # value-noise lattice (a power of two; periodic)
_TRIES_PER_DEPTH = 10          # placements tried at one distance before drawing another

_VEHICLE_PAINT = ((0.9, 0.9, 0.88), (0.07, 0.07, 0.08), (0.6, 0.61, 0.63), (0.32, 0.33, 0.35),
                  (0.62, 0.07, 0.06), (0.1, 0.2, 0.52), (0.12, 0.3, 0.18), (0.72, 0.62, 0.42),
                  (0.85, 0.68, 0.08))
_VEHICLE_PAINT_P = (0.24, 0.18, 0.16, 0.12, 0.09, 0.08, 0.04, 0.05, 0.04)
_CLOTHES = ((0.1, 0.1, 0.12), (0.2, 0.22, 0.4), (0.55, 0.1, 0.1), (0.75, 0.73, 0.7),
            (0.3, 0.35, 0.2), (0.45, 0.32, 0.2), (0.85, 0.55, 0.1), (0.2, 0.45, 0.6))
_SKIN = ((0.86, 0.68, 0.56), (0.62, 0.44, 0.32), (0.36, 0.25, 0.18))
_FACADES = ((0.78, 0.7, 0.58), (0.6, 0.3, 0.22), (0.62, 0.62, 0.6), (0.45, 0.36, 0.3),
            (0.85, 0.84, 0.8), (0.7, 0.6, 0.45), (0.5, 0.52, 0.55))
_TYRE = (0.05, 0.05, 0.05)
# Realism: more facade colours (plaster, brick, paint), pavement and asphalt tints, overcast skies.
_MORE_FACADES = ((0.82, 0.78, 0.66), (0.55, 0.22, 0.16), (0.38, 0.3, 0.26), (0.9, 0.88, 0.7),
                 (0.66, 0.72, 0.7), (0.3, 0.32, 0.36), (0.74, 0.5, 0.36), (0.92, 0.9, 0.92),
                 (0.52, 0.58, 0.48))
_PAVEMENT_TINTS = ((1.0, 1.0, 1.03), (1.08, 0.92, 0.86), (1.06, 1.02, 0.9), (0.96, 0.98, 1.04))
_ASPHALT_TINTS = ((1.0, 1.0, 1.03), (1.04, 1.0, 0.96), (0.97, 0.99, 1.04))
_OVERCAST = (0.7, 0.72, 0.76)

_STATIC_KINDS = {'car': (('parked', 0.6), ('stopped', 0.4)),
                 'van': (('parked', 0.6), ('stopped', 0.4)),
                 'truck': (('parked', 0.5), ('stopped', 0.5)),
                 'pedestrian': (('standing', 1.0),),
                 'cyclist': (('standing', 1.0),)}
_VEHICLE_MOTIONS = (('along', 0.4), ('oncoming', 0.32), ('with_ego', 0.2), ('crossing', 0.08))
_MOVING_KINDS = {'car': _VEHICLE_MOTIONS, 'van': _VEHICLE_MOTIONS,
                 'truck': (('along', 0.4), ('oncoming', 0.35), ('with_ego', 0.2),
                           ('crossing', 0.05)),
                 'pedestrian': (('walking', 0.55), ('crossing', 0.45)),
                 'cyclist': (('along', 0.4), ('oncoming', 0.3), ('crossing', 0.3))}
# Speed ranges (m per frame) by motion kind; pedestrians and cyclists have their own.
_SPEEDS = {'vehicle': {'along': (0.2, 1.6), 'oncoming': (0.4, 1.4), 'crossing': (0.3, 1.0)},
           'pedestrian': {'walking': (0.08, 0.18), 'crossing': (0.08, 0.2)},
           'cyclist': {'along': (0.25, 0.7), 'oncoming': (0.25, 0.7), 'crossing': (0.25, 0.6)}}
# Realism's slow movers: speeds (m per frame) below the usual range, from these lows.
_SLOW = {'vehicle': 0.05, 'pedestrian': 0.03, 'cyclist': 0.1}
_STRIDE = 1.4                  # m walked per gait cycle (two steps)
_CRANK = 4.5                   # m ridden per pedal revolution
# Distance ahead of the camera (m), log-uniform.
_AHEAD = {'vehicle': (3.5, 32.0), 'pedestrian': (3.0, 22.0), 'cyclist': (3.0, 25.0)}


def _family(category: str) -> str:
  return category if category in ('pedestrian', 'cyclist') else 'vehicle'


# ----------------------------------------------------------------------------- object geometry


def _object_corners(obj: dict, time: float) -> np.ndarray:
  """World corners [8, 3] of the object's bounding box at time `time` (0 = frame t, -1 = t-1)."""
  w, h, l = obj['size']
  local = np.array([(x, y, z) for x in (-w / 2, w / 2) for y in (-h, 0.0) for z in (-l / 2, l / 2)])
  return local @ rotation(obj['heading']).T + _object_centre(obj, time)


def _object_centre(obj: dict, time: float) -> np.ndarray:
  x, z = obj['position'] + time * obj['velocity']
  return np.array([x, 0.0, z])


def _part_pose(obj: dict, part: dict, time: float) -> tuple[np.ndarray, np.ndarray] | None:
  """(R [3, 3], b [3]) placing an articulated part at `time`: a point q of its rest box is at
  R q + b in the object's frame, R a swing about the x axis through the part's pivot (hip or
  shoulder) by `amplitude sin(phase + gait time)`, `gait` the object's phase advance per frame
  (0 for a static object, whose limbs keep one pose); None for a rigid part."""
  if part.get('swing') is None:
    return None
  amplitude, phase = part['swing']
  angle = amplitude * math.sin(phase + obj['gait'] * time)
  c, s = math.cos(angle), math.sin(angle)
  r = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
  return r, part['pivot'] - r @ part['pivot']


def _footprint(obj: dict, time: float) -> np.ndarray:
  """World ground points [5, 3] of the object: footprint centre and corners."""
  w, _, l = obj['size']
  corners = [(x, 0.0, z) for x in (-w / 2, w / 2) for z in (-l / 2, l / 2)]
  local = np.array([(0.0, 0.0, 0.0)] + corners)
  return local @ rotation(obj['heading']).T + _object_centre(obj, time)


def _separation(scene: dict, obj: dict) -> tuple[float, float]:
  """(smallest, largest) over the footprint of |object flow - static flow| and |object flow| (px
  at REFERENCE_WIDTH), measured at the ground points the object stands on."""
  ground = _footprint(obj, 0.0)
  now = to_camera(scene['camera'], ground)
  still = to_camera(scene['camera_prev'], ground)
  moved = to_camera(scene['camera_prev'], ground - np.array([obj['velocity'][0], 0.0,
                                                             obj['velocity'][1]]))
  f = FOCAL * REFERENCE_WIDTH
  project = lambda p: p[:, :2] / p[:, 2:]
  separation = f * np.linalg.norm(project(moved) - project(still), axis=1)
  flow = f * np.linalg.norm(project(moved) - project(now), axis=1)
  return float(separation.min()), float(flow.max())


def _image_rect(camera, corners: np.ndarray) -> tuple[float, float, float, float]:
  """Bounding rectangle (x0, y0, x1, y1) of points in normalised image coordinates."""
  p = to_camera(camera, corners)
  u, v = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
  return float(u.min()), float(v.min()), float(u.max()), float(v.max())


def _rect_overlap(a, b) -> float:
  w = min(a[2], b[2]) - max(a[0], b[0])
  h = min(a[3], b[3]) - max(a[1], b[1])
  return max(w, 0.0) * max(h, 0.0)



# ----------------------------------------------------------------------------- scene sampling


@functools.lru_cache(maxsize=16)
def cell_probabilities(negative_fraction: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Per-object (class, moving) probabilities that make a split match `PAPER_COUNTS`.

  Returns `(first, rest, static)`: a positive frame's first object is a mover of class
  `first [5]`, its other objects draw (class, moving) from `rest [5, 2]`; a negative frame's
  objects are static of class `static [5]`. Exact while negative frames hold fewer objects than the
  table has static ones (negative_fraction below about 0.7); clipped beyond.
  """
  counts = np.array([PAPER_COUNTS[c] for c in CATEGORIES], np.float64)   # [5, 2]
  target = counts / counts.sum()
  static = target[:, 0] / target[:, 0].sum()
  first = target[:, 1] / target[:, 1].sum()
  n = OBJECTS_PER_FRAME[0] + (OBJECTS_PER_FRAME[1] - OBJECTS_PER_FRAME[0]) * _OBJECTS_P
  positive = 1.0 - negative_fraction
  rest = target * n - negative_fraction * n * np.stack([static, np.zeros(5)], 1)
  rest -= positive * np.stack([np.zeros(5), first], 1)
  rest = np.clip(rest, 0.0, None)
  rest = rest / rest.sum() if rest.sum() > 0 else target
  return first, rest, static


def is_negative(index: int, negative_fraction: float) -> bool:
  """Whether frame `index` of a split is negative: round(fraction * n) of n frames, spread out."""
  q = round(negative_fraction * 1_000_000)
  return (index + 1) * q // 1_000_000 > index * q // 1_000_000


def _pick(rng: np.random.Generator, table) -> str:
  names, p = zip(*table)
  return names[rng.choice(len(names), p=np.array(p) / sum(p))]


def _colour(rng: np.random.Generator, palette, p=None, jitter: float = 0.08) -> np.ndarray:
  base = np.array(palette[rng.choice(len(palette), p=p)], np.float64)
  return np.clip(base * rng.uniform(1 - jitter, 1 + jitter, 3), 0.0, 1.0)


def _part(lo, hi, colour, glass=None, lamps=None) -> dict:
  """A box of an object in its local frame (x right, y down from the ground, z forward); `glass`
  and `lamps` are (y0, y1) bands drawn as windows on its sides and as lights on its ends."""
  return {'lo': np.array(lo, np.float64), 'hi': np.array(hi, np.float64),
          'colour': np.asarray(colour, np.float64), 'glass': glass, 'lamps': lamps}


def _limb(lo, hi, colour, pivot_y: float, amplitude: float, phase: float) -> dict:
  """An articulated part: a box swinging about the x axis through (0, pivot_y, 0)."""
  return {**_part(lo, hi, colour), 'pivot': np.array([0.0, pivot_y, 0.0]),
          'swing': (amplitude, phase)}


def _articulated_parts(rng: np.random.Generator, category: str) -> tuple[tuple, list[dict]]:
  """A walker (two legs, torso, two arms, head) or a rider (bicycle, two legs, torso, head) whose
  limbs swing in opposite phases; size, colours, swing amplitude and phase are drawn alike for
  static and moving objects (only the gait rate, set with the motion, differs)."""
  u = rng.uniform
  phase = u(0.0, 2 * math.pi)
  if category == 'pedestrian':
    h = u(1.5, 1.92)
    s = h / 1.75
    legs, top, skin = _colour(rng, _CLOTHES), _colour(rng, _CLOTHES), _colour(rng, _SKIN)
    leg, arm = u(0.25, 0.45), u(0.2, 0.4)
    hip, shoulder = -0.47 * h, -0.8 * h
    parts = [_limb((-0.16 * s, hip, -0.08), (-0.02 * s, 0, 0.08), legs, hip, leg, phase),
             _limb((0.02 * s, hip, -0.08), (0.16 * s, 0, 0.08), legs, hip, leg, phase + math.pi),
             _part((-0.22 * s, -0.83 * h, -0.13), (0.22 * s, -0.45 * h, 0.13), top),
             _limb((-0.31 * s, -0.82 * h, -0.05), (-0.23 * s, -0.47 * h, 0.05), top, shoulder,
                   arm, phase + math.pi),
             _limb((0.23 * s, -0.82 * h, -0.05), (0.31 * s, -0.47 * h, 0.05), top, shoulder,
                   arm, phase),
             _part((-0.09 * s, -h, -0.1), (0.09 * s, -0.85 * h, 0.1), skin)]
    return (0.62 * s, h, 0.4), parts
  h, l = u(1.6, 1.9), u(1.6, 1.8)
  legs, leg = _colour(rng, _CLOTHES), u(0.35, 0.55)
  parts = [_part((-0.06, -0.68, -l / 2), (0.06, 0, l / 2), _colour(rng, _CLOTHES[:3] + (_TYRE,))),
           _limb((-0.16, -0.95, -0.08), (-0.03, -0.35, 0.08), legs, -0.95, leg, phase),
           _limb((0.03, -0.95, -0.08), (0.16, -0.35, 0.08), legs, -0.95, leg, phase + math.pi),
           _part((-0.22, -(h - 0.24), -0.25), (0.22, -0.95, 0.15), _colour(rng, _CLOTHES)),
           _part((-0.1, -h, -0.1), (0.1, -(h - 0.25), 0.1), _colour(rng, _SKIN))]
  return (0.44, h, l), parts


def _object_parts(rng: np.random.Generator, category: str) -> tuple[tuple, list[dict]]:
  """Class-specific size (w, h, l) and boxes; drawn before, and independently of, the motion."""
  u = rng.uniform
  if category == 'car':
    w, h, l = u(1.6, 1.85), u(1.35, 1.6), u(3.8, 4.8)
    paint = _colour(rng, _VEHICLE_PAINT, _VEHICLE_PAINT_P)
    parts = [_part((-w / 2 + 0.06, -0.25 * h, -l / 2 + 0.45), (w / 2 - 0.06, 0, l / 2 - 0.45),
                   _TYRE),
             _part((-w / 2, -0.62 * h, -l / 2), (w / 2, -0.22 * h, l / 2), paint,
                   lamps=(-0.5 * h, -0.38 * h)),
             _part((-0.43 * w, -h, -0.32 * l), (0.43 * w, -0.62 * h, 0.18 * l), paint,
                   glass=(-h, -0.62 * h))]
  elif category == 'van':
    w, h, l = u(1.8, 2.0), u(1.9, 2.4), u(4.4, 5.4)
    paint = _colour(rng, _VEHICLE_PAINT, _VEHICLE_PAINT_P)
    parts = [_part((-w / 2 + 0.06, -0.18 * h, -l / 2 + 0.5), (w / 2 - 0.06, 0, l / 2 - 0.5), _TYRE),
             _part((-w / 2, -h, -l / 2), (w / 2, -0.16 * h, l / 2 - 0.8), paint,
                   glass=(-0.9 * h, -0.62 * h), lamps=(-0.42 * h, -0.3 * h)),
             _part((-w / 2, -0.5 * h, l / 2 - 0.8), (w / 2, -0.16 * h, l / 2), paint,
                   lamps=(-0.42 * h, -0.3 * h))]
  elif category == 'truck':
    w, h, l = u(2.3, 2.55), u(3.0, 3.8), u(6.5, 9.5)
    cab = _colour(rng, _VEHICLE_PAINT, _VEHICLE_PAINT_P)
    cargo = _colour(rng, _FACADES + _VEHICLE_PAINT[:4])
    parts = [_part((-w / 2 + 0.08, -0.14 * h, -l / 2 + 0.7), (w / 2 - 0.08, 0, l / 2 - 0.7), _TYRE),
             _part((-w / 2, -h, -l / 2), (w / 2, -0.13 * h, l / 2 - 2.4), cargo,
                   lamps=(-0.24 * h, -0.16 * h)),
             _part((-0.48 * w, -0.8 * h, l / 2 - 2.3), (0.48 * w, -0.13 * h, l / 2), cab,
                   glass=(-0.78 * h, -0.55 * h), lamps=(-0.3 * h, -0.22 * h))]
  elif category == 'pedestrian':
    h = u(1.5, 1.92)
    s = h / 1.75
    w, l = 0.48 * s, 0.3
    parts = [_part((-0.17 * s, -0.47 * h, -0.12), (0.17 * s, 0, 0.12), _colour(rng, _CLOTHES)),
             _part((-0.24 * s, -0.83 * h, -0.15), (0.24 * s, -0.47 * h, 0.15),
                   _colour(rng, _CLOTHES)),
             _part((-0.09 * s, -h, -0.1), (0.09 * s, -0.85 * h, 0.1), _colour(rng, _SKIN))]
  elif category == 'cyclist':
    h, l = u(1.6, 1.9), u(1.6, 1.8)
    w = 0.44
    parts = [_part((-0.06, -0.68, -l / 2), (0.06, 0, l / 2), _colour(rng, _CLOTHES[:3] + (_TYRE,))),
             _part((-0.16, -0.95, -0.2), (0.16, -0.35, 0.15), _colour(rng, _CLOTHES)),
             _part((-0.22, -(h - 0.24), -0.25), (0.22, -0.95, 0.15), _colour(rng, _CLOTHES)),
             _part((-0.1, -h, -0.1), (0.1, -(h - 0.25), 0.1), _colour(rng, _SKIN))]
  else:
    raise ValueError(f'unknown category {category!r}; expected one of {CATEGORIES}')
  return (w, h, l), parts


def _facades(rng: np.random.Generator, palette=_FACADES) -> dict:
  """Buildings along one side of the street: segments along z with a height (0: a gap), colour
  (from `palette`) and a window grid."""
  edges = [-40.0]
  while edges[-1] < FAR_DISTANCE + 10:
    edges.append(edges[-1] + rng.uniform(6.0, 22.0))
  n = len(edges) - 1
  heights = np.where(rng.random(n) < 0.15, 0.0, rng.uniform(5.0, 22.0, n))
  return {'edges': np.array(edges), 'heights': heights,
          'colours': np.stack([_colour(rng, palette, jitter=0.12)
                               for _ in range(n)]).astype(np.float32),
          'period': rng.uniform(2.4, 4.0, n), 'floor': rng.uniform(2.8, 3.5, n),
          'duty_x': rng.uniform(0.4, 0.65, n), 'duty_y': rng.uniform(0.4, 0.6, n),
          'window': np.stack([rng.uniform(0.08, 0.25) * np.array([0.9, 1.0, 1.15])
                              for _ in range(n)]).astype(np.float32)}


def _sample_world(rng: np.random.Generator, realism: float = 0.0) -> dict:
  """Street layout, ego-motion (camera poses at t and t-1), buildings, skyline, light, texture;
  with `realism`, the fixed, pole and slow cameras and the extra colours (module docstring)."""
  view = 'road'
  if realism > 0:
    view = _pick(rng, (('fixed', realism / 2), ('slow', realism / 4),
                       ('road', 1 - 3 * realism / 4)))
  stationary = view == 'fixed' or (view == 'road' and rng.random() < STATIONARY_FRACTION)
  if view == 'slow':
    forward = rng.uniform(0.03, 0.3)
    yaw_rate = float(np.clip(rng.normal(0.0, math.radians(0.3)), -math.radians(1), math.radians(1)))
  else:
    forward = 0.0 if stationary else rng.uniform(0.3, 1.2)
    yaw_rate = 0.0 if stationary else float(np.clip(rng.normal(0.0, math.radians(0.8)),
                                                    -math.radians(2.5), math.radians(2.5)))
  lanes = int(rng.choice([2, 3, 4], p=[0.4, 0.35, 0.25]))
  lane_width = rng.uniform(3.2, 3.8)
  oncoming = lanes // 2                        # the leftmost lanes carry oncoming traffic
  own = int(rng.integers(oncoming, lanes))
  left = -(own + 0.5) * lane_width
  road = {'left': left, 'right': left + lanes * lane_width, 'lanes': lanes,
          'lane_width': lane_width, 'oncoming': oncoming,
          'wall_left': left - rng.uniform(2.5, 5.5),
          'wall_right': left + lanes * lane_width + rng.uniform(2.5, 5.5),
          'dash_phase': rng.uniform(0.0, 9.0), 'asphalt': rng.uniform(0.28, 0.4),
          'pavement': rng.uniform(0.5, 0.62)}
  yaw = float(np.clip(rng.normal(0.0, math.radians(2.0)), -math.radians(6), math.radians(6)))
  x = rng.uniform(-0.3, 0.3)
  mid = yaw - yaw_rate / 2
  ego = forward * np.array([math.sin(mid), math.cos(mid)])   # world displacement t-1 -> t
  skyline_edges = np.cumsum(np.concatenate([[-300.0], rng.uniform(6.0, 25.0, 60)]))
  azimuth, elevation = rng.uniform(0, 2 * math.pi), rng.uniform(math.radians(25), math.radians(65))
  world = {
      'camera': (x, 0.0, yaw), 'camera_prev': (x - ego[0], -ego[1], yaw - yaw_rate),
      'ego': {'forward': forward, 'yaw_rate': yaw_rate, 'displacement': ego},
      'road': road, 'facades': (_facades(rng), _facades(rng)),
      'skyline': {'edges': skyline_edges, 'heights': rng.uniform(3.0, 16.0, 60),
                  'colours': np.stack([_colour(rng, _FACADES, jitter=0.15)
                                       for _ in range(60)]).astype(np.float32)},
      'sun': np.array([math.cos(elevation) * math.sin(azimuth), -math.sin(elevation),
                       math.cos(elevation) * math.cos(azimuth)], np.float32),
      'exposure': rng.uniform(0.85, 1.1) / (_AMBIENT + (1 - _AMBIENT) * math.sin(elevation)),
      'sky': np.array([rng.uniform(0.4, 0.55), rng.uniform(0.58, 0.68), rng.uniform(0.8, 0.92)],
                      np.float32),
      'noise': np.pad(rng.random((_NOISE_SIZE, _NOISE_SIZE), dtype=np.float32), ((0, 1), (0, 1)),
                      mode='wrap'),
      'objects': [], 'realism': realism,
  }
  if realism > 0:
    _realistic_world(rng, world, view)
  return world


def _realistic_world(rng: np.random.Generator, world: dict, view: str) -> None:
  """Realism's additions to a drawn world (in place): half the fixed cameras on a pole on the
  right pavement, raised and pitched down towards the street; facades from the larger palette;
  asphalt and pavement tints; an overcast sky in 30% of the worlds."""
  road = world['road']
  if view == 'fixed' and rng.random() < 0.5:
    x = road['right'] + rng.uniform(0.5, 2.0)              # the wall is 2.5 m or more away
    yaw = world['camera'][2] - rng.uniform(0.0, math.radians(12))
    pose = (x, 0.0, yaw, rng.uniform(3.0, 7.0), math.radians(rng.uniform(8.0, 22.0)))
    world['camera'] = world['camera_prev'] = pose
  world['facades'] = tuple(_facades(rng, _FACADES + _MORE_FACADES) for _ in range(2))
  for key, tints in (('tint', _ASPHALT_TINTS), ('pavement_tint', _PAVEMENT_TINTS)):
    tint = np.array(tints[rng.integers(len(tints))]) * rng.uniform(0.97, 1.03, 3)
    road[key] = tint.astype(np.float32)
  if rng.random() < 0.3:
    world['sky'] = (np.array(_OVERCAST) * rng.uniform(0.95, 1.05)).astype(np.float32)


def _motion(rng: np.random.Generator, scene: dict, category: str, kind: str, width: float,
            slow: bool = False):
  """Lateral position, heading and velocity [2] (m per frame) of a motion kind; `slow` draws the
  speed from realism's range under the usual one."""
  road = scene['road']
  lane_x = lambda i: road['left'] + (i + 0.5) * road['lane_width']
  own_lane = lane_x(int(rng.integers(road['oncoming'], road['lanes'])))
  jitter = rng.normal(0.0, math.radians(2.0))
  family = _family(category)
  if kind == 'parked':
    right = rng.random() < 0.65
    x = (road['right'] - width / 2 - rng.uniform(0.1, 0.4) if right else
         road['left'] + width / 2 + rng.uniform(0.1, 0.4))
    heading = 0.0 if right or rng.random() < 0.5 else math.pi
    return x, heading + jitter, np.zeros(2)
  if kind == 'stopped':
    lane = int(rng.integers(0, road['lanes']))
    heading = (math.pi if lane < road['oncoming'] else 0.0) + jitter
    return lane_x(lane) + rng.normal(0, 0.3), heading, np.zeros(2)
  if kind == 'standing':
    if rng.random() < 0.75:
      x = _pavement_x(rng, road)
    elif rng.random() < 0.7:
      x = road['right'] - rng.uniform(0.3, 0.8)                         # at the kerb
    else:
      x = road['left'] + rng.uniform(0.3, 0.8)
    if category == 'pedestrian':
      heading = rng.uniform(-math.pi, math.pi)
    else:
      heading = rng.choice([0.0, math.pi]) + jitter
    return x, heading, np.zeros(2)
  if kind == 'with_ego':
    ego = scene['ego']['displacement']
    return own_lane + rng.normal(0, 0.3), math.atan2(ego[0], ego[1]), rng.uniform(0.9, 1.1) * ego
  low, high = _SPEEDS[family][kind]
  speed = rng.uniform(_SLOW[family], low) if slow else rng.uniform(low, high)
  if kind == 'along':
    x = (road['right'] - rng.uniform(0.5, 1.0) if family == 'cyclist' else
         own_lane + rng.normal(0, 0.3))
    heading = jitter
  elif kind == 'oncoming':
    x = (road['left'] + rng.uniform(0.5, 1.0) if family == 'cyclist' else
         lane_x(int(rng.integers(0, road['oncoming']))) + rng.normal(0, 0.3))
    heading = math.pi + jitter
  elif kind == 'walking':
    x = _pavement_x(rng, road)
    heading = rng.choice([0.0, math.pi]) + rng.normal(0.0, math.radians(10))
  elif kind == 'crossing':
    x = rng.uniform(road['left'] - 0.5, road['right'] + 0.5)
    heading = rng.choice([-math.pi / 2, math.pi / 2]) + rng.normal(0.0, math.radians(8))
  else:
    raise ValueError(f'unknown motion kind {kind!r}')
  return x, heading, speed * np.array([math.sin(heading), math.cos(heading)])


def _pavement_x(rng: np.random.Generator, road: dict) -> float:
  if rng.random() < 0.5:
    return rng.uniform(road['wall_left'] + 0.5, road['left'] - 0.4)
  return rng.uniform(road['right'] + 0.4, road['wall_right'] - 0.5)


def _acceptable(scene: dict, obj: dict, others: list[dict], min_separation: float) -> bool:
  """Placement checks: ahead of the ego car in both frames, in the field of view, not inside
  another object, not hidden behind (or hiding) one, and, for movers, visibly moving."""
  corners = {when: _object_corners(obj, when) for when in (0.0, -1.0)}
  for when, camera in ((0.0, scene['camera']), (-1.0, scene['camera_prev'])):
    if to_camera(camera, corners[when])[:, 2].min() < 2.0:
      return False
  centre = to_camera(scene['camera'], _object_centre(obj, 0.0)[None])[0]
  if abs(centre[0] / centre[2]) > 0.55 / FOCAL:
    return False
  for other in others:
    for when in (0.0, -1.0):
      a, b = corners[when], _object_corners(other, when)
      if (a[:, 0].min() - 0.25 < b[:, 0].max() and b[:, 0].min() - 0.25 < a[:, 0].max() and
          a[:, 2].min() - 0.25 < b[:, 2].max() and b[:, 2].min() - 0.25 < a[:, 2].max()):
        return False
    rect_a, rect_b = obj['rect'], other['rect']
    farther = rect_a if centre[2] > other['depth'] else rect_b
    area = (farther[2] - farther[0]) * (farther[3] - farther[1])
    if _rect_overlap(rect_a, rect_b) > (0.8 if scene['realism'] > 0 else 0.6) * area:
      return False
  if obj['moving']:
    separation, flow = _separation(scene, obj)
    needed = MIN_SEPARATION_WITH_EGO if obj['motion'] == 'with_ego' else min_separation
    if separation < needed or flow > MAX_CONTACT_FLOW:
      return False
  return True


def _place_object(rng: np.random.Generator, scene: dict, others: list[dict], category: str,
                  moving: bool, tries: int, min_separation: float,
                  follow: bool = False) -> dict | None:
  """Draws the object's appearance once, then placements until one is acceptable.

  The distance ahead is kept for `_TRIES_PER_DEPTH` motions before it is redrawn, so that movers
  (which must show a visible separation, easier when near) are not much nearer than static
  objects: size on the image says little about motion.
  """
  realism = scene['realism']
  family = _family(category)
  articulated = realism > 0 and family != 'vehicle'
  size, parts = (_articulated_parts if articulated else _object_parts)(rng, category)
  texture = rng.uniform(0.0, _NOISE_SIZE, 2)
  if follow:
    obj = _companion(rng, scene, others, size, parts, texture, min_separation)
    if obj is not None:
      return obj
  kinds = _MOVING_KINDS[category] if moving else _STATIC_KINDS[category]
  if scene['ego']['forward'] == 0.0:
    kinds = tuple(k for k in kinds if k[0] != 'with_ego')
  lo, hi = _AHEAD[family]
  camera = scene['camera']
  for i in range(tries):
    if i % _TRIES_PER_DEPTH == 0:
      ahead = lo * (hi / lo) ** rng.random()
    kind = _pick(rng, kinds)
    slow = realism > 0 and moving and rng.random() < 0.3 * realism
    x, heading, velocity = _motion(rng, scene, category, kind, size[0], slow)
    z = camera[1] + ahead * math.cos(camera[2]) + (x - camera[0]) * math.tan(camera[2])
    obj = _candidate(scene, category, moving, kind, size, parts, texture, np.array([x, z]),
                     heading, velocity)
    if _acceptable(scene, obj, others, min_separation):
      return obj
  return None


def _candidate(scene: dict, category: str, moving: bool, kind: str, size, parts, texture,
               position: np.ndarray, heading: float, velocity: np.ndarray) -> dict:
  """An object dict at a placement, with its image rectangle, depth and (with realism) its gait:
  the limbs' phase advance per frame, one cycle per _STRIDE walked or _CRANK ridden."""
  obj = {'category': category, 'moving': moving, 'motion': kind, 'size': size, 'parts': parts,
         'texture': texture, 'position': position, 'heading': float(heading),
         'velocity': velocity}
  if scene['realism'] > 0:
    cycle = _STRIDE if category == 'pedestrian' else _CRANK
    obj['gait'] = 2 * math.pi * float(np.linalg.norm(velocity)) / cycle
  camera = scene['camera']
  obj['rect'] = _image_rect(camera, _object_corners(obj, 0.0))
  obj['depth'] = float(to_camera(camera, _object_centre(obj, 0.0)[None])[0, 2])
  return obj


def _companion(rng: np.random.Generator, scene: dict, others: list[dict], size, parts, texture,
               min_separation: float) -> dict | None:
  """Realism's groups: a moving walker beside or just behind the last one placed, with its heading
  and nearly its velocity; None when there is none to join or no acceptable place beside it (the
  walker is then placed on its own)."""
  walkers = [o for o in others if o['category'] == 'pedestrian' and o['moving']]
  if not walkers:
    return None
  leader = walkers[-1]
  heading = leader['heading']
  across = np.array([math.cos(heading), -math.sin(heading)])
  along = np.array([math.sin(heading), math.cos(heading)])
  for _ in range(_TRIES_PER_DEPTH):
    offset = (rng.choice([-1.0, 1.0]) * rng.uniform(0.9, 1.3) * across
              + rng.uniform(-0.6, 0.6) * along)
    obj = _candidate(scene, 'pedestrian', True, leader['motion'], size, parts, texture,
                     leader['position'] + offset, heading,
                     leader['velocity'] * rng.uniform(0.95, 1.05))
    if _acceptable(scene, obj, others, min_separation):
      return obj
  return None


def sample_scene(rng: np.random.Generator, negative: bool, negative_fraction: float = 0.2,
                 min_separation: float = MIN_SEPARATION, realism: float = 0.0) -> dict:
  """A scene without rendering it: world, camera poses, ego-motion and the object list (with
  `realism`, the module docstring's additions).

  Objects are dicts: `category`, `moving`, `motion` (kind, e.g. 'parked', 'crossing',
  'with_ego'), `size` (w, h, l), `position` [2] (x, z of the footprint centre at frame t),
  `heading`, `velocity` [2] (world displacement from t-1 to t), `parts` (boxes), `rect` and
  `depth` (normalised image rectangle and camera depth at frame t); with realism, walkers and riders
  have articulated `parts` and a `gait`.
  """
  scene = _sample_world(rng, realism)
  first, rest, static = cell_probabilities(float(negative_fraction))
  low, high = OBJECTS_PER_FRAME
  n = low + int(rng.binomial(high - low, _OBJECTS_P))
  if negative:
    cells = [(int(c), False) for c in rng.choice(5, n, p=static)]
  else:
    cells = [(int(rng.choice(5, p=first)), True)]
    cells += [(int(c) // 2, bool(c % 2)) for c in rng.choice(10, n - 1, p=rest.reshape(-1))]
  follows = [False] * len(cells)
  if realism > 0:
    cells, follows = _groups(rng, cells, realism)
  for i, ((c, moving), follow) in enumerate(zip(cells, follows)):
    obj = _place_object(rng, scene, scene['objects'], CATEGORIES[c], moving, 60 if i == 0 else 30,
                        min_separation, follow)
    if obj is not None:
      scene['objects'].append(obj)
  return scene


def _groups(rng: np.random.Generator, cells: list, realism: float) -> tuple[list, list[bool]]:
  """Realism's pairs of walkers, keeping the expected number of every (class, moving) cell: each
  moving-pedestrian cell after the first is dropped with probability r / (1 + r), else followed,
  with probability r, by a second walker that joins it (`follows` True), while the frame has room.
  """
  pedestrian = CATEGORIES.index('pedestrian')
  out, follows = cells[:1], [False]
  for i, cell in enumerate(cells[1:], 2):
    if cell != (pedestrian, True):
      out.append(cell)
      follows.append(False)
      continue
    if rng.random() < realism / (1 + realism):
      continue
    out.append(cell)
    follows.append(False)
    if rng.random() < realism and len(out) + len(cells) - i < OBJECTS_PER_FRAME[1]:
      out.append(cell)
      follows.append(True)
  return out, follows
