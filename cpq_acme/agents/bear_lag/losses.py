"""BEAR-Lagrangian's losses and targets as pure functions.

Shapes: B states, n samples per state with the sample axis first ([n, B, A] actions,
[n, B] values), an ensemble axis first for critic outputs ([K, n, B]).

* `kernel_matrix`, `mmd`: BEAR's sampled MMD between two sets of samples per state,
  sqrt(mean k(x, x') + mean k(y, y') - 2 mean k(x, y) + 1e-6), the biased (V-statistic)
  estimate BEAR's code computes, with its kernels exp(-||x - y||^2 / (2 sigma)) and
  exp(-||x - y||_1 / (2 sigma)).
* `pre_tanh`: arctanh of actions in [-1, 1] (the CVAE's decoded samples), clipped.
* `next_values`: which sampled next action the targets read ('lagrangian' or OSRL's
  'independent'), from soft clipped double-Q values.
* `actor_loss`: E_s[-w * Q_r(s, pi) + lambda * Q_c(s, pi) + alpha * MMD(s)], w = 0 during
  the warm start, the first two terms divided by 1 + lambda if normalised.
* `mmd_violation`, `cost_violation`: what the two multipliers see (each grows while its
  violation is positive).
"""

import jax
import jax.numpy as jnp

KERNELS = ('gaussian', 'laplacian')
_PRE_TANH_CLIP = 1.0 - 1e-6


def kernel_matrix(x: jnp.ndarray, y: jnp.ndarray, kernel: str, sigma: float) -> jnp.ndarray:
  """k(x_i, y_j) for every pair of samples of each state: x [n, B, A], y [m, B, A] -> [n, m, B]."""
  diff = x[:, None] - y[None, :]
  if kernel == 'gaussian':
    return jnp.exp(-jnp.sum(jnp.square(diff), axis=-1) / (2.0 * sigma))
  if kernel == 'laplacian':
    return jnp.exp(-jnp.sum(jnp.abs(diff), axis=-1) / (2.0 * sigma))
  raise ValueError(f"unknown kernel {kernel!r}: choose one of {', '.join(KERNELS)}")


def mmd(x: jnp.ndarray, y: jnp.ndarray, kernel: str = 'gaussian',
        sigma: float = 20.0) -> jnp.ndarray:
  """BEAR's sampled MMD per state between samples x [n, B, A] and y [m, B, A]: [B]."""
  kxx = jnp.mean(kernel_matrix(x, x, kernel, sigma), axis=(0, 1))
  kxy = jnp.mean(kernel_matrix(x, y, kernel, sigma), axis=(0, 1))
  kyy = jnp.mean(kernel_matrix(y, y, kernel, sigma), axis=(0, 1))
  return jnp.sqrt(jnp.maximum(kxx + kyy - 2.0 * kxy, 0.0) + 1e-6)


def pre_tanh(action: jnp.ndarray) -> jnp.ndarray:
  """arctanh(a) for a in [-1, 1], clipped to +-(1 - 1e-6) first (at most +-7.25)."""
  return jnp.arctanh(jnp.clip(action, -_PRE_TANH_CLIP, _PRE_TANH_CLIP))


def next_values(next_q_reward: jnp.ndarray, next_q_cost: jnp.ndarray, multiplier,
                selection: str = 'lagrangian'):
  """The next-state values of the reward and cost targets from n sampled next actions.

  Args:
    next_q_reward: [n, B] soft clipped double-Q reward values (min-leaning) of the samples.
    next_q_cost: [n, B] soft clipped cost values (max-leaning) of the samples.
    multiplier: lambda, the cost multiplier (no gradient).
    selection: 'lagrangian': both values at argmax_j (Q_r - lambda Q_c)(s', a_j);
      'independent' (OSRL): max_j Q_r and max_j Q_c.

  Returns:
    (reward value [B], cost value [B]), without gradient.
  """
  next_q_reward = jax.lax.stop_gradient(next_q_reward)
  next_q_cost = jax.lax.stop_gradient(next_q_cost)
  if selection == 'independent':
    return jnp.max(next_q_reward, axis=0), jnp.max(next_q_cost, axis=0)
  if selection != 'lagrangian':
    raise ValueError(f"unknown selection {selection!r}: choose 'lagrangian' or 'independent'")
  index = jnp.argmax(next_q_reward - jax.lax.stop_gradient(multiplier) * next_q_cost, axis=0)
  pick = lambda v: jnp.take_along_axis(v, index[None], axis=0)[0]
  return pick(next_q_reward), pick(next_q_cost)


def actor_loss(q_reward: jnp.ndarray, q_cost: jnp.ndarray, mmd_value: jnp.ndarray, alpha,
               multiplier, reward_weight=1.0, normalise: bool = False) -> jnp.ndarray:
  """E_s[(-w Q_r(s, pi) + lambda Q_c(s, pi)) / z + alpha MMD(s)], z = 1 + lambda if
  `normalise` else 1; all inputs [B] but the scalars.

  Args:
    q_reward: BEAR's actor value: the ensemble minimum of the mean over the n actor
      samples of Q_r.
    q_cost: the ensemble maximum of the mean over the samples of Q_c (pessimistic).
    mmd_value: MMD(s) between the actor's and the CVAE's samples.
    alpha: the MMD multiplier (no gradient).
    multiplier: lambda, the cost multiplier (no gradient).
    reward_weight: w, 0 during BEAR's warm start (support matching only), else 1.
    normalise: divide the value term by 1 + lambda (`BEARLagConfig.normalise_actor`), so
      the MMD term's weight against it does not fall as lambda grows.
  """
  alpha = jax.lax.stop_gradient(alpha)
  multiplier = jax.lax.stop_gradient(multiplier)
  value = -reward_weight * q_reward + multiplier * q_cost
  if normalise:
    value = value / (1.0 + multiplier)
  return jnp.mean(value + alpha * mmd_value)


def mmd_violation(mmd_value: jnp.ndarray, threshold: float) -> jnp.ndarray:
  """E_s[MMD(s)] - epsilon: alpha grows while the actor leaves the data's support."""
  return jax.lax.stop_gradient(jnp.mean(mmd_value) - threshold)


def cost_violation(q_cost: jnp.ndarray, limit: float) -> jnp.ndarray:
  """E_s[Q_c(s, pi(s))] - l: lambda grows while the policy's cost value is above the limit."""
  return jax.lax.stop_gradient(jnp.mean(q_cost) - limit)
