"""The forms a policy takes for the actors and evaluators: plain, per-episode, stateful.

* A plain policy is a function `policy(params, key, obs [B, O]) -> actions [B, A]` (what
  most builders' `make_evaluation_policy()` return).
* An `EpisodePolicy` draws a state when its episodes start and keeps it unchanged to
  their end (CBPL's mixture: which member acts).
* A `StatefulPolicy` carries a state that changes within the episode: each call returns
  the new state with the actions, and after every environment step `observe` takes what
  the step gave (reward, cost, the environment's discount). CAPS keeps the episode's
  accumulated discounted cost in it, to know the budget left.

`cpq_acme.evaluators.evaluation.Evaluator` and `cpq_acme.acting.actors.FeedForwardActor`
take all three. The functions must be jittable (the number of environments static).
"""

import dataclasses
from typing import Any, Callable, Dict, Optional, Union

import jax.numpy as jnp

PolicyFn = Callable[[Any, jnp.ndarray, jnp.ndarray], jnp.ndarray]


@dataclasses.dataclass(frozen=True)
class EpisodePolicy:
  """A policy with a state fixed for each episode (e.g. which mixture member acts).

  Both functions must be jittable; `num_envs` is static.

  Attributes:
    init: init(params, key, num_envs) -> episode_state, called once when the batch of
      `num_envs` episodes starts; the state's leaves have a leading num_envs axis.
    act: act(params, episode_state, key, obs[B, O]) -> actions[B, A].
  """
  init: Callable[[Any, jnp.ndarray, int], Any]
  act: Callable[[Any, Any, jnp.ndarray, jnp.ndarray], jnp.ndarray]


@dataclasses.dataclass(frozen=True)
class StatefulPolicy:
  """A policy whose per-episode state changes at every step.

  Every function must be jittable; `num_envs` is static. Each leaf of the state has a
  leading num_envs axis (row i is environment i's episode).

  Attributes:
    init: init(params, key, num_envs) -> state, when the batch of episodes starts.
    act: act(params, state, key, obs [B, O]) -> (actions [B, A], state): the actions and
      the state after choosing them (e.g. counts of what was chosen).
    observe: observe(state, reward [B], cost [B], discount [B]) -> state, after every
      environment step, with what that step returned (`discount` is the environment's,
      0 where the episode terminated); a runner never calls it for an environment whose
      episode had ended before the step.
    figures: optional figures(state) -> {name: [B]}, per-episode figures read from the
      state at the episodes' end (the evaluator reports each one's mean beside the
      return and cost).
  """
  init: Callable[[Any, jnp.ndarray, int], Any]
  act: Callable[[Any, Any, jnp.ndarray, jnp.ndarray], Any]
  observe: Callable[[Any, jnp.ndarray, jnp.ndarray, jnp.ndarray], Any]
  figures: Optional[Callable[[Any], Dict[str, jnp.ndarray]]] = None


AnyPolicy = Union[PolicyFn, EpisodePolicy, StatefulPolicy]


def as_episode_policy(policy: Union[PolicyFn, EpisodePolicy]) -> EpisodePolicy:
  """`policy` itself, or a plain policy function as an EpisodePolicy with no state."""
  if isinstance(policy, EpisodePolicy):
    return policy
  if isinstance(policy, StatefulPolicy) or not callable(policy):
    raise TypeError(f'policy must be a function or an EpisodePolicy, got {type(policy).__name__}')

  def init(params, key, num_envs):
    del params, key, num_envs
    return ()

  def act(params, state, key, obs):
    del state
    return policy(params, key, obs)

  return EpisodePolicy(init=init, act=act)


def as_stateful_policy(policy: AnyPolicy) -> StatefulPolicy:
  """`policy` itself, or a plain policy or an EpisodePolicy as a StatefulPolicy whose
  `observe` keeps the state as it is."""
  if isinstance(policy, StatefulPolicy):
    return policy
  episode = as_episode_policy(policy)

  def act(params, state, key, obs):
    return episode.act(params, state, key, obs), state

  def observe(state, reward, cost, discount):
    del reward, cost, discount
    return state

  return StatefulPolicy(init=episode.init, act=act, observe=observe)
