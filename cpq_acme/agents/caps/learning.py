"""The CAPS learner: IQL for the reward and for the cost, and K heads by weighted regression.

Everything is learned in-sample (no action of the actor is ever scored in training), so
one pure `update_step(state, batch) -> (state, metrics)` is the whole algorithm; it runs
`updates_per_call` times in one jitted `lax.scan`. One update, in CAPS' code's order
(`CapsIQLTrainer.train_one_step`):
  1. V_r(s') and V_c(s') for the TD targets, before the values move;
  2. V_r towards the upper expectile of min_i Q'_r,i(s, a), V_c towards the lower expectile
     of max_i Q'_c,i(s, a) (the target critics, at the data's actions); the advantages
     A_r = Q'_r - V_r and A_c = Q'_c - V_c are taken at the values before their step;
  3. every Q_r,i towards r + gamma d V_r(s'), every Q_c,i towards c + gamma d V_c(s');
  4. the K heads by advantage-weighted regression: head k's weight is a_k min(exp(beta
     A_r), M) + b_k min(exp(cost_beta (-A_c)), M) (`losses.head_coefficients`);
  5. Polyak updates of the Q targets.
No randomness is needed once the batches are drawn, so the state holds no PRNG key. The
cost threshold plays no part: one training serves every threshold (`CAPSBuilder`'s
evaluation policy takes it). After the scan, a few figures of the last batch are read
from the new state (each head's Q values and distance to the data's actions), which
costs one forward pass a call.
"""

from typing import Iterator, NamedTuple

import jax
import jax.numpy as jnp
import optax

from cpq_acme.learning import critics
from cpq_acme.learning import learning_utils
from cpq_acme.learning import networks as core_networks
from cpq_acme import types
from cpq_acme.agents.caps import config as caps_config
from cpq_acme.agents.caps import losses
from cpq_acme.agents.caps import networks as caps_networks

STEP_METRICS = ('reward_value_loss', 'cost_value_loss', 'reward_critic_loss',
                'cost_critic_loss', 'actor_loss', 'v_reward', 'v_cost', 'q_reward_data',
                'q_cost_data', 'adv_reward', 'adv_cost', 'weight_reward', 'weight_cost',
                'weight_clipped', 'policy_std')


def head_metric_names(num_heads: int):
  """The per-head figures of a call: Q_r and Q_c of head k's action, its squared distance
  to the data's action (mean over action dimensions)."""
  return tuple(f'head_{k}_{name}' for k in range(num_heads)
               for name in ('q_reward', 'q_cost', 'mse'))


class TrainingState(NamedTuple):
  policy_params: types.Params
  reward_params: types.Params
  reward_target: types.Params
  cost_params: types.Params
  cost_target: types.Params
  reward_value_params: types.Params
  cost_value_params: types.Params
  policy_opt: optax.OptState
  reward_opt: optax.OptState
  cost_opt: optax.OptState
  reward_value_opt: optax.OptState
  cost_value_opt: optax.OptState
  steps: jnp.ndarray


def _optimizers(config: caps_config.CAPSConfig) -> learning_utils.Optimizers:
  rate = config.actor_learning_rate
  if config.actor_decay_steps > 0:  # CAPS' code: CosineAnnealingLR over max_steps.
    rate = optax.cosine_decay_schedule(rate, config.actor_decay_steps)
  return learning_utils.adam_optimizers(actor=rate, critic=config.critic_learning_rate,
                                        value=config.value_learning_rate)


