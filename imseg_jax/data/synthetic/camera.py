"""The pinhole camera of the synthetic scenes: its height above the ground, focal length and
principal point (`intrinsics`), poses (x, z, yaw) on a flat ground (y = 0, y pointing down), or
(x, z, yaw, height, pitch) for a camera raised and tilted down (a pole camera looking down at the
street), `rotation` about the vertical axis, `camera_rotation` (the pose's axes) and `to_camera`,
which maps world points into a pose's frame.
"""

from __future__ import annotations

import math

import numpy as np

CAMERA_HEIGHT = 1.65           # m above the ground (KITTI)
FOCAL = 0.6                    # focal length in image widths (about 80 degrees field of view)
HORIZON = 0.45                 # principal point row, as a fraction of the image height


def intrinsics(height: int, width: int) -> tuple[float, float, float]:
  """(focal, cx, cy) in px; pixel (x, y) has its centre at image coordinates (x, y)."""
  return FOCAL * width, (width - 1) / 2, HORIZON * (height - 1)


def rotation(yaw: float) -> np.ndarray:
  """[3, 3] rotation about the (downward) y axis; its columns are the rotated frame's axes."""
  c, s = math.cos(yaw), math.sin(yaw)
  return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def pitch(camera) -> float:
  """Downward tilt (radians) of a pose; 0 for the level (x, z, yaw) poses."""
  return camera[4] if len(camera) > 3 else 0.0


def camera_rotation(camera) -> np.ndarray:
  """[3, 3] world axes of a pose's camera (columns x right, y down, z forward): its yaw, then its
  pitch (a tilt down about the camera's x axis)."""
  r = rotation(camera[2])
  if pitch(camera) == 0.0:
    return r
  c, s = math.cos(pitch(camera)), math.sin(pitch(camera))
  return r @ np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def camera_origin(camera, dtype=np.float64) -> np.ndarray:
  """World position of a camera pose (x, z, yaw[, height, pitch]); the world's ground is y = 0,
  y points down; the height is CAMERA_HEIGHT unless the pose gives one."""
  height = camera[3] if len(camera) > 3 else CAMERA_HEIGHT
  return np.array([camera[0], -height, camera[1]], dtype)


def to_camera(camera, points: np.ndarray) -> np.ndarray:
  """World points [N, 3] in the camera's frame (x right, y down, z forward)."""
  return (points - camera_origin(camera)) @ camera_rotation(camera)
