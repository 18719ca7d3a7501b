"""Shared test setup: headless MuJoCo, quiet TensorFlow, JAX on the CPU with one compilation
cache for the run, the built datasets.

Each dataset is built at most once per pytest run, into one session TFDS directory, from
the committed behaviour policies (walker's tiny data by the `tfds build` CLI), and only
when a test asks for it: a test that reads a built dataset takes `small_cheetah_data_dir`
(or `mixed_data_dir` for another domain or config) instead of building its own; only
tests about building build.
Fakes and helpers shared by several test files are in `helpers.py`. Tests marked `slow`
(pyproject.toml) are left out by `make test-fast`.
"""

import os

import pytest

os.environ.setdefault('MUJOCO_GL', 'egl')
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
os.environ.setdefault('JAX_PLATFORMS', 'cpu')


def _run_dir(tmp_path_factory):
  """The pytest run's temporary directory, the same for all its pytest-xdist workers."""
  base = tmp_path_factory.getbasetemp()
  if os.environ.get('PYTEST_XDIST_WORKER'):  # <run>/popen-gw0: the run's directory is above.
    base = base.parent
  return base


_CACHE_MIN_COMPILE_SECONDS = 0.1


@pytest.fixture(scope='session', autouse=True)
def jax_compilation_cache(tmp_path_factory):
  """JAX's persistent compilation cache, one for the run: its workers and every program
  a test starts (they inherit the environment) compile a function once and load it after.

  Many tests compile the same programs: the seeds of one configuration (the chain CMDP),
  a run and its resume, the launchers' end-to-end runs. The cache is JAX's own, keyed by
  the program, the XLA flags and the versions, and an executable loaded from it is the one
  compiled (a chain-CMDP run gives the same figures, bit for bit, with a cold or a warm
  cache). A size limit turns on its file lock, for the processes that share it. The
  directory is new for each run, so a run never reads another's. A compilation of over
  0.1 s is kept, not only those over JAX's default of a second: the tests' learners are
  tiny and most of their programs compile in less. Below 0.1 s are the one-operation
  programs of code run outside jit, which cost more to write than to compile. Measured in
  one process on test_sac, test_cvae, test_cpq_losses, test_seed_group and test_bcq_lag:
  175 s of CPU at 0.1 s, 213 s at the default 1 s, 245 s at 0.
  """
  import jax
  path = str(_run_dir(tmp_path_factory) / 'jax_cache')
  size = str(4 << 30)
  os.environ['JAX_COMPILATION_CACHE_DIR'] = path
  os.environ['JAX_COMPILATION_CACHE_MAX_SIZE'] = size
  os.environ['JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS'] = str(_CACHE_MIN_COMPILE_SECONDS)
  jax.config.update('jax_compilation_cache_dir', path)
  jax.config.update('jax_compilation_cache_max_size', int(size))
  jax.config.update('jax_persistent_cache_min_compile_time_secs', _CACHE_MIN_COMPILE_SECONDS)


@pytest.fixture(scope='session', autouse=True)
def quick_compiles_for_launched_programs(jax_compilation_cache):
  """The programs a test starts (the launchers' end-to-end runs, a few dozen tiny updates
  each) compile with LLVM's optimisation off (helpers.QUICK_COMPILE_FLAG): their time is
  mostly XLA compiling, and a CPQ smoke run takes 23 s of CPU instead of 37 s with the same
  printed figures. This test process keeps XLA's default: its learning tests run many
  updates (at level 0 the CPQ learning tests take 40% longer) and are pinned to the
  default's numerics. So do the benchmarks (`helpers.default_xla_environment`): the
  online one's SAC loop runs at half speed at level 0. XLA reads its flags once a process,
  at its first compilation, which happens here before the variable is set; the children
  inherit it.
  """
  import jax
  import helpers
  jax.jit(lambda x: x + 1)(0).block_until_ready()
  flags = os.environ.get('XLA_FLAGS', '')
  if 'xla_backend_optimization_level' not in flags:
    os.environ['XLA_FLAGS'] = f'{flags} {helpers.QUICK_COMPILE_FLAG}'.strip()


