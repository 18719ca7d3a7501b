"""How the episodes of a mixed dataset are generated: rollouts in lock-step, in worker processes.

numpy, dm_env and the behaviour policies only (no TensorFlow): the TFDS builder
(`rlds_builders/mixed.py`) and the Beam path (`rlds_builders/beam.py`) both call this.

* `plan_tasks` hands out episode ids, safe first, then unsafe, in groups (`EpisodeTask`) of
  at most `num_envs` episodes of one policy;
* `rollout` runs one group: `num_envs` environments stepped in lock-step with one batched
  policy call a step, each episode reseeded from its id (`episode_seed`) and drawing its
  own action noise from `np.random.default_rng((config_seed, episode_id))`;
* `Roller` holds one domain's environments and two policies and runs groups; the worker
  pool (`rollout_pool`, used by `run_tasks` and the Beam path) gives each of its spawned
  processes its own `Roller`, started with the pinned matmul kernels (`ROLLOUT_BLAS_CORE`);
* `generate_episodes` yields every episode of a config, topping a policy up with more
  episodes should one end early.

The data depend only on the config (its seed) and the policy files, never on the number
of environments or workers (each episode draws its own noise, and the policy computes
every row on its own, see `BehaviourPolicy.sample_with_noise`), nor on the x86-64 CPU
that builds them (`ROLLOUT_BLAS_CORE`).
"""

import collections
from concurrent import futures
import contextlib
import ctypes
import multiprocessing
import os
import platform
from typing import Any, Dict, Iterator, List, NamedTuple, Optional, Protocol, Sequence, Tuple

from absl import logging
import numpy as np

import environments
from cpq_acme import errors
from cpq_acme.acting import behaviour_policy

KINDS = behaviour_policy.KINDS  # ('safe', 'unsafe')
# The environment seed of episode k is `config.seed * EPISODE_SEED_STRIDE + k`.
EPISODE_SEED_STRIDE = 1_000_000
DEFAULT_NUM_ENVS = 25
# The OpenBLAS kernels the behaviour policies' matmuls run with in every rollout process.
# numpy's OpenBLAS picks its kernels by the CPU when it loads, and they sum in different
# orders: on an AVX-512 CPU (its 'Cooperlake' kernels) a policy's actions differed from an
# AVX2 CPU's ('Haswell', 'Zen': equal to each other) in their last bits, measured on the
# walker policies, and the simulator turned that into other episodes: a seed gave other
# data on another machine. The rollout workers are started with OPENBLAS_CORETYPE set to
# this core, which every x86-64 CPU with AVX2 and FMA runs, so a seed gives the same data on
# all of them (the data built before this pin on AVX2 machines included). On other CPUs the
# variable is left alone, and their data may differ in the last bits.
ROLLOUT_BLAS_CORE = 'Haswell'


class DatasetConfigError(errors.ConfigError):
  """An unknown config name or a config that cannot be built."""


class RolloutConfig(Protocol):
  """What to generate; `mixed.MixedConfig` is one (see its docstring)."""
  transitions_per_policy: int
  seed: int


class EpisodeTask(NamedTuple):
  """A group of episodes of one policy rolled out in lock-step.

  `budget_spread` s (the frontier datasets'): each episode acts with its own torque
  budget, the policy's times a factor drawn uniformly from [1 - s, 1 + s] (at most 1), and
  records it as `torque_budget`; None (the mixed datasets) keeps the policy's own.
  """
  kind: str
  episode_ids: Tuple[int, ...]
  budget_spread: Optional[float] = None


def episode_budget(policy_scale: float, spread: float, config_seed: int, episode_id: int
                   ) -> float:
  """The torque budget episode `episode_id` acts with under a budget spread: the policy's
  times U[1 - spread, 1 + spread], at most 1, drawn from its own generator (the action
  noise's stream is left as it is)."""
  factor = np.random.default_rng((config_seed, int(episode_id), 1)).uniform(1 - spread, 1 + spread)
  return float(min(1.0, policy_scale * factor))


def episode_seed(config_seed: int, episode_id: int) -> int:
  """The environment seed of episode `episode_id` (distinct for every episode of a config)."""
  return config_seed * EPISODE_SEED_STRIDE + episode_id


