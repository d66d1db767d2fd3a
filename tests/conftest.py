"""Test-wide settings: a persistent XLA compilation cache shared by every test (and the
subprocesses tests start), so identical computations compile once per CI run on the 2-core CPU,
and one folder for the CPU kernel's build; full-precision float32 matmuls and convolutions, so
tight tolerances also hold on GPUs (whose default precision rounds float32 operands to TF32 or
bfloat16)."""

import os
import pathlib
import tempfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
CACHE = os.environ.setdefault('JAX_COMPILATION_CACHE_DIR',
                              os.path.join(tempfile.gettempdir(), 'imseg_jax_test_xla_cache'))
# The CPU kernel (imseg_jax/models/cpu_kernels.py) is built once for every test and subprocess,
# whatever $IMSEG_JAX_CACHE a test sets.
os.environ.setdefault('IMSEG_JAX_KERNEL_DIR',
                      os.path.join(tempfile.gettempdir(), 'imseg_jax_test_kernels'))
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS', '0')
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES', '0')
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '3')
os.environ.setdefault('JAX_DEFAULT_MATMUL_PRECISION', 'highest')


@pytest.fixture(scope='session')
def repo_root() -> pathlib.Path:
  return ROOT


@pytest.fixture(scope='module')
def cache(tmp_path_factory):
  """A fresh $IMSEG_JAX_CACHE for one test module (its synthetic sets), restored after it."""
  path = tmp_path_factory.mktemp('cache')
  old = os.environ.get('IMSEG_JAX_CACHE')
  os.environ['IMSEG_JAX_CACHE'] = str(path)
  yield path
  if old is None:
    os.environ.pop('IMSEG_JAX_CACHE')
  else:
    os.environ['IMSEG_JAX_CACHE'] = old
