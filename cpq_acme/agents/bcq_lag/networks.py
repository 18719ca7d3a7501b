"""BCQ-L's networks: the perturbation network xi, reward and cost critic twins, the CVAE."""

import dataclasses

import haiku as hk

from cpq_acme.learning import bcq
from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import networks as core_networks
from cpq_acme.agents.bcq_lag import config as bcq_lag_config


@dataclasses.dataclass
class BCQLagNetworks:
  """Pure functions of BCQ-L's networks.

  Attributes:
    perturbation: xi, (obs [B, O], action [..., B, A]) -> perturbed action [..., B, A].
    reward_critic: (obs [B, O], action [..., B, A]) -> [num_reward_critics, ..., B].
    cost_critic: (obs [B, O], action [..., B, A]) -> [num_cost_critics, ..., B].
    cvae: the conditional VAE, the generative model of the data's actions.
  """
  perturbation: hk.Transformed
  reward_critic: hk.Transformed
  cost_critic: hk.Transformed
  cvae: cvae_lib.CVAE

  def values(self, reward_params, cost_params, obs, actions, lmbda: float):
    """(Q_r, Q_c) of actions [..., B, A] at obs [B, O], each [..., B], mixed over the twins.

    Rewards by `bcq.soft_clipped_min`, costs (higher is worse) by `bcq.soft_clipped_max`.
    """
    q_r = bcq.soft_clipped_min(self.reward_critic.apply(reward_params, obs, actions), lmbda)
    q_c = bcq.soft_clipped_max(self.cost_critic.apply(cost_params, obs, actions), lmbda)
    return q_r, q_c


def make_networks(action_size: int, config: bcq_lag_config.BCQLagConfig) -> BCQLagNetworks:
  """BCQ-L's networks for actions of size `action_size`, sized by `config`."""
  return BCQLagNetworks(
      perturbation=bcq.perturbation_network(action_size, config.actor_hidden, config.phi),
      reward_critic=core_networks.multi_action_critic(
          config.num_reward_critics, config.critic_hidden, name='reward_critic'),
      cost_critic=core_networks.multi_action_critic(
          config.num_cost_critics, config.critic_hidden, name='cost_critic'),
      cvae=cvae_lib.make_cvae(action_size, config.cvae_hidden, config.latent_size))
