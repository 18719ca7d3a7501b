"""CPQ's losses and targets as pure functions (Xu et al. 2022, Algorithm 1).

Shapes: B states, n sampled policy actions per state, an ensemble axis first for critic
outputs ([num_critics, B] or [num_critics, n, B]). Masks and flags are float arrays of
0s and 1s and carry no gradient.

The pieces:
* `safety_mask`: 1[Q_c <= q], the indicator I_safe of Eqs. 5 and 7.
* `ood_flags`: 1[KL(q(z | s, a) || p(z)) >= d], Algorithm 1's OOD test.
* `ood_cost_mean`: nu(s), the mean Q_c over the flagged actions only (0 if none).
* `cost_critic_loss`: TD regression on the data minus alpha * E_s[nu(s)] with nu from the
  *online* cost critic, so the penalty's gradient raises Q_c on OOD actions (optionally
  capped: no push above a cap).
* `alpha_violation`: what the Lagrange multiplier alpha sees: target - mean OOD Q_c
  (alpha grows while the OOD actions' cost values are below the target).
* `reward_target`, `cost_target`: the Bellman targets of Eqs. 5 and 4.
* `actor_loss`: -E[1[Q_c(s, pi(s)) <= q] Q_r(s, pi(s))] (Eq. 7), with an optional
  unsafe-cost term.
* `support_penalty`: E[max(score / d - 1, 0)], the actor's pull back into the data's
  support where the detector flags its action, and nothing inside it.
"""

import jax
import jax.numpy as jnp

from cpq_acme.learning import critics


def safety_mask(q_cost: jnp.ndarray, threshold) -> jnp.ndarray:
  """1[Q_c <= threshold] as floats, no gradient."""
  return jax.lax.stop_gradient((q_cost <= threshold).astype(jnp.float32))


def ood_flags(kl: jnp.ndarray, threshold) -> jnp.ndarray:
  """1[KL >= d] as floats, no gradient: which sampled actions are out of distribution."""
  return jax.lax.stop_gradient((kl >= threshold).astype(jnp.float32))


def ood_cost_mean(q_cost: jnp.ndarray, flags: jnp.ndarray) -> jnp.ndarray:
  """nu(s): the mean of Q_c over the flagged actions of each state, 0 where none is flagged.

  Args:
    q_cost: [..., n, B] cost values of the n sampled actions of each of B states.
    flags: [n, B] OOD flags (broadcast over leading ensemble axes of q_cost).

  Returns:
    [..., B]. Unflagged actions do not dilute the mean (OSRL averages over all n).
  """
  count = jnp.sum(flags, axis=0)
  return jnp.sum(flags * q_cost, axis=-2) / jnp.maximum(count, 1.0)


def cost_target(cost, discount, gamma, next_q_cost) -> jnp.ndarray:
  """y_c = c + gamma * discount * Q_c'(s', a' ~ pi); next_q_cost [B] (ensemble max taken)."""
  return critics.td_target(cost, discount, gamma, next_q_cost)


def reward_target(reward, discount, gamma, next_q_reward, next_q_cost,
                  threshold) -> jnp.ndarray:
  """Eq. 5: y_r = r + gamma * discount * 1[Q_c'(s', a') <= q] * min_i Q_r'_i(s', a').

  Args:
    reward, discount: [B]; discount is 0 at a terminal s' (then y_r = r).
    gamma: the CMDP discount.
    next_q_reward: [num_reward_critics, B] target reward values at (s', a' ~ pi).
    next_q_cost: [B] target cost value at (s', a') (ensemble max taken).
    threshold: q, the mask threshold.
  """
  mask = safety_mask(next_q_cost, threshold)
  next_value = mask * critics.ensemble_min(next_q_reward)
  return critics.td_target(reward, discount, gamma, next_value)


def cost_critic_loss(q_cost: jnp.ndarray, target: jnp.ndarray, q_cost_ood: jnp.ndarray,
                     flags: jnp.ndarray, alpha, cap=None) -> jnp.ndarray:
  """The cost critic's loss: TD regression minus alpha * E_s[nu(s)].

  Args:
    q_cost: [num_cost_critics, B] online Q_c(s, a) on the dataset pairs.
    target: [B] the TD target y_c (no gradient).
    q_cost_ood: [num_cost_critics, n, B] online Q_c(s, a_i) of the n sampled policy
      actions, computed with the parameters being differentiated: the penalty's gradient
      raises Q_c on the flagged actions.
    flags: [n, B] OOD flags of the sampled actions.
    alpha: the multiplier (no gradient).
    cap: None (the paper) or a value above which an OOD action's Q_c is pushed no further:
      the penalty uses min(Q_c, cap), whose gradient is 0 above the cap.

  Returns:
    The scalar loss (TD term averaged over the ensemble and batch, penalty averaged over
    the ensemble and the B states, states without flagged actions counting 0).
  """
  td = critics.regression_loss(q_cost, target)
  if cap is not None:
    q_cost_ood = jnp.minimum(q_cost_ood, cap)
  nu = ood_cost_mean(q_cost_ood, flags)
  return td - jax.lax.stop_gradient(alpha) * jnp.mean(nu)


