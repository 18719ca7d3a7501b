"""Fitted Q Evaluation (FQE) of a fixed policy's reward and cost values from a dataset.

FQE (Le, Voloshin, Yue, ICML 2019, Algorithm 3) estimates the value of a policy pi that
did not collect the data: Q_0 = 0, then repeatedly Q_{k+1} = argmin_Q E_D[(Q(s, a) -
(x + gamma * d * Q_k(s', pi(s'))))^2] for a per-step signal x (the reward, a cost).
Here each Q_k is a neural network and "repeatedly solve the regression to convergence"
is the usual deep-RL form of it: one Adam step per batch towards targets computed with a
Polyak-averaged target network (tau), which is FQE with a soft hand-over from Q_k to
Q_{k+1}. One network has one independent member per signal ([num_signals, B] outputs,
`cpq_acme.learning.networks.critic_ensemble`), so the reward value and the cost value of pi are
estimated together: member 0 regresses on the reward, member 1 on the cost.

The value estimate is the dataset-state value E_{s ~ D}[Q(s, pi(s))] (over the batch's
states s, not its next states, so it exists in one-step problems where every s' is
terminal), tracked as an exponential average over batches (rate `estimate_rate`, started
at the first batch). The data carry no initial-state marks, and for dm_control's
1000-step episodes with gamma = 0.99 the value of a state visited by the behaviour
policies is close to that of an initial state; it is also the quantity the suite's
Lagrangian agents constrain, E_s[Q_c(s, pi(s))] <= l.

Pieces:
* pure functions `targets`, `loss` and `dataset_value`;
* `init` and `make_update_step(...)`: one pure FQE update `(state, policy_params, batch,
  key) -> (state, metrics)` that a learner embeds in its own jitted scan (CBPL does);
* `make_scanned_evaluation(update, policy_params)`: the same update alone, for FQE of one
  fixed policy (benchmarks, tests): a jitted scan over stacked batches, key in the carry.
"""

from typing import Callable, NamedTuple, Sequence

import haiku as hk
import jax
import jax.numpy as jnp
import optax

from cpq_acme.learning import learning_utils
from cpq_acme.learning import networks as core_networks
from cpq_acme import types

# Member order of the FQE network and of `FQEState.estimate`.
SIGNALS = ('reward', 'cost')

# policy(policy_params, key, obs [N, O]) -> actions [N, A].
PolicyFn = Callable[[types.Params, jnp.ndarray, jnp.ndarray], jnp.ndarray]


class FQEState(NamedTuple):
  params: types.Params
  target_params: types.Params
  opt_state: optax.OptState
  estimate: jnp.ndarray   # [num_signals]: the tracked E_s[Q(s, pi(s))].
  steps: jnp.ndarray      # FQE updates since `init` (the estimate restarts at 0).


def make_network(hidden: Sequence[int] = (256, 256),
                 num_signals: int = len(SIGNALS)) -> hk.Transformed:
  """(obs [..., O], action [..., A]) -> [num_signals, ...]: one independent member per signal."""
  return core_networks.critic_ensemble(num_signals, tuple(hidden), name='fqe')


def signals(batch: types.Transition) -> jnp.ndarray:
  """The per-step signals of a batch in `SIGNALS` order: [2, B]."""
  return jnp.stack([batch.reward, batch.cost], axis=0)


def targets(signal: jnp.ndarray, discount: jnp.ndarray, gamma: float,
            next_q: jnp.ndarray) -> jnp.ndarray:
  """y_k = x_k + gamma * d * Q'_k(s', pi(s')); signal and next_q [K, B], discount [B].

  `discount` is 0 where s' is terminal, so there y = x.
  """
  return jax.lax.stop_gradient(signal + gamma * discount[None] * next_q)


def loss(q: jnp.ndarray, target: jnp.ndarray) -> jnp.ndarray:
  """0.5 * mean over members and batch of (Q_k(s, a) - y_k)^2; the target has no gradient."""
  return 0.5 * jnp.mean(jnp.square(q - jax.lax.stop_gradient(target)))


def dataset_value(q_policy: jnp.ndarray) -> jnp.ndarray:
  """E_s[Q_k(s, pi(s))] over the batch's states: [K, B] -> [K]."""
  return jnp.mean(q_policy, axis=-1)


def init(network: hk.Transformed, optimizer: optax.GradientTransformation,
         observation_size: int, action_size: int, key) -> FQEState:
  """Fresh FQE parameters (the target a copy), optimiser state and estimate."""
  params = network.init(key, jnp.zeros((1, observation_size), jnp.float32),
                        jnp.zeros((1, action_size), jnp.float32))
  num = network.apply(params, jnp.zeros((1, observation_size), jnp.float32),
                      jnp.zeros((1, action_size), jnp.float32)).shape[0]
  return FQEState(params=params, target_params=learning_utils.copy_tree(params),
                  opt_state=optimizer.init(params), estimate=jnp.zeros((num,), jnp.float32),
                  steps=jnp.zeros((), jnp.int32))


def make_update_step(network: hk.Transformed, policy: PolicyFn,
                     optimizer: optax.GradientTransformation, gamma: float, tau: float,
                     estimate_rate: float):
  """The pure FQE update of a fixed policy.

  Args:
    network: from `make_network`.
    policy: policy(policy_params, key, obs [N, O]) -> actions [N, A]; jittable. It is
      called once per update on the concatenated [s; s'] (2B states).
    optimizer: the FQE network's optimiser.
    gamma: the discount.
    tau: the target network's Polyak rate.
    estimate_rate: the value estimate's averaging rate.

  Returns:
    update(state, policy_params, batch, key) -> (state, metrics) with metrics
    'fqe_loss', 'fqe_reward_value', 'fqe_cost_value' (the tracked estimates).
  """

  def update(state: FQEState, policy_params, batch: types.Transition, key):
    obs, next_obs = batch.observation, batch.next_observation
    b = obs.shape[0]
    actions = jax.lax.stop_gradient(
        policy(policy_params, key, jnp.concatenate([obs, next_obs], axis=0)))
    next_q = network.apply(state.target_params, next_obs, actions[b:])
    y = targets(signals(batch), batch.discount, gamma, next_q)

    def loss_fn(params):
      q = network.apply(params, obs, batch.action)
      return loss(q, y)

    params, opt_state, value = learning_utils.gradient_step(loss_fn, state.params,
                                                            state.opt_state, optimizer)
    batch_value = dataset_value(network.apply(params, obs, actions[:b]))
    estimate = jnp.where(state.steps == 0, batch_value,
                         (1.0 - estimate_rate) * state.estimate + estimate_rate * batch_value)
    new_state = FQEState(params=params,
                         target_params=core_networks.soft_update(state.target_params, params, tau),
                         opt_state=opt_state, estimate=estimate, steps=state.steps + 1)
    metrics = {'fqe_loss': value, 'fqe_reward_value': estimate[0],
               'fqe_cost_value': estimate[1]}
    return new_state, metrics

  return update


def make_scanned_evaluation(update: Callable, policy_params) -> Callable:
  """jit((state, key), batches [K, B, ...]) -> ((state, key), metrics of the last update):
  K updates of `make_update_step`'s `update` for the fixed `policy_params`, a fresh key
  split from the carry's for each (`learning_utils.make_scanned_update`)."""

  def step(carry, batch):
    state, key = carry
    key, k = jax.random.split(key)
    state, metrics = update(state, policy_params, batch, k)
    return (state, key), metrics

  return learning_utils.make_scanned_update(step)
