"""Evaluator actors: run a batch of episodes with the learner's latest policy.

An `Evaluator` owns its environments and a policy function and sees the learner only
through a `core.VariableSource`: each `run()` pulls the latest parameters, runs
`num_episodes` episodes side by side (N environments stepped in lock-step, one batched
jitted policy call [N, O] -> [N, A] per step; an environment whose episode has ended is
no longer stepped, so early termination is handled), and returns the mean and standard
deviation over episodes of the episode return, the episode cost and the discounted cost
sum_t gamma^t c_t (and the discounted return). Per-episode values are kept in
`last_episodes`; with `record_steps=True`, each episode's steps as well (observations the
actions were taken at, actions, rewards, costs) in `last_trajectories`, for diagnoses that
compare a critic's values with the costs that followed (`launch/analyses/critic_calibration.py`).

Seeds: evaluation k of an evaluator with seed s runs its episode j in
`make_environment(EVAL_SEED_OFFSET + (s * 100_000 + k * num_episodes + j) % 2^31)`.
The offset (2^31) keeps evaluation episodes apart from the training and dataset seeds,
which are below it; the same (s, k) always gives the same environment seeds, successive
evaluations see new initial states, and evaluators with seeds 0 to 21474 use disjoint
seeds (10,000 evaluations of 10 episodes each). The policy's key is
fold_in(PRNGKey(s), k). On one machine the same (s, k) gives the same episodes; across
machines, or against a one-environment loop, a network policy may not: XLA's CPU matrix
products may round an [N, O] batch differently from one row, and the dynamics grow that
last bit into a different episode (cheetah, 1000 steps). The batched run equals the
sequential loop exactly for batch-invariant (elementwise) policies (tested).

Policies (`cpq_acme.acting.policies`): a plain `policy(params, key, obs[B, O]) ->
actions[B, A]` (as most builders' `make_evaluation_policy()` return), an `EpisodePolicy`
whose per-episode state is drawn at the start of the episodes (`mixture_policy` is the one
CBPL needs: a mixture of iterates, one member drawn per episode with the mixture weights),
or a `StatefulPolicy`, whose state changes within the episode: after every step the
evaluator gives it each environment's reward, cost and discount (`observe`), so it can
keep, say, the episode's discounted cost so far (CAPS' budget). An environment whose
episode has ended keeps its state row unchanged. The policy's key sequence is the same in
all three forms. A stateful policy's per-episode `figures` join `last_episodes`, and their
means the evaluation's figures.

Running in another process: the evaluator needs nothing from the learner but
`get_variables`, so with Ray (not a dependency here) it runs as an actor, e.g.

    RemoteEvaluator = ray.remote(Evaluator)
    evaluator = RemoteEvaluator.remote(make_environment, policy, source, num_episodes=10)
    results = ray.get(evaluator.run.remote())

where `source` is a small `core.VariableSource` whose `get_variables(names)` returns
`ray.get(learner_handle.get_variables.remote(names))` (parameters as numpy arrays).
`make_environment` and `policy` must be picklable (module-level functions).
"""

import time
from typing import Callable, Dict, List, NamedTuple, Optional

import dm_env
import jax
import jax.numpy as jnp
import numpy as np

from cpq_acme import core
from cpq_acme.acting import policies
from cpq_acme.utils import variable_utils

# Evaluation seeds start here, above every training and dataset seed (see module docstring).
EVAL_SEED_OFFSET = 2**31  # dm_control seeds a numpy RandomState: 0 <= seed < 2^32.
_SEEDS_PER_EVALUATOR = 100_000

PolicyFn = policies.PolicyFn


class Trajectory(NamedTuple):
  """One evaluation episode's steps: observation [T, O] (where action [T, A] was taken),
  the reward [T] and cost [T] that followed."""
  observation: np.ndarray
  action: np.ndarray
  reward: np.ndarray
  cost: np.ndarray


EpisodePolicy = policies.EpisodePolicy
StatefulPolicy = policies.StatefulPolicy
as_episode_policy = policies.as_episode_policy


def mixture_policy(policy_fn: PolicyFn) -> EpisodePolicy:
  """A mixture of K policies sharing `policy_fn`: one member per environment per episode.

  Its parameters are {'members': the K members' params stacked on a leading axis,
  'weights': [K] non-negative mixture weights (need not sum to 1)}. `init` draws each
  environment's member with probability proportional to its weight (a zero weight is
  never drawn); `act` gathers every environment's member params and applies
  `policy_fn` to each environment's observation with them (vmapped).
  """

  def init(params, key, num_envs):
    logits = jnp.log(jnp.asarray(params['weights'], jnp.float32))
    return jax.random.categorical(key, logits, shape=(num_envs,))

  def act(params, members, key, obs):
    member_params = jax.tree_util.tree_map(lambda x: x[members], params['members'])
    keys = jax.random.split(key, obs.shape[0])

    def one(p, k, o):
      return policy_fn(p, k, o[None])[0]

    return jax.vmap(one)(member_params, keys, obs)

  return EpisodePolicy(init=init, act=act)


