"""The CBPL learner: rounds of best response, evaluation and an online multiplier update.

Algorithm 2 of Le, Voloshin, Yue (ICML 2019), for continuous control:

  fit the shared CVAE (behaviour model) for `cvae_steps` updates;
  theta_1 = 0; for round k = 1..K:
    lambda_k = B exp(theta_k) / (1 + exp(theta_k))              (losses.multiplier)
    pi_k = best response: BCQ on the reward r - lambda_k c      (`best_response_steps`)
    R_k, C_k = FQE values of pi_k on the dataset's states        (`fqe_steps`, cpq_acme.learning.fqe)
    theta_{k+1} = theta_k + eta (C_k - l) [/ l]                  (exponentiated gradient)
    the duality gap of the mixture so far (optional stopping rule)
  return the uniform mixture of pi_1..pi_K (one member drawn per episode).

Each best response continues from the previous one (its networks, targets and optimiser
states): the paper solves each from scratch with FQI, which the budget of K deep BCQ runs
cannot afford, and successive multipliers are close.

Every phase is a pure update scanned over `updates_per_call` batches in one jitted call
(`learning_utils.make_scanned_update`): `make_cvae_step`, `make_best_response_step`,
`make_evaluation_step`, and a small jitted `make_end_round` (store the iterate, update
theta, the gap) runs after a round's last evaluation call. Which phase runs is decided
from a host-side call counter (the schedule is static), so no value is read back from the
device; the iterates live in a preallocated [K, ...] buffer, so every shape is static.
Each iterate is BCQ's policy with the shared CVAE, its perturbation network and its
critic (which picks the candidate): `networks.make_iterate_policy`.
"""

from typing import Dict, Iterator, NamedTuple

import jax
import jax.numpy as jnp
import optax

from cpq_acme.learning import bcq
from cpq_acme.learning import critics
from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import fqe as fqe_lib
from cpq_acme.learning import learning_utils
from cpq_acme.learning import networks as core_networks
from cpq_acme import types
from cpq_acme.agents.cbpl import config as cbpl_config
from cpq_acme.agents.cbpl import losses
from cpq_acme.agents.cbpl import networks as cbpl_networks

METRICS = ('cvae_loss', 'cvae_reconstruction', 'cvae_kl', 'critic_loss', 'actor_loss',
           'q_lagrangian', 'fqe_loss', 'fqe_reward_value', 'fqe_cost_value', 'multiplier',
           'round', 'phase', 'duality_gap', 'mixture_reward_value', 'mixture_cost_value')
PHASES = ('cvae', 'best_response', 'evaluation', 'done')  # The 'phase' metric: their index.


class TrainingState(NamedTuple):
  cvae_params: types.Params
  cvae_opt: optax.OptState
  actor_params: types.Params           # The current best response's perturbation xi.
  actor_target: types.Params
  critic_params: types.Params          # Its critic of r - lambda c.
  critic_target: types.Params
  actor_opt: optax.OptState
  critic_opt: optax.OptState
  fqe: fqe_lib.FQEState
  iterates: Dict[str, types.Params]    # {'perturbation', 'critic'}, each leaf [K, ...].
  reward_values: jnp.ndarray           # [K] FQE reward value of each iterate.
  cost_values: jnp.ndarray             # [K] FQE cost values.
  multipliers: jnp.ndarray             # [K] the lambda each iterate answered.
  theta: jnp.ndarray                   # The online learner's parameter.
  num_iterates: jnp.ndarray            # Rounds completed.
  duality_gap: jnp.ndarray
  mixture_reward_value: jnp.ndarray
  mixture_cost_value: jnp.ndarray
  stopped: jnp.ndarray                 # The gap fell below the tolerance.
  key: types.PRNGKey
  steps: jnp.ndarray                   # Updates of every phase.


def _optimizers(config: cbpl_config.CBPLConfig) -> learning_utils.Optimizers:
  return learning_utils.adam_optimizers(actor=config.actor_learning_rate,
                                        critic=config.critic_learning_rate,
                                        cvae=config.cvae_learning_rate,
                                        fqe=config.fqe_learning_rate)


def current_multiplier(state: TrainingState, config: cbpl_config.CBPLConfig) -> jnp.ndarray:
  """lambda_k of the round in progress."""
  return losses.multiplier(state.theta, config.multiplier_bound)


