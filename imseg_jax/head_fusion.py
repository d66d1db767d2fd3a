"""Fusing the two heads for safety: semantic instances marked moving or static, unknown movers kept.

The motion head is class-agnostic, so it also finds moving objects the semantic head does not
know. `fuse` labels every semantic instance by its best mask overlap with the motion instances and
reports the motion instances that no semantic instance explains as unknown moving objects.
"""

from __future__ import annotations

import numpy as np


def mask_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """IoU of every mask of `a` [N, H, W] with every mask of `b` [M, H, W] (bool); [N, M] float32."""
  a = np.asarray(a, bool)
  b = np.asarray(b, bool)
  if a.shape[1:] != b.shape[1:]:
    raise ValueError(f'mask_iou: masks {a.shape} and {b.shape} differ in size')
  pixels = int(np.prod(a.shape[1:]))
  a = a.reshape(a.shape[0], pixels).astype(np.float32)            # [N, HW]
  b = b.reshape(b.shape[0], pixels).astype(np.float32)            # [M, HW]
  inter = a @ b.T                                                  # [N, M]
  union = a.sum(1)[:, None] + b.sum(1)[None, :] - inter
  return np.where(union > 0, inter / np.maximum(union, 1.0), 0.0).astype(np.float32)


def fuse(semantic_dets: dict, motion_dets: dict, iou_threshold: float = 0.5) -> dict:
  """Matches semantic and motion instances of one frame by mask IoU.

  Args:
    semantic_dets: detections with `masks` bool [Ds, H, W] (other keys are ignored).
    motion_dets: detections with `masks` bool [Dm, H, W].
    iou_threshold: a semantic instance is moving if its best motion IoU reaches this.

  Returns:
    `semantic_moving` bool [Ds], `semantic_motion_index` int32 [Ds] (best motion instance, -1 if
    there is none), `semantic_motion_iou` float32 [Ds], `motion_semantic_index` int32 [Dm] (best
    semantic instance at or above the threshold, -1 if none) and `motion_unknown` bool [Dm]
    (moving objects no semantic instance explains).
  """
  sem = np.asarray(semantic_dets['masks'], bool)
  mot = np.asarray(motion_dets['masks'], bool)
  iou = mask_iou(sem, mot)                                         # [Ds, Dm]
  if mot.shape[0]:
    best_motion = iou.argmax(1).astype(np.int32)
    best_motion_iou = iou.max(1)
  else:
    best_motion = np.full(sem.shape[0], -1, np.int32)
    best_motion_iou = np.zeros(sem.shape[0], np.float32)
  sem_moving = best_motion_iou >= iou_threshold
  if sem.shape[0]:
    best_semantic = np.where(iou.max(0) >= iou_threshold, iou.argmax(0), -1).astype(np.int32)
  else:
    best_semantic = np.full(mot.shape[0], -1, np.int32)
  return {
      'semantic_moving': sem_moving,
      'semantic_motion_index': np.where(best_motion_iou > 0, best_motion, -1).astype(np.int32),
      'semantic_motion_iou': best_motion_iou.astype(np.float32),
      'motion_semantic_index': best_semantic,
      'motion_unknown': best_semantic < 0,
  }
