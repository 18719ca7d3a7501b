"""The CPQ learner (Algorithm 1): CVAE pre-training for M updates, then the policy phase.

Each phase is one pure `update_step(state, batch) -> (state, metrics)` scanned over
`updates_per_call` batches in one jitted call (`learning_utils.make_scanned_update`). The
learner runs the CVAE call until `cvae_steps` updates are done (rounded up to whole calls;
with `actor_warm_start` the actor is behaviour-cloned in it), then `critic_warmup_steps`
policy-phase updates with the actor held still, then the policy call; which one runs is
decided from a host-side counter, so no value is read back from the device. Every phase
returns the same metric names. A batch is a `types.Transition` or, when the warm start
clones a selection of the data, a `types.ClonedBatch`.

One policy-phase update, in Algorithm 1's order:
  1. a' ~ pi(s') for the targets; n actions a_i ~ pi(s) (tanh-squashed) for the OOD term;
  2. the CVAE scores the n * B pairs (s, a_i) (`ood_score`: the encoder's latent KL, the
     paper's, or the negative ELBO), and a_i is flagged OOD where the score >= d;
  3. the cost critic: TD towards c + gamma d Q_c'(s', a') minus alpha * nu(s), one forward
     over the data action and the n samples, so the penalty's gradient reaches Q_c;
  4. the reward critics: TD towards r + gamma d 1[Q_c'(s', a') <= q] min_i Q_r'_i(s', a');
  5. the actor on the updated critics: -E[1[Q_c(s, pi(s)) <= q] Q_r(s, pi(s))] (or the
     feasibility objective), plus the anchors: the clone's negative log-likelihood
     (`actor_bc_weight`) and the detector's pull back into the support (`actor_support_weight`);
  6. alpha (the OOD multiplier, `cpq_acme.learning.lagrange`) grows while the flagged actions' mean
     Q_c is below the target;
  7. Polyak updates of the target critics.
The policy's forward pass on s (for the samples of step 1) is reused by the actor's
gradient (step 5) through `jax.vjp`, so the actor network runs once per update.
"""

from typing import Dict, Iterator, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cpq_acme.learning import critics
from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import lagrange
from cpq_acme.learning import learning_utils
from cpq_acme.learning import networks as core_networks
from cpq_acme.learning import ood_detector
from cpq_acme import types
from cpq_acme.agents.cpq import config as cpq_config
from cpq_acme.agents.cpq import losses

METRICS = ('cvae_loss', 'cvae_reconstruction', 'cvae_kl', 'cvae_active_dims',
           'reward_critic_loss',
           'cost_critic_loss', 'actor_loss', 'alpha', 'ood_fraction', 'q_cost_ood',
           'q_cost_policy', 'q_reward_policy', 'safe_fraction', 'ood_kl_threshold', 'phase')


class TrainingState(NamedTuple):
  policy_params: types.Params
  reward_params: types.Params
  reward_target: types.Params
  cost_params: types.Params
  cost_target: types.Params
  plain_cost_params: types.Params    # Q_c by plain TD: the targets' critic with
  plain_cost_target: types.Params    # `plain_cost_targets` (unused otherwise).
  cvae_params: types.Params
  policy_opt: optax.OptState
  reward_opt: optax.OptState
  cost_opt: optax.OptState
  plain_cost_opt: optax.OptState
  cvae_opt: optax.OptState
  alpha: lagrange.LagrangeState      # The OOD penalty's multiplier.
  ood_threshold: jnp.ndarray         # d, the OOD threshold on the latent KL.
  cvae_metrics: Dict[str, jnp.ndarray]  # The last CVAE update's loss figures.
  key: types.PRNGKey
  steps: jnp.ndarray                 # Updates of both phases.


def _optimizers(config: cpq_config.CPQConfig) -> learning_utils.Optimizers:
  return learning_utils.adam_optimizers(actor=config.actor_learning_rate,
                                        critic=config.critic_learning_rate,
                                        cvae=config.cvae_learning_rate)


