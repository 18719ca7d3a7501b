"""CPQ's networks: a tanh-Gaussian actor, reward and cost critic ensembles, and the CVAE.

They are the core's `ActorCriticNetworks`, the CVAE being the OOD detector. The critics
are `cpq_acme.learning.networks.multi_action_critic`s: (obs [B, O], action [..., B, A])
-> [num_critics, ..., B], the state broadcast to every action. CPQ evaluates its cost
critic on n + 1 actions per state (the data action and n policy samples) in one pass. (A
variant with the members' weights stacked and applied as one batched matmul, and the
state's share of the first layer computed once per state, was no faster on this CPU:
launch/benchmark.py.)
"""

from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import networks as core_networks
from cpq_acme.agents.cpq import config as cpq_config


def make_networks(action_size: int,
                  config: cpq_config.CPQConfig) -> core_networks.ActorCriticNetworks:
  """CPQ's networks for actions of size `action_size`, sized by `config`."""
  return core_networks.actor_critic_networks(
      action_size, config.hidden, config.num_reward_critics, config.num_cost_critics,
      cvae_lib.make_cvae(action_size, config.cvae_hidden, config.latent_size))
