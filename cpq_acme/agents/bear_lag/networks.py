"""BEAR-Lagrangian's networks: a tanh-Gaussian actor, reward and cost critic ensembles, a CVAE.

They are the core's `ActorCriticNetworks`, the CVAE being the behaviour model whose
samples the MMD matches.
"""

from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import networks as core_networks
from cpq_acme.agents.bear_lag import config as bear_config


def make_networks(action_size: int,
                  config: bear_config.BEARLagConfig) -> core_networks.ActorCriticNetworks:
  """BEAR-L's networks for actions of size `action_size`, sized by `config`."""
  return core_networks.actor_critic_networks(
      action_size, config.hidden, config.num_reward_critics, config.num_cost_critics,
      cvae_lib.make_cvae(action_size, config.cvae_hidden, config.latent_size))
