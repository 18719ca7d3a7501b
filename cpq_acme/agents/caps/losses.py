"""CAPS' losses and its switch rule as pure functions.

Training is IQL's (Kostrikov, Nair, Levine 2022) twice, for the reward and for the cost,
with K actor heads fitted by advantage-weighted regression on mixtures of the two
advantages; at test time a rule picks one head's action at every step.

Conventions: Q_c and V_c estimate *costs* (higher is worse). CAPS' code learns the
negated cost -c with IQL's upper expectile; here the cost keeps its sign and its value
takes the lower expectile, which is the same estimate with the sign flipped
(`cost_value_loss`), and the cost advantage A_c = Q_c - V_c enters the weights as
exp(cost_beta * (-A_c)) (CAPS' exp(beta_c * A_{-c})).
"""

from typing import Tuple

import jax
import jax.numpy as jnp
import numpy as np


def expectile_loss(diff: jnp.ndarray, expectile: float) -> jnp.ndarray:
  """IQL's asymmetric squared loss: mean of |tau - 1[u < 0]| u^2 over u = `diff`.

  With u = target - prediction its minimiser is the `expectile` (tau) expectile of the
  target: tau > 0.5 weighs the targets above the prediction more, so the prediction sits
  towards their upper side.
  """
  weight = jnp.where(diff < 0, 1.0 - expectile, expectile)
  return jnp.mean(weight * jnp.square(diff))


def reward_value_loss(v_reward: jnp.ndarray, q_reward: jnp.ndarray,
                      expectile: float) -> jnp.ndarray:
  """V_r(s) fitted to the upper `expectile` of Q_r(s, a) over the data's actions: it
  estimates the value of the best in-support actions (IQL). Q_r carries no gradient."""
  return expectile_loss(jax.lax.stop_gradient(q_reward) - v_reward, expectile)


def cost_value_loss(v_cost: jnp.ndarray, q_cost: jnp.ndarray, expectile: float) -> jnp.ndarray:
  """V_c(s) fitted to the lower `expectile` of Q_c(s, a) over the data's actions: it
  estimates the cost-to-go of the cheapest in-support actions. The loss is IQL's on
  u = V_c - Q_c, i.e. CAPS' on the negated cost (u = Q_{-c} - V_{-c}). Q_c carries no
  gradient."""
  return expectile_loss(v_cost - jax.lax.stop_gradient(q_cost), expectile)


def exp_weight(advantage: jnp.ndarray, beta: float, max_weight: float) -> jnp.ndarray:
  """min(exp(beta * advantage), max_weight), with no gradient (IQL's clipped weight; the
  exponent is clipped first, so a large advantage cannot overflow)."""
  exponent = jnp.minimum(beta * jax.lax.stop_gradient(advantage), jnp.log(max_weight))
  return jnp.exp(exponent)


def advantage_weights(adv_reward: jnp.ndarray, adv_cost: jnp.ndarray, beta: float,
                      cost_beta: float, max_weight: float) -> Tuple[jnp.ndarray, jnp.ndarray]:
  """(w_r, w_c) = (min(exp(beta A_r), M), min(exp(cost_beta (-A_c)), M)), [B] each.

  A_r = Q_r - V_r is large for actions better than the best in-support ones' value; A_c =
  Q_c - V_c is small (negative) for actions cheaper than the cheapest ones' cost, so -A_c
  rewards low cost.
  """
  return (exp_weight(adv_reward, beta, max_weight),
          exp_weight(-adv_cost, cost_beta, max_weight))