def _metrics(state: TrainingState, config: cbpl_config.CBPLConfig, phase: int, **values):
  """Every phase reports the same names: its own figures, the game's, zeros elsewhere."""
  metrics = {name: jnp.zeros((), jnp.float32) for name in METRICS}
  metrics.update(
      multiplier=current_multiplier(state, config),
      round=state.num_iterates.astype(jnp.float32), phase=jnp.asarray(phase, jnp.float32),
      duality_gap=state.duality_gap, mixture_reward_value=state.mixture_reward_value,
      mixture_cost_value=state.mixture_cost_value)
  metrics.update({k: jnp.asarray(v, jnp.float32) for k, v in values.items()})
  return metrics


def make_cvae_step(networks: cbpl_networks.CBPLNetworks, config: cbpl_config.CBPLConfig):
  """The pure update of the shared CVAE (BCQ's behaviour model)."""
  opt = _optimizers(config).cvae

  def update_step(state: TrainingState, batch: types.Transition):
    key, k_loss = jax.random.split(state.key)
    cvae_params, cvae_opt, cvae_metrics = cvae_lib.train_step(
        networks.cvae, state.cvae_params, state.cvae_opt, opt, batch.observation, batch.action,
        k_loss, config.beta)
    new_state = state._replace(cvae_params=cvae_params, cvae_opt=cvae_opt, key=key,
                               steps=state.steps + 1)
    return new_state, _metrics(new_state, config, 0, **cvae_metrics)

  return update_step


def make_best_response_step(networks: cbpl_networks.CBPLNetworks,
                            config: cbpl_config.CBPLConfig):
  """The pure BCQ update on the reward r - lambda_k c (the CVAE is frozen)."""
  opts = _optimizers(config)

  def update_step(state: TrainingState, batch: types.Transition):
    key, k_next, k_actor = jax.random.split(state.key, 3)
    obs, next_obs = batch.observation, batch.next_observation
    lam = current_multiplier(state, config)
    reward = losses.lagrangian_reward(batch.reward, batch.cost, lam)

    # Critic: BCQ's target over perturbed CVAE candidates of the target networks.
    candidates = bcq.sample_candidates(networks.cvae, state.cvae_params, networks.perturbation,
                                       state.actor_target, next_obs, k_next,
                                       config.num_sampled_actions)            # [n, B, A]
    next_q = networks.critic.apply(state.critic_target, next_obs, candidates)  # [K, n, B]
    y = losses.bcq_target(reward, batch.discount, config.discount, next_q, config.lmbda)
    critic_params, critic_opt, critic_loss = critics.regression_step(
        networks.critic, state.critic_params, state.critic_opt, opts.critic, obs, batch.action, y)

    # Actor: xi maximises Q_1 of the updated critic at perturbed CVAE samples.
    sampled = jax.lax.stop_gradient(
        cvae_lib.sample_actions(state.cvae_params, networks.cvae, obs, k_actor, 1)[0])

    def actor_fn(params):
      q_first = networks.critic.apply(
          critic_params, obs, networks.perturbation.apply(params, obs, sampled))[0]
      return losses.actor_loss(q_first), q_first

    actor_params, actor_opt, (actor_loss, q_first) = learning_utils.gradient_step(
        actor_fn, state.actor_params, state.actor_opt, opts.actor, has_aux=True)

    new_state = state._replace(
        actor_params=actor_params,
        actor_target=core_networks.soft_update(state.actor_target, actor_params, config.tau),
        critic_params=critic_params,
        critic_target=core_networks.soft_update(state.critic_target, critic_params, config.tau),
        actor_opt=actor_opt, critic_opt=critic_opt, key=key, steps=state.steps + 1)
    return new_state, _metrics(new_state, config, 1, critic_loss=critic_loss,
                               actor_loss=actor_loss, q_lagrangian=jnp.mean(q_first))

  return update_step


def make_evaluation_step(networks: cbpl_networks.CBPLNetworks, config: cbpl_config.CBPLConfig):
  """The pure FQE update of the round's policy (its networks are frozen in this phase)."""
  update = fqe_lib.make_update_step(
      networks.fqe, cbpl_networks.make_iterate_policy(networks, config.num_eval_actions),
      _optimizers(config).fqe, config.discount, config.fqe_tau, config.fqe_estimate_rate)

  def update_step(state: TrainingState, batch: types.Transition):
    key, k_policy = jax.random.split(state.key)
    policy_params = bcq.PolicyParams(cvae=state.cvae_params, perturbation=state.actor_params,
                                     choice=state.critic_params)
    fqe_state, fqe_metrics = update(state.fqe, policy_params, batch, k_policy)
    new_state = state._replace(fqe=fqe_state, key=key, steps=state.steps + 1)
    return new_state, _metrics(new_state, config, 2, **fqe_metrics)

  return update_step