def _zero_metrics() -> Dict[str, jnp.ndarray]:
  return {name: jnp.zeros((), jnp.float32) for name in METRICS}


def _split(batch):
  """(data, clone) of a `types.ClonedBatch`; a plain batch serves as both."""
  if isinstance(batch, types.ClonedBatch):
    return batch.data, batch.clone
  return batch, batch


def _clone_nll(networks: core_networks.ActorCriticNetworks, policy_params, clone: types.Transition):
  """-E[log pi(a | s)] of the clone batch's actions: the warm start's loss and the
  anchor's term (`actor_bc_weight`)."""
  return core_networks.tanh_gaussian_nll(
      networks.policy.apply(policy_params, clone.observation), clone.action, _BC_ACTION_CLIP)


def _td_targets(networks: core_networks.ActorCriticNetworks, config: cpq_config.CPQConfig,
                opts: learning_utils.Optimizers, state: TrainingState,
                batch: types.Transition, next_action):
  """(y_c, y_r, state): the TD targets of Eqs. 4 and 5 at a' = `next_action`, the cost's
  clipped to its value range with `clip_cost_target`; with `plain_cost_targets` y_c comes
  from the plain critic, which takes its own TD step here (the returned state holds it)."""
  gamma = config.discount
  next_obs = batch.next_observation
  next_qc = critics.ensemble_max(
      networks.cost_critic.apply(state.cost_target, next_obs, next_action))
  next_qr = networks.reward_critic.apply(state.reward_target, next_obs, next_action)
  if config.plain_cost_targets:  # The push cannot leak through the targets.
    next_qc_plain = critics.ensemble_max(
        networks.cost_critic.apply(state.plain_cost_target, next_obs, next_action))
    y_c = losses.cost_target(batch.cost, batch.discount, gamma, next_qc_plain)
  else:
    y_c = losses.cost_target(batch.cost, batch.discount, gamma, next_qc)
  if config.clip_cost_target:  # The cost of a step is in [0, 1] (environments/).
    y_c = critics.clip_to_value_range(y_c, gamma)
  if config.plain_cost_targets:
    plain_params, plain_opt, _ = critics.regression_step(
        networks.cost_critic, state.plain_cost_params, state.plain_cost_opt, opts.critic,
        batch.observation, batch.action, y_c)
    state = state._replace(
        plain_cost_params=plain_params, plain_cost_opt=plain_opt,
        plain_cost_target=core_networks.soft_update(state.plain_cost_target, plain_params,
                                                    config.tau))
  y_r = losses.reward_target(batch.reward, batch.discount, gamma, next_qr, next_qc,
                             config.mask_threshold() if config.mask_reward_target else jnp.inf)
  return y_c, y_r, state


