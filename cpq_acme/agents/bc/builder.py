"""Builds BC's learner and evaluation policy (a `core.OfflineBuilder`)."""

from typing import Iterator

from cpq_acme import core
from cpq_acme import types
from cpq_acme.agents.bc import config as bc_config
from cpq_acme.agents.bc import learning
from cpq_acme.agents.bc import networks as bc_networks


class BCBuilder(core.OfflineBuilder):
  """Makes BC's network, learner and deterministic evaluation policy."""

  def __init__(self, config: bc_config.BCConfig, observation_size: int, action_size: int):
    super().__init__(config, observation_size, action_size)
    self.networks = bc_networks.make_networks(action_size, config)

  @property
  def data_selection(self) -> str:
    """'safe' (BC-Safe) or 'all' (BC-All): which episodes the launcher loads."""
    return self.config.selection

  def make_learner(self, iterator: Iterator[types.Transition], key) -> learning.BCLearner:
    return learning.BCLearner(self.networks, self.config, iterator, self.observation_size,
                              self.action_size, key)

  def make_evaluation_policy(self):
    """policy(params, key, obs [B, O]) -> [B, A]: the deterministic action (tanh(mean))."""
    def policy(params, key, obs):
      del key
      return self.networks.act(params, obs)
    return policy
