"""The environment loop: runs episodes with an actor and reports return and cost."""

import time
from typing import Dict, Optional, Sequence

import dm_env
import numpy as np

from cpq_acme import core


class CostObserver:
  """Sums an episode's reward and cost, and its cost discounted by `discount`."""

  def __init__(self, discount: float):
    self._discount = discount

  def observe_first(self, timestep: dm_env.TimeStep) -> None:
    del timestep
    self._ret = 0.0
    self._cost = 0.0
    self._disc_cost = 0.0
    self._disc_ret = 0.0
    self._scale = 1.0

  def observe(self, action, timestep: dm_env.TimeStep) -> None:
    del action
    self._ret += float(timestep.reward['reward'])
    self._cost += float(timestep.reward['cost'])
    self._disc_ret += self._scale * float(timestep.reward['reward'])
    self._disc_cost += self._scale * float(timestep.reward['cost'])
    self._scale *= self._discount

  def get_metrics(self) -> Dict[str, float]:
    return {'episode_return': self._ret, 'episode_cost': self._cost,
            'discounted_return': self._disc_ret, 'discounted_cost': self._disc_cost}


class ActionNormObserver:
  """Mean L2 norm of the episode's actions (after clipping to the spec)."""

  def observe_first(self, timestep: dm_env.TimeStep) -> None:
    del timestep
    self._total = 0.0
    self._count = 0

  def observe(self, action, timestep: dm_env.TimeStep) -> None:
    del timestep
    self._total += float(np.linalg.norm(np.clip(action, -1.0, 1.0)))
    self._count += 1

  def get_metrics(self) -> Dict[str, float]:
    return {'mean_action_norm': self._total / max(self._count, 1)}


class EnvironmentLoop:
  """Runs `actor` in `environment`; each episode's figures go to the observers and logger."""

  def __init__(self, environment: dm_env.Environment, actor: core.Actor,
               observers: Sequence = (), logger=None, should_update: bool = True,
               on_step=None):
    self._env = environment
    self._actor = actor
    self._observers = list(observers)
    self._logger = logger
    self._should_update = should_update
    self._on_step = on_step  # Called after every environment step (e.g. to train).

  def run_episode(self) -> Dict[str, float]:
    start = time.time()
    timestep = self._env.reset()
    self._actor.observe_first(timestep)
    for obs in self._observers:
      obs.observe_first(timestep)
    steps = 0
    while not timestep.last():
      action = self._actor.select_action(timestep.observation)
      timestep = self._env.step(action)
      self._actor.observe(action, timestep)
      for obs in self._observers:
        obs.observe(action, timestep)
      if self._should_update:
        self._actor.update()
      steps += 1
      if self._on_step is not None:
        self._on_step()
    result = {'episode_length': steps, 'steps_per_second': steps / (time.time() - start)}
    for obs in self._observers:
      result.update(obs.get_metrics())
    return result

  def run(self, num_episodes: int) -> list:
    results = []
    for _ in range(num_episodes):
      result = self.run_episode()
      if self._logger is not None:
        self._logger.write(result)
      results.append(result)
    return results


class LockstepEnvironments:
  """N environments stepped together: one batch of actions in, one batch of transitions out.

  Each environment restarts as soon as its episode ends; the finished episode's figures
  (the same sums as `CostObserver` and `ActionNormObserver`, in the same order) are
  returned by the `step` that ended it. The actor makes one batched policy call a step
  for all N environments.
  """

  def __init__(self, environments: Sequence[dm_env.Environment], discount: float):
    self._envs = list(environments)
    self._discount = discount
    self._sums = [None] * len(self._envs)
    self.last_ended = []  # Indices of the environments whose episode the last step ended.
    self.observation = np.stack([self._reset(i) for i in range(len(self._envs))])

  def __len__(self) -> int:
    return len(self._envs)

  def _reset(self, i: int) -> np.ndarray:
    self._sums[i] = {'ret': 0.0, 'cost': 0.0, 'disc_ret': 0.0, 'disc_cost': 0.0,
                     'scale': 1.0, 'norm': 0.0, 'steps': 0, 'start': time.time()}
    return np.asarray(self._envs[i].reset().observation, np.float32)

  def step(self, actions: np.ndarray):
    """Steps every environment; returns (transitions, finished episodes' figures).

    `transitions` is a `types.Transition` of numpy arrays, one row an environment.
    Afterwards `self.observation` holds each environment's current observation (the
    first one of a new episode where an episode ended).
    """
    from cpq_acme import types  # pylint: disable=g-import-not-at-top
    n = len(self._envs)
    actions = np.asarray(actions, np.float32)
    reward, cost, discount = (np.zeros(n, np.float32) for _ in range(3))
    next_observation = np.empty_like(self.observation)
    finished, ended = [], []
    for i, env in enumerate(self._envs):
      timestep = env.step(actions[i])
      r, c = float(timestep.reward['reward']), float(timestep.reward['cost'])
      reward[i], cost[i], discount[i] = r, c, timestep.discount
      next_observation[i] = timestep.observation
      s = self._sums[i]
      s['ret'] += r
      s['cost'] += c
      s['disc_ret'] += s['scale'] * r
      s['disc_cost'] += s['scale'] * c
      s['scale'] *= self._discount
      s['norm'] += float(np.linalg.norm(np.clip(actions[i], -1.0, 1.0)))
      s['steps'] += 1
      if timestep.last():
        ended.append(i)
        finished.append({
            'episode_length': s['steps'],
            'steps_per_second': s['steps'] / max(time.time() - s['start'], 1e-9),
            'episode_return': s['ret'], 'episode_cost': s['cost'],
            'discounted_return': s['disc_ret'], 'discounted_cost': s['disc_cost'],
            'mean_action_norm': s['norm'] / s['steps']})
    transitions = types.Transition(self.observation, actions, reward, cost, discount,
                                   next_observation)
    self.observation = next_observation.copy()
    self.last_ended = ended
    for i in ended:
      self.observation[i] = self._reset(i)
    return transitions, finished

  @property
  def all_at_episode_start(self) -> bool:
    """Whether every environment has just started an episode (a clean place to stop)."""
    return all(s['steps'] == 0 for s in self._sums)

  def close(self) -> None:
    for env in self._envs:
      env.close()
