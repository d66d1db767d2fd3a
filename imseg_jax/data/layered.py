"""The layered scene family: a second synthetic data set, held out from training, drawn by its own
2-D renderer, to tell whether a model trained on the road scenes learned motion or their renderer.

  python -m imseg_jax.data.layered --out ROOT [--num-train 0] [--num-val 200] [--height 128]
      [--width 160] [--seed 0] [--negative-fraction 0.2] [--min-separation 3]
      [--flow exact|dis-medium|...] [--workers 2]

A frame is a stack of layers. The bottom layer is a textured plane (value noise, stripes and soft
blobs in saturated colours: none of the road scenes' asphalt, facades or sky) seen under planar
ego-motion: a random homography (translation, small rotation, zoom, slight perspective; no motion
in `STILL_FRACTION` of the frames) maps each pixel of the annotated frame to its place in the pair.
On it, far to near, lie sprites: flat 2-D silhouettes built from rounded boxes, ellipses, rings and
convex polygons, with class-typical aspect and size from a distance (side or rear views of car,
van, truck, pedestrian, cyclist, and `animal`, a class the road scenes never show, category id 6).
A static sprite moves with the plane (the same homography); a moving one gets its own translation
and scale change first, and is kept only if its flow differs from the plane's by at least
`min_separation` px (at a `REFERENCE_WIDTH` wide image) on every one of its pixels, the road
scenes' rule. The flow is exact: each pixel's visible layer carried into the pair. The share of
negative frames (static objects only; `is_negative`'s schedule) and each class's moving share
(`PAPER_COUNTS`, KITTI InstanceMotSeg's) follow the road scenes; these rules are all the family
takes from them, and it draws, shades and moves nothing with their code.

The root is in the canonical format (docs/datasets.md), laid out as the road scenes' roots are:
`images/<seq>/000001.png` (frame t), `pairs/<seq>/000000.png` (its pair), `flow/<seq>/000001.flo`
(exact, or with `flow` a method of `flow_lib.FLOW_METHODS` the flow it estimates on the rendered
pair: `synthetic.stored_flow`) and `layered.json` with the arguments and the per-class counts. The
same arguments give byte-identical files whatever the worker count. The categories are the five
classes then `animal`: a 5-class model's semantic head has no label for it (an ignore region when
training), while for the motion head it is an object like any other (docs/heldout.md).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np
import tqdm

from imseg_jax import errors
from imseg_jax.config import CATEGORIES
from imseg_jax.config import is_int
from imseg_jax.data import files
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as fmt
from imseg_jax.data.synthetic import (FLOWS, PAPER_COUNTS, REFERENCE_WIDTH, is_negative,
                                      object_annotations, root_arguments, split_counts,
                                      stored_flow)

VERSION = 1                    # bump whenever the output changes
SPLITS = ('train', 'val')
UNSEEN = 'animal'
LAYERED_CATEGORIES = tuple(CATEGORIES) + (UNSEEN,)   # category ids 1..6
# The embedded default trains on road scenes with movers separated by 3 px (presets.py); the
# held-out check uses the same rule (tests/test_layered.py checks they agree).
MIN_SEPARATION = 3.0           # px at REFERENCE_WIDTH
MAX_FLOW = 40.0                # px at REFERENCE_WIDTH: a faster-looking mover is redrawn
STILL_FRACTION = 0.15          # frames without ego-motion
OBJECTS_PER_FRAME = (2, 7)     # 2 + Binomial(5, 0.5) sprites drawn per frame
CLASS_SHARE = {'car': 0.26, 'van': 0.14, 'truck': 0.12, 'pedestrian': 0.18, 'cyclist': 0.14,
               UNSEEN: 0.16}   # of the drawn sprites: every class often enough to score
MOVING_SHARE = {**{c: m / (s + m) for c, (s, m) in PAPER_COUNTS.items()}, UNSEEN: 0.5}
_MAX_ATTEMPTS = 8              # scenes drawn for a positive frame before it gives up a mover
_PLACEMENTS = 30               # placements (then motions) tried per sprite
_FOCAL = 0.9                   # focal length in widths: h m at d m are _FOCAL * width * h / d px
_DISTANCE = (4.0, 35.0)        # m: a sprite's distance, log-uniform (its size and depth order)
_MAX_WIDTH = 0.75              # of the image width: wider sprites (near trucks) are redrawn
_CAMERA_HEIGHT = 1.5           # m: a sprite's foot lies this far below the horizon, at distance

# Each class: (real height range in m, {view: aspect (width / height) range}).
_SIZES = {'car': ((1.4, 1.6), {'side': (2.4, 3.0), 'rear': (1.15, 1.35)}),
          'van': ((1.9, 2.3), {'side': (2.0, 2.4), 'rear': (0.9, 1.0)}),
          'truck': ((3.0, 3.8), {'side': (2.4, 3.4), 'rear': (0.75, 0.85)}),
          'pedestrian': ((1.55, 1.9), {'side': (0.32, 0.42), 'rear': (0.36, 0.46)}),
          'cyclist': ((1.6, 1.9), {'side': (0.95, 1.1), 'rear': (0.35, 0.45)}),
          UNSEEN: ((0.45, 0.8), {'side': (1.3, 1.7)})}


# ----------------------------------------------------------------------------- homographies


def apply_homography(matrix: np.ndarray, xy: np.ndarray) -> np.ndarray:
  """Points [..., 2] mapped by a 3x3 homography."""
  xy = np.asarray(xy, np.float64)
  p = xy @ matrix[:2, :2].T + matrix[:2, 2]
  w = xy @ matrix[2, :2] + matrix[2, 2]
  return p / w[..., None]


def _pixel_grid(height: int, width: int) -> np.ndarray:
  ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
  return np.stack([xs, ys], -1)


def plane_flow(scene: dict) -> np.ndarray:
  """The plane's flow [H, W, 2] (float64): where each frame-t pixel's plane point is in the pair.
  A static sprite has this flow too."""
  grid = _pixel_grid(scene['height'], scene['width'])
  return apply_homography(scene['ego'], grid) - grid


def _ego_motion(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
  """Frame t -> pair homography in pixels: translation, rotation, zoom and perspective about the
  image centre, sized relative to the width (identity for a frame without ego-motion)."""
  if rng.random() < STILL_FRACTION:
    return np.eye(3)
  zoom = 1.0 - rng.uniform(0.0, 0.07)                 # the pair (t-1) sees the plane smaller
  angle = math.radians(float(np.clip(rng.normal(0.0, 0.8), -2.5, 2.5)))
  tx, ty = rng.normal(0.0, 0.015), rng.normal(0.0, 0.008)
  px, py = rng.normal(0.0, 0.03, 2)
  unit = np.array([[zoom * math.cos(angle), -zoom * math.sin(angle), tx],
                   [zoom * math.sin(angle), zoom * math.cos(angle), ty], [px, py, 1.0]])
  to_unit = np.array([[1 / width, 0, -(width - 1) / 2 / width],
                      [0, 1 / width, -(height - 1) / 2 / width], [0, 0, 1.0]])
  return np.linalg.inv(to_unit) @ unit @ to_unit


# ----------------------------------------------------------------------------- the plane


def _value_noise(lattice: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
  """Smoothly interpolated values of a periodic lattice [n, n] at lattice coordinates (u, v)."""
  n = lattice.shape[0]
  u0, v0 = np.floor(u), np.floor(v)
  fu, fv = u - u0, v - v0
  fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
  i0, j0 = u0.astype(np.int64) % n, v0.astype(np.int64) % n
  i1, j1 = (i0 + 1) % n, (j0 + 1) % n
  top = lattice[j0, i0] * (1 - fu) + lattice[j0, i1] * fu
  bottom = lattice[j1, i0] * (1 - fu) + lattice[j1, i1] * fu
  return top * (1 - fv) + bottom * fv


def _colour(rng: np.random.Generator, saturation=(0.3, 1.0), value=(0.25, 0.95)) -> np.ndarray:
  """An RGB colour in [0, 1] from a random hue, saturation and value."""
  h, s, v = rng.random() * 6.0, rng.uniform(*saturation), rng.uniform(*value)
  k = (np.array([5.0, 3.0, 1.0]) + h) % 6.0
  return v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _sample_plane(rng: np.random.Generator, width: int) -> dict:
  """The plane's texture: two colours mixed by value noise, stripe gratings, soft blobs; lengths
  scale with the width so every resolution shows the same picture."""
  px = width / 160.0
  stripes = []
  for _ in range(int(rng.integers(0, 4))):
    angle = rng.uniform(0.0, math.pi)
    period = rng.uniform(10.0, 40.0) * px
    stripes.append({'k': np.array([math.cos(angle), math.sin(angle)]) / period,
                    'phase': rng.uniform(0.0, 1.0), 'gain': rng.uniform(1.0, 2.5),
                    'colour': _colour(rng), 'weight': rng.uniform(0.3, 0.8)})
  blobs = []
  for _ in range(int(rng.integers(0, 9))):
    blobs.append({'centre': rng.uniform(-0.2, 1.2, 2) * width,
                  'radius': rng.uniform(4.0, 30.0) * px, 'colour': _colour(rng)})
  return {'colours': (_colour(rng), _colour(rng)), 'cell': rng.uniform(5.0, 24.0) * px,
          'noise': rng.random((32, 32)), 'fine': rng.random((32, 32)),
          'stripes': stripes, 'blobs': blobs, 'edge': 1.5 * px}


def _plane_colour(plane: dict, xy: np.ndarray) -> np.ndarray:
  """RGB [..., 3] in [0, 1] of the plane at plane points xy [..., 2] (frame-t pixels)."""
  u, v = xy[..., 0] / plane['cell'], xy[..., 1] / plane['cell']
  mix = 0.7 * _value_noise(plane['noise'], u, v) + 0.3 * _value_noise(plane['fine'], 3 * u, 3 * v)
  a, b = plane['colours']
  rgb = a + mix[..., None] * (b - a)
  for s in plane['stripes']:
    wave = np.tanh(s['gain'] * np.sin(2 * math.pi * (xy @ s['k'] + s['phase'])))
    alpha = s['weight'] * (0.5 + 0.5 * wave)[..., None]
    rgb = rgb + alpha * (s['colour'] - rgb)
  for blob in plane['blobs']:
    distance = np.linalg.norm(xy - blob['centre'], axis=-1)
    alpha = 1.0 / (1.0 + np.exp((distance - blob['radius']) / (0.5 * plane['edge'])))
    rgb = rgb + alpha[..., None] * (blob['colour'] - rgb)
  return rgb


# ----------------------------------------------------------------------------- sprites


def _shape(category: str, view: str, aspect: float) -> list[tuple]:
  """The sprite's primitives in box coordinates (u right, v down, both 0..1; v = 1 the ground),
  painted in order: (kind, parameters, colour role). Kinds: 'box' (u0, v0, u1, v1, corner
  radius in v units), 'ellipse' (cu, cv, ru, rv), 'ring' (cu, cv, ru, rv, inner share) and
  'poly' (convex, corners in either order around it). Wheels and heads are circles on screen:
  their u radius is their v radius over the aspect."""
  r = lambda rv: rv / aspect
  if category == 'car' and view == 'side':
    return [('box', (0.0, 0.36, 1.0, 0.84, 0.12), 'body'),
            ('poly', ((0.2, 0.4), (0.86, 0.4), (0.72, 0.02), (0.33, 0.02)), 'body'),
            ('poly', ((0.27, 0.38), (0.8, 0.38), (0.69, 0.09), (0.36, 0.09)), 'glass'),
            ('ellipse', (0.21, 0.8, r(0.2), 0.2), 'dark'),
            ('ellipse', (0.79, 0.8, r(0.2), 0.2), 'dark')]
  if category == 'car':
    return [('box', (0.06, 0.78, 0.24, 1.0, 0.0), 'dark'), ('box', (0.76, 0.78, 0.94, 1.0, 0.0),
                                                            'dark'),
            ('box', (0.0, 0.32, 1.0, 0.86, 0.1), 'body'),
            ('poly', ((0.1, 0.34), (0.9, 0.34), (0.8, 0.0), (0.2, 0.0)), 'body'),
            ('poly', ((0.18, 0.3), (0.82, 0.3), (0.75, 0.06), (0.25, 0.06)), 'glass'),
            ('box', (0.04, 0.42, 0.17, 0.52, 0.0), 'lamp'),
            ('box', (0.83, 0.42, 0.96, 0.52, 0.0), 'lamp')]
  if category == 'van' and view == 'side':
    return [('box', (0.0, 0.04, 1.0, 0.86, 0.08), 'body'),
            ('box', (0.06, 0.12, 0.62, 0.42, 0.03), 'glass'),
            ('poly', ((0.7, 0.42), (0.95, 0.42), (0.86, 0.12), (0.7, 0.12)), 'glass'),
            ('ellipse', (0.2, 0.84, r(0.16), 0.16), 'dark'),
            ('ellipse', (0.8, 0.84, r(0.16), 0.16), 'dark')]
  if category == 'van':
    return [('box', (0.06, 0.84, 0.24, 1.0, 0.0), 'dark'), ('box', (0.76, 0.84, 0.94, 1.0, 0.0),
                                                            'dark'),
            ('box', (0.0, 0.0, 1.0, 0.9, 0.06), 'body'),
            ('box', (0.1, 0.08, 0.9, 0.38, 0.03), 'glass'),
            ('box', (0.04, 0.5, 0.16, 0.6, 0.0), 'lamp'), ('box', (0.84, 0.5, 0.96, 0.6, 0.0),
                                                           'lamp')]
  if category == 'truck' and view == 'side':
    return [('box', (0.0, 0.0, 0.76, 0.84, 0.02), 'cargo'),
            ('box', (0.78, 0.22, 1.0, 0.86, 0.06), 'body'),
            ('box', (0.84, 0.28, 0.97, 0.5, 0.02), 'glass'),
            ('ellipse', (0.12, 0.88, r(0.12), 0.12), 'dark'),
            ('ellipse', (0.3, 0.88, r(0.12), 0.12), 'dark'),
            ('ellipse', (0.88, 0.88, r(0.12), 0.12), 'dark')]
  if category == 'truck':
    return [('box', (0.05, 0.86, 0.3, 1.0, 0.0), 'dark'), ('box', (0.7, 0.86, 0.95, 1.0, 0.0),
                                                           'dark'),
            ('box', (0.0, 0.0, 1.0, 0.88, 0.02), 'cargo'),
            ('box', (0.46, 0.05, 0.54, 0.84, 0.0), 'dark'),
            ('box', (0.03, 0.8, 0.15, 0.86, 0.0), 'lamp'), ('box', (0.85, 0.8, 0.97, 0.86, 0.0),
                                                            'lamp')]
  if category == 'pedestrian':
    if view == 'side':
      legs = [('poly', ((0.3, 1.0), (0.48, 1.0), (0.58, 0.52), (0.4, 0.52)), 'bottom'),
              ('poly', ((0.56, 1.0), (0.74, 1.0), (0.6, 0.52), (0.42, 0.52)), 'bottom')]
    else:
      legs = [('box', (0.22, 0.52, 0.48, 1.0, 0.02), 'bottom'),
              ('box', (0.52, 0.52, 0.78, 1.0, 0.02), 'bottom')]
    return legs + [('box', (0.14, 0.15, 0.86, 0.56, 0.06), 'top'),
                   ('ellipse', (0.5, 0.08, r(0.075), 0.075), 'skin')]
  if category == 'cyclist' and view == 'side':
    return [('ring', (0.24, 0.79, r(0.21), 0.21, 0.75), 'dark'),
            ('ring', (0.76, 0.79, r(0.21), 0.21, 0.75), 'dark'),
            ('poly', ((0.24, 0.8), (0.3, 0.8), (0.52, 0.48), (0.45, 0.45)), 'frame'),
            ('poly', ((0.45, 0.52), (0.78, 0.82), (0.8, 0.76), (0.52, 0.45)), 'frame'),
            ('poly', ((0.42, 0.5), (0.54, 0.5), (0.6, 0.12), (0.48, 0.12)), 'top'),
            ('poly', ((0.44, 0.48), (0.56, 0.74), (0.62, 0.7), (0.54, 0.44)), 'bottom'),
            ('ellipse', (0.57, 0.07, r(0.07), 0.07), 'skin')]
  if category == 'cyclist':
    return [('box', (0.42, 0.62, 0.58, 1.0, 0.02), 'dark'),
            ('box', (0.28, 0.5, 0.72, 0.76, 0.02), 'bottom'),
            ('box', (0.12, 0.16, 0.88, 0.56, 0.05), 'top'),
            ('ellipse', (0.5, 0.08, r(0.075), 0.075), 'skin')]
  if category == UNSEEN:
    return [('box', (0.14, 0.48, 0.24, 1.0, 0.03), 'dark'),
            ('box', (0.62, 0.48, 0.72, 1.0, 0.03), 'dark'),
            ('poly', ((0.0, 0.3), (0.1, 0.38), (0.16, 0.3), (0.06, 0.2)), 'fur'),
            ('ellipse', (0.42, 0.44, 0.33, 0.2), 'fur'),
            ('box', (0.24, 0.5, 0.34, 1.0, 0.03), 'fur'),
            ('box', (0.54, 0.5, 0.64, 1.0, 0.03), 'fur'),
            ('ellipse', (0.8, 0.26, r(0.17), 0.17), 'fur'),
            ('ellipse', (0.92, 0.32, r(0.08), 0.06), 'dark'),
            ('poly', ((0.72, 0.12), (0.78, 0.16), (0.76, 0.0)), 'dark')]
  raise ValueError(f'layered data: unknown category {category!r} or view {view!r}; expected one '
                   f'of {LAYERED_CATEGORIES}')


def _inside(kind: str, p: tuple, u: np.ndarray, v: np.ndarray, aspect: float) -> np.ndarray:
  """Whether box points (u, v) lie in one primitive."""
  if kind == 'box':
    u0, v0, u1, v1, radius = p
    du = np.maximum(np.abs(u - (u0 + u1) / 2) - ((u1 - u0) / 2 - radius / aspect), 0.0) * aspect
    dv = np.maximum(np.abs(v - (v0 + v1) / 2) - ((v1 - v0) / 2 - radius), 0.0)
    return (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1) & (du * du + dv * dv <= radius * radius)
  if kind in ('ellipse', 'ring'):
    d = ((u - p[0]) / p[2]) ** 2 + ((v - p[1]) / p[3]) ** 2
    return (d <= 1.0) & (d >= p[4] ** 2) if kind == 'ring' else d <= 1.0
  if kind == 'poly':
    corners = np.array(p)
    edges = list(zip(corners, np.roll(corners, -1, 0)))
    orientation = np.sign(sum(a * d - c * b for (a, b), (c, d) in edges))
    inside = np.ones(u.shape, bool)
    for (a, b), (c, d) in edges:                 # on the inner side of every edge
      inside &= orientation * ((c - a) * (v - b) - (d - b) * (u - a)) >= 0.0
    return inside
  raise ValueError(f'layered data: unknown primitive {kind!r}')


def _sprite_colours(rng: np.random.Generator, category: str) -> dict:
  """Colour of each role of a sprite: paint and cargo, glass, tyres, lamps, clothes, skin, fur."""
  grey = lambda lo, hi: np.full(3, rng.uniform(lo, hi))
  body = _colour(rng) if rng.random() < 0.6 else grey(0.1, 0.9)
  return {'body': body, 'cargo': _colour(rng, (0.0, 0.6), (0.5, 0.95)),
          'glass': np.array([0.15, 0.2, 0.28]) * rng.uniform(0.7, 1.3),
          'dark': grey(0.04, 0.16), 'lamp': np.array([0.85, 0.12, 0.08]),
          'frame': _colour(rng), 'top': _colour(rng), 'bottom': _colour(rng, (0.0, 0.7)),
          'skin': np.array([0.86, 0.68, 0.56]) * rng.uniform(0.45, 1.05),
          'fur': _colour(rng, (0.2, 0.7), (0.2, 0.8)) if category == UNSEEN else body}


def _sprite_colour(sprite: dict, role_index: np.ndarray, u: np.ndarray, v: np.ndarray):
  """RGB [N, 3] of sprite points: each role's colour, a vertical shading gradient and fine
  texture fixed to the sprite (so it moves, and scales, with it)."""
  rgb = sprite['palette'][role_index]
  width, height = sprite['size']
  texture = _value_noise(sprite['texture'], u * width / 3.0, v * height / 3.0)
  shade = (1.05 - 0.25 * v) * (0.88 + 0.24 * texture)
  return rgb * shade[:, None]


def _local_to_frame(sprite: dict) -> np.ndarray:
  """Box coordinates -> frame-t pixels (3x3); `_sprite_pixels` mirrors a sprite facing left."""
  x0, y0 = sprite['origin']
  w, h = sprite['size']
  return np.array([[w, 0.0, x0], [0.0, h, y0], [0.0, 0.0, 1.0]])


def _own_motion(sprite: dict) -> np.ndarray:
  """The sprite's own motion in frame-t pixels (3x3): scale about its foot point, then shift."""
  scale, (dx, dy) = sprite['scale'], sprite['shift']
  fx, fy = sprite['foot']
  return np.array([[scale, 0.0, fx - scale * fx + dx], [0.0, scale, fy - scale * fy + dy],
                   [0.0, 0.0, 1.0]])


