"""Builds SAC's learner and policies from a config and the environment's sizes."""

from typing import Iterator

import jax
import numpy as np

from cpq_acme.acting import behaviour_policy
from cpq_acme.learning import networks as core_networks
from cpq_acme import types
from cpq_acme.agents.sac import config as sac_config
from cpq_acme.agents.sac import learning
from cpq_acme.agents.sac import networks as sac_networks


class SACBuilder:
  """Makes the networks, the learner, and the behaviour / evaluation policies."""

  def __init__(self, config: sac_config.SACConfig, observation_size: int, action_size: int):
    self.config = config
    self.observation_size = observation_size
    self.action_size = action_size
    self.networks = sac_networks.make_networks(action_size, config.hidden, config.num_critics)

  @property
  def iterator_batch_size(self) -> int:
    """Transitions the learner takes from its iterator per `step()`."""
    return self.config.batch_size * self.config.updates_per_call

  def make_learner(self, iterator: Iterator[types.Transition], key) -> learning.SACLearner:
    return learning.SACLearner(self.networks, self.config, iterator,
                               self.observation_size, self.action_size, key)

  def make_behaviour_policy(self):
    """policy(params, key, obs) -> a sample of the tanh-Gaussian policy."""
    def policy(params, key, obs):
      action, _ = core_networks.tanh_gaussian_sample(self.networks.policy.apply(params, obs), key)
      return action
    return policy

  def make_host_policy(self, params) -> behaviour_policy.BehaviourPolicy:
    """The same tanh-Gaussian policy in numpy on the host (`.sample(obs[N, O], rng)`),
    for actors that must not wait behind the learner on the XLA device."""
    params = {m: {n: np.asarray(v, np.float32) for n, v in leaves.items()}
              for m, leaves in params.items()}
    return behaviour_policy.BehaviourPolicy(params=params, metadata={}, hidden=self.config.hidden)

  def make_evaluation_policy(self):
    """policy(params, key, obs) -> tanh(mean): the deterministic evaluation action."""
    def policy(params, key, obs):
      del key
      return core_networks.tanh_gaussian_mode(self.networks.policy.apply(params, obs))
    return policy
