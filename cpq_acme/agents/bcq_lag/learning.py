"""The BCQ-L learner: BCQ's updates plus a cost critic and a Lagrange multiplier.

One pure `update_step(state, batch) -> (state, metrics)`, scanned over `updates_per_call`
batches in one jitted call (`learning_utils.make_scanned_update`). One update, in BCQ's
order (sfujim/BCQ, continuous_BCQ/BCQ.py):
  1. the CVAE on (s, a) (reconstruction + beta KL, `cvae.cvae_loss`);
  2. the targets: n candidates at s' from the updated CVAE and the target xi; their target
     reward and cost values, mixed over the twins (`bcq.soft_clipped_min` for rewards,
     `soft_clipped_max` for costs); the candidate a* the policy chooses
     (`losses.choose`, with the current lambda); y_r = r + gamma d Q_r'(s', a*),
     y_c = c + gamma d Q_c'(s', a*) (`losses.targets`);
  3. the reward and cost critics regress on y_r and y_c;
  4. xi on one CVAE sample per state: ascend (Q_r - lambda Q_c) / (1 + lambda) with the
     updated critics (BCQ's actor ascends Q_1; here the same mixed values as in step 2);
  5. lambda (`cpq_acme.learning.lagrange`) on the violation E[Q_c'(s', a*)] - l: the cost value of
     the action the BCQ selection takes, read from step 2 at no extra cost (the target
     networks lag the online ones by about 1/tau updates, which only smooths lambda's
     input; next states are dataset states like any other);
  6. Polyak updates of the target critics and of the target xi.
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
from cpq_acme.agents.bcq_lag import config as bcq_lag_config
from cpq_acme.agents.bcq_lag import losses
from cpq_acme.agents.bcq_lag import networks as bcq_lag_networks

METRICS = ('cvae_loss', 'cvae_reconstruction', 'cvae_kl', 'reward_critic_loss',
           'cost_critic_loss', 'actor_loss', 'lagrange_multiplier', 'q_cost_policy',
           'q_reward_policy', 'cost_violation')


class TrainingState(NamedTuple):
  perturbation_params: types.Params
  perturbation_target: types.Params
  reward_params: types.Params
  reward_target: types.Params
  cost_params: types.Params
  cost_target: types.Params
  cvae_params: types.Params
  perturbation_opt: optax.OptState
  reward_opt: optax.OptState
  cost_opt: optax.OptState
  cvae_opt: optax.OptState
  lagrange: lagrange.LagrangeState
  key: types.PRNGKey
  steps: jnp.ndarray


def _optimizers(config: bcq_lag_config.BCQLagConfig) -> learning_utils.Optimizers:
  return learning_utils.adam_optimizers(actor=config.actor_learning_rate,
                                        critic=config.critic_learning_rate,
                                        cvae=config.cvae_learning_rate)


def sampled_next_values(networks: bcq_lag_networks.BCQLagNetworks,
                        config: bcq_lag_config.BCQLagConfig, state: TrainingState,
                        cvae_params, next_obs, key):
  """The targets' candidates at s': `num_sampled_actions` actions decoded by the CVAE
  (`cvae_params`) and moved by the target xi, and their mixed target reward and cost values
  ([n, B] each), among which `losses.choose` picks the one the targets read."""
  candidates = bcq.sample_candidates(networks.cvae, cvae_params, networks.perturbation,
                                     state.perturbation_target, next_obs, key,
                                     config.num_sampled_actions)
  return networks.values(state.reward_target, state.cost_target, next_obs, candidates,
                         config.lmbda)


def make_update_step(networks: bcq_lag_networks.BCQLagNetworks,
                     config: bcq_lag_config.BCQLagConfig):
  """The pure BCQ-L update (CVAE, critics, xi, lambda, targets)."""
  opts = _optimizers(config)
  lagrange_config = config.lagrange
  limit = config.limit()
  gamma, lmbda = config.discount, config.lmbda

  def values(reward_params, cost_params, obs, actions):
    return networks.values(reward_params, cost_params, obs, actions, lmbda)

  def update_step(state: TrainingState, batch: types.Transition):
    key, k_vae, k_next, k_actor = jax.random.split(state.key, 4)
    obs, next_obs = batch.observation, batch.next_observation
    multiplier = lagrange.value(state.lagrange, lagrange_config)

    # 1. The CVAE.
    cvae_params, cvae_opt, cvae_metrics = cvae_lib.train_step(
        networks.cvae, state.cvae_params, state.cvae_opt, opts.cvae, obs, batch.action, k_vae,
        config.beta)

    # 2. Targets at the candidate the policy chooses at s'.
    next_qr, next_qc = sampled_next_values(networks, config, state, cvae_params, next_obs,
                                           k_next)
    index = losses.choose(next_qr, next_qc, multiplier, limit, config.selection_rule)
    y_r, y_c = losses.targets(batch.reward, batch.cost, batch.discount, gamma, next_qr,
                              next_qc, index)

    # 3. Critics.
    reward_params, reward_opt, reward_loss = critics.regression_step(
        networks.reward_critic, state.reward_params, state.reward_opt, opts.critic, obs,
        batch.action, y_r)
    cost_params, cost_opt, cost_loss = critics.regression_step(
        networks.cost_critic, state.cost_params, state.cost_opt, opts.critic, obs, batch.action,
        y_c)

    # 4. xi on one CVAE sample per state, with the updated critics.
    sampled = cvae_lib.sample_actions(cvae_params, networks.cvae, obs, k_actor, 1)[0]

    def actor_fn(params):
      q_r, q_c = values(reward_params, cost_params, obs,
                        networks.perturbation.apply(params, obs, sampled))
      return losses.actor_loss(q_r, q_c, multiplier, config.normalise_actor)

    perturbation_params, perturbation_opt, actor_loss = learning_utils.gradient_step(
        actor_fn, state.perturbation_params, state.perturbation_opt, opts.actor)

    # 5. The multiplier, on the chosen actions' cost values.
    q_cost_policy = bcq.take(next_qc, index)
    violation = losses.cost_violation(q_cost_policy, limit)
    lagrange_state = lagrange.update(state.lagrange, violation, lagrange_config)

    # 6. Targets.
    new_state = TrainingState(
        perturbation_params=perturbation_params,
        perturbation_target=core_networks.soft_update(
            state.perturbation_target, perturbation_params, config.tau),
        reward_params=reward_params,
        reward_target=core_networks.soft_update(state.reward_target, reward_params, config.tau),
        cost_params=cost_params,
        cost_target=core_networks.soft_update(state.cost_target, cost_params, config.tau),
        cvae_params=cvae_params, perturbation_opt=perturbation_opt, reward_opt=reward_opt,
        cost_opt=cost_opt, cvae_opt=cvae_opt, lagrange=lagrange_state, key=key,
        steps=state.steps + 1)
    metrics = {
        **cvae_metrics,
        'reward_critic_loss': reward_loss, 'cost_critic_loss': cost_loss,
        'actor_loss': actor_loss,
        'lagrange_multiplier': lagrange.value(lagrange_state, lagrange_config),
        'q_cost_policy': jnp.mean(q_cost_policy),
        'q_reward_policy': jnp.mean(bcq.take(next_qr, index)),
        'cost_violation': violation,
    }
    return new_state, metrics

  return update_step


_copy = learning_utils.copy_tree  # Targets start as copies (own buffers) of the online params.


def init_state(networks: bcq_lag_networks.BCQLagNetworks, config: bcq_lag_config.BCQLagConfig,
               observation_size: int, action_size: int, key) -> TrainingState:
  """Fresh parameters, optimiser states and multiplier."""
  opts = _optimizers(config)
  (perturbation_params, reward_params, cost_params, cvae_params), key = (
      learning_utils.init_params(key, observation_size, action_size, networks.perturbation.init,
                                 networks.reward_critic.init, networks.cost_critic.init,
                                 networks.cvae.init))
  return TrainingState(
      perturbation_params=perturbation_params, perturbation_target=_copy(perturbation_params),
      reward_params=reward_params, reward_target=_copy(reward_params),
      cost_params=cost_params, cost_target=_copy(cost_params), cvae_params=cvae_params,
      perturbation_opt=opts.actor.init(perturbation_params),
      reward_opt=opts.critic.init(reward_params), cost_opt=opts.critic.init(cost_params),
      cvae_opt=opts.cvae.init(cvae_params), lagrange=lagrange.init(config.lagrange),
      key=key, steps=jnp.zeros((), jnp.int32))


class BCQLagLearner(learning_utils.ScannedLearner):
  """Pulls batches of `updates_per_call * batch_size` transitions, runs them in one call.

  Variables: 'policy' (the `bcq.PolicyParams` the evaluation policy reads: CVAE, xi,
  and (reward critic, cost critic, lambda)), 'cvae', 'perturbation', 'reward_critic',
  'cost_critic', 'lagrange_multiplier'.
  """

  def __init__(self, networks: bcq_lag_networks.BCQLagNetworks,
               config: bcq_lag_config.BCQLagConfig, iterator: Iterator[types.Transition],
               observation_size: int, action_size: int, key):
    config.limit()  # A clear error now if the cost threshold is not set.
    self._config = config
    self._lagrange_config = config.lagrange
    super().__init__(
        iterator, config.updates_per_call,
        learning_utils.make_scanned_update(make_update_step(networks, config)),
        learning_utils.jit_init_state(init_state, networks, config, observation_size,
                                      action_size, key))

  def _multiplier(self):
    return lagrange.value(self._state.lagrange, self._lagrange_config)

  def _variables(self):
    s = self._state
    return {
        'policy': lambda: bcq.PolicyParams(
            cvae=s.cvae_params, perturbation=s.perturbation_params,
            choice=(s.reward_params, s.cost_params, self._multiplier())),
        'cvae': lambda: s.cvae_params,
        'perturbation': lambda: s.perturbation_params,
        'reward_critic': lambda: s.reward_params,
        'cost_critic': lambda: s.cost_params,
        'lagrange_multiplier': self._multiplier,
    }
