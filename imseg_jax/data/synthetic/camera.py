"""The pinhole camera of the synthetic scenes: its height above the ground, focal length and
principal point (`intrinsics`), poses (x, z, yaw) on a flat ground (y = 0, y pointing down),
`rotation` about the vertical axis and `to_camera`, which maps world points into a pose's frame.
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


def camera_origin(camera, dtype=np.float64) -> np.ndarray:
  """World position of a camera pose (x, z, yaw); the world's ground is y = 0, y points down."""
  return np.array([camera[0], -CAMERA_HEIGHT, camera[1]], dtype)


def to_camera(camera, points: np.ndarray) -> np.ndarray:
  """World points [N, 3] in the camera's frame (x right, y down, z forward)."""
  return (points - camera_origin(camera)) @ rotation(camera[2])
