"""BCQ-L's targets and losses as pure functions.

Shapes: B states, n candidates per state ([n, B] values, already mixed over the critic
twins with `bcq.soft_clipped_min` / `soft_clipped_max`). Indices and multipliers carry no
gradient.

* `choose`: which candidate the policy takes: argmax of Q_r - lambda Q_c ('lagrangian'),
  or the best reward value among those with Q_c <= l ('safe_argmax').
* `targets`: the reward and cost Bellman targets, both read at the one candidate the
  policy chooses at s', so the critics evaluate the policy that acts. With lambda = 0
  the reward target is BCQ's r + gamma d max_j Q_r'(s', a_j).
* `actor_loss`: -E[Q_r(s, xi(s, a)) - lambda Q_c(s, xi(s, a))], divided by 1 + lambda.
* `cost_violation`: what the multiplier sees: E_s[Q_c(s, pi(s))] - l; lambda grows
  while it is positive.
"""

import jax
import jax.numpy as jnp

from cpq_acme.learning import bcq
from cpq_acme.learning import critics
from cpq_acme.agents.bcq_lag import config as bcq_lag_config


def lagrangian_score(q_reward: jnp.ndarray, q_cost: jnp.ndarray, multiplier) -> jnp.ndarray:
  """Q_r - lambda Q_c (lambda carries no gradient)."""
  return q_reward - jax.lax.stop_gradient(multiplier) * q_cost


def choose(q_reward: jnp.ndarray, q_cost: jnp.ndarray, multiplier, limit,
           rule: str = 'lagrangian') -> jnp.ndarray:
  """The chosen candidate of each state: [n, B] values -> int indices [B].

  Args:
    q_reward, q_cost: [n, B] (mixed) reward and cost values of the n candidates.
    multiplier: lambda.
    limit: l ('safe_argmax' only).
    rule: 'lagrangian' (argmax Q_r - lambda Q_c) or 'safe_argmax'
      (`bcq.safe_argmax_index`).
  """
  q_reward, q_cost = jax.lax.stop_gradient(q_reward), jax.lax.stop_gradient(q_cost)
  if rule == 'lagrangian':
    return bcq.argmax_index(lagrangian_score(q_reward, q_cost, multiplier))
  if rule == 'safe_argmax':
    return bcq.safe_argmax_index(q_reward, q_cost, limit)
  raise bcq_lag_config.BCQLagConfigError(
      f"unknown selection rule {rule!r}: choose one of {', '.join(bcq_lag_config.SELECTION_RULES)}")


def targets(reward, cost, discount, gamma, next_q_reward: jnp.ndarray,
            next_q_cost: jnp.ndarray, index: jnp.ndarray):
  """(y_r, y_c): r + gamma d Q_r'(s', a*) and c + gamma d Q_c'(s', a*), no gradient.

  Args:
    reward, cost, discount: [B]; discount is 0 at a terminal s' (then y = r, c).
    gamma: the CMDP discount.
    next_q_reward, next_q_cost: [n, B] target values of the n candidates at s'.
    index: [B] the candidate a* the policy chooses at s' (`choose`).
  """
  y_r = critics.td_target(reward, discount, gamma, bcq.take(next_q_reward, index))
  y_c = critics.td_target(cost, discount, gamma, bcq.take(next_q_cost, index))
  return jax.lax.stop_gradient(y_r), jax.lax.stop_gradient(y_c)


def actor_loss(q_reward: jnp.ndarray, q_cost: jnp.ndarray, multiplier,
               normalise: bool = True) -> jnp.ndarray:
  """-E[Q_r - lambda Q_c] at the perturbed actions [B], divided by 1 + lambda if `normalise`."""
  multiplier = jax.lax.stop_gradient(multiplier)
  loss = -jnp.mean(lagrangian_score(q_reward, q_cost, multiplier))
  return loss / (1.0 + multiplier) if normalise else loss


def cost_violation(q_cost_policy: jnp.ndarray, limit) -> jnp.ndarray:
  """E_s[Q_c(s, pi(s))] - l from the policy's cost values [B]: positive when violated."""
  return jax.lax.stop_gradient(jnp.mean(q_cost_policy) - limit)
