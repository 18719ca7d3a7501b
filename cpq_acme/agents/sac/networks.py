"""SAC's networks: a tanh-Gaussian policy, reward critics and (constrained) cost critics."""

import dataclasses

import haiku as hk
import jax.numpy as jnp

from cpq_acme.learning import networks as core_networks


@dataclasses.dataclass
class SACNetworks:
  policy: hk.Transformed        # obs -> GaussianParams
  reward_critic: hk.Transformed  # (obs, action) -> [num_critics, batch]
  cost_critic: hk.Transformed    # (obs, action) -> [2, batch]


def make_networks(action_size: int, hidden=(256, 256), num_critics: int = 2) -> SACNetworks:
  return SACNetworks(
      policy=core_networks.policy_network(action_size, hidden),
      reward_critic=core_networks.critic_ensemble(num_critics, hidden, name='reward_critic'),
      cost_critic=core_networks.critic_ensemble(2, hidden, name='cost_critic'))
