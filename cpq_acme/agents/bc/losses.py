"""BC's losses as pure functions: squared error (deterministic) and negative log-likelihood."""

import jax.numpy as jnp

from cpq_acme.learning import networks as core_networks


def mse_loss(predicted: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
  """Mean over batch and action dimensions of (pi(s) - a)^2 (OSRL's F.mse_loss)."""
  return jnp.mean(jnp.square(predicted - action))


def nll_loss(dist: core_networks.GaussianParams, action: jnp.ndarray,
             action_clip: float) -> jnp.ndarray:
  """-E[log pi(a | s)] of a tanh-Gaussian, data actions clipped to +-(1 - action_clip)."""
  return core_networks.tanh_gaussian_nll(dist, action, action_clip)
