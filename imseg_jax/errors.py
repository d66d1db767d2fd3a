"""The errors every command reports in one line, and the exit-code convention of the CLIs.

- Bad input the user can fix (a data file, an option, a config key): exit code 2.
  `DataError` names a dataset file that is missing, unreadable or breaks the canonical format;
  `UserError` names a bad option or input of a command. Both are `InputError`s (and
  `ValueError`s, so library callers can catch either).
- A run that could not go on (`RunError`, e.g. `TrainingError` after too many non-finite losses):
  exit code 1.

`command(main)` wraps a command's `main(argv) -> int` so that these end as one `error: ...` line
on stderr with their exit code instead of a traceback; for every command it also makes freed
host memory stay with the process (`config.reuse_host_memory`, before the JAX backend starts) and
turns on the persistent XLA compilation cache (`config.enable_compilation_cache`).
`quiet_absl()` keeps the libraries' absl warnings that say nothing about the user's input
(orbax's "read only" notes when evaluation and inference open a workdir) off the command's
output.
"""

from __future__ import annotations

import contextlib
import functools
import sys

from absl import logging as absl_logging

from imseg_jax import config

EXIT_RUN_FAILED = 1
EXIT_BAD_INPUT = 2


class InputError(ValueError):
  """Bad input the user can fix; commands exit with code 2."""


class DataError(InputError):
  """A dataset file is missing, unreadable or does not follow the canonical format."""


class UserError(InputError):
  """A bad option or input of a command (files, frames, sizes)."""


class RunError(RuntimeError):
  """A run that cannot go on; commands exit with code 1."""


class TrainingError(RunError):
  """Training stopped: too many non-finite losses, or a state it cannot continue from."""


def exit_code(error: BaseException) -> int:
  """The exit code of an error a command reports (run failures 1, everything else bad input)."""
  return EXIT_RUN_FAILED if isinstance(error, RunError) else EXIT_BAD_INPUT


def command(main):
  """Wraps `main(argv) -> int`: bad input and failed runs print one line and return their code.

  Bad input is an `InputError`, or a `ValueError`, `KeyError` or `FileNotFoundError` from the
  libraries a command calls (a missing path, an unknown config key).
  """

  @functools.wraps(main)
  def wrapped(argv=None) -> int:
    config.reuse_host_memory()
    config.enable_compilation_cache()
    try:
      return main(argv)
    except (RunError, ValueError, KeyError, FileNotFoundError) as e:
      message = e.args[0] if isinstance(e, KeyError) and e.args else e
      print(f'error: {message}', file=sys.stderr)
      return exit_code(e)

  return wrapped


@contextlib.contextmanager
def quiet_absl():
  """Shows only absl errors inside the block (e.g. orbax's warnings that a read-only checkpoint
  manager changed its options), then restores the previous verbosity."""
  previous = absl_logging.get_verbosity()
  absl_logging.set_verbosity(absl_logging.ERROR)
  try:
    yield
  finally:
    absl_logging.set_verbosity(previous)
