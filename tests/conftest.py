"""Shared test setup: headless MuJoCo, quiet TensorFlow, JAX on the CPU, the small datasets.

Each small dataset is built at most once per pytest run, into one session TFDS
directory, from the committed behaviour policies, and only when a test asks for it: a
test that reads a small dataset takes `small_cheetah_data_dir` (or `small_data_dir`
for another domain) instead of building its own; only tests about building build.
Fakes and helpers shared by several test files are in `helpers.py`. Tests marked `slow`
(pyproject.toml) are left out by `make test-fast`.
"""

import os

import pytest

os.environ.setdefault('MUJOCO_GL', 'egl')
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
os.environ.setdefault('JAX_PLATFORMS', 'cpu')

@pytest.fixture(scope='session')
def small_data_dir(tmp_path_factory):
  """`small_data_dir(domain)`: a TFDS data_dir holding mixed_<domain>/small, built on first use.

  Every domain's dataset lies in the same directory (`<dir>/mixed_<domain>/small/<version>`);
  the tests only read it. Under pytest-xdist (`make test` runs two workers) the directory
  is shared by the workers of the run and each build holds a file lock, so a dataset is
  built once per run, not once per worker: the first worker to ask builds it, the others
  wait and find it prepared.
  """
  import filelock
  from rlds_builders import mixed
  base = tmp_path_factory.getbasetemp()
  if os.environ.get('PYTEST_XDIST_WORKER'):  # <run>/popen-gw0: the run's directory is above.
    base = base.parent
  directory = base / 'tfds_small'
  directory.mkdir(exist_ok=True)
  built = set()

  def get(domain: str) -> str:
    if domain not in built:
      with filelock.FileLock(str(directory / f'{domain}.lock')):
        mixed.build(domain, 'small', data_dir=str(directory), num_workers=1)
      built.add(domain)
    return str(directory)

  return get


@pytest.fixture(scope='session')
def small_cheetah_data_dir(small_data_dir):
  """A TFDS data_dir holding mixed_cheetah/small, built once from the committed policies."""
  return small_data_dir('cheetah')


@pytest.fixture(scope='session')
def small_cheetah_dataset_dir(small_cheetah_data_dir):
  """The prepared mixed_cheetah/small itself (`<data_dir>/mixed_cheetah/small/<version>`)."""
  from rlds_builders import mixed
  return mixed.dataset_dir('cheetah', 'small', small_cheetah_data_dir)