def _sprite_pixels(sprite: dict, to_frame: np.ndarray, height: int, width: int):
  """(pixels [N, 2], role index [N], box coordinates [N, 2]) of the image pixels whose centres
  the sprite covers in a frame where box coordinates map to pixels by `to_frame`."""
  corners = apply_homography(to_frame, np.array([[0, 0], [1, 0], [0, 1], [1, 1]], np.float64))
  x0, y0 = np.maximum(np.floor(corners.min(0)), 0).astype(int)
  x1 = int(min(np.ceil(corners[:, 0].max()), width - 1))
  y1 = int(min(np.ceil(corners[:, 1].max()), height - 1))
  if x1 < x0 or y1 < y0:
    return np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 2))
  ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1].astype(np.float64)
  pixels = np.stack([xs.ravel(), ys.ravel()], -1)
  local = apply_homography(np.linalg.inv(to_frame), pixels)
  u, v = local[:, 0], local[:, 1]
  if sprite['mirror']:
    u = 1.0 - u
  role = np.full(len(pixels), -1, np.int64)
  for kind, params, name in sprite['primitives']:
    role[_inside(kind, params, u, v, sprite['aspect'])] = sprite['roles'].index(name)
  keep = role >= 0
  return pixels[keep], role[keep], np.stack([u[keep], v[keep]], -1)


