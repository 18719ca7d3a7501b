"""Fakes and helpers shared by the tests: a dm_env time limit, a variable source, random
behaviour policies, the `tfds build` CLI, and reading and comparing built datasets.

Imported as `import helpers` (pytest puts tests/ on sys.path; a subprocess that imports a
test module puts it there itself). Heavy libraries are imported inside the functions
that need them, so that importing this module stays cheap.
"""

import os
from typing import Optional

import dm_env
import numpy as np

from cpq_acme import core
from environments import wrapper

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The mixed dataset (domain, config) the suite builds with the `tfds build` CLI (conftest.py).
CLI_BUILT = ('walker', 'tiny')
# The XLA flag of the programs the suite launches (conftest.py): compiling dominates their
# few dozen updates. Benchmarks run without it (`default_xla_environment`).
QUICK_COMPILE_FLAG = '--xla_backend_optimization_level=0'


def default_xla_environment() -> dict:
  """This process's environment for a child, less QUICK_COMPILE_FLAG: for a program whose
  run time, not its compilation, is what the test exercises (the benchmarks)."""
  environment = dict(os.environ)
  flags = environment.get('XLA_FLAGS', '').replace(QUICK_COMPILE_FLAG, '').strip()
  if flags:
    environment['XLA_FLAGS'] = flags
  else:
    environment.pop('XLA_FLAGS', None)
  return environment


# ---------------------------------------------------------------------------- environments


class TimeLimit(wrapper.EnvironmentWrapper):
  """Ends the wrapped environment's episodes after `limit` steps.

  By truncation (the discount kept, as dm_control's time limit) unless `terminate`,
  which ends them as a termination (discount 0).
  """

  def __init__(self, environment: dm_env.Environment, limit: int, terminate: bool = False):
    super().__init__(environment)
    self._limit = limit
    self._terminate = terminate

  def reset(self):
    self._steps = 0
    return self._environment.reset()

  def step(self, action):
    self._steps += 1
    timestep = self._environment.step(action)
    if self._steps >= self._limit and not timestep.last():
      timestep = timestep._replace(step_type=dm_env.StepType.LAST)
      if self._terminate:
        timestep = timestep._replace(discount=0.0)
    return timestep


# ---------------------------------------------------------------------------- a learner's role


class FixedVariableSource(core.VariableSource):
  """A variable source whose parameters the test sets (a learner's role); counts its reads."""

  def __init__(self, params):
    self.params = params
    self.pulls = 0

  def get_variables(self, names):
    self.pulls += 1
    return [self.params for _ in names]


# ---------------------------------------------------------------------------- datasets


def write_random_policies(directory: str, domain: str, seed: int = 0) -> None:
  """Saves a safe and an unsafe random policy for `domain` into `directory`.

  Randomly initialised policy networks saved like the trained ones; the unsafe one's
  mean head is pushed towards large actions so that the two kinds differ.
  """
  import jax
  import environments
  from cpq_acme.acting import behaviour_policy
  from cpq_acme.learning import networks
  spec = environments.domain_spec(domain)
  net = networks.policy_network(spec.action_size)
  for i, kind in enumerate(behaviour_policy.KINDS):
    obs = np.zeros((1, spec.observation_size), np.float32)
    params = net.init(jax.random.PRNGKey(seed + i), obs)
    params = jax.tree_util.tree_map(np.asarray, params)
    if kind == 'unsafe':  # Mean near tanh^-1(0.96): large torques, a high cost.
      params['policy_head']['b'] = params['policy_head']['b'].copy()
      params['policy_head']['b'][:spec.action_size] = 2.0
    behaviour_policy.save(os.path.join(directory, f'{domain}_{kind}.npz'), params, {
        'domain': domain, 'kind': kind, 'observation_size': spec.observation_size,
        'action_size': spec.action_size, 'hidden': [256, 256]})


def tfds_build(data_dir: str, domain: str, config: str = 'small',
               policy_dir: Optional[str] = None, family: str = 'mixed'):
  """`tfds build rlds_builders/<family>_<domain> --config <config>`, as a user runs it (the
  README's command), with the policies of `policy_dir` (default: those the Python API
  reads, $CPQ_ACME_POLICY_DIR or the committed). Returns the finished process."""
  import subprocess
  import sys
  # PYTHONPATH: an editable install made before rlds_builders/ existed does not map it.
  env = dict(os.environ,
             PYTHONPATH=os.pathsep.join(filter(None, [REPO, os.environ.get('PYTHONPATH')])))
  if policy_dir is not None:
    env['CPQ_ACME_POLICY_DIR'] = policy_dir
  cli = os.path.join(os.path.dirname(sys.executable), 'tfds')
  return subprocess.run(
      [cli, 'build', f'rlds_builders/{family}_{domain}', '--config', config,
       '--data_dir', data_dir], cwd=REPO, env=env, capture_output=True, text=True, timeout=900)


def read_episodes(directory: str):
  """Every episode of a built dataset as numpy, by episode id: metadata and stacked steps."""
  import tensorflow_datasets as tfds
  ds = tfds.builder_from_directory(directory).as_dataset(split='train')
  episodes = []
  for episode in ds:
    out = {k: v.numpy() for k, v in episode.items() if k != 'steps'}
    out['policy'] = out['policy'].decode()
    out['steps'] = next(iter(episode['steps'].batch(10**6).as_numpy_iterator()))
    episodes.append(out)
  return sorted(episodes, key=lambda e: e['episode_id'])


def assert_same_episodes(one, two) -> None:
  """Two lists of episodes (as `read_episodes` gives) are identical, bit for bit."""
  assert len(one) == len(two)
  for a, b in zip(one, two):
    assert a.keys() == b.keys()
    for key in a:
      if key == 'steps':
        assert a['steps'].keys() == b['steps'].keys()
        for field in a['steps']:
          np.testing.assert_array_equal(a['steps'][field], b['steps'][field])
      else:
        assert a[key] == b[key]
