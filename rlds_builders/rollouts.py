"""How the episodes of a mixed dataset are generated: rollouts in lock-step, in worker processes.

numpy, dm_env and the behaviour policies only (no TensorFlow): the TFDS builder
(`rlds_builders/mixed.py`) and the Beam path (`rlds_builders/beam.py`) both call this.

* `plan_tasks` hands out episode ids, safe first, then unsafe, in groups (`EpisodeTask`) of
  at most `num_envs` episodes of one policy;
* `rollout` runs one group: `num_envs` environments stepped in lock-step with one batched
  policy call a step, each episode reseeded from its id (`episode_seed`) and drawing its
  own action noise from `np.random.default_rng((config_seed, episode_id))`;
* `Roller` holds one domain's environments and two policies and runs groups; the worker
  pool (`run_tasks`) gives each of `num_workers` spawned processes its own `Roller`;
* `generate_episodes` yields every episode of a config, topping a policy up with more
  episodes should one end early.

The data depend only on the config (its seed) and the policy files, never on the number
of environments or workers (each episode draws its own noise, and the policy computes
every row on its own, see `BehaviourPolicy.sample_with_noise`).
"""

import collections
from concurrent import futures
import contextlib
import ctypes
import multiprocessing
from typing import Any, Dict, Iterator, List, NamedTuple, Optional, Protocol, Sequence, Tuple

import numpy as np

import environments
from cpq_acme import errors
from cpq_acme.acting import behaviour_policy

KINDS = behaviour_policy.KINDS  # ('safe', 'unsafe')
# The environment seed of episode k is `config.seed * EPISODE_SEED_STRIDE + k`.
EPISODE_SEED_STRIDE = 1_000_000
DEFAULT_NUM_ENVS = 25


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


def _openblas_thread_functions():
  """(get, set) of the number of threads of numpy's OpenBLAS, or None if not found."""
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
      get = getattr(lib, f'openblas_get_num_threads{suffix}', None)
      set_ = getattr(lib, f'openblas_set_num_threads{suffix}', None)
      if get is not None and set_ is not None:
        set_.argtypes = [ctypes.c_int]
        return get, set_
  return None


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


def _run_in_worker(task: EpisodeTask) -> List[Dict[str, Any]]:
  return _WORKER_ROLLER(task)


def run_tasks(tasks: Sequence[EpisodeTask], roller_args: Tuple, num_workers: int
               ) -> Iterator[List[Dict[str, Any]]]:
  """Yields the episodes of each task, in order, from this process or a worker pool."""
  if num_workers <= 1:
    roller = Roller(*roller_args)
    for task in tasks:
      yield roller(task)
    return
  context = multiprocessing.get_context('spawn')  # Never fork a process that holds TF threads.
  with futures.ProcessPoolExecutor(num_workers, mp_context=context, initializer=_init_worker,
                                   initargs=roller_args) as pool:
    pending = collections.deque()
    tasks = iter(tasks)
    try:
      for task in tasks:  # At most 2 tasks a worker in flight, so results cannot pile up.
        pending.append(pool.submit(_run_in_worker, task))
        if len(pending) >= 2 * num_workers:
          break
      for task in tasks:
        yield pending.popleft().result()
        pending.append(pool.submit(_run_in_worker, task))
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

