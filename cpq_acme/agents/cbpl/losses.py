"""CBPL's pieces as pure functions (Le, Voloshin, Yue, ICML 2019, Algorithm 2).

The game: the policy player maximises the Lagrangian L(pi, lambda) = R(pi) - lambda
(C(pi) - l), the multiplier player minimises it over lambda in [0, B] (the paper's B times
the simplex with a slack coordinate, for its one constraint here: the torque cost). R and
C are discounted values estimated by FQE.

* `lagrangian_reward`: r - lambda c, the reward of the best response.
* `bcq_target`, `actor_loss`: the best response's BCQ critic target and actor loss.
* `multiplier`: lambda = B exp(theta) / (1 + exp(theta)), the online learner's play.
* `violation`, `eg_update`: the exponentiated-gradient step theta += eta (C - l) (or the
  relative violation (C - l) / l).
* `lagrangian`, `duality_gap`: the Lagrangian of values and the stopping rule's gap.
"""

import jax
import jax.numpy as jnp

from cpq_acme.learning import bcq
from cpq_acme.learning import critics


def lagrangian_reward(reward: jnp.ndarray, cost: jnp.ndarray, multiplier) -> jnp.ndarray:
  """r - lambda c (reward, cost [B]; lambda a scalar, no gradient)."""
  return reward - jax.lax.stop_gradient(multiplier) * cost


def bcq_target(reward: jnp.ndarray, discount: jnp.ndarray, gamma: float,
               next_q: jnp.ndarray, lmbda: float) -> jnp.ndarray:
  """BCQ's target y = r + gamma d max_j [lmbda min_k + (1 - lmbda) max_k] Q'_k(s', a_j).

  Args:
    reward: [B] the (Lagrangian) reward.
    discount: [B], 0 where s' is terminal (then y = r).
    gamma: the discount.
    next_q: [K, n, B] target critic values of the n candidates of each s'.
    lmbda: the soft clipped double-Q weight.
  """
  values = bcq.soft_clipped_min(next_q, lmbda)                      # [n, B]
  best = bcq.take(values, bcq.argmax_index(values))                   # [B]
  return jax.lax.stop_gradient(critics.td_target(reward, discount, gamma, best))


def actor_loss(q_first: jnp.ndarray) -> jnp.ndarray:
  """BCQ's perturbation loss -E_s[Q_1(s, xi(s, a))], a ~ CVAE(s); q_first [B]."""
  return -jnp.mean(q_first)


def multiplier(theta: jnp.ndarray, bound: float) -> jnp.ndarray:
  """lambda = B exp(theta) / (1 + exp(theta)), in [0, B] (elementwise).

  The softmax over theta and the slack coordinate's 0, so theta = 0 gives lambda = B / 2.
  """
  logits = jnp.stack([theta, jnp.zeros_like(theta)])
  return bound * jax.nn.softmax(logits, axis=0)[0]


def violation(cost_value: jnp.ndarray, limit, normalise: bool) -> jnp.ndarray:
  """C - l, or (C - l) / l when `normalise` (l > 0): what the online learner sees."""
  gap = cost_value - limit
  return gap / limit if normalise else gap


def eg_update(theta: jnp.ndarray, violation_value: jnp.ndarray, learning_rate: float):
  """Exponentiated gradient on the multipliers: theta += eta * violation (grows if C > l)."""
  return theta + learning_rate * violation_value


def lagrangian(reward_value, cost_value, multiplier_value, limit) -> jnp.ndarray:
  """L(pi, lambda) = R(pi) - lambda (C(pi) - l), elementwise."""
  return reward_value - multiplier_value * (cost_value - limit)


def duality_gap(reward_values: jnp.ndarray, cost_values: jnp.ndarray, multipliers: jnp.ndarray,
                mask: jnp.ndarray, limit, bound: float):
  """The stopping rule's gap of the mixture of the iterates so far, and its values.

  Args:
    reward_values: [K] FQE reward values of the iterates.
    cost_values: [K] FQE cost values.
    multipliers: [K] the lambda each iterate answered.
    mask: [K] 1 for the iterates played so far (at least one), else 0.
    limit: l.
    bound: B.

  Returns:
    (gap, mixture reward value, mixture cost value). With pi_hat the uniform mixture
    (its values are the iterates' mean, values being linear in the mixture) and
    lambda_hat the multipliers' mean: gap = max_i L(pi_i, lambda_hat) - min_lambda
    L(pi_hat, lambda), the minimum at lambda = 0 or B: R_hat - B max(0, C_hat - l). The
    best iterate stands in for the best response to lambda_hat. The gap is >= 0.
  """
  weights = mask / jnp.maximum(jnp.sum(mask), 1.0)
  reward_hat = jnp.sum(weights * reward_values)
  cost_hat = jnp.sum(weights * cost_values)
  lambda_hat = jnp.sum(weights * multipliers)
  primal = jnp.max(jnp.where(mask > 0, lagrangian(reward_values, cost_values, lambda_hat, limit),
                             -jnp.inf))
  dual = reward_hat - bound * jnp.maximum(0.0, cost_hat - limit)
  return primal - dual, reward_hat, cost_hat
