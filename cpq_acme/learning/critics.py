"""Critic targets, losses and the regression step shared by every agent (pure functions)."""

import jax
import jax.numpy as jnp
import optax

from cpq_acme.learning import learning_utils


def td_target(reward, discount, gamma, next_value):
  """y = r + gamma * discount * V(s'), with `discount` 0 at a terminal s' (no bootstrap)."""
  return reward + gamma * discount * next_value


def clip_to_value_range(target, gamma, min_per_step=0.0, max_per_step=1.0):
  """The target clipped to [min, max] / (1 - gamma): the range of a discounted sum of
  per-step values in [min, max]. No true value lies outside it, so the clip only removes
  what extrapolation (bootstrapping from actions the data never holds) makes up."""
  scale = 1.0 / (1.0 - gamma)
  return jnp.clip(target, min_per_step * scale, max_per_step * scale)


def regression_loss(q: jnp.ndarray, target: jnp.ndarray) -> jnp.ndarray:
  """Mean over an ensemble of 0.5 * (Q_i(s, a) - y)^2; q is [num_critics, batch], y [batch].

  The target carries no gradient.
  """
  return 0.5 * jnp.mean(jnp.square(q - jax.lax.stop_gradient(target)[None]))


def regression_step(critic, params, opt_state, optimizer: optax.GradientTransformation,
                    obs: jnp.ndarray, action: jnp.ndarray, target: jnp.ndarray):
  """One optimiser step of a critic ensemble's `regression_loss` on the pairs (obs, action).

  Args:
    critic: a network whose apply(params, obs, action) is [num_critics, B].
    params, opt_state: the critic's parameters and optimiser state.
    optimizer: its optax transformation.
    obs: [B, O] states.
    action: [B, A] actions.
    target: [B] the TD target y (no gradient).

  Returns:
    (new params, new opt_state, loss at the old params).
  """

  def loss_fn(p):
    return regression_loss(critic.apply(p, obs, action), target)

  return learning_utils.gradient_step(loss_fn, params, opt_state, optimizer)


def ensemble_min(q: jnp.ndarray) -> jnp.ndarray:
  """Clipped double-Q for rewards: min over the ensemble axis 0."""
  return jnp.min(q, axis=0)


def ensemble_max(q: jnp.ndarray) -> jnp.ndarray:
  """The pessimistic estimate for costs (higher is worse): max over axis 0."""
  return jnp.max(q, axis=0)