def _draw_sprite(rng: np.random.Generator, category: str, distance: float, horizon: float,
                 height: int, width: int) -> dict:
  """Appearance and frame-t placement of one sprite (no motion yet)."""
  (lo, hi), views = _SIZES[category]
  view = str(rng.choice(sorted(views)))
  aspect = rng.uniform(*views[view])
  h = _FOCAL * width * rng.uniform(lo, hi) / distance
  w = aspect * h
  foot_y = horizon + _FOCAL * width * _CAMERA_HEIGHT / distance + rng.normal(0.0, 0.02 * height)
  foot_x = rng.uniform(0.05, 0.95) * width
  colours = _sprite_colours(rng, category)
  roles = sorted(colours)
  return {'category': category, 'view': view, 'aspect': aspect, 'size': (w, h),
          'origin': (foot_x - w / 2, foot_y - h), 'foot': (foot_x, foot_y),
          'mirror': bool(rng.random() < 0.5), 'distance': distance,
          'primitives': _shape(category, view, aspect), 'roles': roles,
          'palette': np.stack([colours[r] for r in roles]),
          'texture': rng.random((16, 16)), 'moving': False, 'scale': 1.0, 'shift': (0.0, 0.0)}


def _overlaps(a: dict, b: dict) -> bool:
  """Whether one frame-t rectangle covers more than half of the farther one."""
  (ax, ay), (aw, ah) = a['origin'], a['size']
  (bx, by), (bw, bh) = b['origin'], b['size']
  iw = min(ax + aw, bx + bw) - max(ax, bx)
  ih = min(ay + ah, by + bh) - max(ay, by)
  farther = a if a['distance'] > b['distance'] else b
  return max(iw, 0.0) * max(ih, 0.0) > 0.5 * farther['size'][0] * farther['size'][1]