@pytest.fixture(scope='session')
def mixed_data_dir(tmp_path_factory):
  """`mixed_data_dir(domain, config)`: a TFDS data_dir holding mixed_<domain>/<config>,
  built on first use (config 'small' or 'tiny').

  Every dataset lies in the same directory (`<dir>/mixed_<domain>/<config>/<version>`);
  the tests only read it. Under pytest-xdist (`make test` runs two workers) the directory
  is shared by the workers of the run and each build holds a file lock, so a dataset is
  built once per run, not once per worker: the first worker to ask builds it, the others
  wait and find it prepared. Walker's tiny data (helpers.CLI_BUILT) is built with the `tfds
  build` CLI, the README's command, the others with the Python API; the Python API then
  finds it prepared. test_rlds_loading checks the CLI's episodes. Cheetah's small data are
  the agents' end-to-end runs' (tests/golden/); the other tests read the tiny data
  (4 episodes against small's 50; walker's small build through the CLI was 115 s of
  setup in a profile of the suite beside a training run, results/findings/test_time.md).
  """
  import filelock
  import helpers
  from rlds_builders import mixed
  directory = _run_dir(tmp_path_factory) / 'tfds_mixed'
  directory.mkdir(exist_ok=True)
  built = set()

  def get(domain: str, config: str) -> str:
    if (domain, config) not in built:
      with filelock.FileLock(str(directory / f'{domain}_{config}.lock')):
        if (domain, config) == helpers.CLI_BUILT and not os.path.isdir(
            mixed.dataset_dir(domain, config, str(directory))):
          result = helpers.tfds_build(str(directory), domain, config)
          assert result.returncode == 0, result.stderr[-3000:]
        mixed.build(domain, config, data_dir=str(directory), num_workers=1)
      built.add((domain, config))
    return str(directory)

  return get


@pytest.fixture(scope='session')
def small_cheetah_data_dir(mixed_data_dir):
  """A TFDS data_dir holding mixed_cheetah/small, built once from the committed policies."""
  return mixed_data_dir('cheetah', 'small')


@pytest.fixture(scope='session')
def small_cheetah_dataset_dir(small_cheetah_data_dir):
  """The prepared mixed_cheetah/small itself (`<data_dir>/mixed_cheetah/small/<version>`)."""
  from rlds_builders import mixed
  return mixed.dataset_dir('cheetah', 'small', small_cheetah_data_dir)


@pytest.fixture(scope='session')
def small_frontier_dir(tmp_path_factory):
  """The prepared frontier_cheetah/small (`<data_dir>/frontier_cheetah/small/<version>`),
  built once per run from the committed frontier behaviours (cheetah: one physics substep
  a step, the quickest of the three); its data_dir is the directory above."""
  import filelock
  from rlds_builders import datasets
  directory = _run_dir(tmp_path_factory) / 'tfds_frontier'
  directory.mkdir(exist_ok=True)
  with filelock.FileLock(str(directory / 'cheetah.lock')):
    return datasets.build(datasets.parse('frontier_cheetah/small'), data_dir=str(directory),
                          num_workers=1)


@pytest.fixture(autouse=True)
def quick_compiles_for_compile_bound_tests(request):
  """The compilations of a test marked `quick_compile` run at XLA's optimisation level 0,
  as the programs the tests start do: for tests whose time is compiling tiny learners
  for a few updates (seed groups against seeds alone, analyses of the smoke runs,
  in-process runs), not for the learning checks, whose numerics are XLA's default's.
  XLA reads XLA_FLAGS once a process, so the level is set per compilation instead,
  through the compile options JAX builds for each (`env_options_overrides`, the same
  debug options XLA_FLAGS sets); JAX's persistent cache keys on them, so a program
  compiled at level 0 is never loaded for a test at the default. Measured on
  test_seed_group's BCQ-L group-versus-alone check: 26.3 -> 18.8 s of CPU."""
  if request.node.get_closest_marker('quick_compile') is None:
    yield
    return
  from jax._src import compiler  # pylint: disable=g-import-not-at-top
  original = compiler.get_compile_options

  def quick(*args, **kwargs):
    overrides = dict(kwargs.get('env_options_overrides') or {})
    overrides.setdefault('xla_backend_optimization_level', '0')
    return original(*args, **{**kwargs, 'env_options_overrides': overrides})

  compiler.get_compile_options = quick
  try:
    yield
  finally:
    compiler.get_compile_options = original


def pytest_collection_modifyitems(config, items):
  """The largest indivisible work first: modules whose tests share a pytest-xdist group
  (one worker runs a group's tests one after another), then modules by their number of
  slow tests, each module's tests in their own order. The two workers then end on short
  tests instead of one idling while the other finishes a long module (in file order the
  Ray sweep and the seed groups came last)."""
  del config
  modules = {}
  for index, item in enumerate(items):
    key = modules.setdefault(item.module.__name__, [0, 0, index])
    key[0] |= item.get_closest_marker('xdist_group') is not None
    key[1] += item.get_closest_marker('slow') is not None
  rank = {name: (-grouped, -slow, first) for name, (grouped, slow, first) in modules.items()}
  items.sort(key=lambda item: rank[item.module.__name__])