def make_end_round(config: cbpl_config.CBPLConfig):
  """The pure round end: store pi_k and its values, the online learner's step, the gap."""
  limit = config.limit()
  num_rounds = config.num_rounds

  def end_round(state: TrainingState) -> TrainingState:
    k = state.num_iterates
    iterate = {'perturbation': state.actor_params, 'critic': state.critic_params}
    iterates = jax.tree_util.tree_map(lambda buf, p: buf.at[k].set(p), state.iterates, iterate)
    reward_value, cost_value = state.fqe.estimate[0], state.fqe.estimate[1]
    reward_values = state.reward_values.at[k].set(reward_value)
    cost_values = state.cost_values.at[k].set(cost_value)
    multipliers = state.multipliers.at[k].set(current_multiplier(state, config))
    theta = losses.eg_update(
        state.theta, losses.violation(cost_value, limit, config.normalise_violation),
        config.eg_learning_rate)
    mask = (jnp.arange(num_rounds) <= k).astype(jnp.float32)
    gap, reward_hat, cost_hat = losses.duality_gap(reward_values, cost_values, multipliers, mask,
                                                   limit, config.multiplier_bound)
    stopped = (gap <= config.gap_tolerance if config.gap_tolerance is not None
               else jnp.zeros((), bool))
    return state._replace(
        fqe=state.fqe._replace(steps=jnp.zeros_like(state.fqe.steps)),  # Estimate restarts.
        iterates=iterates, reward_values=reward_values, cost_values=cost_values,
        multipliers=multipliers, theta=theta, num_iterates=k + 1, duality_gap=gap,
        mixture_reward_value=reward_hat, mixture_cost_value=cost_hat, stopped=stopped)

  return end_round


def mixture_params(state: TrainingState, num_rounds: int):
  """The evaluation mixture {'members', 'weights'} (`evaluation.mixture_policy`'s params).

  Members are `bcq.PolicyParams` stacked on a leading [K] axis (the CVAE repeated); the
  weights are uniform over the completed rounds (the paper's average of the iterates).
  Before the first round ends, the best response in progress is the only member.
  """
  n = state.num_iterates
  current = {'perturbation': state.actor_params, 'critic': state.critic_params}
  members = jax.tree_util.tree_map(lambda buf, cur: buf.at[0].set(jnp.where(n == 0, cur, buf[0])),
                                   state.iterates, current)
  played = (jnp.arange(num_rounds) < n).astype(jnp.float32)
  weights = jnp.where(n == 0, jax.nn.one_hot(0, num_rounds), played / jnp.maximum(n, 1))
  cvae = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (num_rounds,) + x.shape),
                                state.cvae_params)
  return {'members': bcq.PolicyParams(cvae=cvae, perturbation=members['perturbation'],
                                      choice=members['critic']),
          'weights': weights}


def init_state(networks: cbpl_networks.CBPLNetworks, config: cbpl_config.CBPLConfig,
               observation_size: int, action_size: int, key) -> TrainingState:
  """Fresh parameters, an empty iterate buffer and theta = 0."""
  opts = _optimizers(config)
  (actor_params, critic_params, cvae_params, fqe_state), key = learning_utils.init_params(
      key, observation_size, action_size, networks.perturbation.init, networks.critic.init,
      networks.cvae.init,
      lambda k, *_: fqe_lib.init(networks.fqe, opts.fqe, observation_size, action_size, k))
  k = config.num_rounds
  buffer = lambda tree: jax.tree_util.tree_map(lambda x: jnp.zeros((k,) + x.shape, x.dtype), tree)
  zeros = lambda shape=(): jnp.zeros(shape, jnp.float32)
  copy = learning_utils.copy_tree
  return TrainingState(
      cvae_params=cvae_params, cvae_opt=opts.cvae.init(cvae_params),
      actor_params=actor_params, actor_target=copy(actor_params),
      critic_params=critic_params, critic_target=copy(critic_params),
      actor_opt=opts.actor.init(actor_params), critic_opt=opts.critic.init(critic_params),
      fqe=fqe_state,
      iterates={'perturbation': buffer(actor_params), 'critic': buffer(critic_params)},
      reward_values=zeros((k,)), cost_values=zeros((k,)), multipliers=zeros((k,)),
      theta=zeros(), num_iterates=jnp.zeros((), jnp.int32), duality_gap=zeros(),
      mixture_reward_value=zeros(), mixture_cost_value=zeros(), stopped=jnp.zeros((), bool),
      key=key, steps=jnp.zeros((), jnp.int32))


