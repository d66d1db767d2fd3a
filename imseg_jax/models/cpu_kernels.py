"""The project's own XLA:CPU kernel: the depthwise convolution's kernel gradient.

XLA:CPU computes the k * k reductions of a depthwise kernel gradient at about 1.5 GFLOP/s, and
they were the largest cost of the default's train step (README, "Speed"). `depthwise_grad.cc`
computes them with the accumulators in registers. It is compiled on first use with the machine's
C++ compiler (`$CXX`, else `c++`, `g++` or `clang++`, `-O3 -march=native`, against the XLA FFI
headers that jaxlib ships; about 3 s) into `$IMSEG_JAX_KERNEL_DIR`, default
`config.cache_dir()/kernels/`, keyed by the source, the compiler, jaxlib's version and the CPU's
features, and registered as an FFI target. Where it cannot be built (no compiler, a failed
compile) `available()` says why once, as a warning, and the layers use the XLA formulation: the
same function, slower. `IMSEG_JAX_CPU_KERNELS=0` chooses the XLA formulation without a warning.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import pathlib
import platform
import shutil
import subprocess
import tempfile
import warnings

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

from imseg_jax import config as config_lib

_SOURCE = pathlib.Path(__file__).with_name('depthwise_grad.cc')
_TARGET = 'imseg_depthwise_kernel_grad'
_SYMBOL = 'ImsegDepthwiseKernelGrad'
KERNEL_SIZES = (1, 3, 5, 7)           # the sizes depthwise_grad.cc is built for
_FLAGS = ('-O3', '-march=native', '-std=c++17', '-shared', '-fPIC')


def _compiler() -> str | None:
  """The C++ compiler's path: $CXX, else the first of c++, g++, clang++ on the PATH."""
  for name in (os.environ.get('CXX'), 'c++', 'g++', 'clang++'):
    if name and (path := shutil.which(name)):
      return path
  return None


def _cpu_features() -> str:
  """The CPU's feature flags (what -march=native compiles for), so a cache shared between
  machines never hands one a library built for another."""
  try:
    for line in pathlib.Path('/proc/cpuinfo').read_text().splitlines():
      if line.startswith(('flags', 'Features')):
        return line
  except OSError:
    pass
  return platform.processor() or platform.machine()


def library_path(compiler: str) -> pathlib.Path:
  """Where the built library for this source, compiler, jaxlib and CPU lives."""
  key = hashlib.sha256('\n'.join([
      _SOURCE.read_text(), compiler, ' '.join(_FLAGS), jaxlib.__version__, _cpu_features(),
  ]).encode()).hexdigest()[:16]
  folder = os.environ.get('IMSEG_JAX_KERNEL_DIR') or os.path.join(config_lib.cache_dir(), 'kernels')
  return pathlib.Path(folder) / f'depthwise_grad-{key}.so'


def _build(compiler: str, out: pathlib.Path) -> None:
  """Compiles the source to `out` atomically (a temporary file renamed), so processes that
  build at once never load a half-written library."""
  out.parent.mkdir(parents=True, exist_ok=True)
  fd, tmp = tempfile.mkstemp(suffix='.so', dir=out.parent)
  os.close(fd)
  try:
    cmd = [compiler, *_FLAGS, f'-I{jax.ffi.include_dir()}', str(_SOURCE), '-o', tmp]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode:
      raise RuntimeError(f'{" ".join(cmd)} failed:\n{done.stderr[-2000:]}')
    os.replace(tmp, out)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


@functools.lru_cache(maxsize=1)
def available() -> bool:
  """Whether the kernel is built and registered (building it on the first call, a few seconds);
  False with a warning saying why where it cannot be."""
  if os.environ.get('IMSEG_JAX_CPU_KERNELS', '1') == '0':
    return False
  compiler = _compiler()
  if compiler is None:
    warnings.warn('imseg_jax/models/cpu_kernels.py: no C++ compiler found ($CXX, c++, g++, '
                  'clang++): the depthwise kernel gradient runs as XLA ops (about 4x slower; '
                  'the embedded default\'s train step 1.1-1.2x)', stacklevel=2)
    return False
  path = library_path(compiler)
  try:
    if not path.exists():
      _build(compiler, path)
    library = ctypes.cdll.LoadLibrary(str(path))
    jax.ffi.register_ffi_target(_TARGET, jax.ffi.pycapsule(getattr(library, _SYMBOL)),
                                platform='cpu')
  except (OSError, RuntimeError, AttributeError) as error:
    warnings.warn(f'imseg_jax/models/cpu_kernels.py: could not build or load {path} ({error}): '
                  'the depthwise kernel gradient runs as XLA ops', stacklevel=2)
    return False
  return True


def depthwise_kernel_grad(xp: jax.Array, g: jax.Array, kernel_size: int,
                          strides: int) -> jax.Array:
  """[k * k, C] float32: tap (i, j)'s sum over B, H, W of the padded input xp [B, Hp, Wp, C]
  seen by that tap times the output gradient g [B, Ho, Wo, C]. Needs `available()`."""
  if kernel_size not in KERNEL_SIZES:
    raise ValueError(f'imseg_jax/models/cpu_kernels.py: kernel size {kernel_size} is not one of '
                     f'{KERNEL_SIZES}')
  out = jax.ShapeDtypeStruct((kernel_size ** 2, xp.shape[-1]), jnp.float32)
  call = jax.ffi.ffi_call(_TARGET, out, vmap_method='sequential')
  return call(xp.astype(jnp.float32), g.astype(jnp.float32),
              kernel_size=np.int64(kernel_size), stride=np.int64(strides))
