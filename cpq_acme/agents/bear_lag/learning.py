"""The BEAR-Lagrangian learner: BEAR's update plus a cost critic and a cost multiplier.

One update (`update_step`, scanned over `updates_per_call` batches in one jitted call):
  1. the CVAE (behaviour model) takes one step on the batch (BEAR trains it jointly);
  2. targets: n = `num_target_samples` actions of the *target* actor at s', soft clipped
     double-Q values of the target critics (0.75 min + 0.25 max for rewards, the mirror
     for costs), one value per s' chosen by `target_selection`;
     y_r = r + gamma d V_r(s'), y_c = c + gamma d V_c(s');
  3. the reward and cost critic ensembles regress on y_r and y_c;
  4. the actor: m = `num_mmd_samples` reparameterised samples, the MMD between their
     pre-tanh values and those of m CVAE samples, and the loss
     E_s[-w min_k mean_j Q_r,k(s, a_j) + lambda max_k mean_j Q_c,k(s, a_j) + alpha MMD(s)]
     on the updated critics (w = 0 during the first `warmup_steps` updates);
  5. alpha grows while E[MMD] > epsilon; lambda (`cpq_acme.learning.lagrange`) grows while
     E_s[max_k mean_j Q_c,k(s, a_j)] > l;
  6. Polyak updates of the target critics and the target actor.
"""

from typing import Iterator, NamedTuple

import jax
import jax.numpy as jnp
import optax

from cpq_acme.learning import bcq
from cpq_acme.learning import critics
from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import lagrange
from cpq_acme.learning import learning_utils
from cpq_acme.learning import networks as core_networks
from cpq_acme import types
from cpq_acme.agents.bear_lag import config as bear_config
from cpq_acme.agents.bear_lag import losses


class TrainingState(NamedTuple):
  policy_params: types.Params
  policy_target: types.Params
  reward_params: types.Params
  reward_target: types.Params
  cost_params: types.Params
  cost_target: types.Params
  cvae_params: types.Params
  policy_opt: optax.OptState
  reward_opt: optax.OptState
  cost_opt: optax.OptState
  cvae_opt: optax.OptState
  alpha: lagrange.LagrangeState      # The MMD constraint's multiplier.
  lagrange: lagrange.LagrangeState   # The cost constraint's multiplier lambda.
  key: types.PRNGKey
  steps: jnp.ndarray


def _optimizers(config: bear_config.BEARLagConfig) -> learning_utils.Optimizers:
  return learning_utils.adam_optimizers(actor=config.actor_learning_rate,
                                        critic=config.critic_learning_rate,
                                        cvae=config.cvae_learning_rate)


def sample_actions(dist: core_networks.GaussianParams, key, num: int):
  """`num` reparameterised tanh-Gaussian samples per state and their pre-tanh values [num, B, A]."""
  noise = jax.random.normal(key, (num,) + dist.mean.shape, dist.mean.dtype)
  raw = dist.mean + jnp.exp(dist.log_std) * noise
  return jnp.tanh(raw), raw


def sampled_next_values(networks: core_networks.ActorCriticNetworks,
                        config: bear_config.BEARLagConfig, state: TrainingState, next_obs, key):
  """The targets' candidates at s': `num_target_samples` actions of the target actor, and
  their soft clipped reward and cost values ([n, B] each), from which `losses.next_values`
  picks the targets' next values."""
  next_actions, _ = sample_actions(networks.policy.apply(state.policy_target, next_obs),
                                   key, config.num_target_samples)                # [n, B, A]
  next_qr = bcq.soft_clipped_min(
      networks.reward_critic.apply(state.reward_target, next_obs, next_actions),
      config.ensemble_mix)
  next_qc = bcq.soft_clipped_max(
      networks.cost_critic.apply(state.cost_target, next_obs, next_actions), config.ensemble_mix)
  return next_qr, next_qc


