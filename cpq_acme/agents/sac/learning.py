"""The SAC / SAC-Lagrangian learner: one jitted call runs `updates_per_call` updates."""

from typing import Iterator, NamedTuple

import jax
import jax.numpy as jnp
import optax

from cpq_acme.learning import critics
from cpq_acme.learning import lagrange
from cpq_acme.learning import learning_utils
from cpq_acme.learning import networks as core_networks
from cpq_acme import types
from cpq_acme.agents.sac import config as sac_config
from cpq_acme.agents.sac import losses


class TrainingState(NamedTuple):
  policy_params: types.Params
  reward_params: types.Params
  reward_target: types.Params
  cost_params: types.Params
  cost_target: types.Params
  log_alpha: jnp.ndarray
  policy_opt: optax.OptState
  reward_opt: optax.OptState
  cost_opt: optax.OptState
  alpha_opt: optax.OptState
  lagrange: lagrange.LagrangeState
  key: types.PRNGKey
  steps: jnp.ndarray


def _optimizers(config: sac_config.SACConfig) -> learning_utils.Optimizers:
  return learning_utils.adam_optimizers(actor=config.actor_learning_rate,
                                        critic=config.critic_learning_rate,
                                        temperature=config.alpha_learning_rate)


def make_update_step(networks: core_networks.ActorCriticNetworks, config: sac_config.SACConfig,
                     action_size: int):
  """The pure `update_step(state, batch) -> (state, metrics)` of one SAC update."""
  opts = _optimizers(config)
  target_entropy = (-float(action_size) if config.target_entropy is None
                    else config.target_entropy)
  gamma = config.discount

  def sample(policy_params, obs, key):
    return core_networks.tanh_gaussian_sample(networks.policy.apply(policy_params, obs), key)

  def update_step(state: TrainingState, batch: types.Transition):
    key, k_next, k_actor = jax.random.split(state.key, 3)
    alpha = jnp.exp(state.log_alpha)
    next_action, next_log_prob = sample(state.policy_params, batch.next_observation, k_next)

    # Reward critics: soft clipped double-Q target.
    next_qr = networks.reward_critic.apply(state.reward_target, batch.next_observation, next_action)
    reward = batch.reward
    if config.cost_penalty:  # A fixed price on cost, reached over cost_penalty_steps updates.
      ramp = (jnp.minimum(state.steps / config.cost_penalty_steps, 1.0)
              if config.cost_penalty_steps else 1.0)
      reward = reward - config.cost_penalty * ramp * batch.cost
    y_r = critics.td_target(reward, batch.discount, gamma,
                            critics.ensemble_min(next_qr) - alpha * next_log_prob)
    reward_params, reward_opt, reward_loss = critics.regression_step(
        networks.reward_critic, state.reward_params, state.reward_opt, opts.critic,
        batch.observation, batch.action, y_r)

    # Cost critics (constrained only): policy evaluation of the cost, pessimistic max.
    if config.constrained:
      next_qc = networks.cost_critic.apply(state.cost_target, batch.next_observation, next_action)
      y_c = critics.td_target(batch.cost, batch.discount, gamma, critics.ensemble_max(next_qc))
      cost_params, cost_opt, cost_loss = critics.regression_step(
          networks.cost_critic, state.cost_params, state.cost_opt, opts.critic,
          batch.observation, batch.action, y_c)
    else:
      cost_loss, cost_params, cost_opt = jnp.zeros(()), state.cost_params, state.cost_opt
    lam = lagrange.value(state.lagrange, config.lagrange) if config.constrained else 0.0

    # Actor.
    def actor_objective(policy_params):
      action, log_prob = sample(policy_params, batch.observation, k_actor)
      qr = critics.ensemble_min(networks.reward_critic.apply(reward_params, batch.observation, action))
      if config.constrained:
        qc = critics.ensemble_max(networks.cost_critic.apply(cost_params, batch.observation, action))
      else:
        qc = jnp.zeros_like(qr)
      loss = losses.actor_loss(log_prob, qr, qc, alpha, lam)
      return loss, (log_prob, qc)

    policy_params, policy_opt_state, (actor_loss, (log_prob, qc_pi)) = (
        learning_utils.gradient_step(actor_objective, state.policy_params, state.policy_opt,
                                     opts.actor, has_aux=True))

    # Temperature.
    log_alpha, alpha_opt_state, alpha_loss = learning_utils.gradient_step(
        losses.temperature_loss, state.log_alpha, state.alpha_opt, opts.temperature, log_prob,
        target_entropy)

    # Cost multiplier: grows while E[Q_c(s, pi(s))] exceeds the limit.
    if config.constrained:
      violation = jnp.mean(qc_pi) - config.cost_limit
      lagrange_state = lagrange.update(state.lagrange, violation, config.lagrange)
    else:
      violation, lagrange_state = jnp.zeros(()), state.lagrange

    new_state = TrainingState(
        policy_params=policy_params,
        reward_params=reward_params,
        reward_target=core_networks.soft_update(state.reward_target, reward_params, config.tau),
        cost_params=cost_params,
        cost_target=core_networks.soft_update(state.cost_target, cost_params, config.tau),
        log_alpha=log_alpha, policy_opt=policy_opt_state, reward_opt=reward_opt,
        cost_opt=cost_opt, alpha_opt=alpha_opt_state, lagrange=lagrange_state,
        key=key, steps=state.steps + 1)
    metrics = {
        'reward_critic_loss': reward_loss, 'cost_critic_loss': cost_loss,
        'actor_loss': actor_loss, 'alpha_loss': alpha_loss, 'alpha': alpha,
        'entropy': -jnp.mean(log_prob), 'q_cost_policy': jnp.mean(qc_pi),
        'cost_violation': violation,
        'lagrange_multiplier': (lagrange.value(lagrange_state, config.lagrange)
                                if config.constrained else jnp.zeros(())),
    }
    return new_state, metrics

  return update_step