def flagged_mean(values: jnp.ndarray, flags: jnp.ndarray):
  """(mean of `values` over flagged entries, any flagged): the batch-wide OOD mean, no gradient."""
  count = jnp.sum(flags)
  mean = jnp.sum(flags * values) / jnp.maximum(count, 1.0)
  return jax.lax.stop_gradient(mean), count > 0


def alpha_violation(q_cost_ood: jnp.ndarray, flags: jnp.ndarray, target) -> jnp.ndarray:
  """target - mean Q_c over all flagged (s, a_i) pairs; 0 if none is flagged.

  Fed to `lagrange.update`, which raises alpha while this is positive, i.e. while the OOD
  actions' cost values are below the target, and lowers it once they are above.

  Args:
    q_cost_ood: [n, B] pessimistic (ensemble-max) cost values of the sampled actions.
    flags: [n, B].
    target: the value to push the OOD cost values to.
  """
  mean, any_flagged = flagged_mean(q_cost_ood, flags)
  return jnp.where(any_flagged, target - mean, 0.0)


def actor_loss(q_reward: jnp.ndarray, q_cost: jnp.ndarray, threshold,
               cost_weight=0.0, vetoed=None) -> jnp.ndarray:
  """Eq. 7: -E[1[Q_c(s, a) <= q] Q_r(s, a)], a ~ pi(s), plus the optional cost term.

  Args:
    q_reward: [B] min over the reward critics at (s, a ~ pi).
    q_cost: [B] max over the cost critics at (s, a ~ pi).
    threshold: q.
    cost_weight: lambda of + lambda * 1[Q_c > q] * Q_c, a gradient towards lower cost where
      the action is unsafe (0: the paper's actor, which has no gradient there).
    vetoed: as `feasibility_actor_loss`'s.
  """
  mask, unsafe = split_mask(safety_mask(q_cost, threshold), vetoed)
  return jnp.mean(-mask * q_reward + cost_weight * unsafe * q_cost)


def feasibility_actor_loss(q_reward: jnp.ndarray, q_cost: jnp.ndarray,
                           threshold, vetoed=None) -> jnp.ndarray:
  """The feasibility-guided actor: maximise Q_r where the action is safe, minimise Q_c
  where it is not, each term scaled to unit size.

  E[1[Q_c <= q] (-Q_r) / |Q_r| + 1[Q_c > q] Q_c / |Q_c|], with |.| the batch means of the
  absolute values (no gradient), so neither critic's scale drowns the other's gradient
  (Q_r can be 10-100 times Q_c). Where Eq. 7 gives an unsafe action no gradient, this
  one leads it back down the cost critic towards the safe region (the feasibility-guided
  objectives of RCRL, Yu et al. 2022, and FISOR, Zheng et al. 2024).

  Args:
    q_reward: [B] min over the reward critics at (s, a ~ pi).
    q_cost: [B] max over the cost critics at (s, a ~ pi).
    threshold: q.
    vetoed: None, or [B] 1 where the detector flags the action (`CPQConfig.mask_critic`
      'plain'): it is neither safe nor led down Q_c, whose value there is extrapolated;
      the caller leads it back into the support (`support_penalty`).
  """
  mask, unsafe = split_mask(safety_mask(q_cost, threshold), vetoed)
  scale = lambda q: jax.lax.stop_gradient(jnp.mean(jnp.abs(q)) + 1e-6)
  return jnp.mean(-mask * q_reward / scale(q_reward) + unsafe * q_cost / scale(q_cost))


def split_mask(mask, vetoed):
  """(safe, unsafe) weights: the mask and its complement, both 0 at `vetoed` actions."""
  if vetoed is None:
    return mask, 1.0 - mask
  kept = 1.0 - jax.lax.stop_gradient(vetoed)
  return mask * kept, (1.0 - mask) * kept


def support_penalty(score: jnp.ndarray, threshold) -> jnp.ndarray:
  """E[max(score / d - 1, 0)]: 0 for every action the detector passes (score < d), and
  growing with how far past d a flagged action's score lies, in units of d.

  The support anchor (`CPQConfig.actor_support_weight`, as SPOT, Wu et al. 2022, holds
  its actor to a VAE's support): it leaves the actor free anywhere inside the data's
  support, where the clone anchor pulls it to one behaviour's actions.

  Args:
    score: [B] the detector's scores (`cvae.ood_score`, >= 0) of the actor's actions,
      differentiable in the actions.
    threshold: d > 0, the detector's threshold (no gradient).
  """
  d = jax.lax.stop_gradient(threshold)
  return jnp.mean(jax.nn.relu(score / d - 1.0))


def batch_quantile(values: jnp.ndarray, quantile: float) -> jnp.ndarray:
  """The quantile of all entries (OSRL's per-batch OOD threshold; no gradient)."""
  return jax.lax.stop_gradient(jnp.quantile(jnp.ravel(values), quantile))


def tracked_threshold(previous, batch_value, rate: float, first) -> jnp.ndarray:
  """Exponential average of a per-batch quantile; `first` (bool) starts it at the batch value."""
  return jnp.where(first, batch_value, (1.0 - rate) * previous + rate * batch_value)
