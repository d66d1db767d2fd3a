"""The SGD update direction equals torch.optim.SGD(momentum, weight_decay), by hand."""

import jax.numpy as jnp
import numpy as np

from imseg_jax import config as config_lib
from imseg_jax import train_state


def test_sgd_matches_torch_on_hand_computed_steps():
  # torch.optim.SGD(lr, momentum=m, weight_decay=wd) (dampening 0, no Nesterov), step t:
  #   d = g_t + wd * p;  buf = d at t = 1, else m * buf + d;  p = p - lr_t * buf,
  # with lr_t from a scheduler outside the buffer. Here m = 0.9, wd = 0.1, lr 0.1, 0.1, 0.01.
  # p = 1.0, g = 0.5, -1.0, 0.25:
  #   t1: d = 0.5 + 0.1 = 0.6, buf = 0.6, p = 1.0 - 0.06 = 0.94
  #   t2: d = -1.0 + 0.094 = -0.906, buf = 0.54 - 0.906 = -0.366, p = 0.94 + 0.0366 = 0.9766
  #   t3: d = 0.25 + 0.09766 = 0.34766, buf = -0.3294 + 0.34766 = 0.01826,
  #       p = 0.9766 - 0.0001826 = 0.9764174
  # p = -2.0, g = 0 (weight decay alone):
  #   t1: d = -0.2, buf = -0.2, p = -1.98
  #   t2: d = -0.198, buf = -0.18 - 0.198 = -0.378, p = -1.98 + 0.0378 = -1.9422
  #   t3: d = -0.19422, buf = -0.3402 - 0.19422 = -0.53442, p = -1.9422 + 0.0053442 = -1.9368558
  train_cfg = config_lib.base_config().train
  train_cfg.update(dict(optimizer='sgd', momentum=0.9, weight_decay=0.1))
  tx = train_state.part_optimizer(train_cfg)
  params = {'w': jnp.array([1.0, -2.0])}
  state = tx.init(params)
  grads = [[0.5, 0.0], [-1.0, 0.0], [0.25, 0.0]]
  expected = [[0.94, -1.98], [0.9766, -1.9422], [0.9764174, -1.9368558]]
  for lr, g, want in zip((0.1, 0.1, 0.01), grads, expected):
    updates, state = tx.update({'w': jnp.array(g)}, state, params)
    params = {'w': params['w'] - lr * updates['w']}     # as trainer.train_step applies it
    np.testing.assert_allclose(params['w'], want, rtol=1e-6)