def separation(scene: dict, sprite: dict) -> tuple[float, float]:
  """(smallest |sprite flow - plane flow|, largest |sprite flow|) in px over every frame-t pixel
  the sprite covers, hidden ones included: the visibly-moving rule of a mover."""
  pixels, _, _ = _sprite_pixels(sprite, _local_to_frame(sprite), scene['height'], scene['width'])
  if not len(pixels):
    return 0.0, 0.0
  still = apply_homography(scene['ego'], pixels)
  moved = apply_homography(scene['ego'] @ _own_motion(sprite), pixels)
  return (float(np.linalg.norm(moved - still, axis=1).min()),
          float(np.linalg.norm(moved - pixels, axis=1).max()))


def _give_motion(rng: np.random.Generator, scene: dict, sprite: dict, min_separation: float,
                 tries: int) -> bool:
  """Draws the mover's own shift (mostly sideways) and scale change until it is visibly moving
  and not too fast; False when no draw is."""
  px = scene['width'] / REFERENCE_WIDTH
  for _ in range(tries):
    speed = rng.uniform(min_separation + 0.5, 14.0) * px
    angle = rng.normal(0.0, math.radians(20.0)) + (math.pi if rng.random() < 0.5 else 0.0)
    sprite['shift'] = (speed * math.cos(angle), speed * math.sin(angle))
    sprite['scale'] = float(np.exp(np.clip(rng.normal(0.0, 0.04), -0.1, 0.1)))
    smallest, largest = separation(scene, sprite)
    if smallest >= min_separation * px and largest <= MAX_FLOW * px:
      return True
  return False