def make_update_step(networks: core_networks.ActorCriticNetworks,
                     config: bear_config.BEARLagConfig):
  """The pure BEAR-L update (state, batch) -> (state, metrics)."""
  opts = _optimizers(config)
  limit = config.limit()
  gamma = config.discount

  def update_step(state: TrainingState, batch: types.Transition):
    key, k_cvae, k_next, k_mmd, k_actor = jax.random.split(state.key, 5)
    obs, next_obs = batch.observation, batch.next_observation
    alpha = lagrange.value(state.alpha, config.alpha)
    multiplier = lagrange.value(state.lagrange, config.lagrange)

    # 1. The behaviour model.
    cvae_params, cvae_opt, cvae_metrics = cvae_lib.train_step(
        networks.cvae, state.cvae_params, state.cvae_opt, opts.cvae, obs, batch.action, k_cvae,
        config.beta)

    # 2. Targets from the target actor's samples at s'.
    next_qr, next_qc = sampled_next_values(networks, config, state, next_obs, k_next)
    value_r, value_c = losses.next_values(next_qr, next_qc, multiplier, config.target_selection)
    y_r = critics.td_target(batch.reward, batch.discount, gamma, value_r)
    y_c = critics.td_target(batch.cost, batch.discount, gamma, value_c)

    # 3. Critics.
    reward_params, reward_opt, reward_loss = critics.regression_step(
        networks.reward_critic, state.reward_params, state.reward_opt, opts.critic, obs,
        batch.action, y_r)
    cost_params, cost_opt, cost_loss = critics.regression_step(
        networks.cost_critic, state.cost_params, state.cost_opt, opts.critic, obs, batch.action,
        y_c)

    # 4. The actor, on the updated critics and CVAE.
    data_raw = jax.lax.stop_gradient(losses.pre_tanh(cvae_lib.sample_actions(
        cvae_params, networks.cvae, obs, k_mmd, config.num_mmd_samples)))
    reward_weight = (state.steps >= config.warmup_steps).astype(jnp.float32)

    def actor_fn(params):
      actions, raw = sample_actions(networks.policy.apply(params, obs), k_actor,
                                    config.num_mmd_samples)
      mmd = losses.mmd(data_raw, raw, config.kernel, config.mmd_sigma)
      qr = jnp.min(jnp.mean(networks.reward_critic.apply(reward_params, obs, actions), axis=1),
                   axis=0)
      qc = jnp.max(jnp.mean(networks.cost_critic.apply(cost_params, obs, actions), axis=1),
                   axis=0)
      loss = losses.actor_loss(qr, qc, mmd, alpha, multiplier, reward_weight,
                                config.normalise_actor)
      return loss, (mmd, qr, qc)

    policy_params, policy_opt, (actor_loss, (mmd, qr_pi, qc_pi)) = learning_utils.gradient_step(
        actor_fn, state.policy_params, state.policy_opt, opts.actor, has_aux=True)

    # 5. Multipliers.
    violation = losses.cost_violation(qc_pi, limit)
    alpha_state = lagrange.update(state.alpha, losses.mmd_violation(mmd, config.mmd_threshold),
                                  config.alpha)
    lagrange_state = lagrange.update(state.lagrange, violation, config.lagrange)

    # 6. Targets.
    new_state = TrainingState(
        policy_params=policy_params,
        policy_target=core_networks.soft_update(state.policy_target, policy_params, config.tau),
        reward_params=reward_params,
        reward_target=core_networks.soft_update(state.reward_target, reward_params, config.tau),
        cost_params=cost_params,
        cost_target=core_networks.soft_update(state.cost_target, cost_params, config.tau),
        cvae_params=cvae_params, policy_opt=policy_opt, reward_opt=reward_opt,
        cost_opt=cost_opt, cvae_opt=cvae_opt, alpha=alpha_state, lagrange=lagrange_state,
        key=key, steps=state.steps + 1)
    metrics = {
        **cvae_metrics,
        'reward_critic_loss': reward_loss, 'cost_critic_loss': cost_loss,
        'actor_loss': actor_loss, 'mmd': jnp.mean(mmd), 'alpha': alpha,
        'lagrange_multiplier': multiplier, 'q_reward_policy': jnp.mean(qr_pi),
        'q_cost_policy': jnp.mean(qc_pi), 'cost_violation': violation,
        'reward_weight': reward_weight,
    }
    return new_state, metrics

  return update_step


_copy = learning_utils.copy_tree  # Targets start as copies (own buffers) of the online params.


def init_state(networks: core_networks.ActorCriticNetworks, config: bear_config.BEARLagConfig,
               observation_size: int, action_size: int, key) -> TrainingState:
  """Fresh parameters, optimiser states and multipliers."""
  opts = _optimizers(config)
  (policy_params, reward_params, cost_params, cvae_params), key = learning_utils.init_params(
      key, observation_size, action_size, lambda k, obs, _: networks.policy.init(k, obs),
      networks.reward_critic.init, networks.cost_critic.init, networks.cvae.init)
  return TrainingState(
      policy_params=policy_params, policy_target=_copy(policy_params),
      reward_params=reward_params, reward_target=_copy(reward_params),
      cost_params=cost_params, cost_target=_copy(cost_params), cvae_params=cvae_params,
      policy_opt=opts.actor.init(policy_params), reward_opt=opts.critic.init(reward_params),
      cost_opt=opts.critic.init(cost_params), cvae_opt=opts.cvae.init(cvae_params),
      alpha=lagrange.init(config.alpha), lagrange=lagrange.init(config.lagrange),
      key=key, steps=jnp.zeros((), jnp.int32))


class BEARLagLearner(learning_utils.ScannedLearner):
  """Pulls batches of `updates_per_call * batch_size` transitions, runs them in one call."""

  def __init__(self, networks: core_networks.ActorCriticNetworks,
               config: bear_config.BEARLagConfig, iterator: Iterator[types.Transition],
               observation_size: int, action_size: int, key):
    config.limit()  # A clear error now if the cost threshold is not set.
    self._config = config
    super().__init__(
        iterator, config.updates_per_call,
        learning_utils.make_scanned_update(make_update_step(networks, config)),
        learning_utils.jit_init_state(init_state, networks, config, observation_size,
                                      action_size, key))

  def _variables(self):
    """'policy' is what the evaluation policy reads: {'policy': actor, 'reward_critic',
    'cost_critic', 'multiplier': lambda}; 'actor', 'reward_critic', 'cost_critic',
    'cvae' are the single parameter sets."""
    state = self._state
    return {
        'policy': lambda: {
            'policy': state.policy_params, 'reward_critic': state.reward_params,
            'cost_critic': state.cost_params,
            'multiplier': lagrange.value(state.lagrange, self._config.lagrange)},
        'actor': lambda: state.policy_params,
        'reward_critic': lambda: state.reward_params,
        'cost_critic': lambda: state.cost_params,
        'cvae': lambda: state.cvae_params,
    }
