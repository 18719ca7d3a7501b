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
  5. Polyak updates of the Q targets;
  6. with `switch_critic='head_fqe'` only: one FQE update of every head acting alone
     (`cpq_acme.learning.fqe`; its targets bootstrap with the head's own action at s',
     taken from the heads after step 4), which the switch then reads.
No randomness is needed once the batches are drawn, so the state holds no PRNG key. The
cost threshold plays no part: one training serves every threshold (`CAPSBuilder`'s
evaluation policy takes it). After the scan, a few figures of the last batch are read
from the new state (each head's Q values and distance to the data's actions), which
costs one forward pass a call.
"""

from typing import Iterator, NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax

from cpq_acme.learning import critics
from cpq_acme.learning import fqe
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


# The heads' evaluations' figure (`switch_critic='head_fqe'`).
HEAD_FQE_METRICS = ('head_fqe_loss',)


def head_metric_names(num_heads: int, head_fqe: bool = False):
  """The per-head figures of a call: Q_r and Q_c of head k's action by the in-sample
  critics, its squared distance to the data's action (mean over action dimensions) and,
  with `head_fqe`, Q_r and Q_c of head k's action by head k's own evaluation."""
  names = ('q_reward', 'q_cost', 'mse') + (('fqe_reward', 'fqe_cost') if head_fqe else ())
  return tuple(f'head_{k}_{name}' for k in range(num_heads) for name in names)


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
  # The K heads' evaluations, stacked on a leading axis (`switch_critic='head_fqe'`).
  head_fqe: Optional[fqe.FQEState] = None


def _optimizers(config: caps_config.CAPSConfig) -> learning_utils.Optimizers:
  rate = config.actor_learning_rate
  if config.actor_decay_steps > 0:  # CAPS' code: CosineAnnealingLR over max_steps.
    rate = optax.cosine_decay_schedule(rate, config.actor_decay_steps)
  return learning_utils.adam_optimizers(actor=rate, critic=config.critic_learning_rate,
                                        value=config.value_learning_rate)


def _fqe_optimizer(config: caps_config.CAPSConfig) -> optax.GradientTransformation:
  return optax.adam(config.fqe_learning_rate)


def make_head_evaluation(networks: caps_networks.CAPSNetworks,
                         config: caps_config.CAPSConfig):
  """The pure FQE update of every head acting alone (module docstring's step 6):
  (head_fqe [K-stacked FQEState], actor params, batch) -> (head_fqe, metrics). Head k's
  policy is its mean action clipped to [-1, 1], as the switch acts; all K heads' actions
  at [s; s'] come from one pass of the actor, and the K updates run as one vmap."""
  update = fqe.make_update_step(networks.head_fqe, lambda actions, key, obs: actions,
                                _fqe_optimizer(config), config.discount, config.fqe_tau,
                                estimate_rate=0.01)

  def evaluate(head_fqe: fqe.FQEState, policy_params, batch: types.Transition):
    both = jnp.concatenate([batch.observation, batch.next_observation], axis=0)
    actions = jnp.clip(networks.head_actions(policy_params, both), -1.0, 1.0)  # [K, 2B, A]
    head_fqe, metrics = jax.vmap(update, in_axes=(0, 0, None, None))(head_fqe, actions,
                                                                       batch, None)
    return head_fqe, {'head_fqe_loss': jnp.mean(metrics['fqe_loss'])}

  return evaluate


def make_update_step(networks: caps_networks.CAPSNetworks, config: caps_config.CAPSConfig):
  """The pure CAPS update (module docstring's steps 1-6)."""
  opts = _optimizers(config)
  gamma = config.discount
  head_evaluation = (make_head_evaluation(networks, config)
                     if networks.head_fqe is not None else None)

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
    # 6. The heads' own evaluations, of the heads as they now are (step 5 reads none of it).
    head_fqe, fqe_metrics = state.head_fqe, {}
    if head_evaluation is not None:
      head_fqe, fqe_metrics = head_evaluation(state.head_fqe, policy_params, batch)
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
        steps=state.steps + 1, head_fqe=head_fqe)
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
        **fqe_metrics,
    }
    return new_state, metrics

  return update_step


def make_head_figures(networks: caps_networks.CAPSNetworks, config: caps_config.CAPSConfig):
  """(state, batch) -> {head_k_q_reward, head_k_q_cost, head_k_mse}: each head's action at
  the batch's states scored by the online critics (min over reward critics, max over cost
  critics, as the switch reads them), its distance to the batch's actions and, with the
  heads' evaluations, {head_k_fqe_reward, head_k_fqe_cost}: head k's clipped action scored
  by its own evaluation."""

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
    if networks.head_fqe is not None:
      values = head_fqe_values(networks, state.head_fqe.params, jnp.clip(actions, -1.0, 1.0),
                               obs)   # [K, 2, B]
      for k in range(config.num_heads):
        out[f'head_{k}_fqe_reward'] = jnp.mean(values[k, 0])
        out[f'head_{k}_fqe_cost'] = jnp.mean(values[k, 1])
    return out

  return figures


def head_fqe_values(networks: caps_networks.CAPSNetworks, head_fqe_params, actions, obs):
  """[K, 2, B]: head k's action `actions[k]` [B, A] at `obs` [B, O] scored by head k's own
  evaluation (member 0 the reward, 1 the cost); `head_fqe_params` K-stacked. jax-traceable."""
  return jax.vmap(lambda p, a: networks.head_fqe.apply(p, obs, a))(head_fqe_params, actions)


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
  head_fqe = None
  if networks.head_fqe is not None:
    # A key of its own, so that the other parameters are those of an in-sample run.
    keys = jax.random.split(jax.random.fold_in(key, 1), config.num_heads)
    head_fqe = jax.vmap(lambda k: fqe.init(networks.head_fqe, _fqe_optimizer(config),
                                           observation_size, action_size, k))(keys)
  return TrainingState(
      policy_params=policy, reward_params=reward, reward_target=reward, cost_params=cost,
      cost_target=cost, reward_value_params=reward_value, cost_value_params=cost_value,
      policy_opt=opts.actor.init(policy), reward_opt=opts.critic.init(reward),
      cost_opt=opts.critic.init(cost), reward_value_opt=opts.value.init(reward_value),
      cost_value_opt=opts.value.init(cost_value), steps=jnp.zeros((), jnp.int32),
      head_fqe=head_fqe)


class CAPSLearner(learning_utils.ScannedLearner):
  """Pulls batches of `updates_per_call * batch_size` transitions, runs them in one call.

  Variables: 'policy' is what the evaluation policy reads, {'actor', 'reward_critic',
  'cost_critic'} (the switch scores the heads with the online critics, as CAPS' code), and
  'head_fqe' (the heads' evaluations' parameters, K-stacked) where the config has them;
  'actor', 'reward_critic', 'cost_critic', 'reward_value', 'cost_value' (and 'head_fqe')
  each alone.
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
    variables = {
        'policy': lambda: {'actor': state.policy_params, 'reward_critic': state.reward_params,
                           'cost_critic': state.cost_params,
                           **({'head_fqe': state.head_fqe.params}
                              if state.head_fqe is not None else {})},
        'actor': lambda: state.policy_params,
        'reward_critic': lambda: state.reward_params,
        'cost_critic': lambda: state.cost_params,
        'reward_value': lambda: state.reward_value_params,
        'cost_value': lambda: state.cost_value_params,
    }
    if state.head_fqe is not None:
      variables['head_fqe'] = lambda: state.head_fqe.params
    return variables
