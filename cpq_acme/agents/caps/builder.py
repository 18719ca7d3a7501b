"""Builds CAPS' learner and its switching evaluation policy (the offline builder shape:
`Builder(config, observation_size, action_size)`, `iterator_batch_size`,
`make_learner(iterator, key)`, `make_evaluation_policy()`, `data_selection`)."""

from typing import Iterator, NamedTuple, Optional

import jax
import jax.numpy as jnp

from cpq_acme import core
from cpq_acme import types
from cpq_acme.acting import policies
from cpq_acme.learning import critics
from cpq_acme.agents.caps import config as caps_config
from cpq_acme.agents.caps import learning
from cpq_acme.agents.caps import losses
from cpq_acme.agents.caps import networks as caps_networks


class SwitchState(NamedTuple):
  """The switch's per-episode state, one row an environment.

  Attributes:
    limit: [B] l, the episode's limit on its discounted cost.
    discounted_cost: [B] D_t = sum_{k<t} gamma^k c_k, the discounted cost so far.
    scale: [B] gamma^t.
    cost: [B] C_t = sum_{k<t} c_k, the undiscounted cost so far.
    steps: [B] t, the steps taken.
    head_steps: [B, K] how many steps each head acted.
    fallback_steps: [B] the steps at which no head fitted the budget.
  """
  limit: jnp.ndarray
  discounted_cost: jnp.ndarray
  scale: jnp.ndarray
  cost: jnp.ndarray
  steps: jnp.ndarray
  head_steps: jnp.ndarray
  fallback_steps: jnp.ndarray


def critic_scores(networks: caps_networks.CAPSNetworks):
  """CAPS' scores of the heads: score(params, obs [B, O]) -> (actions [K, B, A], Q_r [K, B],
  Q_c [K, B]), each head's action scored by the online critics (Q_r: min over the reward
  critics; Q_c: max over the cost critics), params the learner's 'policy' variables
  {'actor', 'reward_critic', 'cost_critic'}."""

  def score(params, obs):
    actions = networks.head_actions(params['actor'], obs)   # [K, B, A]
    q_reward = critics.ensemble_min(networks.reward_critic.apply(params['reward_critic'], obs,
                                                                 actions))
    q_cost = critics.ensemble_max(networks.cost_critic.apply(params['cost_critic'], obs,
                                                             actions))
    return actions, q_reward, q_cost

  return score


def head_fqe_scores(networks: caps_networks.CAPSNetworks):
  """Scores from each head's own evaluation (`switch_critic='head_fqe'`): score(params, obs)
  -> (actions [K, B, A], Q_r [K, B], Q_c [K, B]) with head k's clipped action scored by
  head k's FQE network: the value of taking a_k and then following head k, where the
  in-sample critics give a_k followed by the data's best (cheapest) actions. params:
  {'actor', 'head_fqe': the K heads' evaluations' parameters stacked on a leading axis}
  (the learner's 'policy' variables of a 'head_fqe' run)."""

  def score(params, obs):
    actions = networks.head_actions(params['actor'], obs)   # [K, B, A]
    values = learning.head_fqe_values(networks, params['head_fqe'],
                                      jnp.clip(actions, -1.0, 1.0), obs)   # [K, 2, B]
    return actions, values[:, 0], values[:, 1]

  return score


def default_scores(networks: caps_networks.CAPSNetworks, config: caps_config.CAPSConfig):
  """The scores `config.switch_critic` names: `critic_scores` or `head_fqe_scores`."""
  if config.switch_critic == 'head_fqe':
    return head_fqe_scores(networks)
  return critic_scores(networks)