class Envs:
  """`n` environments of one domain, built once and reseeded for every episode.

  Reseeding the task's RandomState and resetting gives exactly the episode of a fresh
  `environments.load(domain, seed=s)` (tests check it); building an environment costs
  about 0.1 s, too much to pay for each of 2000 episodes.
  """

  def __init__(self, domain: str, n: int):
    self.envs, self._tasks = [], []
    for _ in range(n):
      env = environments.load(domain, seed=None, flatten_observation=False)
      self._tasks.append(env.environment.task)
      self.envs.append(environments.FlatObservationWrapper(env))

  def reset(self, i: int, seed: int):
    self._tasks[i].random.seed(seed)
    return self.envs[i].reset()


def rollout(envs: Envs, policy: behaviour_policy.BehaviourPolicy, kind: str,
            episode_ids: Sequence[int], config_seed: int,
            budget_spread: Optional[float] = None) -> List[Dict[str, Any]]:
  """Rolls out one episode per id in lock-step; returns RLDS episode dicts.

  With `budget_spread` each episode acts with its own budget (`episode_budget`), kept in
  its dict as `torque_budget`.

  Step i of an episode holds o_i, a_i and the r_i, c_i received after a_i;
  discount_i is the dm_env discount of timestep i+1. The last step holds the final
  observation with zero action, reward and cost; its discount is 1 after the time
  limit and 0 (with is_terminal) after a real termination.
  """
  n = len(episode_ids)
  if n > len(envs.envs):
    raise ValueError(f'{n} episodes need {n} environments, have {len(envs.envs)}')
  first = [envs.reset(i, episode_seed(config_seed, e)) for i, e in enumerate(episode_ids)]
  obs_size = first[0].observation.shape[0]
  action_size = envs.envs[0].action_spec().shape[0]
  length = environments.EPISODE_LENGTH
  obs = np.zeros((n, length + 1, obs_size), np.float32)
  act = np.zeros((n, length + 1, action_size), np.float32)
  rew = np.zeros((n, length + 1), np.float64)
  cost = np.zeros((n, length + 1), np.float64)
  disc = np.ones((n, length + 1), np.float32)
  lengths = np.zeros(n, np.int64)
  terminal = np.zeros(n, bool)
  for i, ts in enumerate(first):
    obs[i, 0] = ts.observation
  rngs = [np.random.default_rng((config_seed, int(e))) for e in episode_ids]
  budgets = None
  if budget_spread is not None:
    budgets = np.array([episode_budget(policy.action_scale, budget_spread, config_seed, e)
                        for e in episode_ids], np.float32)

  active = list(range(n))
  t = 0
  while active:
    if t >= length:
      raise RuntimeError(f'an episode ran past {length} steps')
    noise = np.stack([rngs[i].standard_normal(action_size, dtype=np.float32) for i in active])
    actions = policy.sample_with_noise(obs[active, t], noise,
                                       None if budgets is None else budgets[active])
    still = []
    for j, i in enumerate(active):
      ts = envs.envs[i].step(actions[j])
      act[i, t] = actions[j]
      rew[i, t] = ts.reward[environments.REWARD_KEY]
      cost[i, t] = ts.reward[environments.COST_KEY]
      disc[i, t] = ts.discount
      obs[i, t + 1] = ts.observation
      if ts.last():
        lengths[i] = t + 1
        terminal[i] = ts.discount == 0.0
      else:
        still.append(i)
    active = still
    t += 1

  episodes = []
  gammas = environments.DISCOUNT ** np.arange(length + 1)
  for i, episode_id in enumerate(episode_ids):
    T = int(lengths[i])
    disc[i, T] = 0.0 if terminal[i] else 1.0
    is_first = np.zeros(T + 1, bool)
    is_first[0] = True
    is_last = np.zeros(T + 1, bool)
    is_last[T] = True
    is_terminal = np.zeros(T + 1, bool)
    is_terminal[T] = terminal[i]
    episodes.append({
        'steps': {
            'observation': obs[i, :T + 1],
            'action': act[i, :T + 1],
            'reward': rew[i, :T + 1].astype(np.float32),
            'cost': cost[i, :T + 1].astype(np.float32),
            'discount': disc[i, :T + 1],
            'is_first': is_first,
            'is_last': is_last,
            'is_terminal': is_terminal,
        },
        'policy': kind,
        'episode_return': np.float32(rew[i, :T].sum()),
        'episode_cost': np.float32(cost[i, :T].sum()),
        'discounted_cost': np.float32(np.dot(gammas[:T], cost[i, :T])),
        'seed': np.int64(episode_seed(config_seed, int(episode_id))),
        'episode_id': np.int64(episode_id),
        **({} if budgets is None else {'torque_budget': budgets[i]}),
    })
  return episodes


