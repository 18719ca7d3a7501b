"""SAC's own losses as pure functions: the actor and the temperature.

Critic targets and regression losses are shared and live in `cpq_acme.learning.critics`.
"""

import jax
import jax.numpy as jnp


def actor_loss(log_prob, q_reward, q_cost, alpha, lagrange_multiplier) -> jnp.ndarray:
  """E[alpha log pi - (Q_r - lambda Q_c) / (1 + lambda)].

  The division by (1 + lambda) keeps the actor's gradient scale bounded as lambda
  grows (as Stooke et al.'s PID Lagrangian does); with lambda = 0 this is plain SAC's
  actor loss.
  """
  penalised = -q_reward + lagrange_multiplier * q_cost
  return jnp.mean(alpha * log_prob + penalised / (1.0 + lagrange_multiplier))


def temperature_loss(log_alpha, log_prob, target_entropy) -> jnp.ndarray:
  """SAC's automatic temperature: alpha grows while the entropy is below target."""
  return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))