def sample_scene(rng: np.random.Generator, negative: bool, height: int, width: int,
                 min_separation: float = MIN_SEPARATION) -> dict:
  """A layered scene: plane texture, ego homography `ego` (frame t -> pair) and the sprites, far
  to near. Sprites are dicts: `category`, `view`, `moving`, `size` (w, h px), `origin` and `foot`
  (frame-t box corner and foot point), `distance` (m, their depth order), `scale` and `shift`
  (a mover's own motion; 1 and (0, 0) for a static sprite), primitives and colours."""
  scene = {'height': height, 'width': width, 'ego': _ego_motion(rng, height, width),
           'plane': _sample_plane(rng, width), 'horizon': rng.uniform(0.3, 0.5) * height,
           'sprites': []}
  names = list(CLASS_SHARE)
  share = np.array([CLASS_SHARE[c] for c in names])
  mover_share = share * np.array([MOVING_SHARE[c] for c in names])
  low, high = OBJECTS_PER_FRAME
  for i in range(low + int(rng.binomial(high - low, 0.5))):
    if negative:
      category, moving = names[rng.choice(len(names), p=share)], False
    elif i == 0:
      category, moving = names[rng.choice(len(names), p=mover_share / mover_share.sum())], True
    else:
      category = names[rng.choice(len(names), p=share)]
      moving = bool(rng.random() < MOVING_SHARE[category])
    for _ in range(_PLACEMENTS):
      near, far = _DISTANCE
      sprite = _draw_sprite(rng, category, near * (far / near) ** rng.random(), scene['horizon'],
                            height, width)
      if (sprite['size'][0] <= _MAX_WIDTH * width and
          not any(_overlaps(sprite, other) for other in scene['sprites'])):
        break
    else:
      continue
    if moving:
      sprite['moving'] = True
      if not _give_motion(rng, scene, sprite, min_separation, _PLACEMENTS):
        continue
    scene['sprites'].append(sprite)
  scene['sprites'].sort(key=lambda s: -s['distance'])
  return scene


