"""BC's network: a deterministic tanh actor or a tanh-Gaussian policy (cpq_acme.learning.networks)."""

import dataclasses

import haiku as hk
import jax.numpy as jnp

from cpq_acme.learning import networks as core_networks
from cpq_acme.agents.bc import config as bc_config


@dataclasses.dataclass
class BCNetworks:
  """Pure functions of BC's policy.

  Attributes:
    policy: obs [B, O] -> actions [B, A] ('deterministic') or core_networks.GaussianParams
      ('gaussian').
    kind: the config's `policy`.
  """
  policy: hk.Transformed
  kind: str

  def act(self, params, obs) -> jnp.ndarray:
    """The evaluation action: the deterministic output, or tanh(mean) of the Gaussian."""
    out = self.policy.apply(params, obs)
    return out if self.kind == 'deterministic' else core_networks.tanh_gaussian_mode(out)


def make_networks(action_size: int, config: bc_config.BCConfig) -> BCNetworks:
  """BC's policy for actions of size `action_size`."""
  if config.policy == 'deterministic':
    policy = core_networks.deterministic_actor(action_size, config.hidden)
  else:
    policy = core_networks.policy_network(action_size, config.hidden)
  return BCNetworks(policy=policy, kind=config.policy)
