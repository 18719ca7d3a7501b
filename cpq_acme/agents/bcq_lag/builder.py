"""Builds BCQ-L's learner and evaluation policy (a `core.OfflineBuilder`)."""

from typing import Iterator

from cpq_acme import core
from cpq_acme.learning import bcq
from cpq_acme import types
from cpq_acme.agents.bcq_lag import config as bcq_lag_config
from cpq_acme.agents.bcq_lag import learning
from cpq_acme.agents.bcq_lag import losses
from cpq_acme.agents.bcq_lag import networks as bcq_lag_networks


class BCQLagBuilder(core.OfflineBuilder):
  """Makes BCQ-L's networks, learner and BCQ-selection evaluation policy."""

  # BCQ-L learns from the whole mixed dataset, as CPQ (the paper's setting).
  data_selection = 'all'

  def __init__(self, config: bcq_lag_config.BCQLagConfig, observation_size: int,
               action_size: int):
    super().__init__(config, observation_size, action_size)
    self.networks = bcq_lag_networks.make_networks(action_size, config)

  def make_learner(self, iterator: Iterator[types.Transition], key) -> learning.BCQLagLearner:
    return learning.BCQLagLearner(self.networks, self.config, iterator,
                                  self.observation_size, self.action_size, key)

  def make_evaluation_policy(self):
    """policy(params: bcq.PolicyParams, key, obs [B, O]) -> [B, A], jittable.

    BCQ's selection: `num_eval_actions` CVAE samples per state, perturbed by xi, and the
    one `config.selection_rule` picks with the online critics and the current lambda
    (the learner's 'policy' variables), as in the targets.
    """
    config, networks = self.config, self.networks
    limit = config.limit() if config.selection_rule == 'safe_argmax' else 0.0

    def choose(choice, obs, candidates):
      reward_params, cost_params, multiplier = choice
      q_r, q_c = networks.values(reward_params, cost_params, obs, candidates, config.lmbda)
      return losses.choose(q_r, q_c, multiplier, limit, config.selection_rule)

    return bcq.make_policy(networks.cvae, networks.perturbation, choose,
                           config.num_eval_actions)
