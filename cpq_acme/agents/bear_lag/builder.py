"""Builds BEAR-Lagrangian's learner and evaluation policy (the offline builder shape).

`BEARLagBuilder(config, observation_size, action_size)`, `iterator_batch_size`,
`make_learner(iterator, key)`, `make_evaluation_policy()` and `data_selection`, as
every offline agent's builder (see `agents/cpq/builder.py`).
"""

from typing import Iterator

import jax.numpy as jnp

from cpq_acme.learning import bcq
from cpq_acme import types
from cpq_acme.agents.bear_lag import config as bear_config
from cpq_acme.agents.bear_lag import learning
from cpq_acme.agents.bear_lag import networks as bear_networks


class BEARLagBuilder:
  """Makes BEAR-L's networks, learner and evaluation policy."""

  # Like CPQ, BEAR-L learns from the whole mixed dataset (the paper's baseline setting).
  data_selection = 'all'

  def __init__(self, config: bear_config.BEARLagConfig, observation_size: int,
               action_size: int):
    self.config = config
    self.observation_size = observation_size
    self.action_size = action_size
    self.networks = bear_networks.make_networks(action_size, config)

  @property
  def iterator_batch_size(self) -> int:
    """Transitions the learner takes from its iterator per `step()`."""
    return self.config.batch_size * self.config.updates_per_call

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