def summarise(episodes: Dict[str, np.ndarray]) -> Dict[str, float]:
  """Means and standard deviations (over episodes, ddof 0) of the per-episode figures."""
  result = {}
  for name in ('episode_return', 'episode_cost', 'discounted_cost', 'discounted_return'):
    result[name] = float(np.mean(episodes[name]))
    result[name + '_std'] = float(np.std(episodes[name]))
  result['episode_length'] = float(np.mean(episodes['episode_length']))
  return result


class Evaluator:
  """Runs `num_episodes` evaluation episodes at a time with the source's latest params."""

  def __init__(self, make_environment: Callable[[int], dm_env.Environment],
               policy: policies.AnyPolicy,
               variable_source: Optional[core.VariableSource],
               num_episodes: int = 10, discount: float = 0.99, seed: int = 0,
               variable_name: str = 'policy', logger=None, record_steps: bool = False):
    """Makes an evaluator.

    Args:
      make_environment: seed -> a dm_env environment whose reward is a dict with
        'reward' and 'cost' (environments.load) and whose observation is flat.
      policy: policy(params, key, obs[B, O]) -> actions[B, A], an EpisodePolicy or a
        StatefulPolicy (`cpq_acme.acting.policies`).
      variable_source: where the parameters come from (usually the learner); pulled
        at every `run()`.
      num_episodes: episodes per evaluation, run side by side (the paper uses 10).
      discount: gamma of the discounted cost and return.
      seed: this evaluator's seed (see the module docstring for the episode seeds).
      variable_name: the name of the parameters in the variable source.
      logger: if given, `run()` writes its figures to it.
      record_steps: keep every episode's steps of the last `run()` in `last_trajectories`.
    """
    if num_episodes < 1:
      raise ValueError(f'num_episodes must be at least 1, got {num_episodes}')
    if seed < 0:
      raise ValueError(f'evaluator seed must be non-negative, got {seed}')
    self._make_environment = make_environment
    self._stateful = isinstance(policy, policies.StatefulPolicy)
    self._figures = None
    if self._stateful:
      self._init = jax.jit(policy.init, static_argnums=2)
      self._step = jax.jit(_stateful_step(policy))
      self._observe = jax.jit(_masked_observe(policy.observe))
      if policy.figures is not None:
        self._figures = jax.jit(policy.figures)
    else:
      policy = as_episode_policy(policy)
      self._init = jax.jit(policy.init, static_argnums=2)

      def step(params, state, key, obs):
        key, act_key = jax.random.split(key)
        return policy.act(params, state, act_key, obs), key

      self._step = jax.jit(step)
    self._client = variable_utils.VariableClient(variable_source, variable_name)
    self._num_episodes = num_episodes
    self._discount = discount
    self._seed = seed
    self._logger = logger
    self._evaluations = 0
    self._record_steps = record_steps
    self.last_episodes: Optional[Dict[str, np.ndarray]] = None
    self.last_trajectories: Optional[List[Trajectory]] = None
    # The policy's per-episode state of the last `run()` as `init` made it (a mixture's:
    # the member each episode acted with), and, for a StatefulPolicy, as the episodes
    # left it.
    self.last_policy_state = None
    self.last_final_policy_state = None
    self._figure_names = ()  # The stateful policy's figures of the last `run()`.

  @property
  def num_evaluations(self) -> int:
    """How many evaluations have run (the index of the next one by default)."""
    return self._evaluations

  def episode_seeds(self, evaluation: int) -> List[int]:
    """The environment seeds of evaluation number `evaluation`."""
    first = evaluation * self._num_episodes
    if evaluation < 0 or first + self._num_episodes > _SEEDS_PER_EVALUATOR:
      raise ValueError(f'evaluation index {evaluation} is out of range '
                       f'[0, {_SEEDS_PER_EVALUATOR // self._num_episodes})')
    base = self._seed * _SEEDS_PER_EVALUATOR + first
    return [EVAL_SEED_OFFSET + (base + j) % EVAL_SEED_OFFSET for j in range(self._num_episodes)]

  def policy_key(self, evaluation: int) -> jnp.ndarray:
    """The policy's PRNG key of evaluation number `evaluation`."""
    return jax.random.fold_in(jax.random.PRNGKey(self._seed), evaluation)

  def run(self, evaluation: Optional[int] = None) -> Dict[str, float]:
    """Runs one evaluation; returns loggable scalars (per-episode arrays in `last_episodes`).

    Args:
      evaluation: the evaluation index that picks seeds and key; by default the
        number of evaluations run so far.

    Returns:
      episode_return, episode_cost, discounted_cost, discounted_return, each with a
      `_std` twin, episode_length, evaluation (the index) and steps_per_second; for a
      StatefulPolicy with `figures`, the mean of each of its figures too.
    """
    index = self._evaluations if evaluation is None else evaluation
    seeds = self.episode_seeds(index)
    self._client.update_and_wait()
    params = self._client.params
    start = time.time()
    environments = [self._make_environment(s) for s in seeds]
    try:
      episodes = self._run_episodes(environments, params, self.policy_key(index))
    finally:
      for env in environments:
        env.close()
    seconds = time.time() - start
    episodes['seed'] = np.asarray(seeds, np.int64)
    self.last_episodes = episodes
    self._evaluations = index + 1
    result = summarise(episodes)
    for name in self._figure_names:
      result[name] = float(np.mean(episodes[name]))
    result['evaluation'] = index
    result['steps_per_second'] = float(np.sum(episodes['episode_length']) / max(seconds, 1e-9))
    if self._logger is not None:
      self._logger.write(result)
    return result

  def _run_episodes(self, environments, params, key) -> Dict[str, np.ndarray]:
    """Steps every environment to the end of its episode; the policy is called once a step."""
    n = len(environments)
    timesteps = [env.reset() for env in environments]
    observation = np.stack([np.asarray(ts.observation, np.float32) for ts in timesteps])
    active = np.array([not ts.last() for ts in timesteps])
    key, init_key = jax.random.split(key)
    state = self._init(params, init_key, n)
    self.last_policy_state = state
    self._figure_names = ()
    if self._stateful:
      rewards, costs, discounts = (np.zeros(n, np.float32) for _ in range(3))
    # Python floats in the same order as environment_loop.CostObserver: same sums.
    ret, cost, disc_ret, disc_cost = ([0.0] * n for _ in range(4))
    scale = [1.0] * n
    length = [0] * n
    steps = [[] for _ in range(n)]  # (observation, action, reward, cost) when recording.
    while active.any():
      if self._stateful:
        actions, next_state, key = self._step(params, state, key, observation)
        stepped = active.copy()
      else:
        actions, key = self._step(params, state, key, observation)
      actions = np.asarray(actions)
      for i in np.flatnonzero(active):
        if self._record_steps:
          steps[i].append((observation[i].copy(), actions[i].copy()))
        timestep = environments[i].step(actions[i])
        reward = float(timestep.reward['reward'])
        step_cost = float(timestep.reward['cost'])
        if self._record_steps:
          steps[i][-1] += (reward, step_cost)
        ret[i] += reward
        cost[i] += step_cost
        disc_ret[i] += scale[i] * reward
        disc_cost[i] += scale[i] * step_cost
        scale[i] *= self._discount
        length[i] += 1
        observation[i] = timestep.observation
        if self._stateful:
          rewards[i], costs[i], discounts[i] = reward, step_cost, timestep.discount
        if timestep.last():
          active[i] = False
      if self._stateful:
        state = self._observe(next_state, state, stepped, rewards, costs, discounts)
    if self._stateful:
      self.last_final_policy_state = state
    if self._record_steps:
      self.last_trajectories = [
          Trajectory(observation=np.stack([s[0] for s in e]), action=np.stack([s[1] for s in e]),
                     reward=np.asarray([s[2] for s in e]), cost=np.asarray([s[3] for s in e]))
          for e in steps]
    episodes = {
        'episode_return': np.asarray(ret), 'episode_cost': np.asarray(cost),
        'discounted_return': np.asarray(disc_ret), 'discounted_cost': np.asarray(disc_cost),
        'episode_length': np.asarray(length, np.int64),
    }
    if self._figures is not None:
      figures = jax.device_get(self._figures(state))
      self._figure_names = tuple(sorted(figures))
      episodes.update({k: np.asarray(v) for k, v in figures.items()})
    return episodes


def _stateful_step(policy: policies.StatefulPolicy):
  """(params, state, key, obs) -> (actions, state, key): the key split as the other forms'."""

  def step(params, state, key, obs):
    key, act_key = jax.random.split(key)
    actions, state = policy.act(params, state, act_key, obs)
    return actions, state, key

  return step


def _masked_observe(observe):
  """`observe` applied to the rows of the environments stepped (`stepped` [B]); the other
  rows keep the state they had before the step (`old_state`)."""

  def masked(new_state, old_state, stepped, reward, cost, discount):
    observed = observe(new_state, reward, cost, discount)

    def keep(new, old):
      mask = jnp.reshape(stepped, stepped.shape + (1,) * (jnp.ndim(new) - 1))
      return jnp.where(mask, new, old)

    return jax.tree_util.tree_map(keep, observed, old_state)

  return masked
