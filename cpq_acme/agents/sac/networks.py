"""SAC's networks: a tanh-Gaussian policy, reward critics and (constrained) cost critics.

They are the core's `ActorCriticNetworks` without a CVAE; the critics are plain
`critic_ensemble`s (one action per state).
"""

from typing import Sequence

from cpq_acme.learning import networks as core_networks


def make_networks(action_size: int, hidden: Sequence[int] = (256, 256),
                  num_critics: int = 2) -> core_networks.ActorCriticNetworks:
  """SAC's networks: `num_critics` reward critics and two cost critics, all of widths `hidden`."""
  return core_networks.ActorCriticNetworks(
      policy=core_networks.policy_network(action_size, hidden),
      reward_critic=core_networks.critic_ensemble(num_critics, hidden, name='reward_critic'),
      cost_critic=core_networks.critic_ensemble(2, hidden, name='cost_critic'))