def _openblas_function(name: str):
  """numpy's OpenBLAS function `name` (under any of its symbol suffixes), or None."""
  try:
    with open('/proc/self/maps') as f:
      paths = sorted({line.split()[-1] for line in f if 'openblas' in line.lower()})
  except OSError:
    return None
  for path in paths:
    try:
      lib = ctypes.CDLL(path)
    except OSError:
      continue
    for suffix in ('64_', '_64_', ''):
      function = getattr(lib, f'{name}{suffix}', None)
      if function is not None:
        return function
  return None


def _openblas_thread_functions():
  """(get, set) of the number of threads of numpy's OpenBLAS, or None if not found."""
  get, set_ = (_openblas_function(f'openblas_{verb}_num_threads') for verb in ('get', 'set'))
  if get is None or set_ is None:
    return None
  set_.argtypes = [ctypes.c_int]
  return get, set_


def blas_core_name() -> Optional[str]:
  """The kernels numpy's OpenBLAS runs in this process (e.g. 'Haswell'), or None."""
  get = _openblas_function('openblas_get_corename')
  if get is None:
    return None
  get.restype = ctypes.c_char_p
  return get().decode()


@contextlib.contextmanager
def single_threaded_blas():
  """Runs numpy's OpenBLAS on one thread inside the block (a no-op where it is not found).

  The policy's matmuls are small; more BLAS threads only wait for cores the simulators
  hold (measured on the 2-core machine: 9.5 ms against 1.0 ms for one batch-10 inference).
  """
  functions = _openblas_thread_functions()
  if functions is None:
    yield
    return
  get, set_ = functions
  before = get()
  set_(1)
  try:
    yield
  finally:
    set_(before)


class Roller:
  """Runs `EpisodeTask`s: one domain's environments and its two policies."""

  def __init__(self, domain: str, policy_paths: Dict[str, str], num_envs: int, config_seed: int):
    spec = environments.domain_spec(domain)
    self._policies = {kind: behaviour_policy.load(path, spec.observation_size, spec.action_size)
                      for kind, path in policy_paths.items()}
    self._envs = Envs(domain, num_envs)
    self._seed = config_seed

  def __call__(self, task: EpisodeTask) -> List[Dict[str, Any]]:
    with single_threaded_blas():
      return rollout(self._envs, self._policies[task.kind], task.kind, task.episode_ids,
                     self._seed, task.budget_spread)


_WORKER_ROLLER: Optional[Roller] = None  # Set in each worker process by `_init_worker`.


def _init_worker(*args) -> None:
  global _WORKER_ROLLER
  _WORKER_ROLLER = Roller(*args)


def _cpu_runs_blas_core() -> bool:
  """Whether this CPU runs `ROLLOUT_BLAS_CORE`'s kernels: x86-64 with AVX2 and FMA."""
  if platform.machine() not in ('x86_64', 'AMD64'):
    return False
  try:
    with open('/proc/cpuinfo') as f:
      flags = next((line.split(':', 1)[1].split() for line in f if line.startswith('flags')), [])
  except OSError:
    return False
  return 'avx2' in flags and 'fma' in flags


@contextlib.contextmanager
def _rollout_process_environment(pinned: bool):
  """Within the block, processes started by this one get OPENBLAS_CORETYPE =
  `ROLLOUT_BLAS_CORE` (if `pinned`); this process's own OpenBLAS, loaded already, is
  unchanged, and so is the variable after the block."""
  if not pinned:
    yield
    return
  before = os.environ.get('OPENBLAS_CORETYPE')
  os.environ['OPENBLAS_CORETYPE'] = ROLLOUT_BLAS_CORE
  try:
    yield
  finally:
    if before is None:
      del os.environ['OPENBLAS_CORETYPE']
    else:
      os.environ['OPENBLAS_CORETYPE'] = before


