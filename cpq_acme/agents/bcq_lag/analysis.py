"""What the analyses of a saved run need of BCQ-L, reached through `registry.analysis_hooks`.

`cpq_acme.analyses.target_bias` and `cpq_acme.analyses.support_gap` hold what the analyses
share with BEAR-L; this module, how BCQ-L's cost targets pick among its candidates, and that
its actor (CVAE decodings moved by a bounded perturbation) is not a distribution.
"""

from cpq_acme.learning import bcq
from cpq_acme.agents.bcq_lag import learning
from cpq_acme.agents.bcq_lag import losses


def target_bias_parts(config, networks):
  """(the weight of the cost critics' soft clipped max, the selection rule's name,
  next_values), where next_values(state, multiplier, next_obs, key) -> ([n, B] the
  decoded-and-perturbed candidates' target Q_c at s', [B] the one the targets use), chosen
  by `losses.choose` as the update does. jax-traceable."""

  def next_values(state, multiplier, next_obs, key):
    next_qr, next_qc = learning.sampled_next_values(networks, config, state, state.cvae_params,
                                                    next_obs, key)
    index = losses.choose(next_qr, next_qc, multiplier, config.limit(), config.selection_rule)
    return next_qc, bcq.take(next_qc, index)

  return config.lmbda, config.selection_rule, next_values


def support_gap_samples(config) -> int:
  """CVAE samples a state by default: `num_sampled_actions`, as the targets decode."""
  return config.num_sampled_actions


def support_gap_actor(config, networks, samples):
  """None: BCQ-L's actor is no distribution, so its rows leave the actor's figures empty."""
  del config, networks, samples
  return None
