"""Builds CPQ's networks, learner, data and evaluation policy (a `core.OfflineBuilder`):
CPQ reads the whole dataset, holds out a share of it for its detector check, and clones
the safe episodes beside it."""

from typing import Iterator, Optional

from cpq_acme import core
from cpq_acme.learning import networks as core_networks
from cpq_acme import types
from cpq_acme.agents.cpq import config as cpq_config
from cpq_acme.agents.cpq import learning
from cpq_acme.agents.cpq import networks as cpq_networks


class CPQBuilder(core.OfflineBuilder):
  """Makes CPQ's networks, learner and deterministic evaluation policy."""

  # CPQ learns from the whole mixed dataset (safe and unsafe behaviour): the paper's setting.
  data_selection = 'all'

  def __init__(self, config: cpq_config.CPQConfig, observation_size: int, action_size: int):
    super().__init__(config, observation_size, action_size)
    self.networks = cpq_networks.make_networks(action_size, config)

  @property
  def clone_selection(self) -> Optional[str]:
    """The data selection the actor clones (the warm start, the anchor `actor_bc_weight`),
    when it differs from the data's (`make_dataset_iterator` then zips its batches in:
    `cpq_acme.datasets.data.zip_iterators`)."""
    c = self.config
    clones = (c.actor_warm_start and c.cvae_steps > 0) or c.actor_bc_weight > 0
    if clones and c.warm_start_data != self.data_selection:
      return c.warm_start_data
    return None

  @property
  def held_out_share(self) -> float:
    """The share of the data held out of training for the detector check."""
    return self.config.detector_held_out

  def make_learner(self, iterator: Iterator[types.Transition], key,
                   held_out: Optional[types.Transition] = None) -> learning.CPQLearner:
    """The learner; `held_out` transitions (not trained on) serve the detector check."""
    return learning.CPQLearner(self.networks, self.config, iterator,
                               self.observation_size, self.action_size, key, held_out)

  def make_evaluation_policy(self):
    """policy(params, key, obs [B, O]) -> tanh(mean) [B, A]: the deterministic action."""
    def policy(params, key, obs):
      del key
      return core_networks.tanh_gaussian_mode(self.networks.policy.apply(params, obs))
    return policy