def make_cvae_step(networks: core_networks.ActorCriticNetworks, config: cpq_config.CPQConfig):
  """The pure CVAE pre-training update (Eq. 6); it also tracks d in 'dataset_quantile' mode
  and, with `actor_warm_start`, behaviour-clones the actor on the batch's clone half."""
  opts = _optimizers(config)
  opt = opts.cvae
  # The cloning's own step size; Adam's moments carry over to the policy phase's.
  policy_opt_fn = optax.adam(config.warm_start_learning_rate)
  cvae = networks.cvae

  def update_step(state: TrainingState, batch):
    batch, clone = _split(batch)
    key, k_loss = jax.random.split(state.key)
    cvae_params, cvae_opt, cvae_metrics = cvae_lib.train_step(
        cvae, state.cvae_params, state.cvae_opt, opt, batch.observation, batch.action, k_loss,
        config.beta, likelihood=config.cvae_likelihood, decoder_std=config.cvae_decoder_std,
        free_bits=config.cvae_free_bits)
    if config.ood_threshold_mode == 'dataset_quantile':
      kl = cvae_lib.ood_score(cvae, cvae_params, batch.observation, batch.action,
                              config.ood_score, config.cvae_decoder_std)
      ood_threshold = losses.tracked_threshold(
          state.ood_threshold, losses.batch_quantile(kl, config.ood_quantile),
          config.ood_threshold_rate, state.steps == 0)
    else:
      ood_threshold = state.ood_threshold
    policy_params, policy_opt, actor_loss = state.policy_params, state.policy_opt, 0.0
    if config.actor_warm_start:  # Behaviour cloning: the policy phase starts on the support.
      policy_params, policy_opt, actor_loss = learning_utils.gradient_step(
          lambda p: _clone_nll(networks, p, clone), state.policy_params, state.policy_opt,
          policy_opt_fn)
    metrics = {**_zero_metrics(), **cvae_metrics, 'ood_kl_threshold': ood_threshold,
               'alpha': lagrange.value(state.alpha, config.alpha),
               'actor_loss': jnp.asarray(actor_loss, jnp.float32)}
    if config.pretrain_critics:  # Plain TD on the data (no OOD term: d is not yet known).
      key, k_next = jax.random.split(key)
      next_action, _ = core_networks.tanh_gaussian_sample(
          networks.policy.apply(policy_params, batch.next_observation), k_next)
      y_c, y_r, state = _td_targets(networks, config, opts, state, batch, next_action)
      cost_params, cost_opt, cost_loss = critics.regression_step(
          networks.cost_critic, state.cost_params, state.cost_opt, opts.critic,
          batch.observation, batch.action, y_c)
      reward_params, reward_opt, reward_loss = critics.regression_step(
          networks.reward_critic, state.reward_params, state.reward_opt, opts.critic,
          batch.observation, batch.action, y_r)
      state = state._replace(
          cost_params=cost_params, cost_opt=cost_opt, reward_params=reward_params,
          reward_opt=reward_opt,
          cost_target=core_networks.soft_update(state.cost_target, cost_params, config.tau),
          reward_target=core_networks.soft_update(state.reward_target, reward_params,
                                                  config.tau))
      metrics.update(cost_critic_loss=cost_loss, reward_critic_loss=reward_loss)
    return state._replace(cvae_params=cvae_params, cvae_opt=cvae_opt,
                          policy_params=policy_params, policy_opt=policy_opt,
                          ood_threshold=ood_threshold, cvae_metrics=cvae_metrics, key=key,
                          steps=state.steps + 1), metrics

  return update_step


