"""Builds CBPL's learner and mixture evaluation policy (a `core.OfflineBuilder`)."""

from typing import Iterator

from cpq_acme import core
from cpq_acme.evaluators import evaluation
from cpq_acme import types
from cpq_acme.agents.cbpl import config as cbpl_config
from cpq_acme.agents.cbpl import learning
from cpq_acme.agents.cbpl import networks as cbpl_networks


class CBPLBuilder(core.OfflineBuilder):
  """Makes CBPL's networks, learner and evaluation policy."""

  # CBPL learns from the whole mixed dataset, as the paper's other baselines.
  data_selection = 'all'

  def __init__(self, config: cbpl_config.CBPLConfig, observation_size: int, action_size: int):
    super().__init__(config, observation_size, action_size)
    self.networks = cbpl_networks.make_networks(action_size, config)

  def make_learner(self, iterator: Iterator[types.Transition], key) -> learning.CBPLLearner:
    return learning.CBPLLearner(self.networks, self.config, iterator,
                                self.observation_size, self.action_size, key)

  def make_iterate_policy(self):
    """One iterate's BCQ policy(bcq.PolicyParams, key, obs [B, O]) -> actions [B, A]."""
    return cbpl_networks.make_iterate_policy(self.networks, self.config.num_eval_actions)

  def make_evaluation_policy(self) -> evaluation.EpisodePolicy:
    """The mixture of the iterates: one member per episode, drawn with the mixture weights.

    Its params are `get_variables(['policy'])[0]` = {'members', 'weights'}.
    """
    return evaluation.mixture_policy(self.make_iterate_policy())