# ----------------------------------------------------------------------------- rendering


def _paint(sprite: dict, to_frame: np.ndarray, rgb: np.ndarray, labels: np.ndarray,
           label: int) -> np.ndarray:
  """Paints the sprite over `rgb` and `labels` in place; returns the pixels [N, 2] (int) it
  covers."""
  height, width = labels.shape
  pixels, role, local = _sprite_pixels(sprite, to_frame, height, width)
  xs, ys = pixels[:, 0].astype(np.int64), pixels[:, 1].astype(np.int64)
  rgb[ys, xs] = _sprite_colour(sprite, role, local[:, 0], local[:, 1])
  labels[ys, xs] = label
  return np.stack([xs, ys], -1)


def render(scene: dict) -> dict:
  """Both frames of a scene and the exact flow: `image` and `pair` (uint8 RGB), `flow` (float32
  [H, W, 2], frame t -> pair), `labels` and `pair_labels` (int32: 0 the plane, k + 1 sprite k) and
  `valid` (bool: pixels whose layer is the one visible at their place in the pair)."""
  height, width, ego = scene['height'], scene['width'], scene['ego']
  grid = _pixel_grid(height, width)
  image = _plane_colour(scene['plane'], grid)
  pair = _plane_colour(scene['plane'], apply_homography(np.linalg.inv(ego), grid))
  flow = plane_flow(scene)
  labels = np.zeros((height, width), np.int32)
  pair_labels = np.zeros((height, width), np.int32)
  for k, sprite in enumerate(scene['sprites']):
    to_frame = _local_to_frame(sprite)
    motion = ego @ _own_motion(sprite)
    pixels = _paint(sprite, to_frame, image, labels, k + 1)
    flow[pixels[:, 1], pixels[:, 0]] = apply_homography(motion, pixels) - pixels
    _paint(sprite, motion @ to_frame, pair, pair_labels, k + 1)
  target = np.rint(grid + flow).astype(np.int64)
  inside = ((target >= 0) & (target < [width, height])).all(-1)
  tx, ty = np.clip(target[..., 0], 0, width - 1), np.clip(target[..., 1], 0, height - 1)
  valid = inside & (pair_labels[ty, tx] == labels)
  to_uint8 = lambda rgb: np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
  return {'image': to_uint8(image), 'pair': to_uint8(pair), 'flow': flow.astype(np.float32),
          'labels': labels, 'pair_labels': pair_labels, 'valid': valid}