def make_policy_step(networks: core_networks.ActorCriticNetworks, config: cpq_config.CPQConfig,
                     train_actor: bool = True):
  """The pure policy-phase update (cost critic, reward critics, actor, alpha, targets);
  with `train_actor` False (the critic warm-up) the actor is evaluated, not moved."""
  opts = _optimizers(config)
  threshold = config.mask_threshold()
  ood_target = config.ood_cost_target * threshold
  if config.clip_cost_target:  # Reachable: below the range the TD targets are clipped to.
    ood_target = min(ood_target, 0.5 * (threshold + 1.0 / (1.0 - config.discount)))
  ood_cap = ood_target + config.ood_cap_margin * threshold if config.cap_ood_penalty else None
  n = config.num_sampled_actions

  def update_step(state: TrainingState, batch):
    batch, clone = _split(batch)
    key, k_next, k_ood, k_actor = jax.random.split(state.key, 4)
    obs, next_obs = batch.observation, batch.next_observation
    b = obs.shape[0]
    alpha = lagrange.value(state.alpha, config.alpha)

    # 1. One policy forward on [s; s'], kept for the actor's gradient.
    dist, policy_vjp = jax.vjp(
        lambda p: networks.policy.apply(p, jnp.concatenate([obs, next_obs], axis=0)),
        state.policy_params)
    dist = jax.lax.stop_gradient(dist)
    dist_s = core_networks.GaussianParams(dist.mean[:b], dist.log_std[:b])
    dist_next = core_networks.GaussianParams(dist.mean[b:], dist.log_std[b:])
    next_action, _ = core_networks.tanh_gaussian_sample(dist_next, k_next)
    dist_n = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), dist_s)
    ood_actions, _ = core_networks.tanh_gaussian_sample(dist_n, k_ood)        # [n, B, A]

    # Targets (Eqs. 4 and 5).
    y_c, y_r, state = _td_targets(networks, config, opts, state, batch, next_action)

    # 2. OOD flags from the encoder's latent KL.
    kl = cvae_lib.ood_score(networks.cvae, state.cvae_params, obs, ood_actions,
                            config.ood_score, config.cvae_decoder_std)
    if config.ood_threshold_mode == 'batch_quantile':
      ood_threshold = losses.batch_quantile(kl, config.ood_batch_quantile)
    else:
      ood_threshold = state.ood_threshold
    flags = losses.ood_flags(kl, ood_threshold)                                  # [n, B]

    # 3. Cost critic: the data action and the n samples in one forward pass.
    cost_actions = jnp.concatenate([batch.action[None], ood_actions], axis=0)  # [n+1, B, A]

    def cost_loss_fn(params):
      q = networks.cost_critic.apply(params, obs, cost_actions)                 # [K, n+1, B]
      loss = losses.cost_critic_loss(q[:, 0], y_c, q[:, 1:], flags, alpha, ood_cap)
      return loss, q[:, 1:]

    cost_params, cost_opt, (cost_loss, q_ood) = learning_utils.gradient_step(
        cost_loss_fn, state.cost_params, state.cost_opt, opts.critic, has_aux=True)
    q_ood = critics.ensemble_max(jax.lax.stop_gradient(q_ood))                 # [n, B]

    # 4. Reward critics.
    reward_params, reward_opt, reward_loss = critics.regression_step(
        networks.reward_critic, state.reward_params, state.reward_opt, opts.critic, obs,
        batch.action, y_r)

    # 5. Actor on the updated critics, differentiated through the policy's outputs.
    plain = config.mask_critic == 'plain'  # The plain TD critic, the detector's veto.
    mask_cost_params = state.plain_cost_params if plain else cost_params

    def actor_fn(dist_s):
      action, _ = core_networks.tanh_gaussian_sample(dist_s, k_actor)
      qr = critics.ensemble_min(networks.reward_critic.apply(reward_params, obs, action))
      qc = critics.ensemble_max(networks.cost_critic.apply(mask_cost_params, obs, action))
      vetoed = None
      if plain or config.actor_support_weight > 0:
        score = cvae_lib.ood_score(networks.cvae, state.cvae_params, obs, action,
                                   config.ood_score, config.cvae_decoder_std)
        vetoed = losses.ood_flags(score, ood_threshold) if plain else None
      if config.actor_objective == 'feasibility':
        loss = losses.feasibility_actor_loss(qr, qc, threshold, vetoed)
      else:
        loss = losses.actor_loss(qr, qc, threshold, config.actor_cost_weight, vetoed)
      if config.actor_support_weight > 0:  # The support anchor: back inside where flagged
        # (with the veto, the only gradient a flagged action gets).
        loss = loss + config.actor_support_weight * losses.support_penalty(score, ood_threshold)
      safe, _ = losses.split_mask(losses.safety_mask(qc, threshold), vetoed)
      return loss, (qr, qc, safe)

    if train_actor:
      (actor_loss, (qr_pi, qc_pi, safe_pi)), dist_grads = jax.value_and_grad(
          actor_fn, has_aux=True)(dist_s)
      pad = lambda g: jnp.concatenate([g, jnp.zeros_like(g)], axis=0)
      (policy_grads,) = policy_vjp(jax.tree_util.tree_map(pad, dist_grads))
      if config.actor_bc_weight > 0:  # The anchor to the cloned data (TD3+BC's term).
        bc_grads = jax.grad(lambda p: _clone_nll(networks, p, clone))(state.policy_params)
        policy_grads = jax.tree_util.tree_map(
            lambda g, h: g + config.actor_bc_weight * h, policy_grads, bc_grads)
      policy_params, policy_opt = learning_utils.apply_gradients(
          opts.actor, policy_grads, state.policy_opt, state.policy_params)
    else:  # The critic warm-up: the figures of the actor's loss, no step.
      actor_loss, (qr_pi, qc_pi, safe_pi) = actor_fn(dist_s)
      policy_params, policy_opt = state.policy_params, state.policy_opt

    # 6. The OOD multiplier.
    alpha_state = lagrange.update(
        state.alpha, losses.alpha_violation(q_ood, flags, ood_target), config.alpha)

    # 7. Targets.
    new_state = state._replace(
        policy_params=policy_params, reward_params=reward_params,
        reward_target=core_networks.soft_update(state.reward_target, reward_params, config.tau),
        cost_params=cost_params,
        cost_target=core_networks.soft_update(state.cost_target, cost_params, config.tau),
        policy_opt=policy_opt, reward_opt=reward_opt, cost_opt=cost_opt, alpha=alpha_state,
        ood_threshold=jnp.asarray(ood_threshold, jnp.float32), key=key,
        steps=state.steps + 1)
    q_cost_ood, _ = losses.flagged_mean(q_ood, flags)
    metrics = {
        **state.cvae_metrics,
        'reward_critic_loss': reward_loss, 'cost_critic_loss': cost_loss,
        'actor_loss': actor_loss, 'alpha': alpha, 'ood_fraction': jnp.mean(flags),
        'q_cost_ood': q_cost_ood, 'q_cost_policy': jnp.mean(qc_pi),
        'q_reward_policy': jnp.mean(qr_pi),
        'safe_fraction': jnp.mean(safe_pi),
        'ood_kl_threshold': jnp.asarray(ood_threshold, jnp.float32),
        'phase': jnp.asarray(1.0 if train_actor else 0.5, jnp.float32),  # 0.5: warm-up.
    }
    return new_state, metrics

  return update_step


