"""Test-wide settings: keep XLA's CPU compiles and thread use small on the 2-core machines."""

import os

os.environ.setdefault('XLA_FLAGS', '--xla_cpu_multi_thread_eigen=true')
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '3')

import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent


@pytest.fixture(scope='session')
def repo_root() -> pathlib.Path:
  return ROOT
