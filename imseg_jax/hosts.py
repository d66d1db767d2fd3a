"""Several processes training one model: start-up from the environment and the host agreements.

One process runs per host (or per GPU group); together they see every device as one mesh and
train one model. `initialize_from_env` starts `jax.distributed` when the environment says so:

- `JAX_COORDINATOR_ADDRESS=host:port`, `JAX_NUM_PROCESSES=P` and `JAX_PROCESS_ID=i` (all three,
  on every process; process 0 runs the coordinator at that address), or
- a SLURM step with more than one task (`srun`: SLURM_NTASKS > 1), from which JAX reads the
  coordinator (the first node), the process count and the id itself.

Without either, nothing is initialised and the run is one process. The rest are the few points
where the hosts must agree or divide work: only the primary (process 0) prints, logs and writes
files; evaluation gathers every host's detections (`allgather_json`) before scoring; a stop signal
on any host stops all of them at the same step (`any_process`); the primary writes shared files
first (`primary_first`). On one process every function is the trivial case and runs no collective.

On the CPU the collectives run over gloo, whose connection for a new set of devices (at the first
collective over it) fails unless every process joins within 30 s. A process that compiles a step
minutes after another (only process 0 reads JAX's persistent compilation cache) would fail it,
so every process waits at a barrier of the coordination service (`barrier`: no gloo, an hour's
timeout) before such a collective: after compiling each train step (`trainer.Runner`) and before
each gather here.
"""

from __future__ import annotations

import collections
import json
import os

import jax
import numpy as np
from jax._src import distributed       # the coordination service client (as orbax uses it)
from jax.experimental import multihost_utils

from imseg_jax.errors import UserError

ENV_COORDINATOR, ENV_COUNT, ENV_ID = 'JAX_COORDINATOR_ADDRESS', 'JAX_NUM_PROCESSES', 'JAX_PROCESS_ID'


def initialize_from_env(environ=None) -> bool:
  """Starts `jax.distributed` from the variables above (before any other JAX call); returns
  whether it did. A partial set of the JAX_* variables is a UserError naming the missing ones."""
  environ = os.environ if environ is None else environ
  names = (ENV_COORDINATOR, ENV_COUNT, ENV_ID)
  given = [n for n in names if environ.get(n)]
  if given:
    missing = [n for n in names if n not in given]
    if missing:
      raise UserError(f'multi-process training: {", ".join(given)} set but {", ".join(missing)} '
                      'not: set all three on every process (docs/multihost.md)')
    try:
      count, index = int(environ[ENV_COUNT]), int(environ[ENV_ID])
    except ValueError as e:
      raise UserError(f'{ENV_COUNT} and {ENV_ID} must be integers: {e}') from None
    if not 0 <= index < count:
      raise UserError(f'{ENV_ID}={index} is not in [0, {ENV_COUNT}={count})')
    jax.distributed.initialize(environ[ENV_COORDINATOR], count, index)
  elif int(environ.get('SLURM_NTASKS', '1')) > 1 and 'SLURM_STEP_NODELIST' in environ:
    jax.distributed.initialize()
  else:
    return False
  return True


def is_primary() -> bool:
  """Whether this is the process that prints, logs and writes the run's files."""
  return jax.process_index() == 0


# An hour: process 0 may be generating a synthetic data set while the others wait.
BARRIER_TIMEOUT_MS = 3_600_000
_barrier_calls = collections.Counter()


def barrier(name: str) -> None:
  """Waits until every process reaches the barrier `name` (its n-th call waits for the others'
  n-th call), through the coordination service rather than a device collective."""
  if jax.process_count() > 1:
    _barrier_calls[name] += 1
    distributed.global_state.client.wait_at_barrier(f'{name}/{_barrier_calls[name]}',
                                                    BARRIER_TIMEOUT_MS)


def primary_first(fn):
  """Runs `fn()` on the primary, then (after a barrier) on the others; returns its result. For
  work that writes shared files (the synthetic cache): the others then find them made, or make
  their own copy where the hosts share no file system."""
  if is_primary():
    result = fn()
  barrier('imseg_jax.primary_first')
  if not is_primary():
    result = fn()
  return result


def allgather_json(value) -> list:
  """Every process's JSON-serialisable `value`, in process order (on every process)."""
  if jax.process_count() == 1:
    return [value]
  data = np.frombuffer(json.dumps(value).encode(), np.uint8)
  barrier('imseg_jax.hosts.allgather_json')
  sizes = multihost_utils.process_allgather(np.array([data.size], np.int64)).reshape(-1)
  padded = np.zeros(int(sizes.max()), np.uint8)
  padded[:data.size] = data
  gathered = multihost_utils.process_allgather(padded)
  return [json.loads(row[:size].tobytes()) for row, size in zip(gathered, sizes)]


def any_process(flag: bool) -> bool:
  """Whether `flag` is true on any process (the same answer on every process)."""
  if jax.process_count() == 1:
    return bool(flag)
  barrier('imseg_jax.hosts.any_process')
  return bool(multihost_utils.process_allgather(np.array([flag], np.int32)).any())


def local_copy(tree):
  """The tree with every replicated jax.Array replaced by its copy on this process's first
  device, so a computation on it (evaluation, inference) runs on this host alone."""
  return jax.tree_util.tree_map(
      lambda x: x.addressable_data(0) if isinstance(x, jax.Array) else x, tree)