def make_frame(seed: int, split: str, index: int, height: int, width: int,
               negative_fraction: float = 0.2,
               min_separation: float = MIN_SEPARATION) -> tuple[dict, dict, list[dict]]:
  """(scene, render(scene), annotations) of frame `index` of `split`, from its own RNG stream.
  A positive frame whose movers all end up hidden is drawn again, up to _MAX_ATTEMPTS scenes."""
  if split not in SPLITS:
    raise ValueError(f'layered data: split must be one of {SPLITS}, got {split!r}')
  rng = np.random.default_rng([seed, SPLITS.index(split), index, 0x1A7E])
  negative = is_negative(index, negative_fraction)
  for _ in range(_MAX_ATTEMPTS):
    scene = sample_scene(rng, negative, height, width, min_separation)
    views = render(scene)
    anns = object_annotations(scene['sprites'], views['labels'], 1, LAYERED_CATEGORIES)
    if negative or any(a['moving'] for a in anns):
      break
  return scene, views, anns


# ----------------------------------------------------------------------------- writing a root


def _frame_task(task: tuple) -> tuple:
  """Renders and writes one frame (worker side); returns (split, image entry, annotations)."""
  root, split, index, args = task
  _, views, anns = make_frame(args['seed'], split, index, args['height'], args['width'],
                              args['negative_fraction'], args['min_separation'])
  sequence = f'{split}_{index:06d}'
  image = {'id': index + 1, 'file_name': f'{sequence}/000001.png',
           'pair_file_name': f'{sequence}/000000.png', 'flow_file_name': f'{sequence}/000001.flo',
           'width': args['width'], 'height': args['height'], 'sequence': sequence,
           'frame_index': 1}
  files.write_image(os.path.join(root, fmt.IMAGE_DIR, image['file_name']), views['image'])
  files.write_image(os.path.join(root, fmt.PAIR_DIR, image['pair_file_name']), views['pair'])
  flow_lib.write_flow(os.path.join(root, fmt.FLOW_DIR, image['flow_file_name']),
                      stored_flow(views, args['flow']))
  for ann in anns:
    del ann['object_index']
  return split, image, anns


