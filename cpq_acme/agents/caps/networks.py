"""CAPS' networks: a K-headed Gaussian actor, reward and cost Q ensembles, two values V(s).

The actor is CAPS' `MHGaussianPolicy` (its IQL actor): one torso MLP shared by the heads
(or, with `shared_torso=False`, one MLP a head), each head a linear layer whose tanh is the
mean of a Gaussian over the action, with a log standard deviation of its own that does not
depend on the state (IQL's policy). It acts with the mean. The Q critics are the core's
`multi_action_critic`s, so the switch scores all K heads' actions in one pass; the values
are MLPs of the state alone. With `switch_critic='head_fqe'` each head also has a fitted
evaluation of itself (`cpq_acme.learning.fqe`'s network: a reward and a cost member), one
parameter set a head, stacked on a leading axis.
"""

import dataclasses
from typing import NamedTuple, Optional, Sequence

import haiku as hk
import jax.numpy as jnp

from cpq_acme.learning import fqe
from cpq_acme.learning import networks as core_networks
from cpq_acme.agents.caps import config as caps_config

# CAPS' code clamps each head's log std to [LOG_STD_MIN, LOG_STD_MAX] (its values).
LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0


class Heads(NamedTuple):
  """The K heads' Gaussians at a batch of states: mean and log std, [K, B, A] each (the
  mean already tanh-bounded; the Gaussian is over the action, not squashed)."""
  mean: jnp.ndarray
  log_std: jnp.ndarray


def multi_head_policy(action_size: int, num_heads: int, hidden: Sequence[int],
                      shared_torso: bool = True) -> hk.Transformed:
  """obs [B, O] -> Heads ([K, B, A] each)."""

  def forward(obs):
    if shared_torso:
      torso = core_networks.mlp(hidden, name='policy_torso', activate_final=True)(obs)
      means = [hk.Linear(action_size, name=f'policy_head_{k}')(torso)
               for k in range(num_heads)]
    else:
      means = [core_networks.mlp(list(hidden) + [action_size], name=f'policy_head_{k}')(obs)
               for k in range(num_heads)]
    mean = jnp.tanh(jnp.stack(means, axis=0))
    log_std = hk.get_parameter('log_std', (num_heads, 1, action_size), init=jnp.zeros)
    log_std = jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
    return Heads(mean, jnp.broadcast_to(log_std, mean.shape))

  return hk.without_apply_rng(hk.transform(forward))


def value_network(hidden: Sequence[int], name: str) -> hk.Transformed:
  """obs [B, O] -> V(s) [B]."""

  def forward(obs):
    return core_networks.mlp(list(hidden) + [1], name=name)(obs)[..., 0]

  return hk.without_apply_rng(hk.transform(forward))


@dataclasses.dataclass
class CAPSNetworks:
  """Pure functions of CAPS' networks.

  Attributes:
    policy: obs [B, O] -> Heads.
    reward_critic: (obs [B, O], action [..., B, A]) -> [num_reward_critics, ..., B].
    cost_critic: (obs [B, O], action [..., B, A]) -> [num_cost_critics, ..., B].
    reward_value: obs [B, O] -> V_r(s) [B].
    cost_value: obs [B, O] -> V_c(s) [B].
    num_heads: K.
    head_fqe: (obs [B, O], action [B, A]) -> [2, B], the reward and cost values of one
      head acting alone (`fqe.make_network`); None unless `switch_critic='head_fqe'`.
  """
  policy: hk.Transformed
  reward_critic: hk.Transformed
  cost_critic: hk.Transformed
  reward_value: hk.Transformed
  cost_value: hk.Transformed
  num_heads: int
  head_fqe: Optional[hk.Transformed] = None

  def head_actions(self, policy_params, obs) -> jnp.ndarray:
    """[K, B, A]: every head's action (its Gaussian's mean) at the states `obs` [B, O]."""
    return self.policy.apply(policy_params, obs).mean


def make_networks(action_size: int, config: caps_config.CAPSConfig) -> CAPSNetworks:
  """CAPS' networks for actions of size `action_size`, sized by `config`."""
  return CAPSNetworks(
      policy=multi_head_policy(action_size, config.num_heads, config.hidden,
                               config.shared_torso),
      reward_critic=core_networks.multi_action_critic(
          config.num_reward_critics, config.hidden, name='reward_critic'),
      cost_critic=core_networks.multi_action_critic(
          config.num_cost_critics, config.hidden, name='cost_critic'),
      reward_value=value_network(config.hidden, 'reward_value'),
      cost_value=value_network(config.hidden, 'cost_value'),
      num_heads=config.num_heads,
      head_fqe=fqe.make_network(config.hidden) if config.switch_critic == 'head_fqe' else None)
