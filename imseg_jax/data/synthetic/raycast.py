"""Rendering a scene: per-pixel rays of the pinhole camera, the ground, walls and skyline cast
analytically, every object box z-buffered over them (slab test; an articulated part, such as a
walker's leg, is cast in its own frame at its pose of that time), the hits shaded, and `render`,
which casts both frames of a pair and derives the exact flow (each object part's own rigid motion
between its two poses), the static (camera-only) flow and the pixels visible in the pair from the
3D point of every pixel.
"""

from __future__ import annotations

import math

import numpy as np

from imseg_jax.data.synthetic.camera import (FOCAL, camera_origin, camera_rotation, intrinsics,
                                             pitch, rotation, to_camera)
from imseg_jax.data.synthetic.scene import FAR_DISTANCE, _object_centre, _part_pose
from imseg_jax.data.synthetic.shading import (_diffuse, _facade_colour, _ground_colour,
                                              _object_colour, _sky_colour, _skyline_colour)

SKY, GROUND, WALL_LEFT, WALL_RIGHT, FAR = 0, 1, 2, 3, 4
OBJECT_BASE = 8                # label of object k is OBJECT_BASE + k


def _rays(camera, height: int, width: int):
  """Per-pixel world ray directions (camera z = 1): separable dx [1, W], dy [H, 1], dz [1, W] for
  a level camera, [H, W] each for a pitched one."""
  f, cx, cy = intrinsics(height, width)
  a = (np.arange(width, dtype=np.float32) - np.float32(cx)) / np.float32(f)
  b = (np.arange(height, dtype=np.float32) - np.float32(cy)) / np.float32(f)
  if pitch(camera) == 0.0:
    c, s = np.float32(math.cos(camera[2])), np.float32(math.sin(camera[2]))
    return (c * a + s)[None], b[:, None], (c - s * a)[None]
  r = camera_rotation(camera).astype(np.float32)
  return tuple(r[i, 0] * a[None] + r[i, 1] * b[:, None] + r[i, 2] for i in range(3))


def _window(ray: np.ndarray, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
  """The rows y0:y1 and columns x0:x1 of a ray component, on the axes it has (not length 1)."""
  return ray[slice(y0, y1) if ray.shape[0] > 1 else slice(None),
             slice(x0, x1) if ray.shape[1] > 1 else slice(None)]


def _at(ray: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
  """A ray component at pixels (ys, xs), on the axes it has."""
  return ray[ys if ray.shape[0] > 1 else 0, xs if ray.shape[1] > 1 else 0]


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
      pose = _part_pose(obj, part, time)
      if pose is not None:
        corners = corners @ pose[0].T + pose[1]
      cam = to_camera(camera, corners @ rot.T + _object_centre(obj, time))
      if cam[:, 2].min() <= 0.05:
        x0, y0, x1, y1 = 0, 0, width, height
      else:
        u, v = f * cam[:, 0] / cam[:, 2] + cx, f * cam[:, 1] / cam[:, 2] + cy
        x0, x1 = max(int(math.floor(u.min())), 0), min(int(math.ceil(u.max())) + 1, width)
        y0, y1 = max(int(math.floor(v.min())), 0), min(int(math.ceil(v.max())) + 1, height)
        if x0 >= x1 or y0 >= y1:
          continue
      rdx, rdz = _window(dx, y0, y1, x0, x1), _window(dz, y0, y1, x0, x1)
      local_dir = (c * rdx - s * rdz, _window(dy, y0, y1, x0, x1), s * rdx + c * rdz)
      part_o = o
      if pose is not None:                                           # into the part's rest frame
        r = pose[0].astype(np.float32)
        part_o = (o - pose[1]) @ pose[0]
        local_dir = tuple(r[0, i] * local_dir[0] + r[1, i] * local_dir[1] + r[2, i] * local_dir[2]
                          for i in range(3))
      axis_near, axis_far = [], []                                   # slab test per axis
      with np.errstate(divide='ignore', invalid='ignore'):
        for a in range(3):
          t1 = np.float32(lo[a] - part_o[a]) / local_dir[a]
          t2 = np.float32(hi[a] - part_o[a]) / local_dir[a]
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
    rx, ry, rz = _at(dx, ys, xs), _at(dy, ys, xs), _at(dz, ys, xs)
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
      face, part = face_buf[ys, xs], part_buf[ys, xs]
      axis, sign = face // 2, np.where(face % 2 == 1, np.float32(1), np.float32(-1))
      normal = np.zeros((len(ys), 3), np.float32)
      normal[np.arange(len(ys)), axis] = sign
      for p, part_box in enumerate(obj['parts']):                    # articulated parts: rest frame
        pose = _part_pose(obj, part_box, time)
        if pose is not None:
          r, b = pose[0].astype(np.float32), pose[1].astype(np.float32)
          on = part == p
          local[on] = (local[on] - b) @ r
          normal[on] = normal[on] @ r.T
      normal = normal @ rot.T
      facing = np.abs(rx * normal[:, 0] + ry * normal[:, 1] + rz * normal[:, 2]) / norm
      cos = np.maximum(facing, 0.2)
      colour = _object_colour(scene, obj, local, part, axis, sign, spread / cos)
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
  moved = points - velocity[labels]                                  # the points at t-1
  part_ids = surface % 8
  for k, obj in enumerate(scene['objects']):
    for p, part in enumerate(obj['parts']):                          # articulated parts
      now, before = _part_pose(obj, part, 0.0), _part_pose(obj, part, -1.0)
      if now is None:
        continue
      on = (labels == OBJECT_BASE + k) & (part_ids == p)
      rot = rotation(obj['heading'])
      local = ((points[on] - _object_centre(obj, 0.0)) @ rot - now[1]) @ now[0]
      moved[on] = (local @ before[0].T + before[1]) @ rot.T + _object_centre(obj, -1.0)
  prev_origin = camera_origin(scene['camera_prev'], np.float32)
  rot_prev = camera_rotation(scene['camera_prev']).astype(np.float32)
  xs = np.arange(width, dtype=np.float32)[None]
  ys = np.arange(height, dtype=np.float32)[:, None]

  def project(p):
    q = (p - finite[..., None] * prev_origin) @ rot_prev               # [H, W, 3] in camera t-1
    z = np.maximum(q[..., 2], 1e-6)
    return np.stack([f * q[..., 0] / z + cx - xs, f * q[..., 1] / z + cy - ys], -1), q[..., 2]

  flow, z_prev = project(moved)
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
