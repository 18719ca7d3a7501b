"""CPQ's networks: a tanh-Gaussian actor, reward and cost critic ensembles, and the CVAE.

The critics are `cpq_acme.learning.networks.multi_action_critic`s: (obs [B, O], action [..., B, A])
-> [num_critics, ..., B], the state broadcast to every action. CPQ evaluates its cost
critic on n + 1 actions per state (the data action and n policy samples) in one pass. (A
variant with the members' weights stacked and applied as one batched matmul, and the
state's share of the first layer computed once per state, was no faster on this CPU:
launch/benchmark.py.)
"""

import dataclasses

import haiku as hk

from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import networks as core_networks
from cpq_acme.agents.cpq import config as cpq_config


@dataclasses.dataclass
class CPQNetworks:
  """Pure functions of CPQ's networks.

  Attributes:
    policy: obs [B, O] -> core_networks.GaussianParams (tanh-Gaussian).
    reward_critic: (obs [B, O], action [..., B, A]) -> [num_reward_critics, ..., B].
    cost_critic: (obs [B, O], action [..., B, A]) -> [num_cost_critics, ..., B].
    cvae: the conditional VAE over (s, a) (OOD detector).
  """
  policy: hk.Transformed
  reward_critic: hk.Transformed
  cost_critic: hk.Transformed
  cvae: cvae_lib.CVAE


def make_networks(action_size: int, config: cpq_config.CPQConfig) -> CPQNetworks:
  """CPQ's networks for actions of size `action_size`, sized by `config`."""
  return CPQNetworks(
      policy=core_networks.policy_network(action_size, config.hidden),
      reward_critic=core_networks.multi_action_critic(
          config.num_reward_critics, config.hidden, name='reward_critic'),
      cost_critic=core_networks.multi_action_critic(
          config.num_cost_critics, config.hidden, name='cost_critic'),
      cvae=cvae_lib.make_cvae(action_size, config.cvae_hidden, config.latent_size))
