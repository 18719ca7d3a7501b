"""Actors: a policy function plus a variable client, optionally writing to an adder."""

import dm_env
import jax
import numpy as np

from cpq_acme import core
from cpq_acme.acting import policies
from cpq_acme.utils import variable_utils

# policy(params, key, observation) -> action; observation and action carry a batch axis.
PolicyFn = policies.PolicyFn


class FeedForwardActor(core.Actor):
  """Acts with a policy on one unbatched observation at a time.

  The policy is a plain `policy(params, key, obs)`, or an `EpisodePolicy` or
  `StatefulPolicy` (`cpq_acme.acting.policies`), whose state (of a batch of one) starts at
  `observe_first` and, for a StatefulPolicy, takes every step's reward, cost and discount
  at `observe`. A plain policy is called as it always was: the same keys, the same calls.
  """

  def __init__(self, policy: policies.AnyPolicy, key,
               variable_client: variable_utils.VariableClient, adder=None, jit: bool = True):
    wrap = jax.jit if jit else (lambda f, **kwargs: f)
    self._plain = not isinstance(policy, (policies.EpisodePolicy, policies.StatefulPolicy))
    if self._plain:
      self._policy = wrap(policy)
    else:
      stateful = policies.as_stateful_policy(policy)
      self._init = wrap(stateful.init, static_argnums=2)
      self._policy = wrap(stateful.act)
      self._observe = wrap(stateful.observe)
    self._state = None
    self._key = key
    self._client = variable_client
    self._adder = adder

  @property
  def state(self):
    """The policy's state (None for a plain policy or before the first episode)."""
    return self._state

  def select_action(self, observation):
    self._key, key = jax.random.split(self._key)
    if self._plain:
      action = self._policy(self._client.params, key, observation[None])
    else:
      if self._state is None:
        raise RuntimeError('a policy with a state needs observe_first before select_action')
      action, self._state = self._policy(self._client.params, self._state, key,
                                         observation[None])
    return np.asarray(action[0])

  def observe_first(self, timestep: dm_env.TimeStep) -> None:
    if not self._plain:
      self._key, key = jax.random.split(self._key)
      self._state = self._init(self._client.params, key, 1)
    if self._adder is not None:
      self._adder.add_first(timestep)

  def observe(self, action, next_timestep: dm_env.TimeStep) -> None:
    if not self._plain:
      reward = next_timestep.reward
      reward, cost = ((reward['reward'], reward['cost']) if isinstance(reward, dict)
                      else (reward, 0.0))
      row = lambda x: np.asarray([x], np.float32)
      self._state = self._observe(self._state, row(reward), row(cost),
                                  row(next_timestep.discount))
    if self._adder is not None:
      self._adder.add(action, next_timestep)

  def update(self, wait: bool = False) -> None:
    if wait:
      self._client.update_and_wait()
    else:
      self._client.update()
