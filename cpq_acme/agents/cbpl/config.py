"""CBPL's hyperparameters: Constrained Batch Policy Learning (Le, Voloshin, Yue, ICML 2019).

Written from the paper ("Batch Policy Learning under Constraints", Algorithm 2; no public
continuous-control implementation exists). The best-response learner is BCQ (Fujimoto,
Meger, Precup 2019; `cpq_acme.learning.bcq`), whose fields and defaults are
`bcq.BCQConfig`'s, as BCQ-L's; the evaluation step is Fitted Q Evaluation
(`cpq_acme.learning.fqe`).
"""

import dataclasses
import math
from typing import Dict, Optional, Tuple

from cpq_acme import errors
from cpq_acme.utils import config_utils
from cpq_acme.learning import bcq


class CBPLConfigError(errors.ConfigError):
  """A CBPLConfig field with an impossible value (one-line message)."""


@dataclasses.dataclass(frozen=True)
class CBPLConfig(bcq.BCQConfig):
  """Hyperparameters of CBPL. Each default says where it comes from.

  The schedule: `cvae_steps` updates of the shared behaviour model, then `num_rounds`
  rounds of `best_response_steps` BCQ updates on the reward r - lambda_k c followed by
  `fqe_steps` FQE updates of that round's policy; the defaults sum to 500k updates, the
  suite's training budget (`offline_training.OfflineConfig.num_steps`). Each phase is
  rounded up to whole jitted calls of `updates_per_call` updates.

  The best response's hyperparameters (the widths, phi, lmbda, beta, the step sizes,
  batch size, discount, tau, the numbers of candidates) are the fields of `bcq.BCQConfig`,
  with its defaults, as BCQ-L's; batch_size serves every phase, num_eval_actions both FQE's
  policy and the evaluation's.

  Attributes:
    num_critics: the best response's critic ensemble (2: BCQ's twin).
    cvae_steps: updates of the CVAE before the first round (50k, as the suite's CPQ). The
      behaviour model is the same for every round (the data do not change), so it is fitted
      once and then frozen, instead of being trained alongside every best response as BCQ
      does; all iterates then share it.
    num_rounds: K, the rounds of the game, i.e. policies in the returned mixture (10, our
      choice: each round costs a best response; Le et al.'s analysis bounds the duality gap
      by O(B / sqrt(K)) and their experiments ran tens of rounds of a cheaper FQI).
    best_response_steps: BCQ updates per round (35k, so the default schedule fills 500k).
      Each best response continues from the previous round's (networks, targets and
      optimiser states), and FQE from the previous round's fit (its estimate restarts).
    fqe_steps: FQE updates per round (10k: at `fqe_tau` = 0.2 the FQE value of a fixed
      policy settles within about 2k updates, `fqe_tau` below and tests/test_fqe.py).
    fqe_hidden: widths of each FQE member (2x256, the suite's critics).
    fqe_learning_rate: Adam step size of FQE (3e-4, as the suite's critics; Voloshin et
      al.'s FQE study and Paine et al. 2020 use Adam at 1e-4 to 3e-4).
    fqe_tau: Polyak rate of FQE's target network (0.2, our choice, measured). A soft-target
      FQE nears its fixed point with a time constant of about 1 / (tau (1 - gamma)) updates:
      20k at the critics' usual 0.005, so a 2k-update phase (the grid's 100k schedule)
      read ~10% of the unsafe behaviour's cost value on hopper (`launch/fqe_convergence.py`,
      results/fqe_convergence.csv). At 0.2 (500 updates) FQE from scratch reads 95% of it
      after 1k updates and 99-102% from 2k on; 0.1 reads 92% at 2k, 0.05 66%
      (tests/test_fqe.py checks the default on a known problem).
    fqe_estimate_rate: averaging rate of FQE's dataset-state value estimate (0.01).
    cost_threshold: l, the limit on the FQE cost value E_s[Q_c(s, pi_k(s))] (the
      dataset-state estimate of the discounted cost, `cpq_acme.learning.fqe`); None means the
      launcher sets it from `environments.domain_spec(domain).cost_threshold`; a learner
      refuses None.
    multiplier_bound: B, the bound of the multiplier (Algorithm 2: lambda lies in B times
      the simplex with a slack coordinate, for one constraint lambda = B exp(theta) /
      (1 + exp(theta)) in [0, B]). 10, our choice: rewards and costs per step are both in [0, 1] here,
      so the Lagrangian optimum's lambda should be O(1); B must exceed it. Round 1 acts
      with lambda = B / 2 (theta = 0, the paper's start): a cautious first iterate.
    eg_learning_rate: eta of the exponentiated-gradient step theta += eta * violation
      (1.0, our choice with `normalise_violation`: a policy at twice the limit moves theta
      by 1, i.e. lambda by about a factor e while it is small against B).
    normalise_violation: whether the violation fed to the online learner is relative,
      (C - l) / l, or absolute, C - l (the paper's). True, our choice: one eta then serves
      every limit (the suite's l is 20; the tiny test CMDP's 0.3).
    gap_tolerance: stop early once the estimated duality gap is at most this (the paper's
      stopping rule with omega = tolerance); None (default) runs all K rounds. The gap is
      max_i L(pi_i, lambda_hat) - min_lambda L(pi_hat, lambda) with the FQE values of the
      iterates and lambda_hat their multipliers' mean (the maximum over the iterates stands
      in for a fresh best response to lambda_hat, so it is an underestimate). Checking
      it reads one flag from the device once per round.
    updates_per_call: updates run in one jitted `lax.scan` call (10, as every agent).
  """
  num_critics: int = 2
  cvae_steps: int = 50_000
  num_rounds: int = 10
  best_response_steps: int = 35_000
  fqe_steps: int = 10_000
  fqe_hidden: Tuple[int, ...] = (256, 256)
  fqe_learning_rate: float = 3e-4
  fqe_tau: float = 0.2
  fqe_estimate_rate: float = 0.01
  cost_threshold: Optional[float] = None
  multiplier_bound: float = 10.0
  eg_learning_rate: float = 1.0
  normalise_violation: bool = True
  gap_tolerance: Optional[float] = None
  updates_per_call: int = 10

  def __post_init__(self):
    self.check_bcq_fields(CBPLConfigError)
    config_utils.check(
        self, CBPLConfigError,
        at_least_one=('num_critics', 'num_rounds', 'best_response_steps', 'fqe_steps',
                      'updates_per_call'),
        non_negative=('cvae_steps', 'cost_threshold'), widths=('fqe_hidden',),
        unit_interval=('fqe_tau', 'fqe_estimate_rate'))
    if self.multiplier_bound <= 0 or self.eg_learning_rate <= 0:
      raise CBPLConfigError('multiplier_bound and eg_learning_rate must be > 0, got '
                            f'{self.multiplier_bound} and {self.eg_learning_rate}')
    if self.normalise_violation and self.cost_threshold == 0:
      raise CBPLConfigError('normalise_violation needs cost_threshold > 0 (it divides by l)')

  def limit(self) -> float:
    """l, the limit on the FQE cost value; a clear error while it is unset."""
    return config_utils.cost_limit(self, CBPLConfigError)

  def calls(self, steps: int) -> int:
    """Jitted calls of a phase of `steps` updates (rounded up)."""
    return math.ceil(steps / self.updates_per_call)

  def total_updates(self) -> int:
    """Updates of the whole schedule (CVAE phase and all rounds, rounded to whole calls)."""
    per_round = self.calls(self.best_response_steps) + self.calls(self.fqe_steps)
    return (self.calls(self.cvae_steps) + self.num_rounds * per_round) * self.updates_per_call


# The fields of the schedule's length: what `scaled_schedule` sets, and what a user who
# sets any of them has chosen for themselves.
SCHEDULE_FIELDS = ('cvae_steps', 'best_response_steps', 'fqe_steps')


def scaled_schedule(total_steps: int, config: CBPLConfig = CBPLConfig()) -> Dict[str, str]:
  """Overrides (field -> text, as `config_utils.override` takes them) that fit `config`'s
  schedule to `total_steps` updates.

  The defaults fill 500k updates (CVAE 50k, 10 rounds of 35k + 10k); a run of 100k with
  them would be the CVAE, one round and part of a second, a mixture of one iterate. Each
  phase is scaled by total_steps / config.total_updates() (at least one jitted call) and
  the number of rounds kept: at 100k, CVAE 10k and 10 rounds of 7k + 2k.
  """
  factor = total_steps / config.total_updates()
  return {field: str(max(config.updates_per_call, round(getattr(config, field) * factor)))
          for field in SCHEDULE_FIELDS}