_copy = learning_utils.copy_tree  # Targets start as copies (own buffers) of the online params.


def init_state(networks: core_networks.ActorCriticNetworks, config: sac_config.SACConfig,
               observation_size: int, action_size: int, key) -> TrainingState:
  """Fresh parameters, optimiser states, temperature and multiplier."""
  opts = _optimizers(config)
  (policy_params, reward_params, cost_params), key = learning_utils.init_params(
      key, observation_size, action_size, lambda k, obs, _: networks.policy.init(k, obs),
      networks.reward_critic.init, networks.cost_critic.init)
  log_alpha = jnp.log(jnp.asarray(config.init_alpha, jnp.float32))
  return TrainingState(
      policy_params=policy_params, reward_params=reward_params,
      reward_target=_copy(reward_params), cost_params=cost_params,
      cost_target=_copy(cost_params), log_alpha=log_alpha,
      policy_opt=opts.actor.init(policy_params), reward_opt=opts.critic.init(reward_params),
      cost_opt=opts.critic.init(cost_params), alpha_opt=opts.temperature.init(log_alpha),
      lagrange=lagrange.init(config.lagrange), key=key, steps=jnp.zeros((), jnp.int32))


def warm_start(state: TrainingState, source: TrainingState) -> TrainingState:
  """`state` with the actor, the reward critics and the temperature of `source`.

  The constrained fine-tuning of a safe behaviour policy from its unsafe twin: the
  policy starts from a gait that moves and the reward critics already value it, while
  the cost critics, the multiplier, the key and the update count stay fresh (the cost
  critics learn the cost of the policy as it changes; lambda starts at its init).
  """
  return state._replace(
      policy_params=_copy(source.policy_params), reward_params=_copy(source.reward_params),
      reward_target=_copy(source.reward_target), log_alpha=_copy(source.log_alpha),
      policy_opt=_copy(source.policy_opt), reward_opt=_copy(source.reward_opt),
      alpha_opt=_copy(source.alpha_opt))


class SACLearner(learning_utils.ScannedLearner):
  """Pulls batches of `updates_per_call * batch_size` transitions, runs them in one call."""

  def __init__(self, networks: core_networks.ActorCriticNetworks, config: sac_config.SACConfig,
               iterator: Iterator[types.Transition], observation_size: int,
               action_size: int, key):
    self._config = config
    super().__init__(iterator, config.updates_per_call,
                     learning_utils.make_scanned_update(
                         make_update_step(networks, config, action_size)),
                     init_state(networks, config, observation_size, action_size, key))

  def warm_start(self, source: TrainingState) -> None:
    """Starts from `source`'s actor, reward critics and temperature (`warm_start`, whose
    copies turn host arrays of a checkpoint into device arrays)."""
    self.set_state(warm_start(self._state, source))

  def _variables(self):
    return {'policy': lambda: self._state.policy_params}