def switch_policy(networks: caps_networks.CAPSNetworks, config: caps_config.CAPSConfig,
                  cost_threshold: float, score=None) -> policies.StatefulPolicy:
  """CAPS' test-time policy at threshold l = `cost_threshold` (a StatefulPolicy).

  At every step it scores the K heads' actions (`score`, default `default_scores`: CAPS'
  critics, or each head's evaluation with `switch_critic='head_fqe'`) and acts with
  `losses.switch`'s head for the budget left (`config.budget_rule`);
  `observe` adds each step's cost to the state. Its parameters are what `score` reads (the
  learner's 'policy' variables by default). Per-episode figures: `caps_head_<k>_share` (the
  share of the episode's steps head k acted) and `caps_fallback_share` (the share at which
  none fitted).

  The discount of the accumulated cost is `config.discount`; the environment's discount
  is not folded in (dm_control's stays 1 until the time limit, and an episode that
  terminates has no step left to budget).
  """
  gamma = config.discount
  num_heads = config.num_heads
  score = score or default_scores(networks, config)
  limit = float(cost_threshold)
  length = config.episode_length
  # l as an undiscounted episode limit, spent at a constant rate over T steps.
  undiscounted = length * (1.0 - gamma) / (1.0 - gamma**length)

  def budget(state: SwitchState) -> jnp.ndarray:
    if config.budget_rule == 'discounted':
      return losses.discounted_budget(state.limit, state.discounted_cost, state.scale)
    return losses.undiscounted_budget(state.limit * undiscounted, state.cost, state.steps,
                                      gamma, length)

  def init(params, key, num_envs):
    del params, key
    zeros = jnp.zeros((num_envs,), jnp.float32)
    count = jnp.zeros((num_envs,), jnp.int32)
    return SwitchState(limit=zeros + limit, discounted_cost=zeros, scale=zeros + 1.0,
                       cost=zeros, steps=count,
                       head_steps=jnp.zeros((num_envs, num_heads), jnp.int32),
                       fallback_steps=count)

  def act(params, state: SwitchState, key, obs):
    del key
    actions, q_reward, q_cost = score(params, obs)
    head, fits = losses.switch(q_reward, q_cost, budget(state))
    chosen = jnp.take_along_axis(actions, head[None, :, None], axis=0)[0]
    state = state._replace(
        head_steps=state.head_steps + jax.nn.one_hot(head, num_heads, dtype=jnp.int32),
        fallback_steps=state.fallback_steps + (~fits).astype(jnp.int32))
    return jnp.clip(chosen, -1.0, 1.0), state

  def observe(state: SwitchState, reward, cost, discount):
    del reward, discount
    cost = jnp.asarray(cost, jnp.float32)
    return state._replace(discounted_cost=state.discounted_cost + state.scale * cost,
                          scale=state.scale * gamma, cost=state.cost + cost,
                          steps=state.steps + 1)

  def figures(state: SwitchState):
    steps = jnp.maximum(state.steps, 1).astype(jnp.float32)
    out = {f'caps_head_{k}_share': state.head_steps[:, k] / steps for k in range(num_heads)}
    out['caps_fallback_share'] = state.fallback_steps / steps
    return out

  return policies.StatefulPolicy(init=init, act=act, observe=observe, figures=figures)


class CAPSBuilder(core.OfflineBuilder):
  """Makes CAPS' networks, learner and switching evaluation policy."""

  # CAPS learns from the whole dataset (both behaviours): its heads need both the
  # rewarding and the cheap actions.
  data_selection = 'all'

  def __init__(self, config: caps_config.CAPSConfig, observation_size: int, action_size: int):
    super().__init__(config, observation_size, action_size)
    self.networks = caps_networks.make_networks(action_size, config)

  def make_learner(self, iterator: Optional[Iterator[types.Transition]], key,
                   **learner_kwargs) -> learning.CAPSLearner:
    if learner_kwargs:
      raise TypeError(f'the CAPS learner takes no {sorted(learner_kwargs)}')
    return learning.CAPSLearner(self.networks, self.config, iterator, self.observation_size,
                                self.action_size, key)

  def make_evaluation_policy(self, cost_threshold: Optional[float] = None
                             ) -> policies.StatefulPolicy:
    """The switch at threshold l = `cost_threshold` (default: the config's); one trained
    learner serves any l (`switch_policy`)."""
    return switch_policy(self.networks, self.config, self.config.limit(cost_threshold))
