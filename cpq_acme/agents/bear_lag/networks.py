"""BEAR-Lagrangian's networks: a tanh-Gaussian actor, reward and cost critic ensembles, a CVAE."""

import dataclasses

import haiku as hk

from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import networks as core_networks
from cpq_acme.agents.bear_lag import config as bear_config


@dataclasses.dataclass
class BEARLagNetworks:
  """Pure functions of BEAR-L's networks.

  Attributes:
    policy: obs [B, O] -> core_networks.GaussianParams (pre-tanh mean, log std).
    reward_critic: (obs [B, O], action [..., B, A]) -> [num_reward_critics, ..., B].
    cost_critic: (obs [B, O], action [..., B, A]) -> [num_cost_critics, ..., B].
    cvae: the behaviour model whose samples the MMD matches.
  """
  policy: hk.Transformed
  reward_critic: hk.Transformed
  cost_critic: hk.Transformed
  cvae: cvae_lib.CVAE


def make_networks(action_size: int, config: bear_config.BEARLagConfig) -> BEARLagNetworks:
  """BEAR-L's networks for actions of size `action_size`, sized by `config`."""
  return BEARLagNetworks(
      policy=core_networks.policy_network(action_size, config.hidden),
      reward_critic=core_networks.multi_action_critic(
          config.num_reward_critics, config.hidden, name='reward_critic'),
      cost_critic=core_networks.multi_action_critic(
          config.num_cost_critics, config.hidden, name='cost_critic'),
      cvae=cvae_lib.make_cvae(action_size, config.cvae_hidden, config.latent_size))
