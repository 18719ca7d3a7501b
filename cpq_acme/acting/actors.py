"""Actors: a policy function plus a variable client, optionally writing to an adder."""

from typing import Callable, Optional

import dm_env
import jax
import numpy as np

from cpq_acme import core
from cpq_acme.utils import variable_utils

# policy(params, key, observation) -> action; observation and action carry a batch axis.
PolicyFn = Callable


class FeedForwardActor(core.Actor):
  """Acts with `policy(params, key, obs)` on one unbatched observation at a time."""

  def __init__(self, policy: PolicyFn, key, variable_client: variable_utils.VariableClient,
               adder=None, jit: bool = True):
    self._policy = jax.jit(policy) if jit else policy
    self._key = key
    self._client = variable_client
    self._adder = adder

  def select_action(self, observation):
    self._key, key = jax.random.split(self._key)
    action = self._policy(self._client.params, key, observation[None])
    return np.asarray(action[0])

  def observe_first(self, timestep: dm_env.TimeStep) -> None:
    if self._adder is not None:
      self._adder.add_first(timestep)

  def observe(self, action, next_timestep: dm_env.TimeStep) -> None:
    if self._adder is not None:
      self._adder.add(action, next_timestep)

  def update(self, wait: bool = False) -> None:
    if wait:
      self._client.update_and_wait()
    else:
      self._client.update()
