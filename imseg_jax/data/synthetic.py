"""Synthetic road scenes seen by a moving camera: the project's embedded default data set.

Each frame is a straight street (asphalt with lane markings, pavements, building facades, a distant
skyline, sky) holding 2-8 vehicles, pedestrians and cyclists built from boxes, ray cast twice with a
pinhole camera: at time t (the annotated frame) and at t-1 (its pair), from two poses related by
the ego-motion (forward translation and yaw; some frames have none). Ray casting gives every
pixel's 3D point, so the flow is exact: the point's position at t-1 (objects move rigidly by their
own displacement, the world not at all) projected into the t-1 camera.

Static and moving objects draw their appearance (shape, size, colour, texture) from the same
distributions, so only motion tells them apart, as on KITTI; class and moving frequencies follow
the InstanceMotSeg table (`PAPER_COUNTS`, REFERENCE.md section 1). A share of frames
(`negative_fraction`) holds static objects only; every other frame holds at least one mover.
Units are metres and frames (10 Hz); a moving object's flow differs from the static flow of the
ground it stands on by at least `min_separation` px (default `MIN_SEPARATION`) (objects driving with the ego vehicle, which
look nearly still, by at least `MIN_SEPARATION_WITH_EGO` px), at a 256 px wide image.

  python -m imseg_jax.data.synthetic --out ROOT --num-train 1000 --num-val 200 \
      --height 256 --width 256 --seed 0 [--negative-fraction 0.2] [--workers 2]

The root follows DESIGN.md: `images/<seq>/000001.png` (frame t), `pairs/<seq>/000000.png`
(frame t-1), `flow/<seq>/000001.flo`, one sequence per frame, and `synthetic.json` with the
arguments that made it. The same arguments give byte-identical files whatever the worker count.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import multiprocessing
import os
import pathlib
import shutil
import sys
import tempfile
import time

import numpy as np
import tqdm

from imseg_jax.config import CATEGORIES
from imseg_jax.data import flow as flow_io
from imseg_jax.data import format as fmt

VERSION = 1  # bump whenever the output changes, so cached roots are regenerated

# (static, moving) object counts per class in KITTI InstanceMotSeg.
PAPER_COUNTS = {'car': (29656, 8788), 'van': (3388, 1382), 'truck': (542, 1117),
                'pedestrian': (927, 1358), 'cyclist': (243, 1292)}
SPLITS = ('train', 'val')
MIN_AREA = 20                  # px: less visible objects are not annotated (they still occlude)
OBJECTS_PER_FRAME = (2, 8)     # objects drawn per frame: 2 + Binomial(6, 0.45)
_OBJECTS_P = 0.45
STATIONARY_FRACTION = 0.15     # frames without ego-motion

CAMERA_HEIGHT = 1.65           # m above the ground (KITTI)
FOCAL = 0.6                    # focal length in image widths (about 80 degrees field of view)
HORIZON = 0.45                 # principal point row, as a fraction of the image height
FAR_DISTANCE = 110.0           # m: the distant skyline plane
REFERENCE_WIDTH = 256          # px: the separation thresholds are measured at this width
MIN_SEPARATION = 1.0
MIN_SEPARATION_WITH_EGO = 0.3
MAX_CONTACT_FLOW = 40.0        # px at REFERENCE_WIDTH: faster-looking placements are redrawn

SKY, GROUND, WALL_LEFT, WALL_RIGHT, FAR = 0, 1, 2, 3, 4
OBJECT_BASE = 8                # label of object k is OBJECT_BASE + k

_NOISE_SIZE = 128              # value-noise lattice (a power of two; periodic)
_AMBIENT = 0.5
_EDGE_BLUR = 2.0               # painted edges are box-filtered over this many pixels (no aliasing)
_TRIES_PER_DEPTH = 10          # placements tried at one distance before drawing another
_MAX_ATTEMPTS = 8              # scenes drawn for a frame before a positive frame gives up a mover

_VEHICLE_PAINT = ((0.9, 0.9, 0.88), (0.07, 0.07, 0.08), (0.6, 0.61, 0.63), (0.32, 0.33, 0.35),
                  (0.62, 0.07, 0.06), (0.1, 0.2, 0.52), (0.12, 0.3, 0.18), (0.72, 0.62, 0.42),
                  (0.85, 0.68, 0.08))
_VEHICLE_PAINT_P = (0.24, 0.18, 0.16, 0.12, 0.09, 0.08, 0.04, 0.05, 0.04)
_CLOTHES = ((0.1, 0.1, 0.12), (0.2, 0.22, 0.4), (0.55, 0.1, 0.1), (0.75, 0.73, 0.7),
            (0.3, 0.35, 0.2), (0.45, 0.32, 0.2), (0.85, 0.55, 0.1), (0.2, 0.45, 0.6))
_SKIN = ((0.86, 0.68, 0.56), (0.62, 0.44, 0.32), (0.36, 0.25, 0.18))
_FACADES = ((0.78, 0.7, 0.58), (0.6, 0.3, 0.22), (0.62, 0.62, 0.6), (0.45, 0.36, 0.3),
            (0.85, 0.84, 0.8), (0.7, 0.6, 0.45), (0.5, 0.52, 0.55))
_GLASS = np.array((0.1, 0.12, 0.15), np.float32)
_TYRE = (0.05, 0.05, 0.05)
_REAR_LAMP = np.array((0.8, 0.06, 0.05), np.float32)
_HEAD_LAMP = np.array((0.95, 0.93, 0.82), np.float32)
_MARKING = 0.85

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
# Distance ahead of the camera (m), log-uniform.
_AHEAD = {'vehicle': (3.5, 32.0), 'pedestrian': (3.0, 22.0), 'cyclist': (3.0, 25.0)}


def _family(category: str) -> str:
  return category if category in ('pedestrian', 'cyclist') else 'vehicle'


# ----------------------------------------------------------------------------- geometry


def intrinsics(height: int, width: int) -> tuple[float, float, float]:
  """(focal, cx, cy) in px; pixel (x, y) has its centre at image coordinates (x, y)."""
  return FOCAL * width, (width - 1) / 2, HORIZON * (height - 1)


def rotation(yaw: float) -> np.ndarray:
  """[3, 3] rotation about the (downward) y axis; its columns are the rotated frame's axes."""
  c, s = math.cos(yaw), math.sin(yaw)
  return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def camera_origin(camera, dtype=np.float64) -> np.ndarray:
  """World position of a camera pose (x, z, yaw); the world's ground is y = 0, y points down."""
  return np.array([camera[0], -CAMERA_HEIGHT, camera[1]], dtype)


