"""CBPL's networks: BCQ's perturbation actor and twin critic, the shared CVAE, the FQE network."""

import dataclasses

import haiku as hk

from cpq_acme.learning import bcq
from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import fqe
from cpq_acme.learning import networks as core_networks
from cpq_acme.agents.cbpl import config as cbpl_config


@dataclasses.dataclass
class CBPLNetworks:
  """Pure functions of CBPL's networks.

  Attributes:
    perturbation: BCQ's xi: (obs [B, O], action [..., B, A]) -> action [..., B, A].
    critic: the best response's Q on r - lambda c: (obs [B, O], action [..., B, A]) ->
      [num_critics, ..., B].
    cvae: the behaviour model every iterate samples its candidates from.
    fqe: (obs, action) -> [2, ...]: FQE's reward and cost members.
  """
  perturbation: hk.Transformed
  critic: hk.Transformed
  cvae: cvae_lib.CVAE
  fqe: hk.Transformed


def make_networks(action_size: int, config: cbpl_config.CBPLConfig) -> CBPLNetworks:
  """CBPL's networks for actions of size `action_size`, sized by `config`."""
  return CBPLNetworks(
      perturbation=bcq.perturbation_network(action_size, config.actor_hidden, config.phi),
      critic=core_networks.multi_action_critic(config.num_critics, config.critic_hidden,
                                               name='critic'),
      cvae=cvae_lib.make_cvae(action_size, config.cvae_hidden, config.latent_size),
      fqe=fqe.make_network(config.fqe_hidden))


def make_iterate_policy(networks: CBPLNetworks, num_candidates: int):
  """An iterate's BCQ action selection: policy(bcq.PolicyParams, key, obs [B, O]) -> [B, A].

  The candidate with the highest Q_1 (BCQ's select_action) of the iterate's critic,
  which values r - lambda_k c: the action of the best response to lambda_k.
  """

  def choose(critic_params, obs, candidates):
    return bcq.argmax_index(networks.critic.apply(critic_params, obs, candidates)[0])

  return bcq.make_policy(networks.cvae, networks.perturbation, choose, num_candidates)