def make_update_step(networks: caps_networks.CAPSNetworks, config: caps_config.CAPSConfig):
  """The pure CAPS update (module docstring's steps 1-5)."""
  opts = _optimizers(config)
  gamma = config.discount

  def value_step(value_net, params, opt_state, obs, q, loss_fn, expectile):
    def loss(p):
      v = value_net.apply(p, obs)
      return loss_fn(v, q, expectile), v

    params, opt_state, (value_loss, v) = learning_utils.gradient_step(
        loss, params, opt_state, opts.value, has_aux=True)
    return params, opt_state, value_loss, v

  def update_step(state: TrainingState, batch: types.Transition):
    obs, action = batch.observation, batch.action
    # 1. The values at s' for the Q targets, before the values' step (CAPS' order).
    next_v_reward = networks.reward_value.apply(state.reward_value_params,
                                                batch.next_observation)
    next_v_cost = networks.cost_value.apply(state.cost_value_params, batch.next_observation)
    # 2. The values, towards expectiles of the target critics at the data's actions.
    q_reward = critics.ensemble_min(networks.reward_critic.apply(state.reward_target, obs,
                                                                 action))
    q_cost = critics.ensemble_max(networks.cost_critic.apply(state.cost_target, obs, action))
    reward_value, reward_value_opt, reward_value_loss, v_reward = value_step(
        networks.reward_value, state.reward_value_params, state.reward_value_opt, obs,
        q_reward, losses.reward_value_loss, config.reward_expectile)
    cost_value, cost_value_opt, cost_value_loss, v_cost = value_step(
        networks.cost_value, state.cost_value_params, state.cost_value_opt, obs, q_cost,
        losses.cost_value_loss, config.cost_expectile)
    adv_reward = q_reward - v_reward
    adv_cost = q_cost - v_cost
    # 3. The Q critics, towards in-sample TD targets through the values.
    y_reward = critics.td_target(batch.reward, batch.discount, gamma, next_v_reward)
    y_cost = critics.td_target(batch.cost, batch.discount, gamma, next_v_cost)
    reward_params, reward_opt, reward_critic_loss = critics.regression_step(
        networks.reward_critic, state.reward_params, state.reward_opt, opts.critic, obs,
        action, y_reward)
    cost_params, cost_opt, cost_critic_loss = critics.regression_step(
        networks.cost_critic, state.cost_params, state.cost_opt, opts.critic, obs, action,
        y_cost)
    # 4. The heads, by weighted regression on the data's actions.
    w_reward, w_cost = losses.advantage_weights(adv_reward, adv_cost, config.beta,
                                                config.cost_beta, config.max_weight)
    weights = losses.head_weights(w_reward, w_cost, config.num_heads)

    def actor_loss_fn(p):
      heads = networks.policy.apply(p, obs)
      return losses.actor_loss(losses.gaussian_nll(heads.mean, heads.log_std, action),
                               weights), heads.log_std

    policy_params, policy_opt, (actor_loss, log_std) = learning_utils.gradient_step(
        actor_loss_fn, state.policy_params, state.policy_opt, opts.actor, has_aux=True)
    # 5. The targets.
    new_state = TrainingState(
        policy_params=policy_params,
        reward_params=reward_params,
        reward_target=core_networks.soft_update(state.reward_target, reward_params, config.tau),
        cost_params=cost_params,
        cost_target=core_networks.soft_update(state.cost_target, cost_params, config.tau),
        reward_value_params=reward_value, cost_value_params=cost_value,
        policy_opt=policy_opt, reward_opt=reward_opt, cost_opt=cost_opt,
        reward_value_opt=reward_value_opt, cost_value_opt=cost_value_opt,
        steps=state.steps + 1)
    clip = config.max_weight * (1.0 - 1e-6)
    metrics = {
        'reward_value_loss': reward_value_loss, 'cost_value_loss': cost_value_loss,
        'reward_critic_loss': reward_critic_loss, 'cost_critic_loss': cost_critic_loss,
        'actor_loss': actor_loss, 'v_reward': jnp.mean(v_reward), 'v_cost': jnp.mean(v_cost),
        'q_reward_data': jnp.mean(q_reward), 'q_cost_data': jnp.mean(q_cost),
        'adv_reward': jnp.mean(adv_reward), 'adv_cost': jnp.mean(adv_cost),
        'weight_reward': jnp.mean(w_reward), 'weight_cost': jnp.mean(w_cost),
        'weight_clipped': jnp.mean(jnp.maximum(w_reward, w_cost) >= clip),
        'policy_std': jnp.mean(jnp.exp(log_std)),
    }
    return new_state, metrics

  return update_step