def to_camera(camera, points: np.ndarray) -> np.ndarray:
  """World points [N, 3] in the camera's frame (x right, y down, z forward)."""
  return (points - camera_origin(camera)) @ rotation(camera[2])


def _object_corners(obj: dict, time: float) -> np.ndarray:
  """World corners [8, 3] of the object's bounding box at time `time` (0 = frame t, -1 = t-1)."""
  w, h, l = obj['size']
  local = np.array([(x, y, z) for x in (-w / 2, w / 2) for y in (-h, 0.0) for z in (-l / 2, l / 2)])
  return local @ rotation(obj['heading']).T + _object_centre(obj, time)


def _object_centre(obj: dict, time: float) -> np.ndarray:
  x, z = obj['position'] + time * obj['velocity']
  return np.array([x, 0.0, z])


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


def _facades(rng: np.random.Generator) -> dict:
  """Buildings along one side of the street: segments along z with a height (0: a gap), colour
  and a window grid."""
  edges = [-40.0]
  while edges[-1] < FAR_DISTANCE + 10:
    edges.append(edges[-1] + rng.uniform(6.0, 22.0))
  n = len(edges) - 1
  heights = np.where(rng.random(n) < 0.15, 0.0, rng.uniform(5.0, 22.0, n))
  return {'edges': np.array(edges), 'heights': heights,
          'colours': np.stack([_colour(rng, _FACADES, jitter=0.12)
                               for _ in range(n)]).astype(np.float32),
          'period': rng.uniform(2.4, 4.0, n), 'floor': rng.uniform(2.8, 3.5, n),
          'duty_x': rng.uniform(0.4, 0.65, n), 'duty_y': rng.uniform(0.4, 0.6, n),
          'window': np.stack([rng.uniform(0.08, 0.25) * np.array([0.9, 1.0, 1.15])
                              for _ in range(n)]).astype(np.float32)}


def _sample_world(rng: np.random.Generator) -> dict:
  """Street layout, ego-motion (camera poses at t and t-1), buildings, skyline, light, texture."""
  stationary = rng.random() < STATIONARY_FRACTION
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
  return {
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
      'objects': [],
  }