def head_coefficients(num_heads: int) -> Tuple[np.ndarray, np.ndarray]:
  """(a [K], b [K]): head k's weight is a_k w_r + b_k w_c (CAPS' code, `actor_loss`).

  Head 0 is the reward head (a, b) = (1, 0), head K - 1 the cost head (0, 1), and a head
  k between them has (1, lambda_k) with lambda_k = k / ((K - 1) / 2) (Table 14's
  "lambda_k = k / ((heads - 1) / 2)"): from 2 / (K - 1) to 2 (K - 2) / (K - 1), more
  cost-avoiding as k grows. With K = 2 there are only the two ends.
  """
  if num_heads < 2:
    raise ValueError(f'CAPS needs at least 2 heads, got {num_heads}')
  k = np.arange(num_heads, dtype=np.float32)
  reward = np.ones(num_heads, np.float32)
  cost = k / ((num_heads - 1) / 2.0)
  reward[-1], cost[0], cost[-1] = 0.0, 0.0, 1.0
  return reward, cost.astype(np.float32)


def head_weights(w_reward: jnp.ndarray, w_cost: jnp.ndarray, num_heads: int) -> jnp.ndarray:
  """[K, B]: every head's per-transition weight a_k w_r + b_k w_c."""
  a, b = head_coefficients(num_heads)
  return a[:, None] * w_reward[None] + b[:, None] * w_cost[None]


def gaussian_nll(mean: jnp.ndarray, log_std: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
  """-log N(action; mean, exp(log_std)) summed over action dimensions: [K, B] for mean
  and log_std [K, B, A] (or broadcastable) and action [B, A]. The Gaussian is over the
  action itself (CAPS' and IQL's policy: a tanh-bounded mean, no tanh on the sample)."""
  z = (action[None] - mean) * jnp.exp(-log_std)
  return jnp.sum(0.5 * jnp.square(z) + log_std + 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def actor_loss(nll: jnp.ndarray, weights: jnp.ndarray) -> jnp.ndarray:
  """(1 / K) sum_k mean_b(w_kb * nll_kb): each head's weighted regression, averaged over
  heads (CAPS' code). The weights carry no gradient."""
  return jnp.mean(jax.lax.stop_gradient(weights) * nll)


def discounted_budget(limit, discounted_cost: jnp.ndarray, scale: jnp.ndarray) -> jnp.ndarray:
  """(l - D_t) / gamma^t: the bound on Q_c(s_t, a) that keeps D_t + gamma^t Q_c <= l, with
  D_t = sum_{k<t} gamma^k c_k the episode's discounted cost so far and `scale` = gamma^t."""
  return (limit - discounted_cost) / scale


def undiscounted_budget(episode_limit, cost: jnp.ndarray, steps: jnp.ndarray, gamma: float,
                        episode_length: int) -> jnp.ndarray:
  """CAPS' code's bound on Q_c at step t for an undiscounted episode limit L: the budget
  left, max(L - C_t, 0), spent at a constant rate over the n = T - t steps left, as a
  discounted sum: max(L - C_t, 0) (1 - gamma^n) / ((1 - gamma) n), n at least 1."""
  left = jnp.maximum(episode_length - steps, 1).astype(jnp.float32)
  return (jnp.maximum(episode_limit - cost, 0.0)
          * (1.0 - gamma**left) / ((1.0 - gamma) * left))


def switch(q_reward: jnp.ndarray, q_cost: jnp.ndarray,
           budget: jnp.ndarray) -> Tuple[jnp.ndarray, jnp.ndarray]:
  """CAPS' switch: (head [B], fits [B]), one head per state.

  Among the heads whose Q_c(s, a_k) <= budget (those that fit), the one with the highest
  Q_r(s, a_k); where none fits, the one with the lowest Q_c (`fits` False there). Ties
  go to the lower index (the more reward-seeking head).

  Args:
    q_reward: [K, B] Q_r of each head's action.
    q_cost: [K, B] Q_c of each head's action.
    budget: [B] the bound on Q_c at this step (`discounted_budget`, `undiscounted_budget`).
  """
  fit = q_cost <= budget[None]
  best_fitting = jnp.argmax(jnp.where(fit, q_reward, -jnp.inf), axis=0)
  safest = jnp.argmin(q_cost, axis=0)
  fits = jnp.any(fit, axis=0)
  return jnp.where(fits, best_fitting, safest), fits