def make_head_figures(networks: caps_networks.CAPSNetworks, config: caps_config.CAPSConfig):
  """(state, batch) -> {head_k_q_reward, head_k_q_cost, head_k_mse}: each head's action at
  the batch's states scored by the online critics (min over reward critics, max over cost
  critics, as the switch reads them), and its distance to the batch's actions."""

  def figures(state: TrainingState, batch: types.Transition):
    obs = batch.observation
    actions = networks.head_actions(state.policy_params, obs)   # [K, B, A]
    q_reward = critics.ensemble_min(networks.reward_critic.apply(state.reward_params, obs,
                                                                 actions))
    q_cost = critics.ensemble_max(networks.cost_critic.apply(state.cost_params, obs, actions))
    mse = jnp.mean(jnp.square(actions - batch.action[None]), axis=(1, 2))
    out = {}
    for k in range(config.num_heads):
      out[f'head_{k}_q_reward'] = jnp.mean(q_reward[k])
      out[f'head_{k}_q_cost'] = jnp.mean(q_cost[k])
      out[f'head_{k}_mse'] = mse[k]
    return out

  return figures


def make_call(networks: caps_networks.CAPSNetworks, config: caps_config.CAPSConfig):
  """jit(state, batches [U, B, ...]) -> (state, metrics): the scanned updates, then the
  head figures of the last batch at the new state."""
  update_step = make_update_step(networks, config)
  head_figures = make_head_figures(networks, config)

  def run(state, batches):
    state, metrics = jax.lax.scan(update_step, state, batches)
    metrics = jax.tree_util.tree_map(lambda m: m[-1], metrics)
    last = jax.tree_util.tree_map(lambda x: x[-1], batches)
    return state, {**metrics, **head_figures(state, last)}

  return jax.jit(run)


def init_state(networks: caps_networks.CAPSNetworks, config: caps_config.CAPSConfig,
               observation_size: int, action_size: int, key) -> TrainingState:
  """Fresh parameters (each target a copy of its critic) and optimiser states."""
  opts = _optimizers(config)
  obs_only = lambda net: (lambda k, obs, act: net.init(k, obs))
  (policy, reward, cost, reward_value, cost_value), _ = learning_utils.init_params(
      key, observation_size, action_size, obs_only(networks.policy), networks.reward_critic.init,
      networks.cost_critic.init, obs_only(networks.reward_value), obs_only(networks.cost_value))
  return TrainingState(
      policy_params=policy, reward_params=reward, reward_target=reward, cost_params=cost,
      cost_target=cost, reward_value_params=reward_value, cost_value_params=cost_value,
      policy_opt=opts.actor.init(policy), reward_opt=opts.critic.init(reward),
      cost_opt=opts.critic.init(cost), reward_value_opt=opts.value.init(reward_value),
      cost_value_opt=opts.value.init(cost_value), steps=jnp.zeros((), jnp.int32))


class CAPSLearner(learning_utils.ScannedLearner):
  """Pulls batches of `updates_per_call * batch_size` transitions, runs them in one call.

  Variables: 'policy' is what the evaluation policy reads, {'actor', 'reward_critic',
  'cost_critic'} (the switch scores the heads with the online critics, as CAPS' code);
  'actor', 'reward_critic', 'cost_critic', 'reward_value' and 'cost_value' each alone.
  """

  def __init__(self, networks: caps_networks.CAPSNetworks, config: caps_config.CAPSConfig,
               iterator: Iterator[types.Transition], observation_size: int,
               action_size: int, key):
    self._config = config
    state = learning_utils.jit_init_state(init_state, networks, config, observation_size,
                                          action_size, key)
    super().__init__(iterator, config.updates_per_call, make_call(networks, config), state)

  def _variables(self):
    state = self._state
    return {
        'policy': lambda: {'actor': state.policy_params, 'reward_critic': state.reward_params,
                           'cost_critic': state.cost_params},
        'actor': lambda: state.policy_params,
        'reward_critic': lambda: state.reward_params,
        'cost_critic': lambda: state.cost_params,
        'reward_value': lambda: state.reward_value_params,
        'cost_value': lambda: state.cost_value_params,
    }