def _motion(rng: np.random.Generator, scene: dict, category: str, kind: str, width: float):
  """Lateral position, heading and velocity [2] (m per frame) of a motion kind."""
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
  speed = rng.uniform(*_SPEEDS[family][kind])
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
    if _rect_overlap(rect_a, rect_b) > 0.6 * area:
      return False
  if obj['moving']:
    separation, flow = _separation(scene, obj)
    needed = MIN_SEPARATION_WITH_EGO if obj['motion'] == 'with_ego' else min_separation
    if separation < needed or flow > MAX_CONTACT_FLOW:
      return False
  return True


def _place_object(rng: np.random.Generator, scene: dict, others: list[dict], category: str,
                  moving: bool, tries: int, min_separation: float) -> dict | None:
  """Draws the object's appearance once, then placements until one is acceptable.

  The distance ahead is kept for `_TRIES_PER_DEPTH` motions before it is redrawn, so that movers
  (which must show a visible separation, easier when near) are not much nearer than static
  objects: size on the image says little about motion.
  """
  size, parts = _object_parts(rng, category)
  texture = rng.uniform(0.0, _NOISE_SIZE, 2)
  family = _family(category)
  kinds = _MOVING_KINDS[category] if moving else _STATIC_KINDS[category]
  if scene['ego']['forward'] == 0.0:
    kinds = tuple(k for k in kinds if k[0] != 'with_ego')
  lo, hi = _AHEAD[family]
  camera = scene['camera']
  for i in range(tries):
    if i % _TRIES_PER_DEPTH == 0:
      ahead = lo * (hi / lo) ** rng.random()
    kind = _pick(rng, kinds)
    x, heading, velocity = _motion(rng, scene, category, kind, size[0])
    z = camera[1] + ahead * math.cos(camera[2]) + (x - camera[0]) * math.tan(camera[2])
    obj = {'category': category, 'moving': moving, 'motion': kind, 'size': size, 'parts': parts,
           'texture': texture, 'position': np.array([x, z]), 'heading': float(heading),
           'velocity': velocity}
    obj['rect'] = _image_rect(camera, _object_corners(obj, 0.0))
    obj['depth'] = float(to_camera(camera, _object_centre(obj, 0.0)[None])[0, 2])
    if _acceptable(scene, obj, others, min_separation):
      return obj
  return None