_copy = learning_utils.copy_tree  # Targets start as copies (own buffers) of the online params.
_BC_ACTION_CLIP = 1e-3  # Data actions clipped to +-(1 - 1e-3) for the tanh-Gaussian's log-likelihood.


def init_state(networks: core_networks.ActorCriticNetworks, config: cpq_config.CPQConfig,
               observation_size: int, action_size: int, key) -> TrainingState:
  """Fresh parameters, optimiser states and multipliers."""
  opts = _optimizers(config)
  (policy_params, reward_params, cost_params, cvae_params), key = learning_utils.init_params(
      key, observation_size, action_size, lambda k, obs, _: networks.policy.init(k, obs),
      networks.reward_critic.init, networks.cost_critic.init, networks.cvae.init)
  ood_threshold = config.ood_threshold if config.ood_threshold_mode == 'fixed' else 0.0
  return TrainingState(
      policy_params=policy_params, reward_params=reward_params,
      reward_target=_copy(reward_params), cost_params=cost_params,
      cost_target=_copy(cost_params), plain_cost_params=_copy(cost_params),
      plain_cost_target=_copy(cost_params), plain_cost_opt=opts.critic.init(cost_params),
      cvae_params=cvae_params,
      policy_opt=opts.actor.init(policy_params), reward_opt=opts.critic.init(reward_params),
      cost_opt=opts.critic.init(cost_params), cvae_opt=opts.cvae.init(cvae_params),
      alpha=lagrange.init(config.alpha),
      ood_threshold=jnp.asarray(ood_threshold, jnp.float32),
      cvae_metrics={name: jnp.zeros((), jnp.float32) for name in METRICS[:4]},
      key=key, steps=jnp.zeros((), jnp.int32))


