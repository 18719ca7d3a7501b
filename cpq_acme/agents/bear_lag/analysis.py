"""What the analyses of a saved run need of BEAR-L, reached through `registry.analysis_hooks`.

`cpq_acme.analyses.target_bias` and `cpq_acme.analyses.support_gap` hold what the analyses
share with BCQ-L; this module, the figures only BEAR-L has: how its cost targets pick among
the target actor's samples, and its actor's figures against the data and the behaviour
model (its MMD, its multiplier alpha). Every function here is jax-traceable where it says so.
"""

from cpq_acme.learning import lagrange
from cpq_acme.agents.bear_lag import learning
from cpq_acme.agents.bear_lag import losses


def target_bias_parts(config, networks):
  """(the weight of the cost critics' soft clipped max, the targets' selection rule's name,
  next_values), where next_values(state, multiplier, next_obs, key) -> ([n, B] the target
  actor's samples' target Q_c at s', [B] the one the targets use), chosen by
  `losses.next_values` as the update does. jax-traceable."""

  def next_values(state, multiplier, next_obs, key):
    next_qr, next_qc = learning.sampled_next_values(networks, config, state, next_obs, key)
    _, used = losses.next_values(next_qr, next_qc, multiplier, config.target_selection)
    return next_qc, used

  return config.ensemble_mix, config.target_selection, next_values


def support_gap_samples(config) -> int:
  """Actor and CVAE samples a state by default: `num_mmd_samples`, what the constraint read."""
  return config.num_mmd_samples


def support_gap_actor(config, networks, samples):
  """BEAR-L's actor, a distribution: (figures, scalars).

  figures(state, obs, decoded, mode, action, data_raw, key) -> {name: per-state array}: the
  actor's std (`spread`), its mean against the CVAE's decoding at z = 0 (`actor_cvae_gap`),
  the MMD of `samples` actor samples against the CVAE's pre-tanh decodings `decoded` [n, B, A]
  (`mmd_cvae`), and, where the data's action `action` [B, A] is given (not None; `data_raw`
  its pre-tanh value), the mean's gap to it, the samples' and the mean's MMD to it and
  |tanh(mean) - a| (`mean_gap`, `mmd_data`, `mmd_mean`, `action_mean_gap`); `mode` [B, A] is
  the CVAE's pre-tanh decoding at z = 0. jax-traceable. scalars(state) -> {'alpha': the
  MMD's multiplier}.
  """
  import jax.numpy as jnp

  mmd = lambda x, y: losses.mmd(x, y, config.kernel, config.mmd_sigma)

  def figures(state, obs, decoded, mode, action, data_raw, key):
    dist = networks.policy.apply(state.policy_params, obs)
    _, raw = learning.sample_actions(dist, key, samples)                 # [n, B, A]
    parts = {'spread': jnp.exp(dist.log_std), 'actor_cvae_gap': dist.mean - mode,
             'mmd_cvae': mmd(decoded, raw)}
    if action is not None:
      parts.update({
          'mean_gap': dist.mean - data_raw, 'mmd_data': mmd(data_raw[None], raw),
          'mmd_mean': mmd(data_raw[None], dist.mean[None]),
          'action_mean_gap': jnp.abs(jnp.tanh(dist.mean) - action)})
    return parts

  def scalars(state):
    return {'alpha': float(lagrange.value(state.alpha, config.alpha))}

  return figures, scalars