def sample_scene(rng: np.random.Generator, negative: bool, negative_fraction: float = 0.2,
                 min_separation: float = MIN_SEPARATION) -> dict:
  """A scene without rendering it: world, camera poses, ego-motion and the object list.

  Objects are dicts: `category`, `moving`, `motion` (kind, e.g. 'parked', 'crossing',
  'with_ego'), `size` (w, h, l), `position` [2] (x, z of the footprint centre at frame t),
  `heading`, `velocity` [2] (world displacement from t-1 to t), `parts` (boxes), `rect` and
  `depth` (normalised image rectangle and camera depth at frame t).
  """
  scene = _sample_world(rng)
  first, rest, static = cell_probabilities(float(negative_fraction))
  low, high = OBJECTS_PER_FRAME
  n = low + int(rng.binomial(high - low, _OBJECTS_P))
  if negative:
    cells = [(int(c), False) for c in rng.choice(5, n, p=static)]
  else:
    cells = [(int(rng.choice(5, p=first)), True)]
    cells += [(int(c) // 2, bool(c % 2)) for c in rng.choice(10, n - 1, p=rest.reshape(-1))]
  for i, (c, moving) in enumerate(cells):
    obj = _place_object(rng, scene, scene['objects'], CATEGORIES[c], moving, 60 if i == 0 else 30,
                        min_separation)
    if obj is not None:
      scene['objects'].append(obj)
  return scene


# ----------------------------------------------------------------------------- textures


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
  tint = np.array([1.0, 1.0, 1.03], np.float32)
  return lum[:, None] * tint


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


# ----------------------------------------------------------------------------- rendering


def _rays(camera, height: int, width: int):
  """Per-pixel world ray directions, separable: dx [1, W], dy [H, 1], dz [1, W] (camera z = 1)."""
  f, cx, cy = intrinsics(height, width)
  a = (np.arange(width, dtype=np.float32) - np.float32(cx)) / np.float32(f)
  b = (np.arange(height, dtype=np.float32) - np.float32(cy)) / np.float32(f)
  c, s = np.float32(math.cos(camera[2])), np.float32(math.sin(camera[2]))
  return (c * a + s)[None], b[:, None], (c - s * a)[None]


def _cast_background(scene: dict, camera, dx, dy, dz, height: int, width: int):
  """Depth [H, W] (camera z; inf for sky) and labels of the ground, walls and skyline."""
  ox, oy, oz = camera_origin(camera).astype(np.float32)
  with np.errstate(divide='ignore', invalid='ignore'):
    depth = np.broadcast_to(np.where(dy > 0, -oy / dy, np.inf), (height, width)).astype(np.float32)
    labels = np.where(np.isfinite(depth), GROUND, SKY).astype(np.int16)
    road = scene['road']
    for label, wall_x, facade in ((WALL_LEFT, road['wall_left'], scene['facades'][0]),
                                  (WALL_RIGHT, road['wall_right'], scene['facades'][1])):
      t = (np.float32(wall_x) - ox) / dx                                # [1, W]
      z = oz + t * dz
      seg = np.clip(np.searchsorted(facade['edges'], z, 'right') - 1, 0, len(facade['heights']) - 1)
      inside = (z >= facade['edges'][0]) & (z < facade['edges'][-1])
      top = np.where(inside, facade['heights'][seg], 0)
      y = oy + t * dy                                                   # [H, W]
      hit = (t > 0) & (y < 0) & (-y < top) & (t < depth)
      depth = np.where(hit, t, depth)
      labels[hit] = label
    t = (np.float32(FAR_DISTANCE) - oz) / dz
    x = ox + t * dx
    skyline = scene['skyline']
    seg = np.clip(np.searchsorted(skyline['edges'], x, 'right') - 1, 0, len(skyline['heights']) - 1)
    y = oy + t * dy
    hit = (t > 0) & (y < 0) & (-y < skyline['heights'][seg]) & (t < depth)
  depth = np.where(hit, t, depth).astype(np.float32)
  labels[hit] = FAR
  return depth, labels


def _cast_objects(scene: dict, camera, time: float, dx, dy, dz, depth, labels):
  """Z-buffers every object box into depth/labels (in place); returns part [H, W] and face
  [H, W] (normal axis * 2 + (sign > 0)) buffers."""
  height, width = depth.shape
  f, cx, cy = intrinsics(height, width)
  origin = camera_origin(camera)
  part_buf = np.zeros((height, width), np.int8)
  face_buf = np.zeros((height, width), np.int8)
  for k, obj in enumerate(scene['objects']):
    rot = rotation(obj['heading'])
    o = (origin - _object_centre(obj, time)) @ rot                    # ray origin, local frame
    c, s = math.cos(obj['heading']), math.sin(obj['heading'])
    for p, part in enumerate(obj['parts']):
      lo, hi = part['lo'], part['hi']
      corners = np.array([(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                          for z in (lo[2], hi[2])])
      cam = to_camera(camera, corners @ rot.T + _object_centre(obj, time))
      if cam[:, 2].min() <= 0.05:
        x0, y0, x1, y1 = 0, 0, width, height
      else:
        u, v = f * cam[:, 0] / cam[:, 2] + cx, f * cam[:, 1] / cam[:, 2] + cy
        x0, x1 = max(int(math.floor(u.min())), 0), min(int(math.ceil(u.max())) + 1, width)
        y0, y1 = max(int(math.floor(v.min())), 0), min(int(math.ceil(v.max())) + 1, height)
        if x0 >= x1 or y0 >= y1:
          continue
      rdx, rdz = dx[:, x0:x1], dz[:, x0:x1]
      local_dir = (c * rdx - s * rdz, dy[y0:y1], s * rdx + c * rdz)  # [1, w], [h, 1], [1, w]
      axis_near, axis_far = [], []                                   # slab test per axis
      with np.errstate(divide='ignore', invalid='ignore'):
        for a in range(3):
          t1 = np.float32(lo[a] - o[a]) / local_dir[a]
          t2 = np.float32(hi[a] - o[a]) / local_dir[a]
          axis_near.append(np.minimum(t1, t2))
          axis_far.append(np.maximum(t1, t2))
      near = np.maximum(np.maximum(axis_near[0], axis_near[1]), axis_near[2])   # [h, w]
      far = np.minimum(np.minimum(axis_far[0], axis_far[1]), axis_far[2])
      window = depth[y0:y1, x0:x1]
      hit = (near <= far) & (near > 1e-3) & (near < window)
      if not hit.any():
        continue
      axis = np.where(axis_near[1] >= np.maximum(axis_near[0], axis_near[2]), 1,
                      np.where(axis_near[0] >= axis_near[2], 0, 2))
      component = np.where(axis == 0, local_dir[0], np.where(axis == 1, local_dir[1], local_dir[2]))
      face = (axis * 2 + (component < 0)).astype(np.int8)             # the normal opposes the ray
      window[hit] = near[hit]
      labels[y0:y1, x0:x1][hit] = OBJECT_BASE + k
      part_buf[y0:y1, x0:x1][hit] = p
      face_buf[y0:y1, x0:x1][hit] = face[hit]
  return part_buf, face_buf


def _shade(scene: dict, camera, time: float, dx, dy, dz, depth, labels, part_buf, face_buf):
  """RGB float [H, W, 3] of a cast view."""
  height, width = depth.shape
  f = np.float32(FOCAL * width)
  origin = camera_origin(camera, np.float32)
  rgb = np.zeros((height * width, 3), np.float32)
  sun = scene['sun']
  flat = labels.reshape(-1)
  order = np.argsort(flat, kind='stable')                             # pixels grouped by label
  found, starts = np.unique(flat[order], return_index=True)
  for label, pixels in zip(found, np.split(order, starts[1:])):
    ys, xs = np.divmod(pixels, width)
    rx, ry, rz = dx[0, xs], dy[ys, 0], dz[0, xs]
    norm = np.sqrt(rx * rx + ry * ry + rz * rz)
    t = depth.reshape(-1)[pixels]
    if label == SKY:
      rgb[pixels] = _sky_colour(scene, rx, ry, rz)
      continue
    px, py, pz = origin[0] + t * rx, origin[1] + t * ry, origin[2] + t * rz
    spread = t * norm / f                                              # m per px across the ray
    if label == GROUND:
      cos = np.maximum(ry / norm, 0.02)
      colour = _ground_colour(scene, px, pz, spread, spread / cos) * _diffuse(sun, 0, -1, 0)
    elif label in (WALL_LEFT, WALL_RIGHT):
      side = int(label == WALL_RIGHT)
      cos = np.maximum(np.abs(rx) / norm, 0.02)
      colour = _facade_colour(scene, side, pz, -py, spread / cos, spread)
      colour = colour * _diffuse(sun, 1.0 - 2 * side, 0, 0)
    elif label == FAR:
      colour = _skyline_colour(scene, px, -py) * _diffuse(sun, 0, 0, -1)
    else:
      obj = scene['objects'][label - OBJECT_BASE]
      rot = rotation(obj['heading']).astype(np.float32)
      world = np.stack([px, py, pz], 1)
      local = (world - _object_centre(obj, time).astype(np.float32)) @ rot
      face = face_buf[ys, xs]
      axis, sign = face // 2, np.where(face % 2 == 1, np.float32(1), np.float32(-1))
      normal = np.zeros((len(ys), 3), np.float32)
      normal[np.arange(len(ys)), axis] = sign
      normal = normal @ rot.T
      facing = np.abs(rx * normal[:, 0] + ry * normal[:, 1] + rz * normal[:, 2]) / norm
      cos = np.maximum(facing, 0.2)
      colour = _object_colour(scene, obj, local, part_buf[ys, xs], axis, sign, spread / cos)
      colour = colour * _diffuse(sun, normal[:, 0], normal[:, 1], normal[:, 2])[:, None]
    rgb[pixels] = colour
  return rgb.reshape(height, width, 3) * np.float32(scene['exposure'])


def _cast(scene: dict, camera, time: float, height: int, width: int):
  """One view: image uint8 [H, W, 3], depth, labels, surface ids (label and object part) and
  the ray directions."""
  dx, dy, dz = _rays(camera, height, width)
  depth, labels = _cast_background(scene, camera, dx, dy, dz, height, width)
  part_buf, face_buf = _cast_objects(scene, camera, time, dx, dy, dz, depth, labels)
  rgb = _shade(scene, camera, time, dx, dy, dz, depth, labels, part_buf, face_buf)
  image = (np.clip(rgb, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
  surface = labels.astype(np.int32) * 8 + part_buf
  return image, depth, labels, surface, (dx, dy, dz)


def render(scene: dict, height: int, width: int) -> dict:
  """Renders a scene: `image` (frame t) and `pair` (frame t-1) uint8 [H, W, 3]; exact `flow` and
  the `static_flow` the pixels would have if nothing moved but the camera, float32 [H, W, 2];
  `labels` int16 [H, W] (SKY, GROUND, WALL_LEFT, WALL_RIGHT, FAR, OBJECT_BASE + k) and camera
  `depth` [H, W] of frame t (inf for sky); `valid` [H, W]: the pixel is seen in the pair (its
  target lies inside the image on the same surface (object part), not occluded)."""
  image, depth, labels, surface, (dx, dy, dz) = _cast(scene, scene['camera'], 0.0, height, width)
  pair, depth_prev, _, surface_prev, _ = _cast(scene, scene['camera_prev'], -1.0, height, width)
  f, cx, cy = intrinsics(height, width)
  finite = np.isfinite(depth)
  t = np.where(finite, depth, 0.0)
  origin = camera_origin(scene['camera'], np.float32)
  # World points of frame t (ray directions for the sky: points at infinity).
  points = np.stack(np.broadcast_arrays(np.where(finite, origin[0] + t * dx, dx),
                                        np.where(finite, origin[1] + t * dy, dy),
                                        np.where(finite, origin[2] + t * dz, dz)), -1)
  velocity = np.zeros((OBJECT_BASE + len(scene['objects']), 3), np.float32)
  for k, obj in enumerate(scene['objects']):
    velocity[OBJECT_BASE + k] = (obj['velocity'][0], 0.0, obj['velocity'][1])
  prev_origin = camera_origin(scene['camera_prev'], np.float32)
  rot_prev = rotation(scene['camera_prev'][2]).astype(np.float32)
  xs = np.arange(width, dtype=np.float32)[None]
  ys = np.arange(height, dtype=np.float32)[:, None]

  def project(p):
    q = (p - finite[..., None] * prev_origin) @ rot_prev               # [H, W, 3] in camera t-1
    z = np.maximum(q[..., 2], 1e-6)
    return np.stack([f * q[..., 0] / z + cx - xs, f * q[..., 1] / z + cy - ys], -1), q[..., 2]

  flow, z_prev = project(points - velocity[labels])
  static_flow, _ = project(points)
  tx, ty = xs + flow[..., 0], ys + flow[..., 1]
  inside = (tx >= 0) & (tx <= width - 1) & (ty >= 0) & (ty <= height - 1) & (z_prev > 0.05)
  x0 = np.clip(np.floor(tx), 0, width - 1).astype(np.int64)
  y0 = np.clip(np.floor(ty), 0, height - 1).astype(np.int64)
  x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
  corners = [(y0, x0), (y0, x1), (y1, x0), (y1, x1)]
  same = np.logical_and.reduce([surface_prev[j, i] == surface for j, i in corners])
  near = np.stack([depth_prev[j, i] for j, i in corners])
  tolerance = 0.02 * z_prev + 0.02
  with np.errstate(invalid='ignore'):
    seen = (near.min(0) - tolerance <= z_prev) & (z_prev <= near.max(0) + tolerance)
  valid = inside & same & (seen | ~finite)
  return {'image': image, 'pair': pair, 'flow': flow.astype(np.float32),
          'static_flow': static_flow.astype(np.float32), 'labels': labels, 'depth': depth,
          'valid': valid}


def annotations(scene: dict, labels: np.ndarray) -> list[dict]:
  """COCO annotations (without ids) of the objects with at least MIN_AREA visible pixels."""
  out = []
  for k, obj in enumerate(scene['objects']):
    mask = labels == OBJECT_BASE + k
    area = int(mask.sum())
    if area < MIN_AREA:
      continue
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    out.append({'category_id': CATEGORIES.index(obj['category']) + 1,
                'bbox': [int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1),
                         int(rows[-1] - rows[0] + 1)],
                'area': area, 'iscrowd': 0, 'segmentation': fmt.mask_to_rle(mask),
                'moving': int(obj['moving']), 'object_index': k})
  return out


def make_frame(seed: int, split: str, index: int, height: int, width: int,
               negative_fraction: float = 0.2,
               min_separation: float = MIN_SEPARATION) -> tuple[dict, dict, list[dict]]:
  """(scene, render(...), annotations) of frame `index` of `split`, from its own RNG stream.

  A positive frame whose movers all end up hidden (or under MIN_AREA) is drawn again, up to
  _MAX_ATTEMPTS scenes; the last one is kept whatever it holds.
  """
  if split not in SPLITS:
    raise ValueError(f'synthetic data: split must be one of {SPLITS}, got {split!r}')
  rng = np.random.default_rng([seed, SPLITS.index(split), index])
  negative = is_negative(index, negative_fraction)
  for _ in range(_MAX_ATTEMPTS):
    scene = sample_scene(rng, negative, negative_fraction, min_separation)
    views = render(scene, height, width)
    anns = annotations(scene, views['labels'])
    if negative or any(a['moving'] for a in anns):
      break
  return scene, views, anns


# ----------------------------------------------------------------------------- writing a root


def _frame_task(task: tuple) -> tuple:
  """Renders and writes one frame (worker side); returns (split, index, image entry, anns)."""
  root, split, index, seed, height, width, negative_fraction, min_separation = task
  _, views, anns = make_frame(seed, split, index, height, width, negative_fraction, min_separation)
  sequence = f'{split}_{index:06d}'
  image = {'id': index + 1, 'file_name': f'{sequence}/000001.png',
           'pair_file_name': f'{sequence}/000000.png', 'flow_file_name': f'{sequence}/000001.flo',
           'width': width, 'height': height, 'sequence': sequence, 'frame_index': 1}
  fmt.write_image(os.path.join(root, fmt.IMAGE_DIR, image['file_name']), views['image'])
  fmt.write_image(os.path.join(root, fmt.PAIR_DIR, image['pair_file_name']), views['pair'])
  flow_io.write_flow(os.path.join(root, fmt.FLOW_DIR, image['flow_file_name']), views['flow'])
  for ann in anns:
    del ann['object_index']
  return split, index, image, anns


def _arguments(num_train, num_val, height, width, seed, negative_fraction, min_separation) -> dict:
  for name, value, low in (('num_train', num_train, 0), ('num_val', num_val, 0),
                           ('height', height, 16), ('width', width, 16), ('seed', seed, 0)):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
      raise ValueError(f'synthetic data: {name} must be an integer >= {low}, got {value!r}')
  if num_train + num_val == 0:
    raise ValueError('synthetic data: num_train + num_val must be positive')
  if not 0.0 <= float(negative_fraction) <= 1.0:
    raise ValueError(f'synthetic data: negative_fraction must be in [0, 1], '
                     f'got {negative_fraction}')
  if not float(min_separation) > 0.0:
    raise ValueError(f'synthetic data: min_separation must be > 0, got {min_separation}')
  return {'num_train': int(num_train), 'num_val': int(num_val), 'height': int(height),
          'width': int(width), 'seed': int(seed), 'negative_fraction': float(negative_fraction),
          'min_separation': float(min_separation)}


def _counts(images: list[dict], anns: list[dict]) -> dict:
  classes = {name: {'static': 0, 'moving': 0} for name in CATEGORIES}
  for ann in anns:
    classes[CATEGORIES[ann['category_id'] - 1]]['moving' if ann['moving'] else 'static'] += 1
  with_moving = {ann['image_id'] for ann in anns if ann['moving']}
  return {'frames': len(images), 'annotations': len(anns),
          'moving': sum(c['moving'] for c in classes.values()),
          'negative_frames': len(images) - len(with_moving), 'classes': classes}


def _check_replaceable(root: pathlib.Path) -> None:
  if root.exists() and not (root / 'synthetic.json').is_file() and any(root.iterdir()):
    raise FileExistsError(f'{root}: exists and is not a synthetic root (no synthetic.json); '
                          'refusing to replace it')


def _default_workers() -> int:
  return max(1, min(2, os.cpu_count() or 1))


def generate(root, num_train: int, num_val: int, height: int, width: int, seed: int,
             negative_fraction: float = 0.2, workers: int | None = None,
             progress: bool = True, min_separation: float = MIN_SEPARATION) -> dict:
  """Writes a canonical synthetic root (replacing an older synthetic root there) and returns its
  summary: `arguments`, per-split `splits` counts, `seconds`, `frames_per_second`.

  Frames are rendered into a temporary folder beside `root` that is renamed into place at the end,
  so an interrupted run never leaves a half-written root. With `workers` > 1 frames render in
  spawned processes (safe beside JAX's threads), so a calling script needs the usual
  `if __name__ == '__main__':` guard.
  """
  args = _arguments(num_train, num_val, height, width, seed, negative_fraction, min_separation)
  workers = _default_workers() if workers is None else int(workers)
  if workers < 1:
    raise ValueError(f'synthetic data: workers must be >= 1, got {workers}')
  root = pathlib.Path(root)
  _check_replaceable(root)
  root.parent.mkdir(parents=True, exist_ok=True)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix=f'.{root.name}.tmp-', dir=root.parent))
  start = time.perf_counter()
  try:
    sizes = {'train': args['num_train'], 'val': args['num_val']}
    tasks = [(str(tmp), split, i, args['seed'], args['height'], args['width'],
              args['negative_fraction'], args['min_separation'])
             for split in SPLITS for i in range(sizes[split])]
    results = {split: [] for split in SPLITS}
    bar = tqdm.tqdm(total=len(tasks), desc='synthetic frames', unit='frame', disable=not progress)
    if workers == 1:
      for task in tasks:
        split, _, image, anns = _frame_task(task)
        results[split].append((image, anns))
        bar.update()
    else:
      with multiprocessing.get_context('spawn').Pool(workers) as pool:
        for split, _, image, anns in pool.imap(_frame_task, tasks, chunksize=4):
          results[split].append((image, anns))
          bar.update()
    bar.close()
    categories = [{'id': i + 1, 'name': name} for i, name in enumerate(CATEGORIES)]
    splits = {}
    for split, frames in results.items():
      images, anns = [], []
      for image, frame_anns in frames:
        images.append(image)
        for ann in frame_anns:
          anns.append({'id': len(anns) + 1, 'image_id': image['id'], **ann})
      fmt.write_split(tmp, split, images, anns, categories)
      splits[split] = _counts(images, anns)
    info = {'version': VERSION, 'arguments': args, 'splits': splits}
    fmt.write_bytes(tmp / 'synthetic.json', json.dumps(info, indent=1, sort_keys=True).encode())
    if root.exists():
      old = pathlib.Path(tempfile.mkdtemp(prefix=f'.{root.name}.old-', dir=root.parent))
      os.replace(root, old / 'root')
      os.replace(tmp, root)
      shutil.rmtree(old)
    else:
      os.replace(tmp, root)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  seconds = time.perf_counter() - start
  return {'root': str(root), **info, 'generated': True, 'seconds': seconds,
          'frames_per_second': len(tasks) / seconds}


def ensure_synthetic(root, num_train: int, num_val: int, height: int, width: int, seed: int,
                     negative_fraction: float = 0.2, workers: int | None = None,
                     progress: bool = True, min_separation: float = MIN_SEPARATION) -> dict:
  """Generates the root unless `root/synthetic.json` records these arguments and this VERSION;
  returns the summary (`generated` False when the root was already there)."""
  args = _arguments(num_train, num_val, height, width, seed, negative_fraction, min_separation)
  try:
    info = json.loads(pathlib.Path(root, 'synthetic.json').read_text())
  except (OSError, ValueError):
    info = None
  if (isinstance(info, dict) and info.get('version') == VERSION and info.get('arguments') == args
      and all(os.path.isfile(fmt.split_path(root, s)) for s in ('train', 'val'))):
    return {'root': str(root), **info, 'generated': False}
  return generate(root, **args, workers=workers, progress=progress)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog='python -m imseg_jax.data.synthetic',
                                   description='Generate the synthetic road-scene data set.')
  parser.add_argument('--out', required=True, help='root to write (replaced if synthetic)')
  parser.add_argument('--num-train', type=int, default=1000)
  parser.add_argument('--num-val', type=int, default=200)
  parser.add_argument('--height', type=int, default=256)
  parser.add_argument('--width', type=int, default=256)
  parser.add_argument('--seed', type=int, default=0)
  parser.add_argument('--negative-fraction', type=float, default=0.2,
                      help='share of frames with static objects only')
  parser.add_argument('--min-separation', type=float, default=MIN_SEPARATION,
                      help='px (at 256 px width) by which a mover\'s flow must differ from the '
                      'static flow at its ground point')
  parser.add_argument('--workers', type=int, default=_default_workers())
  parser.add_argument('--no-progress', action='store_true')
  a = parser.parse_args(argv)
  try:
    summary = generate(a.out, a.num_train, a.num_val, a.height, a.width, a.seed,
                       a.negative_fraction, a.workers, progress=not a.no_progress,
                       min_separation=a.min_separation)
  except (ValueError, FileExistsError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  for split, s in summary['splits'].items():
    print(f'{split}: {s["frames"]} frames, {s["annotations"]} objects ({s["moving"]} moving), '
          f'{s["negative_frames"]} negative frames')
  print(f'wrote {summary["root"]} in {summary["seconds"]:.1f} s '
        f'({summary["frames_per_second"]:.1f} frames/s with {a.workers} workers)')
  return 0


if __name__ == '__main__':
  sys.exit(main())