class CBPLLearner(learning_utils.ScannedLearner):
  """Runs CBPL's schedule, one jitted call of `updates_per_call` updates per `step()`."""

  def __init__(self, networks: cbpl_networks.CBPLNetworks, config: cbpl_config.CBPLConfig,
               iterator: Iterator[types.Transition], observation_size: int,
               action_size: int, key):
    config.limit()  # A clear error now if the cost threshold is not set.
    self._config = config
    self._updates = {
        'cvae': learning_utils.make_scanned_update(make_cvae_step(networks, config)),
        'best_response': learning_utils.make_scanned_update(
            make_best_response_step(networks, config)),
        'evaluation': learning_utils.make_scanned_update(make_evaluation_step(networks, config)),
    }
    self._end_round = jax.jit(make_end_round(config))
    self._mixture = jax.jit(lambda s: mixture_params(s, config.num_rounds))
    self._cvae_calls = config.calls(config.cvae_steps)
    self._br_calls = config.calls(config.best_response_steps)
    self._round_calls = self._br_calls + config.calls(config.fqe_steps)
    super().__init__(
        iterator, config.updates_per_call, None,  # `current_update` picks the phase's call.
        learning_utils.jit_init_state(init_state, networks, config, observation_size,
                                      action_size, key))
    self._calls = 0         # Host copy of state.steps / updates_per_call: picks the phase.
    self._stopped = False   # Host copy of state.stopped, read once per round if needed.
    self._summary = jax.jit(lambda s: _metrics(s, config, PHASES.index('done')))

  def phase(self) -> str:
    """The phase the next `step()` runs: 'cvae', 'best_response', 'evaluation' or 'done'."""
    return self._schedule()[0]

  def _schedule(self):
    """(phase of the next call, whether that call ends a round)."""
    c = self._calls
    if c < self._cvae_calls:
      return 'cvae', False
    done_rounds, j = divmod(c - self._cvae_calls, self._round_calls)
    if done_rounds >= self._config.num_rounds or self._stopped:
      return 'done', False
    if j < self._br_calls:
      return 'best_response', False
    return 'evaluation', j == self._round_calls - 1

  def plan(self) -> learning_utils.CallPlan:
    """The current phase's call, the round end after a round's last call, or (after the
    schedule) no update and the game's figures."""
    phase, ends_round = self._schedule()
    if phase == 'done':
      return learning_utils.CallPlan(None, idle=self._summary)
    return learning_utils.CallPlan(self._updates[phase],
                                   after=self._end_round if ends_round else None)

  def lockstep_problem(self):
    if self._config.gap_tolerance is not None:
      return ('CBPL with gap_tolerance stops each seed at its own round (a value read from '
              'the device), so its seeds cannot share one program: train them one at a time')
    return None

  def _after_step(self) -> None:
    _, ends_round = self._schedule()  # Still the schedule of the call just run.
    self._calls += 1
    if ends_round and self._config.gap_tolerance is not None:
      self._stopped = bool(self._state.stopped)  # One flag read per round.

  def _variables(self):
    """'policy': the mixture {'members', 'weights'} (`mixture_params`); 'best_response': the
    round in progress as `bcq.PolicyParams`; 'iterate_values': the FQE values
    {'reward' [K], 'cost' [K], 'multiplier' [K], 'num_iterates', 'duality_gap'}; 'fqe': the
    FQE network's params, fitted to the policy of the last evaluation phase (members
    `fqe.SIGNALS`; the last iterate's once its round has ended)."""
    state = self._state
    return {
        'policy': lambda: self._mixture(state),
        'best_response': lambda: bcq.PolicyParams(
            cvae=state.cvae_params, perturbation=state.actor_params, choice=state.critic_params),
        'iterate_values': lambda: {
            'reward': state.reward_values, 'cost': state.cost_values,
            'multiplier': state.multipliers, 'num_iterates': state.num_iterates,
            'duality_gap': state.duality_gap},
        'fqe': lambda: state.fqe.params,
    }

  @property
  def current_update(self):
    """The jitted call of the next `step()`: (state, batches) -> (state, metrics); None if done."""
    return self._updates.get(self.phase())

  def restore(self, state) -> None:
    super().restore(state)
    self._calls = int(self._state.steps) // self._config.updates_per_call
    self._stopped = bool(self._state.stopped)
