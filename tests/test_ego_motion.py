"""Ego-motion compensation: the robust planar fit recovers a camera's planar flow under
independent movers, leaves a fixed camera's flow alone, and in the network makes a planar flow
field the same input as no motion at all."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imseg_jax import config as config_lib
from imseg_jax.models import ego_motion
from imseg_jax.models import yolact

H, W = 48, 64


def _planar(params):
  """The planar field of params [B, 8] on the H x W grid: [B, H, W, 2]."""
  rows = np.asarray(ego_motion._design(H, W))
  return np.einsum('nci,bi->bnc', rows, params).reshape(len(params), H, W, 2).astype(np.float32)


def _with_mover(field, offset=(3.0, -2.0)):
  """field with a 12x14 block (5% of the frame) moving by `offset` on top of it."""
  flow = field.copy()
  flow[:, 15:27, 20:34] += np.asarray(offset, np.float32)
  return flow


@pytest.fixture(scope='module')
def compensate():
  return jax.jit(ego_motion.compensate)


def test_the_fit_recovers_a_moving_camera_and_keeps_the_mover(compensate):
  background = _planar(np.random.default_rng(0).normal(size=(3, 8)))
  residual = np.asarray(compensate(jnp.asarray(_with_mover(background))))
  outside = np.ones((H, W), bool)
  outside[15:27, 20:34] = False
  assert np.abs(residual[:, outside]).max() < 0.05          # the camera's motion is gone
  np.testing.assert_allclose(residual[:, 21, 27], [[3.0, -2.0]] * 3, atol=0.05)
  np.testing.assert_allclose(compensate(jnp.asarray(background)), 0, atol=1e-4)


def test_a_fixed_camera_keeps_its_flow(compensate):
  flow = _with_mover(np.zeros((1, H, W, 2), np.float32))
  np.testing.assert_allclose(compensate(jnp.asarray(flow)), flow, atol=0.05)


def test_the_unrolled_cholesky_solves_the_system():
  rng = np.random.default_rng(1)
  m = rng.normal(size=(2, 8, 8))
  a = np.einsum('bij,bkj->bik', m, m) + 8 * np.eye(8)
  b = rng.normal(size=(2, 8))
  np.testing.assert_allclose(ego_motion._cholesky_solve(jnp.asarray(a, jnp.float32),
                                                        jnp.asarray(b, jnp.float32)),
                             np.linalg.solve(a, b[..., None])[..., 0], rtol=1e-4, atol=1e-5)


def test_in_the_network_a_planar_flow_is_no_motion(repo_root):
  cfg = config_lib.load_config(str(repo_root / 'configs/synthetic/tiny.py'))
  cfg.model.ego_motion = 'planar'
  model = yolact.build_model(cfg.model, 5)
  variables = yolact.init_variables(model, jax.random.key(0), H, W, 2)
  forward = jax.jit(model.apply)
  image = jnp.asarray(np.random.default_rng(2).normal(size=(1, H, W, 3)), jnp.float32)
  camera = forward(variables, image, jnp.asarray(_planar(np.full((1, 8), 0.7))))
  still = forward(variables, image, jnp.zeros((1, H, W, 2)))
  for a, b in zip(jax.tree.leaves(camera), jax.tree.leaves(still)):
    np.testing.assert_allclose(a, b, atol=1e-3 * max(1.0, float(jnp.max(jnp.abs(b)))))


def test_ego_motion_is_checked(repo_root):
  cfg = config_lib.load_config(str(repo_root / 'configs/synthetic/tiny.py:rgb_rgb'))
  cfg.model.ego_motion = 'planar'
  with pytest.raises(ValueError, match="needs model.motion_mode 'rgb_of'"):
    yolact.build_model(cfg.model, 5)
  cfg.model.ego_motion = 'affine'
  with pytest.raises(ValueError, match="must be one of none, planar, got 'affine'"):
    yolact.build_model(cfg.model, 5)