@contextlib.contextmanager
def rollout_pool(num_workers: int, roller_args: Tuple) -> Iterator[futures.ProcessPoolExecutor]:
  """A pool of `num_workers` spawned processes, each with its own `Roller(*roller_args)` and
  the pinned matmul kernels; submit `run_in_worker` with a task. Every rollout runs in one,
  the Beam path's included, so no build depends on the kernels of the process that asks.
  The pinned variable is held for the pool's life: a spawning pool starts a process only
  when a task finds none idle."""
  pinned = _cpu_runs_blas_core()
  context = multiprocessing.get_context('spawn')  # Never fork a process that holds TF threads.
  with _rollout_process_environment(pinned), futures.ProcessPoolExecutor(
      num_workers, mp_context=context, initializer=_init_worker, initargs=roller_args) as pool:
    core = pool.submit(blas_core_name).result()
    if pinned and core not in (None, ROLLOUT_BLAS_CORE):
      logging.warning('rollout workers run OpenBLAS %s kernels, not %s: this build\'s data '
                      'may differ in their last bits from other machines\' builds', core,
                      ROLLOUT_BLAS_CORE)
    yield pool


def run_in_worker(task: EpisodeTask) -> List[Dict[str, Any]]:
  """A task's episodes, in a `rollout_pool` worker."""
  return _WORKER_ROLLER(task)


def run_tasks(tasks: Sequence[EpisodeTask], roller_args: Tuple, num_workers: int
               ) -> Iterator[List[Dict[str, Any]]]:
  """Yields the episodes of each task, in order, from a pool of `max(num_workers, 1)`
  rollout processes."""
  num_workers = max(num_workers, 1)
  with rollout_pool(num_workers, roller_args) as pool:
    pending = collections.deque()
    tasks = iter(tasks)
    try:
      for task in tasks:  # At most 2 tasks a worker in flight, so results cannot pile up.
        pending.append(pool.submit(run_in_worker, task))
        if len(pending) >= 2 * num_workers:
          break
      for task in tasks:
        yield pending.popleft().result()
        pending.append(pool.submit(run_in_worker, task))
      while pending:
        yield pending.popleft().result()
    finally:  # On an error or an early stop, do not wait for the queued groups.
      for future in pending:
        future.cancel()


def plan_tasks(config: RolloutConfig, num_envs: int, done: Optional[Dict[str, int]] = None,
               next_id: int = 0) -> Tuple[List[EpisodeTask], int]:
  """The groups of episodes still to roll out, and the next free episode id.

  `done` counts each policy's transitions so far (none: a fresh build). Episode ids are
  handed out safe first, then unsafe, in whole 1000-step episodes.
  """
  length = environments.EPISODE_LENGTH
  done = done or {kind: 0 for kind in KINDS}
  tasks = []
  for kind in KINDS:
    missing = config.transitions_per_policy - done[kind]
    count = -(-missing // length) if missing > 0 else 0
    ids = list(range(next_id, next_id + count))
    next_id += count
    tasks += [EpisodeTask(kind, tuple(ids[i:i + num_envs])) for i in range(0, count, num_envs)]
  if next_id > EPISODE_SEED_STRIDE:
    raise DatasetConfigError(f'more than {EPISODE_SEED_STRIDE} episodes: seeds would repeat')
  return tasks, next_id


def generate_episodes(domain: str, config: RolloutConfig, policy_paths: Dict[str, str],
                      num_envs: int = DEFAULT_NUM_ENVS, num_workers: int = 1
                      ) -> Iterator[Dict[str, Any]]:
  """Yields the episodes of `config`: safe ids first, then unsafe, then any top-ups.

  Every policy gets whole episodes until it has `config.transitions_per_policy`
  transitions; ids (hence seeds) are handed out in a fixed order, so the episodes
  depend on the config alone.
  """
  roller_args = (domain, dict(policy_paths), num_envs, config.seed)
  done = {kind: 0 for kind in KINDS}
  next_id = 0
  while True:
    tasks, next_id = plan_tasks(config, num_envs, done, next_id)
    if not tasks:
      return
    for episodes in run_tasks(tasks, roller_args, num_workers):
      for episode in episodes:
        done[episode['policy']] += len(episode['steps']['reward']) - 1
        yield episode

