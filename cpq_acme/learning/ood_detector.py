"""Checks that a CVAE's latent-KL test tells dataset actions from others (CPQ's detector).

CPQ flags an action a at state s as out of distribution when KL(q(z | s, a) || p(z)) >= d.
That only works if the CVAE encodes the actions: a posterior collapsed onto the prior
gives every pair the same KL, and flags then fall at random (on walker's data BCQ's MSE CVAE
kept 0 active dims: results/findings/cpq.md). So the detector
is measured, on held-out pairs, before the policy phase relies on it:

* active latent dims: dimensions whose mean posterior std is below `cvae.ACTIVE_STD`;
* the share of held-out dataset actions flagged (by construction of d as the q-quantile
  of the training pairs' KL, near 1 - q);
* the share of uniform-random actions at the same states flagged (a detector that sees
  flags nearly all of them);
* optionally, the share of another policy's actions at those states flagged.

`check` turns a report into the list of failed conditions; `DetectorError` is what a
learner raises, in one line, when it refuses to start its policy phase.
"""

from typing import List, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from cpq_acme import errors
from cpq_acme.learning import cvae as cvae_lib


class DetectorError(errors.RunError):
  """The OOD detector failed its checks (one-line message)."""


class DetectorReport(NamedTuple):
  threshold: float        # d
  active_dims: float      # latent dims with mean posterior std < ACTIVE_STD
  data_flagged: float     # share of held-out dataset actions with KL >= d
  uniform_flagged: float  # share of uniform-random actions at the same states flagged
  other_flagged: float    # share of the other actions (nan if none were given)

  def as_metrics(self, prefix: str = 'detector_'):
    return {prefix + k: float(v) for k, v in self._asdict().items()}


def measure(cvae: cvae_lib.CVAE, params, threshold, observation: np.ndarray,
            action: np.ndarray, key, other_action: Optional[np.ndarray] = None,
            num_uniform: int = 10, chunk: int = 4096, score: str = 'kl',
            decoder_std: float = 1.0) -> DetectorReport:
  """The detector's figures on held-out pairs (observation [N, O], action [N, A]).

  Uniform actions: `num_uniform` per state, in [-1, 1]^A. `other_action` [N, A], if
  given, is scored at the same states. `score` and `decoder_std`: `cvae.ood_score`'s.
  """
  def scores_and_std(o, a):
    mean, log_std = cvae.encode(params, o, a)
    return (cvae_lib.score_posterior(cvae, params, o, a, mean, log_std, score, decoder_std),
            jnp.exp(log_std))

  encode = jax.jit(scores_and_std)
  n = observation.shape[0]

  def kl_and_std(obs, act):
    kls, stds = [], []
    for start in range(0, n, chunk):
      kl, std = encode(obs[start:start + chunk], act[..., start:start + chunk, :])
      kls.append(np.asarray(kl))
      stds.append(np.asarray(std).reshape(-1, cvae.latent_size))
    return np.concatenate(kls, axis=-1), np.concatenate(stds, axis=0)

  data_kl, data_std = kl_and_std(observation, action)
  uniform = np.asarray(jax.random.uniform(key, (num_uniform, n, cvae.action_size),
                                          minval=-1.0, maxval=1.0), np.float32)
  uniform_kl, _ = kl_and_std(observation, uniform)
  other = float('nan')
  if other_action is not None:
    other_kl, _ = kl_and_std(observation, other_action)
    other = float(np.mean(other_kl >= threshold))
  return DetectorReport(
      threshold=float(threshold),
      active_dims=float(np.sum(np.mean(data_std, axis=0) < cvae_lib.ACTIVE_STD)),
      data_flagged=float(np.mean(data_kl >= threshold)),
      uniform_flagged=float(np.mean(uniform_kl >= threshold)), other_flagged=other)


def check(report: DetectorReport, quantile: float, min_uniform_flagged: float = 0.9,
          min_active_dims: int = 1, data_margin: float = 2.0) -> List[str]:
  """The conditions `report` fails (empty: the detector passes).

  Args:
    report: from `measure`.
    quantile: q of d (d is the q-quantile of the training pairs' KL).
    min_uniform_flagged: the share of uniform actions that must be flagged.
    min_active_dims: latent dimensions that must carry information.
    data_margin: held-out dataset actions may be flagged up to this many times 1 - q
      (more means d was measured on pairs the CVAE has memorised, or it drifted).
  """
  failures = []
  if report.active_dims < min_active_dims:
    failures.append(f'{report.active_dims:.0f} active latent dims (the CVAE collapsed onto its '
                    f'prior; need >= {min_active_dims})')
  if report.uniform_flagged < min_uniform_flagged:
    failures.append(f'{100 * report.uniform_flagged:.0f}% of uniform-random actions flagged '
                    f'(need >= {100 * min_uniform_flagged:.0f}%)')
  if report.data_flagged > data_margin * (1.0 - quantile):
    failures.append(f'{100 * report.data_flagged:.0f}% of held-out dataset actions flagged '
                    f'(need <= {100 * data_margin * (1 - quantile):.0f}%)')
  return failures
