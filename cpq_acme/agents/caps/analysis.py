"""What the analyses of a saved run need of CAPS, reached through `registry.analysis_hooks`.

`cpq_acme.analyses.caps_heads` asks whether the cheapest head fits l (CAPS' Assumption 1)
and why a head clones what it does; the CAPS-specific parts are here: a policy that is one
head alone, and the heads' regression weights at given transitions. Each function is
jax-traceable where it says so.
"""

import dataclasses

import jax.numpy as jnp

from cpq_acme.learning import critics
from cpq_acme.agents.caps import builder
from cpq_acme.agents.caps import losses


def num_heads(config) -> int:
  return config.num_heads


def head_policy(networks, head: int):
  """A plain policy (params, key, obs [B, O]) -> actions [B, A]: head `head`'s mean action,
  clipped to [-1, 1] as the switch clips its choice; params are the learner's 'policy'
  variables. jax-traceable."""

  def policy(params, key, obs):
    del key
    return jnp.clip(networks.head_actions(params['actor'], obs)[head], -1.0, 1.0)

  return policy


def own_scores(builder_):
  """The scores the run's switch reads (`builder.default_scores`: the in-sample critics,
  or each head's evaluation for a `switch_critic='head_fqe'` run)."""
  return builder.default_scores(builder_.networks, builder_.config)


def head_values(networks, params, obs):
  """([K, B] Q_r, [K, B] Q_c) of each head's action at `obs`, as the switch scores them
  (min over the reward critics, max over the cost critics). jax-traceable."""
  _, q_reward, q_cost = builder.critic_scores(networks)(params, obs)
  return q_reward, q_cost


def data_weights(config, networks, variables, obs, action):
  """{'weights': [K, B], 'adv_reward': [B], 'adv_cost': [B]}: every head's regression weight
  a_k min(exp(beta A_r), M) + b_k min(exp(cost_beta (-A_c)), M) on the transitions (obs,
  action), with the advantages the update forms (`learning.make_update_step`). `variables`
  is {'reward_critic', 'cost_critic', 'reward_value', 'cost_value'}: the online critics
  stand in for the targets (a Polyak average of them, tau = 0.005). jax-traceable."""
  q_reward = critics.ensemble_min(networks.reward_critic.apply(variables['reward_critic'], obs,
                                                               action))
  q_cost = critics.ensemble_max(networks.cost_critic.apply(variables['cost_critic'], obs,
                                                           action))
  adv_reward = q_reward - networks.reward_value.apply(variables['reward_value'], obs)
  adv_cost = q_cost - networks.cost_value.apply(variables['cost_value'], obs)
  w_reward, w_cost = losses.advantage_weights(adv_reward, adv_cost, config.beta,
                                              config.cost_beta, config.max_weight)
  return {'weights': losses.head_weights(w_reward, w_cost, config.num_heads),
          'adv_reward': adv_reward, 'adv_cost': adv_cost}


def fqe_scores(networks, fqe_network):
  """Scores for `builder.switch_policy` from a fitted evaluation of each head made after
  training (`builder.head_fqe_scores` with `fqe_network`, `cpq_acme.learning.fqe`'s):
  params {'actor': the learner's actor, 'fqe': the K heads' FQE parameters stacked on a
  leading axis}. jax-traceable."""
  score = builder.head_fqe_scores(dataclasses.replace(networks, head_fqe=fqe_network))
  return lambda params, obs: score({'actor': params['actor'], 'head_fqe': params['fqe']}, obs)


def switch_policy(builder_, cost_threshold, score=None):
  """CAPS' switch at l = `cost_threshold` scoring the heads with `score` (default: its own
  critics)."""
  return builder.switch_policy(builder_.networks, builder_.config, cost_threshold, score)