def generate(root, num_train: int = 0, num_val: int = 200, height: int = 128, width: int = 160,
             seed: int = 0, negative_fraction: float = 0.2,
             min_separation: float = MIN_SEPARATION, flow: str = 'exact', workers: int = 1,
             progress: bool = True) -> dict:
  """Writes a layered root (replacing an older layered root there; splits with frames only) and
  returns layered.json's content. Frames are written into a folder beside `root` renamed into
  place at the end; `workers` > 1 renders in spawned processes (callers need the
  `if __name__ == '__main__':` guard)."""
  args = root_arguments('layered', num_train, num_val, height, width, seed, negative_fraction,
                        min_separation, flow)           # the road scenes' checks and record
  if not is_int(workers) or workers < 1:
    raise ValueError(f'layered data: workers must be an integer >= 1, got {workers!r}')
  with fmt.new_root(root, 'layered.json') as tmp:
    sizes = {'train': args['num_train'], 'val': args['num_val']}
    tasks = [(str(tmp), split, i, args) for split in SPLITS for i in range(sizes[split])]
    results = {split: [] for split in SPLITS}
    with tqdm.tqdm(total=len(tasks), desc='layered frames', unit='frame',
                   disable=not progress) as bar:
      for split, image, anns in files.ordered_map(_frame_task, tasks, workers):
        results[split].append((image, anns))
        bar.update()
    categories = [{'id': i + 1, 'name': name} for i, name in enumerate(LAYERED_CATEGORIES)]
    written = fmt.write_frame_splits(tmp, {s: f for s, f in results.items() if f}, categories)
    splits = {split: split_counts(*w, LAYERED_CATEGORIES) for split, w in written.items()}
    info = {'version': VERSION, 'arguments': args, 'splits': splits}
    files.write_bytes(tmp / 'layered.json', json.dumps(info, indent=1, sort_keys=True).encode())
  return info


# ----------------------------------------------------------------------------- command line


@errors.command
def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog='python -m imseg_jax.data.layered',
                                   description='Generate the held-out layered scene family.')
  parser.add_argument('--out', required=True, help='root to write (replaced if layered)')
  parser.add_argument('--num-train', type=int, default=0)
  parser.add_argument('--num-val', type=int, default=200)
  parser.add_argument('--height', type=int, default=128)
  parser.add_argument('--width', type=int, default=160)
  parser.add_argument('--seed', type=int, default=0)
  parser.add_argument('--negative-fraction', type=float, default=0.2,
                      help='share of frames with static objects only')
  parser.add_argument('--min-separation', type=float, default=MIN_SEPARATION,
                      help=f'px (at {REFERENCE_WIDTH} px width) by which a mover\'s flow must '
                      'differ from the plane\'s on each of its pixels')
  parser.add_argument('--flow', default='exact', choices=FLOWS,
                      help='flow files: the exact flow, or the flow the method '
                      '(python -m imseg_jax.infer --flow) estimates on the rendered pair')
  parser.add_argument('--workers', type=int, default=max(1, min(2, os.cpu_count() or 1)))
  parser.add_argument('--no-progress', action='store_true')
  a = parser.parse_args(sys.argv[1:] if argv is None else argv)
  info = generate(a.out, a.num_train, a.num_val, a.height, a.width, a.seed, a.negative_fraction,
                  a.min_separation, a.flow, a.workers, progress=not a.no_progress)
  for split, s in info['splits'].items():
    movers = ', '.join(f'{name} {c["moving"]}/{c["static"] + c["moving"]}'
                       for name, c in s['classes'].items())
    print(f'{split}: {s["frames"]} frames, {s["annotations"]} objects ({s["moving"]} moving: '
          f'{movers}), {s["negative_frames"]} negative frames')
  print(f'wrote {a.out}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