class CPQLearner(learning_utils.ScannedLearner):
  """Pulls batches of `updates_per_call * batch_size` transitions, runs them in one call."""

  def __init__(self, networks: core_networks.ActorCriticNetworks, config: cpq_config.CPQConfig,
               iterator: Iterator[types.Transition], observation_size: int,
               action_size: int, key, held_out: Optional[types.Transition] = None):
    config.mask_threshold()  # A clear error now if the cost threshold is not set.
    self._config = config
    self._networks = networks
    self._held_out = held_out
    self._checked = False
    self.detector_report: Optional[ood_detector.DetectorReport] = None
    self._cvae_update = learning_utils.make_scanned_update(make_cvae_step(networks, config))
    self._policy_update = learning_utils.make_scanned_update(make_policy_step(networks, config))
    self._warmup_update = learning_utils.make_scanned_update(
        make_policy_step(networks, config, train_actor=False))
    upc = config.updates_per_call
    self._cvae_updates = -(-config.cvae_steps // upc) * upc  # M rounded up to whole calls.
    self._warmup_end = self._cvae_updates + -(-config.critic_warmup_steps // upc) * upc
    self._steps = 0  # Host copy of state.steps: picks the phase without a device read.
    super().__init__(iterator, upc, self._policy_update,
                     learning_utils.jit_init_state(init_state, networks, config,
                                                   observation_size, action_size, key))

  @property
  def cvae_updates(self) -> int:
    """Updates of the CVAE phase (cvae_steps rounded up to a multiple of updates_per_call)."""
    return self._cvae_updates

  @property
  def current_update(self):
    """The jitted (state, batches) -> (state, metrics) that the next `step()` runs: the
    CVAE phase, the critic warm-up, then the policy phase."""
    if self._steps < self._cvae_updates:
      return self._cvae_update
    return self._warmup_update if self._steps < self._warmup_end else self._policy_update

  def _after_step(self) -> None:
    self._steps += self._updates_per_call

  def pending_check(self) -> bool:
    """The detector is checked once, between the CVAE phase and the policy phase, on the
    held-out pairs (not with 'batch_quantile', whose d is each batch's own)."""
    return (self._held_out is not None and not self._checked and self._cvae_updates > 0
            and self._steps == self._cvae_updates
            and self._config.ood_threshold_mode != 'batch_quantile')

  def run_check(self) -> None:
    """Measures the detector (`ood_detector`), prints it, and with `detector_gate`
    refuses the policy phase when it fails."""
    config = self._config
    limit = 50_000  # Pairs enough for shares to +-0.5%.
    report = ood_detector.measure(
        self._networks.cvae, self._state.cvae_params, float(self._state.ood_threshold),
        np.asarray(self._held_out.observation[:limit]), np.asarray(self._held_out.action[:limit]),
        jax.random.PRNGKey(0), score=config.ood_score, decoder_std=config.cvae_decoder_std)
    self.detector_report = report
    self._checked = True
    failures = ood_detector.check(report, config.ood_quantile,
                                  min_uniform_flagged=config.detector_min_uniform_flagged)
    verdict = 'passes' if not failures else 'FAILS: ' + '; '.join(failures)
    print(f'OOD detector after {self._steps} CVAE updates ({config.ood_score} score, d = '
          f'{report.threshold:.3g}): {report.active_dims:.0f} active latent dims; flagged '
          f'{100 * report.data_flagged:.1f}% of held-out data, '
          f'{100 * report.uniform_flagged:.1f}% of uniform actions: {verdict}', flush=True)
    if failures and config.detector_gate:
      raise ood_detector.DetectorError(
          'the OOD detector fails its checks after the CVAE phase (' + '; '.join(failures) +
          '): the policy phase would trust a blind detector; change the CVAE settings '
          '(cvae_likelihood, cvae_decoder_std, ood_score, cvae_steps) or set detector_gate=False')

  def _variables(self):
    return {'policy': lambda: self._state.policy_params,
            'cvae': lambda: self._state.cvae_params,
            'reward_critic': lambda: self._state.reward_params,
            'cost_critic': lambda: self._state.cost_params}

  def restore(self, state) -> None:
    super().restore(state)
    self._steps = int(self._state.steps)
    self._checked = self._steps > self._cvae_updates  # Past the switch: checked then.
