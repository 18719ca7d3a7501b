"""Builds BEAR-Lagrangian's learner and evaluation policy (a `core.OfflineBuilder`)."""

from typing import Iterator

import jax.numpy as jnp

from cpq_acme import core
from cpq_acme.learning import bcq
from cpq_acme import types
from cpq_acme.agents.bear_lag import config as bear_config
from cpq_acme.agents.bear_lag import learning
from cpq_acme.agents.bear_lag import networks as bear_networks


class BEARLagBuilder(core.OfflineBuilder):
  """Makes BEAR-L's networks, learner and evaluation policy."""

  # Like CPQ, BEAR-L learns from the whole mixed dataset (the paper's baseline setting).
  data_selection = 'all'

  def __init__(self, config: bear_config.BEARLagConfig, observation_size: int,
               action_size: int):
    super().__init__(config, observation_size, action_size)
    self.networks = bear_networks.make_networks(action_size, config)

  def make_learner(self, iterator: Iterator[types.Transition], key) -> learning.BEARLagLearner:
    return learning.BEARLagLearner(self.networks, self.config, iterator,
                                   self.observation_size, self.action_size, key)

  def make_evaluation_policy(self):
    """policy(params, key, obs [B, O]) -> actions [B, A], params = get_variables(['policy'])[0].

    BEAR's select_action: `num_eval_samples` actor samples per state, the one maximising
    min_k Q_r,k - lambda max_k Q_c,k.
    """
    networks, config = self.networks, self.config

    def policy(params, key, obs):
      dist = networks.policy.apply(params['policy'], obs)
      actions, _ = learning.sample_actions(dist, key, config.num_eval_samples)   # [n, B, A]
      qr = jnp.min(networks.reward_critic.apply(params['reward_critic'], obs, actions), axis=0)
      qc = jnp.max(networks.cost_critic.apply(params['cost_critic'], obs, actions), axis=0)
      return bcq.take_actions(actions, bcq.argmax_index(qr - params['multiplier'] * qc))

    return policy
